#!/usr/bin/env python3
"""Temporary demo: the lockstep sim bridge closed by one holding controller per module.

Runs :class:`hdforce_sim.bridge_node.SimBridgeNode` and a
:class:`hdforce_sim.holding_controller.HoldingController` per module in one process (one
SingleThreadedExecutor) for a few simulated seconds, records the ground truth from ``/sim/*``
like any other subscriber would, and prints a summary. To be replaced by the real demo.

Usage::

    python scripts/demo.py [--config config/config_a.yaml] [--duration 2.0] [--free]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("ROS_DOMAIN_ID", str(201 + os.getpid() % 30))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="hdforce temporary demo (holding controllers)")
    p.add_argument("--config", default=str(ROOT / "config" / "config_a.yaml"))
    p.add_argument("--duration", type=float, default=2.0, help="simulated seconds")
    p.add_argument("--free", action="store_true", help="free space (no constraint)")
    a = p.parse_args(argv)

    from hdforce.errors import HdforceError
    from hdforce.nodes.common import ensure_local_discovery

    ensure_local_discovery()
    import numpy as np
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from hdforce_sim.bridge_node import SimBridgeNode
    from hdforce_sim.holding_controller import HoldingController
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from hdforce.config import load_config
    from hdforce.nodes import common

    try:
        cfg = load_config(a.config)
    except HdforceError as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return 2
    ctx = Context()
    rclpy.init(context=ctx)
    nodes = []
    try:
        try:
            bridge = SimBridgeNode(cfg, context=ctx, duration=a.duration,
                                   constrained=not a.free)
        except HdforceError as exc:
            print(f"demo: {exc}", file=sys.stderr)
            return 2
        nodes.append(bridge)
        ctrls = [HoldingController(cfg, j, context=ctx) for j in cfg.joint_names]
        nodes += ctrls
        rec = rclpy.create_node("demo_recorder", context=ctx)
        nodes.append(rec)
        truth: list[tuple[list[float], list[float]]] = []
        force: list[float] = []
        rec.create_subscription(
            JointState, common.JOINT_TRUTH_TOPIC,
            lambda m: truth.append((list(m.position), list(m.effort))), common.TRUTH_QOS)
        rec.create_subscription(Vector3Stamped, common.CONSTRAINT_FORCE_TOPIC,
                                lambda m: force.append(m.vector.x), common.TRUTH_QOS)
        ex = SingleThreadedExecutor(context=ctx)
        for nd in nodes:
            ex.add_node(nd)
        t0 = time.monotonic()
        while not bridge.finished:
            ex.spin_once(timeout_sec=0.05)
        wall = time.monotonic() - t0
        for _ in range(20):
            ex.spin_once(timeout_sec=0.01)
        q0 = np.array([cfg.initial.q[j] for j in cfg.joint_names])
        q = np.array([t[0] for t in truth])
        tau = np.array([t[1] for t in truth])
        c = bridge.counters
        print(f"config {cfg.name} ({'free space' if a.free else cfg.constraint.type}), "
              f"{len(cfg.joint_names)} modules, lockstep, {a.duration:g} s simulated in "
              f"{wall:.2f} s wall (real-time factor {a.duration / wall:.2f}, "
              f"{c['steps'] / wall:.0f} control cycles/s)")
        print(f"  samples {c['samples_published']}, commands accepted {c['commands_accepted']}, "
              f"rejected {sum(v for k, v in c.items() if k.startswith('rejected_'))}, "
              f"safe state: {', '.join(bridge.safe_state) or 'none'}")
        if len(q):
            err = np.max(np.abs(q - q0), axis=0)
            print("  max |q - q0| (mrad): " + ", ".join(
                f"{j} {1e3 * e:.3f}" for j, e in zip(cfg.joint_names, err, strict=True)))
            print("  transmitted torque at the end (N·m): " + ", ".join(
                f"{j} {t:.3f}" for j, t in zip(cfg.joint_names, tau[-1], strict=True)))
        if force and not a.free:
            print(f"  constraint force f at the end: {force[-1]:.4f} N")
        return 0
    finally:
        for nd in nodes:
            nd.destroy_node()
        rclpy.shutdown(context=ctx)


if __name__ == "__main__":
    sys.exit(main())

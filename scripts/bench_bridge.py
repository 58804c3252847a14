#!/usr/bin/env python3
"""Benchmark of the lockstep simulation bridge: control cycles/s and physics steps/s.

For 2 and 6 modules (gravity off, so that a zero command holds the arm at rest) it runs the
bridge in lockstep with an echoing controller that answers every encoder pair with a zero
command:

* across processes: the bridge in this process, the echo node in a subprocess;
* in one process: bridge and echo nodes in one SingleThreadedExecutor;

each with and without the ``/sim/*`` ground truth, plus the bare ``Physics.step`` rate (no
ROS) for reference. Physics steps/s = control cycles/s x substeps (control period / physics dt).

Every process runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a private
``ROS_DOMAIN_ID`` (``HDFORCE_BENCH_DOMAIN_ID``, else derived from the pid).

Usage::

    python scripts/bench_bridge.py [--cycles 2000] [--modules 2 6]
"""

from __future__ import annotations

import argparse
import copy
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("ROS_DOMAIN_ID",
                      os.environ.get("HDFORCE_BENCH_DOMAIN_ID") or str(201 + os.getpid() % 30))
if not os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"):
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

WARMUP = 200


def bench_config(n: int) -> Any:
    """Config a's module, repeated ``n`` times as a serial chain of short links, gravity off."""
    from hdforce.config import load_config, parse_config

    base = load_config(ROOT / "config" / "config_a.yaml")
    raw = copy.deepcopy(base.raw)
    mod = raw["plant"]["modules"][0]
    names = [f"joint{i + 1}" for i in range(n)]
    mods = []
    for j in names:
        m = copy.deepcopy(mod)
        m["name"] = j
        m["mounting"] = "serial"
        m["link"] = {"length": 0.3, "mass": 0.5, "com": 0.15, "inertia": 0.00375}
        mods.append(m)
    raw["name"] = f"bench_{n}"
    raw["plant"] = {"gravity": [0.0, 0.0], "modules": mods}
    raw["nominal"] = {}
    raw["constraint"] = {"type": "none"}
    raw["task"] = {"smooth_start": 0.0, "force": {"type": "constant", "value": 0.0},
                   "references": {j: {"type": "constant", "value": 0.1} for j in names}}
    raw["initial_state"] = {"q": {j: 0.1 for j in names}, "qdot": {j: 0.0 for j in names}}
    return parse_config(raw, f"<bench {n} modules>")


def make_echo(names: list[str], context: Any) -> Any:
    """A node answering every (motor, link) encoder pair of every joint with 0 N·m."""
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from hdforce import ros_common as common

    class Echo(Node):
        def __init__(self) -> None:
            super().__init__("bench_echo", context=context, start_parameter_services=False)
            self.pending: dict[str, set[int]] = {}
            self.pubs = {}
            for j in names:
                self.pending[j] = set()
                self.pubs[j] = self.create_publisher(
                    JointState, common.effort_command_topic(j), common.CONTROL_QOS,
                    event_callbacks=common.QUIET_PUBLISHER)
                for topic in (common.motor_encoder_topic(j), common.link_encoder_topic(j)):
                    self.create_subscription(JointState, topic, self._cb(j),
                                             common.CONTROL_QOS,
                                             event_callbacks=common.QUIET_SUBSCRIPTION)

        def _cb(self, j: str) -> Any:
            pend = self.pending[j]
            pub = self.pubs[j]

            def cb(msg: JointState) -> None:
                ns = common.stamp_ns(msg)
                if ns in pend:
                    pend.discard(ns)
                    pub.publish(common.effort_message(ns, j, 0.0))
                else:
                    pend.clear()
                    pend.add(ns)
            return cb

    return Echo()


def echo_main(names: list[str]) -> int:
    """Subprocess: run the echo node until SIGTERM/SIGINT."""
    import signal

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from hdforce.ros_common import ensure_local_discovery

    stop = {"now": False}

    def on_signal(signum: int, frame: Any) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    ensure_local_discovery()
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = make_echo(names, ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    print("ready", flush=True)
    while not stop["now"]:
        ex.spin_once(timeout_sec=0.1)
    node.destroy_node()
    rclpy.shutdown(context=ctx)
    return 0


def run_lockstep(config: Any, cycles: int, cross_process: bool, truth: bool) -> float:
    """Control cycles per second of a lockstep run after a warm-up of WARMUP cycles."""
    import rclpy
    from hdforce_sim.bridge_node import SimBridgeNode
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from hdforce.ros_common import ensure_local_discovery

    names = list(config.joint_names)
    ensure_local_discovery()
    proc = None
    if cross_process:
        proc = subprocess.Popen([sys.executable, __file__, "--echo", ",".join(names)],
                                env=dict(os.environ), stdout=subprocess.PIPE, text=True)
        assert proc.stdout is not None
        proc.stdout.readline()      # "ready"
    ctx = Context()
    rclpy.init(context=ctx)
    nodes = []
    try:
        period = config.simulation.control_period
        rclpy.logging.get_logger("sim_bridge").set_level(
            rclpy.logging.LoggingSeverity.WARN)   # keep the output to the figures
        bridge = SimBridgeNode(config, context=ctx, constrained=False,
                               duration=(WARMUP + cycles) * period, startup_timeout=60.0,
                               command_timeout=10.0, publish_ground_truth=truth)
        nodes.append(bridge)
        if not cross_process:
            nodes.append(make_echo(names, ctx))
        ex = SingleThreadedExecutor(context=ctx)
        for nd in nodes:
            ex.add_node(nd)
        while bridge.k < WARMUP and not bridge.finished:
            ex.spin_once(timeout_sec=0.05)
        k0, t0 = bridge.k, time.perf_counter()
        while not bridge.finished:
            ex.spin_once(timeout_sec=0.05)
        elapsed = time.perf_counter() - t0
        if bridge.safe_state:
            raise RuntimeError(f"modules went to the safe state: {bridge.safe_state}")
        return (bridge.k - k0) / elapsed
    finally:
        for nd in nodes:
            nd.destroy_node()
        rclpy.shutdown(context=ctx)
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=10)


def physics_rate(config: Any, cycles: int) -> float:
    """Control periods per second of bare Physics.step (zero torques), no ROS."""
    import numpy as np
    from hdforce_sim.physics import Physics

    ph = Physics(config, constrained=False)
    tau = np.zeros(ph.n)
    for _ in range(50):
        ph.set_motor_torques(tau)
        ph.step()
    t0 = time.perf_counter()
    for _ in range(cycles):
        ph.set_motor_torques(tau)
        ph.step()
        ph.sample()
    return cycles / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cycles", type=int, default=2000, help="timed control cycles per run")
    p.add_argument("--modules", type=int, nargs="+", default=[2, 6])
    p.add_argument("--echo", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.echo:
        return echo_main(a.echo.split(","))
    print(f"ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']} "
          f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']}, "
          f"{a.cycles} timed cycles after {WARMUP} warm-up, lockstep, zero-command echo")
    print(f"{'modules':>7} {'setup':<24} {'truth':>5} {'cycles/s':>10} {'physics steps/s':>16}")
    for n in a.modules:
        cfg = bench_config(n)
        sub = cfg.simulation.substeps
        r = physics_rate(cfg, a.cycles)
        print(f"{n:>7} {'Physics.step only':<24} {'-':>5} {r:>10.0f} {r * sub:>16.0f}")
        for cross in (True, False):
            for truth in (True, False):
                r = run_lockstep(cfg, a.cycles, cross, truth)
                setup = "bridge | echo (2 procs)" if cross else "bridge + echo (1 proc)"
                print(f"{n:>7} {setup:<24} {'on' if truth else 'off':>5} {r:>10.0f} "
                      f"{r * sub:>16.0f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

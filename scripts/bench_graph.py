#!/usr/bin/env python3
"""Benchmark of the node graph: lockstep real-time factor and the bare rclpy floor.

Prints, in one run:

* the lockstep real-time factor of a constrained run of configuration a (bridge + one joint
  module node per module) across processes and in one process, with the monitor recording every
  topic (as ``hdforce run`` does);
* the bare rclpy ping-pong rate between two processes on this machine (a JointState answered
  by a JointState, the project's executor on both sides, ``hdforce.ros_common.make_executor``):
  the floor a lockstep cycle through DDS is compared against;
* the CPU time per control cycle of every process of each lockstep run (``/proc``, startup
  excluded: ``loop.cpu_us_per_cycle`` of ``metrics.json``), and for the run across processes
  its parts in each loop node's main thread (``hdforce.cpu_parts``, thread CPU time): the
  bridge's executor, take (commands), physics, publish (reading and publishing the sample and
  the ground truth) and timers,
  each module's executor, take (encoder halves), law and publish (command and telemetry).
  What a process spends beyond its main thread's parts is the middleware's threads.

``--json`` prints one JSON object instead. ``HDFORCE_EXECUTOR=single`` runs everything
(nodes and ping-pong) on rclpy's ``SingleThreadedExecutor`` for comparison.

Every process runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a private
``ROS_DOMAIN_ID``.

    python scripts/bench_graph.py [--duration 3] [--pings 3000] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 40))
if not os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"):
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


def pong() -> int:
    """Child: answer every /bench/ping with /bench/pong carrying the same stamp."""
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from hdforce.ros_common import CONTROL_QOS, make_executor

    rclpy.init()
    node = Node("bench_pong")
    pub = node.create_publisher(JointState, "/bench/pong", CONTROL_QOS)
    node.create_subscription(JointState, "/bench/ping", pub.publish, CONTROL_QOS)
    ex = make_executor()
    ex.add_node(node)
    deadline = time.monotonic() + 120.0
    from rclpy.executors import ExternalShutdownException

    try:
        while time.monotonic() < deadline and rclpy.ok():  # type: ignore[attr-defined]
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass  # SIGTERM from the benchmark: rclpy's handler shut the context down
    return 0


def ping_pong(count: int) -> tuple[float, float]:
    """(round trips per second, median round trip in µs) against a pong in another process."""
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from hdforce.ros_common import CONTROL_QOS, joint_state, make_executor

    child = subprocess.Popen([sys.executable, __file__, "--pong"], env=dict(os.environ))
    ctx = Context()
    rclpy.init(context=ctx)
    node = Node("bench_ping", context=ctx)
    got: list[int] = []
    node.create_subscription(JointState, "/bench/pong",
                             lambda m: got.append(m.header.stamp.nanosec), CONTROL_QOS)
    pub = node.create_publisher(JointState, "/bench/ping", CONTROL_QOS)
    ex = make_executor(ctx)
    ex.add_node(node)
    try:
        deadline = time.monotonic() + 30.0
        while (pub.get_subscription_count() < 1 or node.count_publishers("/bench/pong") < 1) \
                and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        # the reverse path may match a little later than the forward one
        while not got and time.monotonic() < deadline:
            pub.publish(joint_state(0, ["j"], [0.0], [0.0]))
            ex.spin_once(timeout_sec=0.05)
        got.clear()
        rtts = []
        t_start = time.perf_counter()
        for k in range(1, count + 1):
            t0 = time.perf_counter()
            pub.publish(joint_state(k, ["j"], [0.0], [0.0]))
            while not got or got[-1] != k:
                ex.spin_once(timeout_sec=1.0)
            rtts.append(time.perf_counter() - t0)
        total = time.perf_counter() - t_start
    finally:
        child.terminate()
        child.wait(timeout=10)
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    rtts.sort()
    return count / total, 1e6 * rtts[len(rtts) // 2]


def lockstep(duration: float, in_process: bool) -> dict[str, Any]:
    """The ``loop`` figures of a constrained config-a run with its bag recorded."""
    from hdforce.config import load_config
    from hdforce.controller_gains import gains_for
    from hdforce.gains import save_gains
    from hdforce.nodes.graph import RunOptions, ensure_baseline, run_graph

    cfg = load_config(ROOT / "config" / "config_a.yaml").with_overrides(
        {"simulation": {"command_timeout": 30.0}})     # a loaded machine must not brake it
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["HDFORCE_CACHE_DIR"] = tmp
        gains = Path(tmp) / "gains.yaml"
        save_gains(gains_for(cfg), gains)
        baseline = ensure_baseline(cfg, duration, gains_file=gains, in_process=True,
                                   progress=False, log=lambda s: None)
        r = run_graph(RunOptions(config=cfg, duration=duration, in_process=in_process,
                                 gains_file=gains, baseline_file=baseline,
                                 bag_path=Path(tmp) / "bag", progress=False,
                                 log_dir=Path(tmp) / "logs", cpu_parts=not in_process))
    return dict(r.loop)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=3.0, help="simulated seconds per run")
    p.add_argument("--pings", type=int, default=3000)
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (the figures below) instead of text")
    p.add_argument("--pong", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.pong:
        return pong()
    say = (lambda s: None) if args.json else print
    executor = os.environ.get("HDFORCE_EXECUTOR", "events")
    out: dict[str, Any] = {"executor": executor, "duration_s": args.duration,
                           "load_average_before": round(os.getloadavg()[0], 2)}
    say(f"load average before: {out['load_average_before']:.2f}; executor: {executor}")
    rate, median = ping_pong(args.pings)
    out["pingpong_round_trips_per_s"] = round(rate, 1)
    out["pingpong_median_round_trip_us"] = round(median, 1)
    say(f"bare rclpy ping-pong, 2 processes: {rate:,.0f} round trips/s "
        f"(median round trip {median:.0f} µs)")
    for in_process in (False, True):
        loop = lockstep(args.duration, in_process)
        rtf = float(loop["real_time_factor"])
        cycles_per_s = rtf / 0.001
        key = "lockstep_in_process" if in_process else "lockstep"
        out[f"{key}_cycles_per_s"] = round(cycles_per_s, 1)
        out[f"{key}_missed_commands"] = loop["missed_commands"]
        out[f"{key}_cpu_us_per_cycle"] = loop.get("cpu_us_per_cycle", {})
        if "cpu_parts_us" in loop:
            out[f"{key}_cpu_parts_us"] = loop["cpu_parts_us"]
        where = "one process, one executor" if in_process else "one process per node"
        say(f"lockstep config a, {where}: real-time factor {rtf:.3f} "
            f"({cycles_per_s:,.0f} control cycles/s; {loop['cycles']} cycles, "
            f"{loop['missed_commands']} missed); CPU per cycle (µs): "
            + ", ".join(f"{k} {v:.0f}" for k, v in out[f"{key}_cpu_us_per_cycle"].items()))
        for proc, parts in loop.get("cpu_parts_us", {}).items():
            say(f"  {proc} main thread, µs per cycle: "
                + ", ".join(f"{k} {v:.0f}" for k, v in parts.items()))
    out["lockstep_over_pingpong"] = round(out["lockstep_cycles_per_s"] / rate, 3)
    say(f"lockstep across processes / ping-pong: {out['lockstep_over_pingpong']:.3f}")
    out["load_average_after"] = round(os.getloadavg()[0], 2)
    say(f"load average after: {out['load_average_after']:.2f}")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

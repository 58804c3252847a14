#!/usr/bin/env python3
"""Benchmark of the node graph: lockstep real-time factor and the bare rclpy floor.

Prints, in one run:

* the lockstep real-time factor of a constrained run of configuration a (bridge + one joint
  module node per module) across processes and in one process, with the monitor recording every
  topic (as ``hdforce run`` does);
* the bare rclpy ping-pong rate between two processes on this machine (a JointState answered
  by a JointState, SingleThreadedExecutor on both sides): the floor a lockstep cycle through DDS
  is compared against.

Every process runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a private
``ROS_DOMAIN_ID``.

    python scripts/bench_graph.py [--duration 3] [--pings 3000]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 40))
if not os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"):
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


def pong() -> int:
    """Child: answer every /bench/ping with /bench/pong carrying the same stamp."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from hdforce.ros_common import CONTROL_QOS

    rclpy.init()
    node = Node("bench_pong")
    pub = node.create_publisher(JointState, "/bench/pong", CONTROL_QOS)
    node.create_subscription(JointState, "/bench/ping", pub.publish, CONTROL_QOS)
    ex = SingleThreadedExecutor()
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
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from hdforce.ros_common import CONTROL_QOS, joint_state

    child = subprocess.Popen([sys.executable, __file__, "--pong"], env=dict(os.environ))
    ctx = Context()
    rclpy.init(context=ctx)
    node = Node("bench_ping", context=ctx)
    got: list[int] = []
    node.create_subscription(JointState, "/bench/pong",
                             lambda m: got.append(m.header.stamp.nanosec), CONTROL_QOS)
    pub = node.create_publisher(JointState, "/bench/ping", CONTROL_QOS)
    ex = SingleThreadedExecutor(context=ctx)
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


def lockstep_rtf(duration: float, in_process: bool) -> tuple[float, int, int]:
    """(real-time factor, cycles, missed commands) of a constrained config-a run."""
    from hdforce.config import load_config
    from hdforce.controller_gains import gains_for
    from hdforce.gains import save_gains
    from hdforce.nodes.graph import RunOptions, ensure_baseline, run_graph

    cfg = load_config(ROOT / "config" / "config_a.yaml")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["HDFORCE_CACHE_DIR"] = tmp
        gains = Path(tmp) / "gains.yaml"
        save_gains(gains_for(cfg), gains)
        baseline = ensure_baseline(cfg, duration, gains_file=gains, in_process=True,
                                   progress=False, log=lambda s: None)
        r = run_graph(RunOptions(config=cfg, duration=duration, in_process=in_process,
                                 gains_file=gains, baseline_file=baseline,
                                 bag_path=Path(tmp) / "bag", progress=False))
    return r.loop["real_time_factor"], r.loop["cycles"], r.loop["missed_commands"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=3.0, help="simulated seconds per run")
    p.add_argument("--pings", type=int, default=3000)
    p.add_argument("--pong", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.pong:
        return pong()
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    rate, median = ping_pong(args.pings)
    print(f"bare rclpy ping-pong, 2 processes: {rate:,.0f} round trips/s "
          f"(median round trip {median:.0f} µs)")
    for in_process in (False, True):
        rtf, cycles, missed = lockstep_rtf(args.duration, in_process)
        where = "one process, one executor" if in_process else "one process per node"
        print(f"lockstep config a, {where}: real-time factor {rtf:.3f} "
              f"({rtf * 1000:,.0f} control cycles/s; {cycles} cycles, {missed} missed)")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

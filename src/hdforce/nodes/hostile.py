"""Hostile traffic on a joint's topics, from a foreign process (experiments and tests).

    python -m hdforce.nodes.hostile flood    --joint joint1 [--seconds S] [--rate MSG_PER_S]
    python -m hdforce.nodes.hostile spoof    --joint joint1 [--seconds S] [--offset RAD]
    python -m hdforce.nodes.hostile commands --joint joint1 [--seconds S]

``flood`` publishes, as fast as it can, malformed and forged messages on
``/<joint>/motor_encoder`` and ``/<joint>/link_encoder`` (NaN, inf, wrong names and lengths, old
and future stamps, well-formed pairs at random stamps). ``spoof`` watches
``/<joint>/link_encoder`` and answers every new sample with well-formed encoder pairs stamped one
to five control periods ahead, with the angles offset by ``--offset`` (the predictive spoofer).
``commands`` floods ``/<joint>/effort_command`` with malformed commands and forged well-formed
commands at the current sample's stamp (from ``/clock``) with the full motor torque.

It runs until ``--seconds`` wall seconds have passed or SIGTERM/SIGINT, then prints one line
``hostile <mode> <joint>: published N messages`` and exits 0. It is a test tool: it never reads
or writes anything but the topics of the ROS domain it is started on.
"""

from __future__ import annotations

import argparse
import math
import random
import signal
import sys
import time
from types import FrameType
from typing import Any

PERIOD_NS = 1_000_000


def _malformed(rng: random.Random, joint: str, now_ns: int) -> Any:
    from sensor_msgs.msg import JointState

    from hdforce.ros_common import set_stamp

    msg = JointState()
    kind = rng.randrange(7)
    stamp = {0: 0, 1: now_ns + 10**12, 2: max(0, now_ns - 10**9)}.get(
        kind, now_ns + PERIOD_NS * rng.randrange(-3, 4))
    set_stamp(msg.header.stamp, max(0, stamp))
    msg.name = ["intruder"] if kind == 3 else [joint]
    value = {4: math.nan, 5: math.inf}.get(kind, rng.uniform(-3.0, 3.0))
    msg.position = [value, value] if kind == 6 else [value]
    msg.velocity = [0.0]
    return msg


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hdforce-hostile", description=__doc__.split("\n")[0])
    p.add_argument("mode", choices=("flood", "spoof", "commands"))
    p.add_argument("--joint", default="joint1")
    p.add_argument("--seconds", type=float, default=3600.0)
    p.add_argument("--offset", type=float, default=0.05, help="spoofed angle offset (rad)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--rate", type=float, default=0.0,
                   help="flood and commands: most messages per wall second (0: as fast as "
                        "possible)")
    args = p.parse_args(argv)

    from hdforce.ros_common import ensure_local_discovery

    ensure_local_discovery()
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from hdforce import ros_common as common

    stop = {"flag": False}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop["flag"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = Node("hostile_" + args.mode)
    rng = random.Random(args.seed)
    j = args.joint
    qos = common.CONTROL_QOS
    sent = 0
    state: dict[str, Any] = {"now": 0, "last_spoofed": -1, "motor": 0.0}
    motor = node.create_publisher(JointState, common.motor_encoder_topic(j), qos)
    link = node.create_publisher(JointState, common.link_encoder_topic(j), qos)
    cmd = node.create_publisher(JointState, common.effort_command_topic(j), qos)
    def on_clock(msg: Any) -> None:
        state["now"] = common.time_to_ns(msg.clock)

    node.create_subscription(Clock, common.CLOCK_TOPIC, on_clock, common.TRUTH_QOS)
    pending: list[Any] = []

    def on_link(msg: Any) -> None:
        ns = common.stamp_ns(msg)
        if ns <= state["last_spoofed"] or len(msg.position) != 1:
            return
        state["last_spoofed"] = ns
        a = float(msg.position[0])
        for k in range(1, 6):
            t = ns + k * PERIOD_NS
            pending.append((common.encoder_message(t, j, state["motor"], 0.0),
                            common.encoder_message(t, j, a + args.offset, 0.0)))

    def on_motor(msg: Any) -> None:
        if len(msg.position) == 1 and math.isfinite(msg.position[0]):
            state["motor"] = float(msg.position[0])

    if args.mode == "spoof":
        node.create_subscription(JointState, common.link_encoder_topic(j), on_link, qos)
        node.create_subscription(JointState, common.motor_encoder_topic(j), on_motor, qos)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    t0 = time.monotonic()
    end = t0 + args.seconds
    try:
        while not stop["flag"] and time.monotonic() < end and rclpy.ok():  # type: ignore[attr-defined]
            if args.rate > 0 and args.mode != "spoof" and \
                    sent > args.rate * (time.monotonic() - t0):
                time.sleep(0.005)
                continue
            if args.mode == "flood":
                executor.spin_once(timeout_sec=0.0)
                for _ in range(50):
                    motor.publish(_malformed(rng, j, state["now"]))
                    link.publish(_malformed(rng, j, state["now"]))
                    sent += 2
            elif args.mode == "spoof":
                executor.spin_once(timeout_sec=0.001)
                while pending:
                    m, lk = pending.pop(0)
                    motor.publish(m)
                    link.publish(lk)
                    sent += 2
            else:
                executor.spin_once(timeout_sec=0.0)
                for _ in range(50):
                    if rng.random() < 0.5:
                        forged = common.effort_message(state["now"], j, 1e3)
                    else:
                        forged = _malformed(rng, j, state["now"])
                        forged.effort = list(forged.position)
                    cmd.publish(forged)
                    sent += 1
    finally:
        print(f"hostile {args.mode} {j}: published {sent} messages", flush=True)
        node.destroy_node()
        if rclpy.ok():  # type: ignore[attr-defined]
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())

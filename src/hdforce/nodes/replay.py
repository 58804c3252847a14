"""Replaying a bag onto its topics, and re-driving one joint module from a bag.

:func:`replay_bag` publishes the recorded CDR bytes back onto their topics (with the recorded
reliability and durability, history depth at least 100) at the recorded pace, i.e. message
``i`` at ``(t_i - t_0) / rate`` wall seconds after the start, where ``t_i`` is its receive
time in the bag. ``/clock`` is published only with ``clock=True``: the recorded ``/clock``
stream (the simulation time) when the bag has one, otherwise a ``rosgraph_msgs/Clock``
carrying each message's bag time before that message.

:func:`redrive` feeds the recorded encoder stream of one module to a fresh
:class:`~hdforce.nodes.joint_module.JointModuleNode` in this process, in lockstep (publish the
two encoder messages of stamp ``k``, wait for the command stamped ``k``, next) and as fast as
it can, on private remapped topics of a private context, and compares the commands with the
recorded ones. The joint module law is deterministic, so for a lockstep run they are
bit-identical. The configuration, gains and free-space baseline come from the bag's
``custom_data`` (written by ``hdforce run``) unless given.
"""

from __future__ import annotations

import itertools
import math
import os
import struct
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hdforce import ros_common as common
from hdforce.bag import BagReader, decode_blob
from hdforce.errors import BagError
from hdforce.nodes.recorder import message_class, rosbags_to_qos


@dataclass
class ReplayResult:
    """What :func:`replay_bag` published."""

    counts: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    bag_span_s: float = 0.0

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def replay_bag(bag: BagReader, *, rate: float = 1.0, topics: Iterable[str] | None = None,
               clock: bool = False, context: Any = None, startup_delay: float = 1.0,
               stop: Callable[[], bool] = lambda: False) -> ReplayResult:
    """Publish ``bag`` onto its topics (see the module docstring).

    Parameters
    ----------
    bag : BagReader
    rate : float
        Pace factor (> 0): 2 replays twice as fast as recorded.
    topics : iterable of str, optional
        Topics to replay (default: all but ``/clock``); each must be in the bag.
    clock : bool
        Drive ``/clock`` (recorded stream, or the bag time when the bag has none).
    context : rclpy Context (initialized)
    startup_delay : float
        Wall seconds given to discovery before the first message.
    stop : callable
        Polled between messages; True ends the replay early.
    """
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock

    if not rate > 0 or not math.isfinite(rate):
        raise BagError(f"--rate must be a positive number, got {rate}")
    names = list(bag.topics) if topics is None else bag.check_topics(topics)
    names = [t for t in names if t != common.CLOCK_TOPIC]
    if clock and common.CLOCK_TOPIC in bag.topics:
        names.append(common.CLOCK_TOPIC)
    synth_clock = clock and common.CLOCK_TOPIC not in bag.topics
    bag.check_types(names)
    node = Node("hdforce_replay", context=context, start_parameter_services=False)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    result = ReplayResult(counts={t: 0 for t in names})
    try:
        pubs = {t: node.create_publisher(message_class(bag.topics[t].msgtype), t,
                                         rosbags_to_qos(bag.topics[t].qos),
                                         event_callbacks=common.QUIET_PUBLISHER)
                for t in names}
        clock_pub = node.create_publisher(Clock, common.CLOCK_TOPIC, 10) if synth_clock \
            else None
        end = time.monotonic() + startup_delay
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
        t_bag0: int | None = None
        t_wall0 = time.monotonic()
        last_ts = -1
        clock_msg = Clock()
        for topic, ts, data in bag.messages(names):
            if stop():
                break
            if t_bag0 is None:
                t_bag0 = ts
                t_wall0 = time.monotonic()
            due = t_wall0 + (ts - t_bag0) / common.NS_PER_S / rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if clock_pub is not None and ts != last_ts:
                common.set_stamp(clock_msg.clock, ts)
                clock_pub.publish(clock_msg)
                last_ts = ts
            pubs[topic].publish(data)
            result.counts[topic] += 1
            result.bag_span_s = (ts - t_bag0) / common.NS_PER_S
        result.wall_s = time.monotonic() - t_wall0
        # Let reliable writers deliver what is in flight.
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
    finally:
        executor.shutdown()
        node.destroy_node()
    return result


# ---------------------------------------------------------------------------------------------
# Re-drive


@dataclass
class RedriveResult:
    """The comparison of re-driven commands with the recorded ones."""

    joint: str
    samples: int
    compared: int
    max_abs_diff: float
    differing: int
    missing_recorded: int
    missing_redriven: int
    wall_s: float
    first_diff_stamp_ns: int | None = None
    #: Samples missing from the bag's encoder stream (stamps skipped between the first and the
    #: last one), and the stamp after the first gap. The module's state (integrators,
    #: observers, RBF weights) then differs from the recorded run's after the gap, so its
    #: commands cannot match there.
    samples_missing: int = 0
    first_gap_stamp_ns: int | None = None

    @property
    def identical(self) -> bool:
        return (self.compared > 0 and self.max_abs_diff == 0.0 and self.differing == 0
                and self.missing_redriven == 0 and self.missing_recorded == 0)


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def redrive_inputs(bag: BagReader, tmp: Path, *, config: str | None = None,
                   gains: str | None = None, baseline: str | None = None
                   ) -> tuple[str, str, str, bool]:
    """(config path, gains path, baseline path, free_space) for a re-drive of ``bag``.

    Given paths win; otherwise the files embedded in the bag's ``custom_data`` are written to
    ``tmp``.
    """
    from hdforce.nodes.run_monitor import (
        KEY_BASELINE_NPZ,
        KEY_CONFIG_YAML,
        KEY_FREE_SPACE,
        KEY_GAINS_YAML,
    )

    cd = bag.custom_data
    if config is None:
        text = cd.get(KEY_CONFIG_YAML)
        if text is None:
            raise BagError(f"{bag.path}: the bag holds no configuration (not recorded by "
                           f"`hdforce run`); pass --config")
        config = str(tmp / "config.yaml")
        Path(config).write_text(text)
    if gains is None:
        text = cd.get(KEY_GAINS_YAML)
        gains = ""
        if text is not None:
            gains = str(tmp / "gains.yaml")
            Path(gains).write_text(text)
    free_space = cd.get(KEY_FREE_SPACE, "false") == "true"
    if baseline is None:
        blob = cd.get(KEY_BASELINE_NPZ)
        baseline = ""
        if blob is not None:
            baseline = str(tmp / "baseline.npz")
            Path(baseline).write_bytes(decode_blob(blob))
    return config, gains, baseline, free_space


def redrive(bag: BagReader, joint: str, *, config: str | None = None,
            gains: str | None = None, baseline: str | None = None, context: Any = None,
            timeout: float = 2.0) -> RedriveResult:
    """Re-drive ``joint`` from ``bag`` and compare its commands (see the module docstring).

    Raises
    ------
    BagError
        The bag lacks the joint's topics or the inputs of the module.
    HdforceError
        The module fails to configure (its message).
    """
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.node import Node
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    from hdforce.errors import HdforceError
    from hdforce.nodes.joint_module import JointModuleNode

    motor_t = common.motor_encoder_topic(joint)
    link_t = common.link_encoder_topic(joint)
    cmd_t = common.effort_command_topic(joint)
    for t in (motor_t, link_t, cmd_t):
        if t not in bag.topics:
            known = sorted({x.split("/")[1] for x in bag.topics
                            if x.endswith("/effort_command")})
            raise BagError(f"{bag.path}: no topic {t}: joint {joint!r} is not in the bag "
                           f"(joints: {', '.join(known) or 'none'})")
    # The recorded stream: first occurrence of each (topic, stamp), in bag order.
    samples: list[tuple[int, bytes, bytes]] = []
    halves: dict[int, dict[str, bytes]] = {}
    recorded: dict[int, float] = {}
    order: list[int] = []
    for topic, _ts, data in bag.messages([motor_t, link_t, cmd_t]):
        msg = deserialize_message(data, JointState)
        ns = common.stamp_ns(msg)
        if topic == cmd_t:
            if ns not in recorded:
                recorded[ns] = float(msg.effort[0]) if len(msg.effort) == 1 else math.nan
            continue
        h = halves.setdefault(ns, {})
        if not h:
            order.append(ns)
        h.setdefault(topic, data)
    for ns in order:
        h = halves[ns]
        if motor_t in h and link_t in h:
            samples.append((ns, h[motor_t], h[link_t]))
    prefix = f"/hdforce_redrive_{os.getpid()}"
    remap = ["--ros-args"]
    for t in (motor_t, link_t, cmd_t, f"/{joint}/telemetry"):
        remap += ["-r", f"{t}:={prefix}{t}"]
    with tempfile.TemporaryDirectory(prefix="hdforce-redrive-") as tmpdir:
        cfg, gns, bsl, free_space = redrive_inputs(bag, Path(tmpdir), config=config,
                                                   gains=gains, baseline=baseline)
        module = JointModuleNode(joint, cfg, gns, bsl, free_space, context=context,
                                 node_name=f"{joint}_redrive_{os.getpid()}", cli_args=remap)
        feeder = Node(f"hdforce_redrive_feeder_{os.getpid()}", context=context,
                      start_parameter_services=False)
        executor = SingleThreadedExecutor(context=context)
        try:
            if module.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                raise HdforceError(f"re-drive: joint module {joint} failed to configure: "
                                   f"{module.last_error}")
            module.trigger_activate()
            got: dict[int, float] = {}

            def on_cmd(msg: JointState) -> None:
                ns = common.stamp_ns(msg)
                if ns not in got:
                    got[ns] = float(msg.effort[0]) if len(msg.effort) == 1 else math.nan

            pub_m = feeder.create_publisher(JointState, prefix + motor_t, common.CONTROL_QOS)
            pub_l = feeder.create_publisher(JointState, prefix + link_t, common.CONTROL_QOS)
            feeder.create_subscription(JointState, prefix + cmd_t, on_cmd,
                                       common.CONTROL_QOS)
            executor.add_node(module)
            executor.add_node(feeder)
            deadline = time.monotonic() + 10.0
            while (pub_m.get_subscription_count() < 1 or pub_l.get_subscription_count() < 1
                   or module._cmd_pub.get_subscription_count() < 1):
                if time.monotonic() > deadline:
                    raise HdforceError("re-drive: the module's topics never matched")
                executor.spin_once(timeout_sec=0.01)
            wall0 = time.monotonic()
            for ns, motor, link in samples:
                pub_m.publish(motor)
                pub_l.publish(link)
                end = time.monotonic() + timeout
                while ns not in got and time.monotonic() < end:
                    executor.spin_once(timeout_sec=0.05)
            wall = time.monotonic() - wall0
        finally:
            executor.shutdown()
            feeder.destroy_node()
            module.destroy_node()
    compared = 0
    worst = 0.0
    differing = 0
    first: int | None = None
    for ns, value in recorded.items():
        if ns not in got:
            continue
        compared += 1
        mine = got[ns]
        if _bits(mine) != _bits(value):
            differing += 1
            if first is None:
                first = ns
            d = abs(mine - value)
            worst = max(worst, d if math.isfinite(d) else math.inf)
    sample_stamps = {s[0] for s in samples}
    missing = 0
    first_gap: int | None = None
    stamps = sorted(sample_stamps)
    steps = [b - a for a, b in itertools.pairwise(stamps)]
    period = min(steps) if steps else 0
    for a, b in itertools.pairwise(stamps):
        if period > 0 and b - a > period:
            missing += round((b - a) / period) - 1
            if first_gap is None:
                first_gap = b
    return RedriveResult(
        samples_missing=missing, first_gap_stamp_ns=first_gap,
        joint=joint, samples=len(samples), compared=compared, max_abs_diff=worst,
        differing=differing,
        missing_recorded=sum(1 for ns in sample_stamps if ns not in recorded),
        missing_redriven=sum(1 for ns in recorded if ns in sample_stamps and ns not in got),
        wall_s=wall, first_diff_stamp_ns=first)

"""The recorder node: raw subscriptions written to a crash-safe rosbag2 bag.

:class:`Recorder` subscribes with ``raw=True`` (the CDR bytes as they came off the wire, which
is what a rosbag2 file stores) and writes every message, stamped with the middleware's
reception time (ns since the epoch, as rosbag2 does), through :class:`hdforce.bag.BagWriter`
(flushed by time, so that a SIGKILL loses at most the last flush interval). Topics are given
with their type
(subscribed at once, before any publisher exists: no message of a run is missed), named only
(subscribed as soon as discovery shows them), or discovered (every topic of the graph except
``/rosout`` and ``/parameter_events``). Each topic is recorded with the QoS its publishers
offer (the project's QoS when no publisher is known yet). A volatile subscription matched
after its publisher started may miss the first samples (DDS late joiner): give the
recorder its topics before the graph starts.

Subscriptions are reliable when every known publisher is, keep last ``depth`` (default 1000:
one second of a 1 kHz topic waits in the middleware while the executor is busy), and have no
QoS event handlers (fewer entities in the executor's wait set). A subscription's callback takes
everything queued on its topic at once instead of one message per executor round.
"""

from __future__ import annotations

import importlib
import re
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

from hdforce import ros_common as common
from hdforce.bag import DEFAULT_FLUSH_INTERVAL, BagWriter, default_qos, known_type
from hdforce.errors import BagError

#: Topics never recorded unless named.
IGNORED_TOPICS: frozenset[str] = frozenset({"/rosout", "/parameter_events"})

JOINT_STATE = "sensor_msgs/msg/JointState"
CLOCK = "rosgraph_msgs/msg/Clock"

_GROUND_TRUTH_TYPES: dict[str, str] = {
    common.CLOCK_TOPIC: CLOCK,
    common.JOINT_TRUTH_TOPIC: JOINT_STATE,
    common.DRIVE_TRUTH_TOPIC: JOINT_STATE,
    common.DRIVE_PARTS_TOPIC: JOINT_STATE,
    common.CONSTRAINT_TORQUE_TOPIC: JOINT_STATE,
    common.CONSTRAINT_FORCE_TOPIC: "geometry_msgs/msg/Vector3Stamped",
    common.CONTACT_FORCE_TOPIC: "geometry_msgs/msg/WrenchStamped",
    common.END_EFFECTOR_TOPIC: "geometry_msgs/msg/PointStamped",
    common.STATUS_TOPIC: "diagnostic_msgs/msg/DiagnosticArray",
}

_MODULE_TOPIC = re.compile(r"^/([A-Za-z_][A-Za-z0-9_]*)/(motor_encoder|link_encoder|"
                           r"effort_command|telemetry)$")


def telemetry_topic(joint: str) -> str:
    """``/<joint>/telemetry`` (same as :func:`hdforce.nodes.joint_module.telemetry_topic`)."""
    return f"/{joint}/telemetry"


def run_topics(names: Sequence[str]) -> list[tuple[str, str]]:
    """Every topic of a run with joints ``names``, with its type name."""
    topics = list(_GROUND_TRUTH_TYPES.items())
    for j in names:
        topics += [(common.motor_encoder_topic(j), JOINT_STATE),
                   (common.link_encoder_topic(j), JOINT_STATE),
                   (common.effort_command_topic(j), JOINT_STATE),
                   (telemetry_topic(j), JOINT_STATE)]
    return topics


def run_topic_type(topic: str) -> str | None:
    """The type of a topic of the project's topic contract, None for another topic."""
    if topic in _GROUND_TRUTH_TYPES:
        return _GROUND_TRUTH_TYPES[topic]
    return JOINT_STATE if _MODULE_TOPIC.match(topic) else None


_classes: dict[str, Any] = {}


def message_class(msgtype: str) -> Any:
    """The rclpy message class of ``pkg/msg/Name``; BagError when it cannot be imported."""
    cls = _classes.get(msgtype)
    if cls is not None:
        return cls
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise BagError(f"message type {msgtype!r} is not of the form pkg/msg/Name")
    try:
        cls = getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError):
        raise BagError(f"message type {msgtype!r} is not installed for rclpy") from None
    _classes[msgtype] = cls
    return cls


# ---------------------------------------------------------------------------------------------
# QoS conversions (rclpy QoSProfile <-> rosbags Qos)


def _dur_to_qostime(d: Any) -> Any:
    from rosbags.interfaces import QosTime

    ns = int(getattr(d, "nanoseconds", 0))
    if ns >= 2**63 - 1 or ns < 0:  # "infinite" in rclpy
        return QosTime(0x7FFFFFFF, 0xFFFFFFFF)
    return QosTime(ns // common.NS_PER_S, ns % common.NS_PER_S)


def qos_to_rosbags(profile: QoSProfile) -> Any:
    """An rclpy QoS profile as a rosbags ``Qos``."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
    )

    return Qos(QosHistory(int(profile.history)), int(profile.depth),
               QosReliability(int(profile.reliability)), QosDurability(int(profile.durability)),
               _dur_to_qostime(profile.deadline), _dur_to_qostime(profile.lifespan),
               QosLiveliness(int(profile.liveliness)),
               _dur_to_qostime(profile.liveliness_lease_duration),
               bool(profile.avoid_ros_namespace_conventions))


def rosbags_to_qos(profiles: Sequence[Any], min_depth: int = 100) -> QoSProfile:
    """A QoS profile to publish a recorded topic with.

    The first offered profile's reliability and durability (they decide compatibility), and a
    history of at least ``min_depth`` (a deeper writer history only means fewer samples
    dropped before a slow reader acknowledged them).
    """
    if not profiles:
        profiles = default_qos()
    q = profiles[0]
    history = HistoryPolicy.KEEP_ALL if q.history.name == "KEEP_ALL" else HistoryPolicy.KEEP_LAST
    reliability = (ReliabilityPolicy.BEST_EFFORT if q.reliability.name == "BEST_EFFORT"
                   else ReliabilityPolicy.RELIABLE)
    durability = (DurabilityPolicy.TRANSIENT_LOCAL if q.durability.name == "TRANSIENT_LOCAL"
                  else DurabilityPolicy.VOLATILE)
    return QoSProfile(history=history, depth=max(min_depth, int(q.depth)),  # type: ignore[no-untyped-call]
                      reliability=reliability, durability=durability)


def _subscription_qos(offered: Sequence[QoSProfile], depth: int) -> QoSProfile:
    best_effort = any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in offered)
    transient = bool(offered) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(  # type: ignore[no-untyped-call]
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
        liveliness=LivelinessPolicy.AUTOMATIC)


# ---------------------------------------------------------------------------------------------


class Recorder(Node):  # type: ignore[misc]
    """Records topics to a bag (see the module docstring).

    Parameters
    ----------
    bag_path : Path or None
        Bag directory to create (must not exist); None subscribes without writing (the hook
        :meth:`on_message` still sees every message).
    storage : {"mcap", "sqlite3"}
    topics : sequence of (topic, type name)
        Subscribed at once.
    wanted : sequence of str
        Topics subscribed as soon as discovery shows their type.
    discover_all : bool
        Also record every other topic discovery shows (except :data:`IGNORED_TOPICS`).
    custom_data : mapping, optional
        The bag's ``custom_data``.
    depth : int
        Subscription queue depth.
    flush_interval : float
        Longest time (s) a received message stays in this process's memory.
    context : rclpy Context, optional
    """

    def __init__(self, bag_path: Path | None, storage: str = "mcap",
                 topics: Sequence[tuple[str, str]] = (), *, wanted: Sequence[str] = (),
                 discover_all: bool = False, custom_data: Mapping[str, str] | None = None,
                 depth: int = 1000, flush_interval: float = DEFAULT_FLUSH_INTERVAL,
                 context: Any = None, node_name: str = "hdforce_recorder") -> None:
        super().__init__(node_name, context=context, start_parameter_services=False)
        self.depth = int(depth)
        self.writer: BagWriter | None = None
        if bag_path is not None:
            self.writer = BagWriter(bag_path, storage, custom_data=custom_data,
                                    flush_interval=flush_interval)
        self.counts: dict[str, int] = {}
        self.messages = 0
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self._subs: dict[str, Any] = {}
        self.skipped: dict[str, str] = {}
        self.wanted = [t for t in wanted if t not in dict(topics)]
        self.discover_all = bool(discover_all)
        try:
            if self.writer is not None:
                with self.writer.deferred_metadata():
                    for topic, msgtype in topics:
                        self.add_topic(topic, msgtype)
            else:
                for topic, msgtype in topics:
                    self.add_topic(topic, msgtype)
        except BaseException:
            self.close()
            raise
        self._discovery_timer = None
        if self.wanted or self.discover_all:
            self._discovery_timer = self.create_timer(0.2, self.discover)
        self._flush_timer = None
        if self.writer is not None:
            self._flush_timer = self.create_timer(max(0.01, flush_interval / 2),
                                                  self.writer.maybe_flush)

    # -- topics

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Subscribe to ``topic`` (type ``msgtype``) and add it to the bag."""
        if topic in self._subs:
            return
        if not known_type(msgtype):
            raise BagError(f"topic {topic}: type {msgtype!r} is unknown to the ROS 2 Jazzy "
                           f"typestore")
        cls = message_class(msgtype)
        offered = [info.qos_profile for info in self.get_publishers_info_by_topic(topic)]
        qos = [qos_to_rosbags(p) for p in offered] or default_qos()
        if self.writer is not None:
            self.writer.add_topic(topic, msgtype, qos)

        try:
            callback: Any = self._callback(topic, cls)  # (data, message info)
            sub = self.create_subscription(
                cls, topic, callback, _subscription_qos(offered, self.depth),
                raw=True, event_callbacks=common.QUIET_SUBSCRIPTION)
        except Exception as exc:  # rclpy: invalid topic name, ...
            raise BagError(f"cannot subscribe to {topic!r}: "
                           f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
                           ) from None
        self._subs[topic] = sub
        self.counts.setdefault(topic, 0)

    def discover(self) -> None:
        """Subscribe to wanted (or, with ``discover_all``, any) topics discovery shows."""
        for topic, types in self.get_topic_names_and_types():
            if topic in self._subs or topic in self.skipped:
                continue
            if not (topic in self.wanted or (self.discover_all and topic not in IGNORED_TOPICS)):
                continue
            msgtype = types[0] if types else ""
            try:
                self.add_topic(topic, msgtype)
            except BagError as exc:
                if topic in self.wanted:
                    raise
                self.skipped[topic] = str(exc)
                self.get_logger().warning(f"not recording {topic}: {exc}")

    @property
    def missing(self) -> list[str]:
        """Wanted topics not (yet) subscribed."""
        return [t for t in self.wanted if t not in self._subs]

    @property
    def topics(self) -> list[str]:
        return list(self._subs)

    # -- messages

    def _callback(self, topic: str, cls: Any) -> Callable[[bytes], None]:
        def callback(data: bytes) -> None:
            # A one-argument callback: the events executor (hdforce.ros_common.make_executor)
            # fails on callbacks that take the message info. The executor hands over one
            # message per wake-up and subscription; take what else is queued right here
            # (~6 us a take, against ~100 us an executor round), with its info.
            self._on_raw(topic, data, time.time_ns())
            handle = self._subs[topic].handle
            while True:
                with handle:
                    taken = handle.take_message(cls, True)
                if taken is None:
                    return
                self._on_raw(topic, taken[0], received_ns(taken[1]))
        return callback

    def _on_raw(self, topic: str, data: bytes, now: int) -> None:
        # Log times increase in the order messages are written: the executor's message is
        # stamped on arrival in the callback, the ones drained after it by their reception
        # time, which can be earlier.
        if self.last_ns is not None and now <= self.last_ns:
            now = self.last_ns + 1
        if self.writer is not None:
            self.writer.write(topic, data, now)
        self.messages += 1
        self.counts[topic] += 1
        if self.first_ns is None:
            self.first_ns = now
        self.last_ns = now
        self.on_message(topic, data, now)

    def on_message(self, topic: str, data: bytes, timestamp_ns: int) -> None:
        """Hook called with every received message (after it is written)."""

    def set_custom_data(self, key: str, value: str) -> None:
        """Set a ``custom_data`` entry of the bag (no-op without a bag)."""
        if self.writer is not None:
            self.writer.set_custom_data(key, value)

    def close(self) -> None:
        """Close the bag (idempotent); the node stays alive until ``destroy_node``."""
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def received_ns(info: Any) -> int:
    """The reception time (ns since the epoch) of a message info; the wall clock without one."""
    try:
        return int(info["received_timestamp"]) or time.time_ns()
    except (TypeError, KeyError, ValueError):
        return time.time_ns()


def spin_recorder(recorder: Recorder, executor: Any, stop: Callable[[], bool],
                  timeout: float = 0.05) -> None:
    """Spin ``executor`` until ``stop()``."""
    while not stop():
        executor.spin_once(timeout_sec=timeout)

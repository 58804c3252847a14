"""The run monitor: records every topic of a run to a bag and collects the evaluation streams.

It subscribes with ``raw=True`` (the CDR bytes as they came off the wire, which is what a
rosbag2 file stores), writes each message to a rosbag2 bag through the ``rosbags`` writer, and
deserializes (with rclpy's own serialization) only what the metrics need: the ground truth, each
module's telemetry and the bridge's status. It is an *evaluation* node: nothing it reads ever goes
back to a controller.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, Vector3Stamped, WrenchStamped
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from hdforce.control_law import ModuleTelemetry
from hdforce.evaluation import RunRecord
from hdforce.nodes import common
from hdforce.nodes.joint_module import telemetry_topic

_TYPE_NAMES = {
    JointState: "sensor_msgs/msg/JointState",
    Clock: "rosgraph_msgs/msg/Clock",
    Vector3Stamped: "geometry_msgs/msg/Vector3Stamped",
    WrenchStamped: "geometry_msgs/msg/WrenchStamped",
    PointStamped: "geometry_msgs/msg/PointStamped",
    DiagnosticArray: "diagnostic_msgs/msg/DiagnosticArray",
}


def run_topics(names: Sequence[str]) -> list[tuple[str, Any]]:
    """Every topic of a run, with its message class."""
    topics: list[tuple[str, Any]] = [(common.CLOCK_TOPIC, Clock)]
    topics += [
        (common.JOINT_TRUTH_TOPIC, JointState),
        (common.DRIVE_TRUTH_TOPIC, JointState),
        (common.CONSTRAINT_TORQUE_TOPIC, JointState),
        (common.CONSTRAINT_FORCE_TOPIC, Vector3Stamped),
        (common.CONTACT_FORCE_TOPIC, WrenchStamped),
        (common.END_EFFECTOR_TOPIC, PointStamped),
        (common.STATUS_TOPIC, DiagnosticArray),
    ]
    for j in names:
        topics += [
            (common.motor_encoder_topic(j), JointState),
            (common.link_encoder_topic(j), JointState),
            (common.effort_command_topic(j), JointState),
            (telemetry_topic(j), JointState),
        ]
    return topics


class BagSink:
    """A rosbag2 writer (mcap or sqlite3) fed with serialized messages."""

    def __init__(self, path: Path, topics: Sequence[tuple[str, Any]], storage: str = "mcap"
                 ) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.path = path
        self.writer = Writer(path, version=9, storage_plugin=plugin)
        self.writer.open()
        store = get_typestore(Stores.ROS2_JAZZY)
        self.connections = {
            topic: self.writer.add_connection(topic, _TYPE_NAMES[cls], typestore=store)
            for topic, cls in topics}
        self.count = 0

    def write(self, topic: str, data: bytes, timestamp_ns: int) -> None:
        self.writer.write(self.connections[topic], timestamp_ns, data)
        self.count += 1

    def close(self) -> None:
        self.writer.close()


class RunMonitor(Node):  # type: ignore[misc]
    """Collects a run's evaluation streams and (optionally) records every topic to a bag.

    Parameters
    ----------
    names : sequence of str
        Joint names.
    bag_path : Path or None
        Where to write the bag (must not exist); None records nothing.
    storage : {"mcap", "sqlite3"}
    context : rclpy Context, optional
    """

    def __init__(self, names: Sequence[str], bag_path: Path | None = None,
                 storage: str = "mcap", *, context: Any = None,
                 node_name: str = "hdforce_run_monitor") -> None:
        super().__init__(node_name, context=context)
        self.names = tuple(names)
        self.topics = run_topics(self.names)
        self.bag = BagSink(bag_path, self.topics, storage) if bag_path is not None else None
        self.truth: dict[int, tuple[list[float], list[float]]] = {}
        self.force: dict[int, float] = {}
        self.drive: dict[int, list[float]] = {}
        self.telemetry: dict[str, dict[int, list[float]]] = {j: {} for j in self.names}
        self.status: dict[str, str] = {}
        self.last_clock_ns = -1
        self.first_wall: float | None = None
        self.last_wall: float | None = None
        self.messages = 0
        self._subs = [self._subscribe(topic, cls) for topic, cls in self.topics]

    def _subscribe(self, topic: str, cls: Any) -> Any:
        def callback(data: bytes) -> None:
            self._on_raw(topic, cls, data)
        return self.create_subscription(cls, topic, callback, common.RECORD_QOS, raw=True)

    def _on_raw(self, topic: str, cls: Any, data: bytes) -> None:
        now = time.time_ns()
        self.messages += 1
        if self.bag is not None:
            self.bag.write(topic, data, now)
        if topic == common.CLOCK_TOPIC:
            msg = deserialize_message(data, Clock)
            self.last_clock_ns = common.time_to_ns(msg.clock)
            wall = time.monotonic()
            if self.first_wall is None:
                self.first_wall = wall
            self.last_wall = wall
        elif topic == common.JOINT_TRUTH_TOPIC:
            js = deserialize_message(data, JointState)
            self.truth[common.stamp_ns(js)] = (list(js.position), list(js.effort))
        elif topic == common.CONSTRAINT_FORCE_TOPIC:
            v = deserialize_message(data, Vector3Stamped)
            self.force[common.time_to_ns(v.header.stamp)] = float(v.vector.x)
        elif topic == common.DRIVE_TRUTH_TOPIC:
            js = deserialize_message(data, JointState)
            self.drive[common.stamp_ns(js)] = list(js.effort)
        elif topic == common.STATUS_TOPIC:
            arr = deserialize_message(data, DiagnosticArray)
            for st in arr.status:
                for kv in st.values:
                    self.status[kv.key] = kv.value
        elif topic.endswith("/telemetry"):
            joint = topic.split("/")[1]
            js = deserialize_message(data, JointState)
            if joint in self.telemetry:
                self.telemetry[joint][common.stamp_ns(js)] = list(js.position)

    def close(self) -> None:
        if self.bag is not None:
            self.bag.close()
            self.bag = None

    @property
    def wall_span(self) -> float:
        if self.first_wall is None or self.last_wall is None:
            return math.nan
        return self.last_wall - self.first_wall

    def record(self) -> RunRecord:
        """The collected streams aligned on the ground-truth stamps."""
        stamps = sorted(self.truth)
        k = len(stamps)
        n = len(self.names)
        fields = ModuleTelemetry.field_names()
        i_tau = fields.index("tau_hat")
        t = np.array(stamps, dtype=np.int64) / common.NS_PER_S
        q = np.full((k, n), math.nan)
        tau = np.full((k, n), math.nan)
        f = np.full(k, math.nan)
        tau_hat = np.full((k, n), math.nan)
        motor = np.full((k, n), math.nan)
        tele = {j: np.full((k, len(fields)), math.nan) for j in self.names}
        for r, ns in enumerate(stamps):
            pos, eff = self.truth[ns]
            if len(pos) == n:
                q[r] = pos
            if len(eff) == n:
                tau[r] = eff
            f[r] = self.force.get(ns, math.nan)
            d = self.drive.get(ns)
            if d is not None and len(d) == n:
                motor[r] = d
            for c, j in enumerate(self.names):
                row = self.telemetry[j].get(ns)
                if row is not None and len(row) == len(fields):
                    tele[j][r] = row
                    tau_hat[r, c] = row[i_tau]
        return RunRecord(names=self.names, time=t, link_angle=q, joint_torque=tau,
                         constraint_force=f, tau_hat=tau_hat, motor_torque=motor,
                         telemetry=tele, telemetry_fields=fields)

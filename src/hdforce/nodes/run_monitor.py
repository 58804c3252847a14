"""The run monitor: records every topic of a run and collects the evaluation streams.

:class:`RunMonitor` is a :class:`hdforce.nodes.recorder.Recorder` of every topic of the run
(:func:`run_topics`, subscribed before the bridge starts) that also hands each message to a
:class:`RunStreams`. ``RunStreams`` is the pure collection of the evaluation streams: it
decodes only what the metrics need (the ground truth, each module's telemetry, the bridge's
status, ``/clock``; JointState with :mod:`hdforce.wire`, the rest with rclpy's own
serialization) and aligns them into a
:class:`hdforce.evaluation.RunRecord`. ``hdforce report`` feeds the same class from a bag, so a
report from the bag and the run's own metrics come from one code path. It is an *evaluation*
node: nothing it reads ever goes back to a controller.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock

from hdforce import ros_common as common
from hdforce.bag import encode_blob
from hdforce.control_law import ModuleTelemetry
from hdforce.evaluation import RunRecord
from hdforce.nodes.recorder import Recorder
from hdforce.nodes.recorder import run_topics as _run_topic_names
from hdforce.wire import decode_joint_state

#: custom_data keys of a run's bag (see :func:`run_custom_data`).
KEY_CONFIG_PATH = "hdforce.config_path"
KEY_CONFIG_YAML = "hdforce.config_yaml"
KEY_GAINS_YAML = "hdforce.gains_yaml"
KEY_BASELINE_PATH = "hdforce.baseline_path"
KEY_BASELINE_NPZ = "hdforce.baseline_npz_zlib_b64"
KEY_DURATION = "hdforce.duration_s"
KEY_MODE = "hdforce.mode"
KEY_FREE_SPACE = "hdforce.free_space"
KEY_IN_PROCESS = "hdforce.in_process"
KEY_LOOP = "hdforce.loop_json"
KEY_CALIBRATION_PATH = "hdforce.calibration_path"
KEY_FAULTS = "hdforce.faults_json"


def run_topics(names: Sequence[str]) -> list[tuple[str, str]]:
    """Every topic of a run with joints ``names``, with its type name."""
    return _run_topic_names(names)


def run_custom_data(opts: Any) -> dict[str, str]:
    """What a bag of a run stores so that ``report`` and ``replay --redrive`` need only it.

    Parameters
    ----------
    opts : hdforce.nodes.graph.RunOptions
        The run's options: the configuration file's text, the gains file's text and the
        free-space baseline file (zlib + base64) are embedded, with the duration and mode.
    """
    config = opts.config
    data = {
        KEY_CONFIG_PATH: str(config.path),
        KEY_DURATION: repr(float(opts.duration)),
        KEY_MODE: str(opts.mode),
        KEY_FREE_SPACE: str(bool(opts.free_space)).lower(),
        KEY_IN_PROCESS: str(bool(opts.in_process)).lower(),
    }
    if getattr(opts, "calibration_file", None) is not None:
        # the calibrated configuration itself (its nominal carries the calibration), so that
        # report and re-drive see what the modules ran with
        import yaml

        data[KEY_CONFIG_YAML] = yaml.safe_dump(config.raw, sort_keys=False)
        data[KEY_CALIBRATION_PATH] = str(opts.calibration_file)
    else:
        try:
            data[KEY_CONFIG_YAML] = Path(config.path).read_text()
        except OSError:
            pass
    if opts.gains_file is not None:
        data[KEY_GAINS_YAML] = Path(opts.gains_file).read_text()
    if opts.baseline_file is not None and not opts.free_space:
        data[KEY_BASELINE_PATH] = str(opts.baseline_file)
        data[KEY_BASELINE_NPZ] = encode_blob(Path(opts.baseline_file).read_bytes())
    return data


class RunStreams:
    """The evaluation streams of a run, fed message by message (from the wire or a bag).

    Parameters
    ----------
    names : sequence of str
        Joint names.
    """

    def __init__(self, names: Sequence[str]) -> None:
        self.names = tuple(names)
        self.truth: dict[int, tuple[list[float], list[float], list[float]]] = {}
        self.force: dict[int, float] = {}
        self.drive: dict[int, list[float]] = {}
        self.drive_parts: dict[int, list[float]] = {}
        self.telemetry: dict[str, dict[int, list[float]]] = {j: {} for j in self.names}
        self.status: dict[str, str] = {}
        #: Ground-truth samples that arrived a second time (the bridge publishes each once): a
        #: second simulator on the topics (another run on the same ROS domain); the first one
        #: is kept.
        self.conflicting_samples = 0
        self.last_clock_ns = -1
        #: Receive times (ns since the epoch) of the first and last /clock message.
        self.first_clock_wall_ns: int | None = None
        self.last_clock_wall_ns: int | None = None
        self._tele_topics = {f"/{j}/telemetry": j for j in self.names}

    def feed(self, topic: str, data: bytes, timestamp_ns: int) -> None:
        """One serialized message of ``topic`` received at ``timestamp_ns`` (ns since epoch)."""
        if topic == common.CLOCK_TOPIC:
            msg = deserialize_message(data, Clock)
            self.last_clock_ns = common.time_to_ns(msg.clock)
            if self.first_clock_wall_ns is None:
                self.first_clock_wall_ns = timestamp_ns
            self.last_clock_wall_ns = timestamp_ns
        elif topic == common.JOINT_TRUTH_TOPIC:
            js = decode_joint_state(data)
            if js.stamp_ns in self.truth:
                # the bridge publishes each sample's truth once: a second one is a second
                # simulator on the topic; the first is kept
                self.conflicting_samples += 1
            else:
                self.truth[js.stamp_ns] = (list(js.position), list(js.effort),
                                           list(js.velocity))
        elif topic == common.CONSTRAINT_FORCE_TOPIC:
            v = deserialize_message(data, Vector3Stamped)
            self.force[common.time_to_ns(v.header.stamp)] = float(v.vector.x)
        elif topic == common.DRIVE_TRUTH_TOPIC:
            js = decode_joint_state(data)
            self.drive[js.stamp_ns] = list(js.effort)
        elif topic == common.DRIVE_PARTS_TOPIC:
            js = decode_joint_state(data)
            self.drive_parts[js.stamp_ns] = list(js.position)
        elif topic == common.STATUS_TOPIC:
            arr = deserialize_message(data, DiagnosticArray)
            for st in arr.status:
                for kv in st.values:
                    self.status[kv.key] = kv.value
        elif topic in self._tele_topics:
            js = decode_joint_state(data)
            self.telemetry[self._tele_topics[topic]][js.stamp_ns] = list(js.position)

    @property
    def wall_span(self) -> float:
        """Wall seconds between the first and the last /clock message (NaN before two)."""
        if self.first_clock_wall_ns is None or self.last_clock_wall_ns is None:
            return math.nan
        return (self.last_clock_wall_ns - self.first_clock_wall_ns) / common.NS_PER_S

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
        qdot = np.full((k, n), math.nan)
        n_parts = len(common.DRIVE_PARTS)
        parts = np.full((k, n, n_parts), math.nan)
        tele = {j: np.full((k, len(fields)), math.nan) for j in self.names}
        for r, ns in enumerate(stamps):
            pos, eff, vel = self.truth[ns]
            if len(pos) == n:
                q[r] = pos
            if len(eff) == n:
                tau[r] = eff
            if len(vel) == n:
                qdot[r] = vel
            dp = self.drive_parts.get(ns)
            if dp is not None and len(dp) == n * n_parts:
                parts[r] = np.reshape(dp, (n, n_parts))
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
                         telemetry=tele, telemetry_fields=fields, link_velocity=qdot,
                         drive_parts=parts if self.drive_parts else None)


class RunMonitor(Recorder):
    """Collects a run's evaluation streams and (optionally) records every topic to a bag.

    Parameters
    ----------
    names : sequence of str
        Joint names.
    bag_path : Path or None
        Where to write the bag (must not exist); None records nothing.
    storage : {"mcap", "sqlite3"}
    context : rclpy Context, optional
    custom_data : mapping, optional
        The bag's ``custom_data`` (:func:`run_custom_data`).
    evaluation_only : bool
        Subscribe to (and record) only what the metrics need: ``/clock``, the ground truth and
        the telemetry, not the encoder and command streams (real-time runs on a small machine,
        where receiving every message of the 1 kHz loop starves the loop itself).
    """

    def __init__(self, names: Sequence[str], bag_path: Path | None = None,
                 storage: str = "mcap", *, context: Any = None,
                 node_name: str = "hdforce_run_monitor",
                 custom_data: dict[str, str] | None = None,
                 evaluation_only: bool = False) -> None:
        self.streams = RunStreams(names)
        self.names = tuple(names)
        topics = run_topics(self.names)
        if evaluation_only:
            topics = [(t, c) for t, c in topics if not t.endswith(
                ("/motor_encoder", "/link_encoder", "/effort_command"))]
        super().__init__(bag_path, storage, topics, custom_data=custom_data,
                         context=context, node_name=node_name)
        #: Messages recorded but left out of the evaluation (they do not decode).
        self.undecodable = 0

    def on_message(self, topic: str, data: bytes, timestamp_ns: int) -> None:
        try:
            self.streams.feed(topic, data, timestamp_ns)
        except Exception as exc:  # WireError, or rclpy's on bad CDR: recorded, not evaluated
            self.undecodable += 1
            self.get_logger().warning(
                f"{topic}: a message that does not decode ({type(exc).__name__}: {exc}); "
                f"recorded, left out of the evaluation [{self.undecodable} so far]",
                throttle_duration_sec=1.0)

    @property
    def status(self) -> dict[str, str]:
        return self.streams.status

    @property
    def last_clock_ns(self) -> int:
        return self.streams.last_clock_ns

    @property
    def wall_span(self) -> float:
        return self.streams.wall_span

    def set_loop(self, loop: dict[str, Any]) -> None:
        """Store the run's loop figures in the bag (``hdforce report`` reads them back)."""
        self.set_custom_data(KEY_LOOP, json.dumps(loop, default=str))

    def set_faults(self, faults: Sequence[dict[str, Any]]) -> None:
        """Store the run's faults in the bag (``hdforce report`` lists them as ``run`` did)."""
        self.set_custom_data(KEY_FAULTS, json.dumps(list(faults), default=str))

    def record(self) -> RunRecord:
        """The collected streams aligned on the ground-truth stamps."""
        return self.streams.record()

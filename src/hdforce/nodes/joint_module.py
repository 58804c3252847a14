"""The joint-module node: one module's local law on its own two encoder topics.

``JointModuleNode`` is a lifecycle node (rclpy.lifecycle) and a thin adapter around
:class:`hdforce.control_law.JointModuleLaw`:

* **configure** loads the configuration, the module's gains (``gains_file`` or a fresh synthesis)
  and, for a constrained run, the free-space baseline; it creates the subscriptions to
  ``/<joint>/motor_encoder`` and ``/<joint>/link_encoder`` (with ``rejoin`` also its brake
  state ``/<joint>/brake``; nothing else of the robot), the
  command publisher ``/<joint>/effort_command`` and the telemetry publisher ``/<joint>/telemetry``.
* **activate** resets the law's state; from then on every complete sample is answered.
* **deactivate** stops commanding (samples are ignored; the bridge's timeout puts the module into
  its safe state).

Pairing and rejection: the two encoder messages of one sample carry the same stamp (integer
nanoseconds). When both halves of stamp ``k`` are in, the law runs once and the command is
published with stamp ``k``. A repeated stamp (the bridge re-sends a sample while it waits) is
answered with the same command, without running the law again. A sample with a NaN/inf value, a
stamp older than the last one answered ("stamp going backwards"), or a half whose partner never
came (the other topic moved on to a newer stamp) is rejected and counted; for a rejected
non-finite sample the node answers with its *last* motor torque (its last safe state) and says
so in its log, and the law's state is not touched.

Link key: with the parameter ``link_key_file`` (the run's key), an encoder message without the
bridge's valid tag is rejected and counted (``unauthenticated``) before it touches any state,
and every command is tagged (:mod:`hdforce.link_auth`). The encoder
subscriptions keep 1000 messages and each callback drains its queue, so a foreign flood cannot
evict the real sample.

Rejoin: with the parameter ``rejoin`` (``hdforce-joint-module --rejoin``: a module restarted
in a running graph) the node follows its brake state on ``/<joint>/brake`` (latched, tagged by
the bridge) and starts held, on whatever stamp the running graph is at. While the bridge holds
the module braked its commands are ignored, so the node does not run its law (that would wind
up its integrators against a held rotor): it answers each sample with
:meth:`~hdforce.control_law.JointModuleLaw.resync` (every state restarted on the sample, the
command the holding torque τ̂/N). The brake state is followed by its stamp, not by when it
arrives: the sample r at which the brake is released (``/<joint>/enable`` at the bridge) is
answered held too, whether the release message comes before or after it, since the bridge
applies that answer at the release; the law runs on from sample r + 1: bumpless. A module started
without ``rejoin`` does not subscribe to its brake state (its law runs on every sample, so a
recorded run re-drives bit for bit even with a brake); enabling such a module after a brake
releases a wound-up law: restart it with ``--rejoin`` instead.

Telemetry (``/<joint>/telemetry``, sensor_msgs/JointState): ``name`` lists the fields of
:class:`hdforce.control_law.ModuleTelemetry` and ``position`` holds their values, stamped with
the sample.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import IntegerRange, ParameterDescriptor
from rclpy.lifecycle import Node as LifecycleNode
from rclpy.lifecycle import State, TransitionCallbackReturn
from sensor_msgs.msg import JointState

from hdforce.baseline import FreeSpaceBaseline
from hdforce.calibration import apply_calibration
from hdforce.config import Config, load_config
from hdforce.control_law import JointModuleLaw, ModuleCommand, ModuleSample, ModuleTelemetry
from hdforce.controller_gains import gains_for
from hdforce.cpu_parts import CpuParts
from hdforce.errors import HdforceError
from hdforce.gains import load_gains
from hdforce.link_auth import BOUND_QOS, LinkAuth, drain, read_key_file
from hdforce.ros_common import (
    CONTROL_QOS,
    LATCHED_QOS,
    NS_PER_S,
    QUIET_PUBLISHER,
    QUIET_SUBSCRIPTION,
    TRUTH_QOS,
    brake_topic,
    effort_command_topic,
    link_encoder_topic,
    motor_encoder_topic,
    stamp_ns,
)
from hdforce.wire import JointStateFields, JointStateTemplate, WireError

#: The parts of a module's work per sample (hdforce.cpu_parts): the executor between callbacks,
#: taking and pairing the encoder halves, the law, publishing the command and telemetry.
MODULE_PARTS = ("executor", "take", "law", "publish")


def telemetry_topic(joint: str) -> str:
    """``/<joint>/telemetry``: the module's estimates, reference, errors and RBF outputs."""
    return f"/{joint}/telemetry"


@dataclass
class RejectCounters:
    """Samples the node refused, per reason."""

    non_finite: int = 0
    backwards: int = 0
    missing_partner: int = 0
    wrong_joint: int = 0
    repeated: int = 0
    law_errors: int = 0
    unauthenticated: int = 0
    malformed: int = 0

    def total(self) -> int:
        return (self.non_finite + self.backwards + self.missing_partner + self.wrong_joint
                + self.unauthenticated + self.malformed)


class JointModuleNode(LifecycleNode):  # type: ignore[misc]
    """Lifecycle node of one joint module (see the module docstring).

    Parameters
    ----------
    joint : str
        The module's name (also the default node name ``<joint>_module``).
    config_path : str
        Configuration file.
    gains_file, baseline_file : str
        Optional paths ('' for none).
    free_space : bool
        Run without force control (the free-space run that records the baseline).
    context : rclpy Context, optional
    parameter_overrides : list, optional
        Passed to the node (tests).
    """

    def __init__(self, joint: str = "", config_path: str = "", gains_file: str = "",
                 baseline_file: str = "", free_space: bool = False, *,
                 node_name: str | None = None, context: Any = None, **kwargs: Any) -> None:
        super().__init__(node_name or (f"{joint}_module" if joint else "joint_module"),
                         context=context, **kwargs)
        self.declare_parameter("joint", joint, ParameterDescriptor(
            description="Name of this module (its topics live under /<joint>/)",
            read_only=True))
        self.declare_parameter("config", config_path, ParameterDescriptor(
            description="Path of the hdforce configuration YAML", read_only=True))
        self.declare_parameter("gains_file", gains_file, ParameterDescriptor(
            description="Gains YAML from `hdforce gains`; empty: synthesize at configure"))
        self.declare_parameter("baseline_file", baseline_file, ParameterDescriptor(
            description="Free-space baseline (.npz) of eq. 15; required when constrained"))
        self.declare_parameter("free_space", free_space, ParameterDescriptor(
            description="No force control (the free-space run that records the baseline)"))
        self.declare_parameter("telemetry_decimation", 1, ParameterDescriptor(
            description="Publish telemetry for the samples whose index is a multiple of N "
                        "(0: never)",
            integer_range=[IntegerRange(from_value=0, to_value=1000, step=1)]))
        self.declare_parameter("calibration_file", "", ParameterDescriptor(
            description="`hdforce identify` output overlaid on the nominal parameters "
                        "(empty: the data sheet)", read_only=True))
        self.declare_parameter("link_key_file", "", ParameterDescriptor(
            description="The run's link key (hex, owner-only file): encoder samples must carry "
                        "the bridge's tag and commands are tagged; empty: no authentication"))
        self.declare_parameter("cpu_parts", False, ParameterDescriptor(
            description="Measure the thread CPU time of take, law and publish per sample "
                        "(hdforce.cpu_parts; in the summary line; 2.5 us per reading)",
            read_only=True))
        self.declare_parameter("rejoin", False, ParameterDescriptor(
            description="Join a running graph: hold (bumpless) until the bridge releases the "
                        "module's brake", read_only=True))
        self.config: Config | None = None
        self.law: JointModuleLaw | None = None
        self.joint = joint
        self.counters = RejectCounters()
        self.answered = 0
        self._period = 0.001
        self._period_ns = 1_000_000
        self._motor: tuple[int, float, float] | None = None
        self._link: tuple[int, float, float] | None = None
        self._last_ns = -1
        self._last_cmd_msg: bytes | None = None
        self._last_torque = 0.0
        self._cmd_tpl: JointStateTemplate | None = None
        self._tele_tpl: JointStateTemplate | None = None
        self._tele_every = 1
        self._active = False
        self._subs: list[Any] = []
        self._cmd_pub: Any = None
        self._tele_pub: Any = None
        self.last_error = ""
        self._auth: LinkAuth | None = None
        self._auth_log = -math.inf
        self._topics = ("", "", "")
        self._hold = False
        self._release_ns = -1
        self.held_samples = 0
        #: times the law switched its element to or from the held link's tracker (contact)
        self.contact_switches = 0
        self._in_contact = False
        self.cpu = CpuParts(MODULE_PARTS, enabled=bool(self.get_parameter("cpu_parts").value))

    # ------------------------------------------------------------------------- lifecycle

    def on_configure(self, state: State) -> TransitionCallbackReturn:
        try:
            self._configure()
        except (HdforceError, KeyError, ValueError, OSError) as exc:
            self.last_error = str(exc).strip("'\"")
            self.get_logger().error(f"configure failed: {self.last_error}")
            return TransitionCallbackReturn.FAILURE
        except Exception as exc:  # a bug or an unexpected input: still one line, still FAILURE
            self.last_error = f"{type(exc).__name__}: {exc}"
            self.get_logger().error(f"configure failed: {self.last_error}")
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def _configure(self) -> None:
        joint = str(self.get_parameter("joint").value)
        path = str(self.get_parameter("config").value)
        if not joint:
            raise ValueError("parameter 'joint' is empty")
        if not path:
            raise ValueError("parameter 'config' is empty")
        # A module knows its nominal data, the task and its own gains: never the plant.
        config = load_config(path)
        cal_path = str(self.get_parameter("calibration_file").value)
        if cal_path:
            config = apply_calibration(config, cal_path)
        config = config.controller_view()
        if joint not in config.joint_names:
            raise ValueError(f"{path}: unknown joint {joint!r}; known: "
                             f"{', '.join(config.joint_names)}")
        gains_path = str(self.get_parameter("gains_file").value)
        gains = load_gains(gains_path, config) if gains_path else gains_for(config)
        free_space = bool(self.get_parameter("free_space").value)
        baseline = None
        if config.constraint.active and not free_space:
            bpath = str(self.get_parameter("baseline_file").value)
            if not bpath:
                raise ValueError("a constrained run needs parameter 'baseline_file' (the "
                                 "free-space baseline of eq. 15; `hdforce calibrate` makes it)")
            baseline = FreeSpaceBaseline.load(Path(bpath))
            baseline.check(config.joint_names)
        self.config = config
        self.joint = joint
        key_path = str(self.get_parameter("link_key_file").value)
        self._auth = LinkAuth(read_key_file(key_path)) if key_path else None
        self.law = JointModuleLaw(config, joint, gains, baseline)
        self._in_contact = False
        self._period = config.simulation.control_period
        self._period_ns = max(1, round(self._period * NS_PER_S))
        self._tele_every = int(self.get_parameter("telemetry_decimation").value)
        self._topics = (motor_encoder_topic(joint), link_encoder_topic(joint),
                        effort_command_topic(joint))
        # BOUND_QOS, not SENSOR_QOS (depth 1): a foreign flood must not evict the real sample.
        # raw=True: the CDR bytes, read by hdforce.wire (a third of the cost of a message
        # object at 1 kHz).
        self._subs = [
            self.create_subscription(JointState, motor_encoder_topic(joint), self._on_motor,
                                     BOUND_QOS, event_callbacks=QUIET_SUBSCRIPTION, raw=True),
            self.create_subscription(JointState, link_encoder_topic(joint), self._on_link,
                                     BOUND_QOS, event_callbacks=QUIET_SUBSCRIPTION, raw=True),
        ]
        if self.get_parameter("rejoin").value:
            self._subs.append(self.create_subscription(
                JointState, brake_topic(joint), self._on_brake, LATCHED_QOS,
                event_callbacks=QUIET_SUBSCRIPTION))
        # No default QoS event handlers: they sit in every wait set and cost a third of the
        # executor's time at 1 kHz (measured by the bridge's author).
        self._cmd_pub = self.create_lifecycle_publisher(
            JointState, effort_command_topic(joint), CONTROL_QOS,
            event_callbacks=QUIET_PUBLISHER)
        self._tele_pub = self.create_lifecycle_publisher(
            JointState, telemetry_topic(joint), TRUTH_QOS, event_callbacks=QUIET_PUBLISHER)
        tagged = self._auth is not None
        self._cmd_tpl = JointStateTemplate([joint], n_effort=1, tagged=tagged)
        tele_names = list(ModuleTelemetry.field_names())
        self._tele_tpl = JointStateTemplate(tele_names, n_position=len(tele_names))
        self.get_logger().info(
            f"configured {joint}: law {config.controller.law}, gamma {gains.gamma:.3f}, "
            f"force control {'on' if self.law.force_control else 'off'}")

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        if self.law is not None:
            self.law.reset()
        self._motor = self._link = None
        self._last_ns = -1
        self._last_cmd_msg = None
        self._last_torque = 0.0
        self._hold = bool(self.get_parameter("rejoin").value)
        self._release_ns = -1
        self._active = True
        self.cpu.reset()
        return super().on_activate(state)  # type: ignore[no-any-return]

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        self._active = False
        self.get_logger().info(self.summary())
        return super().on_deactivate(state)  # type: ignore[no-any-return]

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        if self._cmd_pub is not None:
            self.destroy_publisher(self._cmd_pub)
        if self._tele_pub is not None:
            self.destroy_publisher(self._tele_pub)
        self._cmd_pub = self._tele_pub = None
        self.law = None
        self.config = None
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        self._active = False
        return TransitionCallbackReturn.SUCCESS

    def summary(self) -> str:
        c = self.counters
        return (f"{self.joint}: answered {self.answered} samples; rejected non-finite "
                f"{c.non_finite}, backwards {c.backwards}, missing partner "
                f"{c.missing_partner}, wrong joint {c.wrong_joint}, unauthenticated "
                f"{c.unauthenticated}, malformed {c.malformed}; repeated {c.repeated}; held "
                f"{self.held_samples}"
                + (f"; contact switches {self.contact_switches}"
                   f"{' (in contact)' if self._in_contact else ''}"
                   if self.law is not None and self.law.in_contact is not None else "")
                + (f"; cpu parts (us per sample): {self.cpu.json(self.answered)}"
                   if self.cpu.enabled else ""))

    # ------------------------------------------------------------------------- samples

    def _read(self, msg: JointStateFields) -> tuple[int, float, float] | None:
        if len(msg.names) != 1 or msg.names[0] != self.joint:
            self.counters.wrong_joint += 1
            self.get_logger().warning(
                f"rejected encoder message for joint {list(msg.names)} on {self.joint}'s topic",
                throttle_duration_sec=1.0)
            return None
        pos = msg.position[0] if len(msg.position) == 1 else math.nan
        vel = msg.velocity[0] if len(msg.velocity) == 1 else math.nan
        return msg.stamp_ns, float(pos), float(vel)

    def _on_motor(self, msg: bytes | JointState) -> None:
        before = self.counters.total()
        self._on_half(msg, motor=True)
        if self.counters.total() != before and self._subs:
            # a rejected message: take the rest of the queue in one go, so that a flood cannot
            # outrun the executor and evict the bridge's sample
            drain(self._subs[0], self._on_motor_drained)

    def _on_link(self, msg: bytes | JointState) -> None:
        before = self.counters.total()
        self._on_half(msg, motor=False)
        if self.counters.total() != before and self._subs:
            drain(self._subs[1], self._on_link_drained)

    def _on_motor_drained(self, msg: bytes | JointState) -> None:
        self._on_half(msg, motor=True)

    def _on_link_drained(self, msg: bytes | JointState) -> None:
        self._on_half(msg, motor=False)

    def _on_half(self, raw: bytes | JointState, motor: bool) -> None:
        """Store one encoder half (its CDR bytes, or a message object in tests); a newer half
        while the other side still waits on an older stamp means that older sample lost its
        partner."""
        if not self._active:
            return
        outer = self.cpu.switch("take")
        try:
            self._take_half(raw, motor)
        finally:
            self.cpu.switch(outer)

    def _take_half(self, raw: bytes | JointState, motor: bool) -> None:
        try:
            msg = JointStateFields.of(raw)
        except WireError as exc:
            self.counters.malformed += 1
            self.get_logger().warning(
                f"{self._topics[0] if motor else self._topics[1]}: rejected a message: {exc}",
                throttle_duration_sec=1.0)
            return
        if self._auth is not None and not self._auth.verify_fields(
                msg, self._topics[0] if motor else self._topics[1]):
            self.counters.unauthenticated += 1
            now = time.monotonic()
            if now - self._auth_log >= 1.0:  # cheaper than rclpy's throttle under a flood
                self._auth_log = now
                self.get_logger().warning(
                    f"{self.joint}: rejected an encoder message without the bridge's tag "
                    f"[{self.counters.unauthenticated} so far]")
            return
        half = self._read(msg)
        if half is None:
            return
        mine, other = (self._motor, self._link) if motor else (self._link, self._motor)
        if mine is not None and other is not None and half[0] > mine[0] > other[0]:
            self._missing()
        if motor:
            self._motor = half
        else:
            self._link = half
        self._try_pair()

    def _on_brake(self, msg: JointState) -> None:
        """The bridge's brake state of this module: engaged -> hold; released at stamp r ->
        the law runs from sample r on."""
        if self._auth is not None and not self._auth.verify(msg, brake_topic(self.joint)):
            self.counters.unauthenticated += 1
            return
        if list(msg.name) != [self.joint] or len(msg.position) != 1 or \
                not math.isfinite(msg.position[0]):
            self.counters.wrong_joint += 1
            return
        engaged = msg.position[0] != 0.0
        if engaged != self._hold:
            self.get_logger().warning(
                f"{self.joint}: brake {'engaged' if engaged else 'released'} at "
                f"{stamp_ns(msg)} ns: {'holding' if engaged else 'running the law'}")
        self._hold = engaged
        if not engaged:
            self._release_ns = stamp_ns(msg)

    def _missing(self) -> None:
        self.counters.missing_partner += 1
        self.get_logger().warning(f"{self.joint}: a sample lost its partner encoder message",
                                  throttle_duration_sec=1.0)

    def _try_pair(self) -> None:
        m, lk = self._motor, self._link
        if m is None or lk is None or m[0] != lk[0]:
            return
        ns = m[0]
        if ns == self._last_ns:
            # The bridge re-sent the sample it waits on: same answer, no second law step.
            self.counters.repeated += 1
            if self._last_cmd_msg is not None:
                self._cmd_pub.publish(self._last_cmd_msg)
            return
        if ns < self._last_ns:
            self.counters.backwards += 1
            self.get_logger().warning(
                f"{self.joint}: rejected a sample stamped {ns} ns, older than {self._last_ns} ns",
                throttle_duration_sec=1.0)
            return
        sample = ModuleSample(stamp=ns / NS_PER_S, motor_angle=m[1], motor_velocity=m[2],
                              link_angle=lk[1], link_velocity=lk[2])
        self._last_ns = ns
        if not sample.is_finite():
            self.counters.non_finite += 1
            self.get_logger().warning(
                f"{self.joint}: rejected a non-finite sample at {ns} ns; holding the last "
                f"motor torque {self._last_torque:.6g} N·m", throttle_duration_sec=1.0)
            self._publish_command(ns, self._last_torque)
            return
        assert self.law is not None
        try:
            # by stamp, not by arrival: the brake state may overtake a lagging module's
            # queued samples. The bridge applies the answer to the release sample r itself,
            # so sample r is answered held too and the law runs from r + 1 on.
            outer = self.cpu.switch("law")
            try:
                if self._hold or ns <= self._release_ns:
                    self.held_samples += 1
                    cmd = self.law.resync(sample, self._period)
                else:
                    cmd = self.law.update(sample, self._period)
            finally:
                self.cpu.switch(outer)
        except (ValueError, ArithmeticError) as exc:
            # e.g. a reference that cannot reach the surface: hold the last safe torque
            self.counters.law_errors += 1
            self.get_logger().error(
                f"{self.joint}: the law failed at {ns} ns ({exc}); holding the last motor "
                f"torque {self._last_torque:.6g} N·m", throttle_duration_sec=1.0)
            self._publish_command(ns, self._last_torque)
            return
        in_contact = self.law.in_contact
        if in_contact is not None and in_contact != self._in_contact:
            self._contact_changed(ns, in_contact)
        outer = self.cpu.switch("publish")
        try:
            self._publish_command(ns, cmd.motor_torque)
            self._last_torque = cmd.motor_torque
            self.answered += 1
            if self._tele_every and (ns // self._period_ns) % self._tele_every == 0:
                self._publish_telemetry(ns, cmd)
        finally:
            self.cpu.switch(outer)

    def _contact_changed(self, ns: int, in_contact: bool) -> None:
        """Log the law's switch of its hysteresis element to or from the held link's tracker
        (``controller.estimator.held_tracker_hz``, :func:`hdforce.control_law.contact_update`)."""
        self._in_contact = in_contact
        self.contact_switches += 1
        est = self.config.controller.estimator if self.config is not None else None
        hz = (est.held_tracker_hz if in_contact else est.hysteresis_tracker_hz) \
            if est is not None else math.nan
        what = "in contact" if in_contact else "out of contact"
        self.get_logger().info(
            f"{self.joint}: {what} at {ns / NS_PER_S:.3f} s; the hysteresis element follows "
            f"the {hz:g} Hz link tracker", throttle_duration_sec=1.0)

    def _publish_command(self, ns: int, torque: float) -> None:
        tpl = self._cmd_tpl
        assert tpl is not None
        effort = (torque,)
        tag = None
        if self._auth is not None:
            sec, nanosec = divmod(ns, NS_PER_S)
            tag = self._auth.tag_fields(self._topics[2], sec, nanosec, tpl.names, (), (),
                                        effort)
        data = tpl.fill(ns, effort=effort, tag=tag)
        self._last_cmd_msg = data
        self._cmd_pub.publish(data)

    def _publish_telemetry(self, ns: int, cmd: ModuleCommand) -> None:
        tpl = self._tele_tpl
        assert tpl is not None
        self._tele_pub.publish(tpl.fill(ns, position=cmd.telemetry.values()))

"""The simulation bridge: one :class:`~hdforce_sim.physics.Physics` behind the topic contract.

The node is thin (message <-> numpy conversion and scheduling; the physics is ``Physics``); it
runs in-process or as ``hdforce-sim-bridge`` (:mod:`hdforce_sim.bridge_main`).

Topics (docs/design.md §2; names from :mod:`hdforce.ros_common`)
----------------------------------------------------------
Per joint module ``<joint>`` it publishes ``/<joint>/motor_encoder`` and
``/<joint>/link_encoder`` (JointState: the angle in ``position``, no effort, no velocity unless
``encoders.publish_velocity``; one ``header.stamp`` per sample) and takes
``/<joint>/effort_command`` (``effort[0]``, stamped with the sample it answers). For evaluation
only: ``/clock`` and the ground truth ``/sim/*`` (joint and drive truth, torque parts,
constraint torque and force, contact force, end effector; stamped with the sample, when
``publish_ground_truth``; both every ``truth_decimation`` samples) and ``/sim/status`` (the
counters every 0.5 s, WARN after a rejection or a brake). Fields: docs/design.md §2 and
:mod:`hdforce.ros_common`.

Modes
-----
``lockstep`` (deterministic)
    Publish sample k (+ ``/clock`` + ground truth), wait - spinning, never blocking a callback -
    until every module's command stamped k has arrived, apply them, step the physics one control
    period to k+1. The current sample is republished every 50 ms while waiting (a subscriber may
    not be matched yet); a repeated stamp gets the same answer, counted as a duplicate.
``realtime``
    After a warm-up of ``warmup_cycles`` samples in lockstep (:mod:`hdforce_sim.realtime`), a
    wall-clock timer steps the physics at the control period (catching up at most 5 periods
    per tick; further lag is dropped and counted as ``overruns``) and applies the latest command
    held from each module. ``late`` counts commands whose stamp is older than the latest sample;
    ``missing`` counts, at every step, the modules with no command for the sample being left.

Safe state
----------
A module whose command does not come within ``command_timeout`` wall seconds
(``startup_timeout`` for the first sample in lockstep, and until the first command in real
time) goes to the safe state: its brake engages (``Physics.set_brake(i, True)``: the rotor is held
at its angle, the link stays on the harmonic drive's spring), its motor torque is set to 0, and
the bridge goes on without it - never a hang. In real time the same happens to a module
whose held command answers a sample older than ``max_command_age`` (simulation s, default
20 ms): a controller acting on stale samples destabilizes the drive, so stale commands are a
fault too; logged and counted (``timeouts``, the joint listed in ``safe_state``). A later
command releases nothing (``ignored_braked``): only ``/<joint>/enable`` does, while the module
answers again (:mod:`hdforce_sim.rejoin`; latched brake state on ``/<joint>/brake``). In
lockstep an enable request for a module that is not answering yet holds the simulation at the
current sample (at most ``enable_hold`` wall seconds) and releases the module at its first
answer, so that where a restarted module rejoins does not depend on how long its process took
to start.

Bad input
---------
A command is rejected (logged at most once per 2 s per joint and reason, counted per reason in
``rejected_<reason>``) when its ``name`` is not ``[<joint>]`` of its topic (``wrong_joint``),
its ``effort`` does not hold exactly one value (``bad_length``), the value is NaN or infinite
(``non_finite``), it lacks the valid tag of the run's link key when the bridge has one
(``unauthenticated``; :mod:`hdforce.link_auth`), or its stamp is stale
(lockstep: not the awaited sample's, nor a repeat of an answer already received; real time:
older than the command held, hence never older than the one applied last) or in real time
newer than the latest sample (``future``). Accepted efforts saturate at the module's
``motor_torque_limit`` (counted in ``saturated``). The run goes on.

Parameters
----------
``mode`` (lockstep|realtime), ``duration`` (simulation s, 0 = forever), ``command_timeout``,
``startup_timeout`` and ``enable_hold`` (wall s), ``publish_ground_truth``, ``config`` (path,
when no Config is given), ``link_key_file`` (empty: no authentication), ``physics_dt``,
``control_period`` (s; 0 = from the configuration), ``warmup_cycles`` (real time: samples
stepped in lockstep before the wall clock starts). Every accepted command's latency (its
arrival minus its sample's publication, wall clock) is summarized in ``/sim/status``
(``latency_p50_us``, ``_p99_us``, ``_max_us``, ``latency_histogram``).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, Vector3Stamped, WrenchStamped
from rcl_interfaces.msg import IntegerRange, ParameterDescriptor, ParameterType
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from hdforce import ros_common as common
from hdforce.config import Config, load_config
from hdforce.cpu_parts import CpuParts
from hdforce.errors import ConfigError, SimulationError
from hdforce.link_auth import BOUND_QOS, LinkAuth, drain, read_key_file
from hdforce.wire import JointStateFields, JointStateTemplate, WireError
from hdforce_sim.physics import Physics
from hdforce_sim.realtime import LatencyLog, RealtimeControl
from hdforce_sim.rejoin import RejoinControl

MODES = ("lockstep", "realtime")
#: Wall seconds between republications of an unanswered sample (lockstep).
REPUBLISH_PERIOD = 0.05
#: Wall seconds between two log lines of one (joint, reason).
LOG_THROTTLE = 2.0
#: Lockstep with every module braked: most steps per watchdog tick (keeps signals responsive).
MAX_FREE_STEPS = 200

#: The parts of the bridge's work per cycle (hdforce.cpu_parts): the executor between callbacks,
#: taking the commands, stepping the physics, publishing the sample (and the ground truth), and
#: the wall-clock/lockstep timers' own bookkeeping.
BRIDGE_PARTS = ("executor", "take", "physics", "publish", "timers")

REJECT_REASONS = ("wrong_joint", "bad_length", "non_finite", "stale", "future",
                  "unauthenticated", "malformed")


def _param_error(name: str, problem: str) -> ConfigError:
    return ConfigError("parameter", name, problem)


class SimBridgeNode(Node):
    """The MuJoCo simulation bridge node.

    Parameters
    ----------
    config : Config or None
        The configuration; None loads the file named by the ``config`` parameter.
    mode : {"lockstep", "realtime"}, optional
        Overrides the ``mode`` parameter.
    context : rclpy Context, optional
        The context to create the node in (default: the global one).
    node_name : str
    constrained : bool
        Passed to ``Physics`` (False: free space, for a free-space baseline).
    seed : int, optional
        Encoder-noise seed passed to ``Physics`` (None: the configuration's).
    parameter_overrides : sequence of Parameter, optional
        Initial values of the node's parameters (win over ``--ros-args``).
    parameter_services : bool
        Start rclpy's parameter services (default False: six services fewer in every wait set
        of the 1 kHz loop; parameters still come from overrides, ``-p`` and params files).
    **params
        Shorthand overrides: ``duration=2.0`` is ``Parameter("duration", value=2.0)``.

    Raises
    ------
    ConfigError
        A bad configuration file or parameter (one-line message).

    Attributes
    ----------
    physics : Physics
    names : tuple of str
    counters : dict of str to int
    safe_state : list of str
        Joints in the safe state, in the order they went there.
    finished : bool
        True once ``duration`` is reached (the bridge no longer steps).
    failure : str or None
        The one-line reason when the physics diverged (the bridge then stops, finished).
    """

    def __init__(self, config: Config | None = None, *, mode: str | None = None,
                 context: Context | None = None, node_name: str = "sim_bridge",
                 constrained: bool = True, seed: int | None = None,
                 parameter_overrides: Sequence[Parameter] | None = None,
                 parameter_services: bool = False, link_key: bytes | None = None,
                 **params: Any) -> None:
        overrides = list(parameter_overrides or [])
        if mode is not None:
            params["mode"] = mode
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        super().__init__(node_name, context=context, parameter_overrides=overrides,
                         start_parameter_services=parameter_services)
        try:
            self._setup(config, constrained, seed, link_key)
        except Exception:
            self.destroy_node()
            raise

    # -----------------------------------------------------------------------------------------
    # Setup

    def _declare(self, name: str, default: Any, description: str,
                 ptype: int, fmin: float | None = None) -> Any:
        desc = ParameterDescriptor(name=name, type=ptype, description=description)
        if ptype == ParameterType.PARAMETER_DOUBLE:
            # Accept `-p duration:=2` (an integer) as well; the range is checked below so that a
            # bad value gives a one-line ConfigError.
            desc.type = ParameterType.PARAMETER_NOT_SET
            desc.dynamic_typing = True
            if fmin is not None:
                desc.additional_constraints = f">= {fmin:g}"
        value = self.declare_parameter(name, default, desc).value
        if ptype == ParameterType.PARAMETER_DOUBLE:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise _param_error(name, f"must be a number, got {value!r}")
            value = float(value)
            if not math.isfinite(value):
                raise _param_error(name, f"must be finite, got {value}")
            if fmin is not None and value < fmin:
                raise _param_error(name, f"must be >= {fmin:g}, got {value:g}")
        elif ptype == ParameterType.PARAMETER_BOOL and not isinstance(value, bool):
            raise _param_error(name, f"must be true or false, got {value!r}")
        elif ptype == ParameterType.PARAMETER_STRING and not isinstance(value, str):
            raise _param_error(name, f"must be a string, got {value!r}")
        return value

    def _declare_int(self, name: str, default: int, description: str, lo: int,
                     hi: int) -> int:
        """An integer parameter in [lo, hi]; a bad value is a one-line ConfigError."""
        value = self.declare_parameter(name, default, ParameterDescriptor(
            name=name, type=ParameterType.PARAMETER_INTEGER, description=description,
            integer_range=[IntegerRange(from_value=lo, to_value=hi, step=1)])).value
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise _param_error(name, f"must be an integer in [{lo}, {hi}], got {value!r}")
        return value

    def _setup(self, config: Config | None, constrained: bool, seed: int | None,
               link_key: bytes | None = None) -> None:
        D, S, B = (ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_STRING,
                   ParameterType.PARAMETER_BOOL)
        path = self._declare("config", config.path if config is not None else "",
                             "configuration file (used when none is given in-process)", S)
        mode = self._declare("mode", "lockstep", "lockstep (deterministic) or realtime", S)
        if mode not in MODES:
            raise _param_error("mode", f"must be one of {', '.join(MODES)}; got {mode!r}")
        self.mode: str = mode
        if config is None:
            if not path:
                raise _param_error("config", "is required (pass --config PATH or "
                                             "-p config:=PATH)")
            config = load_config(path)
        self.duration: float = self._declare(
            "duration", 0.0, "simulation seconds to run; 0 = forever", D, 0.0)
        self.command_timeout: float = self._declare(
            "command_timeout", config.simulation.command_timeout,
            "wall seconds to wait for a module's command before its safe state", D, 1e-6)
        self.startup_timeout: float = self._declare(
            "startup_timeout", max(5.0, config.simulation.command_timeout),
            "wall seconds to wait for the first command of every module", D, 1e-6)
        self.enable_hold: float = self._declare(
            "enable_hold", 30.0, "lockstep: wall seconds the simulation holds at the sample of "
            "an enable request for a braked module that is not answering yet, releasing it at "
            "its first answer (0: refuse and step on, as in real time)", D, 0.0)
        self.publish_ground_truth: bool = self._declare(
            "publish_ground_truth", True, "publish /sim/* ground truth", B)
        warmup = self._declare_int(
            "warmup_cycles", 100, "real time: samples stepped in lockstep (every module "
            "answered) before the wall clock starts", 0, 100000)
        self.truth_decimation: int = self._declare_int(
            "truth_decimation", 1, "publish /sim/* ground truth and /clock every N samples "
            "(real-time runs on a small machine, identification: less load on the bridge "
            "and the recorder)", 1, 1000)
        max_age = self._declare(
            "max_command_age", 0.02, "real time: a module whose held command answers a sample "
            "older than this (simulation s) goes to the safe state; 0 = never",
            ParameterType.PARAMETER_DOUBLE, 0.0)
        self.max_command_age_ns: int = common.seconds_to_ns(max_age)
        key_file = self._declare(
            "link_key_file", "", "the run's link key (hex, owner-only file): commands must "
            "carry their module's tag and encoder samples are tagged; empty: none", S)
        if link_key is None and key_file:
            link_key = read_key_file(key_file)
        self.auth: LinkAuth | None = LinkAuth(link_key) if link_key is not None else None
        self.cpu = CpuParts(BRIDGE_PARTS, enabled=self._declare(
            "cpu_parts", False, "measure the thread CPU time of take, physics, publish and the "
            "timers per cycle (hdforce.cpu_parts; in the final /sim/status)", B))
        self.wait_for_recorder: bool = self._declare(
            "wait_for_recorder", False, "before the first sample, wait (up to startup_timeout) "
            "until a recorder subscribes to every published topic", B)
        self.recorder_takes_loop: bool = self._declare(
            "recorder_takes_loop", True, "with wait_for_recorder: the recorder subscribes to "
            "the encoder topics too (false: it takes only the evaluation topics, as in a "
            "real-time run)", B)
        dt = self._declare("physics_dt", 0.0, "integrator step (s); 0 = from the config", D, 0.0)
        period = self._declare("control_period", 0.0,
                               "control period (s); 0 = from the config", D, 0.0)
        sim_over: dict[str, float] = {}
        if dt > 0:
            sim_over["physics_dt"] = dt
        if period > 0:
            sim_over["control_period"] = period
        if sim_over:
            config = config.with_overrides({"simulation": sim_over})
        self.config: Config = config
        self.physics = Physics(config, constrained=constrained, seed=seed)
        self.names: tuple[str, ...] = tuple(self.physics.names)
        n = self.n = len(self.names)
        self.period_ns: int = common.seconds_to_ns(self.physics.control_period)
        self.duration_ns: int = common.seconds_to_ns(self.duration)
        self.limits = [config.plant.module(j).motor_torque_limit for j in self.names]

        # Scheduling state
        self.k = 0                              # index of the latest published sample
        self.finished = False
        self.failure: str | None = None          # set when the physics diverged
        self.started = False
        self._created_wall = 0.0
        self.cmd = [0.0] * n                    # lockstep: command of the awaited sample
        self.got = [False] * n                  # lockstep: command of sample k received
        self.held_ns = [-1] * n                 # realtime: stamp of the held command
        self.applied_ns = [-1] * n              # realtime: stamp of the command last applied
        self.braked = [False] * n
        self.safe_state: list[str] = []
        #: One entry per module put into the safe state: joint, simulation time (s), why.
        self.faults: list[dict[str, Any]] = []
        self.last_command_wall = [0.0] * n
        self.wait_start = 0.0
        self.last_publish = 0.0
        self._log_times: dict[tuple[str, str], float] = {}
        self._n_rejected = 0
        self.counters: dict[str, int] = {k: 0 for k in (
            "steps", "samples_published", "republished", "commands_accepted", "duplicates",
            *(f"rejected_{r}" for r in REJECT_REASONS), "saturated", "late", "missing",
            "timeouts", "ignored_braked", "overruns", "enabled")}
        self.on_finished: list[Callable[[SimBridgeNode], None]] = []

        # Publishers and subscriptions (no QoS event handlers: see common.QUIET_PUBLISHER)
        qos, tq = common.CONTROL_QOS, common.TRUTH_QOS
        self.pub_motor = [self._pub(JointState, common.motor_encoder_topic(j), qos)
                          for j in self.names]
        self.pub_link = [self._pub(JointState, common.link_encoder_topic(j), qos)
                         for j in self.names]
        self.pub_clock = self._pub(Clock, common.CLOCK_TOPIC, tq)
        self.pub_joint_truth = self._pub(JointState, common.JOINT_TRUTH_TOPIC, tq)
        self.pub_drive_truth = self._pub(JointState, common.DRIVE_TRUTH_TOPIC, tq)
        self.pub_drive_parts = self._pub(JointState, common.DRIVE_PARTS_TOPIC, tq)
        self._drive_part_names = [f"{j}/{p}" for j in self.names for p in common.DRIVE_PARTS]
        self.pub_tau_c = self._pub(JointState, common.CONSTRAINT_TORQUE_TOPIC, tq)
        self.pub_f = self._pub(Vector3Stamped, common.CONSTRAINT_FORCE_TOPIC, tq)
        self.pub_contact = self._pub(WrenchStamped, common.CONTACT_FORCE_TOPIC, tq)
        self.pub_ee = self._pub(PointStamped, common.END_EFFECTOR_TOPIC, tq)
        self.pub_status = self._pub(DiagnosticArray, common.STATUS_TOPIC, tq)
        # BOUND_QOS: a foreign flood on a command topic must not evict the module's command.
        self.subs = [
            self.create_subscription(JointState, common.effort_command_topic(j),
                                     self._command_callback(i), BOUND_QOS,
                                     event_callbacks=common.QUIET_SUBSCRIPTION, raw=True)
            for i, j in enumerate(self.names)]
        self._cmd_topics = [common.effort_command_topic(j) for j in self.names]
        # Preallocated messages: the encoder readings are CDR templates (hdforce.wire) whose
        # stamp, values and tag are rewritten in place each sample; the bytes are published.
        self._clock_msg = Clock()
        tagged = self.auth is not None
        n_vel = [1 if v else 0 for v in self.physics.publishes_velocity]
        self._tpl_motor = [JointStateTemplate([j], 1, n_vel[i], tagged=tagged)
                           for i, j in enumerate(self.names)]
        self._tpl_link = [JointStateTemplate([j], 1, n_vel[i], tagged=tagged)
                          for i, j in enumerate(self.names)]
        self._msg_motor = [t.current() for t in self._tpl_motor]
        self._msg_link = [t.current() for t in self._tpl_link]
        self._enc_topics = [(common.motor_encoder_topic(j), common.link_encoder_topic(j))
                            for j in self.names]
        # real time starts with a warm-up in lockstep (RealtimeControl swaps the timer)
        self.timer = self.create_timer(0.01, self._lockstep_tick)
        self.realtime = RealtimeControl(self, warmup) if self.mode == "realtime" else None
        self.latency = LatencyLog()
        self.status_timer = self.create_timer(0.5, self.publish_status)
        self.rejoin = RejoinControl(self)
        self.get_logger().info(
            f"{self.mode} bridge for {', '.join(self.names)}: control period "
            f"{self.physics.control_period * 1e3:g} ms, physics dt "
            f"{self.physics.physics_dt * 1e3:g} ms, duration "
            f"{'forever' if self.duration == 0 else f'{self.duration:g} s'}")

    # -----------------------------------------------------------------------------------------
    # Publishing

    def _pub(self, msg_type: Any, topic: str, qos: Any) -> Any:
        return self.create_publisher(msg_type, topic, qos,
                                     event_callbacks=common.QUIET_PUBLISHER)

    @property
    def stamp_ns(self) -> int:
        """Stamp (integer ns) of the latest published sample."""
        return self.k * self.period_ns

    def _publish_sample(self, republish: bool = False) -> None:
        """Publish the current sample; ``republish`` resends the very same messages (no new
        ``Physics.sample()``: that would draw new encoder noise and break determinism)."""
        outer = self.cpu.switch("publish")
        try:
            self._publish_sample_parts(republish)
        finally:
            self.cpu.switch(outer)

    def _publish_sample_parts(self, republish: bool) -> None:
        if not republish:
            ns = self.stamp_ns
            s = self.physics.sample()
            ma, mv = s.motor_angle.tolist(), s.motor_velocity.tolist()
            la, lv = s.link_angle.tolist(), s.link_velocity.tolist()
            with_velocity = self.physics.publishes_velocity
            sec, nanosec = divmod(ns, common.NS_PER_S)
            auth = self.auth
            for i in range(self.n):
                # Angles only, unless the ideal reproduction asks for the true velocities.
                joint = self._tpl_motor[i].names
                pos_m, vel_m = (ma[i],), ((mv[i],) if with_velocity[i] else ())
                pos_l, vel_l = (la[i],), ((lv[i],) if with_velocity[i] else ())
                tag_m = tag_l = None
                if auth is not None:
                    tag_m = auth.tag_fields(self._enc_topics[i][0], sec, nanosec, joint,
                                            pos_m, vel_m, ())
                    tag_l = auth.tag_fields(self._enc_topics[i][1], sec, nanosec, joint,
                                            pos_l, vel_l, ())
                self._msg_motor[i] = self._tpl_motor[i].fill(ns, pos_m, vel_m, tag=tag_m)
                self._msg_link[i] = self._tpl_link[i].fill(ns, pos_l, vel_l, tag=tag_l)
            common.set_stamp(self._clock_msg.clock, ns)
        for i in range(self.n):
            self.pub_motor[i].publish(self._msg_motor[i])
            self.pub_link[i].publish(self._msg_link[i])
        on_truth_sample = not republish and self.k % self.truth_decimation == 0
        if republish or on_truth_sample:    # /clock: evaluation only, at the truth's rate
            self.pub_clock.publish(self._clock_msg)
        if self.publish_ground_truth and on_truth_sample:
            self._publish_truth(self.stamp_ns)
        now = time.monotonic()
        self.last_publish = now
        if republish:
            self.counters["republished"] += 1
        else:
            self.counters["samples_published"] += 1
            self.wait_start = now
            self.latency.published(self.k, now)

    def _publish_truth(self, ns: int) -> None:
        g = self.physics.ground_truth()
        names = self.names
        self.pub_joint_truth.publish(common.joint_state(
            ns, names, g.link_angle.tolist(), g.link_velocity.tolist(), g.joint_torque.tolist()))
        self.pub_drive_truth.publish(common.joint_state(
            ns, names, position=g.deflection.tolist(), effort=g.motor_torque.tolist()))
        parts = np.stack([g.spring_torque, g.hysteresis_torque, g.damping_torque,
                          g.kinematic_error, g.motor_angle, g.link_angle], axis=1)
        self.pub_drive_parts.publish(common.joint_state(
            ns, self._drive_part_names, position=parts.ravel().tolist()))
        self.pub_tau_c.publish(common.joint_state(ns, names,
                                                  effort=g.constraint_torque.tolist()))
        f = Vector3Stamped()
        common.set_stamp(f.header.stamp, ns)
        f.vector.x = float(g.constraint_force)
        self.pub_f.publish(f)
        w = WrenchStamped()
        common.set_stamp(w.header.stamp, ns)
        w.wrench.force.x = float(g.normal_force[0])
        w.wrench.force.y = float(g.normal_force[1])
        self.pub_contact.publish(w)
        p = PointStamped()
        common.set_stamp(p.header.stamp, ns)
        p.point.x = float(g.end_effector[0])
        p.point.y = float(g.end_effector[1])
        self.pub_ee.publish(p)

    def status_message(self) -> DiagnosticArray:
        """The counters as a diagnostic_msgs/DiagnosticArray (stamp = latest sample)."""
        arr = DiagnosticArray()
        common.set_stamp(arr.header.stamp, self.stamp_ns)
        st = DiagnosticStatus()
        st.name = "hdforce_sim_bridge"
        st.hardware_id = self.config.name
        rejected = sum(self.counters[f"rejected_{r}"] for r in REJECT_REASONS)
        st.level = DiagnosticStatus.WARN if (rejected or self.safe_state) else DiagnosticStatus.OK
        state = "finished" if self.finished else ("running" if self.started else "starting")
        st.message = (f"{self.mode} {state} t={common.ns_to_seconds(self.stamp_ns):.3f} s"
                      + (f", safe state: {', '.join(self.safe_state)}" if self.safe_state else ""))
        st.values = [KeyValue(key=k, value=str(v)) for k, v in self.counters.items()]
        st.values.append(KeyValue(key="safe_state", value=",".join(self.safe_state)))
        st.values.append(KeyValue(key="faults", value=json.dumps(self.faults)))
        st.values.append(KeyValue(key="sim_time", value=repr(
            common.ns_to_seconds(self.stamp_ns))))
        if self.finished:   # percentiles over up to 1e6 figures: not on every status
            st.values += [KeyValue(key=f"cpu_{k}_us", value=repr(v))
                          for k, v in self.cpu.per_cycle_us(self.counters["steps"]).items()]
            lat = self.latency.summary()
            st.values += [KeyValue(key=f"latency_{k}_us", value=repr(lat[k]))
                          for k in ("p50", "p99", "max")]
            st.values.append(KeyValue(key="latency_histogram",
                                      value=json.dumps(self.latency.histogram())))
        if self.realtime is not None:
            st.values.append(KeyValue(key="warmup_cycles", value=str(
                self.realtime.warmed_k if not self.realtime.warming else self.k)))
        arr.status = [st]
        return arr

    def publish_status(self) -> None:
        """Publish ``/sim/status`` now."""
        self.pub_status.publish(self.status_message())

    # -----------------------------------------------------------------------------------------
    # Commands

    def _log_reject(self, joint: str, reason: str, detail: str) -> None:
        now = time.monotonic()
        key = (joint, reason)
        if now - self._log_times.get(key, -math.inf) >= LOG_THROTTLE:
            self._log_times[key] = now
            self.get_logger().warning(
                f"{common.effort_command_topic(joint)}: rejected command ({reason}): {detail} "
                f"[{self.counters[f'rejected_{reason}']} so far]")

    def _reject(self, i: int, reason: str, detail: str) -> None:
        self._n_rejected += 1
        self.counters[f"rejected_{reason}"] += 1
        self._log_reject(self.names[i], reason, detail)

    def _command_callback(self, i: int) -> Callable[[bytes | JointState], None]:
        def one(msg: bytes | JointState) -> None:
            self._on_command(i, msg)

        def callback(msg: bytes | JointState) -> None:
            outer = self.cpu.switch("take")
            try:
                before = self._n_rejected
                self._on_command(i, msg)
                if self._n_rejected != before:
                    # Foreign traffic: take the rest of the queue now, so that a flood cannot
                    # outrun the executor and evict the module's command (only then: draining
                    # on every command stalled the lockstep loop in the in-process tests).
                    drain(self.subs[i], one)
            finally:
                self.cpu.switch(outer)
        return callback

    def _validate(self, i: int, msg: JointStateFields) -> float | None:
        """The saturated motor torque of a well-formed command, or None (rejected, counted)."""
        joint = self.names[i]
        if self.auth is not None and not self.auth.verify_fields(msg, self._cmd_topics[i]):
            self._reject(i, "unauthenticated", "no valid tag of the module's link key")
            return None
        if len(msg.names) != 1 or msg.names[0] != joint:
            self._reject(i, "wrong_joint", f"name {list(msg.names)!r}, expected [{joint!r}]")
            return None
        if len(msg.effort) != 1:
            self._reject(i, "bad_length", f"effort has {len(msg.effort)} values, expected 1")
            return None
        x = float(msg.effort[0])
        if not math.isfinite(x):
            self._reject(i, "non_finite", f"effort {x}")
            return None
        lim = self.limits[i]
        if x > lim or x < -lim:
            self.counters["saturated"] += 1
            x = lim if x > 0 else -lim
        return x

    def _on_command(self, i: int, raw: bytes | JointState) -> None:
        """A command of module ``i``: its CDR bytes (the subscription is raw), or a message
        object (tests)."""
        if self.finished:
            return
        try:
            msg = JointStateFields.of(raw)
        except WireError as exc:
            self._reject(i, "malformed", str(exc))
            return
        value = self._validate(i, msg)
        if value is None:
            return
        ns = msg.stamp_ns
        if self.braked[i]:
            self.rejoin.braked_command(i, ns, value)
            return
        if self.realtime is None or self.realtime.warming:
            self._lockstep_command(i, ns, value)
        else:
            self.realtime.command(i, ns, value)

    # -----------------------------------------------------------------------------------------
    # Safe state

    def _engage_safe_state(self, i: int, why: str) -> None:
        if self.braked[i]:
            return
        self.braked[i] = True
        self.physics.set_brake(i, True)
        self.safe_state.append(self.names[i])
        self.faults.append({"joint": self.names[i], "t": common.ns_to_seconds(self.stamp_ns),
                            "why": why})
        self.counters["timeouts"] += 1
        self.rejoin.braked(i)
        self.rejoin.publish(i)
        self.get_logger().error(
            f"{self.names[i]}: {why}; safe state at t = {common.ns_to_seconds(self.stamp_ns):.3f}"
            f" s: brake engaged, motor torque 0, until /{self.names[i]}/enable")

    # -----------------------------------------------------------------------------------------
    # Lockstep

    def _lockstep_command(self, i: int, ns: int, value: float) -> None:
        current = self.stamp_ns
        if ns != current:
            if 0 <= ns < current and ns % self.period_ns == 0 and ns >= current - self.period_ns:
                self.counters["duplicates"] += 1      # a repeated answer to the previous sample
                return
            self._reject(i, "stale", f"stamp {ns} ns, awaiting {current} ns")
            return
        if self.got[i]:
            self.counters["duplicates"] += 1
            return
        self.cmd[i] = value
        self.got[i] = True
        self.latency.arrived(self.k, time.monotonic())
        self.counters["commands_accepted"] += 1
        if self._all_answered():
            self._advance_lockstep()

    def _all_answered(self) -> bool:
        return not self.rejoin.holding and \
            all(g or b for g, b in zip(self.got, self.braked, strict=True))

    def _advance_lockstep(self) -> None:
        tau = np.array([0.0 if b else c for c, b in zip(self.cmd, self.braked, strict=True)])
        if not self._step_physics(tau):
            return
        self.got = [False] * self.n
        self._publish_sample()
        self._check_duration()
        if self.realtime is not None and not self.finished:
            self.realtime.after_lockstep_step()

    def _step_physics(self, tau: np.ndarray) -> bool:
        """Apply ``tau`` (n,) and step one control period; False (and finished) on divergence."""
        outer = self.cpu.switch("physics")
        try:
            self.physics.set_motor_torques(tau)
            self.physics.step()
        except SimulationError as exc:
            self.failure = str(exc)
            self.get_logger().error(f"stopping: {exc}")
            self.finish()
            return False
        finally:
            self.cpu.switch(outer)
        self.k += 1
        self.counters["steps"] += 1
        return True

    def _check_duration(self) -> None:
        if self.duration_ns > 0 and self.stamp_ns >= self.duration_ns:
            self.finish()

    def _start(self) -> None:
        self.started = True
        self.cpu.reset()     # building the physics and waiting for the peers is no cycle's
        now = time.monotonic()
        self.last_command_wall = [now] * self.n
        self._publish_sample()
        if self.realtime is not None:
            self.realtime.after_lockstep_step()     # warmup_cycles 0: the wall clock at once

    def _recorder_ready(self) -> bool:
        """Every published topic has its recorder (and each encoder topic its module, plus the
        recorder unless ``recorder_takes_loop`` is false)."""
        pubs = [self.pub_clock, self.pub_status]
        if self.publish_ground_truth:
            pubs += [self.pub_joint_truth, self.pub_drive_truth, self.pub_drive_parts,
                     self.pub_tau_c, self.pub_f, self.pub_contact, self.pub_ee]
        if any(p.get_subscription_count() < 1 for p in pubs):
            return False
        need = 2 if self.recorder_takes_loop else 1
        return all(p.get_subscription_count() >= need for p in [*self.pub_motor, *self.pub_link])

    def _lockstep_tick(self) -> None:
        outer = self.cpu.switch("timers")
        try:
            self._lockstep_tick_parts()
        finally:
            self.cpu.switch(outer)

    def _lockstep_tick_parts(self) -> None:
        if self.finished:
            return
        if not self.started:
            if self.wait_for_recorder and not self._recorder_ready():
                if self._created_wall == 0.0:
                    self._created_wall = time.monotonic()
                if time.monotonic() - self._created_wall < self.startup_timeout:
                    return
                self.get_logger().warning("starting without a recorder on every topic "
                                          f"after {self.startup_timeout:g} s")
            self._start()
            return
        now = time.monotonic()
        if self.rejoin.check_holds(now) and self._all_answered():
            self._advance_lockstep()
            return
        if all(self.braked) and not self.rejoin.holding:
            for _ in range(MAX_FREE_STEPS):
                if self.finished:
                    return
                self._advance_lockstep()
            return
        timeout = self.startup_timeout if self.k == 0 else self.command_timeout
        if now - self.wait_start > timeout:
            for i in range(self.n):
                if not self.got[i] and not self.braked[i]:
                    self._engage_safe_state(
                        i, f"no command for the sample at t = "
                           f"{common.ns_to_seconds(self.stamp_ns):.3f} s within {timeout:g} s")
            if self._all_answered():
                self._advance_lockstep()
                return
        if now - self.last_publish >= REPUBLISH_PERIOD:
            self._publish_sample(republish=True)

    # -----------------------------------------------------------------------------------------
    # End

    def finish(self) -> None:
        """Stop stepping, log the counters and publish the final status."""
        if self.finished:
            return
        self.finished = True
        self.timer.cancel()
        summary = ", ".join(f"{k}={v}" for k, v in self.counters.items() if v)
        self.get_logger().info(
            f"finished at t = {common.ns_to_seconds(self.stamp_ns):.3f} s: {summary}"
            + (f"; safe state: {', '.join(self.safe_state)}" if self.safe_state else ""))
        self.publish_status()
        for cb in self.on_finished:
            cb(self)

"""Tier 2: the simulation bridge in-process with a private rclpy Context, and its console script.

Each in-process run creates its own Context (so two runs never share DDS state), the bridge, the
controllers and a recorder, spins a SingleThreadedExecutor until the bridge finishes, and tears
everything down. ``spin_until`` returning False would mean a hang: every run asserts it did not.
"""

from __future__ import annotations

import math
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
from conftest import make_executor, ros_env, spin_until
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from hdforce_sim.bridge_node import SimBridgeNode
from holding_controller import HoldingController
from rclpy.context import Context
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from hdforce import ros_common as common
from hdforce.config import Config, load_config

ROOT = Path(__file__).resolve().parents[1]
CONFIG_A = ROOT / "config" / "config_a.yaml"
PERIOD_NS = 1_000_000
#: Hold bound on the link angles (rad): "within a few mrad".
HOLD_BOUND = 5e-3


def mismatched_config() -> Config:
    """Config a whose nominal link masses are 20 % high: the holding law's gravity feedforward
    is wrong, so holding relies on its feedback; encoder noise makes the streams non-trivial."""
    cfg = load_config(CONFIG_A)
    return cfg.with_overrides({
        "nominal": {"joint1": {"link": {"mass": 2.4}}, "joint2": {"link": {"mass": 1.8}}},
        "plant": {"modules": [dict(m, encoders={"motor_bits": 0, "link_bits": 0,
                                                "motor_noise_std": 1e-4,
                                                "link_noise_std": 1e-6})
                              for m in cfg.raw["plant"]["modules"]]},
    })


class Recorder(Node):
    """Collects every encoder message and the joint ground truth."""

    def __init__(self, names: Sequence[str], context: Context,
                 velocities: bool = False) -> None:
        super().__init__("recorder", context=context)
        #: Whether the encoders are configured to publish velocities.
        self.velocities = velocities
        self.encoders: dict[str, list[tuple[int, float, float]]] = {}
        self.truth: list[tuple[int, list[float], list[float], list[float]]] = []
        self.drive: list[tuple[int, list[float]]] = []
        for j in names:
            for topic in (common.motor_encoder_topic(j), common.link_encoder_topic(j)):
                self.encoders[topic] = []
                self.create_subscription(JointState, topic, self._enc(topic), common.CONTROL_QOS)
        self.create_subscription(JointState, common.JOINT_TRUTH_TOPIC, self._truth,
                                 common.TRUTH_QOS)
        self.create_subscription(JointState, common.DRIVE_TRUTH_TOPIC, self._drive,
                                 common.TRUTH_QOS)
        self.clock: list[int] = []
        self.status: list[DiagnosticArray] = []
        self.tau_c: list[tuple[int, list[float]]] = []
        self.force: list[tuple[int, float]] = []
        self.contact: list[tuple[int, float, float]] = []
        self.create_subscription(Clock, common.CLOCK_TOPIC,
                                 lambda m: self.clock.append(common.time_to_ns(m.clock)),
                                 common.TRUTH_QOS)
        self.create_subscription(DiagnosticArray, common.STATUS_TOPIC, self.status.append,
                                 common.TRUTH_QOS)
        self.create_subscription(
            JointState, common.CONSTRAINT_TORQUE_TOPIC,
            lambda m: self.tau_c.append((common.stamp_ns(m), list(m.effort))), common.TRUTH_QOS)
        self.create_subscription(
            Vector3Stamped, common.CONSTRAINT_FORCE_TOPIC,
            lambda m: self.force.append((common.time_to_ns(m.header.stamp), m.vector.x)),
            common.TRUTH_QOS)
        self.create_subscription(
            WrenchStamped, common.CONTACT_FORCE_TOPIC,
            lambda m: self.contact.append((common.time_to_ns(m.header.stamp),
                                           m.wrench.force.x, m.wrench.force.y)),
            common.TRUTH_QOS)

    def complete(self, last: int, truth: bool) -> bool:
        """Whether the messages of the last sample ``last`` (ns) and the final status arrived."""
        streams: list[list[Any]] = [*self.encoders.values(), self.clock]
        if truth:
            streams += [self.truth, self.drive, self.tau_c, self.force, self.contact]
        ends = [(x[-1] if isinstance(x[-1], int) else x[-1][0]) if x else -1 for x in streams]
        return all(e == last for e in ends) and bool(self.status) and \
            "finished" in self.status[-1].status[0].message

    def _enc(self, topic: str) -> Callable[[JointState], None]:
        def cb(msg: JointState) -> None:
            assert len(msg.effort) == 0, "encoder messages carry no effort"
            assert len(msg.velocity) == (1 if self.velocities else 0), \
                "encoders give angles only unless encoders.publish_velocity"
            self.encoders[topic].append(
                (common.stamp_ns(msg), float(msg.position[0]),
                 float(msg.velocity[0]) if msg.velocity else math.nan))
        return cb

    def _truth(self, msg: JointState) -> None:
        self.truth.append((common.stamp_ns(msg), list(msg.position), list(msg.velocity),
                           list(msg.effort)))

    def _drive(self, msg: JointState) -> None:
        self.drive.append((common.stamp_ns(msg), list(msg.effort)))


@dataclass
class RunResult:
    bridge_counters: dict[str, int]
    safe_state: list[str]
    finished: bool
    encoders: dict[str, list[tuple[int, float, float]]]
    truth: list[tuple[int, list[float], list[float], list[float]]]
    drive: list[tuple[int, list[float]]]
    brake_on: list[int]
    extra: dict[str, Any] = field(default_factory=dict)


def run_bridge(config: Config, controllers: Callable[[Context], list[Node]], *,
               wall_timeout: float = 60.0, **bridge_kw: Any) -> RunResult:
    """Run a bridge with ``controllers(ctx)`` in a fresh Context until it finishes."""
    ctx = Context()
    common.ensure_local_discovery()
    rclpy.init(context=ctx)
    nodes: list[Node] = []
    try:
        bridge = SimBridgeNode(config, context=ctx, **bridge_kw)
        rec = Recorder(bridge.names, ctx, velocities=any(bridge.physics.publishes_velocity))
        ctrls = controllers(ctx)
        nodes = [bridge, rec, *ctrls]
        ex = make_executor(ctx, nodes)
        done = spin_until(ex, lambda: bridge.finished, wall_timeout)
        assert done, f"the bridge did not finish within {wall_timeout} s: {bridge.counters}"
        # Let the last messages reach the recorder.
        last = bridge.stamp_ns
        spin_until(ex, lambda: rec.complete(last, bridge.publish_ground_truth), 2.0)
        ex.shutdown()
        return RunResult(dict(bridge.counters), list(bridge.safe_state), bridge.finished,
                         rec.encoders, rec.truth, rec.drive,
                         [int(bridge.physics.params.brake_on[i]) for i in range(bridge.n)],
                         extra={"recorder": rec, **{c.get_name(): c for c in ctrls}})
    finally:
        for nd in nodes:
            nd.destroy_node()
        rclpy.shutdown(context=ctx)


def holders(config: Config, joints: Sequence[str] | None = None
            ) -> Callable[[Context], list[Node]]:
    return lambda ctx: [HoldingController(config, j, context=ctx)
                        for j in (joints or config.joint_names)]


class ZeroController(HoldingController):
    """Answers every sample with zero torque (the arm is not held)."""

    def command(self, theta_m: float, theta_m_dot: float, q: float) -> float:
        return 0.0


def once(msgs: list[Any], republished: int) -> list[Any]:
    """``msgs`` without the republications of an unanswered sample (lockstep republishes the
    current sample every 50 ms while it waits: same stamp, same content). Checks that exactly
    ``republished`` repeats were dropped and that each repeat equals the original."""
    out: list[Any] = []
    for m in msgs:
        stamp = m if isinstance(m, int) else m[0]
        prev = None if not out else (out[-1] if isinstance(out[-1], int) else out[-1][0])
        if stamp == prev:
            assert m == out[-1], "a republished sample must repeat the original"
            continue
        out.append(m)
    assert len(msgs) - len(out) == republished
    return out


def rejected_total(c: dict[str, int]) -> int:
    return sum(v for k, v in c.items() if k.startswith("rejected_"))


# ---------------------------------------------------------------------------------------------
# Closed loop


def test_holding_controller_holds_arm_in_lockstep() -> None:
    cfg = mismatched_config()
    res = run_bridge(cfg, holders(cfg), duration=0.3, constrained=False)
    steps = 300
    assert res.finished
    assert res.bridge_counters["steps"] == steps
    assert res.bridge_counters["commands_accepted"] == 2 * steps
    assert rejected_total(res.bridge_counters) == 0
    assert res.safe_state == []
    # Every sample published in order (plus any republication while waiting), stamped
    # k * period, with both encoders of a pair on the same stamp.
    stamps = [s for s, *_ in res.truth]
    assert stamps == [k * PERIOD_NS for k in range(steps + 1)]
    for topic, msgs in res.encoders.items():
        assert [s for s, _, _ in once(msgs, res.bridge_counters["republished"])] == stamps, topic
    q0 = np.array([cfg.initial.q[j] for j in cfg.joint_names])
    q = np.array([p for _, p, _, _ in res.truth])
    assert np.max(np.abs(q - q0)) < HOLD_BOUND
    # The arm really moved off its initial state (the feedforward is wrong) and was held.
    assert np.max(np.abs(q - q0)) > 1e-6


def test_clock_and_constraint_ground_truth_on_the_wall() -> None:
    """Config a on its wall, held with a wrong gravity feedforward: the wall carries a force.
    /clock ticks with the samples; τ_c = J_Φᵀ f with J_Φ from hdforce.kinematics; the contact
    force F gives τ_c = J_pᵀ F."""
    from hdforce.constraints import make_constraint

    cfg = mismatched_config()
    res = run_bridge(cfg, holders(cfg), duration=0.05)
    rec = res.extra["recorder"]
    stamps = [k * PERIOD_NS for k in range(51)]
    assert once(rec.clock, res.bridge_counters["republished"]) == stamps
    assert [s for s, _ in rec.tau_c] == stamps
    phi = make_constraint(cfg.constraint, cfg.plant)
    forces = np.array([f for _, f in rec.force])
    assert np.max(np.abs(forces)) > 0.1          # the wall does carry the mismatch
    for (_, q, _, _), (_, tau_c), (_, f), (_, fx, fy) in zip(
            res.truth, rec.tau_c, rec.force, rec.contact, strict=True):
        J = phi.jacobian(np.array(q))
        np.testing.assert_allclose(tau_c, J * f, rtol=1e-9, atol=1e-9)
        # The contact force maps to τ_c through the end-effector Jacobian. (It is not always
        # f·n: at q = (1, 1) both links are aligned, J_p is singular, and Physics reports the
        # least-squares force; see the report.)
        Jp = phi.chain.end_effector_jacobian(np.array(q))
        np.testing.assert_allclose(Jp.T @ np.array([fx, fy]), tau_c, rtol=1e-9, atol=1e-9)


def test_truth_decimation_thins_clock_and_truth_never_the_encoders() -> None:
    """truth_decimation 5: /clock and /sim/* every 5th sample, the encoders every sample."""
    cfg = mismatched_config()
    res = run_bridge(cfg, holders(cfg), duration=0.05, truth_decimation=5)
    rec = res.extra["recorder"]
    republished = res.bridge_counters["republished"]
    every = [k * PERIOD_NS for k in range(51)]
    fifth = every[::5]
    for topic, msgs in res.encoders.items():
        assert [m[0] for m in once(msgs, republished)] == every, topic
    assert [s for s, *_ in res.truth] == fifth
    assert [s for s, _ in rec.tau_c] == fifth
    # a republished sample (lockstep, while waiting) carries its clock along
    clock = once(rec.clock, republished)
    assert [s for s in clock if s % (5 * PERIOD_NS) == 0] == fifth
    assert len(clock) - len(fifth) <= republished


def test_zero_torque_lets_the_arm_fall() -> None:
    """Negative control of the hold test: without the holding law the bound is violated."""
    cfg = mismatched_config()
    res = run_bridge(cfg, lambda ctx: [ZeroController(cfg, j, context=ctx)
                                       for j in cfg.joint_names],
                     duration=0.3, constrained=False)
    q0 = np.array([cfg.initial.q[j] for j in cfg.joint_names])
    q = np.array([p for _, p, _, _ in res.truth])
    assert np.max(np.abs(q - q0)) > 10 * HOLD_BOUND


class HesitantController(HoldingController):
    """Ignores the first delivery of sample 5; answers its republication (lockstep waits)."""

    def _answer(self, ns: int, motor: tuple[float, float], link: tuple[float, float]) -> None:
        if ns == 5 * PERIOD_NS and not getattr(self, "hesitated", False):
            self.hesitated = True
            return
        super()._answer(ns, motor, link)


def test_two_lockstep_runs_are_bit_identical() -> None:
    """Also when one run had to republish a sample (the late answer changes nothing)."""
    cfg = mismatched_config()
    a = run_bridge(cfg, holders(cfg), duration=0.15, constrained=False)
    b = run_bridge(cfg, lambda ctx: [HesitantController(cfg, "joint1", context=ctx),
                                     HoldingController(cfg, "joint2", context=ctx)],
                   duration=0.15, constrained=False)
    assert b.bridge_counters["republished"] >= 1
    assert a.encoders.keys() == b.encoders.keys()
    for topic in a.encoders:
        ea = once(a.encoders[topic], a.bridge_counters["republished"])
        eb = once(b.encoders[topic], b.bridge_counters["republished"])
        assert len(ea) == 151
        assert ea == eb, topic   # exact float equality
    assert a.truth == b.truth
    # The noise is on: the motor encoder differs from the true rotor path (not a trivial stream).
    m = np.array([p for _, p, _ in a.encoders["/joint1/motor_encoder"]])
    assert np.std(np.diff(m)) > 1e-5


# ---------------------------------------------------------------------------------------------
# Bad input


class InjectingController(HoldingController):
    """Holds joint1; before answering samples 3 and 5 it sends every kind of bad command, at
    sample 4 it answers +100 N·m and at sample 6 -100 N·m (saturation)."""

    def _answer(self, ns: int, motor: tuple[float, float], link: tuple[float, float]) -> None:
        k = ns // PERIOD_NS
        if ns != self._last_ns and k in (3, 5):
            j = self.joint
            bad = [
                common.effort_message(ns, "joint2", 0.1),     # another module's name
                common.effort_message(ns, "jointX", 0.1),     # unknown joint
                common.joint_state(ns, [], effort=[0.1]),     # no name
                common.joint_state(ns, [j], effort=[]),       # no value
                common.joint_state(ns, [j], effort=[0.1, 0.2]),
                common.effort_message(ns, j, math.nan),
                common.effort_message(ns, j, math.inf),
                common.effort_message(ns, j, -math.inf),
                common.effort_message(PERIOD_NS, j, 0.1),     # stale: sample 1
                common.effort_message(ns + 7 * PERIOD_NS, j, 0.1),   # not the awaited stamp
            ]
            # Half at sample 3, half at sample 5: bad commands in two different samples.
            for msg in bad[:5] if k == 3 else bad[5:]:
                self.pub.publish(msg)
        if ns != self._last_ns and k in (4, 6):
            self._last_ns = ns
            self._last_cmd = 100.0 if k == 4 else -100.0
            self.answered += 1
            self.pub.publish(common.effort_message(ns, self.joint, self._last_cmd))
            return
        super()._answer(ns, motor, link)


def test_bad_commands_are_rejected_counted_and_the_run_goes_on() -> None:
    cfg = load_config(CONFIG_A)
    res = run_bridge(cfg, lambda ctx: [InjectingController(cfg, "joint1", context=ctx),
                                       HoldingController(cfg, "joint2", context=ctx)],
                     duration=0.02)
    c = res.bridge_counters
    assert res.finished and c["steps"] == 20
    assert c["rejected_wrong_joint"] == 3
    assert c["rejected_bad_length"] == 2
    assert c["rejected_non_finite"] == 3
    assert c["rejected_stale"] == 2
    assert c["commands_accepted"] == 2 * 20
    assert c["saturated"] == 2
    assert res.safe_state == []
    # The applied torque of the step leaving sample k is in /sim/drive_truth at sample k+1.
    drive = dict(res.drive)
    limit = cfg.plant.module("joint1").motor_torque_limit
    assert drive[5 * PERIOD_NS][0] == limit
    assert drive[7 * PERIOD_NS][0] == -limit
    assert abs(drive[6 * PERIOD_NS][0]) < limit
    # The final /sim/status carries the same counters, at level WARN.
    st = res.extra["recorder"].status[-1].status[0]
    values = {kv.key: kv.value for kv in st.values}
    assert st.level == DiagnosticStatus.WARN
    assert {k: int(values[k]) for k in c} == c


# ---------------------------------------------------------------------------------------------
# Safe state


class DropoutController(HoldingController):
    """Holds its joint but never answers sample ``skip`` (it answers the later ones)."""

    skip = 20

    def _answer(self, ns: int, motor: tuple[float, float], link: tuple[float, float]) -> None:
        if ns == self.skip * PERIOD_NS:
            return
        super()._answer(ns, motor, link)


def test_module_missing_from_the_start_is_braked_and_the_run_goes_on() -> None:
    cfg = load_config(CONFIG_A)
    t0 = time.monotonic()
    # The command timeout is on the wall clock (the bridge has no injectable clock): 2 s keeps
    # a descheduled joint1 holder on a loaded 2-core box from being braked too; joint2 never
    # answers, so it times out whatever the value.
    res = run_bridge(cfg, holders(cfg, ["joint1"]), duration=0.1, startup_timeout=0.3,
                     command_timeout=2.0, wall_timeout=30.0)
    assert time.monotonic() - t0 < 30.0
    c = res.bridge_counters
    assert res.finished and c["steps"] == 100
    assert res.safe_state == ["joint2"]
    assert c["timeouts"] == 1
    assert res.brake_on == [0, 1]
    assert c["republished"] >= 1          # sample 0 was republished while waiting
    # Braked: the rotor is held and the link hangs on the drive, near its initial angle.
    rotor = np.array([p for _, p, _ in res.encoders["/joint2/motor_encoder"]])
    assert np.ptp(rotor) < 0.02
    q = np.array([p for _, p, _, _ in res.truth])
    assert np.max(np.abs(q[:, 1] - cfg.initial.q["joint2"])) < HOLD_BOUND
    # Braked module: zero motor torque applied.
    assert all(e[1] == 0.0 for _, e in res.drive)


def test_module_that_stops_answering_is_braked_and_stays_braked() -> None:
    cfg = load_config(CONFIG_A)
    res = run_bridge(cfg, lambda ctx: [DropoutController(cfg, "joint1", context=ctx),
                                       HoldingController(cfg, "joint2", context=ctx)],
                     duration=0.05, command_timeout=0.2, wall_timeout=30.0)
    c = res.bridge_counters
    assert res.finished and c["steps"] == 50
    assert res.safe_state == ["joint1"]
    assert res.brake_on == [1, 0]
    # It answered samples 21..49 after the brake: ignored, the brake stays on. (Its answer to
    # sample 49 may arrive after joint2's has ended the run: then it is not counted.)
    assert c["ignored_braked"] in (28, 29)
    assert c["commands_accepted"] == 20 + 50
    drive = dict(res.drive)
    assert all(drive[k * PERIOD_NS][0] == 0.0 for k in range(21, 51))


# ---------------------------------------------------------------------------------------------
# Real time


class EvenController(HoldingController):
    """Answers only the samples with an even index."""

    def _answer(self, ns: int, motor: tuple[float, float], link: tuple[float, float]) -> None:
        if (ns // PERIOD_NS) % 2 == 0:
            super()._answer(ns, motor, link)


def test_realtime_mode_runs_and_counts_missing() -> None:
    cfg = load_config(CONFIG_A)
    res = run_bridge(cfg, lambda ctx: [HoldingController(cfg, "joint1", context=ctx),
                                       EvenController(cfg, "joint2", context=ctx)],
                     mode="realtime", duration=0.2, publish_ground_truth=False,
                     max_command_age=0.0,     # counting only: no stale-command watchdog
                     warmup_cycles=0)         # and no lockstep warm-up (joint2 skips samples)
    c = res.bridge_counters
    assert res.finished and c["steps"] == 200
    assert c["commands_accepted"] > 0
    # joint2 never answers an odd sample: every step leaving an odd sample misses it.
    assert c["missing"] >= 100
    assert rejected_total(c) == 0
    assert res.safe_state == []


class FirstFiveController(HoldingController):
    """Answers the first five samples only, then falls silent (a module that hung)."""

    def _answer(self, ns: int, motor: tuple[float, float], link: tuple[float, float]) -> None:
        if ns // PERIOD_NS < 5:
            super()._answer(ns, motor, link)


def test_realtime_watchdog_brakes_a_module_whose_commands_go_stale() -> None:
    cfg = load_config(CONFIG_A)
    res = run_bridge(cfg, lambda ctx: [FirstFiveController(cfg, "joint1", context=ctx),
                                       FirstFiveController(cfg, "joint2", context=ctx)],
                     mode="realtime", duration=0.3, publish_ground_truth=False,
                     max_command_age=0.02, warmup_cycles=0)
    # well before the 1 s wall-clock command timeout: the held commands are > 20 ms stale
    assert res.finished and res.bridge_counters["steps"] == 300
    assert sorted(res.safe_state) == ["joint1", "joint2"]
    assert res.brake_on == [1, 1]


def test_realtime_missing_module_is_braked() -> None:
    cfg = load_config(CONFIG_A)
    res = run_bridge(cfg, holders(cfg, ["joint1"]), mode="realtime", duration=0.3,
                     startup_timeout=0.1, publish_ground_truth=False, max_command_age=0.0,
                     warmup_cycles=0)
    assert res.finished and res.bridge_counters["steps"] == 300
    assert res.safe_state == ["joint2"]
    assert res.brake_on == [0, 1]
    assert res.bridge_counters["timeouts"] == 1


def test_realtime_bookkeeping_late_stale_future(ros_context: Context) -> None:
    """Drives the real-time command path directly (no wall clock): deterministic counts."""
    cfg = load_config(CONFIG_A)
    bridge = SimBridgeNode(cfg, mode="realtime", context=ros_context, warmup_cycles=0)
    try:
        bridge._start()
        assert bridge.realtime is not None and not bridge.realtime.warming

        def send(k: int, value: float = 0.01, joint: str = "joint1") -> None:
            bridge._on_command(0, common.effort_message(k * PERIOD_NS, joint, value))

        send(0)
        assert bridge.counters["commands_accepted"] == 1
        bridge.realtime.advance()                 # leaves sample 0: joint2 missing
        assert bridge.counters["missing"] == 1
        bridge.realtime.advance()                 # leaves sample 1: both missing
        assert bridge.counters["missing"] == 3
        send(1)                                    # answers sample 1 while 2 is the latest
        assert bridge.counters["late"] == 1
        send(0)                                    # older than the command held
        assert bridge.counters["rejected_stale"] == 1
        send(1)                                    # the same stamp again
        assert bridge.counters["duplicates"] == 1
        send(5)                                    # a sample not published yet
        assert bridge.counters["rejected_future"] == 1
        send(2, 50.0)                              # saturates
        assert bridge.counters["saturated"] == 1
        assert bridge.cmd[0] == cfg.plant.module("joint1").motor_torque_limit
        send(2, math.nan, "joint1")
        assert bridge.counters["rejected_non_finite"] == 1
        assert bridge.counters["commands_accepted"] == 3
        bridge.realtime.advance()
        g = bridge.physics.ground_truth()
        assert g.motor_torque[0] == cfg.plant.module("joint1").motor_torque_limit
    finally:
        bridge.destroy_node()


def test_bad_parameter_is_one_line_config_error(ros_context: Context) -> None:
    from hdforce.errors import ConfigError

    cfg = load_config(CONFIG_A)
    with pytest.raises(ConfigError, match=r"^parameter: mode: must be one of"):
        SimBridgeNode(cfg, mode="fast", context=ros_context)
    with pytest.raises(ConfigError, match=r"^parameter: duration: must be >= 0"):
        SimBridgeNode(cfg, duration=-1.0, context=ros_context)
    with pytest.raises(ConfigError, match=r"simulation.control_period: must be a whole multiple"):
        SimBridgeNode(cfg, control_period=0.0007, context=ros_context)


def test_parameters_override_the_simulation_section(ros_context: Context) -> None:
    from hdforce.errors import ConfigError

    # config a's 300 Hz motor-side velocity observer needs a period under 1/600 s: at 2 ms the whole
    # configuration is refused, naming the key (the modules could not run it)
    with pytest.raises(ConfigError, match=r"controller.velocity_observer.motor_bandwidth: must be "
                                          r"below the Nyquist frequency"):
        SimBridgeNode(load_config(CONFIG_A), control_period=0.002, context=ros_context)
    cfg = load_config(CONFIG_A).with_overrides({"controller": {"velocity_observer": {
        "link_bandwidth": 200.0, "motor_bandwidth": 200.0}}})
    bridge = SimBridgeNode(cfg, control_period=0.002, physics_dt=0.00025, duration=1,
                           context=ros_context)
    try:
        assert bridge.period_ns == 2_000_000
        assert bridge.physics.control_period == 0.002
        assert bridge.physics.physics_dt == 0.00025
        assert bridge.duration == 1.0           # an integer parameter is accepted as seconds
        assert bridge.command_timeout == cfg.simulation.command_timeout
    finally:
        bridge.destroy_node()


# ---------------------------------------------------------------------------------------------
# Console script


def _script() -> list[str]:
    exe = Path(sys.executable).with_name("hdforce-sim-bridge")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "hdforce_sim.bridge_main"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_console_script_signal_exits_zero(sig: int) -> None:
    proc = subprocess.Popen([*_script(), "--config", str(CONFIG_A)], env=ros_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30.0
        seen = ""
        assert proc.stderr is not None
        while "lockstep bridge for" not in seen and time.monotonic() < deadline:
            ready, _, _ = select.select([proc.stderr], [], [], 0.5)
            if ready:
                line = proc.stderr.readline()
                if not line:
                    break
                seen += line
        assert "lockstep bridge for" in seen, seen
        time.sleep(0.3)
        proc.send_signal(sig)
        rc = proc.wait(timeout=10.0)
        assert rc == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_console_script_duration_exits_zero_and_brakes_missing_modules() -> None:
    out = subprocess.run([*_script(), "--config", str(CONFIG_A), "--duration", "0.05",
                          "--startup-timeout", "0.2", "--no-ground-truth", "--free-space"],
                         env=ros_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "safe state: joint1, joint2" in out.stderr
    assert "finished at t = 0.050 s" in out.stderr


@pytest.mark.parametrize("args, fragment", [
    (["--config", "/nonexistent/cfg.yaml"], "/nonexistent/cfg.yaml: no such file"),
    (["--config", "BAD"], "simulation.physics_dt: must be > 0"),
    (["--config", str(CONFIG_A), "--mode", "lockstep", "--ros-args", "-p", "duration:=-2.0"],
     "parameter: duration: must be >= 0"),
    (["--config", str(CONFIG_A), "--mode", "fast"], "--mode: invalid choice: 'fast'"),
])
def test_console_script_bad_config_exits_two_with_one_line(
        args: list[str], fragment: str, tmp_path: Path) -> None:
    if "BAD" in args:
        bad = tmp_path / "bad.yaml"
        bad.write_text(CONFIG_A.read_text().replace("physics_dt: 0.0005", "physics_dt: -1"))
        args = [str(bad) if a == "BAD" else a for a in args]
    out = subprocess.run([*_script(), *args], env=ros_env(), capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, out.stderr
    assert fragment in lines[0]
    assert "Traceback" not in out.stderr


def test_environment_is_isolated() -> None:
    assert 1 <= int(os.environ["ROS_DOMAIN_ID"]) <= 232
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]


def test_realtime_starts_with_a_lockstep_warmup(ros_context: Context) -> None:
    """The first ``warmup_cycles`` samples are stepped in lockstep (each waits for every
    module's answer; nothing is missing or late); then the wall clock starts at the current
    sample, each module holding its answer to the sample before."""
    cfg = load_config(CONFIG_A)
    bridge = SimBridgeNode(cfg, mode="realtime", context=ros_context, warmup_cycles=3)
    try:
        bridge._start()
        rt = bridge.realtime
        assert rt is not None and rt.warming and bridge.k == 0
        lockstep_timer = bridge.timer
        for k in range(3):
            bridge._on_command(0, common.effort_message(k * PERIOD_NS, "joint1", 0.01))
            assert bridge.k == k                          # waits for joint2
            bridge._on_command(1, common.effort_message(k * PERIOD_NS, "joint2", 0.02))
            assert bridge.k == k + 1
        assert not rt.warming and rt.warmed_k == 3
        assert bridge.timer is not lockstep_timer          # the wall-clock timer now
        assert bridge.held_ns == [2 * PERIOD_NS] * 2 and bridge.cmd == [0.01, 0.02]
        c = bridge.counters
        assert c["missing"] == 0 and c["late"] == 0 and c["steps"] == 3
        # real-time bookkeeping from here on: an answer to the current sample is held
        bridge._on_command(0, common.effort_message(3 * PERIOD_NS, "joint1", 0.03))
        assert bridge.held_ns[0] == 3 * PERIOD_NS and bridge.k == 3
        rt.advance()                                      # leaves sample 3: joint2 missing
        assert c["missing"] == 1 and bridge.k == 4
        values = {kv.key: kv.value for kv in bridge.status_message().status[0].values}
        assert values["warmup_cycles"] == "3"
    finally:
        bridge.destroy_node()


def test_latency_log_against_numpy() -> None:
    from hdforce_sim.realtime import HISTOGRAM_EDGES_US, LatencyLog

    log = LatencyLog(ring=8)
    rng = np.random.default_rng(3)
    lat_us = rng.uniform(50.0, 5000.0, 40)
    for k, lat in enumerate(lat_us):
        log.published(k, 100.0 + 0.001 * k)
        assert log.arrived(k, 100.0 + 0.001 * k + lat * 1e-6) == pytest.approx(lat, abs=1e-6)
    assert log.arrived(40 - 9, 200.0) is None          # fell out of the ring
    assert log.arrived(99, 200.0) is None              # never published
    s = log.summary()
    assert s["count"] == 40
    assert s["p50"] == pytest.approx(np.percentile(lat_us, 50), abs=0.1)
    assert s["p99"] == pytest.approx(np.percentile(lat_us, 99), abs=0.1)
    assert s["max"] == pytest.approx(lat_us.max(), abs=0.1)
    h = log.histogram()
    assert h["edges_us"] == pytest.approx(list(HISTOGRAM_EDGES_US), abs=1e-3)  # rounded
    assert sum(h["counts"]) == 40
    assert LatencyLog().summary()["count"] == 0
    # the latest `capacity` figures are kept, oldest first
    small = LatencyLog(ring=8, capacity=5)
    for k in range(7):
        small.published(k, 0.0)
        small.arrived(k, 1e-6 * (k + 1))
    assert small.count == 7
    assert small.samples_us == pytest.approx([3.0, 4.0, 5.0, 6.0, 7.0])


def test_status_reports_latency(ros_context: Context) -> None:
    cfg = load_config(CONFIG_A)
    bridge = SimBridgeNode(cfg, context=ros_context)
    try:
        bridge._start()
        bridge._on_command(0, common.effort_message(0, "joint1", 0.01))
        bridge._on_command(1, common.effort_message(0, "joint2", 0.01))   # both: a step
        running = {kv.key for kv in bridge.status_message().status[0].values}
        assert "latency_p50_us" not in running       # computed once, in the final status
        bridge.finish()
        values = {kv.key: kv.value for kv in bridge.status_message().status[0].values}
        assert 0.0 <= float(values["latency_p50_us"]) <= float(values["latency_max_us"])
        assert bridge.latency.summary()["count"] == 2
    finally:
        bridge.destroy_node()


@pytest.mark.parametrize("takes_loop", [True, False])
def test_recorder_wait_matches_what_the_recorder_takes(ros_context: Context,
                                                       takes_loop: bool) -> None:
    """An evaluation-only recorder (real time: no encoder topics) is enough when the bridge is
    told so; a bridge that expects the loop topics recorded too keeps waiting for them."""
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    cfg = load_config(CONFIG_A)
    bridge = SimBridgeNode(cfg, context=ros_context, wait_for_recorder=True,
                           publish_ground_truth=False, recorder_takes_loop=takes_loop)
    peer = Node("evaluation_recorder", context=ros_context)
    try:
        peer.create_subscription(Clock, common.CLOCK_TOPIC, lambda m: None, common.TRUTH_QOS)
        peer.create_subscription(DiagnosticArray, common.STATUS_TOPIC, lambda m: None,
                                 common.TRUTH_QOS)
        for j in cfg.joint_names:          # the modules' subscriptions, nothing more
            for topic in (common.motor_encoder_topic(j), common.link_encoder_topic(j)):
                peer.create_subscription(JointState, topic, lambda m: None,
                                         common.CONTROL_QOS)
        ex = make_executor(ros_context, [bridge, peer])
        matched = spin_until(ex, lambda: all(p.get_subscription_count() >= 1 for p in (
            *bridge.pub_motor, *bridge.pub_link, bridge.pub_clock, bridge.pub_status)), 10.0)
        assert matched
        assert bridge._recorder_ready() is (not takes_loop)
    finally:
        peer.destroy_node()
        bridge.destroy_node()


def test_a_malformed_command_is_rejected_and_counted(ros_context: Context) -> None:
    """Bytes on a command topic that are not a JointState: one rejection, nothing applied."""
    cfg = load_config(CONFIG_A)
    bridge = SimBridgeNode(cfg, context=ros_context, publish_ground_truth=False)
    try:
        bridge._start()
        bridge._on_command(0, b"\x00\x01\x00\x00\x05")
        assert bridge.counters["rejected_malformed"] == 1 and not bridge.got[0]
        bridge._on_command(0, common.effort_message(0, "joint1", 0.01))
        assert bridge.got[0]
    finally:
        bridge.destroy_node()


@pytest.mark.parametrize("enabled", [True, False])
def test_cpu_parts_in_the_final_status(ros_context: Context, enabled: bool) -> None:
    """With ``cpu_parts`` the final status carries µs per cycle of each part of the bridge's
    main thread; the physics and the publishing are never free. Without it, none."""
    from hdforce_sim.bridge_node import BRIDGE_PARTS

    cfg = load_config(CONFIG_A)
    bridge = SimBridgeNode(cfg, context=ros_context, cpu_parts=enabled)
    try:
        bridge._start()
        for k in range(20):
            bridge._on_command(0, common.effort_message(k * PERIOD_NS, "joint1", 0.01))
            bridge._on_command(1, common.effort_message(k * PERIOD_NS, "joint2", 0.02))
        assert bridge.k == 20
        bridge.finish()
        values = {kv.key: kv.value for kv in bridge.status_message().status[0].values}
        parts = {k[4:-3]: float(v) for k, v in values.items()
                 if k.startswith("cpu_") and k.endswith("_us")}
        if enabled:
            assert set(parts) == set(BRIDGE_PARTS)
            assert parts["physics"] > 0 and parts["publish"] > 0
            assert all(v >= 0 for v in parts.values())
        else:
            assert parts == {}
    finally:
        bridge.destroy_node()

"""A module that comes back: kill, brake, restart with ``--rejoin``, enable, tracking recovers.

Tier 1: :meth:`JointModuleLaw.resync` starts bumpless (the command is the holding torque τ̂/N
and the next step continues from there). Tier 2: the bridge's ``/<joint>/enable`` logic refuses
a module that is not answering and releases one that is; in lockstep a refused request holds
the simulation until the module answers (or ``enable_hold`` runs out). Tier 3: a lockstep run
of the ideal configuration a (one process per node) where joint2's module is SIGKILLed, braked
by the bridge, restarted with ``--rejoin`` (same link key file) and enabled, the lockstep held
at the enable until the restarted process answers: the release lands at the schedule's
simulation time, whatever the host's speed; the first command
applied after the release is the holding torque, and the force error returns to the clean
run's band (the middleware-free closed loop, bit-identical to a lockstep graph run) and stays
there; the transient is printed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hdforce.config import Config, load_config

DURATION = 5.5
#: Simulation seconds the force error may take, after the release, to return into the clean
#: run's band. The bridge holds the lockstep at the enable request until the restarted module
#: answers, so the release lands at ENABLE (up to the runner's view of /clock) whatever the
#: host; before that hold it landed when the process came up, 1.33-2.69 s, into a transient
#: that grew with the wait (9 N of force error at 1.46 s, 171 N at 2.69 s, recovered in 2.62 s).
RECOVERY = 2.5
KILL, RESTART, ENABLE = 0.6, 0.8, 1.2


def short_config(path: Path) -> Config:
    cfg = load_config("config/ideal/config_a.yaml").with_overrides(
        {"task": {"smooth_start": 0.5}, "simulation": {"command_timeout": 2.0}})
    return cfg.save(path / "config_a.yaml")


def test_resync_is_bumpless_at_any_stamp() -> None:
    from hdforce.baseline import FreeSpaceBaseline
    from hdforce.closed_loop import simulate
    from hdforce.control_law import JointModuleLaw, ModuleSample
    from hdforce.controller_gains import gains_for

    cfg = load_config("config/ideal/config_a.yaml")
    gains = gains_for(cfg)
    rec = simulate(cfg, 0.3, constrained=False, gains=gains)
    base = FreeSpaceBaseline.from_samples(rec.time, rec.tau_hat, list(cfg.joint_names), "t")
    law = JointModuleLaw(cfg, "joint2", gains, base)
    # a braked rotor at t = 2.5 s on the reference, with its spring loaded: any stamp is
    # accepted
    from hdforce.reference import TaskReference

    q_d = TaskReference(cfg).at(2.5).q_d[1]
    s = ModuleSample(stamp=2.5, motor_angle=100.0 * (q_d + 0.002), link_angle=q_d)
    cmd = law.resync(s, 0.001)
    hold = law.estimator.estimate(s.motor_angle, s.link_angle, cmd.motor_torque).tau / 100.0
    assert cmd.motor_torque == pytest.approx(hold, rel=1e-6)
    assert abs(cmd.motor_torque) > 0.01
    # resync's state is the law's: the same sample once more through resync gives the same
    # command (no hidden state from before), and a reset + update alone would not hold
    assert law.resync(s, 0.001).motor_torque == cmd.motor_torque
    law.reset()
    plain = law.update(s, 0.001).motor_torque
    print(f"resync: holding torque {cmd.motor_torque:.6g} N·m; a plain restart commands "
          f"{plain:.6g} N·m")
    assert abs(plain - cmd.motor_torque) > 0.1 * abs(hold)


def test_enable_is_refused_while_the_module_is_not_answering(ros_context: Any,
                                                             tmp_path: Path) -> None:
    from hdforce_sim.bridge_node import SimBridgeNode

    cfg = short_config(tmp_path)
    bridge = SimBridgeNode(cfg, context=ros_context, duration=1.0, enable_hold=0.0)
    try:
        ok, why = bridge.rejoin.enable(1)
        assert ok and "not braked" in why
        bridge._engage_safe_state(1, "test")
        assert bridge.braked[1] and bridge.safe_state == ["joint2"]
        ok, why = bridge.rejoin.enable(1)
        assert not ok and "not answering" in why and "no valid command" in why, why
        bridge.rejoin.braked_command(1, bridge.stamp_ns - 50 * bridge.period_ns, 0.1)
        ok, why = bridge.rejoin.enable(1)
        assert not ok and "control periods old" in why, why
        bridge.rejoin.braked_command(1, bridge.stamp_ns, 0.25)
        ok, why = bridge.rejoin.enable(1)
        assert ok and "enabled" in why, why
        assert not bridge.braked[1] and bridge.safe_state == []
        assert bridge.got[1] and bridge.cmd[1] == 0.25     # its answer to the current sample
        assert bridge.counters["enabled"] == 1
        assert bridge.faults[0]["released_t"] == 0.0
        assert not bridge.rejoin.holding        # enable_hold 0: a refusal never holds
    finally:
        bridge.destroy_node()


def test_enable_in_lockstep_holds_the_simulation_until_the_module_answers(
        ros_context: Any, tmp_path: Path) -> None:
    from hdforce_sim.bridge_node import SimBridgeNode

    cfg = short_config(tmp_path)
    bridge = SimBridgeNode(cfg, context=ros_context, duration=1.0, enable_hold=0.5)
    try:
        bridge._start()
        bridge._engage_safe_state(1, "test")
        k = bridge.k
        ok, why = bridge.rejoin.enable(1)
        assert not ok and "no valid command" in why and "the lockstep holds at t = 0.000 s" \
            in why, why
        # joint1 answers: without the hold that would step the physics; held, it does not
        bridge._lockstep_command(0, bridge.stamp_ns, 0.1)
        assert bridge.k == k and bridge.got[0] and not bridge._all_answered()
        # an answer to another sample releases nothing
        bridge.rejoin.braked_command(1, bridge.stamp_ns - bridge.period_ns, 0.2)
        assert bridge.braked[1] and bridge.k == k
        # its answer to the held sample releases it there, and the lockstep steps on with it
        bridge.rejoin.braked_command(1, bridge.stamp_ns, 0.25)
        assert not bridge.braked[1] and not bridge.rejoin.holding and bridge.k == k + 1
        assert bridge.faults[0]["released_t"] == 0.0
        ok, why = bridge.rejoin.enable(1)       # the runner's next request gets the release
        assert ok and "joint2 enabled at t = 0.000 s (the lockstep held" in why, why
        ok, why = bridge.rejoin.enable(1)
        assert ok and "not braked" in why, why
        # a module that never answers (joint1): the hold ends after enable_hold, and the run
        # steps on with it braked
        bridge._engage_safe_state(0, "test")
        k = bridge.k
        ok, _ = bridge.rejoin.enable(0)
        bridge._lockstep_command(1, bridge.stamp_ns, 0.1)
        assert not ok and bridge.rejoin.holding and bridge.k == k
        import time

        time.sleep(0.6)
        bridge._lockstep_tick()
        assert not bridge.rejoin.holding and bridge.braked[0] and bridge.k == k + 1
        # a caller that keeps asking gets refusals without a second hold in this brake ...
        ok, why = bridge.rejoin.enable(0)
        assert not ok and "holds" not in why and not bridge.rejoin.holding, why
        bridge._lockstep_command(1, bridge.stamp_ns, 0.1)
        assert bridge.k == k + 2
        # ... and a release, then a new brake, allows one again
        bridge.rejoin.braked_command(0, bridge.stamp_ns, 0.0)
        assert bridge.rejoin.enable(0)[0] and not bridge.braked[0]
        bridge._engage_safe_state(0, "third")
        bridge.rejoin.answer_wall[0] = -1.0        # not answering
        ok, why = bridge.rejoin.enable(0)
        assert not ok and "the lockstep holds" in why and bridge.rejoin.holding, why
    finally:
        bridge.destroy_node()


@pytest.mark.e2e
@pytest.mark.timeout(900)
def test_kill_brake_rejoin_enable_recovers(tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    from conftest import offline_baseline

    from hdforce.baseline import FreeSpaceBaseline
    from hdforce.closed_loop import simulate
    from hdforce.controller_gains import gains_for
    from hdforce.evaluation import compute_metrics, reference_series
    from hdforce.gains import load_gains, save_gains
    from hdforce.nodes.graph import RunOptions, run_graph

    monkeypatch.setenv("HDFORCE_CACHE_DIR", str(tmp_path / "cache"))
    cfg = short_config(tmp_path)
    gains = tmp_path / "gains.yaml"
    save_gains(gains_for(cfg), gains)
    baseline = offline_baseline(cfg, DURATION, gains)
    clean = simulate(cfg, DURATION, baseline=FreeSpaceBaseline.load(baseline),
                     gains=load_gains(gains, cfg))
    result = run_graph(RunOptions(config=cfg, duration=DURATION, gains_file=gains,
                                  baseline_file=baseline, progress=False,
                                  log_dir=tmp_path / "logs", kill_at={"joint2": KILL},
                                  rejoin={"joint2": (RESTART, ENABLE)}))
    m = compute_metrics(cfg, result.record, (0.5, DURATION), result.loop, result.faults)
    rj = result.loop["rejoin"]["joint2"]
    [fault] = m["faults"]
    print(f"faults: {fault}")
    assert result.status["safe_state"] == "", result.status     # released
    assert "brake engaged" in fault["response"] and "restarted with --rejoin" in \
        fault["response"] and "joint2 enabled at t" in fault["response"]
    t_en = rj["enabled_t"]
    assert ENABLE <= t_en < ENABLE + 0.1, rj     # held: where it rejoins is the schedule's
    t = result.record.time
    _, fd = reference_series(cfg, t)
    ef = result.record.constraint_force - fd
    _, cfd = reference_series(cfg, clean.time)
    band = float(np.abs((clean.constraint_force - cfd)[clean.time >= 0.5]).max())
    # the graph run equals the middleware-free loop up to the kill
    pre = t < KILL
    assert np.abs(ef[pre] - (clean.constraint_force - cfd)[:pre.sum()]).max() < 1e-6
    # braked from the brake to the release: joint2's motor torque 0
    brake_t = float(fault["response"].split("at t = ")[1].split(" s")[0])
    braked = (t > brake_t + 0.002) & (t < t_en - 0.002)
    assert braked.any() and (result.record.motor_torque[braked, 1] == 0.0).all()
    # bumpless: the first torque applied after the release is the holding torque τ/N at the
    # release sample. A run's record holds at t_k the torque applied over the control period
    # that ends at t_k, i.e. the answer to sample k - 1: that answer is the release sample's.
    k = int(np.argmax((t >= t_en - 0.0015) & (result.record.motor_torque[:, 1] != 0.0)))
    assert t[k - 1] == pytest.approx(t_en, abs=1e-9), (t[k - 1], t_en)
    hold = result.record.joint_torque[k - 1, 1] / cfg.nominal.module("joint2").gear_ratio
    first = result.record.motor_torque[k, 1]
    then = result.record.motor_torque[k + 1:k + 3, 1]
    after = t >= t[k]
    peak = float(np.abs(ef[after]).max())
    out = np.nonzero(after & (np.abs(ef) > band))[0]
    back = float(t[out[-1] + 1] - t[k]) if out.size and out[-1] + 1 < t.size else math.nan
    print(f"rejoin: killed {KILL} s, braked {brake_t:.3f} s, restarted {rj['restarted_t']} s, "
          f"enabled {t_en} s (refused {rj['enable_refused']}x); first command {first:.4g} N·m "
          f"vs holding torque {hold:.4g} N·m, then "
          + ", ".join(f"{x:.4g}" for x in then) + " N·m; force error before the release "
          f"{abs(ef[k - 1]):.4g} N, peak after {peak:.4g} N, back within the clean band "
          f"{band:.4g} N after {back:.3g} s; position error at the end "
          + ", ".join(f"{j} {abs(e) * 1e3:.3g} mrad" for j, e in zip(
              cfg.joint_names, (result.record.link_angle[-1] -
                                reference_series(cfg, t[-1:])[0][0]), strict=True)))
    # the ideal plant's encoders are exact, so τ̂ = τ: the hand-over is exact
    assert first == pytest.approx(hold, rel=1e-3)
    assert t[k] + RECOVERY + 0.2 < DURATION, f"released at {t[k]:.3f} s: too late to see it"
    assert np.isfinite(back) and back < RECOVERY    # and stays in the band until the end

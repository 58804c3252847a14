"""Tier 1/2: the local law of one module, alone and in the middleware-free lockstep loop."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hdforce.config import load_config
from hdforce.control_law import JointModuleLaw, LocalNominalModel, ModuleSample
from hdforce.controller_gains import gains_for
from hdforce.reference import TaskReference

CONFIG_A = "config/config_a.yaml"
CONFIG_B = "config/config_b.yaml"
IDEAL_A = "config/ideal/config_a.yaml"
IDEAL_B = "config/ideal/config_b.yaml"


def _samples(n: int) -> list[ModuleSample]:
    rng = np.random.default_rng(0)
    out = []
    for k in range(n):
        q = 1.0 + 0.01 * math.sin(0.01 * k) + 1e-5 * rng.normal()
        out.append(ModuleSample(stamp=k * 1e-3, motor_angle=100.0 * (q + 0.0017),
                                motor_velocity=1.0 + 0.1 * rng.normal(), link_angle=q,
                                link_velocity=0.01 * math.cos(0.01 * k)))
    return out


def test_same_samples_give_bit_identical_commands() -> None:
    cfg = load_config(CONFIG_A)
    g = gains_for(cfg)
    a = JointModuleLaw(cfg, "joint1", g, None)
    b = JointModuleLaw(cfg, "joint1", g, None)
    samples = _samples(300)
    ca = [a.update(s, 1e-3) for s in samples]
    cb = [b.update(s, 1e-3) for s in samples]
    assert [c.motor_torque for c in ca] == [c.motor_torque for c in cb]
    assert [c.telemetry.values() for c in ca] == [c.telemetry.values() for c in cb]
    # reset gives the same stream again
    a.reset()
    again = [a.update(s, 1e-3).motor_torque for s in samples]
    assert again == [c.motor_torque for c in ca]


def test_commands_saturate_and_stay_finite() -> None:
    cfg = load_config(CONFIG_A)
    law = JointModuleLaw(cfg, "joint1", gains_for(cfg), None)
    limit = cfg.nominal.module("joint1").motor_torque_limit
    # a huge position error
    for k in range(50):
        c = law.update(ModuleSample(k * 1e-3, motor_angle=100.0 * 2.5, link_angle=2.5,
                                    motor_velocity=0.0, link_velocity=0.0), 1e-3)
        assert math.isfinite(c.motor_torque)
        assert abs(c.motor_torque) <= limit
    assert c.telemetry.saturated == 1.0


def test_wrong_gain_shapes_are_refused() -> None:
    cfg = load_config(CONFIG_A)
    g = gains_for(cfg)
    bad = dataclasses.replace(g, C_c=np.zeros((2, g.A_c.shape[0])))
    with pytest.raises(ValueError, match="shapes"):
        JointModuleLaw(cfg, "joint1", bad, None)
    law = JointModuleLaw(cfg, "joint1", g, None)
    with pytest.raises(ValueError, match="dt"):
        law.update(_samples(1)[0], 0.0)


def test_nominal_model_uses_the_nominal_parameters_only() -> None:
    cfg = load_config(IDEAL_A)
    heavy = cfg.with_overrides({"nominal": {"joint1": {"link": {"mass": 2.4}}}})
    ref = TaskReference(cfg).at(0.0)
    m_true, _ = LocalNominalModel(cfg, "joint1").terms(1.0, 0.0, ref)
    m_nom, _ = LocalNominalModel(heavy, "joint1").terms(1.0, 0.0, ref)
    # + 0.4 kg at the com (0.5 m): + 0.1 kg m^2 about the joint
    assert m_nom - m_true == pytest.approx(0.4 * 0.25, rel=1e-9)
    assert heavy.plant.module("joint1").link.mass == 2.0


def test_paper_literal_law_is_a_different_law() -> None:
    cfg = load_config(CONFIG_A)
    lit = cfg.with_overrides({"controller": {"law": "paper_literal"}})
    g = gains_for(cfg)
    a = JointModuleLaw(cfg, "joint1", g, None)
    b = JointModuleLaw(lit, "joint1", g, None)
    samples = _samples(50)
    ta = [a.update(s, 1e-3).motor_torque for s in samples]
    tb = [b.update(s, 1e-3).motor_torque for s in samples]
    assert all(math.isfinite(x) for x in tb)
    assert ta != tb


@pytest.mark.parametrize("path", [IDEAL_A, IDEAL_B])
def test_free_space_tracking_in_the_lockstep_loop(path: str) -> None:
    from hdforce.closed_loop import simulate

    cfg = load_config(path)
    rec = simulate(cfg, 1.0, constrained=False)
    ref = TaskReference(cfg)
    qd = np.array([ref.at(float(t)).q_d for t in rec.time])
    err = np.abs(rec.link_angle - qd)
    # the law holds every module within 0.5 mrad of its reference from the start
    assert np.max(err) < 5e-4, np.max(err, axis=0)
    # the torque estimate is the model inversion of exact encoders: exact to 1e-9 N m
    assert np.max(np.abs(rec.tau_hat - rec.joint_torque)) < 1e-6


def _model_error(rec: object, joint: int, window: float) -> float:
    """rms of the module's acceleration model error: the true link acceleration (from the
    ground-truth velocity) minus what the module's model predicts, f̂ + ĥ + ω̂ + ĝ τ (the
    nominal model plus the networks, τ the true transmitted torque), over t >= window."""
    from hdforce.evaluation import RunRecord

    assert isinstance(rec, RunRecord) and rec.link_velocity is not None
    tele = rec.telemetry[rec.names[joint]]
    col = {n: tele[:, k] for k, n in enumerate(rec.telemetry_fields)}
    qdd = np.gradient(rec.link_velocity[:, joint], rec.time)
    pred = col["f_hat"] + col["h_hat"] + col["omega_hat"] \
        + col["g_hat"] * rec.joint_torque[:, joint]
    sel = rec.time >= window
    return float(np.sqrt(np.mean((qdd - pred)[sel] ** 2)))


def test_local_model_networks_learn_the_coupling() -> None:
    """``controller.model: local`` on the ideal config a, free space: the coupling of the other
    link (its inertia, motion and gravity, left out of module 1's own-link model) is learned by
    f̂, ĝ, ĥ, ω̂ with the shipped rates: the model error of module 1 falls, against the same run
    with every rate 0 (the nominal own-link model alone: its error is the coupling itself)."""
    from hdforce.closed_loop import simulate

    cfg = load_config(IDEAL_A).with_overrides(
        {"controller": {"model": "local"}, "task": {"smooth_start": 0.5}})
    off = cfg.with_overrides({"controller": {"rbf": {
        "f": {"rate": 0.0}, "g": {"rate": 0.0}, "h": {"rate": 0.0}, "omega_rate": 0.0}}})
    g = gains_for(cfg)
    on_rec = simulate(cfg, 3.0, constrained=False, gains=g)
    off_rec = simulate(off, 3.0, constrained=False, gains=g)
    e_on, e_off = _model_error(on_rec, 0, 1.5), _model_error(off_rec, 0, 1.5)
    print(f"module 1 acceleration model error rms: {e_off:.3g} rad/s² (rates 0) -> "
          f"{e_on:.3g} rad/s² (learning)")
    assert e_off > 1.0            # the coupling is there: own-link model alone is wrong
    assert e_on < 0.5 * e_off   # measured: 21.7 -> 5.11 rad/s²
    # bounded: the g multiplier stays in its band, the weights within their bound
    law = JointModuleLaw(cfg, "joint1", g, None)
    tele = on_rec.telemetry["joint1"][:, on_rec.telemetry_fields.index("g_hat")]
    g0 = 1.0 / law.nominal.own_inertia
    assert np.all(tele >= 0.5 * g0 - 1e-12) and np.all(tele <= 2.0 * g0 + 1e-12)


def test_local_model_is_the_own_link_only() -> None:
    cfg = load_config(IDEAL_A).with_overrides({"controller": {"model": "local"}})
    ref = TaskReference(cfg).at(0.0)
    for joint in cfg.joint_names:
        link = cfg.nominal.module(joint).link
        model = LocalNominalModel(cfg, joint)
        m0, demand = model.terms(0.7, 0.0, ref)
        assert m0 == pytest.approx(link.inertia + link.mass * link.com ** 2, rel=1e-12)
        # module 1 (on the base) and module 2 (base-mounted): the angle is absolute
        assert demand == pytest.approx(link.mass * link.com * 9.81 * math.cos(0.7), rel=1e-12)
    # a serial module further out does not know its absolute angle: no own gravity
    b = load_config(IDEAL_B).with_overrides({"controller": {"model": "local"}})
    m0, demand = LocalNominalModel(b, "joint2").terms(2.0, 0.0, TaskReference(b).at(0.0))
    link = b.nominal.module("joint2").link
    assert demand == 0.0
    assert m0 == pytest.approx(link.inertia + link.mass * link.com ** 2, rel=1e-12)

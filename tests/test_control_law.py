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

"""The controllers cannot see the plant: a module is handed its nominal data, the task, its gains
and its baseline, and nothing of what the simulator knows."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from hdforce_sim.physics import Physics

from hdforce.config import ConfigError, load_config, parse_config
from hdforce.control_law import JointModuleLaw, ModuleSample
from hdforce.controller_gains import gains_for

ROOT = Path(__file__).resolve().parents[1]


def _recorded_samples(steps: int) -> list[tuple[float, list[float], list[float]]]:
    """Encoder samples of the realistic config a, driven by its own laws (free space)."""
    cfg = load_config(ROOT / "config" / "config_a.yaml")
    laws = [JointModuleLaw(cfg, j, gains_for(cfg), None) for j in cfg.joint_names]
    out = []
    with Physics(cfg, constrained=False) as ph:
        for _ in range(steps):
            s = ph.sample()
            out.append((s.stamp, s.motor_angle.tolist(), s.link_angle.tolist()))
            ph.set_motor_torques(np.array([
                law.update(ModuleSample(s.stamp, s.motor_angle[i], s.link_angle[i]),
                           1e-3).motor_torque for i, law in enumerate(laws)]))
            ph.step()
    return out


def test_two_plants_the_controllers_are_not_told_give_bit_identical_commands() -> None:
    base = load_config(ROOT / "config" / "config_a.yaml")
    raw = copy.deepcopy(base.raw)
    for m in raw["plant"]["modules"]:
        # a different drive, a different arm, different sensors: all plant only
        m["harmonic_drive"]["K_fo"] = 7.5e3          # nominal says 1.0e4
        m["link"]["mass"] *= 1.3                     # nominal gives the design masses
        m["friction"]["link_coulomb"] = 0.4
        m["transmission"] = {"compliance": "catalog",
                             "catalog": {"K1": 6e3, "K2": 9e3, "K3": 1e4, "T1": 3, "T2": 12},
                             "kinematic_error": [{"order": 2, "amplitude": 3e-4}],
                             "hysteresis": {"torque": 0.2}, "damping": 9.0}
        m["encoders"] = dict(m["encoders"], link_noise_std=5e-6)
    other = parse_config(raw, "other.yaml")
    assert other.plant != base.plant
    samples = _recorded_samples(400)
    out = []
    for cfg in (base, other):
        g = gains_for(cfg)
        laws = [JointModuleLaw(cfg, j, g, None) for j in cfg.joint_names]
        cmds = []
        for stamp, ma, la in samples:
            for i, law in enumerate(laws):
                c = law.update(ModuleSample(stamp, ma[i], la[i]), 1e-3)
                cmds.append((c.motor_torque, tuple(c.telemetry.values())))
        out.append(cmds)
    assert out[0] == out[1]
    # and the plant is not silently ignored: the law does depend on what it is told
    told = base.with_overrides({"nominal": {"joint1": {"harmonic_drive": {"K_fo": 9.0e3}}}})
    law = JointModuleLaw(told, "joint1", gains_for(told), None)
    first = [law.update(ModuleSample(s, ma[0], la[0]), 1e-3).motor_torque
             for s, ma, la in samples[:50]]
    assert first != [c[0] for c in out[0][0:100:2]]


def test_the_law_keeps_only_the_controller_view() -> None:
    cfg = load_config(ROOT / "config" / "config_a.yaml")
    law = JointModuleLaw(cfg, "joint2", gains_for(cfg), None)
    assert law.config.plant == cfg.nominal
    assert "plant" not in law.config.raw
    assert all(m.transmission.ideal for m in law.config.plant.modules)
    assert not all(m.transmission.ideal for m in cfg.plant.modules)


def test_plant_only_drive_effects_cannot_be_told_to_a_controller() -> None:
    raw = copy.deepcopy(load_config(ROOT / "config" / "config_a.yaml").raw)
    raw["nominal"]["joint1"]["transmission"] = {"damping": 1.0}
    with pytest.raises(ConfigError, match=r"nominal.joint1.transmission: is plant only"):
        parse_config(raw, "bad.yaml")

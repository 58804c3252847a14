"""The MuJoCo model builder, the passive-force backends and the Physics API."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import hdforce_sim
import numpy as np
import pytest
from hdforce_sim import passive
from hdforce_sim.physics import Physics

from hdforce.config import Config, load_config, parse_config
from hdforce.errors import ConfigError, SimulationError
from hdforce.harmonic_drive import Compliance

ROOT = Path(__file__).resolve().parents[1]


#: The paper's idealized configurations: these tests check the physics of the model itself
#: (the realistic drive effects are tested in tests/test_plant_drive.py).
IDEAL = ROOT / "config" / "ideal"


def _raw(name: str = "config_a.yaml") -> dict[str, Any]:
    return copy.deepcopy(load_config(IDEAL / name).raw)


def _chain_config(n: int, constraint: dict[str, Any] | None = None,
                  mountings: list[str] | None = None) -> Config:
    """An n-module chain built from the ideal config_a's modules (links of 0.4 m)."""
    raw = _raw()
    proto = raw["plant"]["modules"][0]
    mods = []
    for i in range(n):
        m = copy.deepcopy(proto)
        m["name"] = f"j{i}"
        m["mounting"] = (mountings or ["serial"] * n)[i]
        m["link"] = {"length": 0.4, "mass": 1.0, "com": 0.2, "inertia": 0.0134}
        mods.append(m)
    raw["plant"]["modules"] = mods
    raw["task"]["references"] = {f"j{i}": {"type": "constant", "value": 0.3} for i in range(n)}
    raw["initial_state"] = {"q": {f"j{i}": 0.3 for i in range(n)}}
    raw["constraint"] = constraint or {"type": "none"}
    return parse_config(raw, f"<chain{n}>")


@pytest.mark.parametrize("n", [2, 3, 6])
def test_chains_of_any_length_build_and_step(n: int) -> None:
    cfg = _chain_config(n)
    ph = Physics(cfg)
    assert ph.n == n and ph.names == tuple(f"j{i}" for i in range(n))
    assert ph.model.nv == 2 * n and ph.model.nu == n
    gt0 = ph.ground_truth()
    np.testing.assert_allclose(gt0.link_angle, 0.3, atol=1e-15)
    # static gravity torque carried by the deflections: commanding tau/N holds the arm
    ph.set_motor_torques(gt0.joint_torque / 100.0)
    for _ in range(200):
        ph.step()
    assert ph.time == pytest.approx(0.2)
    gt = ph.ground_truth()
    assert np.all(np.abs(gt.link_angle - 0.3) < 2e-3)
    assert gt.constraint_force == 0.0 and np.all(gt.constraint_torque == 0.0)
    ph.close()


def test_three_module_chain_on_a_circle_with_a_base_module() -> None:
    probe = _chain_config(3, mountings=["serial", "base", "serial"])
    p = Physics(probe)
    radius = float(np.linalg.norm(p.ground_truth().end_effector))
    p.close()
    cfg = _chain_config(3, {"type": "circle", "center": [0.0, 0.0], "radius": radius},
                        mountings=["serial", "base", "serial"])
    ph = Physics(cfg)
    hold = ph.ground_truth().joint_torque / 100.0
    for k in range(300):
        ph.set_motor_torques(hold + np.array([0.02, -0.02, 0.01]) * np.sin(0.01 * k))
        ph.step()
    gt = ph.ground_truth()
    assert abs(np.linalg.norm(gt.end_effector) - radius) < 1e-5  # stays on the circle
    # the environment's force is radial and tau_c = J_phi^T f
    u = gt.end_effector / np.linalg.norm(gt.end_effector)
    assert abs(gt.normal_force @ np.array([-u[1], u[0]])) < 1e-9 * max(1, abs(
        gt.constraint_force))
    np.testing.assert_allclose(gt.normal_force @ u, gt.constraint_force, atol=1e-9)
    J = ph.built.phi.jacobian(gt.link_angle)
    np.testing.assert_allclose(gt.constraint_torque, J * gt.constraint_force, atol=2e-3)
    ph.close()


def test_bad_configurations_raise_one_line_errors() -> None:
    with pytest.raises(SimulationError, match=r"at most 16 modules") as e1:
        Physics(_chain_config(17))
    assert "\n" not in str(e1.value)
    raw = _raw()
    raw["initial_state"]["q"]["joint1"] = 0.5  # off the wall x = 1
    with pytest.raises(SimulationError, match=r"initial_state.q: is off the line") as e2:
        Physics(parse_config(raw, "bad.yaml"))
    assert "\n" not in str(e2.value) and str(e2.value).startswith("bad.yaml")
    raw = _raw()
    raw["plant"]["modules"][1]["link"]["mass"] = -1.0
    with pytest.raises(ConfigError, match=r"plant.modules\[1\].link.mass"):
        parse_config(raw, "bad.yaml")


def _random_states(ph: Physics, rng: np.random.Generator,
                   count: int) -> list[tuple[Any, Any, Any]]:
    b = ph.built
    out = []
    limits = [Compliance(m.harmonic_drive, m.gear_ratio) for m in ph.config.plant.modules]
    for k in range(count):
        qpos = rng.uniform(-3, 3, ph.model.nq)
        qvel = rng.uniform(-5, 5, ph.model.nv)
        act = rng.uniform(-0.5, 0.5, ph.model.na)
        q = b.chain.module_from_relative(qpos[b.link_qadr])
        # deflections up to beyond the model limit (linear continuation)
        scale = 1.3 if k % 3 == 0 else 0.9
        delta = np.array([c.deflection(c.tau_model_limit) * scale * rng.uniform(-1, 1)
                          for c in limits])
        qpos[b.rotor_qadr] = ph.gear_ratios * (q + delta)
        out.append((qpos, qvel, act))
    return out


def _with_drive_effects(cfg: Config) -> Config:
    """Every plant-only drive effect on, with a catalog spring on every other module."""
    raw = copy.deepcopy(cfg.raw)
    for i, m in enumerate(raw["plant"]["modules"]):
        m["transmission"] = {
            "compliance": "catalog" if i % 2 else "paper",
            "catalog": {"K1": 6.7e3, "K2": 1.1e4, "K3": 1.2e4, "T1": 2.9, "T2": 10.8},
            "kinematic_error": [{"order": 1, "amplitude": 5e-5, "phase": 0.3},
                                {"order": 2, "amplitude": 1.2e-4, "phase": -1.0}],
            "hysteresis": {"torque": 0.8, "stiffness": 5e4},
            "damping": 3.0, "friction": {"coulomb": 2e-3, "load": 0.01}}
    return parse_config(raw, "effects.yaml")


@pytest.mark.skipif(passive.backend().kind != "c", reason="no C compiler")
@pytest.mark.parametrize("n,mount,effects", [(2, ["serial", "base"], False), (6, None, False),
                                             (2, ["serial", "base"], True), (3, None, True)])
def test_c_and_python_callbacks_give_the_same_forces(n: int, mount: list[str] | None,
                                                     effects: bool) -> None:
    cfg = _chain_config(n, mountings=mount)
    if effects:
        cfg = _with_drive_effects(cfg)
    ph = Physics(cfg)
    ph.set_brake(1, True)
    assert (Path(hdforce_sim.__file__).parent / "passive.c").is_file()
    be = passive.backend()
    py = passive.python_evaluator()
    paper = [Compliance(m.harmonic_drive, m.gear_ratio) for m in cfg.plant.modules]
    for qpos, qvel, act in _random_states(ph, np.random.default_rng(11), 60):
        fc, tc = be.eval(ph.params, qpos, qvel, act, ph.model.nv, n)
        fp, tp = py(ph.params, qpos, qvel, act, ph.model.nv, n)
        np.testing.assert_allclose(fc, fp, rtol=0, atol=1e-12 * max(1.0, np.abs(fp).max()))
        np.testing.assert_allclose(tc, tp, rtol=0, atol=1e-12 * max(1.0, np.abs(tp).max()))
        if not effects:
            # Every effect off: the simulator's own spring is the paper's law exactly (the
            # controllers' implementation, hdforce.harmonic_drive, is the reference here).
            assert ph.model.na == 0
            dl = qpos[ph.built.rotor_qadr] / ph.gear_ratios \
                - ph.built.chain.module_from_relative(qpos[ph.built.link_qadr])
            want = [c.simulator_torque(float(x)) for c, x in zip(paper, dl, strict=True)]
            np.testing.assert_allclose(tc[:, 0], want, rtol=0,
                                       atol=1e-12 * max(1.0, np.abs(want).max()))
            np.testing.assert_array_equal(tc[:, 2:], 0.0)
    ph.close()


def test_motor_torques_saturate_and_reject_bad_values() -> None:
    ph = Physics(load_config(IDEAL / "config_a.yaml"))
    applied = ph.set_motor_torques(np.array([5.0, -0.5]))
    np.testing.assert_array_equal(applied, [1.5, -0.5])
    np.testing.assert_array_equal(ph.ground_truth().motor_torque, [1.5, -0.5])
    for bad in (np.array([np.nan, 0.0]), np.array([0.0, np.inf]), np.zeros(3)):
        with pytest.raises(ValueError):
            ph.set_motor_torques(bad)
    ph.close()


def _noisy_config() -> Config:
    raw = _raw()
    for m in raw["plant"]["modules"]:
        m["encoders"] = {"motor_bits": 17, "link_bits": 20, "motor_noise_std": 1e-4,
                         "link_noise_std": 2e-6, "publish_velocity": True}
    return parse_config(raw, "noisy")


def _run(ph: Physics, steps: int, truth_every: int = 0) -> list[np.ndarray]:
    out = []
    hold = ph.ground_truth().joint_torque / 100.0 if truth_every else None
    base = np.array([0.1325, 0.0338])
    for k in range(steps):
        s = ph.sample()
        out.append(np.concatenate([[s.stamp], s.motor_angle, s.motor_velocity, s.link_angle,
                                   s.link_velocity]))
        ph.set_motor_torques(base + 0.01 * np.sin(0.02 * k + s.link_angle))
        if truth_every and k % truth_every == 0:
            assert hold is not None
            ph.ground_truth()
        ph.step()
    return out


def test_runs_are_deterministic_and_ground_truth_has_no_side_effect() -> None:
    cfg = _noisy_config()
    a = Physics(cfg, seed=5)
    b = Physics(cfg, seed=5)
    ra = _run(a, 300)
    rb = _run(b, 300, truth_every=7)  # interleaved instances, ground truth queried
    assert all(np.array_equal(x, y) for x, y in zip(ra, rb, strict=True))
    a.reset()
    assert all(np.array_equal(x, y) for x, y in zip(ra, _run(a, 300), strict=True))
    c = Physics(cfg, seed=6)
    assert not all(np.array_equal(x, y) for x, y in zip(ra, _run(c, 300), strict=True))
    for p in (a, b, c):
        p.close()


def test_encoders_quantize_and_add_noise() -> None:
    cfg = _noisy_config()
    ph = Physics(cfg, seed=1)
    res_m, res_l = 2 * np.pi / 2**17, 2 * np.pi / 2**20
    errs_l = []
    for _ in range(200):
        ph.step()
        s = ph.sample()
        q, _ = ph.module_angles()
        th = ph.data.qpos[ph.built.rotor_qadr]
        np.testing.assert_allclose(s.motor_angle / res_m, np.round(s.motor_angle / res_m),
                                   atol=1e-6)
        np.testing.assert_allclose(s.link_angle / res_l, np.round(s.link_angle / res_l),
                                   atol=1e-6)
        vres = res_l / ph.control_period
        np.testing.assert_allclose(s.link_velocity / vres, np.round(s.link_velocity / vres),
                                   atol=1e-6)
        assert np.all(np.abs(s.motor_angle - th) < 8e-4)
        errs_l.append(s.link_angle - q)
    std = float(np.std(np.array(errs_l)))
    assert 1.5e-6 < std < 3e-6  # noise 2e-6 plus the 6e-6 rad quantization step's 1.7e-6
    ph.close()


def test_brake_holds_the_rotor() -> None:
    ph = Physics(load_config(IDEAL / "config_a.yaml"), constrained=False)
    ph.set_brake(0, True)
    ph.set_brake(1, True)
    b = ph.built
    th0 = ph.data.qpos[b.rotor_qadr].copy()
    ph.set_motor_torques(np.array([0.5, -0.5]))  # the brake must resist this too
    for _ in range(500):
        ph.step()
    assert np.all(np.abs(ph.data.qpos[b.rotor_qadr] - th0) < 0.03)  # 0.5 / k_b = 0.017
    assert np.all(np.abs(ph.data.qvel[b.rotor_dadr]) < 1e-2)
    ph.set_brake(0, False)
    ph.set_brake(1, False)
    for _ in range(100):
        ph.step()
    assert np.all(np.abs(ph.data.qpos[b.rotor_qadr] - th0) > 1.0)  # released: spins away
    ph.close()


def test_closed_instance_no_longer_gets_forces() -> None:
    ph = Physics(load_config(IDEAL / "config_a.yaml"), constrained=False)
    s1 = ph.forward_scratch()
    assert np.any(s1.qfrc_passive != 0.0)
    ph.close()
    s2 = ph.forward_scratch()
    np.testing.assert_array_equal(s2.qfrc_passive, 0.0)


def test_python_fallback_runs_the_same_trajectory() -> None:
    code = (
        "import json, numpy as np\n"
        "from hdforce.config import load_config\n"
        "from hdforce_sim.physics import Physics\n"
        f"ph = Physics(load_config({str(IDEAL / 'config_a.yaml')!r}))\n"
        "ph.set_motor_torques(np.array([0.14, 0.03]))\n"
        "for _ in range(50): ph.step()\n"
        "s = ph.sample()\n"
        "print(json.dumps([ph.passive_backend, list(s.motor_angle) + list(s.link_angle)]))\n")
    outs = {}
    for kind in ("python", "c"):
        env = {k: v for k, v in os.environ.items() if k not in ("CC", "HDFORCE_SIM_PASSIVE")}
        if kind == "python":  # no C compiler: falls back with one warning
            env["CC"] = "/nonexistent/cc"
        res = subprocess.run([sys.executable, "-c", code + code.split("\n", 3)[3]],
                             capture_output=True, text=True, env=env, timeout=120, check=True)
        outs[kind] = json.loads(res.stdout.strip().splitlines()[-1])
        if kind == "python":
            assert res.stderr.count("pure-Python passive-force callback") == 1
    assert outs["python"][0] == "python" and outs["c"][0] == "c"
    np.testing.assert_allclose(outs["python"][1], outs["c"][1], rtol=0, atol=1e-12)


def test_joint_cosine_on_a_base_mounted_module_holds_its_absolute_angle() -> None:
    raw = _raw()  # joint2 is base-mounted: q2 = r1 + r2
    raw["constraint"] = {"type": "joint_cosine", "joint": "joint2", "offset": -0.5 * np.cos(1.0),
                         "coefficient": 0.5}
    cfg = parse_config(raw, "base_cosine")
    ph = Physics(cfg)
    assert ph.built.held_angle == pytest.approx(1.0, abs=1e-15)
    hold = ph.ground_truth().joint_torque / 100.0
    r_seen = []
    for k in range(400):
        ph.set_motor_torques(hold + np.array([0.05, 0.08]) * np.sin(0.02 * k))
        ph.step()
        r_seen.append(ph.data.qpos[ph.built.link_qadr[0]])
    gt = ph.ground_truth()
    assert max(r_seen) - min(r_seen) > 0.01  # joint1 moved (and r2 with it) ...
    assert abs(gt.link_angle[1] - 1.0) < 1e-5  # ... while module 2's absolute angle is held
    assert abs(gt.constraint_torque[1]) > 0.5  # the environment works on module 2 only
    assert abs(gt.constraint_torque[0]) < 1e-6 * abs(gt.constraint_torque[1]) + 1e-9
    ph.close()


def test_instances_with_different_parameters_run_interleaved_independently() -> None:
    cfg_a = load_config(IDEAL / "config_a.yaml")
    raw = _raw()
    for m in raw["plant"]["modules"]:
        m["harmonic_drive"]["K_fo"] = 2.0e4
        m["gear_ratio"] = 80.0
    cfg_b = parse_config(raw, "stiffer")
    cmd = np.array([0.16, 0.05])

    def traj(ph: Physics, other: Physics | None) -> np.ndarray:
        out = []
        for _ in range(200):
            ph.set_motor_torques(cmd)
            ph.step()
            if other is not None:
                other.set_motor_torques(cmd)
                other.step()
            out.append(ph.ground_truth().joint_torque)
        return np.array(out)

    a = Physics(cfg_a)
    alone = traj(a, None)
    a.reset()
    b = Physics(cfg_b)
    b_alone = traj(b, None)
    b.reset()
    np.testing.assert_array_equal(traj(a, b), alone)  # b's parameters never leak into a
    b.reset()
    a.reset()
    np.testing.assert_array_equal(traj(b, a), b_alone)
    assert np.max(np.abs(alone - b_alone)) > 1e-3  # they are different systems
    a.close()
    b.close()

"""Tier 1: the simulator's own drive model against independent references.

* The spring laws' inverses (bisection in ``hdforce_sim.drive`` vs Newton in ``passive.c``) and
  the catalog curve against its defining break points.
* Every effect on, one module: the MuJoCo trajectory (RK4, the C callbacks, hysteresis as an
  actuator activation) against the same ODE written out here and integrated by scipy's
  ``solve_ivp`` (DOP853) at a tight tolerance.
* Dahl hysteresis: the energy dissipated per cycle of a prescribed deflection, with the C
  library's hysteresis rate integrated along it, against the closed-form loop area.
* Kinematic error: the ground truth's deflection against the Fourier series at the rotor angle.
"""

from __future__ import annotations

import ctypes
import math
from typing import Any

import numpy as np
import pytest
from hdforce_sim import passive
from hdforce_sim.drive import CatalogSpring, PaperSpring
from hdforce_sim.physics import Physics
from scipy.integrate import solve_ivp

from hdforce.config import Config, parse_config

N = 100.0
J_ROTOR = 3.0e-5
LINK_MASS, LINK_COM, LINK_INERTIA = 1.0, 0.2, 0.0134
HARMONICS = [(1, 4.0e-5, 0.4), (2, 1.2e-4, -0.9)]
TAU_H, SIGMA_H = 0.8, 5.0e4
DAMPING = 2.0
DRIVE_COULOMB, DRIVE_LOAD = 5.0e-4, 0.01
MOTOR_VISCOUS, MOTOR_COULOMB = 1.0e-5, 1.0e-3
LINK_VISCOUS, LINK_COULOMB = 0.2, 0.1
VSCALE = 0.01
RATE_MAX = 1.0 / 0.0005
CATALOG = {"K1": 6.7e3, "K2": 1.1e4, "K3": 1.2e4, "T1": 0.5, "T2": 1.5}


def _one_module(compliance: str = "paper", effects: bool = True,
                hysteresis: bool = True) -> Config:
    trans: dict[str, Any] = {"compliance": compliance}
    if compliance == "catalog":
        trans["catalog"] = dict(CATALOG)
    if effects:
        trans.update({
            "kinematic_error": [{"order": o, "amplitude": a, "phase": p}
                                for o, a, p in HARMONICS],
            "damping": DAMPING,
            "friction": {"coulomb": DRIVE_COULOMB, "load": DRIVE_LOAD}})
        if hysteresis:
            trans["hysteresis"] = {"torque": TAU_H, "stiffness": SIGMA_H}
    raw = {
        "name": "rig",
        "plant": {"gravity": [0.0, 0.0], "modules": [{
            "name": "j0", "mounting": "serial", "gear_ratio": N,
            "harmonic_drive": {"K_fo": 1.0e4, "C_f": 0.01, "K_go": 4.0, "C_g": 2.0},
            "rotor_inertia": J_ROTOR, "rotor_mass": 0.2,
            "friction": {"link_viscous": LINK_VISCOUS, "link_coulomb": LINK_COULOMB,
                         "motor_viscous": MOTOR_VISCOUS, "motor_coulomb": MOTOR_COULOMB,
                         "coulomb_velocity_scale": VSCALE},
            "motor_torque_limit": 1.5,
            "link": {"length": 0.4, "mass": LINK_MASS, "com": LINK_COM,
                     "inertia": LINK_INERTIA},
            "transmission": trans}]},
        "constraint": {"type": "none"},
        "task": {"references": {"j0": {"type": "constant", "value": 0.0}},
                 "force": {"type": "constant", "value": 0.0}},
        "initial_state": {"q": {"j0": 0.0}},
        "simulation": {"physics_dt": 0.0005, "control_period": 0.001},
        "controller": {"law": "project"},
    }
    return parse_config(raw, "<rig>")


def _motor_torque(t: float) -> float:
    return 0.02 * math.sin(9.0 * t) + 0.01 * math.sin(23.0 * t + 0.3)


def _reference_rhs(spring: PaperSpring | CatalogSpring, hysteresis: bool) -> Any:
    """The one-module ODE, written out: x = [theta, w, q, v, z]."""
    i_link = LINK_INERTIA + LINK_MASS * LINK_COM ** 2

    def rhs(t: float, x: np.ndarray) -> list[float]:
        th, w, q, v, z = x
        ke = sum(a * math.sin(o * th + p) for o, a, p in HARMONICS)
        dke = sum(a * o * math.cos(o * th + p) for o, a, p in HARMONICS)
        delta = th / N + ke - q
        ddelta = w * (1.0 / N + dke) - v
        zz = z if hysteresis else 0.0
        tau = spring.torque(delta) + zz + DAMPING * ddelta
        sm = math.tanh(w / (N * VSCALE))
        rotor = (_motor_torque(math.floor(t / 1e-3 + 1e-9) * 1e-3) - tau / N - tau * dke
                 - MOTOR_VISCOUS * w - MOTOR_COULOMB * sm
                 - (DRIVE_COULOMB + DRIVE_LOAD * abs(tau) / N) * sm)
        link = tau - LINK_VISCOUS * v - LINK_COULOMB * math.tanh(v / VSCALE)
        rate = SIGMA_H * abs(ddelta) / TAU_H        # relaxation rate, capped at 1/physics_dt
        if not hysteresis:
            dz = 0.0
        elif rate <= RATE_MAX:
            dz = SIGMA_H * (ddelta - abs(ddelta) * zz / TAU_H)
        else:
            dz = RATE_MAX * (math.copysign(TAU_H, ddelta) - zz)
        return [w, rotor / J_ROTOR, v, link / i_link, dz]

    return rhs


@pytest.mark.parametrize("compliance,hysteresis", [("paper", True), ("catalog", True)])
def test_every_effect_against_an_independent_ode_solution(compliance: str,
                                                          hysteresis: bool) -> None:
    cfg = _one_module(compliance, hysteresis=hysteresis)
    ph = Physics(cfg)
    b = ph.built
    assert ph.model.na == (1 if hysteresis else 0)
    spring = ph.springs[0]
    d = ph.data
    x0 = [float(d.qpos[b.rotor_qadr[0]]), 0.0, float(d.qpos[b.link_qadr[0]]), 0.0, 0.0]
    steps = 150  # 0.15 s, the command held over each 1 ms period
    hist = []
    for k in range(steps):
        ph.set_motor_torques(np.array([_motor_torque(k * 1e-3)]))
        ph.step()
        z = float(d.act[0]) if hysteresis else 0.0
        hist.append([float(d.qpos[b.rotor_qadr[0]]), float(d.qvel[b.rotor_dadr[0]]),
                     float(d.qpos[b.link_qadr[0]]), float(d.qvel[b.link_dadr[0]]), z])
    ph.close()
    # Integrate period by period so that the held command's steps are resolved exactly.
    ref = []
    x = np.array(x0)
    rhs = _reference_rhs(spring, hysteresis)
    for k in range(steps):
        sol = solve_ivp(rhs, (k * 1e-3, (k + 1) * 1e-3), x, method="DOP853", rtol=1e-10,
                        atol=1e-13)
        x = sol.y[:, -1]
        ref.append(x.copy())
    got = np.array(hist)
    want = np.array(ref)
    # motion happened, and every effect was exercised
    assert np.ptp(want[:, 2]) > 1e-3
    if hysteresis:
        assert np.max(np.abs(want[:, 4])) > 0.3 * TAU_H
    scale = np.max(np.abs(want), axis=0)
    err = np.max(np.abs(got - want), axis=0) / scale
    # RK4 at 0.5 ms against DOP853 (measured): angles ~1e-7, velocities ~1e-5 and the
    # hysteresis state 4e-4 (paper) / 1.1e-3 (catalog) of its peak. |δ̇| has a kink at every
    # reversal (and the catalog curve at its breaks), where RK4 loses its order; the error is
    # the integrator's, not the model's: halving physics_dt twice took the hysteresis error
    # from 1.6e-4 to 5.7e-6 N·m (paper) and from 4.3e-4 to 2.3e-6 N·m (catalog), 0.1 s runs.
    assert np.all(err[:4] < 5e-5), err
    assert err[4] < 2e-3, err


def _dahl_loop_area(amplitude: float) -> float:
    """Closed-form area of the steady Dahl loop for a symmetric stroke ±amplitude (N·m·rad)."""
    e = math.exp(-2.0 * SIGMA_H * amplitude / TAU_H)
    z_max = TAU_H * (1.0 - e) / (1.0 + e)
    up = 2.0 * amplitude * TAU_H - (TAU_H + z_max) * (TAU_H / SIGMA_H) * (1.0 - e)
    return 2.0 * up


@pytest.mark.skipif(passive.backend().kind != "c", reason="no C compiler")
@pytest.mark.parametrize("amplitude", [2e-5, 1e-4, 4e-4])
def test_hysteresis_dissipates_the_loop_area_per_cycle(amplitude: float) -> None:
    cfg = _one_module(effects=True)
    # kinematic error off for a clean prescribed deflection
    raw = cfg.raw
    raw["plant"]["modules"][0]["transmission"]["kinematic_error"] = []
    cfg = parse_config(raw, "<rig>")
    ph = Physics(cfg)
    lib = passive.backend().lib
    assert lib is not None
    b = ph.built
    qpos = np.zeros(ph.model.nq)
    qvel = np.zeros(ph.model.nv)
    act = np.zeros(ph.model.na)
    omega = 2.0 * math.pi * 3.0
    n_per = 4000
    dt = 2.0 * math.pi / omega / n_per

    def rate(t: float, z: float) -> float:
        # deflection delta(t) = amplitude sin(omega t) through the link angle, rotor at rest
        qpos[b.link_qadr[0]] = -amplitude * math.sin(omega * t)
        qvel[b.link_dadr[0]] = -amplitude * omega * math.cos(omega * t)
        act[0] = z
        return float(lib.hdf_hysteresis_rate(ctypes.byref(ph.params), 0,
                                             qpos.ctypes.data, qvel.ctypes.data,
                                             act.ctypes.data))

    z = 0.0
    work = 0.0
    for cycle in range(4):
        work = 0.0
        for k in range(n_per):
            t = (cycle * n_per + k) * dt
            k1 = rate(t, z)
            k2 = rate(t + dt / 2, z + dt / 2 * k1)
            k3 = rate(t + dt / 2, z + dt / 2 * k2)
            k4 = rate(t + dt, z + dt * k3)
            z_new = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            ddelta = amplitude * omega * math.cos(omega * (t + dt / 2))
            work += 0.5 * (z + z_new) * ddelta * dt   # ∮ z dδ
            z = z_new
    ph.close()
    want = _dahl_loop_area(amplitude)
    assert want > 0.0
    assert work == pytest.approx(want, rel=2e-4)


def test_spring_laws_invert_and_match_the_callback() -> None:
    paper = PaperSpring(K_fo=9.0e3, C_f=0.01, K_go=4.0, C_g=2.0, N=100.0)
    cat = CatalogSpring(K1=6.7e4, K2=1.1e5, K3=1.2e5, T1=29.0, T2=108.0)
    for tau in np.linspace(-300.0, 300.0, 41):
        assert paper.torque(paper.deflection(float(tau))) == pytest.approx(tau, abs=1e-9)
        assert cat.torque(cat.deflection(float(tau))) == pytest.approx(tau, abs=1e-9)
    # the catalog's break points: deflection T1/K1 at T1, + (T2-T1)/K2 at T2
    assert cat.deflection(29.0) == pytest.approx(29.0 / 6.7e4)
    assert cat.deflection(108.0) == pytest.approx(29.0 / 6.7e4 + 79.0 / 1.1e5)
    # the C callback's spring (Newton / piecewise) against these (bisection / piecewise)
    for compliance in ("paper", "catalog"):
        ph = Physics(_one_module(compliance, effects=False))
        be = passive.backend()
        spring = ph.springs[0]
        b = ph.built
        for delta in np.linspace(-4e-3, 4e-3, 33):
            qpos = np.zeros(ph.model.nq)
            qvel = np.zeros(ph.model.nv)
            qpos[b.rotor_qadr[0]] = N * float(delta)
            _, parts = be.eval(ph.params, qpos, qvel, np.zeros(ph.model.na), ph.model.nv, 1)
            assert parts[0, 0] == pytest.approx(spring.torque(float(delta)), rel=1e-10,
                                                abs=1e-9)
        ph.close()


def test_kinematic_error_enters_the_true_deflection() -> None:
    ph = Physics(_one_module(effects=True, hysteresis=False))
    b = ph.built
    for k in range(50):
        ph.set_motor_torques(np.array([0.05 * math.sin(0.01 * k)]))
        ph.step()
    g = ph.ground_truth()
    th = float(ph.data.qpos[b.rotor_qadr[0]])
    q = float(ph.data.qpos[b.link_qadr[0]])
    ke = sum(a * math.sin(o * th + p) for o, a, p in HARMONICS)
    assert g.kinematic_error[0] == pytest.approx(ke, rel=1e-12)
    assert g.deflection[0] == pytest.approx(th / N + ke - q, rel=1e-12, abs=1e-15)
    assert g.spring_torque[0] == pytest.approx(ph.springs[0].torque(th / N + ke - q),
                                               rel=1e-9)
    assert g.joint_torque[0] == pytest.approx(
        g.spring_torque[0] + g.hysteresis_torque[0] + g.damping_torque[0], rel=1e-12)
    # the encoders see theta_m and q only: the kinematic error is invisible to them
    s = ph.sample()
    assert s.motor_angle[0] == th and s.link_angle[0] == pytest.approx(q)
    assert math.isnan(s.link_velocity[0]) and math.isnan(s.motor_velocity[0])
    ph.close()


def test_braking_the_realistic_plant_mid_motion_stays_stable() -> None:
    """A rotor stopped by its brake makes the deflection rate jump; the hysteresis state must
    stay bounded (it diverged within 4 ms before its relaxation rate was capped)."""
    from pathlib import Path

    from hdforce.config import load_config
    from hdforce.control_law import JointModuleLaw, ModuleSample
    from hdforce.controller_gains import gains_for

    cfg = load_config(Path(__file__).resolve().parents[1] / "config" / "config_a.yaml")
    laws = [JointModuleLaw(cfg, j, gains_for(cfg), None) for j in cfg.joint_names]
    ph = Physics(cfg)
    for _ in range(300):
        s = ph.sample()
        ph.set_motor_torques(np.array([
            law.update(ModuleSample(s.stamp, float(s.motor_angle[i]), float(s.link_angle[i])),
                       1e-3).motor_torque for i, law in enumerate(laws)]))
        ph.step()
    for i in range(ph.n):
        ph.set_brake(i, True)
    ph.set_motor_torques(np.zeros(ph.n))
    tau_h = [m.transmission.hysteresis.torque for m in cfg.plant.modules]
    for _ in range(500):
        ph.step()
        assert np.all(np.abs(ph.data.act) <= np.array(tau_h) * (1 + 1e-9))
    assert np.all(np.isfinite(ph.ground_truth().joint_torque))
    ph.close()

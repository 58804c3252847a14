"""Verification of the MuJoCo physics against independent references written here.

The references (a 2-link arm with two rotors, written from the Lagrangian in absolute angles;
the compliance law eq. 13 and its inverse by bracketing; the rigid-constraint KKT system) share
no code with hdforce_sim.model / hdforce_sim.physics / hdforce_sim.passive.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pytest
from hdforce_sim.physics import Physics
from scipy.integrate import quad
from scipy.optimize import brentq

from hdforce.config import Config, load_config, parse_config
from hdforce.harmonic_drive import Compliance

ROOT = Path(__file__).resolve().parents[1]


def _cfg(name: str) -> Config:
    return load_config(ROOT / "config" / "ideal" / name)   # the physics of the model itself


def _no_friction(cfg: Config) -> Config:
    zero = {"link_viscous": 0.0, "link_coulomb": 0.0, "motor_viscous": 0.0,
            "motor_coulomb": 0.0}
    mods = [dict(m, friction=dict(m["friction"], **zero)) for m in cfg.raw["plant"]["modules"]]
    return cfg.with_overrides({"plant": {"modules": mods}})


def _free(cfg: Config) -> Config:
    raw = copy.deepcopy(cfg.raw)
    raw["constraint"] = {"type": "none"}
    return parse_config(raw, cfg.path)


# --------------------------------------------------------------------------------------------
# Independent reference: 2 links + 2 rotors, coordinates x = (phi1, phi2, r1, r2)


@dataclass
class Ref:
    g: np.ndarray      # (2,)
    m: np.ndarray      # link masses
    c: np.ndarray      # com distances
    inertia: np.ndarray  # link inertias about the com
    length: np.ndarray
    Ir: np.ndarray     # rotor inertias
    mr: np.ndarray     # rotor masses
    base2: bool        # module 2 base-mounted
    N: np.ndarray
    hd: list[tuple[float, float, float, float]]  # (K_fo, C_f, K_go, C_g)
    fr: list[tuple[float, float, float, float, float]]  # link b, link c, motor b, motor c, s

    @staticmethod
    def of(cfg: Config) -> Ref:
        ms = cfg.plant.modules
        return Ref(
            g=np.array(cfg.plant.gravity), m=np.array([x.link.mass for x in ms]),
            c=np.array([x.link.com for x in ms]), inertia=np.array([x.link.inertia for x in ms]),
            length=np.array([x.link.length for x in ms]),
            Ir=np.array([x.rotor_inertia for x in ms]), mr=np.array([x.rotor_mass for x in ms]),
            base2=ms[1].mounting == "base", N=np.array([x.gear_ratio for x in ms]),
            hd=[(x.harmonic_drive.K_fo, x.harmonic_drive.C_f, x.harmonic_drive.K_go,
                 x.harmonic_drive.C_g) for x in ms],
            fr=[(x.friction.link_viscous, x.friction.link_coulomb, x.friction.motor_viscous,
                 x.friction.motor_coulomb, x.friction.coulomb_velocity_scale) for x in ms])

    def A(self) -> np.ndarray:
        """psi = (rotor1 abs, rotor2 abs, theta1, theta2) = A x."""
        A = np.zeros((4, 4))
        A[0, 0] = 1.0
        A[1, 1] = 1.0
        if not self.base2:
            A[1, 2] = 1.0  # rotor 2's stator is link 1
        A[2, 2] = 1.0
        A[3, 2] = A[3, 3] = 1.0
        return A

    def module_T(self) -> np.ndarray:
        """Module angles from (r1, r2)."""
        return np.array([[1.0, 0.0], [1.0, 1.0]]) if self.base2 else np.eye(2)

    def _mr2_on_link1(self) -> float:
        return 0.0 if self.base2 else float(self.mr[1])

    def M(self, x: np.ndarray) -> np.ndarray:
        psi = self.A() @ x
        t1, t2 = psi[2], psi[3]
        h = self.m[1] * self.length[0] * self.c[1]
        Mp = np.zeros((4, 4))
        Mp[0, 0], Mp[1, 1] = self.Ir
        Mp[2, 2] = (self.m[0] * self.c[0] ** 2 + self.inertia[0]
                    + (self.m[1] + self._mr2_on_link1()) * self.length[0] ** 2)
        Mp[3, 3] = self.m[1] * self.c[1] ** 2 + self.inertia[1]
        Mp[2, 3] = Mp[3, 2] = h * math.cos(t2 - t1)
        return self.A().T @ Mp @ self.A()

    def bias(self, x: np.ndarray, xd: np.ndarray) -> np.ndarray:
        A = self.A()
        psi, psid = A @ x, A @ xd
        t1, t2 = psi[2], psi[3]
        h = self.m[1] * self.length[0] * self.c[1]
        e1 = np.array([-math.sin(t1), math.cos(t1)])
        e2 = np.array([-math.sin(t2), math.cos(t2)])
        b = np.zeros(4)
        b[2] = -h * math.sin(t2 - t1) * psid[3] ** 2
        b[3] = h * math.sin(t2 - t1) * psid[2] ** 2
        b[2] -= self.g @ ((self.m[0] * self.c[0]
                           + (self.m[1] + self._mr2_on_link1()) * self.length[0]) * e1)
        b[3] -= self.g @ (self.m[1] * self.c[1] * e2)
        return A.T @ b

    def energy(self, x: np.ndarray, xd: np.ndarray) -> tuple[float, float]:
        """(kinetic, gravity potential) in J."""
        psi = self.A() @ x
        t1, t2 = psi[2], psi[3]
        u1 = np.array([math.cos(t1), math.sin(t1)])
        u2 = np.array([math.cos(t2), math.sin(t2)])
        p = ((self.m[0] * self.c[0] + (self.m[1] + self._mr2_on_link1()) * self.length[0]) * u1
             + self.m[1] * self.c[1] * u2)
        return 0.5 * float(xd @ self.M(x) @ xd), -float(self.g @ p)

    # compliance law eq. 13 written out again, and its inverse by bracketing
    def deflection(self, i: int, tau: float) -> float:
        K_fo, C_f, K_go, C_g = self.hd[i]
        n = self.N[i]
        return (math.atan(C_f * tau) / (C_f * K_fo)
                + math.copysign(1 - math.exp(-C_g * abs(tau) / n), tau) / (C_g * K_go * n))

    def torque(self, i: int, delta: float) -> float:
        if delta == 0.0:
            return 0.0
        hi = 1.0
        while self.deflection(i, math.copysign(hi, delta)) * math.copysign(1, delta) < abs(
                delta):
            hi *= 2.0
        return float(brentq(lambda t: self.deflection(i, t) - delta, -hi, hi, xtol=1e-13,
                            rtol=4 * np.finfo(float).eps, maxiter=500))

    def spring_energy(self, i: int, delta: float) -> float:
        """V(delta) = tau delta - integral_0^tau deflection(t) dt (Legendre transform)."""
        tau = self.torque(i, delta)
        integral = quad(lambda t: self.deflection(i, t), 0.0, tau, epsabs=1e-14,
                        epsrel=1e-12)[0]
        return tau * delta - integral

    def generalized_force(self, x: np.ndarray, xd: np.ndarray, ctrl: np.ndarray,
                          friction: bool = True) -> np.ndarray:
        """Motor, spring and friction forces on x."""
        T = self.module_T()
        q, qd = T @ x[2:], T @ xd[2:]
        Q = np.zeros(4)
        Qq = np.zeros(2)
        for i in range(2):
            tau = self.torque(i, x[i] / self.N[i] - q[i])
            bl, cl, bm, cm, s = self.fr[i] if friction else (0.0, 0.0, 0.0, 0.0, 1.0)
            Q[i] = ctrl[i] - tau / self.N[i] - bm * xd[i] - cm * math.tanh(xd[i] / s)
            Qq[i] = tau - bl * qd[i] - cl * math.tanh(qd[i] / s)
        Q[2:] = T.T @ Qq
        return Q


def _order(ph: Physics) -> np.ndarray:
    """MuJoCo dof index of each reference coordinate (rotor1, rotor2, link1, link2)."""
    names = [f"{ph.names[0]}/rotor", f"{ph.names[1]}/rotor", f"{ph.names[0]}/link",
             f"{ph.names[1]}/link"]
    return np.array([ph.model.joint(nm).dofadr[0] for nm in names])


def _qorder(ph: Physics) -> np.ndarray:
    names = [f"{ph.names[0]}/rotor", f"{ph.names[1]}/rotor", f"{ph.names[0]}/link",
             f"{ph.names[1]}/link"]
    return np.array([ph.model.joint(nm).qposadr[0] for nm in names])


# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["config_b.yaml", "config_a.yaml"])  # serial-serial, -base
def test_mass_matrix_and_bias_match_the_analytic_model(name: str) -> None:
    cfg = _free(_cfg(name))
    ph = Physics(cfg, constrained=False)
    ref = Ref.of(cfg)
    dof, qadr = _order(ph), _qorder(ph)
    assert ref.base2 == (name == "config_a.yaml")
    rng = np.random.default_rng(7)
    m, d = ph.model, mujoco.MjData(ph.model)
    for _ in range(6):
        x = rng.uniform(-3, 3, 4)
        xd = rng.uniform(-4, 4, 4)
        d.qpos[qadr] = x
        d.qvel[dof] = xd
        mujoco.mj_forward(m, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        np.testing.assert_allclose(full[np.ix_(dof, dof)], ref.M(x), rtol=0, atol=1e-9)
        np.testing.assert_allclose(d.qfrc_bias[dof], ref.bias(x, xd), rtol=0, atol=1e-9)
    ph.close()


def _kkt_multiplier(ref: Ref, x: np.ndarray, xd: np.ndarray, ctrl: np.ndarray,
                    kind: str, cfg: Config) -> float:
    """lambda of  M xdd + b = Q + J^T lambda,  J xdd + Jdot xd = 0  (rigid constraint)."""
    A = ref.A()
    psi, psid = A @ x, A @ xd
    t1, t2 = psi[2], psi[3]
    l1, l2 = ref.length
    if kind == "line":  # n = (1, 0): x_ee - 1
        Jp = np.array([0.0, 0.0, -l1 * math.sin(t1), -l2 * math.sin(t2)])
        jdqd = -l1 * math.cos(t1) * psid[2] ** 2 - l2 * math.cos(t2) * psid[3] ** 2
    else:  # offset + coefficient cos(theta2 - theta1)
        a = cfg.constraint.coefficient
        q2, q2d = t2 - t1, psid[3] - psid[2]
        Jp = np.array([0.0, 0.0, a * math.sin(q2), -a * math.sin(q2)])
        jdqd = -a * math.cos(q2) * q2d ** 2
    J = Jp @ A
    K = np.zeros((5, 5))
    K[:4, :4] = ref.M(x)
    K[:4, 4] = J
    K[4, :4] = J
    rhs = np.concatenate([ref.generalized_force(x, xd, ctrl) - ref.bias(x, xd), [-jdqd]])
    sol = np.linalg.solve(K, rhs)
    return -float(sol[4])


@pytest.mark.parametrize("name", ["config_a.yaml", "config_b.yaml"])
def test_constraint_force_matches_the_lagrange_multiplier(name: str) -> None:
    cfg = _cfg(name)
    ph = Physics(cfg)
    ref = Ref.of(cfg)
    dof, qadr = _order(ph), _qorder(ph)
    G = ph.ground_truth().joint_torque / ref.N
    worst = 0.0
    checked = 0
    for k in range(1, 801):
        t = k * ph.control_period
        # hold against gravity and push/pull on the constraint with a varying torque
        ph.set_motor_torques(G + np.array([0.08 * math.sin(3 * t), -0.05 * math.cos(2 * t)]))
        ph.step()
        if k % 100 == 0:
            gt = ph.ground_truth()
            d = ph.data
            lam = _kkt_multiplier(ref, d.qpos[qadr], d.qvel[dof], d.ctrl[ph.built.actuator],
                                  cfg.constraint.type, cfg)
            err = abs(gt.constraint_force - lam)
            worst = max(worst, err)
            assert err <= max(5e-3, 0.01 * abs(lam)), (t, gt.constraint_force, lam)
            checked += 1
    assert checked == 8
    ph.close()


def test_applied_harmonic_drive_torque_matches_the_compliance_law() -> None:
    cfg = _no_friction(_free(_cfg("config_a.yaml")))
    ph = Physics(cfg, constrained=False)
    comp = [Compliance(m.harmonic_drive, m.gear_ratio) for m in cfg.plant.modules]
    ref = Ref.of(cfg)
    b = ph.built
    T = ref.module_T()
    rng = np.random.default_rng(3)
    d = ph.data
    for tau_target in np.linspace(-0.98 * comp[0].tau_model_limit,
                                  0.98 * comp[0].tau_model_limit, 41):
        r = rng.uniform(-2, 2, 2)
        q = T @ r
        delta = np.array([c.deflection(float(tau_target) * (0.5 + 0.5 * i))
                          for i, c in enumerate(comp)])
        d.qpos[b.link_qadr] = r
        d.qpos[b.rotor_qadr] = ref.N * (q + delta)
        d.qvel[:] = rng.uniform(-1, 1, ph.model.nv)
        s = ph.forward_scratch()
        # the sampled state, then the law on it
        smp = ph.sample()
        dl = smp.motor_angle / ref.N - smp.link_angle
        tau_law = np.array([c.torque_from_deflection(float(x)) for c, x in zip(comp, dl,
                                                                              strict=True)])
        # what physics applied: rotor gets -tau/N, the links T^T tau
        tau_rotor = -s.qfrc_passive[b.rotor_dadr] * ref.N
        tau_links = np.linalg.solve(T.T, s.qfrc_passive[b.link_dadr])
        scale = max(1.0, float(np.max(np.abs(tau_law))))
        np.testing.assert_allclose(tau_rotor, tau_law, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(tau_links, tau_law, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(ph.ground_truth().joint_torque, tau_law, rtol=0,
                                   atol=1e-9 * scale)
        # inverse consistency, against the independent eq. 13 of this file
        for i in range(2):
            assert abs(ref.deflection(i, float(tau_rotor[i])) - dl[i]) < 1e-9
            assert abs(ref.torque(i, float(dl[i])) - tau_rotor[i]) < 1e-7 * scale
    ph.close()


def _total_energy(ph: Physics, ref: Ref) -> tuple[float, float]:
    d = ph.data
    x = d.qpos[_qorder(ph)].copy()
    xd = d.qvel[_order(ph)].copy()
    kin, grav = ref.energy(x, xd)
    q = ref.module_T() @ x[2:]
    spring = sum(ref.spring_energy(i, x[i] / ref.N[i] - q[i]) for i in range(2))
    if len(ph.built.slider_dadr):  # the slider's kinetic energy (gravity compensated)
        kin += 0.5 * ph.model.body("slider").mass[0] * d.qvel[ph.built.slider_dadr[0]] ** 2
    return kin + grav + spring, kin


def test_energy_is_conserved_without_friction_and_input() -> None:
    # Free space only: on the wall the soft equality (solref damping ratio 1) dissipates
    # about 1.1e-4 of the kinetic energy scale in 10 s (scripts/bench_physics.py prints it).
    cfg = _free(_no_friction(_cfg("config_a.yaml"))).with_overrides(
        {"initial_state": {"qdot": {"joint1": 1.0, "joint2": -1.5}}})
    ph = Physics(cfg, constrained=False)
    ref = Ref.of(cfg)
    e0, _ = _total_energy(ph, ref)
    worst = 0.0
    kin_max = 0.0
    for k in range(1, 10001):  # 10 s
        ph.step()
        if k % 500 == 0:
            e, kin = _total_energy(ph, ref)
            kin_max = max(kin_max, kin)
            worst = max(worst, abs(e - e0))
    assert kin_max > 1.0  # it did move
    assert worst < 1e-4 * kin_max, (worst, kin_max)
    ph.close()


@pytest.mark.parametrize("name", ["config_a.yaml", "config_b.yaml"])
def test_initial_deflection_carries_the_static_gravity_torque(name: str) -> None:
    cfg = _free(_cfg(name))
    ph = Physics(cfg, constrained=False)
    ref = Ref.of(cfg)
    d = ph.data
    x = d.qpos[_qorder(ph)].copy()
    T = ref.module_T()
    gravity_r = ref.bias(x, np.zeros(4))[2:]  # on (r1, r2) at rest
    gravity_q = np.linalg.solve(T.T, gravity_r)  # virtual work: Q_r = T^T Q_q
    gt = ph.ground_truth()
    np.testing.assert_allclose(gt.joint_torque, gravity_q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(gt.link_angle, [cfg.initial.q[j] for j in ph.names], atol=1e-15)
    # commanding tau/N holds the arm: it stays within 0.1 mrad for 0.5 s
    ph.set_motor_torques(gravity_q / ref.N)
    for _ in range(500):
        ph.step()
    assert np.all(np.abs(ph.ground_truth().link_angle - gt.link_angle) < 1e-4)
    ph.close()

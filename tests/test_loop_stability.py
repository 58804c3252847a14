"""The stability check of the sampled loop (hdforce.loop_stability) against independent references.

(a) the discretization and the loop assembly against python-control and a closed form (a pure
mass under a PD law with extra command delays), and the law's linearization against the parts
of it that are known in closed form; (b) the predicted modes against a fit of a simulated step
response of the same module (nonlinear law, nonlinear plant, integrated here, independently of
the module's linear plant); (c) a configuration the check calls unstable diverges in that
simulation, a stable one does not, and the micro-motion checks stiffen the drive by its
hysteresis element; (d) ``hdforce gains`` prints and writes the figures, and a
gains file without them still loads.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import warnings
from pathlib import Path
from typing import Any

import control
import numpy as np
import pytest
import scipy.linalg
import yaml

from hdforce import loop_stability as ls
from hdforce.cli import main
from hdforce.config import Config, load_config
from hdforce.control_law import JointModuleLaw, ModuleSample
from hdforce.controller_gains import gains_for
from hdforce.dynamics import ChainDynamics
from hdforce.gains import Gains, load_gains, save_gains
from hdforce.harmonic_drive import Compliance
from hdforce.reference import TaskReference
from hdforce.velocity_observer import model_observer_gains, observer_gains

CONFIG_A = "config/config_a.yaml"
IDEAL_B = "config/ideal/config_b.yaml"
T0 = 3.0            # s: the operating point of (b) and (c), inside the task's first period


# ----------------------------------------------------------------------------------------
# (a) the math


def _mass_pd(m: float, kp: float, kd: float, T: float) -> tuple[ls.StateSpace, ls.StateSpace]:
    """A mass m (kg) behind a zero-order hold, and the PD law u = -kp y - kd (y - y_prev)/T."""
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0 / m]])
    Ad, Bd = ls.zero_order_hold(A, B, T)
    plant = ls.StateSpace(A=Ad, B=Bd, C=np.array([[1.0, 0.0]]), D=np.zeros((1, 1)), dt=T)
    law = ls.StateSpace(A=np.zeros((1, 1)), B=np.ones((1, 1)), C=np.array([[kd / T]]),
                        D=np.array([[-kp - kd / T]]), dt=T)
    return plant, law


def test_zero_order_hold_and_loop_match_python_control_and_a_closed_form() -> None:
    m, kp, kd, T = 2.0, 400.0, 40.0, 1e-3
    plant, law = _mass_pd(m, kp, kd, T)
    # ZOH of the double integrator in closed form.
    assert np.allclose(plant.A, [[1.0, T], [0.0, 1.0]], atol=1e-15)
    assert np.allclose(plant.B[:, 0], [T * T / (2 * m), T / m], rtol=1e-12)
    P = control.c2d(control.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0 / m]], [[1.0, 0.0]], 0),
                    T, "zoh")
    Lc = control.ss(law.A, law.B, law.C, law.D, T)
    for gain, delay in [(1.0, 0), (3.0, 0), (1.0, 2), (0.5, 5)]:
        z_delay = control.tf([1.0], [1.0] + [0.0] * delay, T)
        loop = control.feedback(P, gain * z_delay * Lc, sign=1)   # u = gain L y, delayed
        want = np.sort_complex(control.poles(loop))
        got = np.sort_complex(np.linalg.eigvals(ls.closed_loop(plant, law, gain, delay)))
        assert got.size == want.size
        assert np.allclose(got, want, atol=1e-6), (gain, delay)
    # Closed form without delay: (z-1)^2 z - (T²/2m)(z+1)(-(kp + kd/T) z + kd/T) = 0.
    c = T * T / (2 * m)
    a, b = -(kp + kd / T), kd / T
    poly = np.polysub(np.polymul([1.0, -2.0, 1.0], [1.0, 0.0]),
                      c * np.polymul([1.0, 1.0], [a, b]))
    want_rho = max(abs(np.roots(poly)))
    steps = np.array([1e-6])
    assert ls.spectral_radius(plant, law, steps) == pytest.approx(want_rho, rel=1e-9)


def test_gain_and_delay_margins_match_python_control() -> None:
    m, kp, kd, T = 2.0, 20000.0, 400.0, 1e-3
    plant, law = _mass_pd(m, kp, kd, T)
    P = control.c2d(control.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0 / m]], [[1.0, 0.0]], 0),
                    T, "zoh")
    Lc = control.ss(law.A, law.B, law.C, law.D, T)
    with warnings.catch_warnings():     # python-control falls back to its frd method here
        warnings.simplefilter("ignore", UserWarning)
        gm = control.stability_margins(-Lc * P)[0]      # negative-feedback loop gain
    up, low = ls.gain_margins(plant, law, [])
    assert up == pytest.approx(20 * math.log10(gm), abs=0.02)
    assert math.isinf(low) and low < 0          # a mass under PD: stable down to gain 0+
    # Delay margin: the largest d whose poles (python-control) are all inside the circle.
    d_ref = -1
    for d in range(0, 20):
        z_delay = control.tf([1.0], [1.0] + [0.0] * d, T)
        if max(abs(control.poles(control.feedback(P, z_delay * Lc, sign=1)))) >= 1.0:
            break
        d_ref = d
    assert 0 < d_ref < 19
    assert ls.delay_margin(plant, law, []) == d_ref


@pytest.fixture(scope="module")
def config_a() -> tuple[Config, Gains]:
    cfg = load_config(CONFIG_A)
    return cfg, gains_for(cfg)


#: config a with the tracking link observer it shipped with until the model observer
TRACKING = {"controller": {"velocity_observer": {"link_input": "none", "link_bandwidth": 300.0}}}


def test_law_linearization_matches_its_closed_form_parts(config_a: tuple[Config, Gains]
                                                         ) -> None:
    cfg = config_a[0].with_overrides(TRACKING)
    g = gains_for(cfg)
    T = cfg.simulation.control_period
    P, L, op, steps = ls.linearize(cfg, "joint1", g, T0)
    nc = g.A_c.shape[0]
    # The hidden modes: z = 1 (∫e and z_τ redundant: the eigenvector is theirs and x_c's),
    # z = 0 (τ_prev, unused in "consistent" mode; d̂_l and a_l, which only a model link
    # observer reads), one observer-error pair; all else visible.
    vis, hid = ls.modes(P, L, steps)
    obs = cfg.controller.velocity_observer
    assert obs.link_bandwidth == obs.motor_bandwidth      # one error pair, shared
    l1, l2 = observer_gains(obs.link_bandwidth, obs.damping, T)
    err = abs(np.linalg.eigvals(np.array([[1 - l1, T * (1 - l1)], [-l2 / T, 1 - l2]]))[0])
    assert sorted(round(abs(z), 4) for z in hid) == [0.0, 0.0, 0.0, round(err, 4),
                                                      round(err, 4), 1.0]
    assert max(abs(z) for z in vis) < 1.0
    M = ls.closed_loop(P, L)
    w, V = np.linalg.eig(M)
    v = np.real(V[:, int(np.argmin(np.abs(w - 1.0)))]) / np.concatenate([[1e-7, 1e-6, 1e-5, 1e-4],
                                                                        steps])
    v /= np.max(np.abs(v))
    assert np.max(np.abs(v[:4])) < 1e-6                    # no plant part
    assert abs(v[4 + nc]) > 1e-3 and abs(v[4 + nc + 1]) > 1e-3   # ∫e and z_τ
    assert np.max(np.abs(v[4 + nc + 2:])) < 1e-6           # no observer, no τ_prev part
    # The LMI controller's own ZOH (eqs. 57-60 discretized): the x_c block.
    assert np.allclose(L.A[:nc, :nc], scipy.linalg.expm(g.A_c * T), rtol=1e-6, atol=1e-9)
    # ∫e: e_int+ = e_int + T (q - q_d).
    assert L.A[nc, nc] == pytest.approx(1.0, abs=1e-9)
    assert L.B[nc, 1] == pytest.approx(T, rel=1e-6)
    # The link observer (alpha-beta, the configuration's bandwidth and damping):
    # x̂+ = (1-l1)(x̂ + T v̂) + l1 y, v̂+ = v̂ + (l2/T)(y - x̂ - T v̂).
    xi, vi = nc + 2, nc + 3
    assert np.allclose(L.A[xi, [xi, vi]], [1 - l1, T * (1 - l1)], rtol=1e-6)
    assert np.allclose(L.A[vi, [xi, vi]], [-l2 / T, 1 - l2], rtol=1e-6)
    assert L.B[xi, 1] == pytest.approx(l1, rel=1e-6)
    # The force integral: z+ = z + k_τ T (τ_free - τ̂ - τ_d), τ̂ of eq. 14 with slope K_s.
    k_tau = cfg.controller.force.integral_gain
    N = cfg.nominal.module("joint1").gear_ratio
    K_s = Compliance(cfg.nominal.module("joint1").harmonic_drive, N).stiffness(op.tau)
    assert L.B[nc + 1, 0] == pytest.approx(-k_tau * T * K_s / N, rel=1e-4)
    # The plant's drive stiffness is eq. 13's slope at the operating torque.
    assert op.plant.drive_stiffness == pytest.approx(K_s, rel=1e-12)
    assert 7000.0 < K_s < 10000.0      # between eq. 13's value at 0 N·m and K_fo


def test_linearized_model_link_observer_matches_its_closed_form(
        config_a: tuple[Config, Gains]) -> None:
    """Config a as shipped (``link_input: torque``): the link observer's rows of the
    linearized law are the third-order predictor-corrector's, and its error modes are visible
    (they no longer pair with the motor observer's)."""
    cfg, g = config_a
    T = cfg.simulation.control_period
    P, L, op, steps = ls.linearize(cfg, "joint1", g, T0)
    nc = g.A_c.shape[0]
    obs = cfg.controller.velocity_observer
    assert obs.link_input == "torque"
    vis, hid = ls.modes(P, L, steps)
    assert sorted(round(abs(z), 4) for z in hid) == [0.0, 0.0, 1.0]
    assert max(abs(z) for z in vis) < 1.0
    l1, l2, l3 = model_observer_gains(obs.link_bandwidth, obs.damping, T)
    # x_p = x̂ + T v̂ + T²/2 (a + d̂);  x̂+ = x_p + l1 r, v̂+ = v_p + l2/T r, d̂+ = d̂ + l3/T² r
    xi, vi, di, ai = nc + 2, nc + 3, nc + 7, nc + 8
    h = 0.5 * T * T
    cols = [xi, vi, di, ai]
    np.testing.assert_allclose(L.A[xi, cols], [1 - l1, T * (1 - l1), h * (1 - l1),
                                               h * (1 - l1)], rtol=1e-6)
    np.testing.assert_allclose(L.A[vi, cols], [-l2 / T, 1 - l2, T * (1 - l2 / 2),
                                               T * (1 - l2 / 2)], rtol=1e-6)
    np.testing.assert_allclose(L.A[di, cols], [-l3 / T**2, -l3 / T, 1 - l3 / 2, -l3 / 2],
                               rtol=1e-6)
    np.testing.assert_allclose(L.B[[xi, vi, di], 1], [l1, l2 / T, l3 / T**2], rtol=1e-6)
    # a_l = (τ̂ - demand) / M_0: τ̂ of eq. 14 has the slope K_s / N in θ_m
    N = cfg.nominal.module("joint1").gear_ratio
    K_s = Compliance(cfg.nominal.module("joint1").harmonic_drive, N).stiffness(op.tau)
    M0, _ = JointModuleLaw(cfg, "joint1", g, None).nominal.terms(op.q, op.qdot,
                                                                 TaskReference(cfg).at(op.t))
    assert L.B[ai, 0] == pytest.approx(K_s / N / M0, rel=1e-3)


# ----------------------------------------------------------------------------------------
# (b), (c): a nonlinear simulation of the same module


def _simulate(cfg: Config, joint: str, gains: Gains, t0: float, duration: float,
              step: float) -> np.ndarray:
    """The module alone, nonlinear: its law (JointModuleLaw, adapting as it runs) and its
    nominal plant (eq. 13's spring through Compliance.torque_from_deflection, the link row of
    the chain with the other modules at their references, Coulomb friction, the constraint
    torque τ_d(t) as the exogenous input), RK4 at half the control period with the command
    held (lockstep). ``step`` (N·m) is added to the motor command from t0 on. The initial
    state is the operating point at t0 (from loop_stability, nothing else is). Returns the
    samples' (q, θ_m) (n, 2); stops early when the state is no longer finite.
    """
    dt = cfg.simulation.control_period
    nom = cfg.nominal
    i = nom.index(joint)
    mod = nom.module(joint)
    N, J, fr = mod.gear_ratio, mod.rotor_inertia, mod.friction
    S = fr.coulomb_velocity_scale * N
    comp = Compliance(mod.harmonic_drive, N)
    dyn = ChainDynamics(nom)
    baseline = ls.free_space_baseline(cfg, t0 + duration + 1.0)
    ((ref0, warm),) = ls.references(cfg, [t0])
    op = ls.operating_point(cfg, joint, ref0)
    _, s0, _ = ls.law_at(cfg, joint, gains, baseline, op, warm)
    law = JointModuleLaw(cfg, joint, gains, baseline)
    law.reference = copy.deepcopy(warm)
    ls.set_law_state(law, s0)
    plant_ref = copy.deepcopy(warm)

    def f(x: list[float], t: float, u: float) -> list[float]:
        r = plant_ref.at_lists(t)
        qv, qdv = list(r.q_d), list(r.qdot_d)
        qv[i], qdv[i] = x[0], x[1]
        M, rest = dyn.row(i, qv, qdv, r.qddot_d)
        tau_t = comp.simulator_torque(x[2] / N - x[0])
        F = fr.link_viscous * x[1] + fr.link_coulomb * math.tanh(x[1] / fr.coulomb_velocity_scale)
        qdd = (tau_t + r.J_phi[i] * r.f_d - rest - F) / M
        thdd = (u - tau_t / N - fr.motor_viscous * x[3]
                - fr.motor_coulomb * math.tanh(x[3] / S)) / J
        return [x[1], qdd, x[3], thdd]

    x = [op.q, op.qdot, N * (op.q + op.deflection), N * op.qdot]
    n = round(duration / dt)
    out = np.full((n, 2), np.nan)
    h = dt / 2
    for k in range(n):
        t = t0 + k * dt
        if not all(math.isfinite(v) for v in x):
            break
        out[k] = (x[0], x[2])
        u = law.update(ModuleSample(stamp=t, motor_angle=x[2], link_angle=x[0]), dt).motor_torque
        u += step
        for m in range(2):
            tt = t + m * h
            k1 = f(x, tt, u)
            k2 = f([a + h / 2 * b for a, b in zip(x, k1, strict=True)], tt + h / 2, u)
            k3 = f([a + h / 2 * b for a, b in zip(x, k2, strict=True)], tt + h / 2, u)
            k4 = f([a + h * b for a, b in zip(x, k3, strict=True)], tt + h, u)
            x = [a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
                 for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]
    return out


def _pencil(y: np.ndarray, order: int) -> np.ndarray:
    """Matrix-pencil fit of a sum of ``order`` damped exponentials to the samples ``y``: the
    discrete poles (a generic fit, knowing nothing of the loop)."""
    L = y.size // 2
    Y = np.array([y[k:k + L + 1] for k in range(y.size - L)])
    U, s, Vh = np.linalg.svd(Y[:, :-1], full_matrices=False)
    U, s, Vh = U[:, :order], s[:order], Vh[:order]
    return np.asarray(np.linalg.eigvals(np.diag(1.0 / s) @ U.T @ Y[:, 1:] @ Vh.T))


#: The inner loop, observers and force integral config a shipped with before the micro-motion
#: check (docs/stability.md): its transmission mode (~81 Hz, ζ 0.26) is the least-damped mode,
#: sharp enough for the fit to pin it. With the shipped settings the slow modes are the least
#: damped (docs/stability.md's table), and the fit has nothing sharp to compare.
LIGHTLY_DAMPED = {"controller": {"velocity_observer": {"link_bandwidth": 150.0,
                                                       "link_input": "none",
                                                       "motor_bandwidth": 150.0},
                                 "transmission": {"torque_gain": 3.0, "damping": 100.0},
                                 "force": {"integral_gain": 50.0}}}


@pytest.fixture(scope="module")
def lightly_damped_a(config_a: tuple[Config, Gains]) -> tuple[Config, Gains]:
    cfg = config_a[0].with_overrides(LIGHTLY_DAMPED)
    return cfg, gains_for(cfg)


@pytest.fixture(scope="module")
def step_runs(lightly_damped_a: tuple[Config, Gains]) -> dict[str, Any]:
    cfg, g = lightly_damped_a
    duration = 0.3
    base = _simulate(cfg, "joint1", g, T0, duration, 0.0)
    stepped = _simulate(cfg, "joint1", g, T0, duration, 2e-3)
    pred = ls.analyze_module(cfg, "joint1", g, variants=[("nominal", "free")],
                             times=[T0, T0 + duration])[("nominal", "free")]
    return {"base": base, "stepped": stepped, "pred": pred}


def test_predicted_modes_match_a_simulated_step_response(step_runs: dict[str, Any]) -> None:
    """The difference of a run with a 2 mN·m motor-torque step (0.2 N·m at the link, about 1 %
    of the operating torque) and one without is the step response of the loop about its moving
    operating point. A generic fit (10 damped exponentials, matrix pencil) of its link angle
    over 0.3 s gives the poles it contains.

    Tolerances. The least-damped mode (the transmission mode, ~81 Hz) is fast: over 0.3 s the
    operating point hardly moves, so the fit must give the predicted frequency within 1 % and
    damping within 5 % (measured: 81.227 Hz, ζ 0.2628 against 81.225 Hz, ζ 0.2629). The
    dominant mode (largest |z|, ~0.85 Hz) is slow: the window holds a quarter of its period,
    and along the task its predicted frequency varies by ±10 % (0.72-0.88 Hz over the
    period), so it is compared with the predictions at the window's two ends, within 10 %
    (frequency) and 15 % (damping) of their range (measured: 0.869 Hz against 0.843-0.861 Hz,
    ζ 0.396 against 0.425-0.429).
    """
    dq = step_runs["stepped"][:, 0] - step_runs["base"][:, 0]
    assert np.all(np.isfinite(dq))
    T = 1e-3
    fitted = [ls.Mode.of(complex(z), T) for z in _pencil(dq, 10) if z.imag > 1e-12]
    fast = [m for m in fitted if 10.0 < m.frequency_hz < 300.0]
    slow = [m for m in fitted if m.frequency_hz < 5.0]
    pred = step_runs["pred"]
    ld = pred.points[0].least_damped
    assert ld is not None and 50.0 < ld.frequency_hz < 120.0
    fit_ld = min(fast, key=lambda m: m.damping)
    assert fit_ld.frequency_hz == pytest.approx(ld.frequency_hz, rel=0.01)
    assert fit_ld.damping == pytest.approx(ld.damping, rel=0.05)
    doms = [p.dominant for p in pred.points]
    assert all(0.3 < d.frequency_hz < 2.0 for d in doms)
    fit_dom = max(slow, key=lambda m: m.magnitude)
    f_lo, f_hi = min(d.frequency_hz for d in doms), max(d.frequency_hz for d in doms)
    z_lo, z_hi = min(d.damping for d in doms), max(d.damping for d in doms)
    assert 0.9 * f_lo <= fit_dom.frequency_hz <= 1.1 * f_hi
    assert 0.85 * z_lo <= fit_dom.damping <= 1.15 * z_hi


def test_unstable_configuration_diverges_and_a_stable_one_does_not(
        lightly_damped_a: tuple[Config, Gains], step_runs: dict[str, Any]) -> None:
    """Without the inner loop's damping (``controller.transmission.damping: 0``; the schema
    records that this diverged in the full simulation) the check finds the transmission mode
    outside the unit circle; the same step then grows by orders of magnitude within 0.15 s,
    while with the damping (spectral radius < 1) it settles."""
    cfg, g = lightly_damped_a
    bad = cfg.with_overrides({"controller": {"transmission": {"damping": 0.0}}})
    res = ls.analyze_module(bad, "joint1", g, variants=[("nominal", "free")], times=[T0],
                            margins=False)[("nominal", "free")]
    assert res.spectral_radius > 1.01 and not res.stable and "(UNSTABLE)" in res.summary()
    duration = 0.15
    base = _simulate(bad, "joint1", g, T0, duration, 0.0)
    stepped = _simulate(bad, "joint1", g, T0, duration, 2e-3)
    N = cfg.nominal.module("joint1").gear_ratio
    d = np.abs((stepped[:, 1] - base[:, 1]) / N - (stepped[:, 0] - base[:, 0]))
    d = np.where(np.isfinite(d), d, np.inf)
    early = float(np.max(d[:20]))
    assert float(np.max(d[-20:])) > 100.0 * early        # diverges
    ok = step_runs["pred"]
    assert ok.spectral_radius < 1.0
    s, b = step_runs["stepped"], step_runs["base"]
    d_ok = np.abs((s[:, 1] - b[:, 1]) / N - (s[:, 0] - b[:, 0]))
    assert float(np.max(d_ok[-50:])) < float(np.max(d_ok[:50]))   # settles


def _transmission_mode(cfg: Config, g: Gains, source: ls.Source) -> ls.Mode:
    """The transmission mode of joint1's free-link loop at T0: the least damped oscillatory
    mode above 50 Hz. Not the loop's least damped mode: with the model-based link observer a
    28 Hz mode has about the same damping (ζ 0.4545 against the transmission mode's 0.4562 on
    one host), and which of the two is the least damped flipped between hosts."""
    P, L, _, steps = ls.linearize(cfg, "joint1", g, T0, source=source)
    visible, _ = ls.modes(P, L, steps)
    fast = [m for m in (ls.Mode.of(z, P.dt) for z in visible)
            if m.z.imag > 0.0 and m.frequency_hz > 50.0]
    assert fast, source
    return min(fast, key=lambda m: m.damping)


def test_micro_motion_check_stiffens_the_drive_by_its_hysteresis_element(
        config_a: tuple[Config, Gains], lightly_damped_a: tuple[Config, Gains]) -> None:
    """The ``*_micro`` checks add the hysteresis element's σ_h to the drive's stiffness (the
    plant's for ``plant_micro``, the one a calibrated module was told for ``nominal_micro``) and
    are skipped where there is no element. On config a the element makes the drive about 7 times
    stiffer for small motions; the settings config a shipped with before left the transmission
    mode there with ζ < 0.1 (the ~100 Hz ring of docs/stability.md), the shipped ones damp it
    to ζ > 0.25."""
    cfg, g = config_a
    ((ref, _),) = ls.references(cfg, [T0])
    sigma = cfg.plant.module("joint1").transmission.hysteresis.stiffness
    assert sigma > 0.0
    plain = ls.operating_point(cfg, "joint1", ref, source="plant")
    micro = ls.operating_point(cfg, "joint1", ref, source="plant_micro")
    assert micro.plant.drive_stiffness == pytest.approx(plain.plant.drive_stiffness + sigma,
                                                        rel=1e-12)
    assert dataclasses.replace(micro.plant, drive_stiffness=plain.plant.drive_stiffness) \
        == plain.plant
    res = ls.analyze_module(cfg, "joint1", g, times=[T0], margins=False)
    assert ("plant_micro", "free") in res and ("nominal_micro", "free") not in res
    assert res[("plant_micro", "free")].stable
    shipped = _transmission_mode(cfg, g, "plant_micro")
    assert shipped.frequency_hz > 60.0 and shipped.damping > 0.25
    spring, stiff = (_transmission_mode(*lightly_damped_a, source)
                     for source in ("plant", "plant_micro"))
    assert stiff.frequency_hz > 1.2 * spring.frequency_hz      # the mode moves up ...
    assert stiff.damping < 0.1 < spring.damping                # ... and loses its damping
    # A calibrated module's own element (nominal.<joint>.harmonic_drive.hysteresis).
    told = cfg.with_overrides({"nominal": {"joint1": {"harmonic_drive": {
        "hysteresis": {"torque": 0.5, "stiffness": 2.5e4}}}}})
    op = ls.operating_point(told, "joint1", ref, source="nominal_micro")
    base = ls.operating_point(told, "joint1", ref, source="nominal")
    assert op.plant.drive_stiffness == pytest.approx(base.plant.drive_stiffness + 2.5e4,
                                                     rel=1e-12)
    got = ls.analyze_module(told, "joint1", gains_for(told), times=[T0], margins=False,
                            variants=[("nominal_micro", "free")])
    assert list(got) == [("nominal_micro", "free")]
    assert "stiffened by its hysteresis" in got[("nominal_micro", "free")].to_dict()["model"]
    # The ideal world has no element: no micro-motion check.
    ideal = load_config(IDEAL_B)
    none = ls.analyze_module(ideal, "joint1", gains_for(ideal), times=[T0], margins=False)
    assert not any(src.endswith("_micro") for src, _ in none)


def test_micro_motion_dwell_of_a_sinusoidal_torque_and_a_held_one() -> None:
    """How long the drive stays in micro-motion: the longest window in which the module's
    torque varies by less than the element's band 2 τ_h K_s / σ_h. For a torque A sin(ω t)
    (no force), that window is centred on an extremum: A (1 - cos(ω w / 2)) = band, so
    w = (2 / ω) arccos(1 - band / A), to the 0.01 s grid. A constant torque (a held joint)
    never leaves it: inf, and no slow limit. Without an element: 0."""
    from hdforce.baseline import FreeSpaceBaseline

    told = load_config(CONFIG_A).with_overrides({
        "task": {"force": {"sin": 0.0}},
        "nominal": {"joint1": {"harmonic_drive": {"hysteresis": {"torque": 0.8,
                                                                 "stiffness": 5.0e4}}}}})
    t = np.arange(0.0, 12.0, 0.001)
    A, w = 20.0, 1.0
    moving = FreeSpaceBaseline.from_samples(
        t, np.column_stack([A * np.sin(w * t), np.full(t.size, 3.0)]), told.joint_names, "x")
    hd = told.nominal.module("joint1").harmonic_drive
    band = 2.0 * 0.8 * hd.K_fo * (1.0 + (hd.C_f * A) ** 2) / 5.0e4
    want = 2.0 / w * math.acos(1.0 - band / A)
    got = ls.micro_motion_dwell(told, "joint1", "nominal_micro", moving)
    print(f"dwell {got:.3f} s (closed form {want:.3f} s, band {band:.3f} N·m)")
    assert got == pytest.approx(want, abs=0.011)
    assert ls.micro_motion_slow_limit(told, "joint1", "nominal_micro", moving) == \
        pytest.approx(1.0 / got)
    held = FreeSpaceBaseline.from_samples(t, np.full((t.size, 2), 3.0), told.joint_names, "x")
    assert ls.micro_motion_dwell(told, "joint1", "nominal_micro", held) == math.inf
    assert ls.micro_motion_slow_limit(told, "joint1", "nominal_micro", held) == 0.0
    assert ls.micro_motion_dwell(told, "joint2", "nominal_micro", moving) == 0.0
    assert ls.micro_motion_slow_limit(told, "joint1", "nominal", moving) == 0.0


def test_a_slow_limit_leaves_the_slow_modes_out_of_radius_and_margins() -> None:
    """A loop with a slow unstable mode (z = 1.0005, 0.08 Hz at 1 kHz) and a fast stable
    one: its spectral radius is the slow mode's; with a slow limit of 1 Hz it is the fast
    one's, and the slow mode's growth over 1 / limit seconds is e^(0.5) = 1.65."""
    slow, fast = 1.0005, 0.9 * complex(math.cos(0.5), math.sin(0.5))
    assert ls.is_slow(slow, 2 * math.pi * 1.0 * 1e-3) and not ls.is_slow(fast, 2 * math.pi * 1e-3)
    assert not ls.is_slow(slow, 0.0)
    M = np.array([[slow, 0.0, 0.0], [0.0, fast.real, -fast.imag], [0.0, fast.imag, fast.real]])
    assert ls.visible_radius(M, []) == pytest.approx(slow)
    assert ls.visible_radius(M, [], 2 * math.pi * 1e-3) == pytest.approx(0.9)
    assert slow ** 1000.0 == pytest.approx(math.exp(0.5), rel=1e-3)


def test_the_rotor_balance_blend_is_part_of_the_linearized_law(
        config_a: tuple[Config, Gains]) -> None:
    """With ``balance_blend_hz`` the law's state carries the blend's nine filter states, and
    their block of the linearized law is each filter's own transition matrix (direct form II
    transposed: first column -a_1..a_3 of H's denominator, ones above the diagonal), the
    filters not feeding each other; the loop stays stable in every check."""
    from scipy.signal import bilinear

    cfg = _told_the_plant(config_a[0]).with_overrides(
        {"controller": {"estimator": {"balance_blend_hz": 5.0}}})
    g = gains_for(cfg)
    _, L, _, steps = ls.linearize(cfg, "joint1", g, T0)
    a = 2 * math.pi * 5.0
    _, den = bilinear([a ** 3], [1.0, 3 * a, 3 * a * a, a ** 3], fs=1e3)
    den = den / den[0]
    F = np.zeros((3, 3))
    F[:, 0] = -den[1:]
    F[0, 1] = F[1, 2] = 1.0
    block = L.A[-9:, -9:]
    for k in range(3):
        np.testing.assert_allclose(block[3 * k:3 * k + 3, 3 * k:3 * k + 3], F, atol=1e-6)
        for m in range(3):
            if m != k:
                assert np.abs(block[3 * k:3 * k + 3, 3 * m:3 * m + 3]).max() < 1e-6
    plain = ls.linearize(_told_the_plant(config_a[0]), "joint1", g, T0)[1]
    assert L.A.shape[0] == plain.A.shape[0] + 9 and steps.size == L.A.shape[0]
    res = ls.analyze_module(cfg, "joint1", g, times=[T0], margins=False)
    assert all(r.stable for r in res.values()), [r.summary() for r in res.values()]


def _told_the_plant(cfg: Config, element: bool = True, kinematic: bool = True) -> Config:
    """``cfg`` with each module told its simulated drive's kinematic error and hysteresis
    element (what a perfect ``hdforce identify`` would write)."""
    nominal: dict[str, Any] = {}
    for mod in cfg.plant.modules:
        tr = mod.transmission
        hd: dict[str, Any] = {}
        if kinematic:
            hd["kinematic_error"] = [{"order": h.order, "amplitude": h.amplitude,
                                      "phase": h.phase} for h in tr.kinematic_error]
        if element:
            hd["hysteresis"] = {"torque": tr.hysteresis.torque,
                                "stiffness": tr.hysteresis.stiffness}
        nominal[mod.name] = {"harmonic_drive": hd}
    return cfg.with_overrides({"nominal": nominal})


def test_kinematic_error_enters_the_plant_like_the_nonlinear_drive(
        config_a: tuple[Config, Gains]) -> None:
    """The linear plant with a kinematic error against the Jacobian of the nonlinear module
    written here (δ = θ/N + ke(θ) - q, the rotor feeling (1/N + ke′(θ)) τ, as the simulated
    drive does), at an operating motor angle that motor_angle_at solves for."""
    harmonics = config_a[0].plant.module("joint2").transmission.kinematic_error
    assert harmonics

    def ke(th: float) -> float:
        return sum(h.amplitude * math.sin(h.order * th + h.phase) for h in harmonics)

    def dke(th: float) -> float:
        return sum(h.amplitude * h.order * math.cos(h.order * th + h.phase) for h in harmonics)

    N, M, kq, cq, J, b, K, c = 100.0, 0.8, 3.0, 0.5, 1.2e-4, 2e-4, 9.0e3, 2.0
    q0, qd0, delta0 = 0.7, 0.15, 4.0e-4
    theta0, kappa, curvature = ls.motor_angle_at(harmonics, N, q0 + delta0)
    assert theta0 / N + ke(theta0) == pytest.approx(q0 + delta0, abs=1e-14)
    assert kappa == pytest.approx(dke(theta0), rel=1e-12)
    w0 = qd0 / (1.0 / N + kappa)

    def f(x: np.ndarray) -> np.ndarray:
        q, qd, th, thd = x
        r = 1.0 / N + dke(th)
        tau = K * (th / N + ke(th) - q) + c * (r * thd - qd)
        return np.array([qd, (tau - kq * q - cq * qd) / M, thd, (-r * tau - b * thd) / J])

    x0 = np.array([q0, qd0, theta0, w0])
    tau0 = K * delta0                 # δ̇_0 = r θ̇_0 - q̇_0 = 0 by the choice of θ̇_0
    jac = np.zeros((4, 4))
    for j, hj in enumerate((1e-7, 1e-5, 1e-5, 1e-3)):
        e = np.zeros(4)
        e[j] = hj
        jac[:, j] = (f(x0 + e) - f(x0 - e)) / (2.0 * hj)
    p = ls.ModulePlant(inertia=M, link_stiffness=kq, link_damping=cq, rotor_inertia=J,
                       rotor_damping=b, drive_stiffness=K, drive_damping=c, gear_ratio=N,
                       kinematic_slope=kappa, kinematic_curvature=curvature, torque=tau0,
                       motor_velocity=w0)
    A, _, _ = ls.continuous_plant(p)
    np.testing.assert_allclose(A, jac, rtol=1e-7, atol=1e-9)
    A_locked, _, _ = ls.continuous_plant(p, "locked")
    np.testing.assert_allclose(A_locked, jac[2:, 2:], rtol=1e-7, atol=1e-9)
    # the curvature terms on their own (each well above the tolerance): c ke″ θ̇_0 in ∂τ/∂θ_m,
    # and τ_0 ke″ in the rotor's ∂(r τ)/∂θ_m
    r = 1.0 / N + kappa
    assert M * A[1, 2] - K * r == pytest.approx(c * curvature * w0, rel=1e-6)
    assert -J * A[3, 2] - r * M * A[1, 2] == pytest.approx(tau0 * curvature, rel=1e-6)
    assert abs(c * curvature * w0) > 1e-4 * K * r and abs(tau0 * curvature) > 1e-6


def test_a_module_told_its_kinematic_error_is_checked_with_it(
        config_a: tuple[Config, Gains], monkeypatch: pytest.MonkeyPatch) -> None:
    """A calibrated module's estimate subtracts ke(θ_m), so the check's plant must carry it:
    told the plant's kinematic error, config a's loop is what it is without one (to 10⁻³);
    with the plant built as if the drive had none (ke′ = ke″ = 0), the law sees a phantom
    stiffness of the link's rigid motion, K_s N ke′, and the check calls it unstable (the
    ``hdforce gains`` report of every calibrated configuration before)."""
    cfg, g = config_a
    told = _told_the_plant(cfg, element=False)
    times = ls.task_times(cfg)
    plain = ls.analyze_module(cfg, "joint2", g, variants=[("nominal", "free")], times=times,
                              margins=False)[("nominal", "free")]
    with_ke = ls.analyze_module(told, "joint2", g, times=times, margins=False)
    for variant, result in with_ke.items():
        assert result.stable, f"{variant}: {result.spectral_radius}"
    for a, b in zip(plain.points, with_ke[("nominal", "free")].points, strict=True):
        assert b.spectral_radius == pytest.approx(a.spectral_radius, abs=1e-3)
    ((ref, _),) = ls.references(told, [times[1]])
    op = ls.operating_point(told, "joint2", ref)
    harmonics = told.nominal.module("joint2").harmonic_drive.kinematic_error
    ke0 = ls.kinematic_error(harmonics, op.motor_angle)[0]
    N = told.nominal.module("joint2").gear_ratio
    assert op.motor_angle / N + ke0 - op.q == pytest.approx(op.deflection, abs=1e-13)
    assert op.plant.kinematic_slope != 0.0
    real = ls.motor_angle_at
    monkeypatch.setattr(ls, "motor_angle_at", lambda h, n, x: (real(h, n, x)[0], 0.0, 0.0))
    without = ls.analyze_module(told, "joint2", g, variants=[("nominal", "free")],
                                times=times, margins=False)[("nominal", "free")]
    assert not without.stable


@pytest.mark.parametrize("kind", ["link_tracker", "deflection_lowpass"])
def test_the_law_element_is_held_or_a_spring_on_its_filtered_input(
        config_a: tuple[Config, Gains], kind: str) -> None:
    """A calibrated law's hysteresis element in the linearization: held (saturated) it adds
    nothing to the law's direct gains; at the centre of its loop (``micro``) it is the spring
    σ_h on its input, so that the command's direct gain from q grows by K_T σ_h ∂x/∂q / N,
    with ∂x/∂q = -l1 through the tracker (its correction gain) or -(1 - α) through the
    low-pass, and from θ_m by -K_T σ_h ∂x/∂θ_m / N likewise (∂x/∂θ_m = 1/N or (1 - α)/N)."""
    cfg, g = config_a
    base = cfg.with_overrides({"controller": {"estimator": {"hysteresis_input": kind}}})
    told = _told_the_plant(base, kinematic=False)
    bare = _told_the_plant(base, element=False, kinematic=False)
    ((ref, warm),) = ls.references(told, [T0])
    dt = cfg.simulation.control_period
    laws = {}
    for name, c, view in (("bare", bare, "held"), ("held", told, "held"),
                          ("micro", told, "micro")):
        baseline = ls.free_space_baseline(c, T0 + 1.0)
        op = ls.operating_point(c, "joint1", ref)
        law, s0, y0 = ls.law_at(c, "joint1", g, baseline, op, warm, view)
        laws[name] = ls.linearize_law(law, s0, y0, T0, dt)
    np.testing.assert_allclose(laws["held"].D, laws["bare"].D, rtol=1e-7)
    est = told.controller.estimator
    if kind == "link_tracker":
        l1, _ = observer_gains(est.hysteresis_tracker_hz, est.hysteresis_tracker_damping, dt)
        dx_dq, dx_dtheta = -l1, 1.0
    else:
        a = math.exp(-2.0 * math.pi * est.hysteresis_filter_hz * dt)
        dx_dq, dx_dtheta = -(1.0 - a), 1.0 - a
    mod = told.nominal.module("joint1")
    N = mod.gear_ratio
    sigma = mod.harmonic_drive.hysteresis.stiffness
    K_T = told.controller.transmission.torque_gain
    diff = laws["micro"].D[0] - laws["held"].D[0]
    assert diff[1] == pytest.approx(-K_T * sigma * dx_dq / N, rel=1e-3)
    assert diff[0] == pytest.approx(-K_T * sigma * dx_dtheta / N / N, rel=1e-3)


# ----------------------------------------------------------------------------------------
# (d) hdforce gains and the gains file


@pytest.mark.parametrize("name", ["config_a", "config_b", "config_c"])
def test_every_shipped_realistic_module_is_stable_in_every_check(name: str) -> None:
    """Nominal (free and, where the constraint holds the link, locked), plant and micro-motion
    checks at the task's eight points: the loops the shipped realistic configurations run,
    with the model-based link observer (``link_input: torque``), whose error modes a held link
    can destabilize (docs/stability.md)."""
    cfg = load_config(Path(CONFIG_A).parent / f"{name}.yaml")
    g = gains_for(cfg)
    baseline = ls.free_space_baseline(cfg, max(ls.task_times(cfg)) + 1.0)
    for joint in cfg.joint_names:
        checks = ls.analyze_module(cfg, joint, g, baseline=baseline, margins=False)
        assert ("plant_micro", "free") in checks
        for (source, link), result in checks.items():
            assert result.stable, f"{name} {joint} {source}/{link}: {result.spectral_radius}"


def test_cli_gains_prints_the_loop_line_and_writes_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "g.yaml"
    assert main(["gains", "--config", IDEAL_B, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    pattern = (r"^joint[12] loop: spectral radius (0\.\d+), gain margin [\d.]+ dB \(lower "
               r"[^)]+ dB\), delay margin \d+ samples")
    found = [float(m.group(1)) for m in re.finditer(pattern, text, re.M)]
    assert len(found) == 2 and all(r < 1.0 for r in found)
    g = load_gains(out, load_config(IDEAL_B))
    assert set(g.loop) >= {"joint1", "joint2", "config_fingerprint"}
    j1 = g.loop["joint1"]
    assert j1["spectral_radius"] == pytest.approx(found[0], abs=5e-7)
    assert isinstance(j1["delay_margin_samples"], int) and "dominant_mode" in j1
    # joint2 is the module the joint_cosine constraint holds: it has the locked-link check.
    assert "nominal_locked" in g.loop["joint2"]["variants"]
    # A gains file without a loop section (older files, hdforce run's) loads as before.
    old = tmp_path / "old.yaml"
    save_gains(dataclasses.replace(g, loop={}), old)
    assert "loop" not in old.read_text()
    assert load_gains(old, load_config(IDEAL_B)).loop == {}


def test_cli_gains_checks_the_calibrated_loop(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """``hdforce gains --calibration``: the loop run --calibration drives, with the estimator
    told the drive's kinematic error and hysteresis element (here the simulated drive's own,
    written as a calibration file), checked stable in every variant; a calibration for
    another configuration's joints is one line, exit 2."""
    cfg = load_config(CONFIG_A)
    nominal = {}
    for mod in cfg.plant.modules:
        tr = mod.transmission
        nominal[mod.name] = {"harmonic_drive": {
            "K_fo": 9.0e3,
            "kinematic_error": [{"order": h.order, "amplitude": h.amplitude, "phase": h.phase}
                                for h in tr.kinematic_error],
            "hysteresis": {"torque": tr.hysteresis.torque, "stiffness": tr.hysteresis.stiffness}}}
    cal = tmp_path / "calibration.yaml"
    cal.write_text(yaml.safe_dump({"hdforce_calibration": 1, "hysteresis_input": "link_tracker",
                                   "nominal": nominal}))
    assert main(["gains", "--config", CONFIG_A, "--calibration", str(cal)]) == 0
    text = capsys.readouterr().out
    radii = [float(m.group(1)) for m in re.finditer(r"loop: spectral radius ([\d.]+)", text)]
    assert len(radii) == 10, text              # 2 modules x 5 variants
    assert all(r < 1.0 for r in radii), text
    assert "UNSTABLE" not in text
    # hdforce identify prints the same check of the calibration it wrote
    from hdforce.identify_cmd import calibrated_loop_lines

    lines = calibrated_loop_lines(cfg, cal)
    assert "calibrated loop" in lines[0]
    assert lines[1:-1] == [ln for ln in text.splitlines() if " loop: " in ln]
    # the exact element stiffens the drive in micro-motion: the thin checks are named, with
    # the figures of their own lines
    thin = lines[-1]
    assert thin in text.splitlines() and thin.startswith("thin margins (under 6 dB")
    entries = dict(e.split(": ", 1) for e in thin.split("docs/stability.md): ")[1].split("; "))
    assert {"joint1 nominal_micro_free", "joint2 nominal_micro_free"} <= set(entries), thin
    for name, figures in entries.items():
        joint = name.split()[0]
        label = {"nominal_micro_free": "nominal parameters with the drive stiffened",
                 "plant_micro_free": "plant parameters with the drive stiffened"}[name.split()[1]]
        [own] = [ln for ln in lines if ln.startswith(f"{joint} ({label}")]
        margin = re.search(r"gain margin ([\d.]+) dB", figures)
        if margin:
            assert float(margin.group(1)) < 6.0 and f"gain margin {margin.group(1)} dB" in own
        damped = re.search(r"([\d.]+) Hz at damping ([\d.]+)", figures)
        if damped:
            assert float(damped.group(2)) < 0.05
            assert f"least damped {damped.group(1)} Hz, damping {damped.group(2)}" in own
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"hdforce_calibration": 1,
                                   "nominal": {"joint3": {"harmonic_drive": {"K_fo": 9.0e3}}}}))
    assert main(["gains", "--config", CONFIG_A, "--calibration", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.yaml: nominal.joint3: unknown joint" in err[0]

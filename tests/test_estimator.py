"""Torque estimator (eqs. 5, 13, 14 and 15 corrected) against the forward compliance model."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from hdforce.baseline import FreeSpaceBaseline
from hdforce.config import EstimatorParams, load_config
from hdforce.estimator import (
    ConstraintTorqueEstimator,
    TorqueEstimator,
    constraint_torque,
)
from hdforce.harmonic_drive import Compliance

CONFIG = load_config("config/config_a.yaml")
MODULE = CONFIG.nominal.modules[0]
HD = MODULE.harmonic_drive
N = MODULE.gear_ratio


def wg_torsion(tau_g: float) -> float:
    """Eq. 12 written out independently (motor side, rad)."""
    sign = 1.0 if tau_g > 0 else (-1.0 if tau_g < 0 else 0.0)
    return float(sign * (1.0 - math.exp(-HD.C_g * abs(tau_g))) / (HD.C_g * HD.K_go))


def estimator(mode: str, fraction: float = 0.98) -> TorqueEstimator:
    params = EstimatorParams(wave_generator_torque=mode,  # type: ignore[arg-type,unused-ignore]
                             saturation_fraction=fraction)
    return TorqueEstimator(MODULE, params)


def torque_grid() -> np.ndarray:
    """Torques over the whole range, dense near tan's pole (0.98 pi/2 saturates at ~3.2e3)."""
    tau_sat = math.tan(0.98 * math.pi / 2) / HD.C_f
    lin = np.linspace(-0.999 * tau_sat, 0.999 * tau_sat, 401)
    near = tau_sat * (1.0 - np.geomspace(1e-6, 1e-1, 30))
    small = np.geomspace(1e-6, 10.0, 30)
    return np.concatenate([lin, near, -near, small, -small, [0.0]])


def test_deflection_convention() -> None:
    est = estimator("consistent")
    assert est.deflection(3.0, 0.01) == pytest.approx(3.0 / N - 0.01, abs=1e-18)
    # the motor driving the link forward gives a positive deflection and a positive torque
    e = est.estimate(N * (0.2 + 1e-4), 0.2)
    assert e.deflection > 0 and e.tau > 0


def test_saturation_torque_value() -> None:
    est = estimator("command", 0.9)
    assert est.tau_sat == pytest.approx(math.tan(0.9 * math.pi / 2) / HD.C_f, rel=1e-14)


def test_consistent_mode_inverts_forward_model() -> None:
    comp = Compliance(HD, N)
    est = estimator("consistent")
    q = 0.3
    worst = 0.0
    for tau in torque_grid():
        delta = comp.deflection(float(tau))
        e = est.estimate(N * (q + delta), q, motor_command=123.0)  # command is ignored
        assert not e.flagged
        # the deflection is rebuilt from two angles: its round-off (~eps q) times the local
        # stiffness bounds what any inversion can do; the estimator must reach it.
        floor = 4 * np.finfo(float).eps * (abs(q) + abs(delta)) * comp.stiffness(float(tau))
        err = abs(e.tau - tau)
        assert err <= 1e-9 * max(1.0, abs(tau)) + floor, (tau, err)
        worst = max(worst, err / max(1.0, abs(tau)))
    assert worst < 1e-9


def test_command_mode_exact_when_command_equals_wave_generator_torque() -> None:
    comp = Compliance(HD, N)
    est = estimator("command")
    for tau in torque_grid():
        delta = comp.deflection(float(tau))
        e = est.estimate(N * delta, 0.0, motor_command=float(tau) / N)
        assert not e.flagged
        floor = 4 * np.finfo(float).eps * abs(delta) * comp.stiffness(float(tau))
        assert abs(e.tau - tau) <= 1e-9 * max(1.0, abs(tau)) + floor


@pytest.mark.parametrize("command", [-1.5, -0.2, 0.0, 0.05, 1.5, 40.0])
def test_command_mode_error_is_the_wave_generator_term(command: float) -> None:
    comp = Compliance(HD, N)
    est = estimator("command")
    bound = est.command_mode_error_bound()
    assert bound == pytest.approx(2.0 / (HD.C_g * HD.K_go * N))
    for tau in np.linspace(-900.0, 900.0, 37):
        delta = comp.deflection(float(tau))
        e = est.estimate(N * delta, 0.0, motor_command=command)
        arg = HD.C_f * HD.K_fo * (delta - wg_torsion(command) / N)
        if abs(arg) >= 0.98 * math.pi / 2:
            # the wrong wave-generator torque (up to 1/(C_g K_go N) = 1.25 mrad, 8 % of the
            # flexspline's range) can push the tan argument over the saturation limit
            assert e.saturated and e.tau == math.copysign(est.tau_sat, arg)
            continue
        assert not e.flagged
        # in flexspline-torsion terms the error is exactly the wave-generator difference
        fs_est = math.atan(HD.C_f * e.tau) / (HD.C_f * HD.K_fo)
        fs_true = math.atan(HD.C_f * tau) / (HD.C_f * HD.K_fo)
        wg_diff = (wg_torsion(tau / N) - wg_torsion(command)) / N
        assert fs_est - fs_true == pytest.approx(wg_diff, abs=1e-15)
        assert abs(fs_est - fs_true) <= bound
        # and in torque terms it is bounded by the largest local stiffness on the way
        k_max = max(comp.params.K_fo * (1 + (HD.C_f * x) ** 2) for x in (tau, e.tau))
        assert abs(e.tau - tau) <= k_max * abs(wg_diff) * (1 + 1e-9) + 1e-9


@pytest.mark.parametrize("mode", ["command", "consistent"])
def test_saturation_flags_and_stays_finite(mode: str) -> None:
    comp = Compliance(HD, N)
    est = estimator(mode)
    cmd_for = (lambda tau: tau / N) if mode == "command" else (lambda tau: 0.0)
    # just below the saturation torque: not flagged
    tau_in = 0.999 * est.tau_sat
    e = est.estimate(N * comp.deflection(tau_in), 0.0, cmd_for(tau_in))
    assert not e.saturated
    # above it, up to and beyond the law's largest deflection (where the inverse is undefined)
    dmax = comp.max_deflection()
    for sign in (1.0, -1.0):
        for delta in (comp.deflection(1.001 * est.tau_sat), 0.999999 * dmax, dmax, 2 * dmax, 1.0):
            e = est.estimate(N * sign * delta, 0.0, cmd_for(sign * est.tau_sat))
            assert e.saturated and e.flagged and not e.invalid
            assert math.isfinite(e.tau)
            assert e.tau == sign * est.tau_sat
    assert est.saturated_count == 10


@pytest.mark.parametrize("mode", ["command", "consistent"])
def test_non_finite_input_holds_last_valid_estimate(mode: str) -> None:
    comp = Compliance(HD, N)
    est = estimator(mode)
    first = est.estimate(math.nan, 0.0, 0.0)
    assert first.invalid and first.flagged and first.tau == 0.0 and first.deflection == 0.0
    delta = comp.deflection(50.0)
    good = est.estimate(N * delta, 0.0, 50.0 / N)
    assert not good.flagged
    for args in ((math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (-math.inf, 0.0, 0.0)):
        e = est.estimate(*args)
        assert e.invalid and e.tau == good.tau and e.deflection == good.deflection
    e = est.estimate(N * delta, 0.0, math.nan)
    if mode == "command":
        assert e.invalid and e.tau == good.tau
    else:  # the command is not used in consistent mode
        assert not e.invalid and e.tau == good.tau
    assert est.invalid_count == (5 if mode == "command" else 4)
    est.reset()
    assert est.invalid_count == 0
    assert est.estimate(math.nan, 0.0).tau == 0.0


def test_bad_params_rejected() -> None:
    with pytest.raises(ValueError):
        TorqueEstimator(MODULE, replace(EstimatorParams(), saturation_fraction=1.0))


def test_constraint_torque_sign_and_baseline() -> None:
    # eq. 17: M q'' + ... = u + tau_c; the same motion in free space needs u_free = u + tau_c.
    assert constraint_torque(tau_hat=3.0, tau_free=5.0) == 2.0
    base = FreeSpaceBaseline.from_samples([0.0, 1.0, 2.0], [[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]],
                                          ("joint1", "joint2"), "fp")
    c2 = ConstraintTorqueEstimator(base, "joint2")
    assert c2.tau_free(0.5) == pytest.approx(2.0)
    assert c2.update(tau_hat=1.5, t=0.5) == pytest.approx(0.5)
    assert ConstraintTorqueEstimator(base, "joint1").update(0.0, 1.5) == pytest.approx(3.0)


def _eq13_deflection(hd: Any, n: float, tau: float) -> float:
    """Eq. 13 written out from the paper's eqs. 10 and 12 (link side, motor-side wave
    generator at τ/N): independent of hdforce.harmonic_drive."""
    tg = tau / n
    wg = math.copysign((1.0 - math.exp(-hd.C_g * abs(tg))) / (hd.C_g * hd.K_go), tg)
    return math.atan(hd.C_f * tau) / (hd.C_f * hd.K_fo) + wg / n


def _eq13_inverse(hd: Any, n: float, delta: float) -> float:
    """τ with eq. 13's deflection equal to ``delta``, by bracketing and Brent's method."""
    from scipy.optimize import brentq

    if delta == 0.0:
        return 0.0
    sign = math.copysign(1.0, delta)
    hi = 1.0
    while sign * _eq13_deflection(hd, n, sign * hi) < abs(delta):
        hi *= 2.0
    lo, hi = (0.0, hi) if delta > 0 else (-hi, 0.0)
    return float(brentq(lambda t: _eq13_deflection(hd, n, t) - delta, lo, hi,
                        xtol=1e-300, rtol=4 * np.finfo(float).eps, maxiter=500))


def test_inverse_matches_an_independent_solution_of_eq_13() -> None:
    """torque_from_deflection against eq. 13 written out here and solved by Brent's method."""
    rng = np.random.default_rng(11)
    for hd in (HD, replace(HD, C_f=0.03, C_g=0.5), replace(HD, K_go=40.0)):
        c = Compliance(hd, N)
        dmax = c.max_deflection()
        deltas = np.concatenate([rng.uniform(-0.999, 0.999, 300) * dmax,
                                 rng.uniform(-1e-3, 1e-3, 100) * dmax, [0.0, -0.0]])
        for d in deltas:
            tau = c.torque_from_deflection(float(d))
            ref = _eq13_inverse(hd, N, float(d))
            # the inverse stops at |deflection error| <= 1e-14 rad: that, in torque
            slope = 1.0 / (1.0 / (hd.K_fo * (1.0 + (hd.C_f * ref) ** 2))
                           + math.exp(-hd.C_g * abs(ref) / N) / (hd.K_go * N * N))
            assert abs(tau - ref) <= 2e-14 * slope + 4e-16 * abs(ref), (d, tau, ref)
            assert abs(_eq13_deflection(hd, N, tau) - float(d)) <= 1.5e-14
        assert c == Compliance(hd, N) and "_dmax" not in repr(c)
    with pytest.raises(ValueError, match="outside"):
        Compliance(HD, N).torque_from_deflection(Compliance(HD, N).max_deflection())

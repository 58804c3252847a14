"""The rotor-balance blend: the torque a simulated rotor transmits, recovered at low frequency
from its command and motion; eq. 14's estimate kept at high frequency."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hdforce.config import load_config
from hdforce.rotor_balance import RotorBalanceBlend

PERIOD = 1e-3


def _module(load_friction: float = 0.01):
    """config a's joint1, told a kinematic error and a load friction (as a calibration)."""
    cfg = load_config("config/config_a.yaml").with_overrides({"nominal": {"joint1": {
        "harmonic_drive": {"kinematic_error": [{"order": 2, "amplitude": 1.2e-4,
                                                "phase": -0.9}],
                           "load_friction": load_friction}}}})
    return cfg.nominal.module("joint1")


def _rotor_run(mod, seconds: float = 12.0):
    """A rotor driven independently of the blend's formula: the transmitted torque τ_f(t)
    (a slow swing and a 40 Hz ripple) is given, and the motor torque the rotor needs to
    follow θ_m(t) is its forward dynamics, J θ̈ + friction + τ_f (1/N + ke') + μ |τ_f| s / N,
    evaluated on a known smooth motor motion. Samples at 1 kHz."""
    N = mod.gear_ratio
    J = mod.rotor_inertia
    fr = mod.friction
    hd = mod.harmonic_drive
    (h,) = hd.kinematic_error
    t = np.arange(0.0, seconds, PERIOD)
    theta = N * (0.4 * np.sin(0.7 * t) + 0.1 * t)            # motor angle (rad)
    omega = N * (0.28 * np.cos(0.7 * t) + 0.1)
    alpha = N * (-0.196 * np.sin(0.7 * t))
    tau_f = 12.0 * np.sin(0.5 * t) + 3.0 + 0.4 * np.sin(2 * np.pi * 40.0 * t)
    dke = h.order * h.amplitude * np.cos(h.order * theta + h.phase)
    s = np.tanh(omega / (fr.coulomb_velocity_scale * N))
    command = (J * alpha + fr.motor_viscous * omega + fr.motor_coulomb * s
               + tau_f * (1.0 / N + dke) + hd.load_friction * np.abs(tau_f) * s / N)
    return t, theta, omega, tau_f, command


def _band(x: np.ndarray, lo: float, hi: float) -> float:
    X = np.fft.rfft(x)
    f = np.fft.rfftfreq(x.size, PERIOD)
    y = np.fft.irfft(np.where((f >= lo) & (f < hi), X, 0.0), x.size)
    return float(np.sqrt(np.mean(y ** 2)))


def test_the_blend_recovers_the_low_frequency_torque_and_keeps_the_fast_estimate() -> None:
    """τ̂ off by a slow 0.5 N·m error (a compliance model's): through a 5 Hz blend the error
    below 1 Hz falls to under 8 % of it: what is left is the error's share in the small terms
    that the balance takes from τ̂, N ke' + μ sgn s (up to 0.034 here), by design (linear in
    the measured signals). The 40 Hz ripple that τ̂ carries passes (its amplitude within
    5 %), and so does the estimate's fast noise (the blend does not filter eq. 14 above its
    crossover)."""
    mod = _module()
    t, theta, omega, tau_f, command = _rotor_run(mod)
    slow_error = 0.5 * np.sin(0.5 * t + 1.0)
    noise = np.random.default_rng(0).normal(0.0, 0.02, t.size)
    tau_hat = tau_f + slow_error + noise
    blend = RotorBalanceBlend(mod, 5.0, PERIOD)
    out = np.array([blend.update(float(a), float(b), float(c), float(d))
                    for a, b, c, d in zip(tau_hat, theta, omega, command, strict=True)])
    late = t >= 2.0
    err = (out - tau_f)[late]
    before = _band((tau_hat - tau_f)[late], 0.0, 1.0)
    after = _band(err, 0.0, 1.0)
    ripple_in = _band(tau_f[late], 35.0, 45.0)
    ripple_out = _band(out[late], 35.0, 45.0)
    print(f"below 1 Hz: error {before:.4f} -> {after:.5f} N·m; 40 Hz ripple {ripple_in:.4f} "
          f"-> {ripple_out:.4f} N·m; noise above 100 Hz {_band(err, 100.0, 500.0):.4f} N·m")
    assert after < 0.08 * before
    assert ripple_out == pytest.approx(ripple_in, rel=0.05)
    assert _band(err, 100.0, 500.0) == pytest.approx(_band(noise[late], 100.0, 500.0), rel=0.1)


def test_without_the_load_friction_the_balance_is_off_where_the_drive_is_loaded() -> None:
    """A module told no load friction while its drive has μ = 0.01: the low-frequency error is
    about μ |τ_f| (here 0.01 · ~10 N·m), several times the told module's 0.018 N·m above.
    The blend is only as good as the rotor's calibrated friction."""
    truth = _module(0.01)
    t, theta, omega, tau_f, command = _rotor_run(truth)
    blend = RotorBalanceBlend(_module(0.0), 5.0, PERIOD)
    out = np.array([blend.update(float(a), float(b), float(c), float(d))
                    for a, b, c, d in zip(tau_f, theta, omega, command, strict=True)])
    late = t >= 2.0
    low = _band((out - tau_f)[late], 0.0, 1.0)
    print(f"below 1 Hz without μ: {low:.4f} N·m")
    assert 0.03 < low < 0.2


def test_state_round_trip_start_and_bad_settings() -> None:
    """A blend given another's state continues it exactly; a fresh one starts at the steady
    state of its first inputs (constant inputs give a constant output, the balance's); the
    crossover must be in (0, a tenth of the sample rate]."""
    mod = _module()
    _, theta, omega, tau_f, command = _rotor_run(mod, 1.0)
    a = RotorBalanceBlend(mod, 5.0, PERIOD)
    for k in range(500):
        a.update(float(tau_f[k]), float(theta[k]), float(omega[k]), float(command[k]))
    b = RotorBalanceBlend(mod, 5.0, PERIOD)
    b.set_state(a.state)
    for k in range(500, 600):
        args = (float(tau_f[k]), float(theta[k]), float(omega[k]), float(command[k]))
        assert a.update(*args) == b.update(*args)
    fresh = RotorBalanceBlend(mod, 5.0, PERIOD)
    inst = fresh.balance_without_inertia(10.0, 3.0, 0.0, 0.11)
    outs = [fresh.update(10.0, 3.0, 0.0, 0.11) for _ in range(50)]
    np.testing.assert_allclose(outs, inst, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="9 values"):
        b.set_state((0.0,) * 3)
    for bad in (0.0, -1.0, 101.0, math.nan):
        with pytest.raises(ValueError, match="crossover"):
            RotorBalanceBlend(mod, bad, PERIOD)

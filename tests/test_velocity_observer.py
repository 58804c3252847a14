"""Tier 1: the velocity observer against its design (poles) and against measured signals."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from hdforce.velocity_observer import (
    ModelVelocityObserver,
    VelocityObserver,
    model_observer_gains,
    observer_gains,
)

T = 1e-3


@pytest.mark.parametrize("bw,zeta", [(150.0, 0.7), (50.0, 1.0), (80.0, 1.5)])
def test_error_dynamics_have_the_poles_of_the_continuous_loop(bw: float, zeta: float) -> None:
    l1, l2 = observer_gains(bw, zeta, T)
    # error dynamics e_{k+1} = A e_k of the alpha-beta filter, [angle; velocity·T]
    A = np.array([[1.0 - l1, 1.0 - l1], [-l2, 1.0 - l2]])
    got = np.sort_complex(np.linalg.eigvals(A))
    w = 2 * math.pi * bw
    roots = np.roots([1.0, zeta * 2 * w, w * w]).astype(complex)
    want = np.sort_complex(np.array([cmath.exp(r * T) for r in roots]))
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_a_ramp_is_followed_without_error_and_a_start_is_bumpless() -> None:
    o = VelocityObserver(150.0, 0.7)
    assert o.update(0.25, T) == 0.0 and o.angle == 0.25      # first sample initializes
    v = [o.update(0.25 + 0.4 * k * T, T) for k in range(1, 400)]
    assert v[-1] == pytest.approx(0.4, abs=1e-9)
    o.reset()
    assert not o.initialized


def _track(bw: float, zeta: float) -> tuple[float, int]:
    q = 2 * math.pi / 2**20
    o = VelocityObserver(bw, zeta)
    rng = np.random.default_rng(0)
    t = np.arange(20000) * T
    x = 0.3 * np.sin(t) + 0.01 * t
    y = np.round((x + rng.normal(0.0, 2e-6, t.size)) / q) * q
    v = np.array([o.update(float(a), T) for a in y])
    noise = float(np.std((v - (0.3 * np.cos(t) + 0.01))[2000:]))
    o2 = VelocityObserver(bw, zeta)
    f = 5.0
    vs = np.array([o2.update(float(a), T) for a in np.sin(2 * math.pi * f * t)])
    ref = 2 * math.pi * f * np.cos(2 * math.pi * f * t)
    delay = min(range(40), key=lambda d: float(np.sum((vs[4000:] - np.roll(ref, d)[4000:])**2)))
    return noise, delay


@pytest.mark.parametrize("bw,zeta,noise,delay", [(150.0, 0.7, 1.4e-3, 1), (50.0, 1.0, 1.3e-3, 6)])
def test_measured_noise_and_delay(bw: float, zeta: float, noise: float, delay: int) -> None:
    got_noise, got_delay = _track(bw, zeta)
    assert got_noise == pytest.approx(noise, rel=0.1)
    assert got_delay == delay
    # the delay is the continuous loop's 2ζ/ω within a sample
    assert abs(got_delay * T - 2 * zeta / (2 * math.pi * bw)) <= T


def test_bad_settings_are_refused() -> None:
    for args in ((0.0, 0.7), (150.0, 0.0), (600.0, 0.7)):
        with pytest.raises(ValueError):
            observer_gains(args[0], args[1], T)


# ---- the model observer (acceleration feedforward + unmodelled-acceleration state) ----------


@pytest.mark.parametrize("bw,zeta", [(35.0, 0.7), (25.0, 1.0), (60.0, 1.5)])
def test_model_observer_error_has_the_three_poles(bw: float, zeta: float) -> None:
    l1, l2, l3 = model_observer_gains(bw, zeta, T)
    F = np.array([[1.0, T, 0.5 * T * T], [0.0, 1.0, T], [0.0, 0.0, 1.0]])
    L = np.array([l1, l2 / T, l3 / (T * T)])
    H = np.array([[1.0, 0.0, 0.0]])
    w = 2 * math.pi * bw
    roots = np.concatenate([[-w], np.roots([1.0, 2 * zeta * w, w * w])]).astype(complex)
    # characteristic polynomials (a triple pole at ζ = 1 makes eigenvalues ill-conditioned)
    got = np.poly((np.eye(3) - np.outer(L, H)) @ F)
    want = np.poly(np.array([cmath.exp(r * T) for r in roots])).real
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_model_observer_follows_an_unmodelled_constant_acceleration() -> None:
    o = ModelVelocityObserver(35.0, 0.7)
    a = 2.0
    assert o.update(0.1, T, 0.0) == 0.0 and o.angle == 0.1
    for k in range(1, 3000):
        v = o.update(0.1 + 0.5 * a * (k * T) ** 2, T, 0.0)
    assert v == pytest.approx(a * 2999 * T, abs=1e-8)
    assert o.disturbance == pytest.approx(a, abs=1e-6)


def _model_track(noise: bool, vibration: float, scale: float) -> float:
    """Velocity error rms of the 35 Hz model observer on 20-bit angles of
    0.3 sin t + 0.01 t + vibration · sin(2π 120 t), fed ``scale`` × the true mean acceleration
    of each period."""
    q = 2 * math.pi / 2**20
    rng = np.random.default_rng(0)
    t = np.arange(20000) * T
    w = 2 * math.pi * 120.0
    x = 0.3 * np.sin(t) + 0.01 * t + vibration * np.sin(w * t)
    v_true = 0.3 * np.cos(t) + 0.01 + vibration * w * np.cos(w * t)
    y = np.round((x + rng.normal(0.0, 2e-6, t.size)) / q) * q if noise else x
    o = ModelVelocityObserver(35.0, 0.7)
    v = np.zeros(t.size)
    for k in range(t.size):
        acc = scale * (v_true[k] - v_true[k - 1]) / T if k else 0.0
        v[k] = o.update(float(y[k]), T, float(acc))
    return float(np.std((v - v_true)[2000:]))


def test_model_observer_noise_and_vibration() -> None:
    """The figures of the docstring: encoder noise 10x below the 300 Hz tracking observer's,
    a 120 Hz vibration followed, and a model 30 % short scales only that part."""
    noise = _model_track(True, 0.0, 1.0)
    assert noise == pytest.approx(3.3e-4, rel=0.1)
    tracking_noise, _ = _track(300.0, 0.7)
    assert noise < tracking_noise / 8
    vib_rms = 1e-4 * 2 * math.pi * 120.0 / math.sqrt(2)
    assert _model_track(False, 1e-4, 1.0) < 0.01 * vib_rms
    short = _model_track(False, 1e-4, 0.7)
    assert short == pytest.approx(0.3 * vib_rms, rel=0.2)


def test_model_observer_refuses_bad_settings() -> None:
    for args in ((0.0, 0.7), (35.0, 0.0), (600.0, 0.7)):
        with pytest.raises(ValueError):
            model_observer_gains(args[0], args[1], T)
        with pytest.raises(ValueError):
            ModelVelocityObserver(args[0], args[1])

"""Tier 1: the velocity observer against its design (poles) and against measured signals."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from hdforce.velocity_observer import VelocityObserver, observer_gains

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

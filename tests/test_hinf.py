"""Independent H∞ norm (hdforce.hinf) against frequency sweeps, python-control and a closed form."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from hdforce.hinf import hinf_norm, sigma_max


def _random_stable(rng: np.random.Generator, n: int, m: int, p: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    # Random poles, some lightly damped, in a random basis.
    blocks = []
    k = 0
    while k < n:
        if n - k >= 2 and rng.random() < 0.6:
            wn = 10 ** rng.uniform(-1, 2)
            zeta = 10 ** rng.uniform(-2.5, -0.3)
            blocks.append(np.array([[-zeta * wn, wn * math.sqrt(1 - zeta**2)],
                                    [-wn * math.sqrt(1 - zeta**2), -zeta * wn]]))
            k += 2
        else:
            blocks.append(np.array([[-(10 ** rng.uniform(-1, 2))]]))
            k += 1
    J = np.zeros((n, n))
    i = 0
    for b in blocks:
        J[i:i + b.shape[0], i:i + b.shape[0]] = b
        i += b.shape[0]
    T = rng.normal(size=(n, n)) + 3 * np.eye(n)
    A = T @ J @ np.linalg.inv(T)
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(p, n))
    D = rng.normal(size=(p, m)) * (rng.random() < 0.5)
    return A, B, C, D


def _sweep_peak(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray) -> float:
    """Dense log sweep over the pole frequencies, then a local refinement of the best bins."""
    poles = np.abs(np.linalg.eigvals(A))
    w = np.concatenate([[0.0], np.logspace(math.log10(poles.min()) - 3,
                                           math.log10(poles.max()) + 3, 4000)])
    s = np.array([sigma_max(A, B, C, D, float(x)) for x in w])
    best = float(max(s.max(), sigma_max(A, B, C, D, math.inf)))
    for k in np.argsort(s)[-5:]:
        lo = w[max(k - 1, 0)]
        hi = w[min(k + 1, w.size - 1)]
        if hi <= lo:
            continue
        r = minimize_scalar(lambda x: -sigma_max(A, B, C, D, float(x)), bounds=(lo, hi),
                            method="bounded", options={"xatol": 1e-12 * max(hi, 1.0)})
        best = max(best, float(-r.fun))
    return best


@pytest.mark.parametrize("seed", range(12))
def test_random_stable_systems_against_sweep_and_python_control(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 7))
    m = int(rng.integers(1, 4))
    p = int(rng.integers(1, 4))
    A, B, C, D = _random_stable(rng, n, m, p)
    res = hinf_norm(A, B, C, D)
    sweep = _sweep_peak(A, B, C, D)
    # The algorithm's value is attained (it is sigma_max at its peak frequency) ...
    assert sigma_max(A, B, C, D, res.peak_frequency) == pytest.approx(res.norm, rel=1e-12)
    # ... no sampled frequency exceeds its certified upper bound ...
    assert sweep <= res.upper * (1 + 1e-9)
    # ... and the refined sweep finds the same peak.
    assert res.norm == pytest.approx(sweep, rel=1e-6)
    ref = float(control.norm(control.ss(A, B, C, D), p="inf"))
    assert res.norm == pytest.approx(ref, rel=1e-6)


@pytest.mark.parametrize("zeta", [0.5, 0.05, 1e-3])
def test_second_order_resonance_closed_form(zeta: float) -> None:
    wn = 7.0
    A = np.array([[0.0, 1.0], [-wn**2, -2 * zeta * wn]])
    B = np.array([[0.0], [wn**2]])
    C = np.array([[1.0, 0.0]])
    D = np.zeros((1, 1))
    exact = 1.0 / (2 * zeta * math.sqrt(1 - zeta**2)) if zeta < 1 / math.sqrt(2) else 1.0
    res = hinf_norm(A, B, C, D)
    assert res.norm == pytest.approx(exact, rel=1e-8)
    assert res.peak_frequency == pytest.approx(wn * math.sqrt(1 - 2 * zeta**2), rel=1e-4)


def test_feedthrough_dominated_and_static() -> None:
    A = np.array([[-1.0]])
    B = np.array([[1.0]])
    C = np.array([[-1.0]])
    D = np.array([[2.0]])            # G = 2 - 1/(s+1): |G| grows from 1 (DC) to 2 (inf)
    res = hinf_norm(A, B, C, D)
    assert res.norm == pytest.approx(2.0, rel=1e-9)
    assert math.isinf(res.peak_frequency)


def test_unstable_gives_inf_and_shapes_are_checked() -> None:
    A = np.array([[0.5]])
    B = C = np.ones((1, 1))
    assert math.isinf(hinf_norm(A, B, C, np.zeros((1, 1))).norm)
    with pytest.raises(ValueError, match="D must have shape"):
        hinf_norm(-np.eye(2), np.ones((2, 1)), np.ones((1, 2)), np.zeros((2, 2)))

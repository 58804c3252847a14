"""Independent H∞ norm of a stable continuous-time LTI system (Hamiltonian method).

This module deliberately shares no code with :mod:`hdforce.lmi`: it is the independent check of
the γ that the LMI synthesis claims. It implements the Bruinsma-Steinbuch two-step algorithm
(Bruinsma & Steinbuch, "A fast algorithm to compute the H∞-norm of a transfer function matrix",
Systems & Control Letters 14, 1990), a quadratically convergent refinement of the
Boyd-Balakrishnan-Kabamba bisection:

For ``G(s) = C (sI - A)^{-1} B + D`` with ``A`` Hurwitz and ``γ > σ_max(D)``, ``‖G‖∞ ≥ γ`` iff
the Hamiltonian

    H(γ) = [[A + B R⁻¹ Dᵀ C,            B R⁻¹ Bᵀ          ],
            [-Cᵀ (I + D R⁻¹ Dᵀ) C,      -(A + B R⁻¹ Dᵀ C)ᵀ]],    R = γ² I - Dᵀ D,

has an eigenvalue on the imaginary axis; its imaginary eigenvalues ``jω`` are the frequencies
where ``σ_max(G(jω)) = γ``. Each iteration evaluates σ_max at the midpoints of consecutive
crossing frequencies, which gives a new lower bound (always a value the norm attains) until
``H((1 + 2 tol) γ_lb)`` has no imaginary eigenvalue.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class HinfNorm:
    """Result of :func:`hinf_norm`.

    Attributes
    ----------
    norm : float
        ``‖G‖∞`` (a lower bound attained at ``peak_frequency``; the true norm is below
        ``upper``). ``inf`` when ``A`` is not Hurwitz.
    upper : float
        Certified upper bound, ``(1 + 2 tol) norm`` (``inf`` when ``A`` is not Hurwitz).
    peak_frequency : float
        ω (rad/s) where σ_max(G(jω)) = ``norm``; ``inf`` when the peak is the feedthrough D.
    iterations : int
        Hamiltonian eigenvalue problems solved.
    """

    norm: float
    upper: float
    peak_frequency: float
    iterations: int


def _check(A: Array, B: Array, C: Array, D: Array) -> tuple[Array, Array, Array, Array]:
    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.atleast_2d(np.asarray(B, dtype=float))
    C = np.atleast_2d(np.asarray(C, dtype=float))
    D = np.atleast_2d(np.asarray(D, dtype=float))
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"hinf_norm: A must be square, got shape {A.shape}")
    if B.shape[0] != n:
        raise ValueError(f"hinf_norm: B must have {n} rows, got shape {B.shape}")
    if C.shape[1] != n:
        raise ValueError(f"hinf_norm: C must have {n} columns, got shape {C.shape}")
    if D.shape != (C.shape[0], B.shape[1]):
        raise ValueError(f"hinf_norm: D must have shape {(C.shape[0], B.shape[1])}, "
                         f"got {D.shape}")
    for name, m in (("A", A), ("B", B), ("C", C), ("D", D)):
        if not np.all(np.isfinite(m)):
            raise ValueError(f"hinf_norm: {name} has non-finite entries")
    return A, B, C, D


def sigma_max(A: Array, B: Array, C: Array, D: Array, omega: float) -> float:
    """Largest singular value of ``G(jω) = C (jωI - A)^{-1} B + D``.

    Parameters
    ----------
    A, B, C, D : ndarray
        State space, shapes (n, n), (n, m), (p, n), (p, m).
    omega : float
        Frequency (rad/s); ``inf`` gives σ_max(D).
    """
    if math.isinf(omega):
        return float(np.linalg.norm(D, 2)) if D.size else 0.0
    n = A.shape[0]
    G = C @ np.linalg.solve(1j * omega * np.eye(n) - A, B.astype(complex)) + D
    return float(np.linalg.norm(G, 2))


def _crossings(A: Array, B: Array, C: Array, D: Array, gamma: float) -> Array:
    """Sorted nonnegative ω with jω an (approximately) imaginary eigenvalue of H(γ)."""
    p, m = D.shape
    R = gamma**2 * np.eye(m) - D.T @ D
    Rinv = np.linalg.inv(R)
    Ah = A + B @ Rinv @ D.T @ C
    H = np.block([
        [Ah, B @ Rinv @ B.T],
        [-C.T @ (np.eye(p) + D @ Rinv @ D.T) @ C, -Ah.T],
    ])
    lam = np.linalg.eigvals(H)
    scale = max(1.0, float(np.linalg.norm(H, 1)))
    tol = 1e-8 * scale
    w = np.sort(np.abs(lam[np.abs(lam.real) < tol].imag))
    return np.asarray(w, dtype=float)


def hinf_norm(A: Array, B: Array, C: Array, D: Array, *, tol: float = 1e-9,
              max_iterations: int = 100) -> HinfNorm:
    """H∞ norm of the stable system (A, B, C, D) by the Bruinsma-Steinbuch algorithm.

    Parameters
    ----------
    A, B, C, D : ndarray
        State space, shapes (n, n), (n, m), (p, n), (p, m); A must be Hurwitz for a finite
        norm.
    tol : float
        Relative tolerance: the result is certified within a factor ``1 + 2 tol``.
    max_iterations : int
        Bound on the number of Hamiltonian eigenvalue problems.

    Returns
    -------
    HinfNorm
        ``norm`` = ``inf`` when A has an eigenvalue with nonnegative real part.
    """
    A, B, C, D = _check(A, B, C, D)
    n = A.shape[0]
    if n == 0 or B.shape[1] == 0 or C.shape[0] == 0:
        s = float(np.linalg.norm(D, 2)) if D.size else 0.0
        return HinfNorm(s, s, math.inf, 0)
    if np.max(np.linalg.eigvals(A).real) >= 0.0:
        return HinfNorm(math.inf, math.inf, 0.0, 0)
    # Initial lower bound: D, DC gain, and the frequency of the lightest-damped pole.
    candidates: list[float] = [math.inf, 0.0]
    poles = np.linalg.eigvals(A)
    ratio = np.abs(poles.imag / np.abs(poles))
    k = int(np.argmax(ratio)) if np.any(poles.imag != 0) else int(np.argmin(np.abs(poles)))
    candidates.append(float(abs(poles[k])) if np.any(poles.imag != 0)
                      else float(abs(poles[k].real)))
    gamma_lb = -1.0
    omega_peak = math.inf
    for w0 in candidates:
        s0 = sigma_max(A, B, C, D, w0)
        if s0 > gamma_lb:
            gamma_lb, omega_peak = s0, w0
    if gamma_lb == 0.0:
        return HinfNorm(0.0, 0.0, math.inf, 0)
    iterations = 0
    while iterations < max_iterations:
        iterations += 1
        gamma = (1.0 + 2.0 * tol) * gamma_lb
        cross = _crossings(A, B, C, D, gamma)
        if cross.size == 0:
            break
        mids = cross if cross.size == 1 else 0.5 * (cross[:-1] + cross[1:])
        improved = False
        for wm in mids:
            s = sigma_max(A, B, C, D, float(wm))
            if s > gamma_lb:
                gamma_lb, omega_peak, improved = s, float(wm), True
        if not improved:
            # Crossings that raise no midpoint above the bound are numerical ghosts.
            break
    return HinfNorm(gamma_lb, (1.0 + 2.0 * tol) * gamma_lb, omega_peak, iterations)

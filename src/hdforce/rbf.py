"""Adaptive Gaussian RBF compensators of one joint module (section 4.1), plain numpy.

Networks
--------
Gaussian basis, eq. 28, with centers ``c_j`` (m, d) and one common width b::

    Phi_j(X) = exp(-||X - c_j||^2 / (2 b^2)),   j = 1..m                  (eq. 28)

and a network output ``W^T Phi(X)``. Module i has three networks:

* f̂_i(q_i, q̇_i) = Ŵ_fᵀ Φ_f(q_i, q̇_i)                                   (eq. 34)
* ĝ_i(q_i) = g_nominal + Ŵ_gᵀ Φ_g(q_i), clipped to
  [g_min_fraction, g_max_fraction] · g_nominal                          (eq. 35, see below)
* ĥ_i(|x_ie|) = Ŵ_hᵀ Φ_h(|x_ie|)                                         (eq. 30)

and the robust term ω̂_i (eq. 44).

ĝ learns a correction. The paper's ĝ = Ŵ_gᵀΦ_g starts at 0 with zero weights, and the law
divides by it (eq. 45). Here ĝ = g_nominal + Ŵ_gᵀΦ_g (g_nominal = 1/M_i0, given by the caller),
so zero weights mean the nominal model, and the output is clipped to a band around g_nominal
so that 1/ĝ stays bounded whatever the weights do.

Adaptive laws, eqs. 41-44 in dimensionally correct form
-------------------------------------------------------
The paper's adaptation signal ``Y B̄ x̄ - N B̄ x_c`` has the wrong dimensions and sign
(docs/design.md §6). With the closed loop (eq. 47) ``ẋ_e = A_e x_e + B_e d_e + B_e Δ`` where
``Δ = (f - f̂) + (g - ĝ)(u + τ_c) + h - ĥ - ω̂`` is the acceleration mismatch (the robust term
enters the control, and hence Δ, as ``-ω̂``), take

    V = x_eᵀ P₁ x_e + W̃_fᵀW̃_f/η_f + W̃_gᵀW̃_g/η_g + W̃_hᵀW̃_h/η_h + ω̃²/λ,   W̃ = W - Ŵ,
    ω̃ = ω - ω̂.

Then ``V̇ = x_eᵀ(A_eᵀP₁ + P₁A_e)x_e + 2 x_eᵀP₁B_e d_e + 2 s Δ - 2 Σ W̃ᵀŴ̇/η - 2 ω̃ ω̂̇/λ``
with the **scalar** adaptation signal ``s = B_eᵀ P₁ x_e`` (supplied by the caller; B_e is the
column through which the plant's acceleration enters x_e). Writing
``Δ = W̃_fᵀΦ_f + W̃_gᵀΦ_g (u+τ_c) + W̃_hᵀΦ_h + ω - ω̂`` (eqs. 31, 36-40, with the lumped
approximation error ω treated as a constant, as the paper does in eq. 65), the cross terms
cancel exactly with::

    Ŵ̇_f = η_f s Φ_f(q, q̇)                                               (eq. 41)
    Ŵ̇_g = η_g s Φ_g(q) (u + τ_c)                                         (eq. 42)
    Ŵ̇_h = η_h s Φ_h(|x_e|)                                               (eq. 43)
    ω̂̇  = λ s                                                             (eq. 44)

leaving V̇ = the H∞ part of eq. 66. The sign of eq. 44: because ω̂ enters the control as
``-ω̂`` (no sign(s) factor), the term to cancel is ``2 s ω̃``, which needs ``ω̂̇ = +λ s``.
The alternative ``ω̂̇ = λ|s|`` would make ω̂ grow monotonically and, for s < 0, add
``+2|s| ω̂ > 0`` to V̇: it only fits a robust term applied as ``-ω̂ sign(s)``, which the law
does not use. When ω is not constant, the residual ``2 s (ω(t) - ω°)`` makes the loop
uniformly ultimately bounded rather than asymptotic; the safeguards below keep every
estimate bounded in any case.

Safeguards (a long run can never blow up)
------------------------------------------
* σ-modification: every law gets a leakage ``-σ Ŵ`` (and ``-σ ω̂``), σ = ``RbfParams.sigma``
  (in the Euler step the factor ``1 - σ dt`` is floored at 0, so a large σ dt cannot make the
  leakage overshoot).
* Projection: after each step a weight vector whose Euclidean norm exceeds ``weight_bound`` is
  scaled back onto that ball; ω̂ is clipped to ``[-omega_bound, omega_bound]``.
* ĝ is clipped to ``[g_min_fraction, g_max_fraction] · g_nominal``.
* A non-finite input to :meth:`RbfCompensator.adapt` skips the step (counted in
  :attr:`RbfState.rejected`); outputs for non-finite inputs are the nominal (zero-weight)
  values, never NaN.

Integration is explicit Euler over ``dt`` (deterministic: same inputs, bit-identical state).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from operator import mul
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hdforce.config import RbfNetParams, RbfParams

FloatArray = NDArray[np.float64]


class GaussianRbf:
    """Gaussian radial basis functions with common width (eq. 28).

    Parameters
    ----------
    centers : (m, d) array_like
        Centers c_j; a 1-d array of length m is taken as m centers of dimension 1.
    width : float or (d,) array_like
        Common width b > 0 (same units as the input), or one width per input dimension
        (``exp(-Σ_k (x_k - c_jk)² / (2 b_k²))``: eq. 28 in inputs scaled by 1/b_k).

    Attributes
    ----------
    m, d : int
        Number of neurons and input dimension.
    centers : (m, d) ndarray
        Read-only.

    Notes
    -----
    :meth:`basis` is vectorized numpy (any number of inputs); :meth:`basis_into` is the
    per-sample fast path in plain Python floats (numpy's per-call overhead dominates at
    m = 7, d <= 3).
    """

    def __init__(self, centers: ArrayLike, width: float | Sequence[float]) -> None:
        c = np.array(centers, dtype=np.float64)
        if c.ndim == 1:
            c = c[:, None]
        if c.ndim != 2 or c.shape[0] < 1 or c.shape[1] < 1:
            raise ValueError(f"centers must have shape (m, d), got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise ValueError("centers must be finite")
        b = np.array(width, dtype=np.float64).reshape(-1)
        if b.size == 1:
            b = np.full(c.shape[1], b[0])
        if b.size != c.shape[1] or not (np.all(np.isfinite(b)) and np.all(b > 0.0)):
            raise ValueError(f"width must be > 0 (one number or one per input dimension, "
                             f"{c.shape[1]}), got {width}")
        c.setflags(write=False)
        self.centers = c
        self.m: int = int(c.shape[0])
        self.d: int = int(c.shape[1])
        b.setflags(write=False)
        #: (d,) widths, one per input dimension
        self.widths = b
        self.width = float(b[0])
        # Inputs and centers are scaled by 1/(sqrt(2) b_k): Φ_j = exp(-||x̃ - c̃_j||²).
        scale = 1.0 / (math.sqrt(2.0) * b)
        self._in_scale: tuple[float, ...] = tuple(float(v) for v in scale)
        self._uniform = bool(np.all(b == b[0]))
        self._scale = -1.0 / (2.0 * self.width * self.width)
        if not self._uniform:
            c = c * scale
        self._rows: tuple[tuple[float, ...], ...] = tuple(
            tuple(float(v) for v in row) for row in c)
        self._cols: tuple[tuple[float, ...], ...] = tuple(
            tuple(float(v) for v in c[:, k]) for k in range(self.d))

    def basis(self, x: ArrayLike) -> FloatArray:
        """Φ(x), eq. 28: shape (m,) for x of shape (d,), or (k, m) for x of shape (k, d)."""
        xv = np.asarray(x, dtype=np.float64)
        if xv.ndim == 0:
            xv = xv.reshape(1)
        if xv.shape[-1] != self.d:
            raise ValueError(f"RBF input must have {self.d} entries, got {xv.shape[-1]}")
        if self._uniform:
            sq = np.sum((xv[..., None, :] - self.centers) ** 2, axis=-1)
            return np.asarray(np.exp(self._scale * sq))
        sq = np.sum(((xv[..., None, :] - self.centers) / self.widths) ** 2, axis=-1)
        return np.asarray(np.exp(-0.5 * sq))

    def basis_list(self, x: Sequence[float]) -> list[float]:
        """Φ(x) for one input ``x`` (d floats) as a new list of m floats, eq. 28."""
        exp = math.exp
        cols = self._cols
        if self._uniform:
            sc = self._scale
        else:   # scaled inputs against the scaled centers (_cols, _rows)
            sc = -1.0
            x = [xk * s for xk, s in zip(x, self._in_scale, strict=True)]
        if self.d == 1:
            x0 = x[0]
            return [exp(sc * (x0 - a) * (x0 - a)) for a in cols[0]]
        if self.d == 2:
            x0, x1 = x[0], x[1]
            return [exp(sc * ((x0 - a) * (x0 - a) + (x1 - b) * (x1 - b)))
                    for a, b in zip(cols[0], cols[1], strict=True)]
        if self.d == 3:
            x0, x1, x2 = x[0], x[1], x[2]
            return [exp(sc * ((x0 - a) * (x0 - a) + (x1 - b) * (x1 - b)
                              + (x2 - c) * (x2 - c)))
                    for a, b, c in zip(cols[0], cols[1], cols[2], strict=True)]
        return [exp(sc * sum((xk - ck) * (xk - ck) for xk, ck in zip(x, row, strict=True)))
                for row in self._rows]

    def basis_into(self, x: Sequence[float], out: list[float]) -> None:
        """Φ(x) for one input ``x`` (d floats) written into ``out`` (m floats), eq. 28."""
        out[:] = self.basis_list(x)


class AdaptiveRbfNetwork:
    """A Gaussian RBF network ``Ŵᵀ Φ(x)`` with σ-modified, projected gradient adaptation.

    Parameters
    ----------
    params : RbfNetParams
        Centers (m, d), width b and adaptation rate η.
    sigma : float
        Leakage σ (1/s) of the σ-modification.
    weight_bound : float
        Largest Euclidean norm of the weights (projection).

    Notes
    -----
    The weights are a Python float list of length m updated in place (fast per-sample
    path); :attr:`weights` returns a numpy copy. The basis Φ(x) of the last input is kept:
    :meth:`adapt` right after :meth:`output` at the same input (what a control step does)
    reuses it instead of recomputing it (the same numbers, bit for bit).
    """

    def __init__(self, params: RbfNetParams, sigma: float, weight_bound: float) -> None:
        if params.from_task:
            raise ValueError("the network's centers are placed from the task: pass "
                             "hdforce.rbf_centers.module_rbf_params(config, joint)")
        self.rbf = GaussianRbf(params.centers, params.width)
        self.rate = float(params.rate)
        self.sigma = float(sigma)
        self.weight_bound = float(weight_bound)
        if self.rate < 0.0 or self.sigma < 0.0 or not self.weight_bound > 0.0:
            raise ValueError("rate and sigma must be >= 0 and weight_bound > 0")
        self._w = [0.0] * self.rbf.m
        self._phi: list[float] = [0.0] * self.rbf.m
        self._phi_key: tuple[float, ...] | None = None     # the input _phi belongs to

    @property
    def m(self) -> int:
        return self.rbf.m

    @property
    def d(self) -> int:
        return self.rbf.d

    @property
    def weights(self) -> FloatArray:
        """Ŵ (m,), a copy."""
        return np.array(self._w, dtype=np.float64)

    def set_weights(self, weights: ArrayLike) -> None:
        """Overwrite Ŵ with ``weights`` (m,) (projected onto the bound)."""
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape[0] != self.m or not np.all(np.isfinite(w)):
            raise ValueError(f"weights must be {self.m} finite numbers")
        self._w[:] = w.tolist()
        self._project()

    def reset(self) -> None:
        """Zero the weights."""
        for j in range(self.m):
            self._w[j] = 0.0

    def output(self, x: list[float]) -> float:
        """Ŵᵀ Φ(x) (eqs. 30, 34, 35) for one input of d floats.

        With all-zero weights (a network with rate 0 stays there) the output is 0.0 without
        evaluating Φ: exactly the weighted sum for a finite input; for a non-finite one,
        where Φ would be NaN, it is 0.0 rather than NaN.
        """
        if not any(self._w):
            return 0.0
        return float(sum(map(mul, self._w, self._basis(x))))

    def _basis(self, x: Sequence[float]) -> list[float]:
        """Φ(x) (m floats), recomputed only when ``x`` differs from the last input."""
        key = tuple(x)
        if key != self._phi_key:
            self._phi = self.rbf.basis_list(key)
            self._phi_key = key
        return self._phi

    def adapt(self, gain: float, x: list[float], dt: float) -> None:
        """One explicit-Euler step of ``Ŵ̇ = η gain Φ(x) - σ Ŵ``, then projection.

        Parameters
        ----------
        gain : float
            The scalar multiplying Φ in the law: ``s`` (eqs. 41, 43) or ``s (u + τ_c)``
            (eq. 42).
        x : list of d floats
            Network input.
        dt : float
            Step (s), >= 0.
        """
        decay = max(0.0, 1.0 - self.sigma * dt)  # the leakage never overshoots zero
        k = dt * self.rate * gain
        if k == 0.0:  # e.g. a network with rate 0: only the leakage acts (no basis needed)
            if decay != 1.0 and any(self._w):
                self._w[:] = [decay * wj for wj in self._w]
            return
        phi = self._basis(x)
        # An absurd step is clipped where projection would make the difference < 1e-12
        # relative: keeps every intermediate finite (no inf * 0 = NaN in the projection).
        k_max = 1e12 * self.weight_bound
        if not -k_max <= k <= k_max:
            k = math.copysign(k_max, k) if not math.isnan(k) else 0.0
        # W <- W + dt (eta gain Phi - sigma W)
        self._w[:] = [decay * wj + k * pj for wj, pj in zip(self._w, phi, strict=True)]
        self._project()

    def _project(self) -> None:
        w = self._w
        sq = sum(map(mul, w, w))
        if sq > self.weight_bound * self.weight_bound:
            r = self.weight_bound / math.sqrt(sq)
            w[:] = [wj * r for wj in w]


class RbfOutputs(NamedTuple):
    """The compensators' outputs for one sample (a named tuple: ``f, g, h, w = outputs``).

    Attributes
    ----------
    f_hat : float
        f̂_i(q_i, q̇_i), eq. 34 (rad/s²).
    g_hat : float
        ĝ_i(q_i), eq. 35 (1/(kg·m²)), clipped to its band.
    h_hat : float
        ĥ_i(|x_ie|), eq. 30 (rad/s²).
    omega_hat : float
        ω̂_i, eq. 44 (rad/s²).
    """

    f_hat: float
    g_hat: float
    h_hat: float
    omega_hat: float


@dataclass(frozen=True)
class RbfState:
    """Snapshot of a compensator's adaptive state, for telemetry (copies, safe to keep).

    Attributes
    ----------
    W_f, W_g, W_h : (m,) ndarray
        Weight vectors.
    omega_hat : float
        Robust term ω̂.
    steps : int
        Adaptation steps taken since :meth:`RbfCompensator.reset`.
    rejected : int
        Adaptation steps skipped because an input was not finite.
    g_clipped : bool
        ĝ was clipped to its band at the last :meth:`RbfCompensator.outputs` call.
    """

    W_f: FloatArray
    W_g: FloatArray
    W_h: FloatArray
    omega_hat: float
    steps: int
    rejected: int
    g_clipped: bool


class RbfCompensator:
    """The three RBF compensators and the robust term of one module (section 4.1).

    Parameters
    ----------
    params : RbfParams
        ``config.controller.rbf``.
    g_nominal : float
        Nominal input gain g_i = 1/M_i0 (> 0), the centre of ĝ's band.

    Notes
    -----
    Input dimensions: f takes (q, q̇) (d = 2), g takes q (d = 1), h takes the vector |x_e|
    whose length is the h network's center dimension (``params.h.centers``).
    """

    def __init__(self, params: RbfParams, g_nominal: float) -> None:
        if not (math.isfinite(g_nominal) and g_nominal > 0.0):
            raise ValueError(f"g_nominal must be > 0, got {g_nominal}")
        if params.g_min_fraction > 1.0 or params.g_max_fraction < 1.0:
            raise ValueError("need g_min_fraction <= 1 <= g_max_fraction")
        self.params = params
        self.g_nominal = float(g_nominal)
        self.g_min = params.g_min_fraction * self.g_nominal
        self.g_max = params.g_max_fraction * self.g_nominal
        self.f = AdaptiveRbfNetwork(params.f, params.sigma, params.weight_bound)
        self.g = AdaptiveRbfNetwork(params.g, params.sigma, params.weight_bound)
        self.h = AdaptiveRbfNetwork(params.h, params.sigma, params.weight_bound)
        if self.f.d != 2 or self.g.d != 1:
            raise ValueError(f"the f network needs 2-d centers and g 1-d centers, got "
                             f"{self.f.d} and {self.g.d}")
        self.omega_rate = float(params.omega_rate)
        self.sigma = float(params.sigma)
        self.omega_bound = float(params.omega_bound)
        self.omega_hat = 0.0
        self.steps = 0
        self.rejected = 0
        self.g_clipped = False
        self._xf = [0.0, 0.0]
        self._xg = [0.0]
        self._xh = [0.0] * self.h.d
        self._load_key: tuple[float, ...] = ()      # inputs of the last _load, its result
        self._load_ok = False

    @property
    def h_dim(self) -> int:
        """Length of the |x_e| input of ĥ."""
        return self.h.d

    def reset(self) -> None:
        """Zero every weight and ω̂, and the counters."""
        self.f.reset()
        self.g.reset()
        self.h.reset()
        self.omega_hat = 0.0
        self.steps = 0
        self.rejected = 0
        self.g_clipped = False

    def _load(self, q: float, qdot: float, x_e_abs: ArrayLike) -> bool:
        """Fill the network inputs; False when any input is not finite.

        :meth:`adapt` right after :meth:`outputs` loads the same inputs: the last call's
        result is kept and reused when the values are equal.
        """
        if isinstance(x_e_abs, np.ndarray) and x_e_abs.ndim == 1:
            vals = x_e_abs.tolist()
        elif isinstance(x_e_abs, (list, tuple)):
            vals = x_e_abs
        else:
            vals = np.asarray(x_e_abs, dtype=np.float64).reshape(-1).tolist()
        key = (q, qdot, *vals)
        if key == self._load_key:
            return self._load_ok
        if len(vals) != len(self._xh):
            raise ValueError(f"|x_e| must have {len(self._xh)} entries, got {len(vals)}")
        isfinite = math.isfinite
        self._xf = [q, qdot]
        self._xg = [q]
        xh = [abs(float(v)) for v in vals]
        self._xh = xh
        ok = isfinite(q) and isfinite(qdot) and all(map(isfinite, xh))
        self._load_key = key
        self._load_ok = ok
        return ok

    def _clip_g(self, g: float) -> float:
        if g < self.g_min:
            self.g_clipped = True
            return self.g_min
        if g > self.g_max:
            self.g_clipped = True
            return self.g_max
        self.g_clipped = False
        return g

    def outputs(self, q: float, qdot: float, x_e_abs: ArrayLike) -> RbfOutputs:
        """f̂ (eq. 34), ĝ (eq. 35, clipped), ĥ (eq. 30) and ω̂ (eq. 44) at this sample.

        Parameters
        ----------
        q : float
            Module angle (rad).
        qdot : float
            Module velocity (rad/s).
        x_e_abs : (h_dim,) array_like
            The closed-loop state entering ĥ (its absolute value is taken here).

        Returns
        -------
        RbfOutputs
            With a non-finite input: f̂ = ĥ = 0, ĝ = g_nominal, and the current ω̂.
        """
        if not self._load(q, qdot, x_e_abs):
            self.g_clipped = False
            return RbfOutputs(0.0, self.g_nominal, 0.0, self.omega_hat)
        f_hat = self.f.output(self._xf)
        g_hat = self._clip_g(self.g_nominal + self.g.output(self._xg))
        h_hat = self.h.output(self._xh)
        return RbfOutputs(f_hat, g_hat, h_hat, self.omega_hat)

    def adapt(self, s: float, q: float, qdot: float, x_e_abs: ArrayLike,
              u_plus_tauc: float, dt: float) -> None:
        """One explicit-Euler step of the adaptive laws (eqs. 41-44, corrected).

        Parameters
        ----------
        s : float
            Adaptation signal ``B_eᵀ P₁ x_e`` (scalar; see the module docstring).
        q, qdot : float
            Module angle (rad) and velocity (rad/s).
        x_e_abs : (h_dim,) array_like
            Input of ĥ (absolute value taken here).
        u_plus_tauc : float
            ``u + τ_c`` (N·m, link side), the factor of eq. 42.
        dt : float
            Step (s), >= 0.
        """
        if not (dt >= 0.0 and math.isfinite(dt)):
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        ok = self._load(q, qdot, x_e_abs)
        gain_g = s * u_plus_tauc
        if not ok or not (math.isfinite(s) and math.isfinite(gain_g)):
            self.rejected += 1
            return
        self.f.adapt(s, self._xf, dt)                   # eq. 41
        self.g.adapt(gain_g, self._xg, dt)              # eq. 42
        self.h.adapt(s, self._xh, dt)                   # eq. 43
        # eq. 44: omega_hat' = lambda s - sigma omega_hat (leakage never overshoots zero)
        w = max(0.0, 1.0 - self.sigma * dt) * self.omega_hat + dt * self.omega_rate * s
        self.omega_hat = min(self.omega_bound, max(-self.omega_bound, w))
        self.steps += 1

    @property
    def state(self) -> RbfState:
        """A copy of the adaptive state, for telemetry."""
        return RbfState(W_f=self.f.weights, W_g=self.g.weights, W_h=self.h.weights,
                        omega_hat=self.omega_hat, steps=self.steps, rejected=self.rejected,
                        g_clipped=self.g_clipped)

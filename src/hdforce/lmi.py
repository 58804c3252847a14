"""Augmented plants and the LMI synthesis of the dynamic output-feedback controller (§4.2).

Two augmented plants (``controller.synthesis.plant``):

``position_integral`` (the project's, default)
    One module in error coordinates after the RBF cancellation of eq. 45: with
    ``e = q - q_d`` the error obeys ``ë = v + w``, where ``v`` is the controller's acceleration
    command and ``w`` the disturbance acceleration (RBF approximation error and torque-error
    effect, the paper's ΔT of eq. 47). State ``x = [∫e, e, ė]``; the integral is of the
    POSITION error only (eq. 26 integrates the full output error, which makes the plant
    unstabilizable, docs/design.md §6).
``paper_literal`` (eq. 26 as printed)
    ``x̄ = [e_1; q; q̇]`` with ``e_1 = ∫(y_d - y)`` (2 states), ``Ā = [[0, -C_i], [0, A_i]]``,
    ``B̄ = [0; B_i]``, ``R = [I; 0]``, ``C̄ = diag(I, C_i)``. Its mode ``e_1[2] + q`` is fixed at
    s = 0 (controllability rank 3 of 4): :func:`synthesize` raises a SynthesisError naming it.

Generalized plant (python-control's naming, matrices ``A B C D``)::

    ẋ = A x + B1 w_all + B2 u           w_all: exogenous inputs (disturbance and noise)
    z = C1 x + D11 w_all + D12 u        z: performance output
    y = C2 x + D21 w_all + D22 u        y: measurement (D22 = 0)

Synthesis (eqs. 53-60, Scherer-Gahinet-Chilali change of variables): variables ``X, Y``
(symmetric), ``Â, B̂, Ĉ, D̂`` (the paper's tildes); the bounded-real LMI (eqs. 70-73 reduce to
it) and the Chilali-Gahinet disc LMI for the pole region D(q, r), with a common closed-loop
Lyapunov matrix. First γ is minimized; then, at ``gamma_margin · γ_min``, the problem is
re-solved maximizing t in ``[[X, t I], [t I, Y]] ⪰ 0`` (``λ(XY) ≥ t²``, so ``I - XY`` is
far from singular) with the sizes of X and Y kept to those of the first solve, which keeps the
reconstruction of eqs. 57-60 well conditioned. The controller is reconstructed with
``M = I``, ``Nᵀ = I - XY``.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import cvxpy.version
import numpy as np
from cvxpy.atoms.affine.bmat import bmat as _cp_bmat
from cvxpy.atoms.affine.trace import trace as _cp_trace
from numpy.typing import NDArray

from hdforce.config import SynthesisParams
from hdforce.errors import SynthesisError
from hdforce.gains import Gains, synthesis_fingerprint
from hdforce.hinf import hinf_norm

Array = NDArray[np.float64]

#: Strictness margin of the LMIs (⪯ -EPS·I stands for ≺ 0), dimensionless.
EPS = 1e-7
#: Size budget of the re-solve: trace X / trace X₀ + trace Y / trace Y₀ ≤ this.
CONDITIONING_BUDGET = 2.0
SOLVER = "CLARABEL"
#: Solver settings tried in turn when the solver stops on a numerical error (measured: with
#: CLARABEL's default static regularization 1e-8, weight_control >= 1 with the default disc
#: stalls near γ_min; 1e-7 solves every case tried, at the cost of a less tight γ_min).
SOLVER_RETRIES: tuple[dict[str, float], ...] = (
    {}, {"static_regularization_constant": 1e-7}, {"static_regularization_constant": 1e-6})


class LmiInfeasibleError(SynthesisError):
    """The solver proved the LMIs infeasible (status ``infeasible``)."""


@dataclass(frozen=True)
class GeneralizedPlant:
    """Generalized plant P with inputs [w_all; u] and outputs [z; y] (python-control style).

    Attributes
    ----------
    name : str
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, n_w + n_u)
        ``[B1, B2]``.
    C : ndarray, shape (n_z + n_y, n)
        ``[C1; C2]``.
    D : ndarray, shape (n_z + n_y, n_w + n_u)
        ``[[D11, D12], [D21, D22]]``.
    n_w, n_u, n_z, n_y : int
        Exogenous inputs, control inputs, performance outputs, measurements.
    state_names : tuple of str
        Name of each state (for messages).
    disturbance_input : int
        Column of B1 that is the disturbance acceleration w (the adaptation channel B_e).
    """

    name: str
    A: Array
    B: Array
    C: Array
    D: Array
    n_w: int
    n_u: int
    n_z: int
    n_y: int
    state_names: tuple[str, ...]
    disturbance_input: int = 0

    def __post_init__(self) -> None:
        n = self.A.shape[0]
        m = self.n_w + self.n_u
        p = self.n_z + self.n_y
        for key, mat, shape in (("A", self.A, (n, n)), ("B", self.B, (n, m)),
                                ("C", self.C, (p, n)), ("D", self.D, (p, m))):
            if mat.shape != shape:
                raise ValueError(f"generalized plant {self.name}: {key} has shape {mat.shape}, "
                                 f"expected {shape}")
        if len(self.state_names) != n:
            raise ValueError(f"generalized plant {self.name}: {len(self.state_names)} state "
                             f"names for {n} states")
        if np.any(self.D22 != 0):
            raise ValueError(f"generalized plant {self.name}: D22 must be zero")

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def B1(self) -> Array:
        return self.B[:, : self.n_w]

    @property
    def B2(self) -> Array:
        return self.B[:, self.n_w:]

    @property
    def C1(self) -> Array:
        return self.C[: self.n_z]

    @property
    def C2(self) -> Array:
        return self.C[self.n_z:]

    @property
    def D11(self) -> Array:
        return self.D[: self.n_z, : self.n_w]

    @property
    def D12(self) -> Array:
        return self.D[: self.n_z, self.n_w:]

    @property
    def D21(self) -> Array:
        return self.D[self.n_z:, : self.n_w]

    @property
    def D22(self) -> Array:
        return self.D[self.n_z:, self.n_w:]


def position_integral_plant(params: SynthesisParams) -> GeneralizedPlant:
    """The project's augmented plant of one module (error coordinates, 3 states).

    ``x = [∫e, e, ė]`` (rad·s, rad, rad/s), ``ẋ = A x + B_w w + B_u v`` with
    ``A = [[0,1,0],[0,0,1],[0,0,0]]``, ``B_w = B_u = [0, 0, 1]ᵀ``; exogenous inputs
    ``[w; n]`` (w: disturbance acceleration, rad/s²; n: 3 measurement noises),
    ``y = x + noise_weight · n``;
    ``z = [weight_integral ∫e, weight_position e, weight_velocity ė, weight_control v]``
    (the ė row is dropped when its weight is zero).
    """
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    b = np.array([[0.0], [0.0], [1.0]])
    n = 3
    B1 = np.hstack([b, np.zeros((n, n))])            # [w, n]
    B2 = b
    weights = [params.weight_integral, params.weight_position, params.weight_velocity]
    rows = [i for i, wgt in enumerate(weights) if not (i == 2 and wgt == 0.0)]
    C1 = np.zeros((len(rows) + 1, n))
    for r, i in enumerate(rows):
        C1[r, i] = weights[i]
    D11 = np.zeros((C1.shape[0], 1 + n))
    D12 = np.zeros((C1.shape[0], 1))
    D12[-1, 0] = params.weight_control
    C2 = np.eye(n)
    D21 = np.hstack([np.zeros((n, 1)), params.noise_weight * np.eye(n)])
    D22 = np.zeros((n, 1))
    return GeneralizedPlant(
        name="position_integral", A=A, B=np.hstack([B1, B2]), C=np.vstack([C1, C2]),
        D=np.block([[D11, D12], [D21, D22]]), n_w=1 + n, n_u=1, n_z=C1.shape[0], n_y=n,
        state_names=("∫e", "e", "ė"), disturbance_input=0)


def paper_literal_plant(params: SynthesisParams) -> GeneralizedPlant:
    """Eq. 26 as printed: ``x̄ = [e_1; q; q̇]``, ``e_1 = ∫(y_d - C_i x_i)`` (2 states).

    ``Ā = [[0, -C_i], [0, A_i]]``, ``B̄ = [0; B_i]``, ``R = [I; 0]``, ``C̄ = diag(I, C_i)`` with
    ``A_i = [[0, 1], [0, 0]]``, ``B_i = [0; 1]``, ``C_i = I`` (eq. 25). Exogenous inputs
    ``d = [e_τ; y_d]`` (eq. 47, entering through ``B_ie = [B̄, R]``) and 4 measurement
    noises; performance output ``ė_t = y_d - C_i x_i`` (eq. 61/68, ``E = [0, I]``) plus
    ``weight_control · u`` (needed for a regular problem); measurement ``ȳ = C̄ x̄ + noise``.
    """
    A_i = np.array([[0.0, 1.0], [0.0, 0.0]])   # eq. 25
    B_i = np.array([[0.0], [1.0]])
    C_i = np.eye(2)
    A_bar = np.block([[np.zeros((2, 2)), -C_i], [np.zeros((2, 2)), A_i]])   # eq. 26
    B_bar = np.vstack([np.zeros((2, 1)), B_i])
    R = np.vstack([np.eye(2), np.zeros((2, 2))])
    C_bar = np.block([[np.eye(2), np.zeros((2, 2))], [np.zeros((2, 2)), C_i]])
    n = 4
    B1 = np.hstack([B_bar, R, np.zeros((n, n))])    # [e_τ, y_d (2), noise (4)]
    E = np.hstack([np.zeros((2, 1)), np.eye(2)])    # d ↦ y_d (eq. 68)
    C1 = np.vstack([np.hstack([np.zeros((2, 2)), -C_i]), np.zeros((1, n))])
    D11 = np.vstack([np.hstack([E, np.zeros((2, n))]), np.zeros((1, 3 + n))])
    D12 = np.array([[0.0], [0.0], [params.weight_control]])
    D21 = np.hstack([np.zeros((n, 3)), params.noise_weight * np.eye(n)])
    D22 = np.zeros((n, 1))
    return GeneralizedPlant(
        name="paper_literal", A=A_bar, B=np.hstack([B1, B_bar]), C=np.vstack([C1, C_bar]),
        D=np.block([[D11, D12], [D21, D22]]), n_w=3 + n, n_u=1, n_z=3, n_y=n,
        state_names=("e1_q", "e1_qdot", "q", "qdot"), disturbance_input=0)


def augmented_plant(params: SynthesisParams) -> GeneralizedPlant:
    """The generalized plant named by ``params.plant``."""
    if params.plant == "position_integral":
        return position_integral_plant(params)
    if params.plant == "paper_literal":
        return paper_literal_plant(params)
    raise SynthesisError(f"controller.synthesis.plant: unknown plant {params.plant!r}")


# --------------------------------------------------------------------------------------------
# Structural checks (before the solver)


def controllability_rank(A: Array, B: Array, tol: float = 1e-9) -> int:
    """Rank of ``[B, AB, ..., A^{n-1}B]`` (relative tolerance ``tol``)."""
    n = A.shape[0]
    blocks = [B]
    for _ in range(n - 1):
        blocks.append(A @ blocks[-1])
    K = np.hstack(blocks)
    s = np.linalg.svd(K, compute_uv=False)
    return int(np.sum(s > tol * max(1.0, float(s[0]) if s.size else 1.0)))


@dataclass(frozen=True)
class UnstabilizableMode:
    """A mode λ with Re λ ≥ 0 that the control input cannot move (PBH test).

    Attributes
    ----------
    eigenvalue : complex
    left_vector : ndarray
        wᵀ with ``wᵀ (A - λ I) = 0`` and ``wᵀ B2 = 0``, normalized (largest entry 1).
    description : str
        The fixed combination of states, e.g. ``e1_qdot + q``.
    """

    eigenvalue: complex
    left_vector: NDArray[np.complex128]
    description: str


def _combination(w: NDArray[np.complex128], names: tuple[str, ...]) -> str:
    terms: list[str] = []
    for c, name in zip(w, names, strict=True):
        if abs(c) < 1e-9:
            continue
        c = complex(c)
        coef = c.real if abs(c.imag) < 1e-12 else c
        if isinstance(coef, float):
            if abs(coef - 1.0) < 1e-9:
                terms.append(f"+ {name}")
            elif abs(coef + 1.0) < 1e-9:
                terms.append(f"- {name}")
            else:
                terms.append(f"{'+' if coef > 0 else '-'} {abs(coef):.3g}·{name}")
        else:
            terms.append(f"+ ({coef:.3g})·{name}")
    text = " ".join(terms)
    return text[2:] if text.startswith("+ ") else text


def unstabilizable_modes(A: Array, B2: Array, state_names: tuple[str, ...],
                         tol: float = 1e-9) -> list[UnstabilizableMode]:
    """PBH test: modes with Re λ ≥ 0 where ``rank [A - λI, B2] < n``."""
    n = A.shape[0]
    out: list[UnstabilizableMode] = []
    lam_all = np.linalg.eigvals(A)
    seen: list[complex] = []
    for lam in lam_all:
        if lam.real < -tol or any(abs(lam - s) < 1e-6 for s in seen):
            continue
        seen.append(complex(lam))
        lam_c = complex(round(lam.real, 12), round(lam.imag, 12))
        Mat = np.hstack([A - lam_c * np.eye(n), B2]).astype(complex)
        # Left null space of [A - λI, B2].
        U, s, _ = np.linalg.svd(Mat)
        smax = float(s[0]) if s.size else 1.0
        rank = int(np.sum(s > tol * max(1.0, smax)))
        for k in range(rank, n):
            w = U[:, k].conj()
            w = w / w[int(np.argmax(np.abs(w)))]
            out.append(UnstabilizableMode(lam_c, w, _combination(w, state_names)))
    return out


# --------------------------------------------------------------------------------------------
# LMI synthesis


@dataclass(frozen=True)
class LmiSolution:
    """Raw solution of the synthesis LMIs (the paper's X, Y and tildes, eqs. 53-56)."""

    gamma: float
    X: Array
    Y: Array
    A_hat: Array
    B_hat: Array
    C_hat: Array
    D_hat: Array
    status: str
    solve_time_s: float


def bmat(blocks: list[list[Any]]) -> cp.Expression:
    """cvxpy's block matrix (typed wrapper)."""
    out: cp.Expression = _cp_bmat(blocks)  # type: ignore[no-untyped-call]
    return out


def trace(M: cp.Expression) -> cp.Expression:
    """cvxpy's trace (typed wrapper)."""
    out: cp.Expression = _cp_trace(M)  # type: ignore[no-untyped-call]
    return out


def _sym(M: Array) -> Array:
    return 0.5 * (M + M.T)


def solve_lmi(plant: GeneralizedPlant, *, disc: tuple[float, float] | None,
              gamma_fixed: float | None = None, conditioning: LmiSolution | None = None,
              solver: str = SOLVER, settings: dict[str, float] | None = None
              ) -> LmiSolution:
    """Solve the H∞ (+ disc region) output-feedback LMIs in the change of variables.

    Parameters
    ----------
    plant : GeneralizedPlant
    disc : (q, r) or None
        Pole region: the disc centred at ``-q`` with radius ``r`` (1/s); None for none.
    gamma_fixed : float, optional
        Solve at this γ instead of minimizing γ.
    conditioning : LmiSolution, optional
        With ``gamma_fixed``: the first (γ-minimizing) solution ``X₀, Y₀``; then maximize t
        subject to ``[[X, tI], [tI, Y]] ⪰ 0`` (so ``λ(XY) ≥ t²``, keeping ``I - XY`` away
        from singular) and the size budget
        ``trace X / trace X₀ + trace Y / trace Y₀ ≤ 2`` (so X, Y do not grow instead).
    solver : str
        cvxpy solver name.
    settings : dict, optional
        Solver options passed through cvxpy (e.g. ``static_regularization_constant``).

    Returns
    -------
    LmiSolution

    Raises
    ------
    SynthesisError
        Infeasible, or the solver failed (one line).
    """
    A, B1, B2 = plant.A, plant.B1, plant.B2
    C1, C2 = plant.C1, plant.C2
    D11, D12, D21 = plant.D11, plant.D12, plant.D21
    n, nw, nu, nz, ny = plant.n, plant.n_w, plant.n_u, plant.n_z, plant.n_y
    X = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((n, n), symmetric=True)
    Ah = cp.Variable((n, n))      # Ã_ic (eq. 55)
    Bh = cp.Variable((n, ny))     # B̃_ic (eq. 56)
    Ch = cp.Variable((nu, n))     # C̃_ic (eq. 54)
    Dh = cp.Variable((nu, ny))    # D̃_ic (eq. 55)
    gamma = cp.Variable() if gamma_fixed is None else cp.Constant(gamma_fixed)
    I_n = np.eye(n)
    # Eqs. 53-56: F1ᵀ P1 A_e F1 = F2ᵀ A_e F1 in the new variables.
    AX = A @ X + B2 @ Ch                      # A11 half (eq. 54)
    A12 = A + B2 @ Dh @ C2                    # eq. 55 without Ãᵀ
    YA = Y @ A + Bh @ C2                      # A22 half (eq. 56)
    calA = bmat([[AX, A12], [Ah, YA]])     # F2ᵀ A_e F1
    calB = bmat([[B1 + B2 @ Dh @ D21], [Y @ B1 + Bh @ D21]])   # F2ᵀ B_e
    calC = bmat([[C1 @ X + D12 @ Ch, C1 + D12 @ Dh @ C2]])     # C_e F1
    calD = D11 + D12 @ Dh @ D21
    Z = bmat([[X, I_n], [I_n, Y]])         # F1ᵀ P1 F1
    # Bounded-real LMI (eqs. 70-73 in their correct, standard form).
    hinf = bmat([
        [calA + calA.T, calB, calC.T],
        [calB.T, -gamma * np.eye(nw), calD.T],
        [calC, calD, -gamma * np.eye(nz)],
    ])
    m_h = 2 * n + nw + nz
    cons = [_sym_expr(hinf) << -EPS * np.eye(m_h), _sym_expr(Z) >> EPS * np.eye(2 * n)]
    if disc is not None:
        q, r = disc
        # Chilali-Gahinet disc D(q, r) (Lemma 3): [[-rZ, qZ + 𝒜], [qZ + 𝒜ᵀ, -rZ]] ≺ 0.
        dl = bmat([[-r * Z, q * Z + calA], [q * Z + calA.T, -r * Z]])
        cons.append(_sym_expr(dl) << -EPS * np.eye(4 * n))
    if gamma_fixed is None:
        objective = cp.Minimize(gamma)
    elif conditioning is not None:
        t = cp.Variable()
        cons.append(_sym_expr(bmat([[X, t * I_n], [t * I_n, Y]])) >> 0)
        cons.append(trace(X) / float(np.trace(conditioning.X))
                    + trace(Y) / float(np.trace(conditioning.Y)) <= CONDITIONING_BUDGET)
        objective = cp.Maximize(t)
    else:
        objective = cp.Minimize(0)
    prob = cp.Problem(objective, cons)
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            # "Solution may be inaccurate": the status is kept, and synthesize() verifies
            # the reconstructed closed loop independently (poles, H∞ norm).
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=solver, **(settings or {}))  # type: ignore[no-untyped-call]
    except cp.error.SolverError:
        raise SynthesisError(f"LMI synthesis ({plant.name}): solver {solver} stopped on a "
                             f"numerical error (the LMIs are likely infeasible or badly "
                             f"scaled)") from None
    elapsed = time.perf_counter() - t0
    status = str(prob.status)
    if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or X.value is None:
        kind = LmiInfeasibleError if status == cp.INFEASIBLE else SynthesisError
        where = f" at gamma = {gamma_fixed:.4g}" if gamma_fixed is not None else ""
        raise kind(f"LMI synthesis ({plant.name}){where}: solver {solver} status "
                             f"{status}: no controller meets the H∞ bound and the pole region")
    if any(v.value is None for v in (Y, Ah, Bh, Ch, Dh)):
        raise SynthesisError(f"LMI synthesis ({plant.name}): solver {solver} returned no "
                             f"values (status {status})")
    g = float(np.asarray(gamma.value)) if gamma_fixed is None else float(gamma_fixed)
    return LmiSolution(
        gamma=g, X=_sym(np.asarray(X.value)), Y=_sym(np.asarray(Y.value)),
        A_hat=np.asarray(Ah.value), B_hat=np.asarray(Bh.value), C_hat=np.asarray(Ch.value),
        D_hat=np.asarray(Dh.value), status=status, solve_time_s=elapsed)


def _sym_expr(M: cp.Expression) -> cp.Expression:
    """Symmetric part of a cvxpy matrix expression (cvxpy needs symmetry for ⪰)."""
    out: cp.Expression = 0.5 * (M + M.T)
    return out


@dataclass(frozen=True)
class Controller:
    """Reconstructed controller (eqs. 57-60) and its closed loop with the plant."""

    A_c: Array
    B_c: Array
    C_c: Array
    D_c: Array
    P: Array
    A_cl: Array
    B_cl: Array
    C_cl: Array
    D_cl: Array
    cond_MN: float


def reconstruct(plant: GeneralizedPlant, sol: LmiSolution) -> Controller:
    """Controller matrices from the LMI variables (eqs. 57-60, written correctly).

    With ``M = I`` and ``Nᵀ = I - XY`` (so ``M Nᵀ = I - XY``):

    - ``D_c = D̂``                                              (eq. 57)
    - ``C_c = (Ĉ - D_c C2 X) M^{-T}``                          (eq. 58)
    - ``B_c = N^{-1} (B̂ - Y B2 D_c)``                          (eq. 59)
    - ``A_c = N^{-1} (Â - Y (A + B2 D_c C2) X - Y B2 C_c Mᵀ - N B_c C2 X) M^{-T}``
      (eq. 60 prints ``A_i - B_i D_ic C_i`` and ``A_ic`` for ``Â``; both are wrong)

    and the closed-loop Lyapunov matrix ``P₁ = F2 F1^{-1}`` (``F1ᵀ P₁ = F2ᵀ``, eq. 73).
    """
    A, B1, B2, C1, C2 = plant.A, plant.B1, plant.B2, plant.C1, plant.C2
    D11, D12, D21 = plant.D11, plant.D12, plant.D21
    X, Y = sol.X, sol.Y
    n = plant.n
    M = np.eye(n)
    N = (np.eye(n) - X @ Y).T                  # M Nᵀ = I - XY
    Minv_T = np.linalg.inv(M).T
    Ninv = np.linalg.inv(N)
    D_c = sol.D_hat                                                          # eq. 57
    C_c = (sol.C_hat - D_c @ C2 @ X) @ Minv_T                                # eq. 58
    B_c = Ninv @ (sol.B_hat - Y @ B2 @ D_c)                                  # eq. 59
    A_c = Ninv @ (sol.A_hat - Y @ (A + B2 @ D_c @ C2) @ X - Y @ B2 @ C_c @ M.T
                  - N @ B_c @ C2 @ X) @ Minv_T                               # eq. 60
    # Closed loop (eq. 47): x_e = [x; x_c].
    A_cl = np.block([[A + B2 @ D_c @ C2, B2 @ C_c], [B_c @ C2, A_c]])
    B_cl = np.vstack([B1 + B2 @ D_c @ D21, B_c @ D21])
    C_cl = np.hstack([C1 + D12 @ D_c @ C2, D12 @ C_c])
    D_cl = D11 + D12 @ D_c @ D21
    F1 = np.block([[X, np.eye(n)], [M.T, np.zeros((n, n))]])
    F2 = np.block([[np.eye(n), Y], [np.zeros((n, n)), N.T]])
    P = _sym(F2 @ np.linalg.inv(F1))
    return Controller(A_c=A_c, B_c=B_c, C_c=C_c, D_c=D_c, P=P, A_cl=A_cl, B_cl=B_cl,
                      C_cl=C_cl, D_cl=D_cl, cond_MN=float(np.linalg.cond(N)))


def _cvxpy_version() -> str:
    return str(cvxpy.version.version)


def synthesize(params: SynthesisParams, *, solver: str = SOLVER) -> Gains:
    """Synthesize the module controller for ``params`` (docs/design.md §6, section 4.2).

    Steps: build the augmented plant; PBH test (an unstabilizable mode raises a SynthesisError
    that names it); minimize γ subject to the H∞ and disc LMIs; re-solve at
    ``gamma_margin · γ_min`` with the conditioning objective; reconstruct the controller
    (eqs. 57-60); check the closed loop (poles in the disc, independent H∞ norm ≤ γ).

    Raises
    ------
    SynthesisError
        Unstabilizable plant, infeasible LMI, solver failure, or a reconstructed closed loop
        that violates the certificate (one line each). Numerical failures are retried with
        the settings of :data:`SOLVER_RETRIES`; ``Gains.solver`` records the ones used.
    """
    plant = augmented_plant(params)
    modes = unstabilizable_modes(plant.A, plant.B2, plant.state_names)
    if modes:
        rank = controllability_rank(plant.A, plant.B2)
        mode = modes[0]
        lam = mode.eigenvalue
        lam_txt = f"{lam.real:g}" if lam.imag == 0 else f"{lam.real:g}{lam.imag:+g}j"
        raise SynthesisError(
            f"controller.synthesis.plant={plant.name}: (A, B2) is not stabilizable "
            f"(controllability rank {rank} of {plant.n}): the mode at s = {lam_txt} that keeps "
            f"{mode.description} constant cannot be moved by the control input (eq. 26 "
            f"integrates the full output error; use plant position_integral)")
    last: SynthesisError | None = None
    spent = 0.0
    for settings in SOLVER_RETRIES:
        try:
            gains = _synthesize_once(plant, params, solver, settings, spent)
            _check_controller_stable(gains)
            return gains
        except LmiInfeasibleError:
            raise
        except _RetryableError as exc:
            last = exc
            spent = exc.spent
    assert last is not None
    raise SynthesisError(str(last))


def _check_controller_stable(gains: Gains) -> None:
    """Refuse a controller whose own dynamics (A_c) are unstable.

    On a constraint surface the plant cannot move along the constraint normal, so along that
    direction the module's loop is open and the controller state evolves with A_c alone: an
    unstable A_c then drifts and the force loop ends up fighting it. Measured in config a with
    an A_c eigenvalue at +0.29 1/s: the force-loop integral of joint 2 doubled every ~2.5 s and
    the force error grew from 0.01 N to 0.025 N between t = 10 s and 20 s (docs/design.md §6
    notes the same kind of slow drift).
    """
    eig = np.linalg.eigvals(gains.A_c)
    worst = float(np.max(eig.real))
    if worst >= 0.0:
        raise SynthesisError(
            f"controller.synthesis: the synthesized controller is itself unstable (A_c "
            f"eigenvalue {worst:+.3g} 1/s); along a constraint normal its loop is open and it "
            f"would drift: change the weights (e.g. a smaller weight_control) or the disc")


class _RetryableError(SynthesisError):
    """A numerical failure that other solver settings may avoid."""

    def __init__(self, message: str, spent: float) -> None:
        super().__init__(message)
        self.spent = spent


def _settings_text(solver: str, settings: dict[str, float]) -> str:
    if not settings:
        return solver
    return solver + "(" + ", ".join(f"{k}={v:g}" for k, v in settings.items()) + ")"


def _synthesize_once(plant: GeneralizedPlant, params: SynthesisParams, solver: str,
                     settings: dict[str, float], spent: float) -> Gains:
    disc = (params.disc_center, params.disc_radius)
    try:
        first = solve_lmi(plant, disc=disc, solver=solver, settings=settings)
    except LmiInfeasibleError:
        raise
    except SynthesisError as exc:
        raise _RetryableError(str(exc), spent) from None
    spent += first.solve_time_s
    gamma = params.gamma_margin * first.gamma
    if params.gamma_margin > 1.0:
        try:
            second = solve_lmi(plant, disc=disc, gamma_fixed=gamma, conditioning=first,
                               solver=solver, settings=settings)
        except SynthesisError as exc:
            raise _RetryableError(str(exc), spent) from None
        spent += second.solve_time_s
    else:
        second = first
    ctrl = reconstruct(plant, second)
    poles = np.linalg.eigvals(ctrl.A_cl)
    q, r = disc
    dist = np.abs(poles + q)
    if not np.all(np.isfinite(poles)) or np.max(dist) >= r * (1.0 + 1e-6):
        raise _RetryableError(
            f"LMI synthesis ({plant.name}): reconstructed closed loop has a pole at distance "
            f"{np.max(dist):.4g} from -{q:g} (disc radius {r:g}); reconstruction ill "
            f"conditioned (cond(N) = {ctrl.cond_MN:.3g})", spent)
    norm = hinf_norm(ctrl.A_cl, ctrl.B_cl, ctrl.C_cl, ctrl.D_cl).norm
    if not math.isfinite(norm) or norm > gamma * (1.0 + 1e-4):
        raise _RetryableError(
            f"LMI synthesis ({plant.name}): closed-loop H∞ norm {norm:.6g} exceeds the "
            f"certified γ = {gamma:.6g}", spent)
    B_e = ctrl.B_cl[:, [plant.disturbance_input]]
    order = np.lexsort((poles.imag, poles.real))
    return Gains(
        A_c=ctrl.A_c, B_c=ctrl.B_c, C_c=ctrl.C_c, D_c=ctrl.D_c, P=ctrl.P, gamma=gamma,
        hinf_norm=float(norm), poles=np.asarray(poles[order], dtype=complex),
        solve_time_s=spent, plant=plant.name,
        fingerprint=synthesis_fingerprint(params), B_e=B_e, gamma_min=first.gamma,
        solver=_settings_text(solver, settings), cvxpy_version=_cvxpy_version())

"""LMI synthesis (hdforce.lmi): plants, certificate, pole region, slycot reference, eq. 26."""

from __future__ import annotations

import control
import cvxpy as cp
import numpy as np
import pytest

from hdforce.config import SynthesisParams
from hdforce.errors import SynthesisError
from hdforce.gains import Gains, synthesis_fingerprint
from hdforce.hinf import hinf_norm
from hdforce.lmi import (
    GeneralizedPlant,
    augmented_plant,
    controllability_rank,
    paper_literal_plant,
    position_integral_plant,
    reconstruct,
    solve_lmi,
    synthesize,
    unstabilizable_modes,
)

PARAMS = SynthesisParams()
#: The LMIs are solved with strictness margin 1e-7 and CLARABEL's default tolerances (~1e-8);
#: a certificate checked after the fact may be violated by that much, relative to its scale.
SOLVER_TOL = 1e-6


@pytest.fixture(scope="module")
def gains() -> Gains:
    return synthesize(PARAMS)


def _closed_loop(plant: GeneralizedPlant, g: Gains
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closed loop rebuilt here from the plant and the stored gains (not lmi.reconstruct)."""
    A, B1, B2, C1, C2 = plant.A, plant.B1, plant.B2, plant.C1, plant.C2
    D11, D12, D21 = plant.D11, plant.D12, plant.D21
    Acl = np.block([[A + B2 @ g.D_c @ C2, B2 @ g.C_c], [g.B_c @ C2, g.A_c]])
    Bcl = np.vstack([B1 + B2 @ g.D_c @ D21, g.B_c @ D21])
    Ccl = np.hstack([C1 + D12 @ g.D_c @ C2, D12 @ g.C_c])
    Dcl = D11 + D12 @ g.D_c @ D21
    return Acl, Bcl, Ccl, Dcl


def test_position_integral_plant_structure() -> None:
    p = position_integral_plant(PARAMS)
    assert (p.n, p.n_w, p.n_u, p.n_z, p.n_y) == (3, 4, 1, 3, 3)   # ė row dropped (weight 0)
    assert p.A.shape == (3, 3) and p.B.shape == (3, 5) and p.C.shape == (6, 3)
    assert p.D.shape == (6, 5)
    # ë = v + w: both enter the last state only.
    np.testing.assert_array_equal(p.B2[:, 0], [0, 0, 1])
    np.testing.assert_array_equal(p.B1[:, 0], [0, 0, 1])
    # Regularity that hinfsyn needs.
    assert np.linalg.matrix_rank(p.D12) == p.n_u
    assert np.linalg.matrix_rank(p.D21) == p.n_y
    p2 = position_integral_plant(SynthesisParams(weight_velocity=0.5))
    assert p2.n_z == 4 and p2.C1[2, 2] == 0.5
    assert not unstabilizable_modes(p.A, p.B2, p.state_names)
    assert controllability_rank(p.A, p.B2) == 3


def test_paper_literal_plant_is_eq_26() -> None:
    p = paper_literal_plant(PARAMS)
    A_i = np.array([[0.0, 1.0], [0.0, 0.0]])
    C_i = np.eye(2)
    np.testing.assert_array_equal(p.A[:2, :2], 0)
    np.testing.assert_array_equal(p.A[:2, 2:], -C_i)
    np.testing.assert_array_equal(p.A[2:, :2], 0)
    np.testing.assert_array_equal(p.A[2:, 2:], A_i)
    np.testing.assert_array_equal(p.B2[:, 0], [0, 0, 0, 1])              # B̄
    np.testing.assert_array_equal(p.B1[:, 1:3], np.vstack([np.eye(2), np.zeros((2, 2))]))  # R
    np.testing.assert_array_equal(p.C2, np.eye(4))                        # C̄ = diag(I, C_i)


def test_paper_literal_uncontrollable_mode_is_named() -> None:
    p = paper_literal_plant(PARAMS)
    assert controllability_rank(p.A, p.B2) == 3
    modes = unstabilizable_modes(p.A, p.B2, p.state_names)
    assert len(modes) == 1
    assert modes[0].eigenvalue == 0
    w = modes[0].left_vector
    np.testing.assert_allclose(w, [0, 1, 1, 0], atol=1e-12)   # e1_qdot + q
    np.testing.assert_allclose(w @ p.A, 0, atol=1e-12)
    np.testing.assert_allclose(w @ p.B2, 0, atol=1e-12)
    with pytest.raises(SynthesisError) as info:
        synthesize(SynthesisParams(plant="paper_literal"))
    msg = str(info.value)
    assert "\n" not in msg
    assert "rank 3 of 4" in msg and "s = 0" in msg and "e1_qdot + q" in msg


def test_paper_literal_lmi_itself_is_infeasible() -> None:
    p = paper_literal_plant(PARAMS)
    # 1. The solver, called without the PBH pre-check, finds no solution.
    with pytest.raises(SynthesisError, match="paper_literal"):
        solve_lmi(p, disc=(PARAMS.disc_center, PARAMS.disc_radius))
    # 2. Why, exactly: for wᵀ = [0, 1, 1, 0] (wᵀA = 0, wᵀB2 = 0) the (1,1) block
    #    AX + XAᵀ + B2Ĉ + (B2Ĉ)ᵀ of the H∞ LMI (eq. 54) has wᵀ(.)w = 0 for EVERY X, Ĉ,
    #    so it can never be negative definite.
    rng = np.random.default_rng(0)
    w = np.array([0.0, 1.0, 1.0, 0.0])
    for _ in range(5):
        S = rng.normal(size=(4, 4))
        X = S @ S.T + np.eye(4)
        Ch = rng.normal(size=(1, 4))
        A11 = p.A @ X + X @ p.A.T + p.B2 @ Ch + (p.B2 @ Ch).T
        assert abs(w @ A11 @ w) < 1e-12 * np.abs(A11).max()
    # 3. A relaxed disc LMI ⪯ s·I (bounded variables): the best s is > 0 for eq. 26 and < 0
    #    for the project's plant. The same code solves both.
    def best_s(plant: GeneralizedPlant) -> float:
        n, ny = plant.n, plant.n_y
        X = cp.Variable((n, n), symmetric=True)
        Y = cp.Variable((n, n), symmetric=True)
        Ah = cp.Variable((n, n))
        Bh = cp.Variable((n, ny))
        Ch = cp.Variable((1, n))
        Dh = cp.Variable((1, ny))
        Z = cp.bmat([[X, np.eye(n)], [np.eye(n), Y]])
        calA = cp.bmat([[plant.A @ X + plant.B2 @ Ch, plant.A + plant.B2 @ Dh @ plant.C2],
                        [Ah, Y @ plant.A + Bh @ plant.C2]])
        q, r = PARAMS.disc_center, PARAMS.disc_radius
        dl = cp.bmat([[-r * Z, q * Z + calA], [q * Z + calA.T, -r * Z]])
        s = cp.Variable()
        cons = [0.5 * (dl + dl.T) << s * np.eye(4 * n), 0.5 * (Z + Z.T) >> 0]
        cons += [cp.norm(v, "fro") <= 1e4 for v in (X, Y, Ah, Bh, Ch, Dh)]
        prob = cp.Problem(cp.Minimize(s), cons)
        prob.solve(solver="CLARABEL")
        assert prob.status == cp.OPTIMAL
        return float(s.value)

    s_lit = best_s(p)
    s_proj = best_s(position_integral_plant(PARAMS))
    # 1e-5 is three orders above the solver's tolerance (~1e-8).
    assert s_lit > 1e-5
    assert s_proj < -0.1


def test_gains_shapes_and_provenance(gains: Gains) -> None:
    assert gains.A_c.shape == (3, 3) and gains.B_c.shape == (3, 3)
    assert gains.C_c.shape == (1, 3) and gains.D_c.shape == (1, 3)
    assert gains.P.shape == (6, 6) and gains.B_e.shape == (6, 1)
    assert gains.plant == "position_integral"
    assert gains.fingerprint == synthesis_fingerprint(PARAMS)
    assert gains.gamma == pytest.approx(PARAMS.gamma_margin * gains.gamma_min, rel=1e-12)
    assert gains.solver == "CLARABEL" and gains.cvxpy_version == cp.__version__


def test_closed_loop_poles_inside_disc(gains: Gains) -> None:
    plant = augmented_plant(PARAMS)
    Acl, *_ = _closed_loop(plant, gains)
    poles = np.linalg.eigvals(Acl)
    dist = np.abs(poles + PARAMS.disc_center)
    assert np.all(dist < PARAMS.disc_radius)
    np.testing.assert_allclose(np.sort_complex(poles), np.sort_complex(gains.poles),
                               rtol=1e-9, atol=1e-9)


def test_independent_norm_below_gamma(gains: Gains) -> None:
    plant = augmented_plant(PARAMS)
    Acl, Bcl, Ccl, Dcl = _closed_loop(plant, gains)
    norm = hinf_norm(Acl, Bcl, Ccl, Dcl).norm
    assert norm == pytest.approx(gains.hinf_norm, rel=1e-9)
    assert norm <= gains.gamma * (1 + SOLVER_TOL)
    ref = float(control.norm(control.ss(Acl, Bcl, Ccl, Dcl), p="inf"))
    assert norm == pytest.approx(ref, rel=1e-6)


def test_lyapunov_certificate(gains: Gains) -> None:
    """P₁ ≻ 0 satisfies the bounded-real LMI at γ and the disc LMI (eqs. 70-73, Lemma 3)."""
    plant = augmented_plant(PARAMS)
    Acl, Bcl, Ccl, Dcl = _closed_loop(plant, gains)
    P, g = gains.P, gains.gamma
    assert np.linalg.eigvalsh(P).min() > 0
    brl = np.block([[Acl.T @ P + P @ Acl, P @ Bcl, Ccl.T],
                    [Bcl.T @ P, -g * np.eye(Bcl.shape[1]), Dcl.T],
                    [Ccl, Dcl, -g * np.eye(Ccl.shape[0])]])
    scale = np.abs(brl).max()
    assert np.linalg.eigvalsh(brl).max() <= SOLVER_TOL * scale
    q, r = PARAMS.disc_center, PARAMS.disc_radius
    disc = np.block([[-r * P, q * P + P @ Acl], [q * P + Acl.T @ P, -r * P]])
    assert np.linalg.eigvalsh(disc).max() <= SOLVER_TOL * np.abs(disc).max()
    np.testing.assert_allclose(gains.B_e, Bcl[:, [0]], rtol=1e-12, atol=1e-12)


def test_without_disc_gamma_matches_slycot_hinfsyn() -> None:
    plant = augmented_plant(PARAMS)
    sol = solve_lmi(plant, disc=None)
    P = control.ss(plant.A, plant.B, plant.C, plant.D)
    _, _, gam_slycot, _ = control.hinfsyn(P, plant.n_y, plant.n_u)
    assert abs(sol.gamma - gam_slycot) / gam_slycot < 0.02
    # The reconstructed controller achieves it (independent norm).
    c = reconstruct(plant, sol)
    norm = hinf_norm(c.A_cl, c.B_cl, c.C_cl, c.D_cl).norm
    assert norm <= sol.gamma * (1 + SOLVER_TOL)


def test_disc_region_costs_performance(gains: Gains) -> None:
    plant = augmented_plant(PARAMS)
    assert solve_lmi(plant, disc=None).gamma < gains.gamma_min


def test_determinism(gains: Gains) -> None:
    again = synthesize(PARAMS)
    for name in ("A_c", "B_c", "C_c", "D_c", "P"):
        a, b = getattr(gains, name), getattr(again, name)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * np.abs(a).max())
    assert again.gamma == pytest.approx(gains.gamma, rel=1e-12)
    assert again.hinf_norm == pytest.approx(gains.hinf_norm, rel=1e-10)


@pytest.mark.parametrize("overrides", [
    {"weight_control": 1.0},                                    # needs the solver retry
    {"weight_velocity": 0.2, "noise_weight": 0.1},
    {"disc_center": 30.0, "disc_radius": 25.0},
])
def test_other_settings_meet_their_certificate(overrides: dict[str, float]) -> None:
    params = SynthesisParams(**overrides)  # type: ignore[arg-type]
    g = synthesize(params)
    plant = augmented_plant(params)
    Acl, Bcl, Ccl, Dcl = _closed_loop(plant, g)
    assert np.all(np.abs(np.linalg.eigvals(Acl) + params.disc_center) < params.disc_radius)
    assert hinf_norm(Acl, Bcl, Ccl, Dcl).norm <= g.gamma * (1 + SOLVER_TOL)
    assert g.fingerprint == synthesis_fingerprint(params)

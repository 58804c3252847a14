"""Gaussian RBF networks and the adaptive compensators of section 4.1 (eqs. 28-44 corrected)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from hdforce.config import RbfNetParams, RbfParams, load_config
from hdforce.rbf import AdaptiveRbfNetwork, GaussianRbf, RbfCompensator
from hdforce.rbf_centers import module_rbf_params

PARAMS = module_rbf_params(load_config("config/config_a.yaml"), "joint1")


def net(dim: int, m: int, rate: float, width: float = 0.8, seed: int = 0) -> RbfNetParams:
    rng = np.random.default_rng(seed)
    centers = tuple(tuple(float(v) for v in row) for row in rng.uniform(-2, 2, (m, dim)))
    return RbfNetParams(centers=centers, width=width, rate=rate)


def params(**kw: float) -> RbfParams:
    base = RbfParams(f=net(2, 7, 0.7, seed=1), g=net(1, 7, 0.3, seed=2),
                     h=net(3, 7, 0.5, width=0.5, seed=3), omega_rate=0.9, sigma=0.05,
                     weight_bound=100.0, omega_bound=10.0, g_min_fraction=0.5,
                     g_max_fraction=2.0)
    return replace(base, **kw)


@pytest.mark.parametrize("dim", [1, 2, 3, 4])
def test_basis_against_direct_formula(dim: int) -> None:
    rng = np.random.default_rng(dim)
    centers = rng.uniform(-2, 2, (7, dim))
    b = 0.7
    rbf = GaussianRbf(centers, b)
    out = [0.0] * 7
    for x in rng.uniform(-3, 3, (25, dim)):
        # eq. 28: exp(-||X - c_j||^2 / (2 b_j^2)), written out
        direct = [math.exp(-sum((x[k] - centers[j, k]) ** 2 for k in range(dim)) / (2 * b * b))
                  for j in range(7)]
        np.testing.assert_allclose(rbf.basis(x), direct, rtol=1e-14, atol=0)
        rbf.basis_into(list(x), out)
        np.testing.assert_allclose(out, direct, rtol=1e-14, atol=0)
    batch = rng.uniform(-3, 3, (5, dim))
    np.testing.assert_allclose(rbf.basis(batch), np.vstack([rbf.basis(x) for x in batch]))


def test_network_output_is_weighted_sum() -> None:
    p = net(2, 7, 1.0)
    n = AdaptiveRbfNetwork(p, sigma=0.0, weight_bound=100.0)
    w = np.arange(1.0, 8.0)
    n.set_weights(w)
    x = [0.3, -0.4]
    assert n.output(x) == pytest.approx(float(w @ GaussianRbf(p.centers, p.width).basis(x)),
                                        rel=1e-14)


def test_adaptive_laws_against_hand_integrated_step() -> None:
    p = params()
    g_nom = 0.8
    comp = RbfCompensator(p, g_nom)
    rng = np.random.default_rng(7)
    W_f0, W_g0, W_h0 = rng.normal(size=7), rng.normal(size=7), rng.normal(size=7)
    comp.f.set_weights(W_f0)
    comp.g.set_weights(W_g0)
    comp.h.set_weights(W_h0)
    comp.omega_hat = 0.4
    s, q, qd, ue, dt = 0.37, 0.2, -0.5, 1.7, 1e-3
    xe = np.array([-0.1, 0.05, -0.3])
    comp.adapt(s, q, qd, xe, ue, dt)
    phi_f = GaussianRbf(p.f.centers, p.f.width).basis([q, qd])
    phi_g = GaussianRbf(p.g.centers, p.g.width).basis([q])
    phi_h = GaussianRbf(p.h.centers, p.h.width).basis(np.abs(xe))
    sig = p.sigma
    # explicit Euler of W' = eta * (signal) * Phi - sigma W  (eqs. 41-43, corrected)
    np.testing.assert_allclose(comp.f.weights, W_f0 + dt * (p.f.rate * s * phi_f - sig * W_f0),
                               rtol=1e-13)
    np.testing.assert_allclose(comp.g.weights,
                               W_g0 + dt * (p.g.rate * s * ue * phi_g - sig * W_g0), rtol=1e-13)
    np.testing.assert_allclose(comp.h.weights, W_h0 + dt * (p.h.rate * s * phi_h - sig * W_h0),
                               rtol=1e-13)
    # eq. 44: omega' = lambda s - sigma omega
    assert comp.omega_hat == pytest.approx(0.4 + dt * (p.omega_rate * s - sig * 0.4), rel=1e-14)
    out = comp.outputs(q, qd, xe)
    assert out.f_hat == pytest.approx(float(comp.f.weights @ phi_f), rel=1e-13)
    assert out.g_hat == pytest.approx(g_nom + float(comp.g.weights @ phi_g), rel=1e-13)
    assert out.h_hat == pytest.approx(float(comp.h.weights @ phi_h), rel=1e-13)
    assert out.omega_hat == comp.omega_hat
    f_hat, g_hat, h_hat, omega_hat = out  # unpacks in the documented order
    assert (f_hat, g_hat, h_hat, omega_hat) == (out.f_hat, out.g_hat, out.h_hat, out.omega_hat)
    st = comp.state
    assert st.steps == 1 and st.rejected == 0
    np.testing.assert_array_equal(st.W_f, comp.f.weights)


def test_projection_onto_weight_bound() -> None:
    comp = RbfCompensator(params(weight_bound=2.0, sigma=0.0), 1.0)
    comp.adapt(1e9, 0.0, 0.0, [0.0, 0.0, 0.0], 1e9, 1e-3)
    for w in (comp.f.weights, comp.g.weights, comp.h.weights):
        assert np.linalg.norm(w) == pytest.approx(2.0, rel=1e-12)
    assert comp.omega_hat == 10.0


def test_g_hat_kept_in_band() -> None:
    comp = RbfCompensator(params(weight_bound=1e6), 2.0)
    comp.g.set_weights(np.full(7, 1e4))
    out = comp.outputs(0.0, 0.0, [0, 0, 0])
    assert out.g_hat == 4.0 and comp.state.g_clipped
    comp.g.set_weights(np.full(7, -1e4))
    assert comp.outputs(0.0, 0.0, [0, 0, 0]).g_hat == 1.0
    comp.g.set_weights(np.zeros(7))
    out = comp.outputs(0.0, 0.0, [0, 0, 0])
    assert out.g_hat == 2.0 and not comp.state.g_clipped


def test_non_finite_inputs_are_rejected() -> None:
    comp = RbfCompensator(params(), 1.0)
    comp.adapt(0.5, 0.1, 0.1, [0, 0, 0], 1.0, 1e-3)
    before = comp.state
    for args in ((math.nan, 0.1, 0.1, [0, 0, 0], 1.0), (0.5, math.inf, 0.1, [0, 0, 0], 1.0),
                 (0.5, 0.1, 0.1, [0, math.nan, 0], 1.0), (0.5, 0.1, 0.1, [0, 0, 0], math.nan),
                 (1e300, 0.1, 0.1, [0, 0, 0], 1e300)):
        comp.adapt(*args, 1e-3)
    after = comp.state
    assert after.rejected == 5 and after.steps == before.steps
    np.testing.assert_array_equal(after.W_f, before.W_f)
    out = comp.outputs(math.nan, 0.0, [0, 0, 0])
    assert (out.f_hat, out.g_hat, out.h_hat) == (0.0, 1.0, 0.0)
    with pytest.raises(ValueError):
        comp.outputs(0.0, 0.0, [0.0, 0.0])
    comp.reset()
    assert comp.state.steps == 0 and comp.omega_hat == 0.0 and not comp.f.weights.any()


def test_network_bounded_over_a_million_adversarial_steps() -> None:
    """1e6 steps of one network with a huge, sign-switching signal that feeds back on its
    own output never leave the weight ball and never produce a non-finite value."""
    n = AdaptiveRbfNetwork(net(2, 7, 1e4), sigma=0.0, weight_bound=50.0)
    rng = np.random.default_rng(3)
    steps = 1_000_000
    s_seq = (np.abs(rng.standard_normal(steps)) * 1e4).tolist()
    x_seq = rng.uniform(-3, 3, (steps, 2)).tolist()
    out = 0.0
    for k in range(steps):
        x = x_seq[k]
        # adversarial: the signal has the sign of the network's own output (positive feedback)
        n.adapt(s_seq[k] if out >= 0.0 else -s_seq[k], x, 1e-3)
        if k % 1000 == 0:
            out = n.output(x)
            assert math.isfinite(out)
    w = n.weights
    assert np.all(np.isfinite(w)) and np.linalg.norm(w) <= 50.0 * (1 + 1e-12)
    # the adversary did push the weights onto the bound (the projection was exercised)
    assert np.linalg.norm(w) == pytest.approx(50.0, rel=1e-9)


def test_compensator_bounded_under_adversarial_signal() -> None:
    """1e5 steps of the whole compensator with huge adversarial inputs: weights, omega_hat
    and g_hat stay in their bounds; outputs stay finite."""
    p = params(sigma=0.0, weight_bound=50.0, omega_bound=5.0, omega_rate=1e3)
    p = replace(p, f=replace(p.f, rate=1e4), g=replace(p.g, rate=1e4), h=replace(p.h, rate=1e4))
    comp = RbfCompensator(p, 1.0)
    rng = np.random.default_rng(4)
    steps = 100_000
    s_seq = (rng.standard_normal(steps) * 1e4).tolist()
    q_seq = rng.uniform(-3, 3, steps).tolist()
    u_seq = (rng.standard_normal(steps) * 1e3).tolist()
    xe = [0.1, -0.2, 0.3]
    g_seen = []
    for k in range(steps):
        s = abs(s_seq[k]) if q_seq[k] > 0 else -abs(s_seq[k])
        comp.adapt(s, q_seq[k], s_seq[k] * 1e-4, xe, u_seq[k], 1e-3)
        if k % 1000 == 0:
            out = comp.outputs(q_seq[k], 0.0, xe)
            assert math.isfinite(out.f_hat) and math.isfinite(out.h_hat)
            assert 0.5 <= out.g_hat <= 2.0 and abs(out.omega_hat) <= 5.0
            g_seen.append(out.g_hat)
    st = comp.state
    assert st.steps == steps
    for w in (st.W_f, st.W_g, st.W_h):
        assert np.all(np.isfinite(w)) and np.linalg.norm(w) <= 50.0 * (1 + 1e-12)
    assert abs(st.omega_hat) <= 5.0
    # the bounds were reached, so the safeguards were exercised
    assert min(g_seen) == 0.5 or max(g_seen) == 2.0
    assert np.linalg.norm(st.W_f) == pytest.approx(50.0, rel=1e-6)


def test_leakage_alone_when_rate_is_zero() -> None:
    n = AdaptiveRbfNetwork(net(3, 7, 0.0), sigma=2.0, weight_bound=100.0)
    n.set_weights(np.ones(7))
    n.adapt(5.0, [0.0, 0.0, 0.0], 0.01)
    np.testing.assert_allclose(n.weights, np.full(7, 1.0 - 2.0 * 0.01), rtol=1e-15)


def test_deterministic() -> None:
    rng = np.random.default_rng(11)
    data = rng.normal(size=(2000, 6)).tolist()
    states = []
    for _ in range(2):
        comp = RbfCompensator(params(), 1.3)
        for s, q, qd, a, b, u in data:
            comp.outputs(q, qd, [a, b, a * b])
            comp.adapt(s, q, qd, [a, b, a * b], u, 1e-3)
        states.append(comp.state)
    a, b = states
    assert a.W_f.tobytes() == b.W_f.tobytes() and a.W_g.tobytes() == b.W_g.tobytes()
    assert a.W_h.tobytes() == b.W_h.tobytes() and a.omega_hat == b.omega_hat


def test_identification_reduces_approximation_error() -> None:
    """With a target linear in the weights, the law (signal = output error) learns it.

    A 3x3 grid of centers, a Lissajous sweep of (q, qdot) with incommensurate frequencies
    (persistent excitation), signal s = f - f_hat, no leakage.
    """
    grid = tuple((float(a), float(b)) for a in (-1.0, 0.0, 1.0) for b in (-1.0, 0.0, 1.0))
    p = replace(PARAMS, sigma=0.0, f=RbfNetParams(grid, 0.8, 2.0))
    comp = RbfCompensator(p, 1.0)
    rbf_f = GaussianRbf(p.f.centers, p.f.width)
    W_true = np.array([0.5, -1.0, 2.0, 0.3, -0.7, 1.2, -0.4, 0.9, -1.5])
    dt = 1e-2
    ts = np.arange(0.0, 400.0, dt)
    q_traj = 1.2 * np.sin(ts)
    qd_traj = 1.2 * np.sin(1.618 * ts + 0.3)
    f_traj = (rbf_f.basis(np.column_stack([q_traj, qd_traj])) @ W_true).tolist()
    test_pts = np.column_stack([q_traj[::97], qd_traj[::97]])
    target = rbf_f.basis(test_pts) @ W_true
    xe = [0.0, 0.0, 0.0]

    def rms_error() -> float:
        est = np.array([comp.outputs(float(x), float(v), xe).f_hat for x, v in test_pts])
        return float(np.sqrt(np.mean((est - target) ** 2)))

    e0 = rms_error()
    for q, qd, f_true in zip(q_traj.tolist(), qd_traj.tolist(), f_traj, strict=True):
        s = f_true - comp.outputs(q, qd, xe).f_hat
        comp.adapt(s, q, qd, xe, 0.0, dt)
    e1 = rms_error()
    assert e1 < 0.1 * e0, (e0, e1)
    # and the weights moved towards the true ones
    assert np.linalg.norm(comp.f.weights - W_true) < 0.5 * np.linalg.norm(W_true)


def test_omega_law_sign_cancels_a_constant_disturbance() -> None:
    """Closed loop e' = -k e + (w - omega_hat), s = e (B_e^T P x_e with P = 1, B_e = 1).

    With the robust term entering as -omega_hat, omega_hat' = lambda s (eq. 44) makes
    V = e^2 + (w - omega_hat)^2 / lambda non-increasing and omega_hat -> w; the opposite sign
    would diverge (up to the clip).
    """
    w, k, dt = 1.7, 4.0, 1e-3

    def run(sign: float) -> tuple[RbfCompensator, float, list[float]]:
        p = params(omega_rate=20.0, sigma=0.0, omega_bound=10.0)
        comp = RbfCompensator(p, 1.0)
        e = 0.0
        vs = []
        for _ in range(20_000):
            omega = comp.omega_hat
            vs.append(e * e + (w - omega) ** 2 / p.omega_rate)
            comp.adapt(sign * e, 0.0, 0.0, [0, 0, 0], 0.0, dt)
            e += dt * (-k * e + (w - omega))
        return comp, e, vs

    comp, e, vs = run(1.0)
    assert comp.omega_hat == pytest.approx(w, abs=1e-3) and abs(e) < 1e-3
    # V(t) <= V(0) up to the explicit-Euler discretization (O(dt^2) per step)
    assert max(vs) <= vs[0] * (1 + 20_000 * dt * dt) and vs[-1] < 1e-6 * vs[0]
    # the other sign (omega_hat' = -lambda s) drives omega_hat to its clip instead
    comp_bad, e_bad, _ = run(-1.0)
    assert abs(comp_bad.omega_hat) == 10.0 and abs(e_bad) > 1.0


@pytest.mark.parametrize("path", ["config/ideal/config_a.yaml", "config/config_b.yaml",
                                  "config/config_c.yaml"])
def test_task_placed_centres_cover_the_task_cycle(path: str) -> None:
    """Every point of each module's reference cycle is near a centre: some f̂ basis is > 0.8
    there (measured >= 0.87; the old diagonal default: 0.73 on config a module 2), some ĝ
    basis >= e^{-1/2} (width = spacing); ĥ's centres span [0, error_bounds]."""
    from hdforce.rbf_centers import task_cycle

    cfg = load_config(path)
    bounds = cfg.controller.rbf.error_bounds
    for joint in cfg.joint_names:
        p = module_rbf_params(cfg, joint)
        _, q, qd, _ = task_cycle(cfg, joint)
        phi_f = GaussianRbf(p.f.centers, p.f.width).basis(np.column_stack([q, qd]))
        phi_g = GaussianRbf(p.g.centers, p.g.width).basis(q[:, None])
        assert np.min(np.max(phi_f, axis=1)) > 0.8, (joint, np.min(np.max(phi_f, axis=1)))
        assert np.min(np.max(phi_g, axis=1)) > math.exp(-0.5) - 1e-9, joint
        assert len(p.f.centers) == len(p.g.centers) == len(p.h.centers) == 7
        np.testing.assert_allclose(p.h.centers[0], 0.0)
        np.testing.assert_allclose(p.h.centers[-1], bounds)

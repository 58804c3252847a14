"""Per-module references (eqs. 75-80) with the quintic smooth start."""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest

from hdforce.config import Config, load_config, parse_config
from hdforce.constraints import make_constraint
from hdforce.errors import ConfigError
from hdforce.reference import ModuleReference, TaskReference, quintic_blend

CONFIG_A = load_config("config/config_a.yaml")
CONFIG_B = load_config("config/config_b.yaml")
CONFIGS = {"a": CONFIG_A, "b": CONFIG_B}


def times(step: float = 0.01, end: float = 12.0) -> np.ndarray:
    return np.arange(0.0, end, step)


@pytest.mark.parametrize("name", ["a", "b"])
def test_reference_stays_on_the_surface(name: str) -> None:
    cfg = CONFIGS[name]
    ref = TaskReference(cfg)
    phi = make_constraint(cfg.constraint, cfg.nominal)
    worst = max(abs(phi.phi(ref.at(float(t)).q_d)) for t in times())
    assert worst <= 1e-12


@pytest.mark.parametrize("name", ["a", "b"])
def test_derivatives_against_central_differences(name: str) -> None:
    cfg = CONFIGS[name]
    ref = TaskReference(cfg)
    fd_ref = TaskReference(cfg)  # an independent instance for the finite differences
    # fourth-order central stencils; q_d is solved to |Phi| < 1e-13, so h is kept large
    # enough that round-off (~1e-13 / h^2) stays below the tolerance
    h = 2e-3
    for t in np.concatenate([np.linspace(0.05, 1.95, 20), np.linspace(2.05, 12.0, 20)]):
        p = ref.at(float(t))
        qm2, qm, q0, qp, qp2 = (fd_ref.at(float(t) + k * h).q_d for k in (-2, -1, 0, 1, 2))
        np.testing.assert_allclose(p.qdot_d, (qm2 - 8 * qm + 8 * qp - qp2) / (12 * h),
                                   atol=1e-6, rtol=0)
        np.testing.assert_allclose(p.qddot_d,
                                   (-qm2 + 16 * qm - 30 * q0 + 16 * qp - qp2) / (12 * h * h),
                                   atol=1e-6, rtol=0)
        fm2, fm, fp, fp2 = (fd_ref.at(float(t) + k * h).f_d for k in (-2, -1, 1, 2))
        assert p.fdot_d == pytest.approx((fm2 - 8 * fm + 8 * fp - fp2) / (12 * h), abs=1e-6)
        # q_dot_d is tangent to the surface: J_phi . q_dot_d = 0
        assert abs(float(p.J_phi @ p.qdot_d)) < 1e-12


def test_qddot_against_qdot_differences() -> None:
    """A second, sharper check of q_ddot: central differences of the exact q_dot."""
    ref = TaskReference(CONFIG_A)
    h = 1e-5
    for t in np.linspace(0.1, 10.0, 30):
        a = ref.at(float(t)).qddot_d
        num = (ref.at(float(t) + h).qdot_d - ref.at(float(t) - h).qdot_d) / (2 * h)
        np.testing.assert_allclose(a, num, atol=1e-7, rtol=0)


def test_paper_formulas_config_a_after_smooth_start() -> None:
    ref = TaskReference(CONFIG_A)
    l1, l2 = (m.link.length for m in CONFIG_A.nominal.modules)
    for t in np.linspace(CONFIG_A.task.smooth_start, 30.0, 200):
        p = ref.at(float(t))
        q1 = 0.5 * np.cos(t) + 0.3 * np.sin(t)                       # eq. 75
        q2 = np.arccos((1 - l1 * np.cos(q1)) / l2)                   # eq. 76
        assert p.q_d[0] == pytest.approx(q1, abs=1e-13)
        assert p.q_d[1] == pytest.approx(q2, abs=1e-11)
        assert p.f_d == pytest.approx(10 * np.sin(t), abs=1e-12)     # eq. 77
        assert p.fdot_d == pytest.approx(10 * np.cos(t), abs=1e-12)
        # the derivative of eq. 76 written out: d/dt arccos(u) = -u'/sqrt(1-u^2)
        q1d = -0.5 * np.sin(t) + 0.3 * np.cos(t)
        u = (1 - l1 * np.cos(q1)) / l2
        du = l1 * np.sin(q1) * q1d / l2
        assert p.qdot_d[1] == pytest.approx(-du / np.sqrt(1 - u * u), abs=1e-9)
        # desired constraint torques, eq. 18 at the reference: J = (-l1 sin q1, -l2 sin q2)
        np.testing.assert_allclose(p.tau_d, [-l1 * np.sin(q1) * p.f_d, -l2 * np.sin(q2) * p.f_d],
                                   atol=1e-10)


def test_paper_formulas_config_b_after_smooth_start() -> None:
    ref = TaskReference(CONFIG_B)
    assert ref.fixed_angle == pytest.approx(2 * np.pi / 3, abs=1e-15)
    for t in np.linspace(CONFIG_B.task.smooth_start, 30.0, 100):
        p = ref.at(float(t))
        assert p.q_d[0] == pytest.approx(0.8 * np.cos(t), abs=1e-14)  # eq. 78
        assert p.q_d[1] == pytest.approx(2 * np.pi / 3, abs=1e-15)    # eq. 79
        assert p.qdot_d[1] == 0.0 and p.qddot_d[1] == 0.0
        assert p.f_d == 5.0 and p.fdot_d == 0.0                        # eq. 80


@pytest.mark.parametrize("name", ["a", "b"])
def test_start_and_continuity_at_blend_end(name: str) -> None:
    cfg = CONFIGS[name]
    ref = TaskReference(cfg)
    p0 = ref.at(0.0)
    q0 = np.array([cfg.initial.q[j] for j in cfg.nominal.names])
    np.testing.assert_allclose(p0.q_d, q0, atol=1e-7)  # the configs start on the surface
    assert not p0.qdot_d.any() and not p0.qddot_d.any() and p0.f_d == 0.0
    np.testing.assert_array_equal(ref.at(-1.0).q_d, p0.q_d)
    T = cfg.task.smooth_start
    eps = 1e-7
    a, b = ref.at(T - eps), ref.at(T + eps)
    for x, y in ((a.q_d, b.q_d), (a.qdot_d, b.qdot_d), (a.qddot_d, b.qddot_d)):
        np.testing.assert_allclose(x, y, atol=1e-5)
    assert a.f_d == pytest.approx(b.f_d, abs=1e-5) and a.fdot_d == pytest.approx(b.fdot_d, abs=1e-5)


def test_quintic_blend() -> None:
    assert quintic_blend(0.0, 2.0) == (0.0, 0.0, 0.0)
    assert quintic_blend(2.0, 2.0) == (1.0, 0.0, 0.0)
    assert quintic_blend(5.0, 0.0) == (1.0, 0.0, 0.0)
    h = 1e-5
    for t in np.linspace(0.01, 1.99, 17):
        s, sd, sdd = quintic_blend(float(t), 2.0)
        assert 0.0 < s < 1.0
        sp, sdp, _ = quintic_blend(float(t) + h, 2.0)
        sm, sdm, _ = quintic_blend(float(t) - h, 2.0)
        assert sd == pytest.approx((sp - sm) / (2 * h), abs=1e-9)
        assert sdd == pytest.approx((sdp - sdm) / (2 * h), abs=1e-8)
    # ends: s' and s'' vanish (continuity of q_dot and q_ddot)
    for t in (1e-9, 2.0 - 1e-9):
        _, sd, sdd = quintic_blend(t, 2.0)
        assert abs(sd) < 1e-8 and abs(sdd) < 1e-7


def test_module_reference_matches_task_reference() -> None:
    task = TaskReference(CONFIG_A)
    views = [ModuleReference(CONFIG_A, j) for j in CONFIG_A.nominal.names]
    for t in (0.3, 1.7, 4.2):
        p = task.at(t)
        for i, v in enumerate(views):
            m = v.at(t)
            assert (m.q_d, m.qdot_d, m.qddot_d) == (p.q_d[i], p.qdot_d[i], p.qddot_d[i])
            assert (m.f_d, m.J_phi, m.tau_d) == (p.f_d, p.J_phi[i], p.tau_d[i])
    with pytest.raises(ConfigError, match="unknown joint"):
        ModuleReference(CONFIG_A, "joint9")


def test_deterministic_for_the_same_calls() -> None:
    a, b = TaskReference(CONFIG_A), TaskReference(CONFIG_A)
    for t in np.arange(0.0, 3.0, 0.003):
        pa, pb = a.at(float(t)), b.at(float(t))
        assert pa.q_d.tobytes() == pb.q_d.tobytes() and pa.qddot_d.tobytes() == pb.qddot_d.tobytes()


def override(cfg: Config, extra: dict[str, object]) -> Config:
    """``cfg`` with ``extra`` merged into its raw YAML; a value under a ``"="`` key replaces
    the whole section instead of merging into it."""
    raw = copy.deepcopy(cfg.raw)

    def merge(base: dict[str, Any], more: dict[str, Any]) -> None:
        for k, v in more.items():
            if isinstance(v, dict) and "=" in v:
                base[k] = copy.deepcopy(v["="])
            elif isinstance(v, dict) and isinstance(base.get(k), dict):
                merge(base[k], v)
            else:
                base[k] = copy.deepcopy(v)

    merge(raw, extra)
    return parse_config(raw, cfg.path)


def test_cosine_branch_nearest_initial_state() -> None:
    cfg = override(CONFIG_B, {"initial_state": {"q": {"joint1": 1.0, "joint2": -2.0}}})
    ref = TaskReference(cfg)
    assert ref.fixed_angle == pytest.approx(-2 * np.pi / 3, abs=1e-15)
    cfg = override(CONFIG_B, {"initial_state": {"q": {"joint1": 1.0, "joint2": 2 * math.pi + 2.0}}})
    assert TaskReference(cfg).fixed_angle == pytest.approx(2 * math.pi + 2 * math.pi / 3)


def test_constant_signal_and_blend_from_initial_state() -> None:
    cfg = override(CONFIG_A, {"task": {"references": {"joint1": {"=": {"type": "constant",
                                                                        "value": 0.4}}}}})
    ref = TaskReference(cfg)
    s, _, _ = quintic_blend(0.5, cfg.task.smooth_start)
    assert ref.at(0.5).q_d[0] == pytest.approx(1.0 + s * (0.4 - 1.0), abs=1e-15)
    assert ref.at(3.0).q_d[0] == 0.4 and ref.at(3.0).qdot_d[0] == 0.0


def test_bad_on_constraint_configurations() -> None:
    free = override(CONFIG_A, {"constraint": {"=": {"type": "none"}}})
    with pytest.raises(ConfigError, match=r"task.references.joint2: on_constraint needs"):
        TaskReference(free)
    other = override(CONFIG_B, {"task": {"references": {"=": {
        "joint1": {"type": "on_constraint"}, "joint2": {"type": "constant", "value": 2.0}}}}})
    with pytest.raises(ConfigError, match="not on joint1"):
        TaskReference(other)
    # a wall out of reach: no angle of joint2 puts the end effector on x = 3
    far = override(CONFIG_A, {"constraint": {"point": [3.0, 0.0]}})
    with pytest.raises(ConfigError, match=r"task\.references\.joint2"):
        TaskReference(far)
    with pytest.raises(ValueError):
        TaskReference(CONFIG_A).at(math.nan)


def test_warm_start_history_does_not_change_the_answer() -> None:
    walked = TaskReference(CONFIG_A)
    for t in np.arange(0.0, 7.0, 0.001):
        walked.at(float(t))
    jumped = TaskReference(CONFIG_A)
    a, b = walked.at(7.0), jumped.at(7.0)
    np.testing.assert_allclose(a.q_d, b.q_d, atol=1e-12, rtol=0)
    np.testing.assert_allclose(a.qddot_d, b.qddot_d, atol=1e-10, rtol=0)
    walked.reset()
    c = walked.at(0.0)
    assert c.q_d.tobytes() == TaskReference(CONFIG_A).at(0.0).q_d.tobytes()


# Φ, J_Φ and the Hessian of every constraint type are checked against finite differences in
# tests/test_constraints.py.


def test_reference_float_path_matches_a_numpy_reimplementation() -> None:
    """TaskReference.at (plain floats) against eqs. 75-80 rebuilt with the numpy methods."""
    cfg = CONFIG_A
    ref = TaskReference(cfg)
    phi = make_constraint(cfg.constraint, cfg.nominal)
    k = ref.on_index
    for t in np.arange(0.0, 6.0, 0.037):
        p = ref.at(float(t))
        q = p.q_d.copy()
        # Φ(q_d) = 0 and its implicit derivatives, with numpy
        assert abs(phi.phi(q)) < 1e-12
        J = phi.jacobian(q)
        H = phi.hessian(q)
        qd = p.qdot_d.copy()
        qd[k] = 0.0
        qd_k = -float(J @ qd) / J[k]
        qd[k] = qd_k
        qdd = p.qddot_d.copy()
        qdd[k] = 0.0
        qdd_k = -(float(J @ qdd) + float(qd @ H @ qd)) / J[k]
        assert p.qdot_d[k] == pytest.approx(qd_k, abs=1e-12)
        assert p.qddot_d[k] == pytest.approx(qdd_k, abs=1e-11)
        np.testing.assert_allclose(p.J_phi, J, atol=1e-12, rtol=0)
        np.testing.assert_allclose(p.tau_d, J * p.f_d, atol=1e-11, rtol=0)
        for arr in (p.q_d, p.qdot_d, p.qddot_d, p.J_phi, p.tau_d):
            assert arr.dtype == np.float64 and arr.shape == (2,)


@pytest.mark.parametrize("name", ["a", "b"])
def test_at_lists_is_at_in_floats(name: str) -> None:
    """at_lists (per-step path) gives exactly the numbers of at, and shares its warm start."""
    a = TaskReference(CONFIGS[name])
    b = TaskReference(CONFIGS[name])
    for k, t in enumerate(np.arange(0.0, 4.0, 0.013)):
        p = a.at(float(t))
        # alternate the two calls on b: the warm start must not depend on which was used
        r = b.at_lists(float(t)) if k % 2 == 0 else b.at(float(t))
        for field in ("q_d", "qdot_d", "qddot_d", "J_phi"):
            assert list(getattr(r, field)) == getattr(p, field).tolist(), field
        assert (r.t, r.f_d, r.fdot_d) == (p.t, p.f_d, p.fdot_d)
        assert [type(v) for v in b.at_lists(float(t)).q_d] == [float] * 2
        assert p.tau_d.tolist() == [j * p.f_d for j in p.J_phi.tolist()]

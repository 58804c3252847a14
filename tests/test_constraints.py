"""Every constraint type against finite differences, and the simulator's mechanism for each.

The references of these tests are independent of the code under test: Φ is differenced
numerically (fourth-order central stencils) for J_Φ, J_Φ for the Hessian, and the
end-effector position is recomputed here from the link angles (θ = S q written out).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest
from hdforce_sim.physics import Physics

from hdforce.config import Config, load_config, parse_config
from hdforce.constraints import REGISTRY, make_constraint
from hdforce.errors import ConfigError

CONFIG_A = load_config("config/ideal/config_a.yaml")


def _chain(mountings: tuple[str, ...], constraint: dict[str, Any],
           q0: list[float] | None = None) -> Config:
    """config_a's modules repeated to ``len(mountings)`` links with these mountings."""
    raw = copy.deepcopy(CONFIG_A.raw)
    proto = raw["plant"]["modules"]
    mods = []
    for k, mount in enumerate(mountings):
        m = copy.deepcopy(proto[k % len(proto)])
        m["name"] = f"joint{k + 1}"
        m["mounting"] = mount
        m["link"]["length"] = 0.7 + 0.15 * k
        mods.append(m)
    raw["plant"]["modules"] = mods
    raw["constraint"] = constraint
    names = [m["name"] for m in mods]
    raw["task"]["references"] = {nm: {"type": "constant", "value": 0.3 * k}
                                 for k, nm in enumerate(names)}
    q = q0 if q0 is not None else [0.5] * len(names)
    raw["initial_state"] = {"q": dict(zip(names, q, strict=True)),
                            "qdot": {nm: 0.0 for nm in names}}
    return parse_config(raw, "<chain>")


def _end_effector(cfg: Config, q: np.ndarray) -> np.ndarray:
    """p(q) written out independently: θ_k = q_k (base or first) or θ_{k-1} + q_k."""
    th = 0.0
    p = np.zeros(2)
    for k, m in enumerate(cfg.nominal.modules):
        th = q[k] if (k == 0 or m.mounting == "base") else th + q[k]
        p += m.link.length * np.array([math.cos(th), math.sin(th)])
    return p


# Φ written out independently of hdforce.constraints, as a function of p (or q)
def _phi_ref(cfg: Config, q: np.ndarray) -> float:
    c: Any = cfg.constraint
    if c.type == "joint_cosine":
        return c.offset + c.coefficient * math.cos(q[cfg.nominal.index(c.joint)])
    if c.type == "none":
        return 0.0
    p = _end_effector(cfg, q)
    if c.type == "line":
        return float(np.dot(c.normal, p - np.array(c.point)))
    if c.type == "circle":
        return float(np.hypot(*(p - np.array(c.center))) - c.radius)
    if c.type == "ellipse":
        a, b = c.semi_axes
        d = p - np.array(c.center)
        x = math.cos(c.angle) * d[0] + math.sin(c.angle) * d[1]
        y = -math.sin(c.angle) * d[0] + math.cos(c.angle) * d[1]
        return 0.5 * a * ((x / a) ** 2 + (y / b) ** 2 - 1.0)
    raise AssertionError(f"no reference for {c.type}")


CASES: list[tuple[tuple[str, ...], dict[str, Any]]] = [
    (("serial", "base"), {"type": "line", "point": [1.0, 0.0], "normal": [1.0, 0.0]}),
    (("serial", "serial"), {"type": "line", "point": [0.2, 0.4], "normal": [0.6, 0.8]}),
    (("serial", "base", "serial"), {"type": "line", "point": [0.3, -0.1], "normal": [0.8, -0.6]}),
    (("serial", "serial", "serial"), {"type": "line", "point": [0.3, 1.5], "normal": [0.0, 1.0]}),
    (("serial", "base"), {"type": "circle", "center": [0.3, 0.2], "radius": 0.9}),
    (("serial", "base", "base"), {"type": "circle", "center": [0.4, 0.3], "radius": 0.5}),
    (("serial", "serial", "serial"), {"type": "circle", "center": [-0.2, 0.1], "radius": 1.1}),
    (("serial", "base"), {"type": "ellipse", "center": [0.0, 1.5], "semi_axes": [1.0, 2.0]}),
    (("serial", "serial"), {"type": "ellipse", "center": [0.2, -0.3], "semi_axes": [0.9, 0.4],
                            "angle": 0.7}),
    (("serial", "base", "serial"), {"type": "ellipse", "center": [0.5, 0.2],
                                    "semi_axes": [0.6, 1.3], "angle": -0.4}),
    (("serial", "serial", "serial"), {"type": "ellipse", "center": [-0.1, 0.3],
                                      "semi_axes": [1.2, 0.5], "angle": 2.0}),
    (("serial", "serial"), {"type": "joint_cosine", "joint": "joint2", "offset": 0.425,
                            "coefficient": 0.85}),
    (("serial", "base", "serial"), {"type": "joint_cosine", "joint": "joint3", "offset": -0.2,
                                    "coefficient": 0.7}),
    (("serial", "base"), {"type": "none"}),
]


def test_every_registered_type_has_finite_difference_cases() -> None:
    assert {c["type"] for _, c in CASES} == set(REGISTRY)
    for n in (2, 3):  # each type on 3-link chains too (none is trivially zero)
        assert {c["type"] for m, c in CASES if len(m) == n} >= set(REGISTRY) - {"none"}


def _ids(case: tuple[tuple[str, ...], dict[str, Any]]) -> str:
    return f"{case[1]['type']}-{'-'.join(case[0])}"


@pytest.mark.parametrize("case", CASES, ids=[_ids(c) for c in CASES])
def test_phi_jacobian_hessian_against_finite_differences(
        case: tuple[tuple[str, ...], dict[str, Any]]) -> None:
    mountings, constraint = case
    cfg = _chain(mountings, constraint)
    phi = make_constraint(cfg.constraint, cfg.nominal)
    assert phi.params.type == constraint["type"]
    n = len(mountings)
    rng = np.random.default_rng(11)
    h = 1e-4
    eye = np.eye(n)
    for _ in range(25):
        q = rng.uniform(-2.5, 2.5, n)
        ql = q.tolist()
        assert phi.phi(q) == pytest.approx(_phi_ref(cfg, q), abs=1e-13)
        assert phi.phi_float(ql) == pytest.approx(_phi_ref(cfg, q), abs=1e-13)

        def fd(f: Any, x: np.ndarray) -> np.ndarray:
            return np.array([(f(x - 2 * h * e) - 8 * f(x - h * e) + 8 * f(x + h * e)
                              - f(x + 2 * h * e)) / (12 * h) for e in eye])

        J_fd = fd(lambda x: _phi_ref(cfg, x), q)
        f0, J = phi.phi_jacobian_float(ql)
        assert f0 == pytest.approx(_phi_ref(cfg, q), abs=1e-13)
        np.testing.assert_allclose(J, J_fd, atol=1e-9, rtol=0)
        np.testing.assert_allclose(phi.jacobian(q), J_fd, atol=1e-9, rtol=0)
        H_fd = fd(lambda x: phi.jacobian(x), q)
        H = phi.hessian(q)
        np.testing.assert_allclose(H, H_fd, atol=1e-8, rtol=0)
        np.testing.assert_allclose(H, H.T, atol=1e-14, rtol=0)
        np.testing.assert_allclose(phi.hessian_float(ql), H_fd, atol=1e-8, rtol=0)
        # the quadratic form: second derivative of Φ(q + s v) in s
        v = rng.uniform(-2.0, 2.0, n)

        def along(s: float, q: np.ndarray = q, v: np.ndarray = v) -> float:
            return _phi_ref(cfg, q + s * v)

        d2 = (-along(2 * h) + 16 * along(h) - 30 * along(0.0) + 16 * along(-h)
              - along(-2 * h)) / (12 * h * h)
        assert phi.hessian_quadratic_float(ql, v.tolist()) == pytest.approx(d2, abs=1e-6)


@pytest.mark.parametrize("case", [c for c in CASES if c[1]["type"] != "none"],
                         ids=[_ids(c) for c in CASES if c[1]["type"] != "none"])
def test_newton_puts_a_joint_on_the_surface(case: tuple[tuple[str, ...], dict[str, Any]]
                                            ) -> None:
    mountings, constraint = case
    cfg = _chain(mountings, constraint)
    phi = make_constraint(cfg.constraint, cfg.nominal)
    n = len(mountings)
    k = phi.held_joint if phi.held_joint >= 0 else n - 1
    rng = np.random.default_rng(5)
    hits = 0
    for _ in range(40):
        q = rng.uniform(-3.0, 3.0, n)
        try:
            x, J = phi.solve_for_jacobian_float(k, q.tolist())
        except ValueError as exc:
            assert f"cannot put joint {k}" in str(exc)
            continue
        assert abs(_phi_ref(cfg, np.array(x))) < 1e-10
        np.testing.assert_array_equal(np.delete(x, k), np.delete(q, k))
        np.testing.assert_allclose(J, phi.jacobian(np.array(x)), atol=1e-15, rtol=0)
        hits += 1
    assert hits > 0


def test_force_vector_reproduces_the_joint_torques() -> None:
    cfg = _chain(("serial", "base"), {"type": "ellipse", "center": [0.0, 1.5],
                                      "semi_axes": [1.0, 2.0]})
    phi = make_constraint(cfg.constraint, cfg.nominal)
    q = np.array([0.4, 1.1])
    F = phi.force_vector(q, 3.0)
    Jp = phi.chain.end_effector_jacobian(q)
    np.testing.assert_allclose(Jp.T @ F, 3.0 * phi.jacobian(q), atol=1e-12, rtol=0)


@pytest.mark.parametrize(("constraint", "key", "problem"), [
    ({"type": "ellipse", "center": [0, 0], "semi_axes": [1.0, 0.0]}, "constraint.semi_axes",
     "> 0"),
    ({"type": "ellipse", "center": [0, 0]}, "constraint.semi_axes", "required"),
    ({"type": "ellipse", "center": [0, 0], "semi_axes": [1, 2], "radius": 1},
     "constraint.radius", "unknown key"),
    ({"type": "line", "point": [0, 0], "normal": [0, 0]}, "constraint.normal", "zero"),
    ({"type": "circle", "center": [0, 0], "radius": -1}, "constraint.radius", "> 0"),
])
def test_constraint_schema_errors_name_the_key(constraint: dict[str, Any], key: str,
                                               problem: str) -> None:
    with pytest.raises(ConfigError) as info:
        _chain(("serial", "base"), constraint)
    msg = str(info.value)
    assert key in msg and problem in msg and "\n" not in msg


# ---------------------------------------------------------------- the simulator's mechanism


def _on_surface(mountings: tuple[str, ...], constraint: dict[str, Any]) -> Config:
    """A chain whose initial state is on the surface (last joint solved by Newton)."""
    probe = _chain(mountings, constraint)
    phi = make_constraint(probe.constraint, probe.nominal)
    q0 = phi.solve_for_float(len(mountings) - 1, [0.6, 0.9, 0.4][:len(mountings)])
    return _chain(mountings, constraint, q0)


MECHANISMS = [c for c in CASES if c[1]["type"] in ("line", "circle", "ellipse")]


@pytest.mark.parametrize("case", MECHANISMS, ids=[_ids(c) for c in MECHANISMS])
def test_the_simulated_mechanism_holds_the_end_effector_on_the_surface(
        case: tuple[tuple[str, ...], dict[str, Any]]) -> None:
    mountings, constraint = case
    cfg = _on_surface(mountings, constraint)
    phi = make_constraint(cfg.constraint, cfg.nominal)
    with Physics(cfg) as ph:
        # the initial mechanism state puts the slider on the end effector
        d = ph.forward_scratch()
        ee = d.site("end_effector").xpos[:2]
        np.testing.assert_allclose(d.site("slider").xpos[:2], ee, atol=1e-12)
        hold = ph.ground_truth().joint_torque / 100.0
        worst = 0.0
        moved = 0.0
        p0 = ph.ground_truth().end_effector
        for k in range(500):
            ph.set_motor_torques(hold + 0.05 * np.sin(0.01 * k + np.arange(ph.n)))
            ph.step()
            gt = ph.ground_truth()
            worst = max(worst, abs(phi.phi(gt.link_angle)))
            moved = max(moved, float(np.hypot(*(gt.end_effector - p0))))
        assert moved > 1e-3          # the arm slid along the surface ...
        assert worst < 1e-5          # ... and stayed on it (soft equality, m)
        # the environment pushes: the constraint carries a force
        assert abs(gt.constraint_force) > 0.1


def test_ellipse_workpiece_task_tracks_like_the_wall() -> None:
    """config/variants/ellipse_a.yaml in the lockstep loop without middleware, 1.5 s with a
    0.5 s smooth start, window [1, 1.5] s. Measured (ideal encoders): force error max 0.0034 N
    (config a on its wall: 0.0036 N), position error max 0.0105 mrad; the bounds are those of
    tests/test_graph.py for the same run length (0.01 N, 0.02 mrad). The 20 s figures:
    ``python scripts/constraint_run.py config/ideal/config_a.yaml
    config/variants/ellipse_a.yaml``."""
    from hdforce.baseline import FreeSpaceBaseline
    from hdforce.closed_loop import simulate
    from hdforce.controller_gains import gains_for
    from hdforce.evaluation import compute_metrics

    cfg = load_config("config/variants/ellipse_a.yaml").with_overrides(
        {"task": {"smooth_start": 0.5}})
    assert cfg.constraint.type == "ellipse"
    gains = gains_for(cfg)
    free = simulate(cfg, 1.5, constrained=False, gains=gains)
    baseline = FreeSpaceBaseline.from_samples(free.time, free.tau_hat, list(cfg.joint_names),
                                              cfg.fingerprint())
    rec = simulate(cfg, 1.5, baseline=baseline, gains=gains)
    m = compute_metrics(cfg, rec, (1.0, 1.5), {})
    assert m["force_error_n"]["max"] < 0.01, m["force_error_n"]
    for joint, s in m["position_error_rad"].items():
        assert s["max"] < 2e-5, (joint, s)
    # the workpiece carries the commanded force (f_d = 10 sin t: 8.4-10 N over the window)
    sel = rec.time >= 1.0
    assert np.min(rec.constraint_force[sel]) > 8.0

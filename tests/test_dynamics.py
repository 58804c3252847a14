"""Tier 1: the nominal rigid-link model against independent references.

The references share no code with hdforce.dynamics: kinetic energy from finite-difference point
velocities of the chain's geometry, potential energy from point heights, and the Coriolis
vector from Christoffel symbols of a numerically differentiated mass matrix.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from hdforce.config import RobotParams, load_config, parse_config
from hdforce.dynamics import ChainDynamics

CONFIGS = ["config/config_a.yaml", "config/config_b.yaml", "config/config_c.yaml"]


def _points(robot: RobotParams, q: np.ndarray) -> list[tuple[float, np.ndarray, float, float]]:
    """(mass, position, inertia, absolute angle) of every body, from plain geometry."""
    out = []
    theta = 0.0
    base = np.zeros(2)
    for k, m in enumerate(robot.modules):
        theta = q[k] if (m.mounting == "base" or k == 0) else theta + q[k]
        if m.mounting != "base":
            out.append((m.rotor_mass, base.copy(), 0.0, 0.0))
        u = np.array([np.cos(theta), np.sin(theta)])
        out.append((m.link.mass, base + m.link.com * u, m.link.inertia, theta))
        base = base + m.link.length * u
    return out


def _kinetic(robot: RobotParams, q: np.ndarray, qd: np.ndarray, h: float = 1e-6) -> float:
    p0 = _points(robot, q - h * qd)
    p1 = _points(robot, q + h * qd)
    T = 0.0
    for (m, a, inertia, ta), (_, b, _, tb) in zip(p0, p1, strict=True):
        v = (b - a) / (2 * h)
        w = (tb - ta) / (2 * h)
        T += 0.5 * m * float(v @ v) + 0.5 * inertia * w * w
    return T


def _potential(robot: RobotParams, q: np.ndarray) -> float:
    g = np.array(robot.gravity)
    return -sum(m * float(g @ p) for m, p, _, _ in _points(robot, q))


@pytest.mark.parametrize("path", CONFIGS)
def test_mass_matrix_matches_kinetic_energy(path: str) -> None:
    robot = load_config(path).plant
    dyn = ChainDynamics(robot)
    rng = np.random.default_rng(0)
    for _ in range(10):
        q, qd = rng.normal(size=(2, dyn.n))
        M = dyn.mass_matrix(q)
        assert np.allclose(M, M.T, atol=1e-14)
        assert np.all(np.linalg.eigvalsh(M) > 0)
        assert 0.5 * qd @ M @ qd == pytest.approx(_kinetic(robot, q, qd), rel=1e-8)


@pytest.mark.parametrize("path", CONFIGS)
def test_gravity_is_the_gradient_of_the_potential(path: str) -> None:
    robot = load_config(path).plant
    dyn = ChainDynamics(robot)
    rng = np.random.default_rng(1)
    h = 1e-6
    for _ in range(10):
        q = rng.normal(size=dyn.n)
        grad = np.array([(_potential(robot, q + h * e) - _potential(robot, q - h * e)) / (2 * h)
                         for e in np.eye(dyn.n)])
        assert np.allclose(dyn.gravity_torque(q), grad, atol=1e-7)


@pytest.mark.parametrize("path", CONFIGS)
def test_coriolis_matches_christoffel_symbols(path: str) -> None:
    robot = load_config(path).plant
    dyn = ChainDynamics(robot)
    rng = np.random.default_rng(2)
    n = dyn.n
    h = 1e-6
    for _ in range(10):
        q, qd = rng.normal(size=(2, n))
        dM = [(dyn.mass_matrix(q + h * e) - dyn.mass_matrix(q - h * e)) / (2 * h)
              for e in np.eye(n)]
        c = np.zeros(n)
        for i in range(n):
            for j in range(n):
                for k in range(n):
                    c[i] += 0.5 * (dM[k][i, j] + dM[j][i, k] - dM[i][j, k]) * qd[j] * qd[k]
        assert np.allclose(dyn.coriolis(q, qd), c, atol=1e-7)


@pytest.mark.parametrize("path", CONFIGS)
def test_row_equals_full_model(path: str) -> None:
    dyn = ChainDynamics(load_config(path).plant)
    rng = np.random.default_rng(3)
    for _ in range(10):
        q, qd, qdd = rng.normal(size=(3, dyn.n))
        full = dyn.inverse_dynamics(q, qd, qdd)
        M = dyn.mass_matrix(q)
        for i in range(dyn.n):
            m_ii, rest = dyn.row(i, list(q), list(qd), list(qdd))
            assert m_ii == pytest.approx(M[i, i], abs=1e-12)
            assert m_ii * qdd[i] + rest == pytest.approx(full[i], abs=1e-10)


def test_six_module_chain_is_consistent() -> None:
    cfg = load_config("config/config_a.yaml")
    mod = cfg.raw["plant"]["modules"][0]
    mods = []
    for k in range(6):
        m = dict(mod)
        m["name"] = f"joint{k + 1}"
        m["mounting"] = "base" if k == 3 else "serial"
        mods.append(m)
    raw = copy.deepcopy(cfg.raw)
    raw["plant"]["modules"] = mods
    raw["constraint"] = {"type": "none"}
    raw["task"]["references"] = {f"joint{k + 1}": {"type": "constant", "value": 0.1}
                                 for k in range(6)}
    raw["initial_state"] = {"q": {f"joint{k + 1}": 0.1 for k in range(6)}}
    robot = parse_config(raw, "six-module").plant
    dyn = ChainDynamics(robot)
    rng = np.random.default_rng(4)
    q, qd = rng.normal(size=(2, 6))
    assert 0.5 * qd @ dyn.mass_matrix(q) @ qd == pytest.approx(_kinetic(robot, q, qd), rel=1e-8)

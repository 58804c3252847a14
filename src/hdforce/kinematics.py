"""Planar kinematics of a chain of joint modules.

Coordinates
-----------
``q`` (n,)
    Module (link-side encoder) angles, rad: what each module measures (see :mod:`hdforce.config`).
``theta`` (n,)
    Absolute link angles from the x axis, rad.
``r`` (n,)
    Relative joint angles (each link relative to the previous one), rad: the simulator's
    generalized coordinates of the links.

All maps between them are linear: ``theta = S q`` and ``q = T r`` with constant matrices.

Fast paths
----------
The constraint functions Φ (:mod:`hdforce.constraints`) are evaluated for n = 2..3 joints at
1 kHz in every module, where numpy's per-call overhead (a few µs per operation) is most of the
cost. :meth:`PlanarChain.terms_float`, :meth:`PlanarChain.tail_sums` and
:meth:`PlanarChain.tail_hessian` give the end-effector terms they need as plain Python floats
and lists, using precomputed constants and the ``math`` module.

This module imports nothing of :mod:`hdforce.config`: a chain is built from anything shaped like
:class:`~hdforce.config.RobotParams` (:class:`RobotLike`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class LinkLike(Protocol):
    """What a chain needs of a link: its length (m)."""

    @property
    def length(self) -> float: ...


class ModuleLike(Protocol):
    """What a chain needs of a module: its mounting (``serial`` or ``base``) and link."""

    @property
    def mounting(self) -> str: ...

    @property
    def link(self) -> LinkLike: ...


class RobotLike(Protocol):
    """What kinematics and constraints need of a robot (:class:`hdforce.config.RobotParams`)."""

    @property
    def modules(self) -> Sequence[ModuleLike]: ...

    @property
    def names(self) -> tuple[str, ...]: ...

    def index(self, name: str) -> int: ...


class PlanarChain:
    """Kinematics of the modules of ``robot`` in their plane.

    Parameters
    ----------
    robot : RobotLike
        Link lengths and each module's mounting.

    Attributes
    ----------
    n : int
        Number of modules.
    lengths : (n,) array
        Link lengths (m).
    S : (n, n) array
        d(theta)/dq, constant.
    T : (n, n) array
        dq/dr, constant (``q = T r``).
    """

    def __init__(self, robot: RobotLike) -> None:
        self.n = len(robot.modules)
        self.lengths = np.array([m.link.length for m in robot.modules], dtype=float)
        self.base_mounted = np.array([m.mounting == "base" for m in robot.modules])
        n = self.n
        # theta_i = q_i (base) or theta_{i-1} + q_i (serial)
        S = np.zeros((n, n))
        for i in range(n):
            if i > 0 and not self.base_mounted[i]:
                S[i] = S[i - 1]
            S[i, i] = 1.0
        # q_i = r_i (serial) or sum_{j<=i} r_j (base); theta = L r with L lower ones.
        L = np.tril(np.ones((n, n)))
        self.S: FloatArray = S
        self.T: FloatArray = np.asarray(np.linalg.solve(S, L), dtype=np.float64)
        self.T_inv: FloatArray = np.asarray(np.linalg.inv(self.T), dtype=np.float64)
        # Plain-float constants of the fast paths. S has 0/1 entries: theta_k is the sum of q_j
        # over the "segment" of modules j <= k since the last base-mounted one, so theta is a
        # running sum and every column sum of S is a tail sum (see tail_sums).
        self._lengths: list[float] = self.lengths.tolist()
        #: base[k]: theta_k restarts at module k (module 0 and every base-mounted module)
        self.base: list[bool] = [bool(v) or i == 0 for i, v in enumerate(self.base_mounted)]
        #: _carries[j]: module j + 1 exists and rides on link j (serial), so tails carry over
        self._carries: list[bool] = [j + 1 < n and not self.base[j + 1] for j in range(n)]
        self._ee_key: tuple[float, ...] = ()
        self._ee_terms: tuple[list[float], list[float], float, float] = ([], [], 0.0, 0.0)

    def absolute_angles(self, q: FloatArray) -> FloatArray:
        """Absolute link angles (rad) from module angles ``q`` (n,)."""
        return np.asarray(self.S @ np.asarray(q, dtype=float))

    def module_from_relative(self, r: FloatArray) -> FloatArray:
        """Module angles (or velocities) from relative joint angles ``r`` (n,)."""
        return np.asarray(self.T @ np.asarray(r, dtype=float))

    def relative_from_module(self, q: FloatArray) -> FloatArray:
        """Relative joint angles (or velocities) from module angles ``q`` (n,)."""
        return np.asarray(self.T_inv @ np.asarray(q, dtype=float))

    def module_torques_from_relative(self, tau_r: FloatArray) -> FloatArray:
        """Generalized forces in module coordinates from those on the relative angles.

        Virtual work: ``tau_rᵀ dr = tau_qᵀ dq`` with ``dq = T dr`` gives ``tau_q = T⁻ᵀ tau_r``.
        """
        return np.linalg.solve(self.T.T, np.asarray(tau_r, dtype=float))

    def joint_positions(self, q: FloatArray) -> FloatArray:
        """Positions (n+1, 2) of the base, every joint and the end effector (m)."""
        theta = self.absolute_angles(q)
        steps = self.lengths[:, None] * np.column_stack([np.cos(theta), np.sin(theta)])
        return np.vstack([np.zeros(2), np.cumsum(steps, axis=0)])

    def end_effector(self, q: FloatArray) -> FloatArray:
        """End-effector position p (2,) in m."""
        theta = self.absolute_angles(q)
        return np.array([np.sum(self.lengths * np.cos(theta)),
                         np.sum(self.lengths * np.sin(theta))])

    def end_effector_jacobian(self, q: FloatArray) -> FloatArray:
        """dp/dq (2, n)."""
        theta = self.absolute_angles(q)
        J_theta = np.vstack([-self.lengths * np.sin(theta), self.lengths * np.cos(theta)])
        return J_theta @ self.S

    def end_effector_hessians(self, q: FloatArray) -> FloatArray:
        """d²p/dq² (2, n, n)."""
        theta = self.absolute_angles(q)
        H = np.zeros((2, self.n, self.n))
        for k in range(self.n):
            outer = np.outer(self.S[k], self.S[k])
            H[0] += -self.lengths[k] * math.cos(theta[k]) * outer
            H[1] += -self.lengths[k] * math.sin(theta[k]) * outer
        return H

    # ------------------------------------------------------------------ float fast paths
    # Index loops rather than comprehensions and zip: at n = 2..3 their set-up cost is most
    # of the work.

    def terms_float(self, q: Sequence[float]) -> tuple[list[float], list[float], float, float]:
        """(l_k cos θ_k, l_k sin θ_k, p_x, p_y) for module angles ``q`` (lists of n, m).

        θ = S q as a running sum (restarted at each base-mounted module). The last result is
        memoized (Newton's last Φ evaluation and the Hessian at the solution share it); the
        returned lists must not be modified.
        """
        key = tuple(q)
        if key == self._ee_key:
            return self._ee_terms
        cos = math.cos
        sin = math.sin
        lengths = self._lengths
        base = self.base
        lc = [0.0] * self.n
        ls = [0.0] * self.n
        th = 0.0
        px = 0.0
        py = 0.0
        for k in range(self.n):
            th = key[k] if base[k] else th + key[k]
            x = lengths[k] * cos(th)
            y = lengths[k] * sin(th)
            lc[k] = x
            ls[k] = y
            px += x
            py += y
        self._ee_key = key
        self._ee_terms = (lc, ls, px, py)
        return self._ee_terms

    def tail_sums(self, ax: float, ay: float, lc: list[float], ls: list[float]) -> list[float]:
        """``Sᵀ v`` with ``v_k = ax l_k cos θ_k + ay l_k sin θ_k``: entry j sums v_k over the
        links k whose angle θ_k contains q_j (k = j and the serial modules after it, up to
        the next base-mounted one)."""
        carries = self._carries
        out = [0.0] * self.n
        acc = 0.0
        for j in range(self.n - 1, -1, -1):
            v = ax * lc[j] + ay * ls[j]
            acc = v + acc if carries[j] else v
            out[j] = acc
        return out

    def tail_hessian(self, ax: float, ay: float, lc: list[float], ls: list[float]
                     ) -> list[list[float]]:
        """``Σ_k v_k S_kᵀ S_k`` (n×n nested list), v as in :meth:`tail_sums`: entry (a, b)
        is the tail sum from max(a, b) when q_a and q_b both enter that link's angle, else 0.
        """
        n = self.n
        base = self.base
        tail = self.tail_sums(ax, ay, lc, ls)
        H: list[list[float]] = []
        for _ in range(n):
            H.append([0.0] * n)
        for a in range(n):
            H[a][a] = tail[a]
            for b in range(a + 1, n):
                if base[b]:
                    break              # q_a no longer enters θ_k for k >= b
                H[a][b] = H[b][a] = tail[b]
        return H

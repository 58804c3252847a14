"""Planar kinematics of a chain of joint modules and the constraint function Φ (eq. 16).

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
:class:`ConstraintFunction` has two equivalent sets of methods: the numpy ones
(:meth:`~ConstraintFunction.phi`, :meth:`~ConstraintFunction.jacobian`,
:meth:`~ConstraintFunction.hessian`, :meth:`~ConstraintFunction.solve_for`), which take and
return arrays, and the ``*_float`` ones, which take a sequence of n floats and return plain
Python floats and lists. A module evaluates Φ for n = 2..3 joints at 1 kHz, where numpy's
per-call overhead (a few µs per operation) is most of the cost; the float paths use
precomputed constants and the ``math`` module instead. Both implement the same formulas;
they agree to round-off (different summation order, ~1e-16 relative).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from hdforce.config import ConstraintParams, RobotParams

FloatArray = NDArray[np.float64]


class PlanarChain:
    """Kinematics of the modules of ``robot`` in their plane.

    Parameters
    ----------
    robot : RobotParams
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

    def __init__(self, robot: RobotParams) -> None:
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


class ConstraintFunction:
    """Φ(q), its gradient J_Φ (eq. 18) and Hessian, in module coordinates.

    Parameters
    ----------
    constraint : ConstraintParams
    robot : RobotParams
    """

    def __init__(self, constraint: ConstraintParams, robot: RobotParams) -> None:
        self.params = constraint
        self.chain = PlanarChain(robot)
        self.n = self.chain.n
        self.joint_index = robot.index(constraint.joint) if constraint.type == "joint_cosine" \
            else -1
        # Plain-float constants of the *_float fast paths. S has 0/1 entries: theta_k is the
        # sum of q_j over the "segment" of modules j <= k since the last base-mounted one, so
        # theta is a running sum and every column sum of S is a tail sum (see _tail_sums).
        self._lengths: list[float] = self.chain.lengths.tolist()
        self._base: list[bool] = [bool(v) or i == 0
                                  for i, v in enumerate(self.chain.base_mounted)]
        #: _carries[j]: module j + 1 exists and rides on link j (serial), so tails carry over
        self._carries: list[bool] = [j + 1 < self.n and not self._base[j + 1]
                                     for j in range(self.n)]
        c = constraint
        self._normal = (float(c.normal[0]), float(c.normal[1]))
        self._point = (float(c.point[0]), float(c.point[1]))
        self._center = (float(c.center[0]), float(c.center[1]))
        self._radius = float(c.radius)
        self._offset = float(c.offset)
        self._coefficient = float(c.coefficient)
        self._ee_key: tuple[float, ...] = ()
        self._ee_terms: tuple[list[float], list[float], float, float] = ([], [], 0.0, 0.0)

    @property
    def active(self) -> bool:
        return self.params.type != "none"

    def phi(self, q: FloatArray) -> float:
        """Φ(q) (m for line and circle; the paper's units for joint_cosine)."""
        c = self.params
        if c.type == "line":
            p = self.chain.end_effector(q)
            return float(np.dot(c.normal, p - np.asarray(c.point)))
        if c.type == "circle":
            p = self.chain.end_effector(q)
            return float(np.linalg.norm(p - np.asarray(c.center)) - c.radius)
        if c.type == "joint_cosine":
            return c.offset + c.coefficient * math.cos(float(q[self.joint_index]))
        return 0.0

    def jacobian(self, q: FloatArray) -> FloatArray:
        """J_Φ = dΦ/dq (n,): τ_c = J_Φᵀ f (eq. 18)."""
        c = self.params
        if c.type == "line":
            return np.asarray(c.normal) @ self.chain.end_effector_jacobian(q)
        if c.type == "circle":
            p = self.chain.end_effector(q)
            d = p - np.asarray(c.center)
            u = d / np.linalg.norm(d)
            return np.asarray(u @ self.chain.end_effector_jacobian(q))
        J = np.zeros(self.n)
        if c.type == "joint_cosine":
            J[self.joint_index] = -c.coefficient * math.sin(float(q[self.joint_index]))
        return J

    def hessian(self, q: FloatArray) -> FloatArray:
        """d²Φ/dq² (n, n)."""
        c = self.params
        if c.type == "line":
            H = self.chain.end_effector_hessians(q)
            return np.asarray(np.tensordot(np.asarray(c.normal), H, axes=1))
        if c.type == "circle":
            p = self.chain.end_effector(q)
            d = p - np.asarray(c.center)
            rho = float(np.linalg.norm(d))
            u = d / rho
            Jp = self.chain.end_effector_jacobian(q)
            H = self.chain.end_effector_hessians(q)
            proj = (np.eye(2) - np.outer(u, u)) / rho
            return np.asarray(Jp.T @ proj @ Jp + np.tensordot(u, H, axes=1))
        H0 = np.zeros((self.n, self.n))
        if c.type == "joint_cosine":
            j = self.joint_index
            H0[j, j] = -c.coefficient * math.cos(float(q[j]))
        return H0

    def solve_for(self, index: int, q: FloatArray, tol: float = 1e-13) -> FloatArray:
        """``q`` with its ``index`` entry changed so that Φ(q) = 0 (Newton from ``q``).

        Raises
        ------
        ValueError
            If the iteration does not converge (the surface is out of reach of that joint).
        """
        x = np.array(q, dtype=float)
        for _ in range(50):
            f = self.phi(x)
            if abs(f) < tol:
                return x
            g = self.jacobian(x)[index]
            if abs(g) < 1e-12:
                break
            x[index] -= f / g
        if abs(self.phi(x)) < 1e-10:
            return x
        raise ValueError(f"cannot put joint {index} on the constraint from q = {list(q)}")

    # ------------------------------------------------------------------ float fast paths
    # Index loops rather than comprehensions and zip: at n = 2..3 their set-up cost is most
    # of the work.

    def _end_effector_terms(self, q: Sequence[float]
                            ) -> tuple[list[float], list[float], float, float]:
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
        base = self._base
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

    def _tail_sums(self, ax: float, ay: float, lc: list[float], ls: list[float]
                   ) -> list[float]:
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

    def _tail_hessian(self, ax: float, ay: float, lc: list[float], ls: list[float]
                      ) -> list[list[float]]:
        """``Σ_k v_k S_kᵀ S_k`` (n×n nested list), v as in :meth:`_tail_sums`: entry (a, b)
        is the tail sum from max(a, b) when q_a and q_b both enter that link's angle, else 0.
        """
        n = self.n
        base = self._base
        tail = self._tail_sums(ax, ay, lc, ls)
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

    def phi_float(self, q: Sequence[float]) -> float:
        """Φ(q) as :meth:`phi`, for ``q`` a sequence of n floats (rad); plain floats."""
        kind = self.params.type
        if kind == "line":
            _, _, px, py = self._end_effector_terms(q)
            nx, ny = self._normal
            return nx * (px - self._point[0]) + ny * (py - self._point[1])
        if kind == "circle":
            _, _, px, py = self._end_effector_terms(q)
            dx = px - self._center[0]
            dy = py - self._center[1]
            return math.sqrt(dx * dx + dy * dy) - self._radius
        if kind == "joint_cosine":
            return self._offset + self._coefficient * math.cos(q[self.joint_index])
        return 0.0

    def phi_jacobian_float(self, q: Sequence[float]) -> tuple[float, list[float]]:
        """(Φ(q), J_Φ(q)) as :meth:`phi` and :meth:`jacobian` (eq. 18), plain floats.

        Parameters
        ----------
        q : sequence of n float
            Module angles (rad).

        Returns
        -------
        phi : float
            Φ (m for line and circle).
        J : list of n float
            dΦ/dq (m/rad for line and circle).
        """
        kind = self.params.type
        if kind == "line" or kind == "circle":
            lc, ls, px, py = self._end_effector_terms(q)
            if kind == "line":
                nx, ny = self._normal
                phi = nx * (px - self._point[0]) + ny * (py - self._point[1])
            else:
                dx = px - self._center[0]
                dy = py - self._center[1]
                rho = math.sqrt(dx * dx + dy * dy)
                phi = rho - self._radius
                nx = dx / rho
                ny = dy / rho
            # dΦ/dθ_k = (nx, ny)·l_k (-sin θ_k, cos θ_k); J_Φ = Sᵀ dΦ/dθ
            return phi, self._tail_sums(ny, -nx, lc, ls)
        J = [0.0] * self.n
        if kind == "joint_cosine":
            j = self.joint_index
            qj = q[j]
            J[j] = -self._coefficient * math.sin(qj)
            return self._offset + self._coefficient * math.cos(qj), J
        return 0.0, J

    def jacobian_float(self, q: Sequence[float]) -> list[float]:
        """J_Φ(q) as :meth:`jacobian` (eq. 18), for ``q`` n floats (rad); a list of n floats."""
        return self.phi_jacobian_float(q)[1]

    def hessian_float(self, q: Sequence[float]) -> list[list[float]]:
        """d²Φ/dq² as :meth:`hessian`, for ``q`` n floats (rad); an n×n nested list."""
        kind = self.params.type
        n = self.n
        if kind == "line":
            # d²p/dq² = -Σ_k l_k (cos θ_k, sin θ_k) S_kᵀ S_k
            lc, ls, _, _ = self._end_effector_terms(q)
            nx, ny = self._normal
            return self._tail_hessian(-nx, -ny, lc, ls)
        if kind == "circle":
            # Jpᵀ (I - u uᵀ) Jp / rho + u · d²p/dq²
            lc, ls, px, py = self._end_effector_terms(q)
            dx = px - self._center[0]
            dy = py - self._center[1]
            rho = math.sqrt(dx * dx + dy * dy)
            ux = dx / rho
            uy = dy / rho
            jx = self._tail_sums(0.0, -1.0, lc, ls)
            jy = self._tail_sums(1.0, 0.0, lc, ls)
            pxx = (1.0 - ux * ux) / rho
            pxy = -ux * uy / rho
            pyy = (1.0 - uy * uy) / rho
            H = self._tail_hessian(-ux, -uy, lc, ls)
            for a in range(n):
                ra_x = jx[a] * pxx + jy[a] * pxy          # row a of Jpᵀ proj
                ra_y = jx[a] * pxy + jy[a] * pyy
                Ha = H[a]
                for b in range(n):
                    Ha[b] += ra_x * jx[b] + ra_y * jy[b]
            return H
        H0 = [[0.0] * n for _ in range(n)]
        if kind == "joint_cosine":
            j = self.joint_index
            H0[j][j] = -self._coefficient * math.cos(q[j])
        return H0

    def hessian_quadratic_float(self, q: Sequence[float], v: Sequence[float]) -> float:
        """``vᵀ (d²Φ/dq²) v`` at ``q`` (n floats each; rad, rad/s → m/s² for line and
        circle) without forming the Hessian: the curvature term of Φ̈ along ``q̇ = v``.

        With ω = S v (the links' angular rates): line ``-Σ_k ω_k² n·l_k(cos θ_k, sin θ_k)``;
        circle ``|ṗ|²/ρ - (u·ṗ)²/ρ - Σ_k ω_k² u·l_k(cos θ_k, sin θ_k)`` with ``ṗ = Jp v``;
        joint_cosine ``-coefficient cos(q_j) v_j²``. Equal to ``v @ hessian(q) @ v`` to
        round-off.
        """
        kind = self.params.type
        if kind == "line" or kind == "circle":
            lc, ls, px, py = self._end_effector_terms(q)
            if kind == "line":
                ux, uy = self._normal
            else:
                dx = px - self._center[0]
                dy = py - self._center[1]
                rho = math.sqrt(dx * dx + dy * dy)
                ux = dx / rho
                uy = dy / rho
            base = self._base
            w = 0.0                    # ω_k, the running sum of v like θ_k of q
            curv = 0.0
            vx = 0.0                   # ṗ = Σ_k ω_k l_k (-sin θ_k, cos θ_k)
            vy = 0.0
            for k in range(self.n):
                w = v[k] if base[k] else w + v[k]
                curv -= w * w * (ux * lc[k] + uy * ls[k])
                vx -= w * ls[k]
                vy += w * lc[k]
            if kind == "circle":
                along = ux * vx + uy * vy
                curv += (vx * vx + vy * vy - along * along) / rho
            return curv
        if kind == "joint_cosine":
            j = self.joint_index
            return -self._coefficient * math.cos(q[j]) * v[j] * v[j]
        return 0.0

    def solve_for_float(self, index: int, q: Sequence[float], tol: float = 1e-13
                        ) -> list[float]:
        """:meth:`solve_for` with plain floats: ``q`` (n floats, rad) with its ``index``
        entry changed so that Φ = 0 (Newton from ``q``); a new list of n floats.

        Same iteration, tolerances and error as :meth:`solve_for`.

        Raises
        ------
        ValueError
            If the iteration does not converge.
        """
        return self.solve_for_jacobian_float(index, q, tol)[0]

    def solve_for_jacobian_float(self, index: int, q: Sequence[float], tol: float = 1e-13
                                 ) -> tuple[list[float], list[float]]:
        """:meth:`solve_for_float` and J_Φ (eq. 18) at the solution, as (x, J) lists of n
        floats (rad, m/rad): Newton evaluates J there anyway.

        Raises
        ------
        ValueError
            If the iteration does not converge.
        """
        x = [float(v) for v in q]
        for _ in range(50):
            f, J = self.phi_jacobian_float(x)
            if abs(f) < tol:
                return x, J
            g = J[index]
            if abs(g) < 1e-12:
                break
            x[index] -= f / g
        f, J = self.phi_jacobian_float(x)
        if abs(f) < 1e-10:
            return x, J
        raise ValueError(f"cannot put joint {index} on the constraint from q = "
                         f"{[float(v) for v in q]}")

    def force_vector(self, q: FloatArray, f: float) -> FloatArray:
        """The Cartesian force (2,) on the end effector (N) whose joint torques are J_Φᵀ f."""
        tau = self.jacobian(q) * f
        Jp = self.chain.end_effector_jacobian(q)
        return np.asarray(np.linalg.lstsq(Jp.T, tau, rcond=None)[0])

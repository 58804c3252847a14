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
"""

from __future__ import annotations

import math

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
        self.S = S
        self.T = np.linalg.solve(S, L)
        self.T_inv = np.linalg.inv(self.T)

    def absolute_angles(self, q: FloatArray) -> FloatArray:
        """Absolute link angles (rad) from module angles ``q`` (n,)."""
        return self.S @ np.asarray(q, dtype=float)

    def module_from_relative(self, r: FloatArray) -> FloatArray:
        """Module angles (or velocities) from relative joint angles ``r`` (n,)."""
        return self.T @ np.asarray(r, dtype=float)

    def relative_from_module(self, q: FloatArray) -> FloatArray:
        """Relative joint angles (or velocities) from module angles ``q`` (n,)."""
        return self.T_inv @ np.asarray(q, dtype=float)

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

    def force_vector(self, q: FloatArray, f: float) -> FloatArray:
        """The Cartesian force (2,) on the end effector (N) whose joint torques are J_Φᵀ f."""
        tau = self.jacobian(q) * f
        Jp = self.chain.end_effector_jacobian(q)
        return np.asarray(np.linalg.lstsq(Jp.T, tau, rcond=None)[0])

"""Rigid-link dynamics of a planar chain of modules in module coordinates (eq. 17), plain numpy.

``M(q) q̈ + C(q, q̇) q̇ + G(q) = u + τ_c`` (friction excluded), with ``q`` the module (link-side
encoder) angles. Each link is a rigid body (mass, center of mass on its axis, inertia about
the center of mass); each module's rotor is a point mass on its joint axis (a serial module's
rotor rides on the previous link, a base module's rotor sits on the base). Rotor spin inertia is
not part of this rigid-link model: the rotor is a separate degree of freedom behind the harmonic
drive.

The controllers use this model with their *nominal* parameters only, to build the local nominal
terms M_i0, G_i0 of eqs. 20-21 (see :mod:`hdforce.control_law`); the simulator never uses it.

Derivation (no symbolic package): the velocity of a point k is ``v_k = J_k q̇`` with ``J_k``
(2, n); its acceleration is ``J_k q̈ + a_k`` where ``a_k`` is the centripetal term. Then
``M = Σ m_k J_kᵀ J_k + Σ I_k S_kᵀ S_k``, ``C q̇ = Σ m_k J_kᵀ a_k`` (the angular velocities are
``S q̇`` with constant ``S``, so rotation adds no velocity product), ``G = -Σ m_k J_kᵀ g``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from hdforce.config import RobotParams
from hdforce.kinematics import PlanarChain

FloatArray = NDArray[np.float64]


class ChainDynamics:
    """M, C q̇ and G of a planar chain in module coordinates.

    In absolute link angles ``theta = S q`` every point mass p contributes to the columns of the
    links it hangs on with lever arms ``r_pa`` (link length, or the center-of-mass distance on
    its own link), and ``u'(θ_a)·u'(θ_b) = cos(θ_a - θ_b)``, so that with the constant matrix
    ``μ_ab = Σ_p m_p r_pa r_pb`` and vector ``γ_a = Σ_p m_p r_pa``:

        M_θ[a, b] = μ_ab cos(θ_a - θ_b) + δ_ab I_a
        (C_θ θ̇)[a] = Σ_b μ_ab sin(θ_a - θ_b) θ̇_b²
        G_θ[a] = -γ_a (g_y cos θ_a - g_x sin θ_a)

    and in module coordinates ``M = Sᵀ M_θ S``, ``C q̇ = Sᵀ C_θ θ̇``, ``G = Sᵀ G_θ``.

    Parameters
    ----------
    robot : RobotParams
        Masses, centers of mass, inertias, lengths, mountings, gravity (m/s², in-plane).
    """

    def __init__(self, robot: RobotParams) -> None:
        self.chain = PlanarChain(robot)
        n = self.n = self.chain.n
        self.gravity = np.array(robot.gravity, dtype=float)
        mods = robot.modules
        L = [m.link.length for m in mods]
        # Point masses: (mass, lever arm per absolute-angle column).
        points: list[tuple[float, list[float]]] = []
        for k, m in enumerate(mods):
            if m.mounting != "base":
                points.append((m.rotor_mass, [L[j] if j < k else 0.0 for j in range(n)]))
            points.append((m.link.mass, [L[j] if j < k else (m.link.com if j == k else 0.0)
                                         for j in range(n)]))
        mu = np.zeros((n, n))
        gam = np.zeros(n)
        for mass, r in points:
            rv = np.array(r)
            mu += mass * np.outer(rv, rv)
            gam += mass * rv
        self.mu = mu
        self.gamma = gam
        self.link_inertia = np.array([m.link.inertia for m in mods])
        # Plain-float copies for the per-step row evaluation.
        self._mu = mu.tolist()
        self._gam = gam.tolist()
        self._I = self.link_inertia.tolist()
        self._S = self.chain.S.tolist()
        self._gx = float(self.gravity[0])
        self._gy = float(self.gravity[1])

    def _theta_terms(self, q: FloatArray, qdot: FloatArray
                     ) -> tuple[FloatArray, FloatArray, FloatArray]:
        S = self.chain.S
        th = S @ np.asarray(q, dtype=float)
        w = S @ np.asarray(qdot, dtype=float)
        d = th[:, None] - th[None, :]
        M_th = self.mu * np.cos(d) + np.diag(self.link_inertia)
        C_th = (self.mu * np.sin(d)) @ (w * w)
        G_th = -self.gamma * (self.gravity[1] * np.cos(th) - self.gravity[0] * np.sin(th))
        return M_th, C_th, G_th

    def mass_matrix(self, q: FloatArray) -> FloatArray:
        """M(q) (n, n), kg·m²."""
        S = self.chain.S
        M_th, _, _ = self._theta_terms(q, np.zeros(self.n))
        return np.asarray(S.T @ M_th @ S)

    def coriolis(self, q: FloatArray, qdot: FloatArray) -> FloatArray:
        """C(q, q̇) q̇ (n,), N·m."""
        _, C_th, _ = self._theta_terms(q, qdot)
        return np.asarray(self.chain.S.T @ C_th)

    def gravity_torque(self, q: FloatArray) -> FloatArray:
        """G(q) (n,), N·m: the torque gravity demands of the joints."""
        _, _, G_th = self._theta_terms(q, np.zeros(self.n))
        return np.asarray(self.chain.S.T @ G_th)

    def inverse_dynamics(self, q: FloatArray, qdot: FloatArray, qddot: FloatArray
                         ) -> FloatArray:
        """M q̈ + C q̇ + G (n,), N·m."""
        out: FloatArray = self.mass_matrix(q) @ np.asarray(qddot, float) \
            + self.coriolis(q, qdot) + self.gravity_torque(q)
        return out

    def row(self, i: int, q: list[float], qdot: list[float], qddot: list[float]
            ) -> tuple[float, float]:
        """Row ``i`` of the dynamics with plain floats (the per-step path of a module).

        Returns
        -------
        (M_ii, rest) : (float, float)
            ``M_ii`` (kg·m²) and ``Σ_{j≠i} M_ij q̈_j + (C q̇)_i + G_i`` (N·m); ``qddot[i]`` is
            ignored.
        """
        n = self.n
        S = self._S
        th = [0.0] * n
        w = [0.0] * n
        for a in range(n):
            Sa = S[a]
            th[a] = sum(Sa[b] * q[b] for b in range(n))
            w[a] = sum(Sa[b] * qdot[b] for b in range(n))
        # (M_θ S)[a, :] times the selection of column i and the other accelerations.
        acc_th = [sum(S[a][b] * qddot[b] for b in range(n) if b != i) for a in range(n)]
        col_i = [S[a][i] for a in range(n)]
        M_ii = 0.0
        rest = 0.0
        mu = self._mu
        for a in range(n):
            if col_i[a] == 0.0:
                continue
            sa = col_i[a]
            ca = math.cos(th[a])
            sna = math.sin(th[a])
            row_m = 0.0
            row_acc = 0.0
            row_c = 0.0
            for b in range(n):
                cb = math.cos(th[b])
                sb = math.sin(th[b])
                cos_ab = ca * cb + sna * sb
                sin_ab = sna * cb - ca * sb
                m_ab = mu[a][b] * cos_ab + (self._I[a] if a == b else 0.0)
                row_m += m_ab * col_i[b]
                row_acc += m_ab * acc_th[b]
                row_c += mu[a][b] * sin_ab * w[b] * w[b]
            g_a = -self._gam[a] * (self._gy * ca - self._gx * sna)
            M_ii += sa * row_m
            rest += sa * (row_acc + row_c + g_a)
        return M_ii, rest

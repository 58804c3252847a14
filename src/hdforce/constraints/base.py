"""What every constraint type is: the :class:`Constraint` protocol and its shared machinery.

A constraint type is one module of :mod:`hdforce.constraints` that defines

* a frozen parameter dataclass (a subclass of :class:`ConstraintParams`, its configuration
  schema) and a ``parse(node, robot)`` function that validates the ``constraint`` section of a
  configuration file into it;
* a class implementing :class:`Constraint` for those parameters: Φ(q) (eq. 16), J_Φ = dΦ/dq
  (eq. 18), the Hessian d²Φ/dq² and its quadratic form (the curvature term of Φ̈), in plain
  floats for the 1 kHz loop and as numpy arrays, and the mechanism the simulator builds to
  hold the end effector on the surface (:class:`Placement`, plain data: no MuJoCo here);
* a :class:`ConstraintType` record that :mod:`hdforce.constraints` lists in its registry.

:class:`ConstraintBase` gives every type the numpy methods (from the float ones: one formula per
type), Newton's ``solve_for`` and the Cartesian force. :class:`EndEffectorConstraint` does the
chain rule for any Φ = g(p) of the end-effector position p, so a surface type only gives g, its
gradient and Hessian in p.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from hdforce.kinematics import PlanarChain, RobotLike

FloatArray = NDArray[np.float64]


class ConfigNode(Protocol):
    """The part of the configuration reader a constraint's ``parse`` uses (one mapping).

    Every method records the key as used; :meth:`finish` rejects unknown keys; :meth:`error`
    makes the one-line :class:`~hdforce.errors.ConfigError` naming the file and dotted key.
    """

    def number(self, name: str, default: Any = ..., *, gt: float | None = None,
               ge: float | None = None, le: float | None = None,
               lt: float | None = None) -> float: ...

    def string(self, name: str, default: Any = ...,
               choices: Sequence[str] | None = None) -> str: ...

    def vector(self, name: str, length: int, default: Any = ...) -> tuple[float, ...]: ...

    def error(self, name: str, problem: str) -> Exception: ...

    def finish(self) -> None: ...


@dataclass(frozen=True)
class ConstraintParams:
    """Base of every constraint type's parameters (the ``constraint`` section of a config).

    The constraint is bilateral (the end effector rides in a frictionless slot) because the
    paper's desired force changes sign (docs/design.md §5).
    """

    #: The ``constraint.type`` key of the configuration file.
    type: ClassVar[str] = ""

    @property
    def active(self) -> bool:
        """True unless the type is ``none`` (free space)."""
        return self.type != "none"


@dataclass(frozen=True)
class SliderBody:
    """One light body of the mechanism that holds the end effector on the surface.

    Attributes
    ----------
    name : str
        Body name; unique in the model.
    parent : str
        ``"world"`` or the name of an earlier body of the same :class:`Placement`.
    pos : (float, float)
        Origin in the parent's frame (m).
    angle : float
        Rotation of the body's frame about z relative to the parent's (rad).
    joint : {"slide_x", "slide_y", "hinge"}
        The body's one degree of freedom: a slide along its frame's x or y axis, or a hinge
        about z at its origin.
    com : (float, float)
        Center of mass in the body's frame (m).
    sites : tuple of (str, (float, float))
        Named points in the body's frame (m), for :attr:`Placement.connects`.
    """

    name: str
    parent: str
    pos: tuple[float, float]
    angle: float
    joint: Literal["slide_x", "slide_y", "hinge"]
    com: tuple[float, float] = (0.0, 0.0)
    sites: tuple[tuple[str, tuple[float, float]], ...] = ()


@dataclass(frozen=True)
class Placement:
    """The simulator's mechanism for a constraint, as plain data.

    Attributes
    ----------
    bodies : tuple of SliderBody
        Light, gravity-compensated bodies, each on one joint (in this order in the state of
        :meth:`Constraint.slider_state`).
    connects : tuple of (str, str)
        Pairs of sites held together (a bilateral point equality); ``"end_effector"`` names
        the site at the end of the arm.
    hold : (int, float) or None
        ``(j, angle)``: module j's angle is held at ``angle`` (rad), e.g. a joint_cosine zero
        set.
    """

    bodies: tuple[SliderBody, ...] = ()
    connects: tuple[tuple[str, str], ...] = ()
    hold: tuple[int, float] | None = None


class Constraint(Protocol):
    """Φ(q) (eq. 16) of one constraint in module coordinates, with everything derived from it.

    ``q`` is the (n,) vector of module angles (rad). Φ is in metres for the surface types
    (line, circle, ellipse), so its multiplier f (τ_c = J_Φᵀ f, eq. 18) is a force in N.
    """

    @property
    def params(self) -> ConstraintParams:
        """The type's parameters (the configuration's ``constraint`` section)."""
        ...

    @property
    def chain(self) -> PlanarChain:
        """The chain's kinematics (the robot Φ was built for)."""
        ...

    @property
    def n(self) -> int:
        """Number of modules."""
        ...

    @property
    def held_joint(self) -> int:
        """The module whose angle alone sets Φ (joint_cosine), -1 when Φ depends on the
        whole chain."""
        ...

    @property
    def active(self) -> bool:
        """False for free space (``none``)."""
        ...

    def held_angle(self, q0: float) -> float:
        """The angle of :attr:`held_joint` on the surface nearest ``q0`` (rad)."""
        ...

    def phi_float(self, q: Sequence[float]) -> float:
        """Φ(q) for ``q`` n floats (rad)."""
        ...

    def phi_jacobian_float(self, q: Sequence[float]) -> tuple[float, list[float]]:
        """(Φ(q), J_Φ(q)) in plain floats (J_Φ a list of n, eq. 18)."""
        ...

    def jacobian_float(self, q: Sequence[float]) -> list[float]:
        """J_Φ(q), a list of n floats."""
        ...

    def hessian_float(self, q: Sequence[float]) -> list[list[float]]:
        """d²Φ/dq² (n×n nested list)."""
        ...

    def hessian_quadratic_float(self, q: Sequence[float], v: Sequence[float]) -> float:
        """``vᵀ (d²Φ/dq²) v`` at ``q`` without forming the Hessian."""
        ...

    def phi(self, q: FloatArray) -> float:
        """Φ(q) for an (n,) array."""
        ...

    def jacobian(self, q: FloatArray) -> FloatArray:
        """J_Φ(q) (n,)."""
        ...

    def hessian(self, q: FloatArray) -> FloatArray:
        """d²Φ/dq² (n, n)."""
        ...

    def solve_for(self, index: int, q: FloatArray, tol: float = 1e-13) -> FloatArray:
        """``q`` with its ``index`` entry changed so that Φ = 0 (Newton)."""
        ...

    def solve_for_float(self, index: int, q: Sequence[float], tol: float = 1e-13
                        ) -> list[float]:
        """:meth:`solve_for` in plain floats."""
        ...

    def solve_for_jacobian_float(self, index: int, q: Sequence[float], tol: float = 1e-13
                                 ) -> tuple[list[float], list[float]]:
        """:meth:`solve_for_float` and J_Φ at the solution."""
        ...

    def force_vector(self, q: FloatArray, f: float) -> FloatArray:
        """The Cartesian force (2,) on the end effector (N) whose joint torques are J_Φᵀ f."""
        ...

    def placement(self, q0: Sequence[float]) -> Placement:
        """The simulator's mechanism, for the initial module angles ``q0`` (rad)."""
        ...

    def slider_state(self, q: Sequence[float], qdot: Sequence[float]
                     ) -> tuple[list[float], list[float]]:
        """Positions and velocities of the :meth:`placement` bodies' joints (rad or m, and per
        second) that put the mechanism on the arm at module angles ``q`` and rates ``qdot``."""
        ...


@dataclass(frozen=True)
class ConstraintType:
    """One registry entry: a type's name, parameters, parser and implementation."""

    name: str
    params: type[ConstraintParams]
    parse: Callable[[ConfigNode, RobotLike], ConstraintParams]
    build: Callable[[Any, RobotLike], Constraint]


class ConstraintBase:
    """Shared part of every constraint: numpy methods from the float ones, Newton, force.

    Subclasses set :attr:`params` and implement :meth:`phi_jacobian_float`,
    :meth:`hessian_float`, :meth:`hessian_quadratic_float`, :meth:`placement` and
    :meth:`slider_state` (and :meth:`held_angle` when :attr:`held_joint` >= 0).
    """

    held_joint = -1

    def __init__(self, params: ConstraintParams, robot: RobotLike) -> None:
        self.params = params
        self.chain = PlanarChain(robot)
        self.n = self.chain.n

    @property
    def active(self) -> bool:
        return self.params.active

    def held_angle(self, q0: float) -> float:
        raise ValueError(f"a {self.params.type} constraint holds no single joint")

    # ------------------------------------------------------------------ the type's part
    def phi_jacobian_float(self, q: Sequence[float]) -> tuple[float, list[float]]:
        raise NotImplementedError

    def hessian_float(self, q: Sequence[float]) -> list[list[float]]:
        raise NotImplementedError

    def hessian_quadratic_float(self, q: Sequence[float], v: Sequence[float]) -> float:
        raise NotImplementedError

    def placement(self, q0: Sequence[float]) -> Placement:
        raise NotImplementedError

    def slider_state(self, q: Sequence[float], qdot: Sequence[float]
                     ) -> tuple[list[float], list[float]]:
        raise NotImplementedError

    # ------------------------------------------------------------------ derived
    def phi_float(self, q: Sequence[float]) -> float:
        return self.phi_jacobian_float(q)[0]

    def jacobian_float(self, q: Sequence[float]) -> list[float]:
        return self.phi_jacobian_float(q)[1]

    def phi(self, q: FloatArray) -> float:
        return float(self.phi_float(np.asarray(q, dtype=float).tolist()))

    def jacobian(self, q: FloatArray) -> FloatArray:
        return np.array(self.jacobian_float(np.asarray(q, dtype=float).tolist()))

    def hessian(self, q: FloatArray) -> FloatArray:
        return np.array(self.hessian_float(np.asarray(q, dtype=float).tolist()))

    def solve_for(self, index: int, q: FloatArray, tol: float = 1e-13) -> FloatArray:
        """``q`` with its ``index`` entry changed so that Φ(q) = 0 (Newton from ``q``).

        Raises
        ------
        ValueError
            If the iteration does not converge (the surface is out of reach of that joint).
        """
        return np.array(self.solve_for_float(index, np.asarray(q, dtype=float).tolist(), tol))

    def solve_for_float(self, index: int, q: Sequence[float], tol: float = 1e-13
                        ) -> list[float]:
        """:meth:`solve_for` with plain floats; a new list of n floats.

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


class EndEffectorConstraint(ConstraintBase):
    """Φ(q) = g(p(q)) for a function g of the end-effector position p (m).

    Subclasses give :meth:`surface` (g and ∇g) and :meth:`surface_hessian` (∇²g), both at a
    point (p_x, p_y), and the mechanism. With Jp = dp/dq and ω = S q̇ the links' rates:

    * J_Φ = ∇gᵀ Jp;
    * d²Φ/dq² = Jpᵀ ∇²g Jp + Σ_k ∇g·d²p/dθ_k² S_kᵀ S_k, d²p/dθ_k² = -l_k (cos θ_k, sin θ_k);
    * q̇ᵀ (d²Φ/dq²) q̇ = ṗᵀ ∇²g ṗ - Σ_k ω_k² ∇g·l_k (cos θ_k, sin θ_k), ṗ = Jp q̇.
    """

    def surface(self, px: float, py: float) -> tuple[float, float, float]:
        """(g, ∂g/∂x, ∂g/∂y) at the point (px, py) (m)."""
        raise NotImplementedError

    def surface_hessian(self, px: float, py: float) -> tuple[float, float, float]:
        """(∂²g/∂x², ∂²g/∂x∂y, ∂²g/∂y²) at the point (px, py) (1/m)."""
        raise NotImplementedError

    def phi_float(self, q: Sequence[float]) -> float:
        _, _, px, py = self.chain.terms_float(q)
        return self.surface(px, py)[0]

    def phi_jacobian_float(self, q: Sequence[float]) -> tuple[float, list[float]]:
        lc, ls, px, py = self.chain.terms_float(q)
        g, gx, gy = self.surface(px, py)
        # dΦ/dθ_k = ∇g · l_k (-sin θ_k, cos θ_k); J_Φ = Sᵀ dΦ/dθ
        return g, self.chain.tail_sums(gy, -gx, lc, ls)

    def hessian_float(self, q: Sequence[float]) -> list[list[float]]:
        chain = self.chain
        lc, ls, px, py = chain.terms_float(q)
        _, gx, gy = self.surface(px, py)
        gxx, gxy, gyy = self.surface_hessian(px, py)
        H = chain.tail_hessian(-gx, -gy, lc, ls)
        if gxx == 0.0 and gxy == 0.0 and gyy == 0.0:
            return H
        jx = chain.tail_sums(0.0, -1.0, lc, ls)          # dp_x/dq
        jy = chain.tail_sums(1.0, 0.0, lc, ls)           # dp_y/dq
        n = self.n
        for a in range(n):
            ra_x = jx[a] * gxx + jy[a] * gxy              # row a of Jpᵀ ∇²g
            ra_y = jx[a] * gxy + jy[a] * gyy
            Ha = H[a]
            for b in range(n):
                Ha[b] += ra_x * jx[b] + ra_y * jy[b]
        return H

    def hessian_quadratic_float(self, q: Sequence[float], v: Sequence[float]) -> float:
        lc, ls, px, py = self.chain.terms_float(q)
        _, gx, gy = self.surface(px, py)
        base = self.chain.base
        w = 0.0                    # ω_k, the running sum of v like θ_k of q
        curv = 0.0
        vx = 0.0                   # ṗ = Σ_k ω_k l_k (-sin θ_k, cos θ_k)
        vy = 0.0
        for k in range(self.n):
            w = v[k] if base[k] else w + v[k]
            curv -= w * w * (gx * lc[k] + gy * ls[k])
            vx -= w * ls[k]
            vy += w * lc[k]
        gxx, gxy, gyy = self.surface_hessian(px, py)
        return curv + gxx * vx * vx + 2.0 * gxy * vx * vy + gyy * vy * vy

    def end_effector_state(self, q: Sequence[float], qdot: Sequence[float]
                           ) -> tuple[tuple[float, float], tuple[float, float]]:
        """End-effector position p (m) and velocity ṗ (m/s) at ``q``, ``qdot``."""
        qa = np.asarray(q, dtype=float)
        p = self.chain.end_effector(qa)
        v = self.chain.end_effector_jacobian(qa) @ np.asarray(qdot, dtype=float)
        return (float(p[0]), float(p[1])), (float(v[0]), float(v[1]))

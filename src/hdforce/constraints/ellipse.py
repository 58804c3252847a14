"""``ellipse``: the end effector on an elliptic (curved) workpiece.

With p' = Rᵀ(p - center) the end-effector position in the ellipse's frame (R the rotation by
``angle``) and (a, b) = ``semi_axes``:

    Φ = (a / 2) ((p'_x / a)² + (p'_y / b)² - 1)        (m)

a quadratic, so ∇²Φ is constant (a R diag(1/a², 1/b²) Rᵀ). |∇Φ| = 1 at the ends of the first
axis (p' = (±a, 0)), where f is the normal force (N); elsewhere the normal force is f |∇Φ|.

The simulator holds the end effector with a trammel of Archimedes (plain joints only): a rod
whose point A slides on the ellipse's first axis and whose point B, a - b from A, slides on the
second; the rod's point P at b from A on the other side traces the ellipse,
P = (a cos t, b sin t) for the rod angle t. The roles of the axes are swapped when b > a.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from hdforce.constraints.base import (
    ConfigNode,
    ConstraintParams,
    ConstraintType,
    EndEffectorConstraint,
    Placement,
    SliderBody,
)
from hdforce.kinematics import RobotLike


@dataclass(frozen=True)
class EllipseParams(ConstraintParams):
    """Center (m), semi-axes (a, b) (m, along the rotated x and y axes) and ``angle`` (rad)."""

    type = "ellipse"
    center: tuple[float, float] = (0.0, 0.0)
    semi_axes: tuple[float, float] = (1.0, 1.0)
    angle: float = 0.0


def parse(n: ConfigNode, robot: RobotLike) -> EllipseParams:
    """``constraint: {type: ellipse, center: [x, y], semi_axes: [a, b], angle: rad}``."""
    center = n.vector("center", 2)
    axes = n.vector("semi_axes", 2)
    if min(axes) <= 0.0:
        raise n.error("semi_axes", f"must both be > 0, got {list(axes)}")
    angle = n.number("angle", 0.0)
    n.finish()
    return EllipseParams(center=(center[0], center[1]), semi_axes=(axes[0], axes[1]),
                         angle=angle)


class EllipseConstraint(EndEffectorConstraint):
    """Φ = (a/2)((p'_x/a)² + (p'_y/b)² - 1), p' = Rᵀ(p - center) (m)."""

    params: EllipseParams

    def __init__(self, params: EllipseParams, robot: RobotLike) -> None:
        super().__init__(params, robot)
        self._cx, self._cy = float(params.center[0]), float(params.center[1])
        self._a, self._b = float(params.semi_axes[0]), float(params.semi_axes[1])
        self._c, self._s = math.cos(params.angle), math.sin(params.angle)
        ka = 1.0 / self._a                     # ∇²Φ in the ellipse frame: diag(ka, kb)
        kb = self._a / (self._b * self._b)
        c, s = self._c, self._s
        self._hess = (ka * c * c + kb * s * s, (ka - kb) * c * s, ka * s * s + kb * c * c)
        self._ka, self._kb = ka, kb

    def _local(self, px: float, py: float) -> tuple[float, float]:
        dx = px - self._cx
        dy = py - self._cy
        return self._c * dx + self._s * dy, -self._s * dx + self._c * dy

    def surface(self, px: float, py: float) -> tuple[float, float, float]:
        x, y = self._local(px, py)
        g = 0.5 * (self._ka * x * x + self._kb * y * y - self._a)
        gx_l = self._ka * x
        gy_l = self._kb * y
        return g, self._c * gx_l - self._s * gy_l, self._s * gx_l + self._c * gy_l

    def surface_hessian(self, px: float, py: float) -> tuple[float, float, float]:
        return self._hess

    def _trammel(self) -> tuple[float, float, float]:
        """(long, short, frame angle): the trammel runs along the longer axis."""
        a, b, angle = self._a, self._b, self.params.angle
        if b > a:
            return b, a, angle + 0.5 * math.pi
        return a, b, angle

    def placement(self, q0: Sequence[float]) -> Placement:
        a, b, angle = self._trammel()
        c = (self._cx, self._cy)
        along = SliderBody(name="trammel_a", parent="world", pos=c, angle=angle,
                           joint="slide_x")
        rod = SliderBody(name="slider", parent="trammel_a", pos=(0.0, 0.0), angle=0.0,
                         joint="hinge",
                         sites=(("slider", (b, 0.0)), ("trammel_rod_b", (b - a, 0.0))))
        across = SliderBody(name="trammel_b", parent="world", pos=c, angle=angle,
                            joint="slide_y", sites=(("trammel_b", (0.0, 0.0)),))
        return Placement(bodies=(along, rod, across),
                         connects=(("end_effector", "slider"), ("trammel_rod_b", "trammel_b")))

    def slider_state(self, q: Sequence[float], qdot: Sequence[float]
                     ) -> tuple[list[float], list[float]]:
        a, b, angle = self._trammel()
        (px, py), (vx, vy) = self.end_effector_state(q, qdot)
        co, si = math.cos(angle), math.sin(angle)
        dx, dy = px - self._cx, py - self._cy
        x, y = co * dx + si * dy, -si * dx + co * dy
        ux, uy = co * vx + si * vy, -si * vx + co * vy
        t = math.atan2(y / b, x / a)
        # ṗ' = (-a sin t, b cos t) ṫ, least squares for ṫ
        tx, ty = -a * math.sin(t), b * math.cos(t)
        tdot = (ux * tx + uy * ty) / (tx * tx + ty * ty)
        d = a - b
        return ([d * math.cos(t), t, -d * math.sin(t)],
                [-d * math.sin(t) * tdot, tdot, -d * math.cos(t) * tdot])


TYPE = ConstraintType(name="ellipse", params=EllipseParams, parse=parse,
                      build=EllipseConstraint)

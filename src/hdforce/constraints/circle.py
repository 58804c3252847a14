"""``circle``: Φ = |p - center| - radius, the end effector on a circular workpiece.

f is the radial force (N). The simulator holds the end effector on a light slider at the end of
a hinged arm of the circle's radius about its center.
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
class CircleParams(ConstraintParams):
    """Center (m) and radius (m)."""

    type = "circle"
    center: tuple[float, float] = (0.0, 0.0)
    radius: float = 1.0


def parse(n: ConfigNode, robot: RobotLike) -> CircleParams:
    """``constraint: {type: circle, center: [x, y], radius: r}``."""
    center = n.vector("center", 2)
    radius = n.number("radius", gt=0)
    n.finish()
    return CircleParams(center=(center[0], center[1]), radius=radius)


class CircleConstraint(EndEffectorConstraint):
    """Φ = |p - center| - radius (m); ∇g = u, the outward unit vector, ∇²g = (I - u uᵀ)/ρ."""

    params: CircleParams

    def __init__(self, params: CircleParams, robot: RobotLike) -> None:
        super().__init__(params, robot)
        self._cx, self._cy = float(params.center[0]), float(params.center[1])
        self._radius = float(params.radius)

    def surface(self, px: float, py: float) -> tuple[float, float, float]:
        dx = px - self._cx
        dy = py - self._cy
        rho = math.sqrt(dx * dx + dy * dy)
        return rho - self._radius, dx / rho, dy / rho

    def surface_hessian(self, px: float, py: float) -> tuple[float, float, float]:
        dx = px - self._cx
        dy = py - self._cy
        rho = math.sqrt(dx * dx + dy * dy)
        ux = dx / rho
        uy = dy / rho
        return (1.0 - ux * ux) / rho, -ux * uy / rho, (1.0 - uy * uy) / rho

    def placement(self, q0: Sequence[float]) -> Placement:
        r = self._radius
        arm = SliderBody(name="slider", parent="world", pos=(self._cx, self._cy), angle=0.0,
                         joint="hinge", com=(r, 0.0), sites=(("slider", (r, 0.0)),))
        return Placement(bodies=(arm,), connects=(("end_effector", "slider"),))

    def slider_state(self, q: Sequence[float], qdot: Sequence[float]
                     ) -> tuple[list[float], list[float]]:
        (px, py), (vx, vy) = self.end_effector_state(q, qdot)
        dx = px - self._cx
        dy = py - self._cy
        return [math.atan2(dy, dx)], [(dx * vy - dy * vx) / (dx * dx + dy * dy)]


TYPE = ConstraintType(name="circle", params=CircleParams, parse=parse, build=CircleConstraint)

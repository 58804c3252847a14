"""``line``: Φ = n·(p - point), the end effector on a straight wall (the paper's eq. 74).

``normal`` is normalized at load; f is the normal force (N) along it. The simulator holds the
end effector on a light slider on a slide joint along the line.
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
class LineParams(ConstraintParams):
    """A point on the line (m) and its unit normal."""

    type = "line"
    point: tuple[float, float] = (0.0, 0.0)
    normal: tuple[float, float] = (1.0, 0.0)


def parse(n: ConfigNode, robot: RobotLike) -> LineParams:
    """``constraint: {type: line, point: [x, y], normal: [nx, ny]}``."""
    normal = n.vector("normal", 2)
    norm = math.hypot(*normal)
    if norm < 1e-12:
        raise n.error("normal", "must not be zero")
    point = n.vector("point", 2)
    n.finish()
    return LineParams(point=(point[0], point[1]), normal=(normal[0] / norm, normal[1] / norm))


class LineConstraint(EndEffectorConstraint):
    """Φ = n·(p - point) (m)."""

    params: LineParams

    def __init__(self, params: LineParams, robot: RobotLike) -> None:
        super().__init__(params, robot)
        self._nx, self._ny = float(params.normal[0]), float(params.normal[1])
        self._px, self._py = float(params.point[0]), float(params.point[1])

    def surface(self, px: float, py: float) -> tuple[float, float, float]:
        nx, ny = self._nx, self._ny
        return nx * (px - self._px) + ny * (py - self._py), nx, ny

    def surface_hessian(self, px: float, py: float) -> tuple[float, float, float]:
        return 0.0, 0.0, 0.0

    def placement(self, q0: Sequence[float]) -> Placement:
        # the slide axis is the tangent t = (-n_y, n_x): the body's x axis
        slider = SliderBody(name="slider", parent="world", pos=(self._px, self._py),
                            angle=math.atan2(self._nx, -self._ny), joint="slide_x",
                            sites=(("slider", (0.0, 0.0)),))
        return Placement(bodies=(slider,), connects=(("end_effector", "slider"),))

    def slider_state(self, q: Sequence[float], qdot: Sequence[float]
                     ) -> tuple[list[float], list[float]]:
        (px, py), (vx, vy) = self.end_effector_state(q, qdot)
        tx, ty = -self._ny, self._nx
        return [tx * (px - self._px) + ty * (py - self._py)], [tx * vx + ty * vy]


TYPE = ConstraintType(name="line", params=LineParams, parse=parse, build=LineConstraint)

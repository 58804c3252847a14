"""``none``: free space (Φ ≡ 0); the free-space baseline run of eq. 15."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from hdforce.constraints.base import (
    ConfigNode,
    ConstraintBase,
    ConstraintParams,
    ConstraintType,
    Placement,
)
from hdforce.kinematics import RobotLike


@dataclass(frozen=True)
class NoneParams(ConstraintParams):
    """No parameters."""

    type = "none"


def parse(n: ConfigNode, robot: RobotLike) -> NoneParams:
    """``constraint: {type: none}``."""
    n.finish()
    return NoneParams()


class NoConstraint(ConstraintBase):
    """Φ ≡ 0: every derivative is zero and the simulator builds nothing."""

    params: NoneParams

    def phi_jacobian_float(self, q: Sequence[float]) -> tuple[float, list[float]]:
        return 0.0, [0.0] * self.n

    def hessian_float(self, q: Sequence[float]) -> list[list[float]]:
        return [[0.0] * self.n for _ in range(self.n)]

    def hessian_quadratic_float(self, q: Sequence[float], v: Sequence[float]) -> float:
        return 0.0

    def placement(self, q0: Sequence[float]) -> Placement:
        return Placement()

    def slider_state(self, q: Sequence[float], qdot: Sequence[float]
                     ) -> tuple[list[float], list[float]]:
        return [], []


TYPE = ConstraintType(name="none", params=NoneParams, parse=parse, build=NoConstraint)

"""``joint_cosine``: Φ = offset + coefficient·cos(q_joint) on one module's link-side angle.

The paper's configuration b: l1 + l2 cos q2 - 1.5. Its zero set is a fixed angle of that joint,
which the simulator holds with a joint equality; f is the multiplier of this Φ (N when Φ is in
metres).
"""

from __future__ import annotations

import math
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
class JointCosineParams(ConstraintParams):
    """The module (``joint``) and the constants of Φ (its units)."""

    type = "joint_cosine"
    joint: str = ""
    offset: float = 0.0
    coefficient: float = 1.0


def parse(n: ConfigNode, robot: RobotLike) -> JointCosineParams:
    """``constraint: {type: joint_cosine, joint: name, offset: a, coefficient: b}``."""
    joint = n.string("joint")
    if joint not in robot.names:
        raise n.error("joint", f"unknown joint {joint!r}; known: {', '.join(robot.names)}")
    offset = n.number("offset")
    coefficient = n.number("coefficient")
    if coefficient == 0.0 or abs(offset / coefficient) >= 1.0:
        raise n.error("coefficient", "offset + coefficient*cos(q) = 0 has no regular "
                                     "solution (need |offset/coefficient| < 1)")
    if robot.modules[robot.index(joint)].mounting == "base" and robot.index(joint) > 1:
        raise n.error("joint", "a joint_cosine constraint on a base-mounted module is "
                               "supported for the first two modules only")
    n.finish()
    return JointCosineParams(joint=joint, offset=offset, coefficient=coefficient)


class JointCosineConstraint(ConstraintBase):
    """Φ = offset + coefficient·cos(q_j); J_Φ and the Hessian have entries at j only."""

    params: JointCosineParams

    def __init__(self, params: JointCosineParams, robot: RobotLike) -> None:
        super().__init__(params, robot)
        self.held_joint = robot.index(params.joint)
        self._offset = float(params.offset)
        self._coefficient = float(params.coefficient)

    def held_angle(self, q0: float) -> float:
        """The root of ``offset + coefficient cos q`` nearest ``q0`` (rad)."""
        base = math.acos(-self._offset / self._coefficient)
        cands = []
        for r in (base, -base):
            k = round((q0 - r) / (2.0 * math.pi))
            cands.append(r + 2.0 * math.pi * k)
        return min(cands, key=lambda c: abs(c - q0))

    def phi_float(self, q: Sequence[float]) -> float:
        return self._offset + self._coefficient * math.cos(q[self.held_joint])

    def phi_jacobian_float(self, q: Sequence[float]) -> tuple[float, list[float]]:
        j = self.held_joint
        qj = q[j]
        J = [0.0] * self.n
        J[j] = -self._coefficient * math.sin(qj)
        return self._offset + self._coefficient * math.cos(qj), J

    def hessian_float(self, q: Sequence[float]) -> list[list[float]]:
        j = self.held_joint
        H = [[0.0] * self.n for _ in range(self.n)]
        H[j][j] = -self._coefficient * math.cos(q[j])
        return H

    def hessian_quadratic_float(self, q: Sequence[float], v: Sequence[float]) -> float:
        j = self.held_joint
        return -self._coefficient * math.cos(q[j]) * v[j] * v[j]

    def placement(self, q0: Sequence[float]) -> Placement:
        return Placement(hold=(self.held_joint, self.held_angle(float(q0[self.held_joint]))))

    def slider_state(self, q: Sequence[float], qdot: Sequence[float]
                     ) -> tuple[list[float], list[float]]:
        return [], []


TYPE = ConstraintType(name="joint_cosine", params=JointCosineParams, parse=parse,
                      build=JointCosineConstraint)

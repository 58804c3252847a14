"""Constraint surfaces Φ(q) = 0 (eq. 16): one module per type and the registry.

Adding a type means adding one module that defines its parameters, parser, implementation of
:class:`~hdforce.constraints.base.Constraint` and a ``TYPE`` record, and listing that record in
:data:`REGISTRY` below. Nothing else in hdforce or hdforce_sim names a constraint type: the
configuration parser, the references, the control law and the simulator's model builder go
through :func:`parse_constraint` and :func:`make_constraint`.
"""

from __future__ import annotations

from hdforce.constraints import circle, ellipse, joint_cosine, line, none
from hdforce.constraints.base import (
    ConfigNode,
    Constraint,
    ConstraintParams,
    ConstraintType,
    Placement,
    SliderBody,
)
from hdforce.kinematics import RobotLike

__all__ = [
    "REGISTRY",
    "ConfigNode",
    "Constraint",
    "ConstraintParams",
    "ConstraintType",
    "Placement",
    "SliderBody",
    "make_constraint",
    "parse_constraint",
]

#: Every constraint type by its ``constraint.type`` name.
REGISTRY: dict[str, ConstraintType] = {
    t.name: t for t in (line.TYPE, circle.TYPE, ellipse.TYPE, joint_cosine.TYPE, none.TYPE)
}


def parse_constraint(node: ConfigNode, robot: RobotLike) -> ConstraintParams:
    """Validate a configuration's ``constraint`` mapping into its type's parameters.

    Raises
    ------
    ConfigError
        One line naming the file and key (unknown type, missing or bad key, unknown key).
    """
    kind = node.string("type", choices=tuple(REGISTRY))
    return REGISTRY[kind].parse(node, robot)


def make_constraint(params: ConstraintParams, robot: RobotLike) -> Constraint:
    """The :class:`~hdforce.constraints.base.Constraint` of ``params`` on ``robot``'s chain."""
    try:
        kind = REGISTRY[params.type]
    except KeyError:
        raise ValueError(f"unknown constraint type {params.type!r}; known: "
                         f"{', '.join(REGISTRY)}") from None
    return kind.build(params, robot)

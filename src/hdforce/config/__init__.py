"""The one configuration schema of hdforce, validated at load (pydantic v2).

A configuration file (YAML) describes a robot as a chain of joint modules, the constraint
surface its end effector is held on, the task (per-module position references and the desired
constraint force), the simulation settings and the controller settings. ``load_config`` reads
and validates everything and raises :class:`~hdforce.errors.ConfigError` whose one-line message
names the file, the dotted key and the problem.

Conventions (all SI units):

* The arm moves in a vertical plane with axes x (right) and y (up); every hinge axis is z.
* A module's *link-side angle* ``q_i`` (rad) is what its link-side encoder reads. For a
  ``serial`` module it is the angle of its link relative to the previous link; for a ``base``
  module (base-mounted drive through a parallelogram or belt, docs/design.md §5) it is the
  absolute angle of its link from the x axis.
* A module's *motor-side angle* ``theta_m`` (rad) is the rotor angle before the gear. The
  harmonic-drive deflection (link side) is ``theta_m / gear_ratio - q_i`` (eq. 5 with the sign
  of eq. 4 folded into the motor encoder's direction).
* ``plant`` holds the true parameters the simulator uses; ``nominal`` holds per-module
  overrides that give the parameters controllers are told. Without ``nominal`` the controllers
  are told the true parameters.

The package: :mod:`~hdforce.config.robot`, :mod:`~hdforce.config.sections` and
:mod:`~hdforce.config.controller` hold the parameter dataclasses, which are also the schema
(each default written once, in its dataclass); :mod:`~hdforce.config.core` validates a file
against them and runs the checks across sections; :mod:`~hdforce.config.schema` exports the
JSON Schema (``docs/config.schema.json``). The constraint section's schema lives with each
constraint type in :mod:`hdforce.constraints`.
"""

from hdforce.config._node import read_yaml
from hdforce.config.controller import (
    ControllerParams,
    EstimatorParams,
    ForceLoopParams,
    RbfNetParams,
    RbfParams,
    SynthesisParams,
    TransmissionLoopParams,
    VelocityObserverParams,
)
from hdforce.config.core import Config, load_config, parse_config
from hdforce.config.robot import (
    MAX_KINEMATIC_HARMONICS,
    CatalogStiffness,
    DriveFrictionParams,
    EncoderParams,
    FrictionParams,
    HarmonicDriveParams,
    HysteresisParams,
    KinematicHarmonic,
    LinkParams,
    ModuleParams,
    Mounting,
    RobotParams,
    TransmissionParams,
)
from hdforce.config.sections import InitialState, Signal, SimulationParams, TaskParams
from hdforce.constraints import ConstraintParams
from hdforce.errors import ConfigError

__all__ = [
    "MAX_KINEMATIC_HARMONICS",
    "CatalogStiffness",
    "Config",
    "ConfigError",
    "ConstraintParams",
    "ControllerParams",
    "DriveFrictionParams",
    "EncoderParams",
    "EstimatorParams",
    "ForceLoopParams",
    "FrictionParams",
    "HarmonicDriveParams",
    "HysteresisParams",
    "InitialState",
    "KinematicHarmonic",
    "LinkParams",
    "ModuleParams",
    "Mounting",
    "RbfNetParams",
    "RbfParams",
    "RobotParams",
    "Signal",
    "SimulationParams",
    "SynthesisParams",
    "TaskParams",
    "TransmissionLoopParams",
    "TransmissionParams",
    "VelocityObserverParams",
    "load_config",
    "parse_config",
    "read_yaml",
]

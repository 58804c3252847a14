"""The task, initial-state and simulation schema (see :mod:`hdforce.config.robot`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, Literal

from annotated_types import Ge, Gt, Le
from pydantic import ConfigDict

from hdforce.config._schema import FORBID, INT, MAP, NUM, STR, Number


@dataclass(frozen=True)
class Signal:
    """A scalar function of time.

    ``sinusoid``: value = offset + cos·cos(omega t) + sin·sin(omega t).
    ``constant``: value = offset.
    ``on_constraint`` (position references only): the value that puts the arm on the
    constraint surface given the other modules' references (the paper's eq. 76).
    """

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    type: Annotated[Literal["sinusoid", "constant", "on_constraint"], STR]
    offset: Number = 0.0
    cos: Number = 0.0
    sin: Number = 0.0
    omega: Number = 1.0


@dataclass(frozen=True)
class TaskParams:
    """Per-module position references and the desired constraint force f_d.

    Attributes
    ----------
    references : dict name -> Signal
        q_d of each module (rad, link-side angle).
    force : Signal
        f_d (N), eqs. 77 and 80.
    smooth_start : float
        Duration (s) of a quintic blend from the initial state onto the task; 0 for none.
    """

    references: dict[str, Signal]
    force: Signal
    smooth_start: float


@dataclass(frozen=True)
class InitialState:
    """Initial link-side angles and velocities per module (rad, rad/s).

    Every module needs an angle; a velocity left out is 0 (filled in at load).
    """

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    q: Annotated[dict[str, Number], MAP]
    qdot: Annotated[dict[str, Number], MAP] = field(default_factory=dict)


@dataclass(frozen=True)
class SimulationParams:
    """Simulation settings.

    Attributes
    ----------
    physics_dt : float
        Integrator step (s).
    control_period : float
        Period of encoder samples and commands (s); a multiple of ``physics_dt``.
    seed : int
        Seed of the encoder noise.
    command_timeout : float
        Wall-clock time (s) after which a missing command puts its module into the safe state.
    """

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    physics_dt: Annotated[float, Gt(0), Le(0.01), NUM] = 0.0005
    control_period: Annotated[float, Gt(0), Le(0.1), NUM] = 0.001
    seed: Annotated[int, Ge(0), INT] = 0
    command_timeout: Annotated[float, Gt(0), NUM] = 1.0

    @property
    def substeps(self) -> int:
        return round(self.control_period / self.physics_dt)




@dataclass(frozen=True)
class ConstantSignal:
    """``type: constant``: the file's form of a constant :class:`Signal` (``value``)."""

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    type: Literal["constant"]
    value: Number


@dataclass(frozen=True)
class OnConstraintSignal:
    """``type: on_constraint``: no other key."""

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    type: Literal["on_constraint"]


@dataclass(frozen=True)
class TaskSection:
    """The ``task`` section as written; each signal is validated by its ``type``."""

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    references: Annotated[dict[str, Any], MAP]
    force: Annotated[dict[str, Any], MAP]
    smooth_start: Annotated[float, Ge(0), NUM] = 0.0

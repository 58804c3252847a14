"""The one configuration schema of hdforce, validated at load.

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
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import yaml

from hdforce.constraints import ConstraintParams, parse_constraint
from hdforce.errors import ConfigError

_MISSING = object()


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads ``1.0e4`` and ``1e-5`` as floats (YAML 1.2), not strings."""


_Loader.add_implicit_resolver(  # type: ignore[no-untyped-call]
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                |\.[0-9_]+(?:[eE][-+][0-9]+)?
                |[-+]?\.(?:inf|Inf|INF)
                |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."),
)


def read_yaml(text: str) -> Any:
    """Parse YAML text with floats read as in YAML 1.2 (``1e4`` is a number)."""
    return yaml.load(text, Loader=_Loader)


class _Node:
    """A mapping from the YAML file with its dotted path, for precise error messages."""

    def __init__(self, data: Any, key: str, file: str) -> None:
        self.key = key
        self.file = file
        if not isinstance(data, Mapping):
            raise ConfigError(file, key or "<top>", f"must be a mapping, got {_kind(data)}")
        self.data: Mapping[str, Any] = data
        self.used: set[str] = set()

    def _sub(self, name: str) -> str:
        return f"{self.key}.{name}" if self.key else name

    def error(self, name: str, problem: str) -> ConfigError:
        return ConfigError(self.file, self._sub(name), problem)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        self.used.add(name)
        if name not in self.data:
            if default is _MISSING:
                raise self.error(name, "is required")
            return default
        return self.data[name]

    def node(self, name: str, default: Any = _MISSING) -> _Node:
        value = self.raw(name, default)
        return _Node(value, self._sub(name), self.file)

    def number(
        self,
        name: str,
        default: Any = _MISSING,
        *,
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
        lt: float | None = None,
    ) -> float:
        value = self.raw(name, default)
        return _check_number(value, self.file, self._sub(name), gt=gt, ge=ge, le=le, lt=lt)

    def integer(self, name: str, default: Any = _MISSING, *, ge: int | None = None,
                le: int | None = None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"must be an integer, got {_kind(value)}")
        if ge is not None and value < ge:
            raise self.error(name, f"must be >= {ge}, got {value}")
        if le is not None and value > le:
            raise self.error(name, f"must be <= {le}, got {value}")
        return value

    def boolean(self, name: str, default: Any = _MISSING) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"must be true or false, got {_kind(value)}")
        return value

    def string(self, name: str, default: Any = _MISSING,
               choices: Sequence[str] | None = None) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str) or not value:
            raise self.error(name, f"must be a non-empty string, got {_kind(value)}")
        if choices is not None and value not in choices:
            raise self.error(name, f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    def optional_string(self, name: str) -> str | None:
        value = self.raw(name, None)
        if value is None:
            return None
        if not isinstance(value, str) or not value:
            raise self.error(name, f"must be a non-empty string or null, got {_kind(value)}")
        return value

    def vector(self, name: str, length: int, default: Any = _MISSING) -> tuple[float, ...]:
        value = self.raw(name, default)
        if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != length:
            raise self.error(name, f"must be a list of {length} numbers, got {_kind(value)}")
        return tuple(
            _check_number(v, self.file, f"{self._sub(name)}[{i}]") for i, v in enumerate(value)
        )

    def number_list(self, name: str, default: Any = _MISSING,
                    min_length: int = 1) -> tuple[float, ...]:
        value = self.raw(name, default)
        if not isinstance(value, Sequence) or isinstance(value, str) or len(value) < min_length:
            raise self.error(
                name, f"must be a list of at least {min_length} numbers, got {_kind(value)}")
        return tuple(
            _check_number(v, self.file, f"{self._sub(name)}[{i}]") for i, v in enumerate(value)
        )

    def finish(self) -> None:
        """Reject keys that the schema does not know (a typo must not pass silently)."""
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ConfigError(self.file, self._sub(str(unknown[0])), "unknown key")


def _kind(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"boolean {value}"
    if isinstance(value, (int, float)):
        return f"number {value}"
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, Sequence):
        return f"a list of {len(value)}"
    return type(value).__name__


def _check_number(value: Any, file: str, key: str, *, gt: float | None = None,
                  ge: float | None = None, le: float | None = None,
                  lt: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(file, key, f"must be a number, got {_kind(value)}")
    try:
        x = float(value)
    except OverflowError:
        raise ConfigError(file, key, f"must be finite, got an integer of "
                                     f"{len(str(value))} digits") from None
    if not math.isfinite(x):
        raise ConfigError(file, key, f"must be finite, got {x}")
    if gt is not None and not x > gt:
        raise ConfigError(file, key, f"must be > {gt:g}, got {x:g}")
    if ge is not None and not x >= ge:
        raise ConfigError(file, key, f"must be >= {ge:g}, got {x:g}")
    if le is not None and not x <= le:
        raise ConfigError(file, key, f"must be <= {le:g}, got {x:g}")
    if lt is not None and not x < lt:
        raise ConfigError(file, key, f"must be < {lt:g}, got {x:g}")
    return x


# --------------------------------------------------------------------------------------------
# Robot


@dataclass(frozen=True)
class HarmonicDriveParams:
    """Harmonic-drive compliance of eqs. 9-13.

    Attributes
    ----------
    K_fo : float
        Flexspline stiffness at zero torque, link side (N·m/rad), eq. 9.
    C_f : float
        Flexspline hardening coefficient (1/(N·m)), eq. 9.
    K_go : float
        Wave-generator stiffness at zero torque, motor side (N·m/rad), eq. 11.
    C_g : float
        Wave-generator hardening coefficient, motor side (1/(N·m)), eq. 11.
    """

    K_fo: float
    C_f: float
    K_go: float
    C_g: float


@dataclass(frozen=True)
class FrictionParams:
    """Joint friction, the paper's "unmodeled dynamics" F(q, q̇) (eq. 17).

    Coulomb friction is smoothed as ``coulomb * tanh(v / scale)``.

    Attributes
    ----------
    link_viscous : float
        Viscous friction on the link side (N·m·s/rad).
    link_coulomb : float
        Coulomb friction on the link side (N·m).
    motor_viscous : float
        Viscous friction on the rotor (N·m·s/rad, motor side).
    motor_coulomb : float
        Coulomb friction on the rotor (N·m, motor side).
    coulomb_velocity_scale : float
        Link-side velocity (rad/s) over which Coulomb friction rises to its full value; the
        rotor's Coulomb friction uses N times it (the rotor turns N times faster, and a scale of
        0.01 rad/s on the rotor made its friction law too stiff for a 0.5 ms step: 3e-4 N·m
        of harmonic-drive torque error per control period, measured).
    """

    link_viscous: float = 0.0
    link_coulomb: float = 0.0
    motor_viscous: float = 0.0
    motor_coulomb: float = 0.0
    coulomb_velocity_scale: float = 0.01


@dataclass(frozen=True)
class EncoderParams:
    """Encoder resolution and noise.

    Attributes
    ----------
    motor_bits, link_bits : int
        Counts per revolution are ``2**bits``; 0 means an ideal (unquantized) encoder.
    motor_noise_std, link_noise_std : float
        Standard deviation of additive Gaussian angle noise (rad); 0 means none.
    publish_velocity : bool
        Also publish the true velocity in the encoder messages (the paper's idealized
        reproduction only). False (the default) is a real encoder: angles only, and each joint
        module estimates its velocities itself.
    """

    motor_bits: int = 0
    link_bits: int = 0
    motor_noise_std: float = 0.0
    link_noise_std: float = 0.0
    publish_velocity: bool = False


@dataclass(frozen=True)
class CatalogStiffness:
    """Piecewise-linear torque-deflection curve as harmonic-drive catalogs give it.

    The deflection (link side) is ``τ/K1`` up to ``T1``, then rises with slope ``1/K2`` up to
    ``T2`` and with ``1/K3`` beyond (odd in τ).

    Attributes
    ----------
    K1, K2, K3 : float
        Stiffness of the three segments (N·m/rad), link side.
    T1, T2 : float
        Break torques (N·m), 0 < T1 < T2.
    """

    K1: float
    K2: float
    K3: float
    T1: float
    T2: float


@dataclass(frozen=True)
class KinematicHarmonic:
    """One harmonic of the kinematic (transmission) error.

    The output angle leads the ideal ``theta_m / N`` by
    ``amplitude * sin(order * theta_m + phase)``, where ``theta_m`` is the wave-generator
    (motor) angle.

    Attributes
    ----------
    order : int
        Multiple of the wave-generator revolution (1, 2, ...).
    amplitude : float
        (rad, link side); catalogs give about 1 arcmin (2.9e-4 rad) peak to peak in all.
    phase : float
        (rad).
    """

    order: int
    amplitude: float
    phase: float = 0.0


@dataclass(frozen=True)
class HysteresisParams:
    """Dahl-type hysteresis (lost motion) of the flexspline, in parallel with the spring.

    The hysteresis torque ``z`` obeys ``ż = stiffness · (δ̇ - |δ̇| z / torque)``; it tends to
    ``±torque`` on a long stroke, so the torque-deflection loop is about
    ``2 torque / K`` wide in deflection.

    Attributes
    ----------
    torque : float
        Saturation torque of the hysteresis element (N·m, link side); 0 disables it.
    stiffness : float
        Initial slope of a reversal branch (N·m/rad).
    """

    torque: float = 0.0
    stiffness: float = 1.0e5


@dataclass(frozen=True)
class DriveFrictionParams:
    """Friction inside the harmonic drive, on the wave generator (motor side).

    Torque ``(coulomb + load · |τ| / N) · tanh(ω_m / (N s))`` opposes the rotor, where τ is the
    transmitted torque and s the module's ``coulomb_velocity_scale``.

    Attributes
    ----------
    coulomb : float
        Load-independent part (N·m, motor side).
    load : float
        Load-dependent part (dimensionless fraction of the motor-side transmitted torque).
    """

    coulomb: float = 0.0
    load: float = 0.0


@dataclass(frozen=True)
class TransmissionParams:
    """What the simulated drive does beyond the data sheet: plant only, never told to a
    controller (``nominal`` carries none of it).

    Attributes
    ----------
    compliance : {"paper", "catalog"}
        ``paper``: the module's ``harmonic_drive`` law (eqs. 9-13); ``catalog``: the
        piecewise-linear ``catalog`` curve.
    catalog : CatalogStiffness or None
    kinematic_error : tuple of KinematicHarmonic
        At most 4 harmonics; empty for none.
    hysteresis : HysteresisParams
    damping : float
        Structural damping of the transmission (N·m·s/rad) on the deflection rate, link side.
    friction : DriveFrictionParams
    """

    compliance: Literal["paper", "catalog"] = "paper"
    catalog: CatalogStiffness | None = None
    kinematic_error: tuple[KinematicHarmonic, ...] = ()
    hysteresis: HysteresisParams = field(default_factory=HysteresisParams)
    damping: float = 0.0
    friction: DriveFrictionParams = field(default_factory=DriveFrictionParams)

    @property
    def ideal(self) -> bool:
        """True when the drive is the paper's law and nothing else."""
        return (self.compliance == "paper" and not self.kinematic_error
                and self.hysteresis.torque == 0.0 and self.damping == 0.0
                and self.friction.coulomb == 0.0 and self.friction.load == 0.0)


#: Most kinematic-error harmonics per module (the simulator's table size).
MAX_KINEMATIC_HARMONICS = 4


@dataclass(frozen=True)
class LinkParams:
    """A rigid link.

    Attributes
    ----------
    length : float
        Joint axis to the next joint axis or the end effector (m).
    mass : float
        (kg).
    com : float
        Distance of the center of mass from the joint axis along the link (m).
    inertia : float
        Moment of inertia about the center of mass, z axis (kg·m²).
    """

    length: float
    mass: float
    com: float
    inertia: float


Mounting = Literal["serial", "base"]


@dataclass(frozen=True)
class ModuleParams:
    """One joint module: motor, harmonic drive, encoders, and the link it drives.

    Attributes
    ----------
    name : str
        The module's name; its topics live under ``/<name>/``.
    mounting : {"serial", "base"}
        ``serial``: the link-side angle is relative to the previous link; ``base``: the module
        sits on the base and drives the absolute angle of its link (docs/design.md §5).
    gear_ratio : float
        Harmonic-drive reduction ratio (eq. 4's gamma_i), > 1.
    harmonic_drive : HarmonicDriveParams
    rotor_inertia : float
        Rotor plus wave-generator inertia about the axis (kg·m², motor side).
    rotor_mass : float
        Rotor mass (kg), located on the joint axis.
    friction : FrictionParams
    motor_torque_limit : float
        Largest motor torque magnitude (N·m, motor side); commands saturate at it.
    encoders : EncoderParams
    link : LinkParams
    transmission : TransmissionParams
        Plant only (the simulated drive's kinematic error, hysteresis, damping, internal
        friction, compliance form); the ideal drive in ``nominal``.
    """

    name: str
    mounting: Mounting
    gear_ratio: float
    harmonic_drive: HarmonicDriveParams
    rotor_inertia: float
    rotor_mass: float
    friction: FrictionParams
    motor_torque_limit: float
    encoders: EncoderParams
    link: LinkParams
    transmission: TransmissionParams = field(default_factory=TransmissionParams)


@dataclass(frozen=True)
class RobotParams:
    """A chain of joint modules in a vertical plane.

    Attributes
    ----------
    modules : tuple of ModuleParams
        From the base outwards; module 0 is mounted on the base.
    gravity : tuple of 2 floats
        Gravity acceleration in the arm's plane (m/s²), (x, y).
    """

    modules: tuple[ModuleParams, ...]
    gravity: tuple[float, float]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.modules)

    def module(self, name: str) -> ModuleParams:
        """The module called ``name``; :class:`KeyError` names the known ones."""
        for m in self.modules:
            if m.name == name:
                return m
        raise KeyError(f"unknown joint {name!r}; known: {', '.join(self.names)}")

    def index(self, name: str) -> int:
        return self.names.index(self.module(name).name)


# --------------------------------------------------------------------------------------------
# Constraint


# ConstraintParams (the base of every type's parameters) and each type's schema and parser live
# in hdforce.constraints, one module per type; see hdforce.constraints.REGISTRY.


# --------------------------------------------------------------------------------------------
# Task


@dataclass(frozen=True)
class Signal:
    """A scalar function of time.

    ``sinusoid``: value = offset + cos·cos(omega t) + sin·sin(omega t).
    ``constant``: value = offset.
    ``on_constraint`` (position references only): the value that puts the arm on the
    constraint surface given the other modules' references (the paper's eq. 76).
    """

    type: Literal["sinusoid", "constant", "on_constraint"]
    offset: float = 0.0
    cos: float = 0.0
    sin: float = 0.0
    omega: float = 1.0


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
    """Initial link-side angles and velocities per module (rad, rad/s)."""

    q: dict[str, float]
    qdot: dict[str, float]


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

    physics_dt: float = 0.0005
    control_period: float = 0.001
    seed: int = 0
    command_timeout: float = 1.0

    @property
    def substeps(self) -> int:
        return round(self.control_period / self.physics_dt)


# --------------------------------------------------------------------------------------------
# Controller


@dataclass(frozen=True)
class SynthesisParams:
    """LMI synthesis settings (section 4.2, eqs. 53-60).

    Attributes
    ----------
    plant : {"position_integral", "paper_literal"}
        ``position_integral``: the project's augmented plant with the integral of the position
        error only (3 states); ``paper_literal``: eq. 26 as printed (infeasible, docs/design.md §6).
    disc_center, disc_radius : float
        Pole region D(q, r): the disc centred at -disc_center with radius disc_radius (1/s).
    weight_integral, weight_position, weight_velocity : float
        Performance-output weights on the error states.
    weight_control : float
        Performance-output weight on the control (acceleration) input. The default 0.01 gives
        a stable controller (A_c); 0.1 gave an A_c eigenvalue at +0.29 1/s, which drifts along
        the constraint normal (see hdforce.lmi._check_controller_stable).
    noise_weight : float
        Measurement-noise weight (regularizes the output-feedback problem).
    gamma_margin : float
        Re-solve at ``gamma_margin * gamma_min`` with a conditioning objective (>= 1).
    """

    plant: Literal["position_integral", "paper_literal"] = "position_integral"
    disc_center: float = 15.0
    disc_radius: float = 12.0
    weight_integral: float = 1.0
    weight_position: float = 1.0
    weight_velocity: float = 0.0
    weight_control: float = 0.01
    noise_weight: float = 0.01
    gamma_margin: float = 1.05


@dataclass(frozen=True)
class RbfNetParams:
    """One Gaussian RBF network (eq. 28).

    Attributes
    ----------
    centers : tuple of tuple of float
        ``neurons`` centers, each of the network's input dimension.
    width : float
        Common width b_j.
    rate : float
        Adaptation rate (eta of eqs. 41-43).
    """

    centers: tuple[tuple[float, ...], ...]
    width: float
    rate: float


@dataclass(frozen=True)
class RbfParams:
    """The three RBF compensators of section 4.1 and their safeguards.

    Attributes
    ----------
    f, g, h : RbfNetParams
        Networks for f̂_i(q_i, q̇_i), ĝ_i(q_i), ĥ_i(|x_ie|).
    omega_rate : float
        Rate lambda of the robust term (eq. 44).
    sigma : float
        σ-modification leakage (1/s) that keeps weights bounded.
    weight_bound : float
        Largest norm of any weight vector (projection).
    omega_bound : float
        Largest magnitude of ω̂ (rad/s²).
    g_min_fraction, g_max_fraction : float
        ĝ is kept in [g_min_fraction, g_max_fraction] times the nominal g.
    """

    f: RbfNetParams
    g: RbfNetParams
    h: RbfNetParams
    omega_rate: float = 0.002
    sigma: float = 0.01
    weight_bound: float = 100.0
    omega_bound: float = 10.0
    g_min_fraction: float = 0.5
    g_max_fraction: float = 2.0


@dataclass(frozen=True)
class ForceLoopParams:
    """The force loop of the project's law.

    Attributes
    ----------
    integral_gain : float
        Gain of the integral of the joint-torque error e_τ (1/s).
    feedforward : bool
        Feed forward -τ_d = -J_Φ,iᵀ f_d.
    """

    integral_gain: float = 50.0
    feedforward: bool = True


@dataclass(frozen=True)
class TransmissionLoopParams:
    """The inner transmission-torque loop.

    Attributes
    ----------
    torque_gain : float
        Proportional gain on the joint-torque error (dimensionless).
    damping : float
        Damping of the deflection rate (N·m·s/rad, link side). The transmission mode (link-side
        stiffness ~8,000 N·m/rad against the reflected rotor inertia) has no damping of its own;
        with 0 the loop oscillated and diverged within 0.1 s at 1 kHz (measured).
    """

    torque_gain: float = 3.0
    damping: float = 100.0


@dataclass(frozen=True)
class EstimatorParams:
    """Torque estimation settings (section 2).

    Attributes
    ----------
    wave_generator_torque : {"command", "consistent"}
        ``command``: τ_g ≈ the motor command (as in the paper); ``consistent`` (default):
        τ_g = τ_f / N solved together with τ_f. With the paper's choice the wave generator's
        compliance (1/(N K_go) = 2.5 mrad per N·m at the motor) turns the rotor's inertial and
        friction torque into ~20 N·m of link-torque error per N·m of motor torque; measured
        in config a: 0.22 N max force error instead of 0.019 N (docs/paper_mapping.md).
    saturation_fraction : float
        The estimate saturates (and flags it) where the tan argument of eq. 14 reaches this
        fraction of π/2.
    """

    wave_generator_torque: Literal["command", "consistent"] = "consistent"
    saturation_fraction: float = 0.98


@dataclass(frozen=True)
class VelocityObserverParams:
    """Each module's velocity estimate from its own encoder angles (encoders give angles only).

    A second-order tracking observer per encoder (:mod:`hdforce.velocity_observer`): natural
    frequency ``2π · bandwidth`` and the given damping ratio. Measured on the realistic config a
    (8 s, in-process lockstep): 50 Hz let the transmission mode (~35 Hz) go unstable within
    0.03 s; 150 Hz and 300 Hz gave the same force error (1.18 / 1.19 N rms), so the default is
    150 Hz, the less noisy one.

    Attributes
    ----------
    link_bandwidth : float
        Link-side encoder observer (Hz).
    motor_bandwidth : float
        Motor-side encoder observer (Hz).
    damping : float
        Damping ratio of both observers.
    """

    link_bandwidth: float = 150.0
    motor_bandwidth: float = 150.0
    damping: float = 0.7


@dataclass(frozen=True)
class ControllerParams:
    """Settings of every joint module's local law (all modules share them).

    Attributes
    ----------
    law : {"project", "paper_literal"}
    rate_hz : float
        Control rate (Hz).
    gains_file : str or None
        Gains YAML written by ``hdforce gains``; None synthesizes at configure time.
    """

    law: Literal["project", "paper_literal"]
    rate_hz: float
    synthesis: SynthesisParams
    rbf: RbfParams
    force: ForceLoopParams
    transmission: TransmissionLoopParams
    estimator: EstimatorParams
    gains_file: str | None = None
    velocity_observer: VelocityObserverParams = field(default_factory=VelocityObserverParams)


# --------------------------------------------------------------------------------------------
# Whole configuration


@dataclass(frozen=True)
class Config:
    """A validated configuration.

    Attributes
    ----------
    name : str
    path : str
        The file it was loaded from.
    plant : RobotParams
        True parameters (simulator only).
    nominal : RobotParams
        Parameters controllers are given.
    constraint : ConstraintParams
    task : TaskParams
    initial : InitialState
    simulation : SimulationParams
    controller : ControllerParams
    raw : dict
        The parsed YAML, for fingerprints and derived files.
    """

    name: str
    path: str
    plant: RobotParams
    nominal: RobotParams
    constraint: ConstraintParams
    task: TaskParams
    initial: InitialState
    simulation: SimulationParams
    controller: ControllerParams
    raw: dict[str, Any] = field(repr=False, compare=False, default_factory=dict)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.plant.names

    def controller_view(self) -> Config:
        """What a joint module may know: this configuration with the plant replaced by the
        nominal parameters (which never carry the plant-only drive effects) and the ``plant``
        section of ``raw`` removed. Two configurations that differ only in what the
        controllers are not told give equal views."""
        raw = {k: v for k, v in self.raw.items() if k not in ("plant", "nominal")}
        raw["nominal"] = "<nominal parameters only>"
        return replace(self, plant=self.nominal, raw=raw)

    def fingerprint(self, *sections: str) -> str:
        """SHA-256 (hex, 16 chars) of the named top-level sections (all when none)."""
        keys = sections or tuple(sorted(self.raw))
        payload = {k: self.raw.get(k) for k in keys}
        text = json.dumps(payload, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def save(self, path: str | Path) -> Config:
        """Write the configuration as YAML to ``path``; the Config loaded back from there.

        Other processes load configurations by path: a modified Config (``with_overrides``)
        must be saved before it is handed to a node in another process.
        """
        p = Path(path)
        p.write_text(yaml.safe_dump(self.raw, sort_keys=False))
        return load_config(p)

    def with_overrides(self, overrides: Mapping[str, Any]) -> Config:
        """A new validated Config with ``overrides`` deep-merged into the raw YAML."""
        raw = copy.deepcopy(self.raw)
        _deep_merge(raw, overrides)
        return parse_config(raw, self.path)


def _deep_merge(base: dict[str, Any], extra: Mapping[str, Any]) -> None:
    for k, v in extra.items():
        if isinstance(v, Mapping) and isinstance(base.get(k), dict):
            _deep_merge(base[k], v)
        else:
            base[k] = copy.deepcopy(v)


def load_config(path: str | Path) -> Config:
    """Load and validate a configuration file.

    Raises
    ------
    ConfigError
        One line naming the file, the key and the problem.
    """
    p = Path(path)
    file = str(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(file, "", "no such file") from None
    except OSError as exc:
        raise ConfigError(file, "", f"cannot read: {exc.strerror}") from None
    try:
        data = read_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "?"
        raise ConfigError(file, "", f"invalid YAML at {where}") from None
    return parse_config(data, file)


def parse_config(data: Any, file: str = "<config>") -> Config:
    """Validate already-parsed YAML ``data`` (see :func:`load_config`)."""
    top = _Node(data, "", file)
    name = top.string("name")
    plant_node = top.node("plant")
    plant = _parse_robot(plant_node, file)
    nominal_raw = top.raw("nominal", None) or {}
    nominal = _parse_nominal(plant_node, nominal_raw, file)
    constraint = _parse_constraint(top.node("constraint"), plant)
    task = _parse_task(top.node("task"), plant)
    initial = _parse_initial(top.node("initial_state"), plant)
    simulation = _parse_simulation(top.node("simulation", {}))
    controller = _parse_controller(top.node("controller", {}))
    top.finish()
    if plant.module(plant.names[0]).mounting != "serial":
        raise ConfigError(file, "plant.modules[0].mounting",
                          "the first module is on the base: use serial")
    return Config(
        name=name,
        path=file,
        plant=plant,
        nominal=nominal,
        constraint=constraint,
        task=task,
        initial=initial,
        simulation=simulation,
        controller=controller,
        raw=copy.deepcopy(dict(data)),
    )


def _parse_robot(node: _Node, file: str) -> RobotParams:
    gravity = node.vector("gravity", 2)
    mods_raw = node.raw("modules")
    if not isinstance(mods_raw, Sequence) or isinstance(mods_raw, str) or not mods_raw:
        raise node.error("modules", "must be a non-empty list of modules")
    modules = []
    seen: set[str] = set()
    for i, m in enumerate(mods_raw):
        mod = _parse_module(_Node(m, f"{node.key}.modules[{i}]", file))
        if mod.name in seen:
            raise ConfigError(file, f"{node.key}.modules[{i}].name",
                              f"duplicate module name {mod.name!r}")
        seen.add(mod.name)
        modules.append(mod)
    node.finish()
    return RobotParams(modules=tuple(modules), gravity=(gravity[0], gravity[1]))


def _parse_module(n: _Node) -> ModuleParams:
    name = n.string("name")
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", name):
        raise n.error("name", f"must be letters, digits and _ starting with a letter "
                              f"(it names ROS topics), got {name!r}")
    mounting = n.string("mounting", "serial", choices=("serial", "base"))
    hd = n.node("harmonic_drive")
    harmonic = HarmonicDriveParams(
        K_fo=hd.number("K_fo", gt=0), C_f=hd.number("C_f", gt=0),
        K_go=hd.number("K_go", gt=0), C_g=hd.number("C_g", gt=0))
    hd.finish()
    fr = n.node("friction", {})
    friction = FrictionParams(
        link_viscous=fr.number("link_viscous", 0.0, ge=0),
        link_coulomb=fr.number("link_coulomb", 0.0, ge=0),
        motor_viscous=fr.number("motor_viscous", 0.0, ge=0),
        motor_coulomb=fr.number("motor_coulomb", 0.0, ge=0),
        coulomb_velocity_scale=fr.number("coulomb_velocity_scale", 0.01, gt=0))
    fr.finish()
    en = n.node("encoders", {})
    encoders = EncoderParams(
        motor_bits=en.integer("motor_bits", 0, ge=0, le=40),
        link_bits=en.integer("link_bits", 0, ge=0, le=40),
        motor_noise_std=en.number("motor_noise_std", 0.0, ge=0),
        link_noise_std=en.number("link_noise_std", 0.0, ge=0),
        publish_velocity=en.boolean("publish_velocity", False))
    en.finish()
    transmission = _parse_transmission(n.node("transmission", {}))
    ln = n.node("link")
    link = LinkParams(length=ln.number("length", gt=0), mass=ln.number("mass", gt=0),
                      com=ln.number("com"), inertia=ln.number("inertia", gt=0))
    ln.finish()
    mod = ModuleParams(
        name=name,
        mounting=mounting,  # type: ignore[arg-type]
        gear_ratio=n.number("gear_ratio", gt=1),
        harmonic_drive=harmonic,
        rotor_inertia=n.number("rotor_inertia", gt=0),
        rotor_mass=n.number("rotor_mass", 0.1, gt=0),
        friction=friction,
        motor_torque_limit=n.number("motor_torque_limit", gt=0),
        encoders=encoders,
        link=link,
        transmission=transmission,
    )
    n.finish()
    return mod


def _parse_transmission(n: _Node) -> TransmissionParams:
    compliance = n.string("compliance", "paper", choices=("paper", "catalog"))
    catalog = None
    if n.has("catalog") or compliance == "catalog":
        c = n.node("catalog")
        catalog = CatalogStiffness(K1=c.number("K1", gt=0), K2=c.number("K2", gt=0),
                                   K3=c.number("K3", gt=0), T1=c.number("T1", gt=0),
                                   T2=c.number("T2", gt=0))
        if not catalog.T2 > catalog.T1:
            raise c.error("T2", f"must be > T1 = {catalog.T1:g}, got {catalog.T2:g}")
        c.finish()
    ke_raw = n.raw("kinematic_error", [])
    if not isinstance(ke_raw, Sequence) or isinstance(ke_raw, str):
        raise n.error("kinematic_error", f"must be a list of harmonics, got {_kind(ke_raw)}")
    if len(ke_raw) > MAX_KINEMATIC_HARMONICS:
        raise n.error("kinematic_error", f"at most {MAX_KINEMATIC_HARMONICS} harmonics, got "
                                         f"{len(ke_raw)}")
    harmonics = []
    for i, h_raw in enumerate(ke_raw):
        h = _Node(h_raw, f"{n.key}.kinematic_error[{i}]", n.file)
        harmonics.append(KinematicHarmonic(order=h.integer("order", ge=1, le=64),
                                           amplitude=h.number("amplitude", ge=0),
                                           phase=h.number("phase", 0.0)))
        h.finish()
    hy = n.node("hysteresis", {})
    hysteresis = HysteresisParams(torque=hy.number("torque", 0.0, ge=0),
                                  stiffness=hy.number("stiffness", 1.0e5, gt=0))
    hy.finish()
    df = n.node("friction", {})
    friction = DriveFrictionParams(coulomb=df.number("coulomb", 0.0, ge=0),
                                   load=df.number("load", 0.0, ge=0, lt=1))
    df.finish()
    params = TransmissionParams(
        compliance=compliance,  # type: ignore[arg-type]
        catalog=catalog, kinematic_error=tuple(harmonics), hysteresis=hysteresis,
        damping=n.number("damping", 0.0, ge=0), friction=friction)
    n.finish()
    return params


def _parse_nominal(plant_node: _Node, nominal: Any, file: str) -> RobotParams:
    """Nominal parameters: the plant's, with per-module overrides ``nominal.<joint>.<key>``."""
    top = _Node(nominal, "nominal", file)
    raw = copy.deepcopy(dict(plant_node.data))
    names = [m.get("name") if isinstance(m, Mapping) else None for m in raw["modules"]]
    for joint in top.data:
        if joint == "gravity":
            raw["gravity"] = top.raw("gravity")
            continue
        over = top.node(joint)
        if joint not in names:
            raise top.error(joint, f"unknown joint; known: {', '.join(map(str, names))}")
        i = names.index(joint)
        merged = copy.deepcopy(dict(raw["modules"][i]))
        if "name" in over.data or "mounting" in over.data:
            raise over.error("name" if "name" in over.data else "mounting",
                             "cannot be overridden in nominal")
        if "transmission" in over.data:
            raise over.error("transmission", "is plant only: the controllers are told the "
                                             "paper's drive law (harmonic_drive) only")
        _deep_merge(merged, over.data)
        raw["modules"][i] = merged
    # What a controller is told never includes the plant-only drive effects.
    for m in raw["modules"]:
        if isinstance(m, dict):
            m.pop("transmission", None)
    # Re-validate with the nominal key path so that errors point at the override.
    try:
        return _parse_robot(_Node(raw, "nominal", file), file)
    except ConfigError as exc:
        raise ConfigError(file, exc.key.replace("nominal.modules", "nominal(merged).modules"),
                          exc.problem) from None


def _parse_constraint(n: _Node, robot: RobotParams) -> ConstraintParams:
    return parse_constraint(n, robot)


def _parse_signal(n: _Node, allow_on_constraint: bool) -> Signal:
    kinds = ("sinusoid", "constant", "on_constraint") if allow_on_constraint else (
        "sinusoid", "constant")
    kind = n.string("type", choices=kinds)
    if kind == "sinusoid":
        s = Signal(type="sinusoid", offset=n.number("offset", 0.0), cos=n.number("cos", 0.0),
                   sin=n.number("sin", 0.0), omega=n.number("omega", 1.0))
    elif kind == "constant":
        s = Signal(type="constant", offset=n.number("value"))
    else:
        s = Signal(type="on_constraint")
    n.finish()
    return s


def _parse_task(n: _Node, robot: RobotParams) -> TaskParams:
    refs_node = n.node("references")
    refs: dict[str, Signal] = {}
    for joint in refs_node.data:
        if joint not in robot.names:
            raise refs_node.error(joint, f"unknown joint; known: {', '.join(robot.names)}")
        refs[joint] = _parse_signal(refs_node.node(joint), allow_on_constraint=True)
    refs_node.finish()
    for joint in robot.names:
        if joint not in refs:
            raise refs_node.error(joint, "is required (every module needs a reference)")
    n_on = sum(1 for s in refs.values() if s.type == "on_constraint")
    if n_on > 1:
        raise refs_node.error(next(j for j, s in refs.items() if s.type == "on_constraint"),
                              "at most one module may use on_constraint")
    force = _parse_signal(n.node("force"), allow_on_constraint=False)
    smooth = n.number("smooth_start", 0.0, ge=0)
    n.finish()
    return TaskParams(references=refs, force=force, smooth_start=smooth)


def _parse_initial(n: _Node, robot: RobotParams) -> InitialState:
    out: list[dict[str, float]] = []
    for key in ("q", "qdot"):
        sub = n.node(key, {} if key == "qdot" else _MISSING)
        vals: dict[str, float] = {}
        for joint in sub.data:
            if joint not in robot.names:
                raise sub.error(joint, f"unknown joint; known: {', '.join(robot.names)}")
            vals[joint] = sub.number(joint)
        sub.finish()
        if key == "q":
            for joint in robot.names:
                if joint not in vals:
                    raise sub.error(joint, "is required")
        out.append({j: vals.get(j, 0.0) for j in robot.names})
    n.finish()
    return InitialState(q=out[0], qdot=out[1])


def _parse_simulation(n: _Node) -> SimulationParams:
    dt = n.number("physics_dt", 0.0005, gt=0, le=0.01)
    period = n.number("control_period", 0.001, gt=0, le=0.1)
    ratio = period / dt
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise n.error("control_period", f"must be a whole multiple of physics_dt ({dt:g} s), "
                                        f"got {period:g} s")
    sim = SimulationParams(physics_dt=dt, control_period=period,
                           seed=n.integer("seed", 0, ge=0),
                           command_timeout=n.number("command_timeout", 1.0, gt=0))
    n.finish()
    return sim


def _default_centers(dim: int, neurons: int, span: float) -> tuple[tuple[float, ...], ...]:
    if neurons == 1:
        return (tuple(0.0 for _ in range(dim)),)
    return tuple(
        tuple(-span + 2 * span * k / (neurons - 1) for _ in range(dim)) for k in range(neurons))


def _parse_rbf_net(n: _Node, dim: int, neurons: int, span: float, width: float,
                   rate: float) -> RbfNetParams:
    centers_raw = n.raw("centers", None)
    if centers_raw is None:
        centers = _default_centers(dim, neurons, span)
    else:
        if not isinstance(centers_raw, Sequence) or len(centers_raw) != neurons:
            raise n.error("centers", f"must be a list of {neurons} centers")
        rows = []
        for i, c in enumerate(centers_raw):
            if isinstance(c, (int, float)) and not isinstance(c, bool) and dim == 1:
                c = [c]
            if not isinstance(c, Sequence) or len(c) != dim:
                raise ConfigError(n.file, f"{n.key}.centers[{i}]",
                                  f"must be a list of {dim} numbers")
            rows.append(tuple(_check_number(v, n.file, f"{n.key}.centers[{i}][{j}]")
                              for j, v in enumerate(c)))
        centers = tuple(rows)
    net = RbfNetParams(centers=centers, width=n.number("width", width, gt=0),
                       rate=n.number("rate", rate, ge=0))
    n.finish()
    return net


def _parse_controller(n: _Node) -> ControllerParams:
    law = n.string("law", "project", choices=("project", "paper_literal"))
    rate = n.number("rate_hz", 1000.0, gt=0)
    s = n.node("synthesis", {})
    synthesis = SynthesisParams(
        plant=s.string("plant", "position_integral",  # type: ignore[arg-type]
                       choices=("position_integral", "paper_literal")),
        disc_center=s.number("disc_center", 15.0, gt=0),
        disc_radius=s.number("disc_radius", 12.0, gt=0),
        weight_integral=s.number("weight_integral", 1.0, ge=0),
        weight_position=s.number("weight_position", 1.0, ge=0),
        weight_velocity=s.number("weight_velocity", 0.0, ge=0),
        weight_control=s.number("weight_control", 0.01, gt=0),
        noise_weight=s.number("noise_weight", 0.01, gt=0),
        gamma_margin=s.number("gamma_margin", 1.05, ge=1.0))
    if synthesis.disc_radius >= synthesis.disc_center:
        raise s.error("disc_radius", "must be < disc_center so the disc lies in the left "
                                     "half plane")
    s.finish()
    r = n.node("rbf", {})
    neurons = r.integer("neurons", 7, ge=1, le=100)
    rbf = RbfParams(
        f=_parse_rbf_net(r.node("f", {}), 2, neurons, 2.0, 1.5, 0.002),
        g=_parse_rbf_net(r.node("g", {}), 1, neurons, 2.0, 1.5, 0.002),
        h=_parse_rbf_net(r.node("h", {}), 3, neurons, 0.5, 0.5, 0.0),
        omega_rate=r.number("omega_rate", 0.002, ge=0),
        sigma=r.number("sigma", 0.01, ge=0),
        weight_bound=r.number("weight_bound", 100.0, gt=0),
        omega_bound=r.number("omega_bound", 10.0, ge=0),
        g_min_fraction=r.number("g_min_fraction", 0.5, gt=0, le=1),
        g_max_fraction=r.number("g_max_fraction", 2.0, ge=1))
    r.finish()
    f = n.node("force", {})
    force = ForceLoopParams(integral_gain=f.number("integral_gain", 50.0, ge=0),
                            feedforward=f.boolean("feedforward", True))
    f.finish()
    t = n.node("transmission", {})
    transmission = TransmissionLoopParams(torque_gain=t.number("torque_gain", 3.0, ge=0),
                                          damping=t.number("damping", 100.0, ge=0))
    t.finish()
    e = n.node("estimator", {})
    estimator = EstimatorParams(
        wave_generator_torque=e.string(  # type: ignore[arg-type]
            "wave_generator_torque", "consistent", choices=("command", "consistent")),
        saturation_fraction=e.number("saturation_fraction", 0.98, gt=0, lt=1))
    e.finish()
    vo = n.node("velocity_observer", {})
    observer = VelocityObserverParams(
        link_bandwidth=vo.number("link_bandwidth", VelocityObserverParams.link_bandwidth, gt=0),
        motor_bandwidth=vo.number("motor_bandwidth", VelocityObserverParams.motor_bandwidth,
                                  gt=0),
        damping=vo.number("damping", VelocityObserverParams.damping, gt=0))
    vo.finish()
    gains_file = n.optional_string("gains_file")
    n.finish()
    return ControllerParams(law=law, rate_hz=rate,  # type: ignore[arg-type]
                            synthesis=synthesis, rbf=rbf, force=force,
                            transmission=transmission, estimator=estimator,
                            gains_file=gains_file, velocity_observer=observer)

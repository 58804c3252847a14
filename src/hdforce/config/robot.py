"""The robot's schema: joint modules (motor, harmonic drive, encoders, link) in a chain.

Each dataclass is both the parameters the code uses and, through its annotations, the
configuration schema (validated by pydantic, :mod:`hdforce.config._schema`): each default is
written once, here. Constructing a dataclass directly does not validate (tests build
deliberately bad parameters); :func:`hdforce.config.load_config` does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, ClassVar, Literal

from annotated_types import Ge, Gt, Le, Lt
from pydantic import ConfigDict

from hdforce.config._schema import (
    BOOL,
    FORBID,
    INT,
    NAME,
    NUM,
    STR,
    Number,
    non_empty_list,
    number_list,
    sequence,
)

Positive = Annotated[float, Gt(0), NUM]
NonNegative = Annotated[float, Ge(0), NUM]
Bits = Annotated[int, Ge(0), Le(40), INT]

#: Most kinematic-error harmonics per module (the simulator's table size).
MAX_KINEMATIC_HARMONICS = 4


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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    order: Annotated[int, Ge(1), Le(64), INT]
    amplitude: NonNegative
    phase: Number = 0.0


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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    torque: NonNegative = 0.0
    stiffness: Positive = 1.0e5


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
    kinematic_error : tuple of KinematicHarmonic
        What the controllers know of the unit's kinematic error (``nominal`` only, from a
        calibration: ``hdforce identify``); the estimator adds it to the measured deflection.
        The simulated drive's own is ``transmission.kinematic_error``.
    hysteresis : HysteresisParams
        The Dahl element the estimator runs in parallel with the spring (``nominal`` only,
        from a calibration); torque 0 (the default) for none. The simulated drive's own is
        ``transmission.hysteresis``.
    load_friction : float
        The drive's load-dependent friction on the wave generator, μ of
        ``μ |τ| / N · tanh(ω_m / (N v_s))`` (dimensionless; ``nominal`` only, from a
        calibration, the fit's ``drive_load``); used by the rotor-balance blend
        (``controller.estimator.balance_blend_hz``, :mod:`hdforce.rotor_balance`). The
        simulated drive's own is ``transmission.friction.load``.
    """

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    K_fo: Positive
    C_f: Positive
    K_go: Positive
    C_g: Positive
    kinematic_error: Annotated[tuple[KinematicHarmonic, ...],
                               sequence("harmonics", MAX_KINEMATIC_HARMONICS)] = ()
    hysteresis: HysteresisParams = field(default_factory=HysteresisParams)
    load_friction: Annotated[float, Ge(0), Lt(1), NUM] = 0.0

    @property
    def paper_law_only(self) -> bool:
        """True when this is eqs. 9-13 and nothing else (no kinematic error, no hysteresis)."""
        return not self.kinematic_error and self.hysteresis.torque == 0.0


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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    link_viscous: NonNegative = 0.0
    link_coulomb: NonNegative = 0.0
    motor_viscous: NonNegative = 0.0
    motor_coulomb: NonNegative = 0.0
    coulomb_velocity_scale: Positive = 0.01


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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    motor_bits: Bits = 0
    link_bits: Bits = 0
    motor_noise_std: NonNegative = 0.0
    link_noise_std: NonNegative = 0.0
    publish_velocity: Annotated[bool, BOOL] = False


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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    K1: Positive
    K2: Positive
    K3: Positive
    T1: Positive
    T2: Positive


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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    coulomb: NonNegative = 0.0
    load: Annotated[float, Ge(0), Lt(1), NUM] = 0.0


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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    compliance: Annotated[Literal["paper", "catalog"], STR] = "paper"
    catalog: CatalogStiffness | None = None
    kinematic_error: Annotated[tuple[KinematicHarmonic, ...],
                               sequence("harmonics", MAX_KINEMATIC_HARMONICS)] = ()
    hysteresis: HysteresisParams = field(default_factory=HysteresisParams)
    damping: NonNegative = 0.0
    friction: DriveFrictionParams = field(default_factory=DriveFrictionParams)

    @property
    def ideal(self) -> bool:
        """True when the drive is the paper's law and nothing else."""
        return (self.compliance == "paper" and not self.kinematic_error
                and self.hysteresis.torque == 0.0 and self.damping == 0.0
                and self.friction.coulomb == 0.0 and self.friction.load == 0.0)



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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    length: Positive
    mass: Positive
    com: Number
    inertia: Positive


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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    name: Annotated[str, NAME]
    gear_ratio: Annotated[float, Gt(1), NUM]
    harmonic_drive: HarmonicDriveParams
    rotor_inertia: Positive
    motor_torque_limit: Positive
    link: LinkParams
    mounting: Annotated[Mounting, STR] = field(default="serial", kw_only=True)
    rotor_mass: Positive = field(default=0.1, kw_only=True)
    friction: FrictionParams = field(default_factory=FrictionParams, kw_only=True)
    encoders: EncoderParams = field(default_factory=EncoderParams, kw_only=True)
    transmission: TransmissionParams = field(default_factory=TransmissionParams, kw_only=True)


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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    modules: Annotated[tuple[ModuleParams, ...], non_empty_list("modules")]
    gravity: Annotated[tuple[Number, Number], number_list(2)]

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


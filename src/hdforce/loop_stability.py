"""Stability of the sampled loop that one joint module runs (issue 10, item 5), numpy/scipy.

What is linearized
------------------
One module ``i`` of a configuration, about an operating point of its task, in discrete time at
the control period ``T`` (``simulation.control_period``):

plant (continuous, then zero-order hold over ``T``)
    the link on its own axis and the rotor behind the harmonic drive, state
    ``x = [q, q̇, θ_m, θ̇_m]`` (rad, rad/s, motor rad, motor rad/s; perturbations)::

        M_ii q̈  = K_s δ + c_t δ̇ - k_q q - c_q q̇              (eq. 17, row i, linearized)
        J_m θ̈_m = τ_m - r (K_s δ + c_t δ̇) - k_ke θ_m - b_m θ̇_m  (rotor, motor side)
        δ = r θ_m - q,   r = 1/N + ke′(θ_0)                   (eq. 5 with the kinematic error)

    (plus, with a kinematic error, ``c_t ke″(θ_0) θ̇_0`` in ∂τ/∂θ_m: δ̇'s own curvature term)

    ``M_ii`` is the diagonal element of the chain's mass matrix at the operating angles (the
    module's own link and everything outboard of it, about its axis), ``k_q = ∂(M_ii q̈_0 +
    bias_i)/∂q_i`` and ``c_q = ∂(bias_i + F_i)/∂q̇_i`` (gravity, Coriolis and friction
    gradients, the other modules at their references), ``K_s = dτ/dδ`` the local slope of
    eq. 13 at the operating transmitted torque τ_0 (:meth:`hdforce.harmonic_drive.Compliance.
    stiffness`: it varies along the task), ``c_t`` the drive's structural damping, ``b_m`` the
    rotor's viscous friction plus the slope of its Coulomb term, ``ke′`` and ``k_ke = τ_0
    ke″(θ_0)`` from the slope and curvature of the drive's kinematic error at the operating
    motor angle θ_0 (0 on a data sheet; a calibrated module is told its unit's, and the law's
    estimate subtracts it, so a plant without it would show the law a phantom stiffness
    ``K_s N ke′`` of the link's rigid motion). These come from the *nominal*
    parameters by default (``source="nominal"``): the loop the controllers were designed for,
    the model they are told, and the one in which the torque estimate is exact; the nominal
    drive has no damping (``c_t = 0``: the controllers are told none). ``source="plant"``
    uses the configuration's true parameters instead (softer flexspline, heavier links, drive
    damping and internal friction; hysteresis left out), a robustness check of the same law
    against the plant it actually drives. Every source carries the kinematic error the module
    was *told* (``nominal.<joint>.harmonic_drive``), the plant's remainder is left out: it is
    a periodic function of the motor angle that the task sweeps at a few hertz (the 2x
    harmonic is at 2 N q̇ / 2π: 5.7 Hz for config a's joint2 at its 0.18 rad/s), faster than
    the slow modes a frozen-time stiffness ``K_s N ke′`` would move (0.2-0.3 Hz), so in the
    loop it is the disturbance the estimate's error counts, not a stiffness. (Taken as one,
    frozen at each point, the data sheet's loop on config a's plant would read 1.0022 at some
    points.) That argument fails where the link is slow: at a velocity reversal, or a link the
    constraint holds (config b's joint2), an untold kinematic error does act as that
    stiffness, and this check does not see it.
    ``"plant_micro"`` and
    ``"nominal_micro"`` are the same with the drive stiffened by its hysteresis element,
    ``K_s + σ_h`` (:func:`hysteresis_stiffness`): the drive vibrating within its hysteresis
    loop (docs/stability.md, "Micro-motion"). A calibrated law's own element is linearized
    the same way (:data:`ElementView`): held (as when saturated: its torque constant), against the
    ``nominal`` and ``plant`` plants, and at the centre of its loop, the spring ``σ_h`` on
    its input, against the ``*_micro`` ones. Micro-motion lasts only while the drive's
    deflection stays within the element's loop; for a module whose task moves it through the
    loop, a ``*_micro`` check counts only the modes whose natural period fits in that time
    (:func:`micro_motion_slow_limit`: about 0.5 s, modes above ~2 Hz, in config a) and
    reports what the slower ones, left to the ``nominal`` / ``plant`` checks, could do in it.
    The constraint torque τ_c is an exogenous input (``link="free"``): the module's decentralized
    view, in which everything the other modules and the surface do is a disturbance.
    ``link="locked"`` is the other limit, a link that a stiff constraint holds still (the other
    modules at their references): ``q ≡ q_0``, the plant is the rotor on the spring alone.
timing
    lockstep (``sim_bridge/hdforce_sim/bridge_node.py``, :mod:`hdforce.closed_loop`): the
    command computed from sample k is applied from t_k to t_k+1 (zero-order hold, no further
    delay), so ``x_k+1 = A_p x_k + B_p u_k`` with ``u_k`` a function of ``y_k``. The delay
    margin counts how many *extra* whole samples of command delay the loop tolerates (the
    real-time mode applies the latest command held, which can be one sample older).
law
    :meth:`hdforce.control_law.JointModuleLaw.update` itself, linearized by central finite
    differences on deep copies: its state ``s = [x_c (n_c), ∫e, z_τ, x̂_link, v̂_link,
    x̂_motor, v̂_motor, τ_m,prev, d̂_link, a_link(, h..)]`` (the LMI controller of eqs.
    45/57-60 from :func:`hdforce.controller_gains.gains_for`, the position integral, the force
    integral, both velocity observers of :mod:`hdforce.velocity_observer`, the previous command
    that eq. 14 uses in ``command`` mode, a model link observer's unmodelled acceleration and
    the link acceleration it is fed, and a calibrated module's hysteresis-element input filter)
    and its inputs ``y = [θ_m, q]`` (plus ``[θ̇_m, q̇]`` when
    the encoders publish velocities: the ideal configurations), giving
    ``s_k+1 = A_L s_k + B_L y_k``, ``u_k = C_L s_k + D_L y_k`` with the nominal model, the
    estimate of eq. 14, the feedforwards, the inner transmission loop (torque_gain, damping)
    and the friction compensation all inside.

Held fixed: the RBF weights and ω̂ (frozen at their reset values, zero: the adaptation is
slow against the loop and is not part of the linear loop), time (each point is a frozen-time
LTI loop: the task moves at 1 rad/s, the loop's modes are 1-100 Hz), the saturation (checked
inactive at each point: an error otherwise), and a calibrated module's hysteresis element, as
above (its input filter, :class:`hdforce.estimator.HysteresisInput`, is part of the state).

Hidden modes. Some modes of the linearized loop have an eigenvector with no plant part and no
command: the plant and the command never see them, whatever the gain or the delay on the
command. They are reported (``hidden``) and left out of the spectral radius, which is taken
over the modes visible in the plant state or the command (test: that part of the eigenvector,
every state measured in its finite-difference step, is below ``HIDDEN_TOLERANCE`` of the
whole). In the shipped realistic configurations there are three (a calibrated module's
element input filter adds its own one or two in the held view, where the command does not
read it): z = 1 exactly, because the
position integral ∫e and the force integral z_τ drive one actuator, so that at rest (plant at
the operating point, ``e = e_τ = 0``) any split of the command between the two integrals is an
equilibrium (a redundancy of the law's state, not a motion); and z = 0 twice, τ_prev, which
eq. 14 reads only in ``command`` mode. With the tracking link observer the realistic
configurations had until the model observer (``link_input: none``, 300 Hz like the motor's)
there were three more: a pair at |z| = 0.267, a combination of the two observers' identical
error modes that cancels in the command, and z = 0 for d̂_l and a_l, which only a model link
observer reads. In the ideal configurations, whose encoders publish velocities, the
observers run but are not used: all four of their modes are hidden.

Note on C_f: in eqs. 9-13 C_f is the flexspline's softening coefficient (1/N·m), not a
damping; it enters here through K_s. The nominal drive has no damping; the plant's
``transmission.damping`` is ``c_t`` of the ``plant`` check.

Figures: spectral radius (max over the points), the dominant mode (the visible eigenvalue
of largest modulus) and the least-damped oscillatory mode (frequency = damped frequency
``|Im s| / 2π`` with ``s = ln(z) / T``, damping ratio ``-Re s / |s|``), the gain margins (the
largest and the smallest scalar factor α on the command, ``u_applied = α u``, with spectral
radius < 1 on [1, α] or [α, 1], by bisection) and the delay margin (the largest number of
extra one-sample delays on the command with spectral radius < 1).
"""

from __future__ import annotations

import collections
import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from hdforce.baseline import FreeSpaceBaseline
from hdforce.config import Config, KinematicHarmonic, ModuleParams, RobotParams
from hdforce.constraints import make_constraint
from hdforce.control_law import JointModuleLaw, ModuleSample, has_held_tracker
from hdforce.dynamics import ChainDynamics
from hdforce.gains import Gains
from hdforce.harmonic_drive import Compliance
from hdforce.reference import ReferencePoint, TaskReference
from hdforce.velocity_observer import ModelVelocityObserver

FloatArray = NDArray[np.float64]
Source = Literal["nominal", "plant", "nominal_micro", "plant_micro"]
LinkModel = Literal["free", "locked"]
#: How a calibrated module's hysteresis element enters the law's linearization: ``held``
#: (saturated, its torque constant: the large motions of the task) or ``micro`` (at the centre
#: of its loop, a spring σ_h on its input: the drive vibrating within its hysteresis).
ElementView = Literal["held", "micro"]

#: Relative size of the plant + command part of an eigenvector below which a mode is hidden.
HIDDEN_TOLERANCE = 1e-6
#: Largest gain factor searched (each way) and largest extra delay counted.
GAIN_SEARCH_MAX = 1.0e3
DELAY_SEARCH_MAX = 200
#: Finite-difference steps of the law's state [x_c.., ∫e, z_τ, x̂_l, v̂_l, x̂_m, v̂_m, τ_prev,
#: d̂_l, a_l]
#: (the controller-state step is used for every x_c entry) and of its inputs.
_STATE_STEPS = (1e-7, 1e-8, 1e-6, 1e-7, 1e-6, 1e-5, 1e-4, 1e-6, 1e-3, 1e-3)
_INPUT_STEPS = (1e-5, 1e-7, 1e-4, 1e-6)          # θ_m, q, θ̇_m, q̇
#: ... and of a hysteresis element's input filter (HysteresisInput.state), by kind.
_HYSTERESIS_STEPS = {"link_tracker": (1e-7, 1e-6), "deflection_lowpass": (1e-7,)}
#: ... and of the rotor-balance blend's filters (RotorBalanceBlend.state): two torque filters
#: (N·m, link side), then the rotor acceleration's (rad/s², motor side).
_BALANCE_STEPS = (1e-3,) * 6 + (1.0,) * 3
_PLANT_SCALES = (1e-7, 1e-6, 1e-5, 1e-4)         # q, q̇, θ_m, θ̇_m
_COMMAND_SCALE = 1e-6


@dataclass(frozen=True)
class StateSpace:
    """A discrete-time LTI system ``x_k+1 = A x_k + B u_k``, ``y_k = C x_k + D u_k``.

    Attributes
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    C : ndarray, shape (p, n)
    D : ndarray, shape (p, m)
    dt : float
        Sample period (s).
    """

    A: FloatArray
    B: FloatArray
    C: FloatArray
    D: FloatArray
    dt: float


@dataclass(frozen=True)
class ModulePlant:
    """Linear parameters of one module's plant at an operating point (see the module doc).

    Attributes
    ----------
    inertia : float
        M_ii, the link-side inertia about the module's axis (kg·m²).
    link_stiffness : float
        k_q = ∂(M_ii q̈_0 + bias_i)/∂q_i (N·m/rad).
    link_damping : float
        c_q = ∂(bias_i + F_i)/∂q̇_i (N·m·s/rad).
    rotor_inertia : float
        J_m (kg·m², motor side).
    rotor_damping : float
        b_m, viscous plus the Coulomb slope (N·m·s/rad, motor side).
    drive_stiffness : float
        K_s = dτ/dδ at the operating torque, eq. 13 (N·m/rad, link side).
    drive_damping : float
        c_t on the deflection rate (N·m·s/rad, link side).
    gear_ratio : float
        N.
    kinematic_slope : float
        κ = ke′(θ_0), the slope of the drive's kinematic error at the operating motor angle
        (link rad per motor rad; 0 without a kinematic error): the deflection is
        ``δ = (1/N + κ) θ_m - q`` and the rotor feels ``(1/N + κ) τ``.
    kinematic_curvature : float
        ke″(θ_0) (link rad per motor rad²): the rotor's reaction ``(1/N + ke′(θ_m)) τ`` and
        the deflection rate ``(1/N + ke′(θ_m)) θ̇_m - q̇`` also change with θ_m.
    torque, motor_velocity : float
        τ_0 (N·m, link side) and θ̇_0 (rad/s) at the point, which those terms multiply.
    """

    inertia: float
    link_stiffness: float
    link_damping: float
    rotor_inertia: float
    rotor_damping: float
    drive_stiffness: float
    drive_damping: float
    gear_ratio: float
    kinematic_slope: float = 0.0
    kinematic_curvature: float = 0.0
    torque: float = 0.0
    motor_velocity: float = 0.0

    @property
    def motor_ratio(self) -> float:
        """``1/N + κ``: link-side deflection per motor radian at the point (rad/rad)."""
        return 1.0 / self.gear_ratio + self.kinematic_slope


@dataclass(frozen=True)
class OperatingPoint:
    """One point of the task at which the loop is linearized.

    Attributes
    ----------
    t : float
        Task time (s).
    q, qdot, qddot : float
        The module's reference angle (rad), velocity (rad/s), acceleration (rad/s²).
    tau : float
        Transmitted torque τ_0 = M_ii q̈ + bias_i + F_i - τ_d (N·m, link side).
    tau_d : float
        Desired constraint torque J_Φ,i f_d (N·m); 0 without force control.
    deflection : float
        δ_0 of eq. 13 at τ_0 (rad).
    plant : ModulePlant
        The linear plant parameters there.
    motor_angle, motor_velocity : float
        θ_0 (rad) and θ̇_0 (rad/s), motor side: the rotor angle at which the deflection is
        δ_0, ``θ_0 / N + ke(θ_0) - q_0 = δ_0`` (``θ_0 = N (q_0 + δ_0)`` without a kinematic
        error), and ``θ̇_0 = q̇_0 / (1/N + κ)``.
    """

    t: float
    q: float
    qdot: float
    qddot: float
    tau: float
    tau_d: float
    deflection: float
    plant: ModulePlant
    motor_angle: float
    motor_velocity: float


@dataclass(frozen=True)
class Mode:
    """One eigenvalue of the closed loop.

    Attributes
    ----------
    z : complex
        Discrete eigenvalue.
    magnitude : float
        |z|.
    frequency_hz : float
        Damped frequency |Im s| / 2π with s = ln(z)/T (Hz); 0 for a positive real z.
    damping : float
        Damping ratio -Re s / |s| (1 for a positive real z, negative when growing).
    """

    z: complex
    magnitude: float
    frequency_hz: float
    damping: float

    @staticmethod
    def of(z: complex, dt: float) -> Mode:
        """The mode of eigenvalue ``z`` at sample period ``dt`` (s)."""
        mag = abs(z)
        if mag == 0.0:
            return Mode(z=complex(z), magnitude=0.0, frequency_hz=math.inf, damping=1.0)
        s = complex(math.log(mag), math.atan2(z.imag, z.real)) / dt
        w = abs(s)
        zeta = -s.real / w if w > 0.0 else 1.0
        return Mode(z=complex(z), magnitude=mag, frequency_hz=abs(s.imag) / (2.0 * math.pi),
                    damping=zeta)


@dataclass(frozen=True)
class PointStability:
    """The loop at one operating point.

    Attributes
    ----------
    point : OperatingPoint
    spectral_radius : float
        Largest |z| of the visible modes.
    dominant : Mode
        The visible mode of largest |z|.
    least_damped : Mode or None
        The visible oscillatory mode of smallest damping ratio (None when all are real).
    hidden : tuple of complex
        Eigenvalues of the hidden modes (no plant, no command part).
    gain_margin_db : float
        20 log10 of the largest α >= 1 with spectral radius < 1 on [1, α] (inf: none found
        up to GAIN_SEARCH_MAX; nan when the loop is unstable at α = 1).
    gain_margin_low_db : float
        20 log10 of the smallest α <= 1 likewise (-inf: stable down to 1/GAIN_SEARCH_MAX).
    delay_margin : int
        Largest number of extra one-sample command delays with spectral radius < 1 for every
        delay up to it (-1 when unstable without; DELAY_SEARCH_MAX when none was found).
    slow_limit_hz : float
        Modes of natural frequency under this (Hz) are left out of every figure above
        (:func:`micro_motion_slow_limit`); 0: none.
    slow_modes : int
        How many visible modes that left out.
    slow_growth : float
        The largest factor by which one of them grows (> 1) or decays (< 1) in ``1 /
        slow_limit_hz`` seconds, the time the drive stays in micro-motion; 0 without one.
    """

    point: OperatingPoint
    spectral_radius: float
    dominant: Mode
    least_damped: Mode | None
    hidden: tuple[complex, ...]
    gain_margin_db: float
    gain_margin_low_db: float
    delay_margin: int
    slow_limit_hz: float = 0.0
    slow_modes: int = 0
    slow_growth: float = 0.0


@dataclass(frozen=True)
class ModuleStability:
    """The loop of one module over the task's points (worst case over the points).

    Attributes
    ----------
    joint : str
    source : {"nominal", "plant", "nominal_micro", "plant_micro"}
    link : {"free", "locked"}
    points : tuple of PointStability
    """

    joint: str
    source: Source
    link: LinkModel
    points: tuple[PointStability, ...] = field(repr=False)

    @property
    def worst(self) -> PointStability:
        """The point of largest spectral radius."""
        return max(self.points, key=lambda p: p.spectral_radius)

    @property
    def spectral_radius(self) -> float:
        """Max over the points."""
        return self.worst.spectral_radius

    @property
    def stable(self) -> bool:
        """Spectral radius < 1 at every point."""
        return self.spectral_radius < 1.0

    @property
    def gain_margin_db(self) -> float:
        """Min over the points (dB); nan when a point is unstable."""
        return min(p.gain_margin_db for p in self.points) if self.stable else math.nan

    @property
    def gain_margin_low_db(self) -> float:
        """Max over the points (dB), the largest of the lower limits; nan when unstable."""
        return max(p.gain_margin_low_db for p in self.points) if self.stable else math.nan

    @property
    def delay_margin(self) -> int:
        """Min over the points (samples)."""
        return min(p.delay_margin for p in self.points)

    @property
    def least_damped(self) -> Mode | None:
        """The least-damped oscillatory mode over the points."""
        modes = [p.least_damped for p in self.points if p.least_damped is not None]
        return min(modes, key=lambda m: m.damping) if modes else None

    def summary(self) -> str:
        """The ``loop: ...`` line of ``hdforce gains``."""
        d = self.worst.dominant
        mark = "" if self.stable else " (UNSTABLE)"
        text = (f"loop: spectral radius {self.spectral_radius:.6f}{mark}, gain margin "
                f"{_db(self.gain_margin_db)} dB (lower {_db(self.gain_margin_low_db)} dB), "
                f"delay margin {_samples(self.delay_margin)} samples; dominant mode "
                f"{d.frequency_hz:.3g} Hz, damping {d.damping:.3g}")
        ld = self.least_damped
        if ld is not None:
            text += f"; least damped {ld.frequency_hz:.3g} Hz, damping {ld.damping:.3g}"
        limit = self.slow_limit_hz
        if limit > 0.0:
            text += (f"; modes under {limit:.3g} Hz left to the large-motion checks (the drive "
                     f"stays in micro-motion for {1.0 / limit:.3g} s at most")
            n = max(p.slow_modes for p in self.points)
            if n:
                text += f", in which the fastest-growing of them grows {self.slow_growth:.3g}x"
            text += ")"
        return text

    @property
    def slow_limit_hz(self) -> float:
        """:attr:`PointStability.slow_limit_hz` (the same at every point)."""
        return max(p.slow_limit_hz for p in self.points)

    @property
    def slow_growth(self) -> float:
        """Max of :attr:`PointStability.slow_growth` over the points."""
        return max(p.slow_growth for p in self.points)

    def to_dict(self) -> dict[str, Any]:
        """The YAML-ready figures of this check."""
        d = self.worst.dominant
        ld = self.least_damped
        out: dict[str, Any] = {
            "model": variant_label(self.source, self.link),
            "times_s": [round(p.point.t, 6) for p in self.points],
            "spectral_radius": float(self.spectral_radius),
            "spectral_radius_per_point": [float(p.spectral_radius) for p in self.points],
            "dominant_mode": {"frequency_hz": float(d.frequency_hz),
                              "damping": float(d.damping), "magnitude": float(d.magnitude)},
            "gain_margin_db": _finite_or_str(self.gain_margin_db),
            "gain_margin_low_db": _finite_or_str(self.gain_margin_low_db),
            "delay_margin_samples": int(self.delay_margin),
            "hidden_modes": [float(abs(z)) for z in self.worst.hidden],
        }
        if ld is not None:
            out["least_damped_mode"] = {"frequency_hz": float(ld.frequency_hz),
                                        "damping": float(ld.damping)}
        if self.slow_limit_hz > 0.0:
            out["slow_modes"] = {"under_hz": float(self.slow_limit_hz),
                                 "count": max(p.slow_modes for p in self.points),
                                 "growth": float(self.slow_growth)}
        return out


def variant_label(source: Source, link: LinkModel) -> str:
    """What a check linearizes, in words (``hdforce gains`` and the gains file)."""
    text = f"{_base(source)} parameters"
    if _micro(source):
        text += " with the drive stiffened by its hysteresis (micro-motion)"
    return f"{text}, {link} link"


def _finite_or_str(x: float) -> float | str:
    """A number, or the string of :func:`_db` for nan and a margin beyond the searched range."""
    return float(x) if math.isfinite(x) else _db(x)


def _db(x: float) -> str:
    if math.isnan(x):
        return "nan"
    if math.isinf(x):     # no crossing within the searched range
        bound = 20.0 * math.log10(GAIN_SEARCH_MAX)
        return f"> {bound:g}" if x > 0 else f"< {-bound:g}"
    return f"{x:.2f}"


def _samples(d: int) -> str:
    return f">= {d}" if d >= DELAY_SEARCH_MAX else str(d)


# ----------------------------------------------------------------------------------------
# Operating points and the plant


def task_times(config: Config, count: int = 8) -> list[float]:
    """``count`` times (s) spread over one period of the task after the smooth start.

    The period is 2π/ω of the slowest sinusoid among the references and the force (1 s of
    task when nothing is periodic).
    """
    omegas = [s.omega for s in config.task.references.values()
              if s.type == "sinusoid" and s.omega > 0.0]
    f = config.task.force
    if f.type == "sinusoid" and f.omega > 0.0:
        omegas.append(f.omega)
    period = 2.0 * math.pi / min(omegas) if omegas else 1.0
    start = float(config.task.smooth_start)
    return [start + period * k / count for k in range(count)]


def references(config: Config, times: Sequence[float], step: float = 0.01
               ) -> list[tuple[ReferencePoint, TaskReference]]:
    """The task's references at ``times`` (s, increasing), walked from t = 0 in ``step`` s so
    that an ``on_constraint`` module follows its branch as the running law does; with each, a
    copy of the walked :class:`TaskReference` (the warm start a law at that time has)."""
    ref = TaskReference(config)
    out: list[tuple[ReferencePoint, TaskReference]] = []
    t = 0.0
    for target in times:
        while t + step < target:
            t += step
            ref.at_lists(t)
        snapshot = copy.deepcopy(ref)
        out.append((ref.at(target), snapshot))
        t = target
    return out


def _base(source: Source) -> Literal["nominal", "plant"]:
    """The parameter set a source reads: ``nominal`` or ``plant``."""
    return "plant" if source in ("plant", "plant_micro") else "nominal"


def _micro(source: Source) -> bool:
    """Whether a source stiffens the drive by its hysteresis element."""
    return source in ("nominal_micro", "plant_micro")


def _robot(config: Config, source: Source) -> RobotParams:
    return config.nominal if _base(source) == "nominal" else config.plant


def hysteresis_stiffness(mod: ModuleParams, source: Source) -> float:
    """σ_h (N·m/rad) of the module's hysteresis element, 0 without one.

    ``plant`` sources read the simulated drive's ``transmission.hysteresis``, ``nominal`` ones
    the element a calibrated module was told (``harmonic_drive.hysteresis``). A Dahl element
    ``ż = σ_h (δ̇ - |δ̇| z / τ_h)`` that vibrates with a small amplitude about its state is a
    spring of stiffness ``σ_h (1 ∓ z/τ_h)`` each way, and a symmetric vibration drives z to
    the centre, where both are σ_h: the drive is ``K_s + σ_h`` stiff for micro-motion (up to
    ``K_s + 2 σ_h`` right after a reversal from saturation).
    """
    h = mod.transmission.hysteresis if _base(source) == "plant" else mod.harmonic_drive.hysteresis
    return float(h.stiffness) if h.torque > 0.0 else 0.0


def task_torque(config: Config, joint: str, baseline: FreeSpaceBaseline | None,
                step: float = 0.01) -> FloatArray:
    """The module's transmitted torque in the nominal model along one task period (N·m),
    every ``step`` s from the end of the smooth start (:func:`task_times`'s period):
    ``τ_free - J_Φ,i f_d`` with ``baseline`` (:func:`free_space_baseline`), 0 without one. The
    task reference is walked from t = 0 so that an on_constraint module follows its branch
    as the law does."""
    times = task_times(config)
    period = (times[1] - times[0]) * len(times)
    t0 = float(config.task.smooth_start)
    grid = np.arange(t0, t0 + period + 0.5 * step, step)
    i = config.nominal.index(joint)
    walker = TaskReference(config)
    tau = np.zeros(grid.size)
    t = 0.0
    while t + step < t0:
        t += step
        walker.at_lists(t)
    if baseline is None:
        return tau
    col = baseline.index(joint)
    for k, tk in enumerate(grid.tolist()):
        r = walker.at_lists(tk)
        tau[k] = baseline.at(col, tk) - float(r.J_phi[i]) * float(r.f_d)
    return tau


def _longest_window_within(values: FloatArray, band: float) -> int:
    """The most sample steps b - a of a window values[a..b] whose max - min is <= ``band``
    (two pointers with monotonic deques, O(n))."""
    best = 0
    lo_q: collections.deque[int] = collections.deque()
    hi_q: collections.deque[int] = collections.deque()
    a = 0
    for b in range(values.size):
        while lo_q and values[lo_q[-1]] >= values[b]:
            lo_q.pop()
        lo_q.append(b)
        while hi_q and values[hi_q[-1]] <= values[b]:
            hi_q.pop()
        hi_q.append(b)
        while values[hi_q[0]] - values[lo_q[0]] > band:
            a += 1
            if lo_q[0] < a:
                lo_q.popleft()
            if hi_q[0] < a:
                hi_q.popleft()
        best = max(best, b - a)
    return best


def micro_motion_dwell(config: Config, joint: str, source: Source,
                       baseline: FreeSpaceBaseline | None, step: float = 0.01,
                       torque: FloatArray | None = None) -> float:
    """The longest time (s) the module's drive stays in micro-motion along one task period;
    inf when it never leaves it (a held joint).

    The drive is in micro-motion while its deflection moves by less than its hysteresis
    element's loop width ``2 τ_h / σ_h`` (32 µrad for 0.8 N·m and 5·10⁴ N·m/rad): a
    transmitted torque that varies by less than ``2 τ_h K_s / σ_h``, with K_s the flexspline's
    stiffest slope along the task, ``K_fo (1 + (C_f τ_max)²)`` (eq. 9; a larger band, a longer
    time). The torque is :func:`task_torque` (``torque``, when given, is it, sampled every
    ``step`` s); the result is the longest window of it whose range is within the band.
    ``source`` chooses the element (:func:`hysteresis_stiffness`): 0 (no element) gives 0.
    """
    mod = _robot(config, source).module(joint)
    h = mod.transmission.hysteresis if _base(source) == "plant" else mod.harmonic_drive.hysteresis
    if not h.torque > 0.0:
        return 0.0
    tau = task_torque(config, joint, baseline, step) if torque is None else torque
    hd = mod.harmonic_drive
    k_s = hd.K_fo * (1.0 + (hd.C_f * float(np.max(np.abs(tau)))) ** 2)
    best = _longest_window_within(tau, 2.0 * h.torque * k_s / h.stiffness)
    return math.inf if best == tau.size - 1 else best * step


def micro_motion_slow_limit(config: Config, joint: str, source: Source,
                            baseline: FreeSpaceBaseline | None,
                            torque: FloatArray | None = None) -> float:
    """The frequency (Hz) under which a ``*_micro`` check leaves a mode to the large-motion
    checks: ``1 / micro_motion_dwell``, 0 for a drive that stays in micro-motion (a held
    joint) or a non-micro source. ``torque``: :func:`task_torque`, when already computed.

    The micro-motion linearization holds only while the drive stays within its element's
    loop (:func:`micro_motion_dwell`). A mode whose natural period is longer than that does
    not live in micro-motion: before one period is over the task's stroke has taken the
    element out of its loop, to the held element of the ``nominal`` / ``plant`` checks,
    which check it. What such a mode can do within the dwell is reported
    (:attr:`PointStability.slow_growth`).
    """
    if not _micro(source):
        return 0.0
    dwell = micro_motion_dwell(config, joint, source, baseline, torque=torque)
    if not dwell > 0.0 or math.isinf(dwell):
        return 0.0
    return 1.0 / dwell


def _link_force(dyn: ChainDynamics, mod: ModuleParams, i: int, ref: ReferencePoint,
                q: float, qdot: float, qddot: float) -> tuple[float, float]:
    """(M_ii, M_ii q̈ + bias_i + F_i) in kg·m² and N·m, the others at their references."""
    qv = ref.q_d.tolist()
    qdv = ref.qdot_d.tolist()
    qv[i] = q
    qdv[i] = qdot
    M_ii, rest = dyn.row(i, qv, qdv, ref.qddot_d.tolist())
    fr = mod.friction
    friction = fr.link_viscous * qdot + fr.link_coulomb * math.tanh(
        qdot / fr.coulomb_velocity_scale)
    return M_ii, M_ii * qddot + rest + friction


def _sech2(x: float) -> float:
    c = math.cosh(min(abs(x), 350.0))
    return 1.0 / (c * c)


def drive_stiffness(mod: ModuleParams, tau: float, source: Source) -> float:
    """dτ/dδ (N·m/rad) of the module's drive at transmitted torque ``tau`` (N·m): eq. 13's
    slope (eqs. 9 and 11 in series), or the catalog curve's segment for a plant drive with
    ``compliance: catalog``."""
    tr = mod.transmission
    if _base(source) == "plant" and tr.compliance == "catalog" and tr.catalog is not None:
        c = tr.catalog
        a = abs(tau)
        return float(c.K1 if a < c.T1 else (c.K2 if a < c.T2 else c.K3))
    return Compliance(mod.harmonic_drive, mod.gear_ratio).stiffness(tau)


def kinematic_error(harmonics: Sequence[KinematicHarmonic], theta: float
                    ) -> tuple[float, float, float]:
    """(ke(θ), ke′(θ), ke″(θ)) of ``ke(θ) = Σ a_h sin(h θ + p_h)`` at motor angle ``θ``
    (rad): link rad, link rad per motor rad, link rad per motor rad²."""
    ke = dke = ddke = 0.0
    for h in harmonics:
        arg = h.order * theta + h.phase
        ke += h.amplitude * math.sin(arg)
        dke += h.amplitude * h.order * math.cos(arg)
        ddke -= h.amplitude * h.order * h.order * math.sin(arg)
    return ke, dke, ddke


def motor_angle_at(harmonics: Sequence[KinematicHarmonic], gear_ratio: float,
                   link_side: float) -> tuple[float, float, float]:
    """The motor angle θ (rad) with ``θ / N + ke(θ) = link_side`` (rad), and ke′, ke″ there.

    Newton's method from ``N · link_side``; the map is monotonic while ``|ke′| < 1/N``
    (a kinematic error of 1 arcmin at order 2 is 2·10⁻⁴ against 1/N = 10⁻²).

    Raises
    ------
    ValueError
        When ``|ke′|`` reaches ``1/N`` (the drive would not be monotonic) or Newton does not
        converge.
    """
    inv_n = 1.0 / gear_ratio
    theta = gear_ratio * link_side
    for _ in range(50):
        ke, dke, _ = kinematic_error(harmonics, theta)
        slope = inv_n + dke
        if not slope > 0.0:
            raise ValueError(f"the kinematic error's slope ({dke:.3g}) reaches -1/N at motor "
                             f"angle {theta:.6g} rad: the drive is not monotonic")
        step = (theta * inv_n + ke - link_side) / slope
        theta -= step
        if abs(step) <= 1e-12 * max(1.0, abs(theta)):
            _, dke, ddke = kinematic_error(harmonics, theta)
            return theta, dke, ddke
    raise ValueError(f"no motor angle found for the link-side angle {link_side:.6g} rad")


def operating_point(config: Config, joint: str, ref: ReferencePoint, *,
                    source: Source = "nominal", force_control: bool = True) -> OperatingPoint:
    """Module ``joint``'s operating point at the reference ``ref`` (see the module doc).

    Parameters
    ----------
    config : Config
    joint : str
    ref : ReferencePoint
        :meth:`TaskReference.at` at the point's time.
    source : {"nominal", "plant", "nominal_micro", "plant_micro"}
        Which parameters the plant is built from; ``*_micro`` adds the drive's hysteresis
        stiffness σ_h to K_s (:func:`hysteresis_stiffness`).
    force_control : bool
        Whether the module controls the constraint force (τ_d = J_Φ,i f_d is then part of the
        operating torque: τ_0 = M_ii q̈ + bias_i + F_i - τ_d, eq. 17 with τ_c = τ_d).
    """
    robot = _robot(config, source)
    i = robot.index(joint)
    mod = robot.module(joint)
    dyn = ChainDynamics(robot)
    q0 = float(ref.q_d[i])
    qd0 = float(ref.qdot_d[i])
    qdd0 = float(ref.qddot_d[i])
    M_ii, demand = _link_force(dyn, mod, i, ref, q0, qd0, qdd0)
    tau_d = float(ref.J_phi[i]) * float(ref.f_d) if force_control else 0.0
    tau0 = demand - tau_d
    h = 1e-6
    k_q = (_link_force(dyn, mod, i, ref, q0 + h, qd0, qdd0)[1]
           - _link_force(dyn, mod, i, ref, q0 - h, qd0, qdd0)[1]) / (2.0 * h)
    c_q = (_link_force(dyn, mod, i, ref, q0, qd0 + h, qdd0)[1]
           - _link_force(dyn, mod, i, ref, q0, qd0 - h, qdd0)[1]) / (2.0 * h)
    N = mod.gear_ratio
    nom = config.nominal.module(joint)
    delta0 = Compliance(nom.harmonic_drive, nom.gear_ratio).deflection(tau0)
    # The kinematic error the module was told, for every source (see the module doc).
    theta0, kappa, curvature = motor_angle_at(nom.harmonic_drive.kinematic_error, N,
                                              q0 + delta0)
    w0 = qd0 / (1.0 / N + kappa)
    fr = mod.friction
    S = fr.coulomb_velocity_scale * N
    b_m = fr.motor_viscous + fr.motor_coulomb / S * _sech2(w0 / S)
    c_t = 0.0
    if _base(source) == "plant":
        tr = mod.transmission
        c_t = tr.damping
        b_m += (tr.friction.coulomb + tr.friction.load * abs(tau0) / N) / S * _sech2(w0 / S)
    K_s = drive_stiffness(mod, tau0, _base(source))
    if _micro(source):
        K_s += hysteresis_stiffness(mod, source)
    plant = ModulePlant(inertia=M_ii, link_stiffness=k_q, link_damping=c_q,
                        rotor_inertia=mod.rotor_inertia, rotor_damping=b_m,
                        drive_stiffness=K_s, drive_damping=c_t, gear_ratio=N,
                        kinematic_slope=kappa, kinematic_curvature=curvature, torque=tau0,
                        motor_velocity=w0)
    return OperatingPoint(t=float(ref.t), q=q0, qdot=qd0, qddot=qdd0, tau=tau0, tau_d=tau_d,
                          deflection=delta0, plant=plant, motor_angle=theta0, motor_velocity=w0)


def continuous_plant(p: ModulePlant, link: LinkModel = "free"
                     ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(A, B, C) of the continuous plant (see the module doc).

    Returns
    -------
    A : ndarray, shape (n, n)
        State ``[q, q̇, θ_m, θ̇_m]`` (n = 4), or ``[θ_m, θ̇_m]`` (n = 2) with ``link="locked"``
        (q ≡ q_0: the perturbation of the link is zero).
    B : ndarray, shape (n, 1)
        Input: the motor torque τ_m (N·m, motor side).
    C : ndarray, shape (4, n)
        Outputs ``[θ_m, q, θ̇_m, q̇]`` (the encoders' angles, then their velocities).
    """
    r = p.motor_ratio
    K = p.drive_stiffness
    c = p.drive_damping
    J = p.rotor_inertia
    # ∂τ_t/∂θ_m and the rotor's ∂(r(θ_m) τ_t)/∂θ_m, with the kinematic error's curvature
    dtau_dtheta = K * r + c * p.kinematic_curvature * p.motor_velocity
    rotor_stiffness = p.kinematic_curvature * p.torque + r * dtau_dtheta
    if link == "free":
        # τ_t = K (r θ - q) + c (r θ̇ - q̇), r = 1/N + κ  (eq. 13 linearized, the kinematic
        # error's slope κ and the drive's damping); the rotor feels r τ_t
        tq = np.array([-K, -c, dtau_dtheta, c * r])
        A = np.zeros((4, 4))
        A[0, 1] = 1.0
        A[2, 3] = 1.0
        A[1] = tq / p.inertia
        A[1, 0] -= p.link_stiffness / p.inertia
        A[1, 1] -= p.link_damping / p.inertia
        A[3] = -tq * r / J
        A[3, 2] = -rotor_stiffness / J
        A[3, 3] -= p.rotor_damping / J
        B = np.zeros((4, 1))
        B[3, 0] = 1.0 / J
        C = np.zeros((4, 4))
        C[0, 2] = C[1, 0] = C[2, 3] = C[3, 1] = 1.0
        return A, B, C
    if link != "locked":
        raise ValueError(f"link must be 'free' or 'locked', got {link!r}")
    A = np.array([[0.0, 1.0],
                  [-rotor_stiffness / J, -(c * r * r + p.rotor_damping) / J]])
    B = np.array([[0.0], [1.0 / J]])
    C = np.zeros((4, 2))
    C[0, 0] = C[2, 1] = 1.0
    return A, B, C


def zero_order_hold(A: FloatArray, B: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """(A_d, B_d) of ``ẋ = A x + B u`` with ``u`` held over ``dt`` s (expm of the augmented
    matrix ``[[A, B], [0, 0]] dt``)."""
    n, m = B.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = A * dt
    big[:n, n:] = B * dt
    E = scipy.linalg.expm(big)
    return E[:n, :n].copy(), E[:n, n:].copy()


def discrete_plant(p: ModulePlant, dt: float, link: LinkModel = "free",
                   velocities: bool = False) -> StateSpace:
    """The plant sampled at ``dt`` s with a zero-order hold; outputs ``[θ_m, q]`` (plus
    ``[θ̇_m, q̇]`` with ``velocities``), D = 0."""
    A, B, C = continuous_plant(p, link)
    Ad, Bd = zero_order_hold(A, B, dt)
    Cy = C if velocities else C[:2]
    return StateSpace(A=Ad, B=Bd, C=Cy.copy(), D=np.zeros((Cy.shape[0], 1)), dt=dt)


# ----------------------------------------------------------------------------------------
# The law


def free_space_baseline(config: Config, duration: float, step: float = 0.01
                        ) -> FreeSpaceBaseline:
    """A free-space baseline τ_free(t) from the nominal model along the task (the torque a
    perfect free-space run of the same references needs), every ``step`` s up to
    ``duration`` s. Only its value at the operating point matters (it sets where z_τ sits);
    the linearization does not depend on it."""
    t = np.arange(0.0, duration + step, step)
    robot = config.nominal
    dyn = ChainDynamics(robot)
    names = robot.names
    tau = np.zeros((t.size, len(names)))
    walker = TaskReference(config)
    for k, tk in enumerate(t.tolist()):
        ref = walker.at(tk)
        for i, j in enumerate(names):
            tau[k, i] = _link_force(dyn, robot.module(j), i, ref, float(ref.q_d[i]),
                                    float(ref.qdot_d[i]), float(ref.qddot_d[i]))[1]
    return FreeSpaceBaseline(time=t, torque=tau, names=tuple(names),
                             fingerprint="loop_stability:nominal")


def law_state(law: JointModuleLaw) -> FloatArray:
    """The law's linearized state ``[x_c.., ∫e, z_τ, x̂_l, v̂_l, x̂_m, v̂_m, τ_prev, d̂_l, a_l
    (, h..)]`` (d̂_l: a ``torque`` link observer's unmodelled acceleration, 0 for a tracking
    observer; a_l: the link acceleration the law holds for that observer's next prediction;
    h: a calibrated module's hysteresis-element input filter, :attr:`hdforce.estimator.
    HysteresisInput.state`: its tracker's (q̂, q̂̇) or its low-pass's output; then, with the
    rotor-balance blend, its nine filter states, :attr:`hdforce.rotor_balance.
    RotorBalanceBlend.state`)."""
    lo, mo = law.link_observer, law.motor_observer
    hys = law.estimator.hysteresis_input
    return np.array([*law.x_c.tolist(), law.e_int, law.z_tau, lo.angle, lo.velocity,
                     mo.angle, mo.velocity, law.last_motor_torque,
                     lo.disturbance if isinstance(lo, ModelVelocityObserver) else 0.0,
                     law.link_accel, *(hys.state if hys is not None else ()),
                     *(law.balance.state if law.balance is not None else ())])


def set_law_state(law: JointModuleLaw, s: FloatArray) -> None:
    """Write :func:`law_state` values back into ``law``."""
    nc = law.nc
    law.x_c[:] = s[:nc]
    law.e_int = float(s[nc])
    law.z_tau = float(s[nc + 1])
    lo, mo = law.link_observer, law.motor_observer
    lo.initialized = True
    lo.angle = float(s[nc + 2])
    lo.velocity = float(s[nc + 3])
    mo.initialized = True
    mo.angle = float(s[nc + 4])
    mo.velocity = float(s[nc + 5])
    law.last_motor_torque = float(s[nc + 6])
    if isinstance(lo, ModelVelocityObserver):
        lo.disturbance = float(s[nc + 7])
    law.link_accel = float(s[nc + 8])
    hys = law.estimator.hysteresis_input
    k = nc + 9
    if hys is not None:
        n_h = len(hys.state)
        hys.set_state(tuple(float(v) for v in s[k:k + n_h]))
        k += n_h
    if law.balance is not None:
        law.balance.set_state(tuple(float(v) for v in s[k:]))


def law_steps(law: JointModuleLaw) -> FloatArray:
    """The finite-difference steps of :func:`law_state`'s entries (its natural scales)."""
    hys = law.estimator.hysteresis_input
    extra = [] if hys is None else \
        list(_HYSTERESIS_STEPS[hys.kind]) * (2 if hys.has_held_tracker else 1)
    if law.balance is not None:
        extra += list(_BALANCE_STEPS)
    return np.array([_STATE_STEPS[0]] * law.nc + list(_STATE_STEPS[1:]) + extra)


def _frozen(*args: object) -> None:
    """Stands in for :meth:`RbfCompensator.adapt`: the weights stay where they are."""


def copy_law(law: JointModuleLaw) -> JointModuleLaw:
    """A deep copy of ``law`` that shares its read-only parts (configuration, gains,
    baseline, nominal model, constraint, the RBF compensator once frozen by :func:`law_at`):
    every state it updates is its own."""
    # Looked up by name with a default: a part that is renamed is then copied, not shared
    # (slower, never wrong), except the RBF compensator, which law_at freezes.
    parts = [(law, "config"), (law, "gains"), (law, "baseline"), (law, "nominal"),
             (law, "constraint"), (law.reference, "constraint"), (law.reference, "task"),
             (law.reference, "signals"), (law.rbf, "params"), (law.estimator, "compliance")]
    shared: list[object] = [getattr(o, name, None) for o, name in parts] + [law.rbf]
    memo: dict[int, Any] = {id(o): o for o in shared if o is not None}
    return copy.deepcopy(law, memo)


def _sample(t: float, y: FloatArray) -> ModuleSample:
    if y.size == 4:
        return ModuleSample(stamp=t, motor_angle=float(y[0]), link_angle=float(y[1]),
                            motor_velocity=float(y[2]), link_velocity=float(y[3]))
    return ModuleSample(stamp=t, motor_angle=float(y[0]), link_angle=float(y[1]))


def law_at(config: Config, joint: str, gains: Gains, baseline: FreeSpaceBaseline | None,
           op: OperatingPoint, ref_warm: TaskReference | None = None,
           element: ElementView = "held", contact: bool = False
           ) -> tuple[JointModuleLaw, FloatArray, FloatArray]:
    """A law placed at the operating point: (law, state s_0, input y_0).

    ``contact`` selects, for a module with a held link's tracker
    (:func:`hdforce.control_law.has_held_tracker`), the tracker its law drives the element
    with: the held one in contact (the check of a locked link), the regular one when contact
    is lost (a free link); it is ignored for any other module.

    ``element`` (:data:`ElementView`): a calibrated hysteresis element is held (its state
    reset to z = 0 with no previous input, so that it does not move: only its being constant
    matters to the linearization), or made the small-motion spring about the operating input
    (``"micro"``, :meth:`hdforce.estimator.TorqueEstimator.small_motion_element`).
    The observers hold the state that predicts the operating angles exactly
    (``x̂ = q_0 - T q̇_0``, ``v̂ = q̇_0``, likewise the motor at the point's ``θ_0``, ``θ̇_0``), the
    controller and the integrals are zero, τ_prev is the law's own command there, and the
    RBF compensator no longer adapts (its weights stay at their reset values).

    Raises
    ------
    ValueError
        When the command saturates or the torque estimate is flagged at the point.
    """
    law = JointModuleLaw(config, joint, gains, baseline)
    dt = config.simulation.control_period
    law._discretize(dt)          # once, so that no copy recomputes the controller's ZOH
    law.rbf.adapt = _frozen      # type: ignore[method-assign,assignment]  # weights held
    if ref_warm is not None:
        law.reference = copy.deepcopy(ref_warm)
    theta0 = op.motor_angle
    w0 = op.motor_velocity
    nc = law.nc
    hys = law.estimator.hysteresis_input
    s0 = np.zeros(law_state(law).size)
    s0[nc + 2] = op.q - dt * op.qdot
    s0[nc + 3] = op.qdot
    s0[nc + 4] = theta0 - dt * w0
    s0[nc + 5] = w0
    if hys is not None:      # the element's input filter, settled on the operating angles
        settled = ((op.q - dt * op.qdot, op.qdot) * (2 if hys.has_held_tracker else 1)
                   if hys.kind == "link_tracker"
                   else (theta0 / op.plant.gear_ratio - op.q,))
        s0[nc + 9:nc + 9 + len(settled)] = settled
        if hys.has_held_tracker:     # in contact (a locked link) or not (a free one)
            hys.select_held(contact)
    law.estimator.set_element_state(math.nan, 0.0)   # held: the next sample only starts it
    velocities = config.plant.module(joint).encoders.publish_velocity
    y0 = np.array([theta0, op.q, w0, op.qdot] if velocities else [theta0, op.q])
    for _ in range(3):       # τ_prev = the command itself (matters in "command" mode only)
        if law.balance is not None:      # the blend's filters at rest on the operating inputs
            probe = copy_law(law)
            set_law_state(probe, s0)
            tau_c = probe.estimator.estimate(theta0, op.q, float(s0[nc + 6])).tau
            s0[-9:] = law.balance.settled_state(tau_c, theta0)
        trial = copy_law(law)
        set_law_state(trial, s0)
        cmd = trial.update(_sample(op.t, y0), dt)
        s0[nc + 6] = cmd.motor_torque
        # The link acceleration the law holds there, and (a ``torque`` link observer) the
        # disturbance that cancels it, so that the observer predicts the operating angles.
        s0[nc + 8] = trial.link_accel
        if isinstance(law.link_observer, ModelVelocityObserver):
            s0[nc + 7] = -trial.link_accel
    if cmd.telemetry.saturated or cmd.telemetry.estimate_flag:
        raise ValueError(f"{joint}: at t = {op.t:g} s the motor command "
                         f"({cmd.motor_torque:.4g} N·m) saturates or the torque estimate is "
                         f"flagged: the loop is not linear there")
    if hys is not None and element == "micro":
        # The element at the centre of its loop, about the operating input: the spring
        # z = σ_h (x - x_0) it is for small motions.
        law.estimator.small_motion_element(trial.estimator.element_state[0])
    set_law_state(law, s0)
    return law, s0, y0


def linearize_law(law: JointModuleLaw, s0: FloatArray, y0: FloatArray, t: float, dt: float
                  ) -> StateSpace:
    """(A_L, B_L, C_L, D_L) of ``JointModuleLaw.update`` at (s_0, y_0), stamp ``t``, period
    ``dt``, by central differences on copies (:func:`copy_law`) of ``law``.

    Returns
    -------
    StateSpace
        A: (n_s, n_s), B: (n_s, n_y), C: (1, n_s), D: (1, n_y); state as :func:`law_state`,
        input ``[θ_m, q(, θ̇_m, q̇)]`` (rad, rad(/s)), output τ_m (N·m, motor side).
    """
    hs = law_steps(law)
    hy = np.array(_INPUT_STEPS[:y0.size])

    def run(s: FloatArray, y: FloatArray) -> tuple[FloatArray, float]:
        trial = copy_law(law)
        set_law_state(trial, s)
        cmd = trial.update(_sample(t, y), dt)
        return law_state(trial), cmd.motor_torque

    ns, ny = s0.size, y0.size
    A = np.zeros((ns, ns))
    B = np.zeros((ns, ny))
    C = np.zeros((1, ns))
    D = np.zeros((1, ny))
    for j in range(ns):
        e = np.zeros(ns)
        e[j] = hs[j]
        sp, up = run(s0 + e, y0)
        sm, um = run(s0 - e, y0)
        A[:, j] = (sp - sm) / (2.0 * hs[j])
        C[0, j] = (up - um) / (2.0 * hs[j])
    for j in range(ny):
        e = np.zeros(ny)
        e[j] = hy[j]
        sp, up = run(s0, y0 + e)
        sm, um = run(s0, y0 - e)
        B[:, j] = (sp - sm) / (2.0 * hy[j])
        D[0, j] = (up - um) / (2.0 * hy[j])
    return StateSpace(A=A, B=B, C=C, D=D, dt=dt)


# ----------------------------------------------------------------------------------------
# The closed loop


def closed_loop(plant: StateSpace, law: StateSpace, gain: float = 1.0, delay: int = 0
                ) -> FloatArray:
    """The closed-loop matrix of plant and law with ``u_applied,k = gain · u_k-delay``.

    State ``[x (n_p), s (n_L), w_1..w_delay]`` with ``w_j`` the command computed j samples
    ago; ``u_k = C_L s_k + D_L C_p x_k`` (the law answers y_k = C_p x_k; D_p = 0).

    Returns
    -------
    ndarray, shape (n_p + n_L + delay, n_p + n_L + delay)
    """
    Ap, Bp, Cp = plant.A, plant.B, plant.C
    AL, BL, CL, DL = law.A, law.B, law.C, law.D
    n_p, n_l = Ap.shape[0], AL.shape[0]
    n = n_p + n_l + delay
    M = np.zeros((n, n))
    u_x = DL @ Cp                      # (1, n_p): the command's dependence on x
    M[n_p:n_p + n_l, :n_p] = BL @ Cp
    M[n_p:n_p + n_l, n_p:n_p + n_l] = AL
    if delay == 0:
        M[:n_p, :n_p] = Ap + gain * Bp @ u_x
        M[:n_p, n_p:n_p + n_l] = gain * Bp @ CL
    else:
        M[:n_p, :n_p] = Ap
        M[:n_p, n - 1] = gain * Bp[:, 0]
        r = n_p + n_l                  # w_1 = u_k
        M[r, :n_p] = u_x[0]
        M[r, n_p:n_p + n_l] = CL[0]
        for j in range(1, delay):
            M[r + j, r + j - 1] = 1.0
    return M


def _scales(n_p: int, steps: FloatArray) -> FloatArray:
    plant = _PLANT_SCALES if n_p == 4 else _PLANT_SCALES[2:]
    return np.concatenate([np.array(plant), steps])


def modes(plant: StateSpace, law: StateSpace, steps: FloatArray
          ) -> tuple[list[complex], list[complex]]:
    """(visible, hidden) eigenvalues of the loop at gain 1, no extra delay.

    A mode is hidden when its eigenvector's plant part and command ``u = C_L s + D_L C_p x``
    are below ``HIDDEN_TOLERANCE`` of the whole, every state measured in its
    finite-difference step (so that all count in comparable units).
    """
    M = closed_loop(plant, law)
    n_p = plant.A.shape[0]
    u_row = np.concatenate([(law.D @ plant.C)[0], law.C[0]])
    scales = _scales(n_p, steps)
    w, V = np.linalg.eig(M)
    visible: list[complex] = []
    hidden: list[complex] = []
    for k in range(w.size):
        v = V[:, k] / scales
        u = abs(u_row @ V[:, k]) / _COMMAND_SCALE
        seen = math.sqrt(float(np.sum(np.abs(v[:n_p]) ** 2)) + u * u)
        total = float(np.linalg.norm(v)) + u
        (hidden if seen < HIDDEN_TOLERANCE * total else visible).append(complex(w[k]))
    return visible, hidden


def visible_radius(M: FloatArray, hidden: Sequence[complex], slow_limit: float = 0.0
                   ) -> float:
    """Largest |z| of ``M``'s eigenvalues once each hidden eigenvalue is taken out (the
    nearest one: a hidden mode has no command, so neither a gain nor a delay on the command
    moves it), and, with ``slow_limit`` > 0, every eigenvalue with ``|ln z| < slow_limit``
    (a mode slower than that, in 1/sample: :func:`is_slow`); 0 when none is left."""
    w = list(np.linalg.eigvals(M))
    for h in hidden:
        k = min(range(len(w)), key=lambda j: abs(w[j] - h))
        w.pop(k)
    return float(max((abs(z) for z in w if not is_slow(complex(z), slow_limit)), default=0.0))


def is_slow(z: complex, slow_limit: float) -> bool:
    """Whether the mode of eigenvalue ``z`` is slower than ``slow_limit`` (``|ln z|``, the
    mode's ``|s| T``: natural frequency times the sample period); never with 0."""
    if slow_limit <= 0.0 or z == 0:
        return False
    return abs(complex(math.log(abs(z)), math.atan2(z.imag, z.real))) < slow_limit


def spectral_radius(plant: StateSpace, law: StateSpace, steps: FloatArray,
                    gain: float = 1.0, delay: int = 0, slow_limit: float = 0.0) -> float:
    """Largest |z| of the visible modes of the loop with ``gain`` and ``delay`` (samples),
    those slower than ``slow_limit`` (:func:`is_slow`) left out."""
    _, hidden = modes(plant, law, steps)
    return visible_radius(closed_loop(plant, law, gain, delay), hidden, slow_limit)


def _bisect(stable: Callable[[float], bool], good: float, bad: float, rel: float = 1e-3
            ) -> float:
    while abs(bad - good) > rel * good:
        mid = math.sqrt(good * bad)
        if stable(mid):
            good = mid
        else:
            bad = mid
    return good


def gain_margins(plant: StateSpace, law: StateSpace, hidden: Sequence[complex],
                 slow_limit: float = 0.0) -> tuple[float, float]:
    """(upper, lower) gain margins in dB (see :class:`PointStability`); ``hidden`` are the
    hidden eigenvalues of the loop (:func:`modes`), ``slow_limit`` as :func:`visible_radius`."""
    def stable(a: float) -> bool:
        return visible_radius(closed_loop(plant, law, a), hidden, slow_limit) < 1.0

    if not stable(1.0):
        return math.nan, math.nan
    out: list[float] = []
    for factor in (2.0, 0.5):
        a = 1.0
        found = math.inf if factor > 1 else 0.0
        while 1.0 / GAIN_SEARCH_MAX <= a * factor <= GAIN_SEARCH_MAX:
            if not stable(a * factor):
                found = _bisect(stable, a, a * factor)
                break
            a *= factor
        out.append(20.0 * math.log10(found) if 0.0 < found < math.inf else
                   (math.inf if found == math.inf else -math.inf))
    return out[0], out[1]


def delay_margin(plant: StateSpace, law: StateSpace, hidden: Sequence[complex],
                 slow_limit: float = 0.0) -> int:
    """Largest d with spectral radius < 1 for every extra command delay 0..d (samples);
    ``slow_limit`` as :func:`visible_radius`."""
    if visible_radius(closed_loop(plant, law), hidden, slow_limit) >= 1.0:
        return -1
    for d in range(1, DELAY_SEARCH_MAX + 1):
        if visible_radius(closed_loop(plant, law, 1.0, d), hidden, slow_limit) >= 1.0:
            return d - 1
    return DELAY_SEARCH_MAX


def analyze_point(plant: StateSpace, law: StateSpace, steps: FloatArray, op: OperatingPoint,
                  margins: bool = True, slow_limit_hz: float = 0.0) -> PointStability:
    """Spectral radius, modes and margins of one linearized loop; with ``slow_limit_hz`` > 0
    the modes of natural frequency under it are left out of all of them (:func:`is_slow`:
    :func:`micro_motion_slow_limit`)."""
    vis, hid = modes(plant, law, steps)
    dt = plant.dt
    slow_limit = 2.0 * math.pi * slow_limit_hz * dt
    counted = [z for z in vis if not is_slow(z, slow_limit)]
    if not counted:
        raise ValueError(f"no mode of the loop is faster than {slow_limit_hz:g} Hz")
    all_modes = [Mode.of(z, dt) for z in counted]
    dominant = max(all_modes, key=lambda m: m.magnitude)
    osc = [m for m in all_modes if m.z.imag > 0.0]
    least = min(osc, key=lambda m: m.damping) if osc else None
    gm, gl = gain_margins(plant, law, hid, slow_limit) if margins else (math.nan, math.nan)
    dm = delay_margin(plant, law, hid, slow_limit) if margins else -1
    slow = [z for z in vis if is_slow(z, slow_limit)]
    growth = max((abs(z) ** (1.0 / (slow_limit_hz * dt)) for z in slow), default=0.0)
    return PointStability(point=op, spectral_radius=dominant.magnitude, dominant=dominant,
                          least_damped=least, hidden=tuple(hid), gain_margin_db=gm,
                          gain_margin_low_db=gl, delay_margin=dm,
                          slow_limit_hz=slow_limit_hz, slow_modes=len(slow),
                          slow_growth=growth)


# ----------------------------------------------------------------------------------------
# Whole modules

Variant = tuple[Source, LinkModel]
#: What :func:`analyze_module` checks by default: the nominal loop with a free link, the same
#: with the link held by the constraint (only for a module the constraint involves), the
#: nominal law on the configuration's true plant parameters, and both again for micro-motion,
#: the drive stiffened by its hysteresis element (:func:`hysteresis_stiffness`; only where the
#: source has one: a calibrated module's own element, the simulated drive's).
VARIANTS: tuple[Variant, ...] = (("nominal", "free"), ("nominal", "locked"), ("plant", "free"),
                                 ("nominal_micro", "free"), ("plant_micro", "free"))


def _linearized_law(config: Config, joint: str, gains: Gains,
                    baseline: FreeSpaceBaseline | None, ref: ReferencePoint,
                    warm: TaskReference, constrained: bool, element: ElementView = "held",
                    contact: bool = False
                    ) -> tuple[StateSpace, OperatingPoint, FloatArray, bool]:
    op = operating_point(config, joint, ref, source="nominal", force_control=constrained)
    law, s0, y0 = law_at(config, joint, gains, baseline, op, warm, element, contact)
    L = linearize_law(law, s0, y0, ref.t, config.simulation.control_period)
    return L, op, law_steps(law), y0.size == 4


def element_view(source: Source) -> ElementView:
    """How the law's hysteresis element is linearized for a source (:data:`ElementView`):
    ``micro`` for the micro-motion checks, whose plant is stiffened by its element too."""
    return "micro" if _micro(source) else "held"


def linearize(config: Config, joint: str, gains: Gains, t: float, *,
              source: Source = "nominal", link: LinkModel = "free"
              ) -> tuple[StateSpace, StateSpace, OperatingPoint, FloatArray]:
    """Plant and law of module ``joint`` linearized at task time ``t`` (s).

    Returns
    -------
    (plant, law, op, steps)
        The discrete plant (:func:`discrete_plant`), the law (:func:`linearize_law`, at its
        nominal operating point), the plant's operating point and the law state's scales.
    """
    constrained = make_constraint(config.constraint, config.nominal).active
    baseline = free_space_baseline(config, t + 1.0) if constrained else None
    ((ref, warm),) = references(config, [t])
    L, op, steps, velocities = _linearized_law(config, joint, gains, baseline, ref, warm,
                                               constrained, element_view(source),
                                               link == "locked")
    op_v = op if source == "nominal" else operating_point(
        config, joint, ref, source=source, force_control=constrained)
    P = discrete_plant(op_v.plant, config.simulation.control_period, link, velocities)
    return P, L, op_v, steps


def analyze_module(config: Config, joint: str, gains: Gains, *,
                   variants: Sequence[Variant] = VARIANTS,
                   times: Sequence[float] | None = None, margins: bool = True,
                   baseline: FreeSpaceBaseline | None = None
                   ) -> dict[Variant, ModuleStability]:
    """The loop of module ``joint`` at ``times`` (default :func:`task_times`: 8 points).

    The law is linearized once per point and :data:`ElementView` needed (a calibrated
    module's element: held, and at the centre of its loop for the ``*_micro`` variants), at
    its own (nominal) operating point, and closed
    with each variant's plant. ``("nominal", "locked")`` is skipped for a module whose
    constraint Jacobian column J_Φ,i is zero at every point (the constraint does not hold it),
    ``("plant", ...)`` when the plant's parameters are the nominal ones (the same loop), a
    ``*_micro`` variant when its source has no hysteresis element for this module.
    ``baseline`` (default :func:`free_space_baseline`, made here) is τ_free of the
    constrained configurations; it must cover ``times``.

    Returns
    -------
    dict
        (source, link) -> :class:`ModuleStability`, in the order of ``variants``.
    """
    ts = list(times) if times is not None else task_times(config)
    dt = config.simulation.control_period
    constrained = make_constraint(config.constraint, config.nominal).active
    if constrained and baseline is None:
        baseline = free_space_baseline(config, max(ts) + 1.0)
    if not constrained:
        baseline = None
    i = config.nominal.index(joint)
    walked = references(config, ts)
    held = constrained and any(abs(float(r.J_phi[i])) > 1e-9 for r, _ in walked)
    same_plant = config.plant == config.nominal
    # A module whose law switches to a held link's tracker in contact: its micro-motion
    # checks with the link held as well (the law in contact), beside the free-link ones
    # (the law after contact is lost).
    held_tracker = constrained and has_held_tracker(config, joint)
    if held_tracker:
        variants = list(variants) + [(src, "locked") for src, link in variants
                                     if _micro(src) and link == "free"
                                     and (src, "locked") not in variants]
    todo = [v for v in variants if (v[1] == "free" or held)
            and not (v[0] == "plant" and same_plant)
            and not (_micro(v[0]) and hysteresis_stiffness(
                _robot(config, v[0]).module(joint), v[0]) == 0.0)]
    points: dict[Variant, list[PointStability]] = {v: [] for v in todo}
    # A module told no hysteresis element linearizes to the same law either way.
    told_element = config.nominal.module(joint).harmonic_drive.hysteresis.torque > 0.0

    def view(source: Source) -> ElementView:
        return element_view(source) if told_element else "held"

    micro = {src for src, _ in todo if _micro(src)}
    torque = task_torque(config, joint, baseline) if micro else None   # once per module
    limits = {src: micro_motion_slow_limit(config, joint, src, baseline, torque)
              for src, _ in todo}
    def key(source: Source, link: LinkModel) -> tuple[ElementView, bool]:
        return view(source), held_tracker and link == "locked"

    for ref, warm in walked:
        laws = {k: _linearized_law(config, joint, gains, baseline, ref, warm, constrained,
                                   k[0], k[1])
                for k in sorted({key(src, link) for src, link in todo})}
        for source, link in todo:
            L, op, steps, velocities = laws[key(source, link)]
            op_v = op if source == "nominal" else operating_point(
                config, joint, ref, source=source, force_control=constrained)
            P = discrete_plant(op_v.plant, dt, link, velocities)
            points[(source, link)].append(analyze_point(P, L, steps, op_v, margins,
                                                        limits[source]))
    return {v: ModuleStability(joint=joint, source=v[0], link=v[1], points=tuple(points[v]))
            for v in todo}


def analyze(config: Config, gains: Gains, *, variants: Sequence[Variant] = VARIANTS,
            times: Sequence[float] | None = None
            ) -> dict[str, dict[Variant, ModuleStability]]:
    """:func:`analyze_module` for every module of ``config``, by name."""
    ts = list(times) if times is not None else task_times(config)
    baseline = free_space_baseline(config, max(ts) + 1.0) \
        if make_constraint(config.constraint, config.nominal).active else None
    return {j: analyze_module(config, j, gains, variants=variants, times=ts,
                              baseline=baseline)
            for j in config.nominal.names}


#: A stable check is reported thin below this gain margin (dB; the classic 6 dB: a factor of
#: two in loop gain) ...
THIN_GAIN_MARGIN_DB = 6.0
#: ... or with a mode below this damping ratio (it rings for about 1 / (2π ζ) periods).
THIN_DAMPING = 0.05


def thin_checks(results: dict[str, dict[Variant, ModuleStability]]) -> list[str]:
    """The stable checks with a gain margin under :data:`THIN_GAIN_MARGIN_DB` or a mode under
    :data:`THIN_DAMPING`, as ``"<joint> <source>_<link>: <figures>"`` (the gains file's
    variant names); an unstable check is reported as such by its own line."""
    out: list[str] = []
    for joint, by_variant in results.items():
        for (source, link), r in by_variant.items():
            if not r.stable:
                continue
            parts = []
            if r.gain_margin_db < THIN_GAIN_MARGIN_DB:
                parts.append(f"gain margin {_db(r.gain_margin_db)} dB")
            ld = r.least_damped
            if ld is not None and ld.damping < THIN_DAMPING:
                parts.append(f"{ld.frequency_hz:.3g} Hz at damping {ld.damping:.3g}")
            if parts:
                out.append(f"{joint} {source}_{link}: {', '.join(parts)}")
    return out


def loop_report(config: Config, gains: Gains) -> tuple[dict[str, Any], list[str]]:
    """Every module's checks at :func:`task_times`: the gains file's ``loop`` section
    (:func:`loop_section`, with the configuration's fingerprint) and the lines ``hdforce
    gains`` prints, one per module and check, then one ``thin margins`` line when a check is
    stable with little room (:func:`thin_checks`). A module whose loop is not linear at a
    point (saturated or flagged) gets ``{"error": ...}`` and a ``not checked`` line."""
    lines: list[str] = []
    results: dict[str, dict[Variant, ModuleStability]] = {}
    errors: dict[str, str] = {}
    times = task_times(config)
    baseline = free_space_baseline(config, max(times) + 1.0)
    for joint in config.nominal.names:
        try:
            results[joint] = analyze_module(config, joint, gains, times=times,
                                            baseline=baseline)
        except ValueError as exc:       # saturated or flagged at a point: not linear there
            errors[joint] = str(exc)
    section: dict[str, Any] = {"config_fingerprint": config.fingerprint(),
                               **loop_section(results)}
    for joint in config.nominal.names:
        if joint in errors:
            section[joint] = {"error": errors[joint]}
            lines.append(f"{joint} loop: not checked: {errors[joint]}")
            continue
        for k, ((source, link), r) in enumerate(results[joint].items()):
            label = joint if k == 0 else f"{joint} ({variant_label(source, link)})"
            lines.append(f"{label} {r.summary()}")
    thin = thin_checks(results)
    if thin:
        lines.append(f"thin margins (under {THIN_GAIN_MARGIN_DB:g} dB of gain margin or a mode "
                     f"under damping {THIN_DAMPING:g}; little room for what the check does not "
                     f"model, docs/stability.md): {'; '.join(thin)}")
    return section, lines


def loop_section(results: dict[str, dict[Variant, ModuleStability]]) -> dict[str, Any]:
    """The ``loop`` section of a gains file: per module the figures of the first variant
    (the nominal loop with a free link), and under ``variants`` the others by name
    (``nominal_locked``, ``plant_free``, ``nominal_micro_free``, ``plant_micro_free``)."""
    out: dict[str, Any] = {}
    for joint, by_variant in results.items():
        items = list(by_variant.items())
        entry = items[0][1].to_dict()
        if len(items) > 1:
            entry["variants"] = {f"{s}_{lk}": r.to_dict() for (s, lk), r in items[1:]}
        out[joint] = entry
    return out

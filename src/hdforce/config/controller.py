"""The controller's schema: every joint module's local law (see :mod:`hdforce.config.robot`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, Literal

from annotated_types import Ge, Gt, Le, Lt
from pydantic import ConfigDict

from hdforce.config._schema import (
    BOOL,
    FORBID,
    INT,
    NULLABLE_LIST,
    NUM,
    OPT_STR,
    STR,
    Number,
    number_list,
)

Positive = Annotated[float, Gt(0), NUM]
NonNegative = Annotated[float, Ge(0), NUM]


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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    plant: Annotated[Literal["position_integral", "paper_literal"], STR] = "position_integral"
    disc_center: Positive = 15.0
    disc_radius: Positive = 12.0
    weight_integral: NonNegative = 1.0
    weight_position: NonNegative = 1.0
    weight_velocity: NonNegative = 0.0
    weight_control: Positive = 0.01
    noise_weight: Positive = 0.01
    gamma_margin: Annotated[float, Ge(1), NUM] = 1.05


@dataclass(frozen=True)
class RbfNetParams:
    """One Gaussian RBF network (eq. 28).

    Attributes
    ----------
    centers : tuple of tuple of float
        ``neurons`` centers, each of the network's input dimension; empty: placed by each
        module from the task (:mod:`hdforce.rbf_centers`, the default).
    width : float or tuple of float
        Common width b_j (input units); one per input dimension when a tuple (the task
        placement's widths, set from the spacing). Unused with task placement.
    rate : float
        Adaptation rate (eta of eqs. 41-43).
    """

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    centers: tuple[tuple[Number, ...], ...]
    width: Positive | tuple[Positive, ...]
    rate: NonNegative

    @property
    def from_task(self) -> bool:
        """True when the centers are placed from the task (none given)."""
        return len(self.centers) == 0


@dataclass(frozen=True)
class RbfParams:
    """The three RBF compensators of section 4.1 and their safeguards.

    Attributes
    ----------
    f, g, h : RbfNetParams
        Networks for f̂_i(q_i, q̇_i), ĝ_i(q_i), ĥ_i(|x_ie|).
    omega_rate : float
        Rate lambda of the robust term (eq. 44).
    error_bounds : (3,) tuple of float
        Bounds of the tracking errors ``[|∫e| (rad·s), |e| (rad), |ė| (rad/s)]`` the task
        placement of the centers assumes (:mod:`hdforce.rbf_centers`): ĥ's centers span
        [0, bound] in each dimension, f̂'s and ĝ's regions are the reference's padded by the
        position and velocity bounds.
    neurons : int
        Centers per network.
    sigma : float
        σ-modification leakage (1/s) that keeps weights bounded.
    weight_bound : float
        Largest norm of any weight vector (projection).
    omega_bound : float
        Largest magnitude of ω̂ (rad/s²).
    g_min_fraction, g_max_fraction : float
        ĝ is kept in [g_min_fraction, g_max_fraction] times the nominal g.
    """

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    f: RbfNetParams
    g: RbfNetParams
    h: RbfNetParams
    omega_rate: NonNegative = 0.002
    error_bounds: Annotated[tuple[Positive, Positive, Positive], number_list(3)] = (
        0.001, 0.001, 0.01)
    neurons: Annotated[int, Ge(1), Le(100), INT] = 7
    sigma: NonNegative = 0.01
    weight_bound: Positive = 100.0
    omega_bound: NonNegative = 10.0
    g_min_fraction: Annotated[float, Gt(0), Le(1), NUM] = 0.5
    g_max_fraction: Annotated[float, Ge(1), NUM] = 2.0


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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    integral_gain: NonNegative = 50.0
    feedforward: Annotated[bool, BOOL] = True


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

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    torque_gain: NonNegative = 3.0
    damping: NonNegative = 100.0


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
    hysteresis_input : {"link_tracker", "deflection_lowpass"}
        What a calibrated hysteresis element (``nominal.<joint>.harmonic_drive.hysteresis``)
        is driven by; the raw measured deflection would drive its state with the encoders'
        noise (each noisy step is a reversal). ``link_tracker`` (default): ``θ_m/N - q̂``,
        q̂ the link angle through a type-2 tracking filter (an alpha-beta observer at
        ``hysteresis_tracker_hz`` / ``hysteresis_tracker_damping``): the motor encoder's fine
        resolution, the link encoder's noise filtered, no lag on a link moving at constant
        velocity. ``deflection_lowpass``: the measured deflection ``θ_m/N - q`` through a causal
        first-order low-pass at ``hysteresis_filter_hz``, whose lag on a moving link is a
        deflection bias. ``hdforce identify`` fits the element for that input: through the
        same low-pass, or, for the tracker, on the true deflection's best offline estimate
        (:class:`hdforce.identification.IdentificationOptions`); a calibration records which.
    hysteresis_filter_hz : float
        ``deflection_lowpass``: the low-pass's cutoff (Hz).
    hysteresis_tracker_hz, hysteresis_tracker_damping : float
        ``link_tracker``: the tracking filter's natural frequency (Hz) and damping ratio.
    held_tracker_hz : float
        ``link_tracker``: in contact, the tracker (Hz) of the module whose link the constraint
        holds still (``constraint.type: joint_cosine``, config b's joint2); 0 (the default):
        the regular one. The law switches to it while its link stays within 1 mrad of its
        reference and its own constraint-torque estimate is at least 0.6 of the desired
        one, and back when either fails (below 0.4: contact lost), as the slower tracker
        would destabilize the loop of a free link (:func:`hdforce.control_law.
        contact_update`). Config b, calibrated, sets 5 Hz: joint2's estimate 1.75 -> 0.84 %
        of peak in process (docs/calibration.md, "A link the constraint holds").
    baseline_filter_hz : float
        Cutoff (Hz) of the zero-phase low-pass applied, when the free-space baseline τ_free(t)
        of eq. 15 is built, to the column of each joint whose estimator was told a calibrated
        drive (``nominal.<joint>.harmonic_drive``: a kinematic error or a hysteresis element;
        :meth:`hdforce.baseline.FreeSpaceBaseline.low_passed`); 0: none. Such a
        baseline's fast content (the drive's vibration and the estimator's errors on it, the
        true kinematic-error ripple, which follows the wave-generator angle and not the time)
        does not repeat in the constrained run. A data-sheet joint keeps its raw column: its
        estimate carries the kinematic error as phantom torque in both runs, nearly in phase,
        and the raw baseline cancels part of it (config a on the data sheet: 1.13 N rms raw,
        1.40 N filtered at 1.5 Hz; docs/calibration.md).
    baseline_friction_step : bool
        Keep the link's Coulomb friction step out of that low-pass (default false): at each
        velocity reversal of the task the free-space torque flips by twice the link's Coulomb
        friction within tens of milliseconds, in the constrained run at the same time, and
        the 1.5 Hz filter would spread the flip over ~0.3 s of wrong constraint torque. The
        step's shape is ``tanh(q̇_d / coulomb_velocity_scale)`` along the module's reference;
        its amplitude is fitted to the free run's own estimate
        (:func:`hdforce.baseline.fit_step_amplitude`). Config a, calibrated, sets it:
        0.135 -> 0.130 N rms in process; b and c did not gain (docs/calibration.md, "The
        link's friction step in the baseline").
    balance_blend_hz : float
        Crossover (Hz) of the rotor-balance blend (:mod:`hdforce.rotor_balance`): below it
        the torque estimate is the rotor's torque balance (the command, the rotor's
        acceleration and its calibrated friction), above it eq. 14's; 0 (the default): eq. 14
        alone. At most a tenth of the control rate. Meant for a calibrated module (it uses
        the identified rotor friction and ``harmonic_drive.load_friction``); it trusts the
        motor to apply the commanded torque (docs/calibration.md, "The rotor's balance").
    """

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    wave_generator_torque: Annotated[Literal["command", "consistent"], STR] = "consistent"
    saturation_fraction: Annotated[float, Gt(0), Lt(1), NUM] = 0.98
    hysteresis_input: Annotated[Literal["link_tracker", "deflection_lowpass"], STR] = \
        "link_tracker"
    hysteresis_filter_hz: Annotated[float, Gt(0), NUM] = 50.0
    hysteresis_tracker_hz: Annotated[float, Gt(0), NUM] = 20.0
    hysteresis_tracker_damping: Annotated[float, Gt(0), NUM] = 0.7
    held_tracker_hz: Annotated[float, Ge(0), NUM] = 0.0
    baseline_filter_hz: Annotated[float, Ge(0), NUM] = 1.5
    baseline_friction_step: Annotated[bool, BOOL] = False
    balance_blend_hz: Annotated[float, Ge(0), NUM] = 0.0


@dataclass(frozen=True)
class VelocityObserverParams:
    """Each module's velocity estimate from its own encoder angles (encoders give angles only).

    A second-order tracking observer per encoder (:mod:`hdforce.velocity_observer`): natural
    frequency ``2π · bandwidth`` and the given damping ratio. Measured on the realistic config a
    (8 s, in-process lockstep): 50 Hz let the transmission mode (~35 Hz) go unstable within
    0.03 s; 150 Hz and 300 Hz gave the same force error (1.18 / 1.19 N rms), so the default is
    150 Hz, the less noisy one. The realistic configurations set 300 Hz: it damps the
    transmission mode of a drive that its hysteresis stiffens (docs/stability.md).

    Attributes
    ----------
    link_bandwidth : float
        Link-side encoder observer (Hz).
    motor_bandwidth : float
        Motor-side encoder observer (Hz).
    damping : float
        Damping ratio of both observers.
    link_input : {"none", "torque"}
        ``none``: the link-side observer differences the encoder alone. ``torque``: a
        third-order observer (:class:`hdforce.velocity_observer.ModelVelocityObserver`) fed
        the link's acceleration from the module's own torque balance,
        ``(τ̂ - bias_i - F_i0) / M_i0`` (the torque estimate of eq. 14 and the nominal model
        of eqs. 20-21), with ``link_bandwidth`` its bandwidth. Above it the velocity comes
        from that balance instead of the encoder's differences: the encoder's counts and
        noise reach the damping of the inner loop about 10x less (docs/calibration.md).
    """

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    link_bandwidth: Positive = 150.0
    motor_bandwidth: Positive = 150.0
    damping: Positive = 0.7
    link_input: Annotated[Literal["none", "torque"], STR] = "none"


@dataclass(frozen=True)
class ControllerParams:
    """Settings of every joint module's local law (all modules share them).

    Attributes
    ----------
    law : {"project", "paper_literal"}
    model : {"chain", "local"}
        The module's nominal rigid-link model (``hdforce.control_law.LocalNominalModel``,
        docs/paper_mapping.md): ``chain`` (default) evaluates its row of the nominal chain
        model with the other modules at their references; ``local`` is the paper's
        decentralized model, the module's own link about its own axis from its own data only
        (everything else is coupling for the RBF networks and ω̂).

        The control rate is ``1 / simulation.control_period`` (there is no separate rate
        setting: ``controller.rate_hz`` was removed).
    gains_file : str or None
        Gains YAML written by ``hdforce gains``; None synthesizes at configure time.
    """

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    rbf: RbfParams
    law: Annotated[Literal["project", "paper_literal"], STR] = field(default="project",
                                                                     kw_only=True)
    model: Annotated[Literal["chain", "local"], STR] = field(default="chain", kw_only=True)
    synthesis: SynthesisParams = field(default_factory=SynthesisParams, kw_only=True)
    force: ForceLoopParams = field(default_factory=ForceLoopParams, kw_only=True)
    transmission: TransmissionLoopParams = field(default_factory=TransmissionLoopParams,
                                                 kw_only=True)
    estimator: EstimatorParams = field(default_factory=EstimatorParams, kw_only=True)
    gains_file: Annotated[str | None, OPT_STR] = field(default=None, kw_only=True)
    velocity_observer: VelocityObserverParams = field(default_factory=VelocityObserverParams,
                                                      kw_only=True)




# The sections as written in a file: each network's centers are placed by each module from the
# task (:mod:`hdforce.rbf_centers`) unless given explicitly, and each network has its own defaults.


@dataclass(frozen=True)
class RbfNetSection:
    """``controller.rbf.f`` / ``.g`` / ``.h`` as written.

    ``centers`` null (the default): each module places the network's ``neurons`` centers on
    the region its inputs visit, from the task's references and ``rbf.error_bounds``, with
    widths set from the spacing (:mod:`hdforce.rbf_centers`; ``width`` is then unused). A list
    of ``neurons`` centers (each a list of the network's input dimension; a number for a 1-D
    network) is used as given, with the common ``width``."""

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    centers: Annotated[list[Any] | None, NULLABLE_LIST] = None
    width: Positive = 1.5
    rate: NonNegative = 0.002


@dataclass(frozen=True)
class RbfHSection(RbfNetSection):
    """``controller.rbf.h`` as written (another default rate).

    η_h = 5: measured on the ideal config a (8 s, window [4, 8] s, with ĝ widths = the
    spacing): force error rms 0.001829 N with it vs 0.001835 N at η_h = 0 (chain model),
    0.01049 N vs 0.01044 N at η_h = 0.5 (local model); realistic config a (chain, 20 s, window
    [5, 20] s): 1.15 N at η_h = 0, 1.16 N at 5. With centres on [0, error_bounds] it is a
    small, bounded, error-scheduled bias that changes the force error by < 1 %."""

    width: Positive = 0.5
    rate: NonNegative = 5.0


@dataclass(frozen=True)
class RbfSection(RbfParams):
    """``controller.rbf`` as written: :class:`RbfParams` with the networks' sections."""

    f: RbfNetSection = field(default_factory=RbfNetSection)  # type: ignore[assignment]
    g: RbfNetSection = field(default_factory=RbfNetSection)  # type: ignore[assignment]
    h: RbfHSection = field(default_factory=RbfHSection)  # type: ignore[assignment]


@dataclass(frozen=True)
class ControllerSection(ControllerParams):
    """The ``controller`` section as written (see :class:`RbfSection`)."""

    rbf: RbfSection = field(default_factory=RbfSection)

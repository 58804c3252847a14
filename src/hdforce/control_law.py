"""The whole local law of one joint module (section 4, eq. 45 and the project's corrections).

One :class:`JointModuleLaw` is everything a module computes between reading its two encoders
and commanding its motor: the torque estimate (eq. 14), the constraint torque (eq. 15), the
reference (eqs. 75-80), the RBF compensation (eqs. 28-44), the LMI-synthesized dynamic output
feedback (eqs. 45, 57-60), the force loop and the inner transmission-torque loop. It reads only
its own :class:`ModuleSample`; everything else comes from the configuration (the *nominal*
parameters and the task), the gains and the free-space baseline. ``update(sample, dt)`` is
deterministic: the same samples give bit-identical commands.

Two laws share this class (``controller.law``):

``project`` (default; docs/design.md §6, ``docs/paper_mapping.md``)
    motion in error coordinates ``x = [∫e, e, ė]`` (e = q - q_d) with q̈_d feedforward:
    ``a = q̈_d + v``, ``v = C_c x_c + D_c x``; link torque
    ``u = (a - f̂ - ĥ - ω̂) / ĝ - τ_d + z_τ`` with the feedforward ``τ_d = J_Φ,i f_d`` and the
    integral ``ż_τ = k_τ e_τ`` of the torque error ``e_τ = τ̂_c - τ_d``.
``paper_literal``
    eq. 45 as printed (with the project's gains): ``u = (v - f̂ - ĥ + e_τ - ω̂) / ĝ - τ̂_c``.

With ``controller.estimator.balance_blend_hz`` > 0, τ̂ is eq. 14's joined below that
frequency with the rotor's torque balance (:class:`hdforce.rotor_balance.RotorBalanceBlend`),
everywhere the law reads it.

With ``controller.estimator.held_tracker_hz`` > 0, the module whose link the constraint holds
still drives its hysteresis element from a slower link tracker while it is in contact, as its
own estimates say (:func:`contact_update`, :attr:`JointModuleLaw.in_contact`).

Both realize the link torque ``u`` through the same inner transmission loop:
``τ_m = [u + K_T (u - τ̂) - D δ̇] / N + J_m N a``, saturated at the motor's limit.

Nominal model: ``f̂ = f_0 + W_fᵀΦ_f``, ``ĝ = g_0 · ĝ_rbf`` where ``g_0 = 1/M_i0`` and
``f_0 = -(bias_i + F_i0(q̇_i)) / M_i0`` come from the module's nominal parameters:
``controller.model: chain`` evaluates its row of the chain model along the *references* of the
other modules (every module knows the task; it never sees another module's measurement),
``local`` its own link about its own axis only, see :class:`LocalNominalModel`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from hdforce.baseline import FreeSpaceBaseline
from hdforce.config import Config
from hdforce.constraints import make_constraint
from hdforce.dynamics import ChainDynamics
from hdforce.estimator import TorqueEstimator
from hdforce.gains import Gains
from hdforce.rbf import RbfCompensator
from hdforce.rbf_centers import module_rbf_params
from hdforce.reference import ReferenceLists, ReferencePoint, TaskReference
from hdforce.rotor_balance import RotorBalanceBlend
from hdforce.velocity_observer import ModelVelocityObserver, VelocityObserver

FloatArray = NDArray[np.float64]


#: In contact when the constraint-torque estimate reaches this fraction of the desired one ...
CONTACT_ENTER = 0.6
#: ... and out of contact when it falls below this one (the band keeps noise from toggling it).
CONTACT_LEAVE = 0.4
#: Below this desired constraint torque (N·m, link side) no contact is claimed: about ten
#: times a calibrated estimate's sample-to-sample noise, so that the ratio's noise stays well
#: inside the band (at 0.05 N·m config b toggled 23 times while its force ramped up).
CONTACT_MIN_TORQUE = 0.5
#: A link the constraint holds stays this close to its reference (rad): config b's joint2
#: within 1e-5 rad (about two counts of its encoder) in contact. Without the surface the same
#: force control pushed it 0.09 rad away, and the torque alone had looked like contact 16 %
#: of the time: the position loop's reaction stood in for the surface's.
CONTACT_MAX_ERROR = 1e-3


def contact_update(in_contact: bool, tau_c_hat: float, tau_d: float,
                   position_error: float) -> bool:
    """Whether a module whose link the constraint holds is in contact after this sample,
    from its own estimates.

    In contact while its link stays within :data:`CONTACT_MAX_ERROR` of its reference and
    the estimated constraint torque τ̂_c has the desired one's sign and at least
    :data:`CONTACT_ENTER` of its size; it stays so until the ratio τ̂_c / τ_d falls below
    :data:`CONTACT_LEAVE` (or the link moves off). Never with ``|τ_d|`` under
    :data:`CONTACT_MIN_TORQUE` N·m or a non-finite input.

    Parameters
    ----------
    in_contact : bool
        The state before this sample.
    tau_c_hat, tau_d : float
        Estimated and desired constraint torque (N·m, link side), eqs. 15 and 18.
    position_error : float
        The link's measured angle minus its reference (rad).
    """
    if not (abs(tau_d) >= CONTACT_MIN_TORQUE and math.isfinite(tau_c_hat)
            and abs(position_error) <= CONTACT_MAX_ERROR):
        return False
    ratio = tau_c_hat / tau_d
    return ratio >= (CONTACT_LEAVE if in_contact else CONTACT_ENTER)


def has_held_tracker(config: Config, joint: str) -> bool:
    """Whether module ``joint``'s law, in contact, runs the held link's tracker: the
    constraint holds its link still (``Constraint.held_joint``), its nominal drive has a
    hysteresis element driven by ``link_tracker`` and ``controller.estimator.
    held_tracker_hz`` > 0."""
    est = config.controller.estimator
    if not (est.held_tracker_hz > 0.0 and est.hysteresis_input == "link_tracker"
            and config.nominal.module(joint).harmonic_drive.hysteresis.torque > 0.0):
        return False
    constraint = make_constraint(config.constraint, config.nominal)
    return constraint.active and constraint.held_joint == config.nominal.index(joint)


@dataclass(frozen=True)
class ModuleSample:
    """One module's encoder pair for one stamp.

    Attributes
    ----------
    stamp : float
        Simulation time of the sample (s).
    motor_angle, link_angle : float
        Motor-side (rad, before the gear) and link-side (rad) encoder angles.
    motor_velocity, link_velocity : float
        Velocities (rad/s) when the encoders publish them (the idealized reproduction only);
        NaN (the default, a real encoder) makes the module use its own velocity observers.
    """

    stamp: float
    motor_angle: float
    link_angle: float
    motor_velocity: float = math.nan
    link_velocity: float = math.nan

    def is_finite(self) -> bool:
        """True when the stamp and angles are finite and each velocity is finite or absent
        (NaN); an infinite velocity is invalid."""
        return all(math.isfinite(v) for v in (self.stamp, self.motor_angle, self.link_angle)) \
            and not math.isinf(self.motor_velocity) and not math.isinf(self.link_velocity)


@dataclass(frozen=True)
class ModuleTelemetry:
    """What a module reports about itself for one step (all link side unless noted).

    Attributes
    ----------
    tau_hat : estimated transmitted joint torque τ̂ (N·m), eq. 14
    tau_c_hat : estimated constraint torque τ̂_c (N·m), eq. 15 (0 without a baseline)
    tau_d : desired constraint torque J_Φ,i f_d (N·m)
    f_d : desired constraint force (N)
    q_d, qdot_d, qddot_d : reference (rad, rad/s, rad/s²)
    e, e_int, e_dot : position error, its integral, its rate (rad, rad·s, rad/s)
    v : output of the dynamic output-feedback controller (rad/s²)
    f_hat, g_hat, h_hat, omega_hat : RBF compensator outputs (rad/s², 1/(kg·m²), rad/s², rad/s²)
    z_tau : force-loop integral (N·m)
    u : commanded link torque (N·m)
    motor_torque : motor command after saturation (N·m, motor side)
    saturated : 1.0 when the motor command saturated, else 0.0
    estimate_flag : 1.0 when the torque estimate saturated or was invalid, else 0.0
    qdot_hat : link-side velocity the law used (rad/s): the observer's, or the encoder's
    motor_velocity_hat : motor-side velocity the law used (rad/s)
    """

    tau_hat: float
    tau_c_hat: float
    tau_d: float
    f_d: float
    q_d: float
    qdot_d: float
    qddot_d: float
    e: float
    e_int: float
    e_dot: float
    v: float
    f_hat: float
    g_hat: float
    h_hat: float
    omega_hat: float
    z_tau: float
    u: float
    motor_torque: float
    saturated: float
    estimate_flag: float
    qdot_hat: float
    motor_velocity_hat: float

    @staticmethod
    def field_names() -> tuple[str, ...]:
        return tuple(f.name for f in fields(ModuleTelemetry))

    def values(self) -> list[float]:
        return [float(getattr(self, name)) for name in self.field_names()]


@dataclass(frozen=True)
class ModuleCommand:
    """The answer to one sample.

    Attributes
    ----------
    stamp : float
        The stamp of the sample it answers (s).
    motor_torque : float
        Motor torque (N·m, motor side), saturated at the module's limit.
    telemetry : ModuleTelemetry
    """

    stamp: float
    motor_torque: float
    telemetry: ModuleTelemetry


class LocalNominalModel:
    """Nominal rigid-link terms of one module (eqs. 20-21): ``controller.model``.

    ``chain`` (default)
        The module evaluates its row of the nominal chain model with its own measured angle
        and velocity and the other modules at their references (which every module computes
        from the configuration): ``M_i0 = M_ii(q̃)``,
        ``bias_i = [C(q̃, q̃̇) q̃̇ + G(q̃)]_i + Σ_{j≠i} M_ij(q̃) q̈_d,j`` with ``q̃ = q_d`` except
        ``q̃_i = q_i`` (and the same for the velocities).
    ``local``
        The paper's decentralized model: the module knows only its own module's data, its
        own link (mass m_i, centre of mass c_i, inertia I_i about the centre of mass) rotating
        about its own axis: ``M_i0 = I_i + m_i c_i²`` (constant), ``C_i0 = 0`` (one body about
        a fixed axis has no velocity product) and the gravity torque of its own link,
        ``G_i0 = -m_i c_i (g_y cos q_i - g_x sin q_i)``, **only when its angle is the link's
        absolute angle** (a base-mounted module, or the first module, whose base is the world).
        A serial module further out does not know its link's absolute orientation (it depends
        on the other joints): its own link's gravity is then left out (G_i0 = 0), like the
        other links, their motion and the outboard links' gravity: coupling, for f̂, ĝ, ĥ and
        ω̂. (Evaluating it at θ = q_i instead would be a wrong model of arbitrary sign.)

    In both the module's own link friction ``F_i0(q̇_i)`` (viscous + Coulomb) is added.

    Parameters
    ----------
    config : Config
    joint : str
    """

    def __init__(self, config: Config, joint: str) -> None:
        self.index = config.nominal.index(joint)
        self.model = config.controller.model
        self.dynamics = ChainDynamics(config.nominal)
        mod = config.nominal.module(joint)
        self.viscous = mod.friction.link_viscous
        self.coulomb = mod.friction.link_coulomb
        self.v_scale = mod.friction.coulomb_velocity_scale
        link = mod.link
        self.own_inertia = link.inertia + link.mass * link.com * link.com
        #: True when the module's angle is its link's absolute angle (its own gravity is known)
        self.absolute = self.index == 0 or mod.mounting == "base"
        self.own_moment = link.mass * link.com if self.absolute else 0.0
        self._gx = float(config.nominal.gravity[0])
        self._gy = float(config.nominal.gravity[1])
        n = self.dynamics.n
        self._q = [0.0] * n
        self._qd = [0.0] * n

    def terms(self, q_i: float, qdot_i: float, ref: ReferencePoint | ReferenceLists
              ) -> tuple[float, float]:
        """(M_i0 in kg·m², nominal torque demand bias_i + F_i0 in N·m) at this state.

        ``ref`` is :meth:`TaskReference.at` (arrays) or :meth:`TaskReference.at_lists`
        (``local`` does not use it).
        """
        friction = self.viscous * qdot_i + self.coulomb * math.tanh(qdot_i / self.v_scale)
        if self.model == "local":
            gravity = 0.0
            if self.own_moment:
                gravity = -self.own_moment * (self._gy * math.cos(q_i)
                                              - self._gx * math.sin(q_i))
            return self.own_inertia, gravity + friction
        i = self.index
        qv = self._q
        qdv = self._qd
        if isinstance(ref, ReferenceLists):
            qv[:] = ref.q_d
            qdv[:] = ref.qdot_d
            qddv = ref.qddot_d
        else:
            qv[:] = ref.q_d.tolist()
            qdv[:] = ref.qdot_d.tolist()
            qddv = ref.qddot_d.tolist()
        qv[i] = q_i
        qdv[i] = qdot_i
        M_ii, rest = self.dynamics.row(i, qv, qdv, qddv)
        return M_ii, rest + friction


class JointModuleLaw:
    """The local law of module ``joint``.

    Parameters
    ----------
    config : Config
        Only its :meth:`~hdforce.config.Config.controller_view` is kept: ``config.nominal``
        (never the plant), ``config.task``, ``config.constraint`` and ``config.controller``.
    joint : str
        The module's name.
    gains : Gains
        The LMI-synthesized controller (A_c, B_c, C_c, D_c, P).
    baseline : FreeSpaceBaseline or None
        τ_free of eq. 15. Without it the module does no force control (free-space runs, used
        to record the baseline).
    """

    def __init__(self, config: Config, joint: str, gains: Gains,
                 baseline: FreeSpaceBaseline | None) -> None:
        config = config.controller_view()   # the law never sees the plant
        self.config = config
        self.joint = joint
        self.index = config.nominal.index(joint)
        ctrl = config.controller
        self.law = ctrl.law
        mod = config.nominal.module(joint)
        self.gear_ratio = mod.gear_ratio
        self.rotor_inertia = mod.rotor_inertia
        self.motor_viscous = mod.friction.motor_viscous
        self.motor_coulomb = mod.friction.motor_coulomb
        self.motor_v_scale = mod.friction.coulomb_velocity_scale * mod.gear_ratio
        self.torque_limit = mod.motor_torque_limit
        self.constraint = make_constraint(config.constraint, config.nominal)
        # In contact, the link of the joint the constraint holds still gets the element's
        # slower tracker (controller.estimator.held_tracker_hz), switched by contact_update.
        self.estimator = TorqueEstimator(
            mod, ctrl.estimator, config.simulation.control_period,
            held_link=baseline is not None and has_held_tracker(config, joint))
        hys = self.estimator.hysteresis_input
        #: the element's input when it has a held link's tracker to switch to, else None
        self._held_input = hys if hys is not None and hys.has_held_tracker else None
        #: the rotor-balance blend of the estimate (None: eq. 14 alone)
        self.balance = RotorBalanceBlend(mod, ctrl.estimator.balance_blend_hz,
                                         config.simulation.control_period) \
            if ctrl.estimator.balance_blend_hz > 0.0 else None
        self.reference = TaskReference(config)
        self.nominal = LocalNominalModel(config, joint)
        self.baseline = baseline
        self.baseline_index = baseline.index(joint) if baseline is not None else -1
        self.force_control = baseline is not None and self.constraint.active
        self.k_tau = ctrl.force.integral_gain
        self.force_feedforward = ctrl.force.feedforward
        self.K_T = ctrl.transmission.torque_gain
        self.D_T = ctrl.transmission.damping
        # The g network learns a dimensionless multiplier of the nominal g_0 = 1/M_i0.
        # Centers on the region this module's inputs visit (hdforce.rbf_centers).
        self.rbf = RbfCompensator(module_rbf_params(config, joint), 1.0)
        obs = ctrl.velocity_observer
        self.link_observer: VelocityObserver | ModelVelocityObserver
        if obs.link_input == "torque":
            self.link_observer = ModelVelocityObserver(obs.link_bandwidth, obs.damping)
        else:
            self.link_observer = VelocityObserver(obs.link_bandwidth, obs.damping)
        self.motor_observer = VelocityObserver(obs.motor_bandwidth, obs.damping)
        self.gains = gains
        A_c, B_c, C_c, D_c = gains.A_c, gains.B_c, gains.C_c, gains.D_c
        nx = B_c.shape[1]
        if A_c.shape[0] != A_c.shape[1] or B_c.shape[0] != A_c.shape[0] or \
                C_c.shape != (1, A_c.shape[0]) or D_c.shape != (1, nx) or nx != 3:
            raise ValueError(f"gains have shapes A_c {A_c.shape}, B_c {B_c.shape}, C_c "
                             f"{C_c.shape}, D_c {D_c.shape}: expected a SISO-input controller "
                             f"on the 3 error states [∫e, e, ė]")
        self.nc = A_c.shape[0]
        self.C_c = C_c[0].copy()
        self.D_c = D_c[0].copy()
        # Adaptation signal s = B_eᵀ P₁ x_e (eqs. 41-44 corrected), x_e = [x; x_c].
        B_e = gains.B_e if gains.B_e.size else np.eye(3 + self.nc)[:, [2]]
        self._s_row = (B_e.T @ gains.P)[0].copy()
        self._dt_cache = -1.0
        self._Ad = np.eye(self.nc)
        self._Bd = np.zeros((self.nc, nx))
        self._A_c = A_c.copy()
        self._B_c = B_c.copy()
        # Plain-float copies for the per-step path (nc = 3: numpy overhead dominates).
        self._C_c_l: list[float] = self.C_c.tolist()
        self._D_c_l: list[float] = self.D_c.tolist()
        self._s_x: list[float] = self._s_row[:3].tolist()
        self._s_xc: list[float] = self._s_row[3:].tolist()
        self._Ad_l: list[list[float]] = self._Ad.tolist()
        self._Bd_l: list[list[float]] = self._Bd.tolist()
        # State, allocated once.
        self.x_c = np.zeros(self.nc)
        self.e_int = 0.0
        self.z_tau = 0.0
        self.last_motor_torque = 0.0
        #: the link's acceleration over the coming period from the module's own torque
        #: balance (rad/s²): the feedforward of a ``torque`` link observer
        self.link_accel = 0.0
        self.last_command: ModuleCommand | None = None
        self.steps = 0

    # ------------------------------------------------------------------------------------

    @property
    def in_contact(self) -> bool | None:
        """Whether the law drives its element from the held link's tracker (in contact,
        :func:`contact_update`); None for a module without one (:func:`has_held_tracker`,
        or no force control)."""
        return None if self._held_input is None else self._held_input.held

    def reset(self) -> None:
        """Clear every state: controller, integrals, RBF weights, estimator."""
        self.x_c[:] = 0.0
        self.e_int = 0.0
        self.z_tau = 0.0
        self.last_motor_torque = 0.0
        self.link_accel = 0.0
        self.last_command = None
        self.steps = 0
        self.rbf.reset()
        self.estimator.reset()
        if self.balance is not None:
            self.balance.reset()
        self.reference.reset()
        self.link_observer.reset()
        self.motor_observer.reset()

    def resync(self, sample: ModuleSample, dt: float) -> ModuleCommand:
        """Bumpless (re)start on ``sample`` (a module joining a running graph, or held).

        Every state is reset, the velocity observers start at the sample's angles (at rest),
        and the force-loop integral z_τ is initialized so that the command is the *holding
        torque* ``τ̂ / N`` (motor side): the torque that keeps a braked rotor where the brake
        holds it, so that releasing the brake moves nothing. The next :meth:`update` continues
        from this state. Without force control (or with ``paper_literal``) there is no
        integral to initialize: only the returned command is the holding torque.

        Parameters
        ----------
        sample : ModuleSample
            Finite values; any stamp (the running graph's time).
        dt : float
            As :meth:`update`.
        """
        self.reset()
        self.link_observer.reset(sample.link_angle)
        self.motor_observer.reset(sample.motor_angle)
        N = self.gear_ratio
        hold = 0.0
        for _ in range(2):   # τ̂ depends (weakly) on the wave generator's torque τ̂ / N
            hold = self.estimator.estimate(sample.motor_angle, sample.link_angle, hold).tau / N
        hold = max(-self.torque_limit, min(self.torque_limit, hold))
        self.last_motor_torque = hold
        cmd = self.update(sample, dt)
        if self.force_control and self.law == "project" and not cmd.telemetry.saturated:
            self.z_tau += (hold - cmd.motor_torque) * N / (1.0 + self.K_T)
        self.last_motor_torque = hold
        tele = replace(cmd.telemetry, motor_torque=hold, z_tau=self.z_tau)
        cmd = ModuleCommand(stamp=cmd.stamp, motor_torque=hold, telemetry=tele)
        self.last_command = cmd
        return cmd

    def _discretize(self, dt: float) -> None:
        """Zero-order-hold discretization of (A_c, B_c) for step ``dt`` (cached)."""
        n, m = self._B_c.shape
        big = np.zeros((n + m, n + m))
        big[:n, :n] = self._A_c * dt
        big[:n, n:] = self._B_c * dt
        E = scipy.linalg.expm(big)
        self._Ad = E[:n, :n].copy()
        self._Bd = E[:n, n:].copy()
        self._Ad_l = self._Ad.tolist()
        self._Bd_l = self._Bd.tolist()
        self._dt_cache = dt

    def update(self, sample: ModuleSample, dt: float) -> ModuleCommand:
        """One control step: the command answering ``sample``.

        Parameters
        ----------
        sample : ModuleSample
            Finite values (the node rejects others before calling).
        dt : float
            Time (s) until the next sample: the period over which the command is held.
        """
        if not dt > 0.0 or not math.isfinite(dt):
            raise ValueError(f"dt must be a positive finite number, got {dt}")
        if dt != self._dt_cache:
            self._discretize(dt)
        t = sample.stamp
        q = sample.link_angle
        # Velocities: the module's own observers unless the encoders publish velocities.
        lo = self.link_observer
        if isinstance(lo, ModelVelocityObserver):
            qdot = lo.update(q, dt, self.link_accel)
        else:
            qdot = lo.update(q, dt)
        w_m = self.motor_observer.update(sample.motor_angle, dt)
        if not math.isnan(sample.link_velocity):
            qdot = sample.link_velocity
        if not math.isnan(sample.motor_velocity):
            w_m = sample.motor_velocity
        i = self.index
        # Torque estimate (eq. 14) with the command in force while the sample was taken.
        est = self.estimator.estimate(sample.motor_angle, q, self.last_motor_torque)
        tau_hat = est.tau
        if self.balance is not None:
            if est.flagged:              # nothing to blend: start again on the next valid one
                self.balance.reset()
            else:
                tau_hat = self.balance.update(tau_hat, sample.motor_angle, w_m,
                                              self.last_motor_torque)
        ref = self.reference.at_lists(t)
        q_d = ref.q_d[i]
        qdot_d = ref.qdot_d[i]
        qddot_d = ref.qddot_d[i]
        e = q - q_d
        e_dot = qdot - qdot_d
        e_int = self.e_int
        x_c = self.x_c.tolist()
        # Dynamic output feedback (eq. 45, first line): v = C_c x_c + D_c ȳ, ȳ = x.
        C_c = self._C_c_l
        D_c = self._D_c_l
        v = D_c[0] * e_int + D_c[1] * e + D_c[2] * e_dot
        for j in range(self.nc):
            v += C_c[j] * x_c[j]
        # Nominal model and RBF compensation (eqs. 30, 34, 35).
        M0, demand = self.nominal.terms(q, qdot, ref)
        g0 = 1.0 / M0
        f0 = -demand / M0
        abs_x = [abs(e_int), abs(e), abs(e_dot)]
        rbf = self.rbf.outputs(q, qdot, abs_x)
        f_hat = f0 + rbf.f_hat
        g_hat = g0 * rbf.g_hat
        h_hat = rbf.h_hat
        omega_hat = rbf.omega_hat
        # Force: τ_d = J_Φ,i f_d (eq. 18), τ̂_c = τ_free - τ̂ (eq. 15 corrected).
        f_d = ref.f_d if self.constraint.active else 0.0
        tau_d = 0.0
        tau_c_hat = 0.0
        e_tau = 0.0
        if self.force_control and self.baseline is not None:
            ref_q = list(ref.q_d)          # own angle, the others' references
            ref_q[i] = q
            tau_d = self.constraint.jacobian_float(ref_q)[i] * f_d
            tau_c_hat = self.baseline.at(self.baseline_index, t) - tau_hat
            e_tau = tau_c_hat - tau_d          # eq. 46
            held = self._held_input
            if held is not None:
                held.select_held(contact_update(held.held, tau_c_hat, tau_d, e))
        if self.law == "project":
            a = qddot_d + v
            u = (a - f_hat - h_hat - omega_hat) / g_hat
            if self.force_control:
                u += (-tau_d if self.force_feedforward else 0.0) + self.z_tau
        else:
            # eq. 45 as printed (with the project's gains and error coordinates).
            a = v
            u = (v - f_hat - h_hat + e_tau - omega_hat) / g_hat - tau_c_hat
        # Inner transmission-torque loop and rotor inertia feedforward (motor side).
        delta_dot = w_m / self.gear_ratio - qdot
        N = self.gear_ratio
        tau_m = (u + self.K_T * (u - tau_hat) - self.D_T * delta_dot) / N \
            + self.rotor_inertia * N * a \
            + self.motor_viscous * w_m \
            + self.motor_coulomb * math.tanh(w_m / self.motor_v_scale)
        saturated = abs(tau_m) > self.torque_limit
        if saturated:
            tau_m = math.copysign(self.torque_limit, tau_m)
        # State updates (held over dt).
        s_x = self._s_x
        s_xc = self._s_xc
        s = s_x[0] * e_int + s_x[1] * e + s_x[2] * e_dot     # B_eᵀ P₁ x_e (eqs. 41-44)
        for j in range(self.nc):
            s += s_xc[j] * x_c[j]
        self.rbf.adapt(s, q, qdot, abs_x, g0 * (u + tau_c_hat), dt)
        Ad = self._Ad_l
        Bd = self._Bd_l
        xc_new = self.x_c
        for r in range(self.nc):
            Ar = Ad[r]
            Br = Bd[r]
            acc = Br[0] * e_int + Br[1] * e + Br[2] * e_dot
            for j in range(self.nc):
                acc += Ar[j] * x_c[j]
            xc_new[r] = acc
        self.e_int = e_int + e * dt
        if self.force_control and not saturated:
            self.z_tau += self.k_tau * e_tau * dt
        self.last_motor_torque = tau_m
        # The link's torque balance (eqs. 20-21 with τ̂ of eq. 14) for the link observer.
        self.link_accel = (tau_hat - demand) / M0
        self.steps += 1
        tele = ModuleTelemetry(
            tau_hat=tau_hat, tau_c_hat=tau_c_hat, tau_d=tau_d, f_d=f_d, q_d=q_d,
            qdot_d=qdot_d, qddot_d=qddot_d, e=e, e_int=e_int, e_dot=e_dot, v=v, f_hat=f_hat,
            g_hat=g_hat, h_hat=h_hat, omega_hat=omega_hat, z_tau=self.z_tau, u=u,
            motor_torque=tau_m, saturated=1.0 if saturated else 0.0,
            estimate_flag=1.0 if est.flagged else 0.0, qdot_hat=qdot, motor_velocity_hat=w_m)
        cmd = ModuleCommand(stamp=t, motor_torque=tau_m, telemetry=tele)
        self.last_command = cmd
        return cmd

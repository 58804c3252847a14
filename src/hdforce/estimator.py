"""Torque estimation of one joint module from its two encoders (section 2), plain numpy.

Deflection (eqs. 1-6 with θ_err = 0, in the project's sign convention of
:mod:`hdforce.harmonic_drive`)::

    delta = theta_m / N - q                                          (eq. 5, eq. 4 folded in)

where ``theta_m`` is the motor-side encoder angle (before the gear), ``q`` the link-side
encoder angle and N the gear ratio. By eq. 6, ``delta`` is the flexspline torsion plus the
wave-generator torsion seen through the gear (eq. 13, project signs)::

    delta = arctan(C_f tau_f) / (C_f K_fo) + dtheta_g(tau_g) / N

Joint torque estimate, eq. 14 with the corrected prefactor 1/C_f (docs/design.md §6; the paper
prints 1/C_g) and the project's sign convention::

    tau_f = (1 / C_f) tan(C_f K_fo (delta - dtheta_g(tau_g) / N))     (eq. 14 corrected)

with ``dtheta_g`` the wave-generator torsion of eq. 12
(:meth:`~hdforce.harmonic_drive.Compliance.wave_generator_torsion`). The wave-generator torque
``tau_g`` (motor side) is taken, per ``EstimatorParams.wave_generator_torque``, as

``"command"``
    the module's own motor torque command (the paper's approximation, below eq. 14): exact in
    steady state without rotor friction/inertia; off by the rotor's inertial and friction
    torque otherwise. The error this causes is bounded by the wave-generator term (see
    :meth:`TorqueEstimator.command_mode_error_bound`).
``"consistent"``
    ``tau_g = tau_f / N`` solved together with ``tau_f``, i.e. the exact inverse of eq. 13
    (:meth:`~hdforce.harmonic_drive.Compliance.torque_from_deflection`). Ignores the command.

Calibration (``hdforce identify``, :mod:`hdforce.identification`). A calibrated module also
knows its unit's kinematic error and hysteresis (``nominal.<joint>.harmonic_drive``):

    delta = theta_m / N + ke(theta_m) - q,   ke(θ) = Σ a_h sin(h θ + p_h)      (rad, link side)
    tau   = tau_spring(delta) + z

where ``z`` is the Dahl element ``ż = σ (ẋ - |ẋ| z / τ_h)`` driven by ``x = delta_h + ke``,
integrated exactly per sample (:func:`hdforce.identification.dahl_response` is the same
recursion, vectorized). ``delta_h`` is :class:`HysteresisInput` (``EstimatorParams.
hysteresis_input``): by default ``theta_m / N - q̂`` with q̂ the link angle through a type-2
tracking filter; else the measured deflection through a first-order low-pass. The raw measured
deflection would not do: the element's loop is ``2 τ_h / σ`` wide (32 µrad for 0.8 N·m and
5·10⁴ N·m/rad), a few counts of a 20-bit link encoder, so each noisy step would be a reversal.

Saturation near tan's pole. The flexspline law's torque goes to infinity as the tan argument
goes to ±π/2. The estimate is clipped where the argument reaches
``saturation_fraction · π/2``, i.e. at ``|tau_f| = tau_sat = tan(saturation_fraction·π/2)/C_f``
(3.18e3 N·m for C_f = 0.01, fraction 0.98), and :attr:`TorqueEstimate.saturated` is set. The
output is always finite.

Non-finite input (NaN/inf encoder angle, or a non-finite command in ``"command"`` mode): the
estimator does **not** propagate NaN. It returns the *last valid* estimate (0 N·m and 0 rad
before any valid sample) with :attr:`TorqueEstimate.invalid` set, and counts the event in
:attr:`TorqueEstimator.invalid_count`. The caller (control law) decides what to do with a
flagged estimate (hold, fault, safe state); :attr:`TorqueEstimate.flagged` is the one test.

Constraint torque, eq. 15 corrected (docs/design.md §6): with τ_c the environment's torque on the
robot (eq. 17), ``tau_c_hat = tau_free(t) - tau_hat`` where ``tau_free`` is the torque the
same motion needed in free space (a :class:`~hdforce.baseline.FreeSpaceBaseline`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hdforce.baseline import FreeSpaceBaseline
from hdforce.config import EstimatorParams, ModuleParams
from hdforce.harmonic_drive import Compliance
from hdforce.velocity_observer import VelocityObserver

FloatArray = NDArray[np.float64]


class HysteresisInput:
    """What the Dahl element is driven by, one sample at a time (rad, link side, without ke).

    ``link_tracker``: ``theta_m / N - q̂``, q̂ the link angle through an alpha-beta tracking
    filter (:class:`~hdforce.velocity_observer.VelocityObserver`), so the motor encoder's
    resolution (N times finer on the link side) carries the deflection's small motions and the
    link encoder's noise is filtered without a lag at constant velocity.
    ``deflection_lowpass``: ``theta_m / N - q`` through a causal first-order low-pass (exact
    discretization). The first sample starts either filter on itself. The torque estimator
    runs this class; the identification (:mod:`hdforce.identification`) runs it for
    ``deflection_lowpass`` and fits the tracker's element on the zero-phase deflection.

    A link that the constraint holds still while in contact (config b's joint2) can have its
    angle filtered much more: ``held_tracker_hz`` > 0 runs a second, slower tracker alongside,
    which :meth:`select_held` switches the output to (the law does, while its force estimate
    says it is in contact). On a free link the slower tracker lags the link's vibration, and
    the element then destabilizes the loop (docs/calibration.md, "A link the constraint
    holds").

    Parameters
    ----------
    params : EstimatorParams
    gear_ratio : float
    period : float
        Sample period (s).
    held_tracker_hz : float, optional
        Natural frequency (Hz) of the held link's tracker (damping
        ``hysteresis_tracker_damping``); 0 (the default): none.
    """

    def __init__(self, params: EstimatorParams, gear_ratio: float, period: float, *,
                 held_tracker_hz: float = 0.0) -> None:
        if not period > 0.0:
            raise ValueError(f"the sample period must be > 0, got {period}")
        if not held_tracker_hz >= 0.0:
            raise ValueError(f"held_tracker_hz must be >= 0, got {held_tracker_hz}")
        self.kind = params.hysteresis_input
        self.gear_ratio = float(gear_ratio)
        self.period = float(period)
        self._alpha = math.exp(-2.0 * math.pi * params.hysteresis_filter_hz * period)
        self._tracker = VelocityObserver(params.hysteresis_tracker_hz,
                                         params.hysteresis_tracker_damping)
        #: the slower tracker of a link the constraint holds (None: none); see select_held
        self._held_tracker = VelocityObserver(held_tracker_hz, params.hysteresis_tracker_damping) \
            if held_tracker_hz > 0.0 and self.kind == "link_tracker" else None
        self._use_held = False
        self._offset = 0.0
        self._y = math.nan

    def reset(self) -> None:
        """Forget the filter's state (the next sample starts it); back to the regular tracker."""
        self._tracker.reset()
        if self._held_tracker is not None:
            self._held_tracker.reset()
        self._use_held = False
        self._offset = 0.0
        self._y = math.nan

    @property
    def has_held_tracker(self) -> bool:
        """True when a slower tracker for a held link runs alongside the regular one."""
        return self._held_tracker is not None

    @property
    def held(self) -> bool:
        """True while the element's input uses the held link's tracker."""
        return self._use_held

    def select_held(self, held: bool) -> None:
        """Drive the element from the held link's tracker (``True``) or the regular one.

        Both trackers run at every sample, so the switch needs no start-up; the output is
        shifted by the two trackers' present difference, so that the element sees no step at
        the switch (it reads only the input's increments). Without a held tracker, selecting
        it is an error.
        """
        h = self._held_tracker
        if h is None:
            if held:
                raise ValueError("no held-link tracker (held_tracker_hz is 0)")
            return
        if held == self._use_held:
            return
        if h.initialized and self._tracker.initialized:
            new, old = (h, self._tracker) if held else (self._tracker, h)
            self._offset += new.angle - old.angle
        self._use_held = held

    def update(self, motor_angle: float, link_angle: float) -> float:
        """The element's input (rad) at this sample of ``theta_m`` and ``q`` (rad)."""
        if self.kind == "link_tracker":
            self._tracker.update(link_angle, self.period)
            h = self._held_tracker
            if h is None:
                return motor_angle / self.gear_ratio - self._tracker.angle
            h.update(link_angle, self.period)
            q_hat = h.angle if self._use_held else self._tracker.angle
            return motor_angle / self.gear_ratio - q_hat + self._offset
        delta = motor_angle / self.gear_ratio - link_angle
        if math.isnan(self._y):
            self._y = delta
        else:
            self._y = self._alpha * self._y + (1.0 - self._alpha) * delta
        return self._y

    @property
    def state(self) -> tuple[float, ...]:
        """The filter's state: the tracker's (q̂, q̂̇) (rad, rad/s) for ``link_tracker``, then
        the held link's tracker's (q̂, q̂̇) when there is one; the low-pass output (rad) for
        ``deflection_lowpass``; NaNs before the first sample. (The selection and the
        switch's offset are not in it: they are held.)"""
        if self.kind == "link_tracker":
            out: tuple[float, ...] = ()
            for t in (self._tracker, self._held_tracker):
                if t is not None:
                    out += (t.angle, t.velocity) if t.initialized else (math.nan, math.nan)
            return out
        return (self._y,)

    def set_state(self, values: tuple[float, ...]) -> None:
        """Write a :attr:`state` back (a linearization places and perturbs the filter); a NaN
        in it leaves the filter reset, so that the next sample starts it."""
        if len(values) != len(self.state):
            raise ValueError(f"{self.kind} has {len(self.state)} state values, got "
                             f"{len(values)}")
        if any(math.isnan(v) for v in values):
            held = self._use_held
            self.reset()
            self._use_held = held
            return
        if self.kind == "link_tracker":
            trackers = [t for t in (self._tracker, self._held_tracker) if t is not None]
            for k, t in enumerate(trackers):
                t.initialized = True
                t.angle, t.velocity = float(values[2 * k]), float(values[2 * k + 1])
        else:
            self._y = float(values[0])

    def series(self, motor_angle: FloatArray, link_angle: FloatArray) -> FloatArray:
        """The input along recorded samples (from a fresh state; the state is left reset)."""
        self.reset()
        out = np.empty(len(motor_angle))
        for k, (m, q) in enumerate(zip(motor_angle.tolist(), link_angle.tolist(),
                                       strict=True)):
            out[k] = self.update(m, q)
        self.reset()
        return out


@dataclass(frozen=True)
class TorqueEstimate:
    """One torque estimate of one module.

    Attributes
    ----------
    tau : float
        Estimated transmitted (flexspline) joint torque τ̂ (N·m, link side), always finite.
    deflection : float
        Link-side deflection ``theta_m / N - q`` (rad) it was computed from (the last valid
        one when ``invalid``).
    saturated : bool
        The tan argument of eq. 14 reached ``saturation_fraction · π/2``: ``tau`` is clipped
        at ±tau_sat and is only a bound on the true torque.
    invalid : bool
        The input was not finite; ``tau`` and ``deflection`` are the last valid values.
    """

    tau: float
    deflection: float
    saturated: bool
    invalid: bool = False

    @property
    def flagged(self) -> bool:
        """True when the estimate is not a plain model inversion (saturated or invalid)."""
        return self.saturated or self.invalid


class TorqueEstimator:
    """Joint torque estimator of one module (eqs. 5, 13, 14 corrected).

    Parameters
    ----------
    module : ModuleParams
        The module's *nominal* parameters (gear ratio, harmonic-drive compliance).
    params : EstimatorParams
        ``wave_generator_torque`` ("command" | "consistent"), ``saturation_fraction`` and the
        hysteresis element's filter.
    period : float, optional
        Sample period (s) of the calls to :meth:`estimate`; required when the module's
        nominal drive has a hysteresis element.
    held_link : bool, optional
        The constraint holds this module's link still while in contact: its element's input
        also runs the slower tracker ``params.held_tracker_hz`` (when > 0), which
        :meth:`HysteresisInput.select_held` switches to (the joint-module law does, in
        contact).

    Attributes
    ----------
    compliance : Compliance
        The compliance law used (eqs. 9-13).
    tau_sat : float
        Magnitude (N·m) at which the estimate saturates.
    invalid_count, saturated_count : int
        Number of invalid / saturated estimates since the last :meth:`reset`.
    """

    def __init__(self, module: ModuleParams, params: EstimatorParams,
                 period: float | None = None, *, held_link: bool = False) -> None:
        if not 0.0 < params.saturation_fraction < 1.0:
            raise ValueError(f"saturation_fraction must be in (0, 1), got "
                             f"{params.saturation_fraction}")
        if params.wave_generator_torque not in ("command", "consistent"):
            raise ValueError(f"unknown wave_generator_torque {params.wave_generator_torque!r}")
        self.compliance = Compliance(module.harmonic_drive, module.gear_ratio)
        self.gear_ratio = float(module.gear_ratio)
        self.mode = params.wave_generator_torque
        hd = module.harmonic_drive
        self._C_f = float(hd.C_f)
        self._CfKfo = float(hd.C_f * hd.K_fo)
        #: largest |tan argument| of eq. 14 before saturation (rad)
        self.arg_max = params.saturation_fraction * math.pi / 2.0
        self.tau_sat = math.tan(self.arg_max) / self._C_f
        # consistent mode: the deflection at which the exact inverse reaches tau_sat
        self._delta_sat = self.compliance.deflection(self.tau_sat)
        self._last_tau = 0.0
        self._last_delta = 0.0
        self.invalid_count = 0
        self.saturated_count = 0
        # calibration: kinematic error (order, amplitude, phase) and the Dahl element
        self._ke = tuple((float(h.order), float(h.amplitude), float(h.phase))
                         for h in hd.kinematic_error)
        self._hys_torque = float(hd.hysteresis.torque)
        self._hys_rate = 0.0
        self._hys_input: HysteresisInput | None = None
        if self._hys_torque > 0.0:
            if period is None or not period > 0.0:
                raise ValueError("a hysteresis element needs the sample period")
            self._hys_rate = float(hd.hysteresis.stiffness) / self._hys_torque
            self._hys_input = HysteresisInput(
                params, module.gear_ratio, period,
                held_tracker_hz=params.held_tracker_hz if held_link else 0.0)
        self._hys_in = math.nan
        self._z = 0.0
        self._spring_centre = math.nan

    def reset(self) -> None:
        """Forget the held estimate, the hysteresis state and the counters."""
        self._last_tau = 0.0
        self._last_delta = 0.0
        self.invalid_count = 0
        self.saturated_count = 0
        if self._hys_input is not None:
            self._hys_input.reset()
        self._hys_in = math.nan
        self._z = 0.0
        self._spring_centre = math.nan

    @property
    def hysteresis_torque(self) -> float:
        """The Dahl element's present torque z (N·m); 0 without one."""
        return self._z

    @property
    def hysteresis_input(self) -> HysteresisInput | None:
        """What drives the Dahl element (None without one)."""
        return self._hys_input

    @property
    def element_state(self) -> tuple[float, float]:
        """The Dahl element's (previous input x (rad, NaN before the first sample), z (N·m))."""
        return self._hys_in, self._z

    def set_element_state(self, last_input: float, z: float) -> None:
        """Write an :attr:`element_state` back; ``last_input`` NaN makes the next sample
        start the element without a step (z held)."""
        self._hys_in = float(last_input)
        self._z = float(z)

    def small_motion_element(self, centre: float) -> None:
        """For a linearization only: the element becomes the spring it is for small motions
        about the centre of its loop, ``z = σ_h (x - centre)`` (N·m, x and ``centre`` in rad),
        the exact Dahl step's first order without its curvature (which a finite difference
        would read as a relative stiffness error of σ_h |Δx| / (2 τ_h)). :meth:`reset` undoes
        it."""
        if not self._hys_torque > 0.0:
            raise ValueError("no hysteresis element to linearize")
        self._spring_centre = float(centre)

    def kinematic_error(self, motor_angle: float) -> float:
        """The calibrated kinematic error ke(theta_m) (rad, link side); 0 without one."""
        ke = 0.0
        for order, amp, phase in self._ke:
            ke += amp * math.sin(order * motor_angle + phase)
        return ke

    def _hysteresis(self, motor_angle: float, link_angle: float, ke: float) -> float:
        """One exact Dahl step on :class:`HysteresisInput` + ke; the element's torque (N·m)."""
        assert self._hys_input is not None
        x = self._hys_input.update(motor_angle, link_angle) + ke
        if not math.isnan(self._spring_centre):
            self._z = self._hys_rate * self._hys_torque * (x - self._spring_centre)
        elif not math.isnan(self._hys_in):
            step = x - self._hys_in
            if step != 0.0:
                target = math.copysign(self._hys_torque, step)
                self._z = target + (self._z - target) * math.exp(-self._hys_rate * abs(step))
        self._hys_in = x
        return self._z

    def deflection(self, motor_angle: float, link_angle: float) -> float:
        """Link-side deflection ``theta_m / N - q`` (rad), eq. 5 in the project's convention."""
        return motor_angle / self.gear_ratio - link_angle

    def wave_generator_correction(self, tau_g: float) -> float:
        """Wave-generator torsion seen on the link side, ``dtheta_g(tau_g) / N`` (rad), eq. 12."""
        return self.compliance.wave_generator_torsion(tau_g) / self.gear_ratio

    def command_mode_error_bound(self) -> float:
        """Bound on the link-side deflection error (rad) of ``"command"`` mode.

        Whatever ``tau_g`` the command implies, the wave-generator term of eq. 13 lies in
        ``±1/(C_g K_go N)``, so assuming the wrong one shifts the flexspline deflection by at
        most twice that.
        """
        p = self.compliance.params
        return 2.0 / (p.C_g * p.K_go * self.gear_ratio)

    def estimate(self, motor_angle: float, link_angle: float,
                 motor_command: float = 0.0) -> TorqueEstimate:
        """Estimate the joint torque from one encoder pair.

        Parameters
        ----------
        motor_angle : float
            Motor-side encoder angle theta_m (rad, before the gear).
        link_angle : float
            Link-side encoder angle q (rad).
        motor_command : float
            The motor torque command (N·m, motor side) in force while the sample was taken;
            used as tau_g in ``"command"`` mode, ignored in ``"consistent"`` mode.

        Returns
        -------
        TorqueEstimate
            Finite in every case; see the module docstring for saturation and invalid input.
        """
        delta = motor_angle / self.gear_ratio - link_angle
        bad = not math.isfinite(delta) or (self.mode == "command"
                                           and not math.isfinite(motor_command))
        if bad:
            self.invalid_count += 1
            return TorqueEstimate(self._last_tau, self._last_delta, False, True)
        z = 0.0
        if self._ke:
            ke = self.kinematic_error(motor_angle)
            if self._hys_torque > 0.0:
                z = self._hysteresis(motor_angle, link_angle, ke)
            delta += ke
        elif self._hys_torque > 0.0:
            z = self._hysteresis(motor_angle, link_angle, 0.0)
        if self.mode == "command":
            # eq. 14 corrected: tau_f = (1/C_f) tan(C_f K_fo (delta - dtheta_g(tau_g)/N))
            arg = self._CfKfo * (delta - self.compliance.wave_generator_torsion(
                motor_command) / self.gear_ratio)
            saturated = abs(arg) >= self.arg_max
            if saturated:
                tau = math.copysign(self.tau_sat, arg)
            else:
                tau = math.tan(arg) / self._C_f
        else:
            # eq. 13 inverted with tau_g = tau_f / N (the flexspline's tan argument is
            # arctan(C_f tau_f), so |arg| >= arg_max  <=>  |tau_f| >= tau_sat)
            saturated = abs(delta) >= self._delta_sat
            if saturated:
                tau = math.copysign(self.tau_sat, delta)
            else:
                tau = self.compliance.torque_from_deflection(delta)
        if saturated:
            self.saturated_count += 1
        tau += z
        self._last_tau = tau
        self._last_delta = delta
        return TorqueEstimate(tau, delta, saturated, False)


def constraint_torque(tau_hat: float, tau_free: float) -> float:
    """Eq. 15 corrected (docs/design.md §6): τ̂_c = τ_free - τ̂ (N·m).

    τ_c is the environment's torque on the robot (eq. 17: ``M q̈ + ... = u + τ_c``): with the
    same motion, ``u_free = u_constrained + τ_c``.
    """
    return tau_free - tau_hat


class ConstraintTorqueEstimator:
    """τ̂_c of one module from its torque estimate and a free-space baseline (eq. 15).

    Parameters
    ----------
    baseline : FreeSpaceBaseline
        τ_free over time for the configuration's joints.
    joint : str
        The module's name (its column in the baseline).
    """

    def __init__(self, baseline: FreeSpaceBaseline, joint: str) -> None:
        self.baseline = baseline
        self.joint_index = baseline.index(joint)

    def tau_free(self, t: float) -> float:
        """Free-space torque (N·m) at time ``t`` (s), interpolated, clamped at the ends."""
        return self.baseline.at(self.joint_index, t)

    def update(self, tau_hat: float, t: float) -> float:
        """τ̂_c = τ_free(t) - τ̂ (N·m) for the module's estimate ``tau_hat`` at time ``t``."""
        return self.baseline.at(self.joint_index, t) - tau_hat

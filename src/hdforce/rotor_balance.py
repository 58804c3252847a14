"""The rotor's torque balance as the low-frequency part of a module's torque estimate.

Eq. 14 reads the transmitted torque from the drive's deflection: its error is the compliance
model's (at the task's frequency, mostly the hysteresis element's lag behind the real drive's,
docs/calibration.md). The rotor gives the same torque a second way, from the module's own data
and its calibrated friction (the motor-side balance that ``hdforce identify`` fits)::

    J_m θ̈_m = τ_m - b_m ω_m - c_m tanh(ω_m / (N v_s)) - τ_f (1/N + ke'(θ_m))
              - μ |τ_f| / N · tanh(ω_m / (N v_s))

with τ_m the motor torque (the command, which the motor applies), b_m, c_m the rotor's
friction, ke' = d ke / d θ_m the calibrated kinematic error's slope and μ the drive's
load-dependent friction (``harmonic_drive.load_friction``). Solved for τ_f with eq. 14's τ̂ in
the small terms (linear in the measured signals, so no sign of a friction lags)::

    τ_bal = N (τ_m - b_m ω_m - c_m s) - N J_m θ̈_m - τ̂ (N ke' + μ sgn(τ̂) s),   s = tanh(·)

τ_bal needs θ̈_m, the encoder's second derivative, so it is only good at low frequency; eq. 14
is good at high frequency. :class:`RotorBalanceBlend` joins them::

    τ̃ = τ̂ + H (τ_bal - τ̂),   H(s) = a³ / (s + a)³,  a = 2π · crossover

H is causal and of unit DC gain; θ̈_m is taken as ``s² H`` of θ_m (proper, so no derivative is
formed on its own). Everything is discretized by the bilinear transform at the control period.
Plain floats; no middleware.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import bilinear

from hdforce.config import ModuleParams

__all__ = ["RotorBalanceBlend"]


class _Iir:
    """One SISO IIR filter (direct form II transposed), state allocated once."""

    def __init__(self, b: np.ndarray, a: np.ndarray) -> None:
        a0 = float(a[0])
        self.b = [float(v) / a0 for v in b]
        self.a = [float(v) / a0 for v in a]
        self.n = len(self.a) - 1
        if len(self.b) != self.n + 1:
            raise ValueError("numerator and denominator must have one length")
        self.z = [0.0] * self.n
        # the state that a unit constant input holds (steady state), for a bumpless start
        dc = sum(self.b) / sum(self.a)
        self._unit = [0.0] * self.n
        for k in range(self.n - 1, -1, -1):
            nxt = self._unit[k + 1] if k + 1 < self.n else 0.0
            self._unit[k] = self.b[k + 1] * 1.0 - self.a[k + 1] * dc + nxt

    @property
    def unit_state(self) -> tuple[float, ...]:
        """The state a unit constant input holds."""
        return tuple(self._unit)

    def start(self, x: float) -> None:
        """Hold the steady state of the constant input ``x``."""
        for k in range(self.n):
            self.z[k] = self._unit[k] * x

    def step(self, x: float) -> float:
        z = self.z
        y = self.b[0] * x + z[0]
        for k in range(self.n - 1):
            z[k] = self.b[k + 1] * x - self.a[k + 1] * y + z[k + 1]
        z[self.n - 1] = self.b[self.n] * x - self.a[self.n] * y
        return y


class RotorBalanceBlend:
    """τ̃ = τ̂ + H (τ_bal - τ̂) of one module (module docstring).

    Parameters
    ----------
    module : ModuleParams
        The module's *nominal* parameters: gear ratio N, rotor inertia J_m, rotor friction
        (``friction.motor_viscous``, ``motor_coulomb``, ``coulomb_velocity_scale``), the
        calibrated kinematic error and ``harmonic_drive.load_friction`` μ.
    crossover_hz : float
        The frequency a of H (Hz), > 0 and under a tenth of the sample rate.
    period : float
        Sample period (s) of the calls to :meth:`update`.
    """

    def __init__(self, module: ModuleParams, crossover_hz: float, period: float) -> None:
        if not period > 0.0 or not math.isfinite(period):
            raise ValueError(f"period must be a positive finite number, got {period}")
        if not 0.0 < crossover_hz <= 0.1 / period:
            raise ValueError(f"crossover {crossover_hz:g} Hz is not in (0, {0.1 / period:g}] "
                             f"Hz (a tenth of the sample rate)")
        self.gear_ratio = float(module.gear_ratio)
        self.rotor_inertia = float(module.rotor_inertia)
        fr = module.friction
        self.motor_viscous = float(fr.motor_viscous)
        self.motor_coulomb = float(fr.motor_coulomb)
        self.motor_v_scale = float(fr.coulomb_velocity_scale) * self.gear_ratio
        hd = module.harmonic_drive
        self.load_friction = float(hd.load_friction)
        self._ke = tuple((float(h.order), float(h.amplitude), float(h.phase))
                         for h in hd.kinematic_error)
        a = 2.0 * math.pi * crossover_hz
        den = [1.0, 3.0 * a, 3.0 * a * a, a ** 3]
        b_h, a_h = bilinear([a ** 3], den, fs=1.0 / period)
        b_acc, a_acc = bilinear([a ** 3, 0.0, 0.0], den, fs=1.0 / period)
        self._h_balance = _Iir(b_h, a_h)       # H τ_inst
        self._h_estimate = _Iir(b_h, a_h)      # H τ̂
        self._acc = _Iir(b_acc, a_acc)         # s² H θ_m (rad/s²)
        self._started = False

    def reset(self) -> None:
        """Forget the filters' state: the next :meth:`update` starts them anew, at the steady
        state of its inputs (no transient)."""
        self._started = False

    @property
    def state(self) -> tuple[float, ...]:
        """The three filters' states (H τ_inst, H τ̂, s² H θ_m; three each), for a
        linearization (:mod:`hdforce.loop_stability`)."""
        return (*self._h_balance.z, *self._h_estimate.z, *self._acc.z)

    def settled_state(self, tau_hat: float, motor_angle: float) -> tuple[float, ...]:
        """The :attr:`state` at rest at an operating point whose rotor balance agrees with
        eq. 14's ``tau_hat`` (N·m) at ``motor_angle`` (rad): the operating point of a
        linearization (:mod:`hdforce.loop_stability`). This blend is not changed."""
        return (*(u * tau_hat for u in self._h_balance.unit_state),
                *(u * tau_hat for u in self._h_estimate.unit_state),
                *(u * motor_angle for u in self._acc.unit_state))

    def set_state(self, values: tuple[float, ...]) -> None:
        """Write a :attr:`state` back; the blend counts as started."""
        n = self._acc.n
        if len(values) != 3 * n:
            raise ValueError(f"a rotor-balance state has {3 * n} values, got {len(values)}")
        self._h_balance.z[:] = values[:n]
        self._h_estimate.z[:] = values[n:2 * n]
        self._acc.z[:] = values[2 * n:]
        self._started = True

    def balance_without_inertia(self, tau_hat: float, motor_angle: float,
                                motor_velocity: float, motor_command: float) -> float:
        """``N (τ_m - b_m ω_m - c_m s) - τ̂ (N ke' + μ sgn(τ̂) s)`` (N·m, link side)."""
        N = self.gear_ratio
        s = math.tanh(motor_velocity / self.motor_v_scale)
        dke = 0.0
        for order, amp, phase in self._ke:
            dke += order * amp * math.cos(order * motor_angle + phase)
        drive = tau_hat * N * dke + self.load_friction * abs(tau_hat) * s
        return N * (motor_command - self.motor_viscous * motor_velocity
                    - self.motor_coulomb * s) - drive

    def update(self, tau_hat: float, motor_angle: float, motor_velocity: float,
               motor_command: float) -> float:
        """The blended torque τ̃ (N·m, link side) for one sample.

        Parameters
        ----------
        tau_hat : float
            Eq. 14's estimate τ̂ (N·m, link side) for this sample.
        motor_angle, motor_velocity : float
            θ_m (rad) and ω_m (rad/s), motor side.
        motor_command : float
            The motor torque in force while the sample was taken (N·m, motor side).
        """
        inst = self.balance_without_inertia(tau_hat, motor_angle, motor_velocity,
                                            motor_command)
        if not self._started:
            self._started = True
            self._h_balance.start(inst)
            self._h_estimate.start(tau_hat)
            self._acc.start(motor_angle)
        acc = self._acc.step(motor_angle)
        low_balance = self._h_balance.step(inst) - self.gear_ratio * self.rotor_inertia * acc
        return tau_hat + low_balance - self._h_estimate.step(tau_hat)

"""Velocity from encoder angles: a tracking observer per encoder, optionally with a model.

A real encoder gives counts, not velocities, so each joint module estimates its motor-side and
link-side velocities from its own angle samples. The observer is the discrete alpha-beta
tracking loop

    x_p = x̂ + T v̂                      prediction over the sample period T
    r   = y - x_p                      innovation (y: the measured angle)
    x̂   = x_p + l1 r
    v̂   = v̂ + (l2 / T) r

whose error dynamics ``z² + (l1 + l2 - 2) z + (1 - l1)`` get the poles of a continuous
second-order loop of natural frequency ``ω = 2π · bandwidth`` and damping ratio ζ mapped by
``z = exp(s T)``. It is type 2: it follows a constant-velocity ramp with no steady error, and a
constant acceleration ``a`` with the velocity error ``a · 2ζ/ω`` (continuous approximation); a
sinusoid of frequency f ≪ bandwidth is delayed by about ``2ζ/ω`` seconds.

Measured at 1 kHz on a 20-bit encoder (6.0 µrad counts) with 2 µrad noise, tracking
0.3 sin t + 0.01 t (``tests/test_velocity_observer.py`` checks these):

============  =====  ======================  ====================
bandwidth     ζ      velocity noise (rms)     delay of a 5 Hz wave
============  =====  ======================  ====================
150 Hz        0.7    1.4e-3 rad/s             ~1 ms (2ζ/ω = 1.5 ms)
50 Hz         1.0    1.3e-3 rad/s             ~6 ms (6.4 ms)
300 Hz        0.7    3.4e-3 rad/s             <1 ms (0.7 ms)
============  =====  ======================  ====================

:class:`ModelVelocityObserver` adds what a model predicts, the acceleration over each period,
and a third state for what it misses (``controller.velocity_observer.link_input: torque``:
the joint module's own torque balance of its link). Its velocity above the bandwidth is the
model's, so a low bandwidth no longer means a delay. On the same 20-bit encoder, 35 Hz,
ζ = 0.7 (``tests/test_velocity_observer.py``): velocity noise 3.3e-4 rad/s (the 300 Hz
tracking observer: 3.4e-3); a 120 Hz vibration of 0.1 mrad followed within 1 % of its
velocity with the exact acceleration, and with an acceleration 30 % short, within 30 %.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import numpy as np


def observer_gains(bandwidth_hz: float, damping: float, period: float) -> tuple[float, float]:
    """(l1, l2) of the alpha-beta observer with the poles of (ω = 2π bandwidth, ζ) at ``period``.

    Raises
    ------
    ValueError
        On non-positive arguments, or a bandwidth at or above the Nyquist frequency.
    """
    if not (bandwidth_hz > 0.0 and damping > 0.0 and period > 0.0):
        raise ValueError(f"observer bandwidth {bandwidth_hz}, damping {damping} and period "
                         f"{period} must be > 0")
    if bandwidth_hz * period >= 0.5:
        raise ValueError(f"observer bandwidth {bandwidth_hz:g} Hz is not below the Nyquist "
                         f"frequency {0.5 / period:g} Hz")
    w = 2.0 * math.pi * bandwidth_hz
    if damping >= 1.0:
        r = math.sqrt(damping * damping - 1.0)
        p1 = math.exp((-damping + r) * w * period)
        p2 = math.exp((-damping - r) * w * period)
        s, prod = p1 + p2, p1 * p2
    else:
        p = cmath.exp(complex(-damping * w, w * math.sqrt(1.0 - damping * damping)) * period)
        s, prod = 2.0 * p.real, abs(p) ** 2
    l1 = 1.0 - prod
    l2 = 2.0 - s - l1
    return l1, l2


@dataclass
class VelocityObserver:
    """One encoder channel's angle and velocity estimate.

    Parameters
    ----------
    bandwidth_hz : float
        Natural frequency of the observer loop (Hz).
    damping : float
        Damping ratio.

    Attributes
    ----------
    angle : float
        Filtered angle x̂ (rad).
    velocity : float
        Velocity estimate v̂ (rad/s).
    initialized : bool
        False until the first sample.
    """

    bandwidth_hz: float
    damping: float
    angle: float = 0.0
    velocity: float = 0.0
    initialized: bool = False
    _period: float = -1.0
    _l1: float = 0.0
    _l2_over_T: float = 0.0

    def __post_init__(self) -> None:
        observer_gains(self.bandwidth_hz, self.damping, 1e-3)  # validates the arguments

    def reset(self, angle: float | None = None, velocity: float = 0.0) -> None:
        """Forget the history; with ``angle`` start there (bumpless start from a sample)."""
        self.initialized = angle is not None
        self.angle = 0.0 if angle is None else angle
        self.velocity = velocity

    def update(self, angle: float, period: float) -> float:
        """Take the angle sample ``angle`` (rad), ``period`` (s) after the previous one; the
        velocity estimate (rad/s). The first sample only initializes (velocity 0)."""
        if not self.initialized:
            self.reset(angle)
            return self.velocity
        if period != self._period:
            l1, l2 = observer_gains(self.bandwidth_hz, self.damping, period)
            self._l1 = l1
            self._l2_over_T = l2 / period
            self._period = period
        x_p = self.angle + period * self.velocity
        r = angle - x_p
        self.angle = x_p + self._l1 * r
        self.velocity += self._l2_over_T * r
        return self.velocity


def model_observer_gains(bandwidth_hz: float, damping: float, period: float
                         ) -> tuple[float, float, float]:
    """(l1, l2, l3) of :class:`ModelVelocityObserver` with its three error poles at ``period``.

    The continuous poles are ``-ω`` and ``-ζω ± jω√(1-ζ²)`` (ω = 2π bandwidth; for ζ ≥ 1 the
    pair is real, ``-ζω ± ω√(ζ²-1)``), mapped by ``z = exp(s T)``. The error of the
    predictor-corrector form, ``e⁺ = (I - L H) F e``, has the eigenvalues of ``F - L (H F)``;
    ``L`` places them (Ackermann's formula on the pair ``(F, H F)``).

    Raises
    ------
    ValueError
        As :func:`observer_gains`.
    """
    observer_gains(bandwidth_hz, damping, period)   # validates the arguments
    w = 2.0 * math.pi * bandwidth_hz
    T = period
    if damping >= 1.0:
        r = math.sqrt(damping * damping - 1.0)
        pair = [complex((-damping + r) * w), complex((-damping - r) * w)]
    else:
        pair = [complex(-damping * w, w * math.sqrt(1.0 - damping * damping)),
                complex(-damping * w, -w * math.sqrt(1.0 - damping * damping))]
    z = np.exp(np.array([-w, *pair], dtype=complex) * T)
    coeffs = np.real(np.poly(z))                       # z³ + c2 z² + c1 z + c0
    F = np.array([[1.0, T, 0.5 * T * T], [0.0, 1.0, T], [0.0, 0.0, 1.0]])
    C = F[0]                                           # H F, H = [1, 0, 0]
    obs = np.vstack([C, C @ F, C @ F @ F])             # observability matrix of (F, H F)
    p_F = (F @ F @ F + coeffs[1] * F @ F + coeffs[2] * F + coeffs[3] * np.eye(3))
    L = p_F @ np.linalg.solve(obs, np.array([0.0, 0.0, 1.0]))   # Ackermann
    return float(L[0]), float(L[1] * T), float(L[2] * T * T)


@dataclass
class ModelVelocityObserver:
    """One encoder channel's angle, velocity and unmodelled acceleration, with a known input.

    The tracking loop of :class:`VelocityObserver` with the acceleration that a model
    predicts, ``a_in`` (rad/s²), as a feedforward, and a third state ``d̂`` for what the model
    misses (rad/s², constant between samples):

        x_p = x̂ + T v̂ + T²/2 (a_in + d̂)
        v_p = v̂ + T (a_in + d̂)
        r   = y - x_p
        x̂   = x_p + l1 r,   v̂ = v_p + (l2 / T) r,   d̂ = d̂ + (l3 / T²) r

    Above its bandwidth the velocity comes from integrating ``a_in``, not from differencing
    the encoder, so the encoder's counts and noise reach it much less; a model error
    (e.g. the inertia) scales only the part above the bandwidth. It follows a constant
    unmodelled acceleration with no steady error (type 3).

    Parameters
    ----------
    bandwidth_hz, damping : float
        The poles (:func:`model_observer_gains`).
    """

    bandwidth_hz: float
    damping: float
    angle: float = 0.0
    velocity: float = 0.0
    disturbance: float = 0.0
    initialized: bool = False
    _period: float = -1.0
    _l1: float = 0.0
    _l2_over_T: float = 0.0
    _l3_over_T2: float = 0.0

    def __post_init__(self) -> None:
        observer_gains(self.bandwidth_hz, self.damping, 1e-3)  # validates the arguments

    def reset(self, angle: float | None = None, velocity: float = 0.0,
              disturbance: float = 0.0) -> None:
        """Forget the history; with ``angle`` start there (bumpless start from a sample)."""
        self.initialized = angle is not None
        self.angle = 0.0 if angle is None else angle
        self.velocity = velocity
        self.disturbance = disturbance

    def update(self, angle: float, period: float, acceleration: float) -> float:
        """Take the angle sample ``angle`` (rad), ``period`` (s) after the previous one, over
        which the model's acceleration was ``acceleration`` (rad/s²); the velocity estimate
        (rad/s). The first sample only initializes (velocity 0)."""
        if not self.initialized:
            self.reset(angle)
            return self.velocity
        if period != self._period:
            l1, l2, l3 = model_observer_gains(self.bandwidth_hz, self.damping, period)
            self._l1 = l1
            self._l2_over_T = l2 / period
            self._l3_over_T2 = l3 / (period * period)
            self._period = period
        acc = acceleration + self.disturbance
        x_p = self.angle + period * (self.velocity + 0.5 * period * acc)
        v_p = self.velocity + period * acc
        r = angle - x_p
        self.angle = x_p + self._l1 * r
        self.velocity = v_p + self._l2_over_T * r
        self.disturbance += self._l3_over_T2 * r
        return self.velocity

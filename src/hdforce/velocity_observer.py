"""Velocity from encoder angles: a second-order tracking observer per encoder (plain Python).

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
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass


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

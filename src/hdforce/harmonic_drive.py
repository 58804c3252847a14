"""The harmonic drive's nonlinear compliance (section 2, eqs. 9-13), plain numpy.

Sign convention of the project (docs/design.md §5, ``docs/paper_mapping.md``): the motor-side
encoder counts in the direction that makes the link-side deflection

    delta = theta_m / N - q                                   (eq. 5 with eq. 4's sign folded in)

positive when the motor drives the link forward. ``tau`` is the transmitted (flexspline) joint
torque on the link side, positive when it drives the link forward; the wave generator carries
``tau_g = tau / N`` on the motor side (ideal gear, no loss). The deflection is the series sum of
the flexspline torsion (eq. 10) and the wave-generator torsion (eq. 12) seen through the gear:

    delta(tau) = arctan(C_f tau) / (C_f K_fo)
               + sign(tau_g) (1 - exp(-C_g |tau_g|)) / (C_g K_go N)          (eq. 13)

(eq. 13 prints a minus sign between the terms because of eq. 4's theta_gs = -N theta_fs.)
``delta`` is strictly increasing and bounded by :func:`max_deflection`; its inverse
:func:`torque_from_deflection` is computed by a safeguarded Newton iteration. Beyond
``tau_model_limit`` (default ``10 / C_f``, where the flexspline's local stiffness is already 101
times K_fo) the simulator continues the law linearly with its end slope, so that the spring
stays finite; the estimator instead saturates and flags (see :mod:`hdforce.estimator`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from hdforce.config import HarmonicDriveParams

#: Flexspline torque (times C_f) beyond which the simulator's spring continues linearly.
MODEL_LIMIT_CF_TAU = 10.0


@dataclass(frozen=True)
class Compliance:
    """The compliance law of one module's harmonic drive.

    Parameters
    ----------
    params : HarmonicDriveParams
        K_fo (N·m/rad), C_f (1/N·m), K_go (N·m/rad, motor side), C_g (1/N·m, motor side).
    gear_ratio : float
        N > 1.
    """

    params: HarmonicDriveParams
    gear_ratio: float
    # Derived constants of the per-sample inverse (set in __post_init__; not part of the
    # value: equality, hashing and repr use params and gear_ratio only).
    _CfKfo: float = field(init=False, repr=False, compare=False, default=0.0)
    _CgKgo: float = field(init=False, repr=False, compare=False, default=0.0)
    _KgoNN: float = field(init=False, repr=False, compare=False, default=0.0)
    _wg_max: float = field(init=False, repr=False, compare=False, default=0.0)
    _dmax: float = field(init=False, repr=False, compare=False, default=0.0)

    def __post_init__(self) -> None:
        p = self.params
        n = self.gear_ratio
        # the same products, in the same order, as the per-call formulas below
        object.__setattr__(self, "_CfKfo", p.C_f * p.K_fo)
        object.__setattr__(self, "_CgKgo", p.C_g * p.K_go)
        object.__setattr__(self, "_KgoNN", p.K_go * n * n)
        object.__setattr__(self, "_wg_max", 1.0 / (p.C_g * p.K_go * n))
        object.__setattr__(self, "_dmax", self.max_deflection())

    @property
    def tau_model_limit(self) -> float:
        """Torque magnitude (N·m) beyond which the simulator's law is linear."""
        return MODEL_LIMIT_CF_TAU / self.params.C_f

    def flexspline_torsion(self, tau: float) -> float:
        """Eq. 10: flexspline torsion (rad) under link-side torque ``tau`` (N·m)."""
        p = self.params
        return math.atan(p.C_f * tau) / (p.C_f * p.K_fo)

    def wave_generator_torsion(self, tau_g: float) -> float:
        """Eq. 12: wave-generator torsion (rad, motor side) under motor-side torque ``tau_g``."""
        p = self.params
        return math.copysign(1.0 - math.exp(-p.C_g * abs(tau_g)), tau_g) / (p.C_g * p.K_go)

    def deflection(self, tau: float) -> float:
        """Eq. 13: link-side deflection (rad) that transmits ``tau`` (N·m, link side)."""
        return self.flexspline_torsion(tau) + self.wave_generator_torsion(
            tau / self.gear_ratio) / self.gear_ratio

    def compliance(self, tau: float) -> float:
        """d(delta)/d(tau) (rad/N·m): 1/K_fL (eq. 9) + 1/(N² K_gL) (eq. 11)."""
        p = self.params
        n = self.gear_ratio
        return 1.0 / (p.K_fo * (1.0 + (p.C_f * tau) ** 2)) + math.exp(
            -p.C_g * abs(tau) / n) / (p.K_go * n * n)

    def stiffness(self, tau: float) -> float:
        """Local stiffness d(tau)/d(delta) (N·m/rad) at torque ``tau``."""
        return 1.0 / self.compliance(tau)

    def max_deflection(self) -> float:
        """Supremum of :meth:`deflection` (rad): the law's torque goes to infinity there."""
        p = self.params
        return math.pi / (2.0 * p.C_f * p.K_fo) + 1.0 / (p.C_g * p.K_go * self.gear_ratio)

    def torque_from_deflection(self, delta: float, tol: float = 1e-14) -> float:
        """Inverse of :meth:`deflection` (N·m) for ``|delta| < max_deflection()``.

        Raises
        ------
        ValueError
            If ``delta`` is not finite or not inside the law's range.
        """
        if not math.isfinite(delta):
            raise ValueError(f"deflection must be finite, got {delta}")
        if abs(delta) >= self._dmax:
            raise ValueError(f"deflection {delta:.6g} rad is outside the compliance law's "
                             f"range (|delta| < {self._dmax:.6g} rad)")
        s = 1.0 if delta >= 0.0 else -1.0
        target = abs(delta)
        p = self.params
        n = self.gear_ratio
        C_f = p.C_f
        C_g = p.C_g
        K_fo = p.K_fo
        CfKfo = self._CfKfo
        CgKgo = self._CgKgo
        KgoNN = self._KgoNN
        atan = math.atan
        exp = math.exp
        copysign = math.copysign
        # A lower bound of the root: the flexspline alone with the wave generator at its
        # largest torsion. delta(tau) is concave for tau > 0, so Newton from below never
        # overshoots the root and converges monotonically.
        arg = CfKfo * (target - self._wg_max)
        tau = math.tan(arg) / C_f if arg > 0.0 else 0.0
        # Newton on deflection(tau) = target; the loop body is deflection() and compliance()
        # written out (same operations, bit-identical), without the per-call overhead.
        for _ in range(100):
            tau_g = tau / n
            err = (atan(C_f * tau) / CfKfo
                   + copysign(1.0 - exp(-C_g * abs(tau_g)), tau_g) / CgKgo / n) - target
            if abs(err) <= tol:
                break
            cf_tau = C_f * tau
            step = err / (1.0 / (K_fo * (1.0 + cf_tau ** 2)) + exp(-C_g * abs(tau) / n) / KgoNN)
            tau -= step
            if abs(step) <= 1e-15 * max(1.0, abs(tau)):
                break
        return s * tau

    def simulator_torque(self, delta: float) -> float:
        """The torque the simulator applies (N·m): the exact law up to ``tau_model_limit``,
        continued linearly with the end slope beyond it."""
        tau_lim = self.tau_model_limit
        d_lim = self.deflection(tau_lim)
        if abs(delta) <= d_lim:
            return self.torque_from_deflection(delta)
        k_end = self.stiffness(tau_lim)
        return math.copysign(tau_lim + k_end * (abs(delta) - d_lim), delta)


def deflection_array(tau: NDArray[np.float64], K_fo: float, C_f: float, K_go: float,
                     C_g: float, gear_ratio: float) -> NDArray[np.float64]:
    """Eq. 13 (:meth:`Compliance.deflection`) over an array of torques ``tau`` (N·m), with the
    parameters as plain floats (a fit varies them); the link-side deflection (rad)."""
    flex = np.arctan(C_f * tau) / (C_f * K_fo)
    wave = np.sign(tau) * (1.0 - np.exp(-C_g * np.abs(tau) / gear_ratio)) / (
        C_g * K_go * gear_ratio)
    out: NDArray[np.float64] = flex + wave
    return out

"""The simulated harmonic drive's torque-deflection laws (the plant's, not the controllers').

This module is the simulator's own statement of how its drives deflect. It is written
independently of the controllers' model (``hdforce.harmonic_drive``), which the simulator never
imports: a test compares the two where they describe the same law, and everywhere else they are
free to differ, as a real drive differs from its data sheet.

Two spring laws (``plant.modules[i].transmission.compliance``):

``paper`` (:class:`PaperSpring`)
    The paper's series flexspline / wave-generator compliance, eqs. 9-13 (link side, gear
    ratio N, wave-generator torque ``tau / N``)::

        delta(tau) = atan(C_f tau) / (C_f K_fo)
                   + sign(tau) (1 - exp(-C_g |tau| / N)) / (C_g K_go N)

    strictly increasing and bounded; the simulator applies it up to ``LIMIT_CF_TAU / C_f``
    (where the flexspline's local stiffness is already 101 times K_fo) and continues it
    linearly with its end slope beyond, so that the spring stays finite.
``catalog`` (:class:`CatalogSpring`)
    The piecewise-linear curve of harmonic-drive catalogs: stiffness K1 up to the break torque
    T1, K2 up to T2, K3 beyond.

The passive-force callback (``passive.c``) evaluates the same laws in C at every integrator
stage; the Python classes here place the initial state and feed the callback its constants.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hdforce.config import CatalogStiffness, HarmonicDriveParams, ModuleParams

#: C_f times the torque beyond which the paper spring is continued linearly.
LIMIT_CF_TAU = 10.0


@dataclass(frozen=True)
class PaperSpring:
    """The paper's compliance law of one simulated drive (see the module docstring).

    Parameters
    ----------
    K_fo, C_f, K_go, C_g : float
        Eqs. 9 and 11 (N·m/rad, 1/N·m, N·m/rad, 1/N·m).
    N : float
        Gear ratio.
    """

    K_fo: float
    C_f: float
    K_go: float
    C_g: float
    N: float

    @classmethod
    def from_params(cls, hd: HarmonicDriveParams, gear_ratio: float) -> PaperSpring:
        return cls(K_fo=hd.K_fo, C_f=hd.C_f, K_go=hd.K_go, C_g=hd.C_g, N=gear_ratio)

    @property
    def torque_limit(self) -> float:
        """|τ| (N·m) beyond which the law is continued linearly."""
        return LIMIT_CF_TAU / self.C_f

    def deflection(self, tau: float) -> float:
        """Link-side deflection (rad) carrying ``tau`` (N·m), eq. 13 (no linear extension)."""
        flex = math.atan(self.C_f * tau) / (self.C_f * self.K_fo)
        wave = math.copysign(1.0 - math.exp(-self.C_g * abs(tau) / self.N), tau) \
            / (self.C_g * self.K_go * self.N)
        return flex + wave

    def stiffness(self, tau: float) -> float:
        """dτ/dδ (N·m/rad) at ``tau``."""
        flex = 1.0 / (self.K_fo * (1.0 + (self.C_f * tau) ** 2))
        wave = math.exp(-self.C_g * abs(tau) / self.N) / (self.K_go * self.N * self.N)
        return 1.0 / (flex + wave)

    def torque(self, delta: float) -> float:
        """Spring torque (N·m) at deflection ``delta`` (rad), linear beyond the limit.

        Bisection on the monotone law to machine precision (no Newton: an independent route to
        the root that the C callback finds by Newton's method).
        """
        d_lim = self.deflection(self.torque_limit)
        a = abs(delta)
        if a > d_lim:
            return math.copysign(self.torque_limit + self.stiffness(self.torque_limit)
                                 * (a - d_lim), delta)
        lo, hi = 0.0, self.torque_limit
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if mid in (lo, hi):
                break
            if self.deflection(mid) < a:
                lo = mid
            else:
                hi = mid
        return math.copysign(0.5 * (lo + hi), delta)


@dataclass(frozen=True)
class CatalogSpring:
    """Piecewise-linear catalog stiffness of one simulated drive.

    Parameters
    ----------
    K1, K2, K3 : float
        Segment stiffnesses (N·m/rad).
    T1, T2 : float
        Break torques (N·m).
    """

    K1: float
    K2: float
    K3: float
    T1: float
    T2: float

    @classmethod
    def from_params(cls, c: CatalogStiffness) -> CatalogSpring:
        return cls(K1=c.K1, K2=c.K2, K3=c.K3, T1=c.T1, T2=c.T2)

    def deflection(self, tau: float) -> float:
        """Deflection (rad) carrying ``tau`` (N·m)."""
        a = abs(tau)
        if a <= self.T1:
            d = a / self.K1
        elif a <= self.T2:
            d = self.T1 / self.K1 + (a - self.T1) / self.K2
        else:
            d = self.T1 / self.K1 + (self.T2 - self.T1) / self.K2 + (a - self.T2) / self.K3
        return math.copysign(d, tau)

    def stiffness(self, tau: float) -> float:
        """dτ/dδ (N·m/rad) at ``tau``."""
        a = abs(tau)
        return self.K1 if a < self.T1 else (self.K2 if a < self.T2 else self.K3)

    def torque(self, delta: float) -> float:
        """Spring torque (N·m) at ``delta`` (rad)."""
        d1 = self.T1 / self.K1
        d2 = d1 + (self.T2 - self.T1) / self.K2
        a = abs(delta)
        if a <= d1:
            t = self.K1 * a
        elif a <= d2:
            t = self.T1 + self.K2 * (a - d1)
        else:
            t = self.T2 + self.K3 * (a - d2)
        return math.copysign(t, delta)


Spring = PaperSpring | CatalogSpring


def spring_of(module: ModuleParams) -> Spring:
    """The spring law of a plant module."""
    tr = module.transmission
    if tr.compliance == "catalog" and tr.catalog is not None:
        return CatalogSpring.from_params(tr.catalog)
    return PaperSpring.from_params(module.harmonic_drive, module.gear_ratio)


def kinematic_error(module: ModuleParams, theta_m: float) -> float:
    """The kinematic error (rad, link side) of a plant module at wave-generator angle
    ``theta_m`` (rad): ``Σ amplitude sin(order theta_m + phase)``."""
    return sum((h.amplitude * math.sin(h.order * theta_m + h.phase)
                for h in module.transmission.kinematic_error), 0.0)

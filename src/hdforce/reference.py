"""Per-module references q_d, q̇_d, q̈_d and the desired force f_d, ḟ_d (section 5, eqs. 75-80).

Every module computes its reference from the configuration alone (``config.task``,
``config.initial``, ``config.constraint`` and the nominal link lengths): no communication.

Signals (``config.task.references[joint]``, :class:`~hdforce.config.Signal`)
------------------------------------------------------------------------------
``sinusoid``
    ``offset + cos·cos(ω t) + sin·sin(ω t)`` (eqs. 75, 78), derivatives analytic.
``constant``
    ``offset``.
``on_constraint``
    The angle of that module which puts the arm on the constraint Φ(q) = 0 given the other
    modules' references (eq. 76 for config a). Solved by Newton
    (:meth:`~hdforce.constraints.base.ConstraintBase.solve_for_jacobian_float`, the
    plain-float form of :meth:`~hdforce.constraints.base.ConstraintBase.solve_for`,
    |Φ| < 1e-13) started from the previous call's solution (advanced by its second-order
    Taylor step when the previous call is less than 0.1 s away), or from the module's initial angle
    ``config.initial.q[joint]`` on the first call and after :meth:`TaskReference.reset`:
    the branch of the initial state is followed continuously. (Newton from the initial
    angle at every call would make ``at(t)`` history-free but cost 2-3 times more; with the
    warm start the same sequence of calls gives bit-identical results, and different call
    histories agree to the solver's tolerance.) Its velocity and acceleration are exact, by
    implicit differentiation of Φ(q_d(t)) = 0::

        J_k q̇_k = -Σ_{j≠k} J_j q̇_j
        J_k q̈_k = -Σ_{j≠k} J_j q̈_j - q̇ᵀ H q̇          (J = J_Φ(q_d), H = d²Φ/dq²)

    For a ``joint_cosine`` constraint on that module (config b, eq. 79) the value is the fixed
    angle ``±arccos(-offset/coefficient) + 2πk`` nearest the initial angle, with zero
    derivatives.

Per-step path
-------------
:meth:`TaskReference.at_lists` computes everything in plain Python floats (numpy's per-call
overhead dominates at n = 2..3 modules) and returns lists (:class:`ReferenceLists`);
:meth:`TaskReference.at` is the same numbers as arrays (:class:`ReferencePoint`), for the
vectorized and API uses. A control loop at 1 kHz should call ``at_lists``.

Smooth start (``task.smooth_start`` = T > 0)
----------------------------------------------
A quintic ``s(τ) = 10τ³ - 15τ⁴ + 6τ⁵``, τ = clip(t/T, 0, 1), goes from 0 to 1 with ṡ and s̈
zero at both ends (so q_d, q̇_d, q̈_d are continuous at t = T). For every module that is not
``on_constraint``::

    q_d = q0 + s (q_task - q0)
    q̇_d = ṡ (q_task - q0) + s q̇_task
    q̈_d = s̈ (q_task - q0) + 2 ṡ q̇_task + s q̈_task

with q0 the initial state (``config.initial.q``). The ``on_constraint`` module is then solved
from these blended references, so the blended reference stays on the surface (if the initial
state is not on the surface, the on_constraint module's reference starts on the surface, not
at its initial angle). The force is blended as ``f_d = s f_task``, ``ḟ_d = ṡ f_task + s ḟ_task``.
Before t = 0 the reference is the one at t = 0; with T = 0 there is no blend.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from hdforce.config import Config, Signal
from hdforce.constraints import make_constraint
from hdforce.errors import ConfigError

FloatArray = NDArray[np.float64]


def signal_value(sig: Signal, t: float) -> tuple[float, float, float]:
    """Value and first two time derivatives of a ``sinusoid`` or ``constant`` signal at t.

    Raises
    ------
    ValueError
        For ``on_constraint`` (it is not a function of time alone).
    """
    if sig.type == "constant":
        return sig.offset, 0.0, 0.0
    if sig.type == "sinusoid":
        w = sig.omega
        c = math.cos(w * t)
        s = math.sin(w * t)
        value = sig.offset + sig.cos * c + sig.sin * s
        rate = w * (-sig.cos * s + sig.sin * c)
        acc = -w * w * (sig.cos * c + sig.sin * s)
        return value, rate, acc
    raise ValueError(f"signal type {sig.type!r} has no closed form")


def quintic_blend(t: float, duration: float) -> tuple[float, float, float]:
    """s, ṡ, s̈ of the quintic ``10τ³ - 15τ⁴ + 6τ⁵``, τ = clip(t/duration, 0, 1).

    ``duration`` <= 0 gives (1, 0, 0) (no blend).
    """
    if duration <= 0.0 or t >= duration:
        return 1.0, 0.0, 0.0
    if t <= 0.0:
        return 0.0, 0.0, 0.0
    x = t / duration
    x2 = x * x
    s = x2 * x * (10.0 - 15.0 * x + 6.0 * x2)
    sd = 30.0 * x2 * (1.0 - 2.0 * x + x2) / duration
    sdd = 60.0 * x * (1.0 - 3.0 * x + 2.0 * x2) / (duration * duration)
    return s, sd, sdd


@dataclass(frozen=True)
class ReferencePoint:
    """The references of every module at one time (new arrays on every call).

    Attributes
    ----------
    t : float
        Time (s).
    q_d, qdot_d, qddot_d : (n,) ndarray
        Position (rad), velocity (rad/s) and acceleration (rad/s²) references, module order.
    f_d, fdot_d : float
        Desired constraint force (N) and its rate (N/s).
    J_phi : (n,) ndarray
        J_Φ(q_d) (eq. 18), zeros without a constraint.
    tau_d : (n,) ndarray
        Desired constraint torques ``J_Φ(q_d) f_d`` (N·m), eq. 18 at the reference.
    """

    t: float
    q_d: FloatArray
    qdot_d: FloatArray
    qddot_d: FloatArray
    f_d: float
    fdot_d: float
    J_phi: FloatArray
    tau_d: FloatArray


class ReferenceLists(NamedTuple):
    """:class:`ReferencePoint` in plain Python floats (new lists on every call).

    Attributes
    ----------
    t : float
        Time (s).
    q_d, qdot_d, qddot_d : list of n float
        Position (rad), velocity (rad/s) and acceleration (rad/s²) references, module order.
    f_d, fdot_d : float
        Desired constraint force (N) and its rate (N/s).
    J_phi : list of n float
        J_Φ(q_d) (eq. 18), zeros without a constraint; τ_d,i = J_phi[i] · f_d (N·m).
    """

    t: float
    q_d: list[float]
    qdot_d: list[float]
    qddot_d: list[float]
    f_d: float
    fdot_d: float
    J_phi: list[float]


@dataclass(frozen=True)
class ModuleReferencePoint:
    """One module's references at one time (floats; see :class:`ReferencePoint`)."""

    t: float
    q_d: float
    qdot_d: float
    qddot_d: float
    f_d: float
    fdot_d: float
    J_phi: float
    tau_d: float


class TaskReference:
    """The task's references for every module (see the module docstring).

    Parameters
    ----------
    config : Config
        Uses ``task``, ``initial``, ``constraint`` and ``nominal`` (link lengths, mountings).

    Raises
    ------
    ConfigError
        If a module uses ``on_constraint`` without a constraint that depends on its angle, or
        the surface cannot be reached at the start.
    """

    def __init__(self, config: Config) -> None:
        self.names = config.nominal.names
        self.n = len(self.names)
        self.task = config.task
        self.duration = float(config.task.smooth_start)
        self.q0 = np.array([config.initial.q[j] for j in self.names], dtype=np.float64)
        self._q0: list[float] = self.q0.tolist()
        self.signals = tuple(config.task.references[j] for j in self.names)
        self.constraint = make_constraint(config.constraint, config.nominal)
        on = [i for i, s in enumerate(self.signals) if s.type == "on_constraint"]
        self.on_index = on[0] if on else -1
        self._fixed_angle: float | None = None
        self._last_on = float(self.q0[self.on_index]) if self.on_index >= 0 else 0.0
        self._last_t = math.nan
        self._last_rate = 0.0
        self._last_acc = 0.0
        self._file = config.path
        if self.on_index >= 0:
            joint = self.names[self.on_index]
            key = f"task.references.{joint}"
            c = self.constraint
            if not c.active:
                raise ConfigError(self._file, key, "on_constraint needs a constraint "
                                                   "(constraint.type is none)")
            if c.held_joint >= 0:
                if c.held_joint != self.on_index:
                    raise ConfigError(self._file, key,
                                      f"the {c.params.type} constraint is on "
                                      f"{self.names[c.held_joint]}, not on {joint}: "
                                      f"on_constraint cannot move it")
                self._fixed_angle = c.held_angle(float(self.q0[self.on_index]))
            else:
                try:
                    self.at(0.0)
                    self.at(self.duration)
                except ValueError as exc:
                    raise ConfigError(self._file, key, str(exc)) from None
                self.reset()

    def reset(self) -> None:
        """Restart the on_constraint Newton iteration from the initial angle."""
        if self.on_index >= 0:
            self._last_on = float(self.q0[self.on_index])
        self._last_t = math.nan
        self._last_rate = 0.0
        self._last_acc = 0.0

    @property
    def fixed_angle(self) -> float | None:
        """The on_constraint module's fixed angle for a joint_cosine constraint, else None."""
        return self._fixed_angle

    def at(self, t: float) -> ReferencePoint:
        """References of every module at time ``t`` (s).

        :meth:`at_lists` with the lists turned into arrays (the same numbers).

        Raises
        ------
        ValueError
            If ``t`` is not finite, or the on_constraint module cannot reach the surface or
            sits at a singular point (J_Φ,k = 0) at this time.
        """
        r = self.at_lists(t)
        J_phi = np.array(r.J_phi)
        return ReferencePoint(t=t, q_d=np.array(r.q_d), qdot_d=np.array(r.qdot_d),
                              qddot_d=np.array(r.qddot_d), f_d=r.f_d, fdot_d=r.fdot_d,
                              J_phi=J_phi, tau_d=J_phi * r.f_d)

    def at_lists(self, t: float) -> ReferenceLists:
        """:meth:`at` in plain Python floats and lists (the per-step fast path).

        Calls to :meth:`at` and :meth:`at_lists` share the Newton warm start: a sequence of
        calls gives the same numbers whichever of the two is used.

        Raises
        ------
        ValueError
            As :meth:`at`.
        """
        if not math.isfinite(t):
            raise ValueError(f"reference time must be finite, got {t}")
        s, sd, sdd = quintic_blend(t, self.duration)
        # Plain floats throughout (per-step path; numpy overhead dominates at n = 2..3).
        n = self.n
        q0 = self._q0
        signals = self.signals
        q = [0.0] * n
        qd = [0.0] * n
        qdd = [0.0] * n
        k = self.on_index
        for i in range(n):
            if i == k:
                # Newton's start: the previous solution, moved along its own Taylor series
                # when the previous call was close in time (predictor; one Newton step then
                # usually suffices)
                dt = t - self._last_t
                if abs(dt) <= 0.1:
                    q[i] = self._last_on + dt * (self._last_rate + 0.5 * dt * self._last_acc)
                else:
                    q[i] = self._last_on
                continue
            v, r, a = signal_value(signals[i], t)
            d = v - q0[i]
            q[i] = q0[i] + s * d
            qd[i] = sd * d + s * r
            qdd[i] = sdd * d + 2.0 * sd * r + s * a
        J: list[float] | None = None
        if k >= 0:
            if self._fixed_angle is not None:
                q[k] = self._fixed_angle
            else:
                q, J = self.constraint.solve_for_jacobian_float(k, q)
                self._last_on = q[k]
                Jk = J[k]
                if abs(Jk) < 1e-9:
                    raise ValueError(f"singular constraint for {self.names[k]} at t = {t:g} s "
                                     f"(dPhi/dq = {Jk:.3g})")
                # implicit differentiation of Φ(q_d(t)) = 0 (qd[k] = qdd[k] = 0 so far)
                J_qd = 0.0
                J_qdd = 0.0
                for j in range(n):
                    J_qd += J[j] * qd[j]
                    J_qdd += J[j] * qdd[j]
                qd[k] = -J_qd / Jk
                curv = self.constraint.hessian_quadratic_float(q, qd)   # q̇ᵀ H q̇
                qdd[k] = -(J_qdd + curv) / Jk
                self._last_t = t
                self._last_rate = qd[k]
                self._last_acc = qdd[k]
        fv, fr, _ = signal_value(self.task.force, t)
        f_d = s * fv
        fdot_d = sd * fv + s * fr
        if J is None:
            J = self.constraint.jacobian_float(q) if self.constraint.active else [0.0] * n
        return ReferenceLists(t, q, qd, qdd, f_d, fdot_d, J)


class ModuleReference:
    """One module's view of :class:`TaskReference` (floats).

    Parameters
    ----------
    config : Config
    joint : str
        The module's name.
    """

    def __init__(self, config: Config, joint: str) -> None:
        self.task_reference = TaskReference(config)
        try:
            self.index = self.task_reference.names.index(joint)
        except ValueError:
            raise ConfigError(config.path, "", f"unknown joint {joint!r}; known: "
                                               f"{', '.join(self.task_reference.names)}") from None
        self.joint = joint

    def at(self, t: float) -> ModuleReferencePoint:
        """This module's q_d, q̇_d, q̈_d, f_d, ḟ_d, J_Φ,i and τ_d,i at time ``t`` (s)."""
        r = self.task_reference.at_lists(t)
        i = self.index
        J_i = r.J_phi[i]
        return ModuleReferencePoint(t=t, q_d=r.q_d[i], qdot_d=r.qdot_d[i],
                                    qddot_d=r.qddot_d[i], f_d=r.f_d, fdot_d=r.fdot_d,
                                    J_phi=J_i, tau_d=J_i * r.f_d)

"""Where each module's RBF networks put their centers: on the region their inputs visit.

A network whose ``centers`` are not given in the configuration (``controller.rbf.<net>.centers``
null, the default) is placed here, per module, from the task alone (the references every module
computes from the configuration, :class:`~hdforce.reference.TaskReference`) and the tracking
error bounds ``controller.rbf.error_bounds = [b_∫e, b_e, b_ė]`` (rad·s, rad, rad/s). With m =
``controller.rbf.neurons`` centers per network:

f̂_i(q_i, q̇_i)
    The task's steady cycle: after the smooth start T_s the references are periodic with
    P = 2π/ω_min (ω_min the slowest sinusoidal reference; every shipped task has one ω), so the
    module's inputs stay within the tracking error of the closed curve
    ``(q_d,i(t), q̇_d,i(t))``, t ∈ [T_s, T_s + P), and the point on that curve encodes the
    phase of the task, on which the coupling of the other modules depends. The centers are the
    curve at m equally spaced times, ``c_j = (q_d,i, q̇_d,i)(T_s + j P / m)``. Widths: in each
    dimension k the curve's half range plus the error bound, r_k = (max - min)/2 + b_k, scales
    the curve to about the unit circle; the width is the mean distance between neighbouring
    centers in these scaled coordinates, times r_k (so neighbours overlap at e^{-1/2}).
    A module whose curve is shorter than one unit there (a constant reference: config b's
    held joint) gets its centers evenly on the q_i axis over [q̄ - r_q, q̄ + r_q] instead (widths:
    the spacing in q, r_q̇ in q̇).
ĝ_i(q_i)
    Evenly on [min q_d,i - b_e, max q_d,i + b_e] over the cycle, width = half that range (at
    least the spacing): ĝ is a multiplier of g_0 = 1/M_i0 and the inertia a module drives
    varies slowly over its range. Measured on the realistic config a (chain, 20 s, window
    [5, 20] s, ``scripts/model_table.py``): width = the spacing gave a position error max of
    6.63 mrad (ĝ learning the noise locally), half the range 2.42 mrad, every rate 0 2.77 mrad.
ĥ_i(|x_ie|)
    Evenly on the diagonal of the error box, ``c_j = j/(m - 1) · (b_∫e, b_e, b_ė)``, width in
    each dimension = the spacing b_k/(m - 1).

The previous default (m points on the diagonal of [-2, 2]², which the operating region, e.g.
q ≈ 1 rad at q̇ ≈ 0, never visits: every basis function there was below 0.1) is
``docs/paper_mapping.md``'s "RBF centres" section.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from hdforce.config import Config, RbfNetParams, RbfParams
from hdforce.reference import TaskReference

FloatArray = NDArray[np.float64]

#: Samples of the task's cycle used for the ranges.
CYCLE_SAMPLES = 360


def task_cycle(config: Config, joint: str, samples: int = CYCLE_SAMPLES
               ) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """(t, q_d, q̇_d, P): module ``joint``'s reference over the task's steady cycle.

    ``samples`` times evenly over [T_s, T_s + P) (T_s the smooth start, P = 2π/ω_min of the
    slowest sinusoidal reference; P = 0, one sample, when no reference moves).
    """
    omegas = [s.omega for s in config.task.references.values()
              if s.type == "sinusoid" and s.omega > 0.0 and (s.cos or s.sin)]
    period = 2.0 * math.pi / min(omegas) if omegas else 0.0
    t0 = float(config.task.smooth_start)
    k = samples if period > 0.0 else 1
    t = t0 + period * np.arange(k) / k
    ref = TaskReference(config)
    for tj in np.linspace(0.0, t0, max(2, math.ceil(t0 / 0.01) + 1))[:-1]:
        ref.at_lists(float(tj))     # the on_constraint module follows its branch from q(0)
    i = config.nominal.index(joint)
    q = np.zeros(k)
    qd = np.zeros(k)
    for j, tj in enumerate(t):
        p = ref.at_lists(float(tj))
        q[j] = p.q_d[i]
        qd[j] = p.qdot_d[i]
    return t, q, qd, period


def _even(lo: float, hi: float, m: int) -> tuple[list[float], float]:
    """m points evenly on [lo, hi] and their spacing (the half width for m = 1)."""
    if m == 1:
        return [0.5 * (lo + hi)], 0.5 * (hi - lo)
    step = (hi - lo) / (m - 1)
    return [lo + j * step for j in range(m)], step


def f_centers(q: FloatArray, qd: FloatArray, m: int, b_e: float, b_v: float
              ) -> tuple[tuple[tuple[float, float], ...], tuple[float, float]]:
    """Centers (m, 2) and widths (2,) of f̂ from the cycle ``(q, qd)`` (see the module doc)."""
    r_q = 0.5 * float(np.ptp(q)) + b_e
    r_v = 0.5 * float(np.ptp(qd)) + b_v
    idx = (np.arange(m) * q.size) // m
    cq, cv = q[idx], qd[idx]
    if m > 1:
        dq = (np.roll(cq, -1) - cq) / r_q
        dv = (np.roll(cv, -1) - cv) / r_v
        spacing = float(np.mean(np.hypot(dq, dv)))
        # the curve's length in the scaled coordinates
        length = float(np.sum(np.hypot(np.diff(q, append=q[:1]) / r_q,
                                       np.diff(qd, append=qd[:1]) / r_v)))
    else:
        spacing, length = 1.0, 0.0
    if m == 1 or length < 1.0:
        mid = 0.5 * (float(np.max(q)) + float(np.min(q)))
        qs, step = _even(mid - r_q, mid + r_q, m)
        v = float(np.mean(qd))
        return tuple((x, v) for x in qs), (step, r_v)
    return (tuple((float(a), float(b)) for a, b in zip(cq, cv, strict=True)),
            (spacing * r_q, spacing * r_v))


def module_rbf_params(config: Config, joint: str) -> RbfParams:
    """``config.controller.rbf`` with every task-placed network (no ``centers`` given) placed
    for module ``joint`` (see the module docstring); explicit networks are kept as given."""
    rbf = config.controller.rbf
    if not (rbf.f.from_task or rbf.g.from_task or rbf.h.from_task):
        return rbf
    b_int, b_e, b_v = (float(v) for v in rbf.error_bounds)
    m = int(rbf.neurons)
    _, q, qd, _ = task_cycle(config, joint)
    f, g, h = rbf.f, rbf.g, rbf.h
    if f.from_task:
        centers, widths = f_centers(q, qd, m, b_e, b_v)
        f = RbfNetParams(centers=centers, width=widths, rate=f.rate)
    if g.from_task:
        lo, hi = float(np.min(q)) - b_e, float(np.max(q)) + b_e
        qs, step = _even(lo, hi, m)
        g = RbfNetParams(centers=tuple((x,) for x in qs), width=max(step, 0.5 * (hi - lo)),
                         rate=g.rate)
    if h.from_task:
        bounds = (b_int, b_e, b_v)
        hw: tuple[float, ...]
        if m == 1:
            hc: tuple[tuple[float, ...], ...] = ((0.0, 0.0, 0.0),)
            hw = bounds
        else:
            hc = tuple(tuple(j / (m - 1) * b for b in bounds) for j in range(m))
            hw = tuple(b / (m - 1) for b in bounds)
        h = RbfNetParams(centers=hc, width=hw, rate=h.rate)
    return replace(rbf, f=f, g=g, h=h)

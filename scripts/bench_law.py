"""Per-step cost of one joint module's law (``JointModuleLaw.update``) and of its main parts.

Prints, for config_a joint1, config_a joint2 and config_b joint1, the median and p99 (µs) of
``JointModuleLaw.update`` over ``--steps`` steps (after ``--warmup`` steps), with force control
on (a synthetic all-zero free-space baseline, so the constraint-torque path runs), followed by
the same statistics for the parts it is made of, each timed alone on the same inputs:

``reference``      ``TaskReference.at(t)`` (eqs. 75-80; Newton on the constraint for config a)
``estimator``      ``TorqueEstimator.estimate`` (eq. 14, the configured wave-generator mode)
``rbf``            ``RbfCompensator.outputs`` + ``adapt`` (eqs. 28-44)
``nominal``        ``LocalNominalModel.terms`` (the nominal model row, eqs. 20-21)
``J_phi``          ``Constraint.jacobian`` at the module's assumed configuration
                   (what ``update`` calls for τ_d)

and the float fast paths a per-step caller can use instead (same numbers to round-off):
``TaskReference.at_lists`` and ``Constraint.jacobian_float``.

The samples follow the reference (link angle q_d(t) plus a small deterministic wiggle, motor
angle N (q + 1.7 mrad)), one per millisecond from t = 0. Timing is wall clock per call
(``time.perf_counter_ns``): the box is shared, so the load average is printed too; compare
medians taken at similar loads.

Usage::

    python scripts/bench_law.py [--steps 5000] [--warmup 500]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hdforce.baseline import FreeSpaceBaseline
from hdforce.config import Config, load_config
from hdforce.control_law import JointModuleLaw, ModuleSample
from hdforce.controller_gains import gains_for
from hdforce.reference import TaskReference

ROOT = Path(__file__).resolve().parent.parent
CASES = (("config_a", "joint1"), ("config_a", "joint2"), ("config_b", "joint1"))
DT = 1e-3


def _stats(ns: list[int]) -> tuple[float, float]:
    """(median, p99) in µs of per-call times given in ns."""
    s = sorted(ns)
    p99 = s[min(len(s) - 1, math.ceil(0.99 * len(s)) - 1)]
    return statistics.median(s) / 1e3, p99 / 1e3


def _time_calls(fn: Callable[[int], object], warmup: int, steps: int) -> list[int]:
    """Per-call wall time (ns) of ``fn(k)`` for k = warmup .. warmup+steps-1."""
    clock = time.perf_counter_ns
    for k in range(warmup):
        fn(k)
    out = [0] * steps
    for j in range(steps):
        k = warmup + j
        t0 = clock()
        fn(k)
        out[j] = clock() - t0
    return out


def _samples(config: Config, joint: str, count: int) -> list[ModuleSample]:
    ref = TaskReference(config)
    i = config.nominal.index(joint)
    N = config.nominal.module(joint).gear_ratio
    out = []
    for k in range(count):
        t = k * DT
        r = ref.at(t)
        q = float(r.q_d[i]) + 1e-4 * math.sin(7.0 * t)
        qd = float(r.qdot_d[i]) + 7e-4 * math.cos(7.0 * t)
        out.append(ModuleSample(stamp=t, motor_angle=N * (q + 0.0017),
                                motor_velocity=N * qd + 0.1 * math.sin(3.0 * t),
                                link_angle=q, link_velocity=qd))
    return out


def _zero_baseline(config: Config, duration: float) -> FreeSpaceBaseline:
    times = np.arange(0.0, duration + DT, DT)
    return FreeSpaceBaseline.from_samples(times, np.zeros((times.size, len(config.nominal.names))),
                                          config.nominal.names, "bench")


def bench_case(name: str, joint: str, warmup: int, steps: int) -> list[tuple[str, float, float]]:
    config = load_config(ROOT / "config" / f"{name}.yaml")
    gains = gains_for(config)
    total = warmup + steps
    samples = _samples(config, joint, total)
    baseline = _zero_baseline(config, total * DT)
    rows: list[tuple[str, float, float]] = []

    law = JointModuleLaw(config, joint, gains, baseline)
    rows.append(("update", *_stats(_time_calls(lambda k: law.update(samples[k], DT),
                                               warmup, steps))))

    ref = TaskReference(config)
    rows.append(("reference", *_stats(_time_calls(lambda k: ref.at(samples[k].stamp),
                                                  warmup, steps))))

    est = JointModuleLaw(config, joint, gains, baseline).estimator
    rows.append(("estimator", *_stats(_time_calls(
        lambda k: est.estimate(samples[k].motor_angle, samples[k].link_angle, 0.1),
        warmup, steps))))

    part = JointModuleLaw(config, joint, gains, baseline)
    rbf = part.rbf
    x_abs = [1e-4, 2e-3, 1e-2]

    def rbf_step(k: int) -> None:
        s = samples[k]
        rbf.outputs(s.link_angle, s.link_velocity, x_abs)
        rbf.adapt(1e-3, s.link_angle, s.link_velocity, x_abs, 1.0, DT)

    rows.append(("rbf (outputs+adapt)", *_stats(_time_calls(rbf_step, warmup, steps))))

    refs = [ref.at(s.stamp) for s in samples]
    nominal = part.nominal
    rows.append(("nominal row", *_stats(_time_calls(
        lambda k: nominal.terms(samples[k].link_angle, samples[k].link_velocity, refs[k]),
        warmup, steps))))

    constraint = part.constraint
    i = part.index

    def jac(k: int) -> None:
        qv = np.array(refs[k].q_d, dtype=float)
        qv[i] = samples[k].link_angle
        constraint.jacobian(qv)

    rows.append(("J_phi (as update calls it)", *_stats(_time_calls(jac, warmup, steps))))

    # The float fast paths a per-step caller can use instead (same numbers to round-off).
    ref_lists = TaskReference(config)
    rows.append(("reference at_lists (fast)", *_stats(_time_calls(
        lambda k: ref_lists.at_lists(samples[k].stamp), warmup, steps))))

    def jac_float(k: int) -> None:
        qv = refs[k].q_d.tolist()
        qv[i] = samples[k].link_angle
        constraint.jacobian_float(qv)[i]

    rows.append(("J_phi float (fast)", *_stats(_time_calls(jac_float, warmup, steps))))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000, help="timed steps (>= 1)")
    ap.add_argument("--warmup", type=int, default=500, help="untimed steps first (>= 0)")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.warmup < 0:
        print("bench_law: --steps must be >= 1 and --warmup >= 0", file=sys.stderr)
        return 2
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} "
          f"({os.cpu_count()} cpus); {args.steps} steps after {args.warmup} warm-up; µs/call")
    for name, joint in CASES:
        print(f"\n{name} {joint}")
        print(f"  {'part':<28}{'median':>10}{'p99':>10}")
        for label, med, p99 in bench_case(name, joint, args.warmup, args.steps):
            print(f"  {label:<28}{med:>10.1f}{p99:>10.1f}")
    load = os.getloadavg()
    print(f"\nload average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

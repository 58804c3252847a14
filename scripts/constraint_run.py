#!/usr/bin/env python3
"""A lockstep run of one or more configurations without middleware; prints their errors.

For each configuration: a free-space run (the baseline τ_free of eq. 15, force control off),
then the constrained run with that baseline, both through :func:`hdforce.closed_loop.simulate`
(the bridge's and the joint modules' lockstep loop minus DDS: deterministic, no wall clock).
Prints one markdown row per configuration: force error rms / max (N), position error max per
joint (mrad) and torque-estimate error rms (N·m) over the evaluation window.

    python scripts/constraint_run.py [--duration 20] [--window 5 20] CONFIG [CONFIG ...]

e.g. the ellipse workpiece next to the wall of configuration a::

    python scripts/constraint_run.py config/ideal/config_a.yaml config/variants/ellipse_a.yaml
"""

from __future__ import annotations

import argparse
import time

from hdforce.closed_loop import simulate
from hdforce.config import load_config
from hdforce.controller_gains import gains_for
from hdforce.evaluation import compute_metrics
from hdforce.nodes.graph import baseline_from_record


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("configs", nargs="+")
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--window", type=float, nargs=2, default=None)
    args = p.parse_args()
    window = tuple(args.window) if args.window else (min(5.0, args.duration), args.duration)
    print(f"lockstep without middleware, {args.duration:g} s, window [{window[0]:g}, "
          f"{window[1]:g}] s\n")
    print("| configuration | constraint | force error rms (N) | force error max (N) "
          "| position error max (mrad) | torque estimate rms (N m) | wall (s) |")
    print("|---|---|---|---|---|---|---|")
    for path in args.configs:
        cfg = load_config(path)
        t0 = time.monotonic()
        gains = gains_for(cfg)
        free = simulate(cfg, args.duration, constrained=False, gains=gains)
        baseline = baseline_from_record(cfg, free, cfg.fingerprint())
        rec = simulate(cfg, args.duration, baseline=baseline, gains=gains)
        wall = time.monotonic() - t0
        m = compute_metrics(cfg, rec, window, {"mode": "lockstep", "processes": 1})
        pos = ", ".join(f"{1e3 * s['max']:.3g}" for s in m["position_error_rad"].values())
        tau = ", ".join(f"{s['rms']:.3g}" for s in m["torque_estimate_error_nm"].values())
        f = m["force_error_n"]
        print(f"| {cfg.name} | {cfg.constraint.type} | {f['rms']:.3g} | {f['max']:.3g} "
              f"| {pos} | {tau} | {wall:.0f} |", flush=True)


if __name__ == "__main__":
    main()

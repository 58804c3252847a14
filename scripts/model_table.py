#!/usr/bin/env python3
"""Force and position errors of configurations under ``controller.model: chain`` and ``local``.

For each configuration and model: a free-space run with that model (the baseline τ_free of
eq. 15, force control off), then the constrained run with that baseline, both through
:func:`hdforce.closed_loop.simulate` (the lockstep loop without middleware). Prints one markdown
row per (configuration, model): force error rms / max (N) and position error max per joint
(mrad) over the window, and the ratio of the local model's force rms to the chain model's.
Further overrides of every run (JSON, deep-merged with ``Config.with_overrides``) with ``--set``::

    python scripts/model_table.py --duration 10 --window 5 10 \\
        config/ideal/config_a.yaml config/config_a.yaml \\
        --set '{"controller": {"rbf": {"h": {"rate": 0.0}}}}'
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from hdforce.closed_loop import simulate
from hdforce.config import Config, load_config
from hdforce.controller_gains import gains_for
from hdforce.evaluation import compute_metrics
from hdforce.nodes.graph import baseline_from_record


def run(cfg: Config, duration: float, window: tuple[float, float]) -> dict[str, Any]:
    """compute_metrics of the constrained run of ``cfg`` with its own free-space baseline."""
    gains = gains_for(cfg)
    free = simulate(cfg, duration, constrained=False, gains=gains)
    baseline = baseline_from_record(cfg, free, cfg.fingerprint())
    rec = simulate(cfg, duration, baseline=baseline, gains=gains)
    return compute_metrics(cfg, rec, window, {"mode": "lockstep", "processes": 1})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("configs", nargs="+")
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--window", type=float, nargs=2, default=None)
    p.add_argument("--models", nargs="+", default=["chain", "local"])
    p.add_argument("--set", default="{}", help="JSON overrides applied to every run")
    args = p.parse_args()
    extra = json.loads(args.set)
    window = tuple(args.window) if args.window else (min(5.0, args.duration), args.duration)
    print(f"lockstep without middleware, {args.duration:g} s, window [{window[0]:g}, "
          f"{window[1]:g}] s, overrides {json.dumps(extra)}\n")
    print("| configuration | model | force error rms (N) | force error max (N) "
          "| position error max (mrad) | rms / chain | wall (s) |")
    print("|---|---|---|---|---|---|---|")
    for path in args.configs:
        base = load_config(path).with_overrides(extra)
        chain_rms = float("nan")
        for model in args.models:
            cfg = base.with_overrides({"controller": {"model": model}})
            t0 = time.monotonic()
            try:
                m = run(cfg, args.duration, window)
            except FloatingPointError as exc:
                print(f"| {cfg.name} | {model} | diverged: {exc} | | | | |", flush=True)
                continue
            f = m["force_error_n"]
            if model == "chain":
                chain_rms = f["rms"]
            pos = ", ".join(f"{1e3 * s['max']:.3g}" for s in m["position_error_rad"].values())
            print(f"| {cfg.name} | {model} | {f['rms']:.3g} | {f['max']:.3g} | {pos} "
                  f"| {f['rms'] / chain_rms:.2f} | {time.monotonic() - t0:.0f} |", flush=True)


if __name__ == "__main__":
    main()

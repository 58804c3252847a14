#!/usr/bin/env python3
"""The ablation table of issue 10: which parts of the controller earn their keep.

Rows: the nominal model a module is told (``controller.model``: ``chain``, its row of the whole
arm's nominal model, or ``local``, its own module and link only) × the RBF networks (``on``:
the configured adaptation rates; ``off``: every rate 0, so f̂ = 0, ĝ = its nominal value, ĥ = 0
and ω̂ = 0 for the whole run) × the wave-generator torque in eq. 14 (``consistent``: solved with
the drive; ``command``: the last motor command), plus the paper's literal eq. 45 (``law:
paper_literal``, chain model, RBF on). Columns: configurations a, b and c (when it exists), on
the realistic plant (``config/config_X.yaml``) and on the paper's idealized one
(``config/ideal/config_X.yaml``).

Every run is the middleware-free closed loop (:func:`hdforce.closed_loop.simulate`, bit for bit
what a lockstep graph run gives), with its own free-space baseline (eq. 15) recorded by the
same controller in free space. Figures over the window [``--t0``, ``--duration``] s: force error
rms and max (N), the largest position error of any joint (mrad), and the largest torque-estimate
error of any joint (rms, % of the peak true torque).

    python scripts/ablation.py [--duration 15] [--t0 5] [--configs a b c]
                               [--out docs/ablation.md] [--json results.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Variant:
    """One row of the table: a label and the controller overrides that make it."""

    model: str
    rbf: str
    wave_generator_torque: str
    law: str = "project"

    @property
    def label(self) -> str:
        if self.law == "paper_literal":
            return "paper's literal eq. 45 (chain, RBF on, consistent)"
        return f"{self.model}, RBF {self.rbf}, τ_g {self.wave_generator_torque}"

    def overrides(self, rbf_rates_off: dict[str, Any]) -> dict[str, Any]:
        ctrl: dict[str, Any] = {"model": self.model, "law": self.law,
                                "estimator": {"wave_generator_torque":
                                              self.wave_generator_torque}}
        if self.rbf == "off":
            ctrl["rbf"] = rbf_rates_off
        return {"controller": ctrl}


VARIANTS = [Variant(m, r, w) for m in ("chain", "local") for r in ("on", "off")
            for w in ("consistent", "command")] + \
    [Variant("chain", "on", "consistent", law="paper_literal")]

RBF_OFF = {"f": {"rate": 0.0}, "g": {"rate": 0.0}, "h": {"rate": 0.0}, "omega_rate": 0.0}


def run_one(config_path: Path, variant: Variant, duration: float, t0: float
            ) -> dict[str, Any]:
    """Free-space baseline + constrained run of one cell; its figures (NaN when it failed)."""
    from hdforce.closed_loop import simulate
    from hdforce.config import load_config
    from hdforce.controller_gains import gains_for
    from hdforce.errors import HdforceError
    from hdforce.evaluation import compute_metrics
    from hdforce.nodes.graph import baseline_from_record, baseline_key

    cfg = load_config(config_path).with_overrides(variant.overrides(RBF_OFF))
    out: dict[str, Any] = {"config": str(config_path.relative_to(ROOT)),
                           "variant": variant.label}
    try:
        gains = gains_for(cfg)
        free = simulate(cfg, duration, constrained=False, gains=gains)
        base = baseline_from_record(cfg, free, baseline_key(cfg, duration))
        rec = simulate(cfg, duration, baseline=base, gains=gains)
    except (FloatingPointError, ArithmeticError, ValueError, HdforceError) as exc:
        out["failed"] = f"{type(exc).__name__}: {exc}"
        return out
    m = compute_metrics(cfg, rec, (t0, duration), {})
    out["force_rms_n"] = m["force_error_n"]["rms"]
    out["force_max_n"] = m["force_error_n"]["max"]
    out["position_max_mrad"] = 1e3 * max(v["max"] for v in m["position_error_rad"].values())
    out["torque_estimate_rms_percent"] = max(
        v["rms_percent_of_peak"] for v in m["torque_estimate_error_nm"].values())
    return out


def fmt(cell: dict[str, Any]) -> str:
    if "failed" in cell:
        return "failed"
    return (f"{cell['force_rms_n']:.3g} / {cell['force_max_n']:.3g} · "
            f"{cell['position_max_mrad']:.3g} · {cell['torque_estimate_rms_percent']:.2g} %")


def table(results: list[dict[str, Any]], plant: str, configs: list[str]) -> list[str]:
    cols = [c for c in configs]
    lines = [f"| {plant} plant | " + " | ".join(f"config {c}" for c in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for v in VARIANTS:
        cells = []
        for c in cols:
            path = f"config/ideal/config_{c}.yaml" if plant == "ideal" else \
                f"config/config_{c}.yaml"
            hit = [r for r in results if r["config"] == path and r["variant"] == v.label]
            cells.append(fmt(hit[0]) if hit else "–")
        lines.append(f"| {v.label} | " + " | ".join(cells) + " |")
    return lines


BEGIN, END = "<!-- ablation table: begin (scripts/ablation.py) -->", "<!-- ablation table: end -->"


def write_between_markers(path: Path, text: str) -> None:
    """Put ``text`` between the markers of ``path`` (the prose around them is kept)."""
    block = f"{BEGIN}\n{text}\n{END}"
    old = path.read_text() if path.exists() else ""
    if BEGIN in old and END in old:
        head, rest = old.split(BEGIN, 1)
        new = head + block + rest.split(END, 1)[1]
    else:
        new = (old + "\n" if old else "") + block + "\n"
    path.write_text(new)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=15.0, help="simulated seconds per run")
    p.add_argument("--t0", type=float, default=5.0, help="start of the evaluation window (s)")
    p.add_argument("--configs", nargs="+", default=["a", "b", "c"])
    p.add_argument("--out", type=Path, default=None,
                   help="markdown file whose table block is replaced (docs/ablation.md)")
    p.add_argument("--json", type=Path, default=None, help="write every cell's figures")
    p.add_argument("--from-json", type=Path, nargs="+", default=None, metavar="JSON",
                   help="no runs: build the tables from earlier --json outputs (runs split "
                        "over processes, e.g. one per configuration)")
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT / "src"))
    sys.path.insert(0, str(ROOT / "sim_bridge"))
    configs = [c for c in args.configs if (ROOT / "config" / f"config_{c}.yaml").exists()]
    for c in set(args.configs) - set(configs):
        print(f"config {c}: config/config_{c}.yaml does not exist: skipped", file=sys.stderr)
    results: list[dict[str, Any]] = []
    wall0 = time.monotonic()
    if args.from_json:
        for path in args.from_json:
            results += json.loads(path.read_text())
        configs = [c for c in configs
                   if any(r["config"].endswith(f"config_{c}.yaml") for r in results)]
    for c in configs if not args.from_json else []:
        for plant in ("realistic", "ideal"):
            path = ROOT / "config" / ("ideal" if plant == "ideal" else "") / f"config_{c}.yaml"
            for v in VARIANTS:
                t = time.monotonic()
                cell = run_one(path, v, args.duration, args.t0)
                results.append(cell)
                print(f"{cell['config']:<28} {v.label:<52} {fmt(cell)}  "
                      f"({time.monotonic() - t:.0f} s)", flush=True)
    lines = ["Each cell: force error rms / max (N) · largest position error (mrad) · largest "
             "torque-estimate error (rms, % of peak); window "
             f"[{args.t0:g}, {args.duration:g}] s of a {args.duration:g} s run.", ""]
    for plant in ("realistic", "ideal"):
        lines += [*table(results, plant, configs), ""]
    text = "\n".join(lines)
    print()
    print(text)
    if args.from_json:
        print(f"{len(results)} cells read from {len(args.from_json)} file(s)")
    else:
        print(f"{len(results)} runs in {time.monotonic() - wall0:.0f} s")
    if args.out is not None:
        write_between_markers(args.out, text)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2, default=str) + "\n")
    return 0 if all(math.isfinite(r.get("force_rms_n", math.nan)) or "failed" in r
                    for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python3
"""The README's table: configurations a and b, one set of controller parameters, several cases.

For each configuration it runs ``hdforce run`` (20 s, evaluation window [5, 20] s, one process
per node, lockstep unless noted) for:

``realistic``            config/config_<c>.yaml: the default plant, whose drives (kinematic
                         error, hysteresis, damping, internal friction, a flexspline 10 % softer
                         than its data sheet), arm and 17/20-bit angle-only encoders the
                         controllers are not told (docs/plant.md)
``realistic, realtime``  the same, the bridge stepping on the wall clock
``ideal``                config/ideal/config_<c>.yaml: the paper's idealized world (the drive is
                         the law the controllers are told, exact encoders with velocities)
``ideal, paper_literal`` eq. 45 as printed (with the project's gains), ideal world

and prints one markdown table of the measured figures. Each run's metrics.json, figures and bag
are under OUT/<config>/<case>/.

    python scripts/experiments.py [--out runs/experiments] [--duration 20] [--configs a b]
                                  [--cases realistic ideal ...]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

CASES = ("realistic", "realistic, realtime", "ideal", "ideal, paper_literal")
SLUG = {"realistic": "realistic", "realistic, realtime": "realistic_realtime",
        "ideal": "ideal", "ideal, paper_literal": "ideal_paper_literal"}


def case_config(letter: str, case: str, out: Path) -> tuple[Any, str]:
    """(saved Config, mode) of one case of configuration ``letter``."""
    from hdforce.config import load_config

    ideal = case.startswith("ideal")
    path = ROOT / "config" / ("ideal" if ideal else "") / f"config_{letter}.yaml"
    cfg = load_config(path)
    mode = "realtime" if case.endswith("realtime") else "lockstep"
    if case.endswith("paper_literal"):
        cfg = cfg.with_overrides({"controller": {"law": "paper_literal"}})
    out.mkdir(parents=True, exist_ok=True)
    return cfg.save(out / f"{cfg.name}.yaml"), mode


def _f(x: float, scale: float = 1.0, digits: int = 3) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x * scale:.{digits}g}"


def row(config: str, case: str, m: dict[str, Any] | None, error: str = "") -> str:
    if m is None:
        return f"| {config} | {case} | failed: {error} | | | | | | |"
    pos = max(s["max"] for s in m["position_error_rad"].values())
    tau = max(s["rms_percent_of_peak"] for s in m["torque_estimate_error_nm"].values())
    vel = max((s["rms"] for s in m.get("velocity_estimate_error_rad_s", {}).values()),
              default=math.nan)
    lp = m["loop"]
    return (f"| {config} | {case} | {_f(m['force_error_n']['rms'])} | "
            f"{_f(m['force_error_n']['max'])} | {_f(pos, 1e3)} | {_f(tau)} | {_f(vel)} | "
            f"{_f(lp['real_time_factor'])} | {lp['missed_commands']} |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "runs" / "experiments"))
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--configs", nargs="+", default=["a", "b"], choices=["a", "b"])
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    args = p.parse_args(argv)
    if not os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"):
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    from hdforce.errors import HdforceError
    from hdforce.run_cmd import execute_run

    rows = []
    out = Path(args.out)
    for c in args.configs:
        for case in args.cases:
            case_out = out / f"config_{c}" / SLUG[case]
            t0 = time.monotonic()
            try:
                cfg, mode = case_config(c, case, case_out)
                m = execute_run(cfg, args.duration, case_out, mode=mode, progress=False,
                                log=lambda s: None)
                rows.append(row(f"config {c}", case, m))
            except (HdforceError, RuntimeError) as exc:
                rows.append(row(f"config {c}", case, None, str(exc).splitlines()[0]))
            print(f"{rows[-1]}   ({time.monotonic() - t0:.0f} s)", flush=True)
    header = ("| configuration | case | force error rms (N) | force error max (N) | "
              "position error max (mrad) | torque estimate rms (% of peak) | velocity estimate "
              "rms (rad/s) | real-time factor | missed commands |\n"
              "|---|---|---|---|---|---|---|---|---|")
    table = header + "\n" + "\n".join(rows)
    print(f"\nwindow [5, {args.duration:g}] s, {args.duration:g} s runs, one process per node\n")
    print(table)
    (out / "table.md").write_text(table + "\n")
    (out / "table.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

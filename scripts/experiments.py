#!/usr/bin/env python3
"""The README's table: configurations a and b, one set of controller parameters, several cases.

For each configuration it runs ``hdforce run`` (20 s, evaluation window [5, 20] s, one process
per node) for:

``nominal``         lockstep, ideal encoders, controllers told the true parameters
``quantized``       encoders quantized: 20-bit link side, 17-bit motor side
``params +20 %``    controllers told every nominal parameter 20 % high (link masses and
                    inertias, rotor inertias, harmonic-drive stiffnesses K_fo and K_go,
                    friction)
``dynamics +20 %``  the same without the harmonic drive (its compliance model exact): what
                    the control law itself tolerates, apart from the torque estimator
``realtime``        the bridge steps on the wall clock and applies the latest command held
``paper_literal``   eq. 45 as printed (with the project's gains)

and prints one markdown table of the measured figures. Each run's metrics.json, figures and bag
are under OUT/<config>/<case>/.

    python scripts/experiments.py [--out runs/experiments] [--duration 20] [--configs a b]
                                  [--cases nominal quantized ...]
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

CASES = ("nominal", "quantized", "params +20 %", "dynamics +20 %", "realtime",
         "paper_literal")
SLUG = {"nominal": "nominal", "quantized": "quantized", "params +20 %": "params_plus20",
        "dynamics +20 %": "dynamics_plus20", "realtime": "realtime",
        "paper_literal": "paper_literal"}


def _scaled_nominal(raw: dict[str, Any], factor: float, drive: bool = True
                    ) -> dict[str, Any]:
    over: dict[str, Any] = {}
    for m in raw["plant"]["modules"]:
        link = m["link"]
        hd = m["harmonic_drive"]
        fr = m.get("friction", {})
        over[m["name"]] = {
            "link": {"mass": link["mass"] * factor, "inertia": link["inertia"] * factor},
            "rotor_inertia": m["rotor_inertia"] * factor,
            "friction": {k: v * factor for k, v in fr.items()
                         if k != "coulomb_velocity_scale"},
        }
        if drive:
            over[m["name"]]["harmonic_drive"] = {"K_fo": hd["K_fo"] * factor,
                                                 "K_go": hd["K_go"] * factor}
    return over


def case_config(path: Path, case: str, out: Path) -> tuple[Any, str]:
    """(saved Config, mode) of one case."""
    from hdforce.config import load_config

    cfg = load_config(path)
    mode = "lockstep"
    if case == "quantized":
        cfg = cfg.with_overrides({"plant": {"modules": [
            {**m, "encoders": {"motor_bits": 17, "link_bits": 20}}
            for m in cfg.raw["plant"]["modules"]]}})
    elif case == "params +20 %":
        cfg = cfg.with_overrides({"nominal": _scaled_nominal(cfg.raw, 1.2)})
    elif case == "dynamics +20 %":
        cfg = cfg.with_overrides({"nominal": _scaled_nominal(cfg.raw, 1.2, drive=False)})
    elif case == "realtime":
        mode = "realtime"
    elif case == "paper_literal":
        cfg = cfg.with_overrides({"controller": {"law": "paper_literal"}})
    out.mkdir(parents=True, exist_ok=True)
    return cfg.save(out / f"{cfg.name}.yaml"), mode


def _f(x: float, scale: float = 1.0, digits: int = 3) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x * scale:.{digits}g}"


def row(config: str, case: str, m: dict[str, Any] | None, error: str = "") -> str:
    if m is None:
        return f"| {config} | {case} | failed: {error} | | | | | |"
    pos = max(s["max"] for s in m["position_error_rad"].values())
    tau = max(s["rms_percent_of_peak"] for s in m["torque_estimate_error_nm"].values())
    lp = m["loop"]
    return (f"| {config} | {case} | {_f(m['force_error_n']['rms'])} | "
            f"{_f(m['force_error_n']['max'])} | {_f(pos, 1e3)} | {_f(tau)} | "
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
        path = ROOT / "config" / f"config_{c}.yaml"
        for case in args.cases:
            case_out = out / f"config_{c}" / SLUG[case]
            t0 = time.monotonic()
            try:
                cfg, mode = case_config(path, case, case_out)
                m = execute_run(cfg, args.duration, case_out, mode=mode, progress=False,
                                log=lambda s: None)
                rows.append(row(f"config {c}", case, m))
            except (HdforceError, RuntimeError) as exc:
                rows.append(row(f"config {c}", case, None, str(exc).splitlines()[0]))
            print(f"{rows[-1]}   ({time.monotonic() - t0:.0f} s)", flush=True)
    header = ("| configuration | case | force error rms (N) | force error max (N) | "
              "position error max (mrad) | torque estimate rms (% of peak) | real-time factor "
              "| missed commands |\n|---|---|---|---|---|---|---|---|")
    table = header + "\n" + "\n".join(rows)
    print(f"\nwindow [5, {args.duration:g}] s, {args.duration:g} s runs, one process per node\n")
    print(table)
    (out / "table.md").write_text(table + "\n")
    (out / "table.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

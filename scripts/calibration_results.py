"""Self-calibration results: identify each configuration's drives, then run with and without.

    python scripts/calibration_results.py [--configs a b] [--duration 20] [--identify 20]
                                          [--out DIR]

For each configuration: ``hdforce identify`` (the excitation run in the graph, lockstep, one
process per node, then the fit), and ``hdforce run`` lockstep across processes without and
with ``--calibration``. Prints the identified parameters against the plant's (the plant is read
here for the comparison only; nothing under identify sees it) and one table: force error,
position error and torque-estimate error (with the dominant causes), window [5, duration] s.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--configs", nargs="+", default=["a", "b"])
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--identify", type=float, default=None,
                   help="excitation seconds (default: hdforce identify's)")
    p.add_argument("--out", default="runs/calibration")
    args = p.parse_args()

    from hdforce.config import load_config
    from hdforce.errors import HdforceError
    from hdforce.identify_cmd import EXCITATION_DURATION, check_excitation_duration, identify
    from hdforce.run_cmd import execute_run

    try:
        excitation = check_excitation_duration(
            EXCITATION_DURATION if args.identify is None else args.identify, "--identify")
    except HdforceError as exc:
        p.error(str(exc))
    out = Path(args.out)
    rows: list[str] = []
    for c in args.configs:
        cfg = load_config(f"config/config_{c}.yaml")
        cal = out / c / "calibration.yaml"
        t0 = time.monotonic()
        doc = identify(cfg, cal, duration=excitation, progress=False, log=lambda s: None)
        wall = time.monotonic() - t0
        print(f"config_{c}: identify {wall:.0f} s wall (fit {doc['identify_seconds']:.1f} s)")
        for i, j in enumerate(cfg.joint_names):
            plant = cfg.plant.modules[i]
            hd = doc["nominal"][j]["harmonic_drive"]
            k = plant.harmonic_drive.K_fo
            print(f"  {j}: K_fo {hd['K_fo']:.1f} (plant {k:g}, {100 * (hd['K_fo'] / k - 1):+.2f} "
                  f"%), told before {cfg.nominal.module(j).harmonic_drive.K_fo:g}")
            got = {h["order"]: h["amplitude"] for h in hd.get("kinematic_error", [])}
            for h in plant.transmission.kinematic_error:
                a = got.get(h.order, math.nan)
                print(f"  {j}: kinematic error {h.order}x {a * 1e6:.1f} µrad (plant "
                      f"{h.amplitude * 1e6:.1f}, {100 * (a / h.amplitude - 1):+.1f} %)")
        for label, calibration in (("data sheet", None), ("calibrated", cal)):
            m = execute_run(cfg, args.duration, out / c / label.replace(" ", "_"),
                            progress=False, log=lambda s: None, calibration=calibration)
            rows.append(_row(f"config_{c}", label, m))
    print()
    print("| config | told | force error rms / max (N) | position error max (mrad) | "
          "torque estimate rms (% of peak) | largest causes (% of peak) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(r)
    return 0


def _row(config: str, label: str, m: dict[str, Any]) -> str:
    f = m["force_error_n"]
    pos = max(v["max"] for v in m["position_error_rad"].values())
    te = " / ".join(f"{v['rms_percent_of_peak']:.2f}"
                    for v in m["torque_estimate_error_nm"].values())
    causes = []
    for j, parts in m.get("torque_estimate_causes", {}).items():
        top = sorted(parts.items(), key=lambda kv: -kv[1]["rms_percent_of_peak"])[:2]
        causes.append(f"{j}: " + ", ".join(f"{k} {v['rms_percent_of_peak']:.2f}"
                                           for k, v in top))
    return (f"| {config} | {label} | {f['rms']:.4g} / {f['max']:.4g} | {1e3 * pos:.3g} | "
            f"{te} | {'; '.join(causes)} |")


if __name__ == "__main__":
    raise SystemExit(main())

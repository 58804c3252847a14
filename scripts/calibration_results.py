"""Self-calibration results: identify each configuration's drives, then run with and without.

    python scripts/calibration_results.py [--configs a b] [--duration 20] [--identify 20]
                                          [--out DIR]

For each configuration: ``hdforce identify`` (the excitation run in the graph, lockstep, one
process per node, then the fit), and ``hdforce run`` lockstep across processes without and
with ``--calibration``. Prints the identified parameters against the plant's (the plant is read
here for the comparison only; nothing under identify sees it) and one table: force error,
position error and torque-estimate error (with the dominant causes), window [5, duration] s.
Last, each calibrated configuration against the calibration issue's criteria, met or missed.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

#: The calibration issue's criteria: force error rms and max (N), torque-estimate error rms
#: (% of each joint's peak), identification wall time (s), identified K_fo and
#: kinematic-error amplitudes against the plant's (relative).
FORCE_RMS_N = 0.020
FORCE_MAX_N = 0.100
TORQUE_PERCENT = 1.0
IDENTIFY_S = 120.0
K_FO_RELATIVE = 0.03
KINEMATIC_ERROR_RELATIVE = 0.10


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
    verdicts: list[str] = []
    for c in args.configs:
        cfg = load_config(f"config/config_{c}.yaml")
        cal = out / c / "calibration.yaml"
        t0 = time.monotonic()
        doc = identify(cfg, cal, duration=excitation, progress=False, log=lambda s: None)
        wall = time.monotonic() - t0
        print(f"config_{c}: identify {wall:.0f} s wall (fit {doc['identify_seconds']:.1f} s)")
        k_fo_off = ke_off = 0.0
        for i, j in enumerate(cfg.joint_names):
            plant = cfg.plant.modules[i]
            hd = doc["nominal"][j]["harmonic_drive"]
            k = plant.harmonic_drive.K_fo
            rel = hd["K_fo"] / k - 1
            print(f"  {j}: K_fo {hd['K_fo']:.1f} (plant {k:g}, {100 * rel:+.2f} "
                  f"%), told before {cfg.nominal.module(j).harmonic_drive.K_fo:g}")
            k_fo_off = max(k_fo_off, abs(rel))
            got = {h["order"]: h["amplitude"] for h in hd.get("kinematic_error", [])}
            for h in plant.transmission.kinematic_error:
                a = got.get(h.order, math.nan)
                rel = a / h.amplitude - 1
                print(f"  {j}: kinematic error {h.order}x {a * 1e6:.1f} µrad (plant "
                      f"{h.amplitude * 1e6:.1f}, {100 * rel:+.1f} %)")
                # a harmonic not identified (NaN) counts as missed
                ke_off = max(ke_off, abs(rel) if math.isfinite(rel) else math.inf)
        for label, calibration in (("data sheet", None), ("calibrated", cal)):
            m = execute_run(cfg, args.duration, out / c / label.replace(" ", "_"),
                            progress=False, log=lambda s: None, calibration=calibration)
            rows.append(_row(f"config_{c}", label, m))
            if calibration is not None:
                verdicts += _verdicts(f"config_{c}", m, wall, k_fo_off, ke_off)
    print()
    print("| config | told | force error rms / max (N) | position error max (mrad) | "
          "torque estimate rms (% of peak) | largest causes (% of peak) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(r)
    print()
    print("against the calibration issue's criteria (calibrated, window [5, duration] s):")
    for v in verdicts:
        print(v)
    return 0


def _verdicts(config: str, m: dict[str, Any], identify_s: float, k_fo_off: float,
              ke_off: float) -> list[str]:
    """One line per criterion of the calibration issue: met or missed, with the figure."""
    f = m["force_error_n"]
    worst = max(v["rms_percent_of_peak"] for v in m["torque_estimate_error_nm"].values())
    checks = [
        (f"torque estimate <= {TORQUE_PERCENT:g} % of peak (rms, worst joint)",
         worst <= TORQUE_PERCENT, f"{worst:.2f} %"),
        (f"force error <= {1e3 * FORCE_RMS_N:g} mN rms", f["rms"] <= FORCE_RMS_N,
         f"{1e3 * f['rms']:.0f} mN"),
        (f"force error <= {1e3 * FORCE_MAX_N:g} mN max", f["max"] <= FORCE_MAX_N,
         f"{1e3 * f['max']:.0f} mN"),
        (f"identification < {IDENTIFY_S:g} s", identify_s < IDENTIFY_S, f"{identify_s:.0f} s"),
        (f"identified K_fo within {100 * K_FO_RELATIVE:g} % of the plant's",
         k_fo_off <= K_FO_RELATIVE, f"{100 * k_fo_off:.2f} %"),
        (f"kinematic-error amplitudes within {100 * KINEMATIC_ERROR_RELATIVE:g} %",
         ke_off <= KINEMATIC_ERROR_RELATIVE, f"{100 * ke_off:.1f} %"),
    ]
    return [f"  {config}: {what}: {'met' if ok else 'MISSED'} ({figure})"
            for what, ok, figure in checks]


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

#!/usr/bin/env python3
"""The demo (`make demo`): configuration a of the paper on the realistic plant, across processes,
lockstep, 20 s.

Runs ``hdforce run --config config/config_a.yaml --duration 20 --out runs/demo_config_a``: the
free-space baseline of eq. 15 (cached after the first time), then the constrained run with the
bridge and one process per joint module, and prints where the metrics, figures and bag are.

    python scripts/demo.py [--config CONFIG] [--duration S] [--out DIR] [--in-process]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(ROOT / "config" / "config_a.yaml"))
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--out", default=str(ROOT / "runs" / "demo_config_a"))
    p.add_argument("--in-process", action="store_true")
    args = p.parse_args(argv)
    if not os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"):
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    from hdforce.cli import main as hdforce

    cmd = ["run", "--config", args.config, "--duration", repr(args.duration), "--out", args.out]
    if args.in_process:
        cmd.append("--in-process")
    print("hdforce " + " ".join(cmd), flush=True)
    code = hdforce(cmd)
    if code == 0:
        out = Path(args.out)
        print(f"\nDemo done. Metrics: {out / 'metrics.json'}; figures: {out}/*.png "
              f"(position_tracking, position_error, force_tracking, torque_estimate); "
              f"bag: {out / 'bag'}; node logs: {out / 'logs'}")
    return code


if __name__ == "__main__":
    sys.exit(main())

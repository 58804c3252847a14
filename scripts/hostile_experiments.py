"""Hostile traffic and fault experiments of issue 13; prints one table.

    python scripts/hostile_experiments.py [--duration S] [--rate MSG_PER_S] [--no-link-auth]

Lockstep runs of configuration a (one process per node, 0.5 s smooth start, command timeout
10 s): a clean run, then the same run with a foreign process (``python -m
hdforce.nodes.hostile``) flooding joint1's encoder topics, spoofing predictive encoder pairs,
and flooding its command topic; then a run in which joint2's process is SIGKILLed at half the
duration. ``--no-link-auth`` runs the nodes without the per-run link key (the queues stay
flood-proof) to show what the key is for. Figures: force error (N) and position error (mrad)
over [1, duration] s, the bridge's safe state, the module's rejection counters.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--rate", default="2000")
    p.add_argument("--no-link-auth", action="store_true")
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="hdforce-hostile-"))
    os.environ.setdefault("HDFORCE_CACHE_DIR", str(tmp / "cache"))
    from hdforce.config import load_config
    from hdforce.controller_gains import gains_for
    from hdforce.evaluation import compute_metrics
    from hdforce.gains import save_gains
    from hdforce.nodes.graph import RunOptions, ensure_baseline, run_graph

    cfg = load_config("config/config_a.yaml").with_overrides(
        {"task": {"smooth_start": 0.5}, "simulation": {"command_timeout": 10.0}})
    cfg = cfg.save(tmp / "config_a.yaml")
    gains = tmp / "gains.yaml"
    save_gains(gains_for(cfg), gains)
    baseline = ensure_baseline(cfg, args.duration, gains_file=gains, in_process=True,
                               progress=False, log=lambda s: None)
    cases: list[tuple[str, list[str] | None, dict[str, float]]] = [
        ("clean", None, {}),
        ("encoder flood", ["flood", "--rate", args.rate], {}),
        ("predictive spoofer", ["spoof"], {}),
        ("command flood", ["commands", "--rate", args.rate], {}),
        ("SIGKILL joint2", None, {"joint2": args.duration / 2}),
    ]
    rows = []
    for name, hostile, kill in cases:
        out = tmp / name.replace(" ", "_")
        proc = None
        if hostile is not None:
            proc = subprocess.Popen([sys.executable, "-m", "hdforce.nodes.hostile", *hostile,
                                     "--joint", "joint1"], stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT)
            time.sleep(1.0)
        wall = time.monotonic()
        try:
            r = run_graph(RunOptions(config=cfg, duration=args.duration, gains_file=gains,
                                     baseline_file=baseline, progress=False,
                                     log_dir=out / "logs", kill_at=kill,
                                     link_auth=not args.no_link_auth))
        finally:
            sent = "-"
            if proc is not None:
                proc.terminate()
                text = proc.communicate(timeout=30)[0].decode(errors="replace")
                found = re.search(r"published (\d+)", text)
                sent = found.group(1) if found else "?"
        wall = time.monotonic() - wall
        m: dict[str, Any] = compute_metrics(cfg, r.record, (1.0, args.duration), r.loop,
                                            r.faults)
        log = (out / "logs" / "joint1.log").read_text()
        summary = re.findall(r"answered .*", log)
        rows.append((name, sent, m["force_error_n"]["max"], m["force_error_n"]["rms"],
                     max(s["max"] for s in m["position_error_rad"].values()) * 1e3,
                     r.status.get("safe_state", "") or "none",
                     r.status.get("rejected_unauthenticated", "0"),
                     summary[-1] if summary else "?", wall, len(m["faults"])))
    print(f"config a, lockstep, {args.duration:g} s, link key "
          f"{'off' if args.no_link_auth else 'on'}, flood rate {args.rate} msg/s")
    print("| case | foreign msgs | force err max (N) | force err rms (N) | pos err max (mrad) "
          "| braked | bridge rejected unauth. | joint1 | wall (s) | faults |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row[0]} | {row[1]} | {row[2]:.6g} | {row[3]:.6g} | {row[4]:.6g} | {row[5]} "
              f"| {row[6]} | {row[7]} | {row[8]:.0f} | {row[9]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""scripts/bench_platform.py runs end to end and its figures add up (not a timing test: the
figures themselves are whatever this machine gives; only their consistency is asserted)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ros_env

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_platform.py"


@pytest.mark.e2e
def test_zero_work_graph_figures_are_consistent() -> None:
    out = subprocess.run([sys.executable, str(SCRIPT), "--rates", "200", "--cycles", "40",
                          "--spin", "0.2", "--json"], env=ros_env(), capture_output=True,
                         text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    (timer,) = result["timer_wakeup"]
    assert timer["rate_hz"] == 200.0 and timer["cycles"] == 40
    assert 0 <= timer["late_by_more_than_a_period"] <= 40
    assert timer["overshoot_us"]["p50"] <= timer["overshoot_us"]["max"]
    assert result["spinning"]["gaps_over_1ms"] <= result["spinning"]["gaps_over_100us"]
    (graph,) = result["zero_work_graph"]
    # two modules answer every sample but the last: every command is on time, late or missing
    assert graph["commands"] == 2 * (40 - 1)
    assert 0 <= graph["late"] + graph["missing"] <= graph["commands"]
    assert graph["missing"] < graph["commands"], "no module answered at all"
    assert graph["late_or_missing_fraction"] == pytest.approx(
        (graph["late"] + graph["missing"]) / graph["commands"])
    lat = graph["latency_us"]
    assert 0.0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert set(graph["cpu_us_per_cycle"]) == {"bridge", "joint1", "joint2"}


def test_bad_rates_are_one_line_and_exit_two() -> None:
    out = subprocess.run([sys.executable, str(SCRIPT), "--rates", "fast"], env=ros_env(),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "--rates 'fast'" in out.stderr.strip().splitlines()[-1]

"""scripts/calibration_results.py's criteria lines: each of the calibration issue's criteria is
called met or MISSED from the figures, at its boundary, and an unidentified harmonic is missed
(tier 1: the verdict alone; the script's runs are the pipeline's, tested elsewhere)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from types import ModuleType
from typing import Any

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "calibration_results.py"


def _script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("calibration_results", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _metrics(rms: float, peak: float, worst_percent: float) -> dict[str, Any]:
    return {"force_error_n": {"rms": rms, "max": peak},
            "torque_estimate_error_nm": {"joint1": {"rms_percent_of_peak": 0.1},
                                         "joint2": {"rms_percent_of_peak": worst_percent}}}


def _verdicts(lines: list[str]) -> list[str]:
    return [line.split(": ")[2].split(" ")[0] for line in lines]


def test_each_criterion_is_met_at_its_bound_and_missed_past_it() -> None:
    cr = _script()
    assert (cr.FORCE_RMS_N, cr.FORCE_MAX_N, cr.TORQUE_PERCENT, cr.IDENTIFY_S, cr.K_FO_RELATIVE,
            cr.KINEMATIC_ERROR_RELATIVE) == (0.020, 0.100, 1.0, 120.0, 0.03, 0.10)
    met = cr._verdicts("config_a", _metrics(0.020, 0.100, 1.0), 119.0, 0.03, 0.10)
    assert len(met) == 6 and _verdicts(met) == ["met"] * 6
    missed = cr._verdicts("config_a", _metrics(0.0201, 0.1001, 1.01), 120.0, 0.0301, 0.1001)
    assert _verdicts(missed) == ["MISSED"] * 6
    # the worst joint decides the torque estimate; the figure is printed with each verdict
    line = cr._verdicts("config_b", _metrics(0.113, 0.350, 0.96), 38.0, 0.0016, 0.016)
    assert _verdicts(line) == ["met", "MISSED", "MISSED", "met", "met", "met"]
    assert line[0] == "  config_b: torque estimate <= 1 % of peak (rms, worst joint): met (0.96 %)"
    assert line[1].endswith("MISSED (113 mN)") and line[3].endswith("met (38 s)")


def test_a_harmonic_not_identified_is_missed() -> None:
    cr = _script()
    lines = cr._verdicts("config_a", _metrics(0.01, 0.05, 0.5), 30.0, 0.001, math.inf)
    assert _verdicts(lines)[-1] == "MISSED"

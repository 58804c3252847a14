"""Tier 3: a fault is an event, not the end of the run.

A joint module's process is SIGKILLed in the middle of a lockstep run of configuration a (one
process per node): the run goes on to its end, the bridge brakes the dead module, the other
module keeps answering every sample, and the run's faults list names the death and the brake.
``stop_on_fault`` keeps the old behaviour (the run ends with a one-line RunError).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hdforce.config import Config, load_config

DURATION = 2.0
KILL_AT = 1.0


@pytest.fixture(scope="module")
def _module_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(autouse=True)
def _private_cache(_module_cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # one cache for the module: the free-space baseline is computed once
    monkeypatch.setenv("HDFORCE_CACHE_DIR", str(_module_cache))


def short_config(tmp_path: Path, command_timeout: float = 3.0) -> Config:
    """The ideal config a (the fault handling, not the plant, is under test) with a 0.5 s smooth
    start and a command timeout of a few wall seconds."""
    cfg = load_config("config/ideal/config_a.yaml").with_overrides(
        {"task": {"smooth_start": 0.5}, "simulation": {"command_timeout": command_timeout}})
    return cfg.save(tmp_path / "config_a.yaml")


def prepare(cfg: Config, tmp_path: Path) -> tuple[Path, Path]:
    from conftest import offline_baseline

    from hdforce.controller_gains import gains_for
    from hdforce.gains import save_gains

    gains = tmp_path / "gains.yaml"
    save_gains(gains_for(cfg), gains)
    baseline = offline_baseline(cfg, DURATION, gains)
    return gains, baseline


@pytest.mark.e2e
def test_sigkill_of_a_module_is_a_fault_and_the_run_goes_on(tmp_path: Path) -> None:
    from hdforce.evaluation import compute_metrics
    from hdforce.nodes.graph import RunOptions, run_graph

    cfg = short_config(tmp_path)
    gains, baseline = prepare(cfg, tmp_path)
    result = run_graph(RunOptions(config=cfg, duration=DURATION, gains_file=gains,
                                  baseline_file=baseline, progress=False,
                                  log_dir=tmp_path / "logs", kill_at={"joint2": KILL_AT},
                                  bag_path=tmp_path / "bag"))
    m = compute_metrics(cfg, result.record, (0.5, DURATION), result.loop, result.faults)
    # the run reached its end
    assert result.record.time[-1] == pytest.approx(DURATION, abs=1e-9)
    assert result.status["safe_state"] == "joint2", result.status
    faults = m["faults"]
    assert len(faults) == 1, faults
    f = faults[0]
    assert f["node"] == "joint2"
    assert "status -9" in f["what"] and "injected" in f["what"]
    assert KILL_AT <= f["t"] < KILL_AT + 0.1, f
    assert "brake engaged by the bridge" in f["response"], f
    # the report of the run's bag lists the same fault
    from hdforce.bag_cmd import report_from_bag

    rep = report_from_bag(tmp_path / "bag", tmp_path / "report", window=(0.5, DURATION))
    assert rep["faults"] == json.loads(json.dumps(faults, default=str))
    # joint1 answered (telemetry) every sample to the end; joint2 nothing after its death
    t = result.record.time
    tele1 = np.isfinite(result.record.tau_hat[:, 0])
    tele2 = np.isfinite(result.record.tau_hat[:, 1])
    assert tele1[t > 0.01].all()
    assert not tele2[t > f["t"] + 0.01].any()
    # braked: joint2's applied motor torque is 0 from the brake on
    after = t > f["t"] + 0.01
    assert np.all(result.record.motor_torque[after, 1] == 0.0)
    # joint1 keeps answering; on config a's wall with joint2 braked the arm has no degree of
    # freedom left, so joint1 cannot track its reference (measured: see README, Faults)
    err = m["position_error_rad"]["joint1"]["max"]
    print(f"after SIGKILL of joint2 at {KILL_AT} s: joint1 position error max "
          f"{err * 1e3:.3f} mrad, force error max {m['force_error_n']['max']:.3f} N")
    assert np.isfinite(err)


def test_stop_on_fault_keeps_the_old_behaviour(tmp_path: Path) -> None:
    from hdforce.nodes.graph import RunError, RunOptions, run_graph

    cfg = short_config(tmp_path)
    gains, baseline = prepare(cfg, tmp_path)
    with pytest.raises(RunError, match=r"joint2 exited with status -9 before the end"):
        run_graph(RunOptions(config=cfg, duration=DURATION, gains_file=gains,
                             baseline_file=baseline, progress=False, log_dir=tmp_path / "logs",
                             kill_at={"joint2": 0.5}, stop_on_fault=True))


def test_fault_log_merges_exits_and_brakes() -> None:
    from hdforce.nodes.graph import FaultLog, parse_brakes

    log = FaultLog()
    log.process_exit("joint2", -9, 1.5, True)
    brakes = parse_brakes({"faults": '[{"joint": "joint2", "t": 2.0, "why": "no command"},'
                                     ' {"joint": "joint1", "t": 3.0, "why": "link down"}]'})
    out: list[dict[str, Any]] = log.merge(brakes)
    assert [e["node"] for e in out] == ["joint2", "joint1"]
    assert "t = 2.000 s (no command)" in out[0]["response"]
    assert out[1]["what"] == "link down"
    assert parse_brakes({"faults": "not json"}) == []
    assert parse_brakes({}) == []

"""Tier 3: hostile traffic on a joint's topics cannot stop or steer the joint.

During a lockstep run of configuration a (one process per node), a foreign process
(:mod:`hdforce.nodes.hostile`) floods ``/joint1``'s encoder topics, spoofs predictive encoder
pairs, or floods its command topic. The run must end with no module braked, the force error
within 2x that of a clean run of the same length, and the rejected messages counted (by the
module: ``unauthenticated`` in its log summary; by the bridge: ``rejected_unauthenticated``).
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import offline_baseline, ros_env

from hdforce.config import Config, load_config

DURATION = 1.0
#: Foreign messages per wall second of the floods (the issue's flood: ~32,000 in one run;
#: 1,000/s still sends tens of thousands over a run, at half the CPU of 2,000/s).
RATE = "1000"
WINDOW = (0.7, DURATION)


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    import os

    from hdforce.controller_gains import gains_for
    from hdforce.gains import save_gains

    tmp = tmp_path_factory.mktemp("hostile")
    old = os.environ.get("HDFORCE_CACHE_DIR")
    os.environ["HDFORCE_CACHE_DIR"] = str(tmp / "cache")
    try:
        cfg = load_config("config/ideal/config_a.yaml").with_overrides(
            {"task": {"smooth_start": 0.5}, "simulation": {"command_timeout": 10.0}})
        cfg = cfg.save(tmp / "config_a.yaml")
        gains = tmp / "gains.yaml"
        save_gains(gains_for(cfg), gains)
        baseline = offline_baseline(cfg, DURATION, gains)
        clean = run(cfg, gains, baseline, tmp / "clean")
    finally:
        if old is None:
            os.environ.pop("HDFORCE_CACHE_DIR", None)
        else:
            os.environ["HDFORCE_CACHE_DIR"] = old
    assert clean["status"]["safe_state"] == ""
    return {"cfg": cfg, "gains": gains, "baseline": baseline, "clean": clean, "tmp": tmp}


def run(cfg: Config, gains: Path, baseline: Path, out: Path,
        hostile: list[str] | None = None) -> dict[str, Any]:
    from hdforce.evaluation import compute_metrics
    from hdforce.nodes.graph import RunOptions, run_graph

    proc = None
    if hostile is not None:
        proc = subprocess.Popen([sys.executable, "-m", "hdforce.nodes.hostile", *hostile],
                                env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        time.sleep(1.0)
    try:
        result = run_graph(RunOptions(config=cfg, duration=DURATION, gains_file=gains,
                                      baseline_file=baseline, progress=False,
                                      log_dir=out / "logs"))
    finally:
        sent = -1
        if proc is not None:
            proc.terminate()
            text = proc.communicate(timeout=20)[0].decode(errors="replace")
            found = re.search(r"published (\d+) messages", text)
            sent = int(found.group(1)) if found else -1
    m = compute_metrics(cfg, result.record, WINDOW, result.loop, result.faults)
    m["status"] = result.status
    m["sent"] = sent
    m["module_log"] = {j: (out / "logs" / f"{j}.log").read_text() for j in cfg.joint_names}
    return m


def rejected(log: str, reason: str) -> int:
    found = re.findall(rf"{reason} (\d+)", log)
    assert found, log[-2000:]
    return int(found[-1])


def check(m: dict[str, Any], clean: dict[str, Any], what: str) -> None:
    f, f0 = m["force_error_n"], clean["force_error_n"]
    print(f"{what}: sent {m['sent']}, force error max {f['max']:.4g} N rms {f['rms']:.4g} N "
          f"(clean {f0['max']:.4g} / {f0['rms']:.4g}); position error max "
          + ", ".join(f"{j} {s['max'] * 1e3:.4g} mrad"
                      for j, s in m["position_error_rad"].items())
          + f"; faults {m['faults']}")
    assert m["status"]["safe_state"] == "", m["status"]
    assert m["faults"] == []
    assert m["loop"]["cycles"] == pytest.approx(DURATION * 1000 + 1, abs=2)
    assert f["max"] <= 2.0 * f0["max"]
    assert f["rms"] <= 2.0 * f0["rms"]
    # stronger: the foreign messages never touched a node's state, so the deterministic
    # lockstep run is bit-identical to the clean one
    assert f == f0
    assert m["position_error_rad"] == clean["position_error_rad"]
    for j, s in m["position_error_rad"].items():
        assert s["max"] <= 2.0 * clean["position_error_rad"][j]["max"], j
    assert m["sent"] > 0


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_encoder_flood_cannot_stop_a_joint(setup: dict[str, Any]) -> None:
    m = run(setup["cfg"], setup["gains"], setup["baseline"], setup["tmp"] / "flood",
            ["flood", "--joint", "joint1", "--rate", RATE])
    check(m, setup["clean"], "encoder flood")
    n = rejected(m["module_log"]["joint1"], "unauthenticated")
    print(f"joint1 rejected {n} unauthenticated encoder messages")
    assert n > 1000


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_predictive_spoofer_cannot_steer_a_joint(setup: dict[str, Any]) -> None:
    m = run(setup["cfg"], setup["gains"], setup["baseline"], setup["tmp"] / "spoof",
            ["spoof", "--joint", "joint1"])
    check(m, setup["clean"], "predictive spoofer")
    log = m["module_log"]["joint1"]
    n = rejected(log, "unauthenticated")
    print(f"joint1 rejected {n} spoofed encoder messages; backwards "
          f"{rejected(log, 'backwards')}")
    assert n > 1000
    assert rejected(log, "backwards") == 0


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_command_flood_cannot_steer_a_joint(setup: dict[str, Any]) -> None:
    m = run(setup["cfg"], setup["gains"], setup["baseline"], setup["tmp"] / "commands",
            ["commands", "--joint", "joint1", "--rate", RATE])
    check(m, setup["clean"], "command flood")
    n = int(m["status"]["rejected_unauthenticated"])
    print(f"bridge rejected {n} unauthenticated commands")
    assert n > 1000

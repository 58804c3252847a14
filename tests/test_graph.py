"""Tier 2 and 3: the whole graph — bridge and joint modules — in one process and across processes.

Short runs of the paper's configurations in its idealized world (config/ideal/; smooth start
shortened to 0.5 s) that assert tracking against the simulator's ground truth, and the
decentralization of the graph: every joint node subscribes to its own two encoder topics only.
The realistic plant's run is in tests/test_graph_realistic.py.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hdforce.config import Config, load_config
from hdforce.evaluation import compute_metrics


@pytest.fixture(autouse=True)
def _private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HDFORCE_CACHE_DIR", str(tmp_path / "cache"))


def _short(path: str, tmp_path: Path) -> Config:
    # A loaded 2-core CI box can stall a process for a second: a command timeout of 10 s still
    # catches a module that stops answering, without braking one that was merely descheduled.
    cfg = load_config(path).with_overrides({"task": {"smooth_start": 0.5},
                                            "simulation": {"command_timeout": 10.0}})
    return cfg.save(tmp_path / Path(path).name)


def _run(cfg: Config, duration: float, in_process: bool, tmp_path: Path,
         probe: Any = None) -> dict[str, Any]:
    from hdforce.controller_gains import gains_for
    from hdforce.gains import save_gains
    from hdforce.nodes.graph import RunOptions, ensure_baseline, run_graph

    gains = tmp_path / "gains.yaml"
    save_gains(gains_for(cfg), gains)
    baseline = ensure_baseline(cfg, duration, gains_file=gains, in_process=in_process,
                               progress=False, log=lambda s: None)
    result = run_graph(RunOptions(config=cfg, duration=duration, in_process=in_process,
                                  gains_file=gains, baseline_file=baseline,
                                  bag_path=tmp_path / "bag", progress=False,
                                  log_dir=tmp_path / "logs", probe=probe))
    return compute_metrics(cfg, result.record, (1.0, duration), result.loop)


# Bounds for these short runs (smooth start 0.5 s, window [1 s, end]), derived from a measured
# run, not from the README's 20 s figures (0.01 N, 0.01 mrad over [5, 20] s). Measured with the
# middleware-free loop (hdforce.closed_loop.simulate) on these exact overrides and windows (ideal
# encoders); the in-process graph run of config b gave the same figures to 1e-11 N:
#   config b, 2.0 s:  force error max 0.0018 N (rms 0.00038), position error max 0.0130 mrad
#   config a, 1.5 s:  force error max 0.0036 N (rms 0.0013),  position error max 0.0105 mrad
# The README's 0.01 N holds here with margin and is the force bound. Position is still settling
# 0.5 s after the smooth start (0.013 mrad > the README's 0.01 mrad over [5, 20] s), so its
# bound is the measured worst case with 50 % margin: 0.02 mrad. Either fails on a regression of
# the law, the estimator or the lockstep loop that the old 0.05 N / 1 mrad let through.
FORCE_ERROR_MAX_N = 0.01
POSITION_ERROR_MAX_RAD = 2e-5


def _check_tracking(m: dict[str, Any], duration: float) -> None:
    assert m["loop"]["cycles"] == pytest.approx(duration * 1000 + 1, abs=2)
    assert m["loop"]["missed_commands"] == 0
    for joint, s in m["position_error_rad"].items():
        assert s["max"] < POSITION_ERROR_MAX_RAD, (joint, s)
    # the force converges onto f_d within half a second of the end of the smooth start
    assert m["force_error_n"]["max"] < FORCE_ERROR_MAX_N, m["force_error_n"]
    for joint, s in m["torque_estimate_error_nm"].items():
        assert s["rms_percent_of_peak"] < 1.0, (joint, s)


def test_in_process_graph_tracks_force_and_position(tmp_path: Path) -> None:
    # 1.5 s: the window [1, 1.5] s lies inside the measured run's [1, 2] s, so the bounds hold
    cfg = _short("config/ideal/config_b.yaml", tmp_path)
    m = _run(cfg, 1.5, True, tmp_path)
    assert m["loop"]["processes"] == 1
    _check_tracking(m, 1.5)
    assert (tmp_path / "bag").exists()
    # what `hdforce identify --bag` takes from a run: each module's own samples, gap-free
    from hdforce.identify_cmd import recordings_from_bag

    recs = recordings_from_bag(tmp_path / "bag", cfg)
    for j in cfg.joint_names:
        (rec,) = recs[j]
        assert rec.time.size == m["loop"]["cycles"]
        assert rec.period == pytest.approx(cfg.simulation.control_period, rel=1e-9)
        assert np.all(np.abs(rec.motor_torque) <= cfg.nominal.module(j).motor_torque_limit)
        assert np.ptp(rec.motor_angle) > 0 and np.ptp(rec.link_angle) > 0


@pytest.mark.e2e
def test_graph_across_processes_is_decentralized_and_tracks(tmp_path: Path) -> None:
    cfg = _short("config/ideal/config_a.yaml", tmp_path)
    seen: dict[str, set[str]] = {}
    nodes: set[str] = set()
    modules = {f"{j}_module": j for j in cfg.joint_names}

    def probe(node: Any) -> None:
        # From the topics' side: every subscription of every topic, with its node's name.
        nodes.update(n for n, _ in node.get_node_names_and_namespaces())
        for topic, _ in node.get_topic_names_and_types():
            for info in node.get_subscriptions_info_by_topic(topic):
                joint = modules.get(info.node_name)
                if joint is not None:
                    seen.setdefault(joint, set()).add(topic)

    m = _run(cfg, 1.5, False, tmp_path, probe)
    assert m["loop"]["processes"] == 1 + len(cfg.joint_names)
    _check_tracking(m, 1.5)
    allowed_extra = {"/parameter_events", "/clock"}
    for j in cfg.joint_names:
        own = {f"/{j}/motor_encoder", f"/{j}/link_encoder"}
        assert own <= seen.get(j, set()), (j, seen.get(j), sorted(nodes))
        assert seen[j] - own <= allowed_extra, (j, seen[j])
    assert np.isfinite(m["loop"]["real_time_factor"])
    cpu = m["loop"]["cpu_us_per_cycle"]
    print(f"CPU per control cycle (µs): {cpu}")
    assert set(cpu) == {"runner", "sim_bridge", *cfg.joint_names}, cpu
    assert all(v > 0 for v in cpu.values()), cpu


def test_a_child_that_dies_ends_the_run_with_one_line(tmp_path: Path) -> None:
    from hdforce.nodes.graph import RunError, RunOptions, run_graph

    cfg = _short("config/ideal/config_b.yaml", tmp_path)
    # a gains file that does not parse: every joint module exits 2 at configure
    bad = tmp_path / "bad_gains.yaml"
    bad.write_text("not: [a, gains, file\n")
    with pytest.raises(RunError, match=r"exited with status 2 while starting") as info:
        run_graph(RunOptions(config=cfg, duration=1.0, gains_file=bad, free_space=True,
                             progress=False, log_dir=tmp_path / "logs", startup_timeout=30.0))
    # the first module to exit is named (either may be first; the run ends the other, which
    # may not have written its line yet) and its log holds the one line
    first = str(info.value).split(" ", 1)[0]
    assert first in cfg.joint_names, str(info.value)
    log = (tmp_path / "logs" / f"{first}.log").read_text()
    assert "hdforce-joint-module:" in log

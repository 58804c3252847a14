"""Tier 1: the run metrics against hand-computed values on a synthetic record."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hdforce.config import load_config
from hdforce.evaluation import RunRecord, compute_metrics, plot_run, reference_series


def _record(cfg, t: np.ndarray) -> RunRecord:  # type: ignore[no-untyped-def]
    qd, fd = reference_series(cfg, t)
    k = t.size
    q = qd.copy()
    q[:, 0] += 1e-3 * np.sin(7.0 * t)          # joint1 off by 1 mrad amplitude
    tau = np.column_stack([10.0 * np.cos(t), 4.0 * np.sin(t)])
    tau_hat = tau.copy()
    tau_hat[:, 1] += 0.02                       # joint2 estimate biased by 0.02 N m
    f = fd + 0.01 * np.where(np.arange(k) % 2 == 0, 1.0, -1.0)
    return RunRecord(names=cfg.joint_names, time=t, link_angle=q, joint_torque=tau,
                     constraint_force=f, tau_hat=tau_hat, motor_torque=np.zeros((k, 2)))


def test_metrics_of_a_synthetic_record(tmp_path: Path) -> None:
    cfg = load_config("config/config_a.yaml")
    t = np.arange(0, 20001) * 1e-3
    rec = _record(cfg, t)
    m = compute_metrics(cfg, rec, (5.0, 20.0), {"mode": "lockstep"})
    assert m["window_s"] == [5.0, 20.0]
    assert m["samples_in_window"] == 15001
    assert m["force_error_n"]["max"] == pytest.approx(0.01, rel=1e-9)
    assert m["force_error_n"]["rms"] == pytest.approx(0.01, rel=1e-9)
    sel = (t >= 5.0) & (t <= 20.0)
    e1 = 1e-3 * np.sin(7.0 * t[sel])
    assert m["position_error_rad"]["joint1"]["rms"] == pytest.approx(
        math.sqrt(np.mean(e1 * e1)), rel=1e-6)
    assert m["position_error_rad"]["joint2"]["max"] < 1e-12
    te = m["torque_estimate_error_nm"]["joint2"]
    assert te["rms"] == pytest.approx(0.02, rel=1e-9)
    assert te["peak_true_torque"] == pytest.approx(4.0, rel=1e-6)
    assert te["rms_percent_of_peak"] == pytest.approx(0.5, rel=1e-6)
    assert m["loop"] == {"mode": "lockstep"}
    paths = plot_run(cfg, rec, tmp_path)
    assert [p.name for p in paths] == ["position_tracking.png", "position_error.png",
                                       "force_tracking.png", "torque_estimate.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)


def test_recording_figures_name_the_topics_that_lost_messages() -> None:
    from hdforce.nodes.graph import recording_figures, recording_warnings

    topics = ["/j1/motor_encoder", "/j1/link_encoder"]
    status = {"samples_published": "1500", "republished": "2"}
    whole = recording_figures(status, {topics[0]: 1502, topics[1]: 1502}, topics)
    assert whole == {"encoder_messages_published": 1502, "encoder_messages_recorded": 3004,
                     "encoder_messages_lost": {}, "conflicting_truth_samples": 0}
    assert recording_warnings(whole) == []
    # a topic the recorder never heard from lost all of it
    part = recording_figures(status, {topics[0]: 1455}, topics, conflicting_truth_samples=3)
    assert part["encoder_messages_lost"] == {topics[0]: 47, topics[1]: 1502}
    assert part["encoder_messages_recorded"] == 1455
    twice, lost = recording_warnings(part)
    assert twice.startswith("3 ground-truth samples arrived twice")
    assert "lost 1549 encoder messages (/j1/motor_encoder: 47, /j1/link_encoder: 1502)" in lost


def test_latency_figures_and_histogram(tmp_path: Path) -> None:
    import json

    from hdforce.evaluation import plot_latency
    from hdforce.nodes.graph import latency_figures

    edges = [10.0, 100.0, 1000.0, 10000.0]
    status = {"latency_p50_us": "250.5", "latency_p99_us": "900.0", "latency_max_us": "4000.0",
              "late": "7", "warmup_cycles": "100",
              "latency_histogram": json.dumps({"edges_us": edges, "counts": [1, 5, 2]})}
    loop = {"mode": "realtime", **latency_figures(status)}
    assert loop["latency_us"] == {"p50": 250.5, "p99": 900.0, "max": 4000.0}
    assert loop["late_commands"] == 7 and loop["warmup_cycles"] == 100
    assert loop["latency_histogram"]["counts"] == [1, 5, 2]
    [path] = plot_latency(loop, tmp_path)
    assert path.stat().st_size > 0
    # a lockstep run, or a status without a histogram: no figure; a bad value reads as NaN
    assert plot_latency({**loop, "mode": "lockstep"}, tmp_path) == []
    bad = latency_figures({"latency_p50_us": "x", "latency_histogram": "{"})
    assert math.isnan(bad["latency_us"]["p50"]) and "latency_histogram" not in bad

"""Tier 3: the realistic plant (the default config a) across processes.

The graph must stay stable on a plant its controllers are not told (no module braked, no command
missed), the encoder messages it records carry angles only, and the metrics report a non-zero
torque-estimate error, split into its causes, and the modules' velocity-estimate error.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

from hdforce.bag import BagReader
from hdforce.config import load_config
from hdforce.evaluation import TORQUE_ERROR_CAUSES, compute_metrics


@pytest.fixture(autouse=True)
def _private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HDFORCE_CACHE_DIR", str(tmp_path / "cache"))


@pytest.mark.e2e
def test_realistic_plant_across_processes(tmp_path: Path) -> None:
    from conftest import offline_baseline

    from hdforce.controller_gains import gains_for
    from hdforce.gains import save_gains
    from hdforce.nodes.graph import RunOptions, run_graph

    # A loaded 2-core box can stall a process for a second: 10 s still catches a dead module.
    cfg = load_config("config/config_a.yaml").with_overrides(
        {"task": {"smooth_start": 0.5}, "simulation": {"command_timeout": 10.0}})
    cfg = cfg.save(tmp_path / "config_a.yaml")
    assert not any(m.encoders.publish_velocity for m in cfg.plant.modules)
    duration = 1.5
    gains = tmp_path / "gains.yaml"
    save_gains(gains_for(cfg), gains)
    baseline = offline_baseline(cfg, duration, gains)   # test_graph.py records one by graph
    result = run_graph(RunOptions(config=cfg, duration=duration, gains_file=gains,
                                  baseline_file=baseline, bag_path=tmp_path / "bag",
                                  progress=False, log_dir=tmp_path / "logs"))
    m = compute_metrics(cfg, result.record, (1.0, duration), result.loop)
    assert m["loop"]["missed_commands"] == 0
    assert m["loop"]["cycles"] == pytest.approx(duration * 1000 + 1, abs=2)
    for joint, s in m["position_error_rad"].items():
        assert math.isfinite(s["max"]) and s["max"] < 0.05, (joint, s)
    assert math.isfinite(m["force_error_n"]["rms"])
    for joint, s in m["torque_estimate_error_nm"].items():
        assert s["rms_percent_of_peak"] > 0.1, (joint, s)   # the estimate is no longer exact
        causes = m["torque_estimate_causes"][joint]
        assert set(causes) == set(TORQUE_ERROR_CAUSES)
        assert causes["kinematic_error"]["rms"] > 0.0 and causes["hysteresis"]["rms"] > 0.0
        v = m["velocity_estimate_error_rad_s"][joint]
        assert 0.0 < v["rms"] < 0.05, (joint, v)
    with BagReader(tmp_path / "bag") as bag:
        seen = 0
        topics = [f"/{j}/{side}_encoder" for j in cfg.joint_names for side in ("motor", "link")]
        for _, _, data in bag.messages(topics):
            msg = deserialize_message(data, JointState)
            assert len(msg.position) == 1 and len(msg.velocity) == 0 and len(msg.effort) == 0
            seen += 1
    assert seen >= 4 * duration * 1000
    rec = m["loop"]["recording"]
    assert rec["encoder_messages_lost"] == {} and rec["encoder_messages_recorded"] == seen

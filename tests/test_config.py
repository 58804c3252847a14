"""Tier 1: the configuration schema: both paper configurations load, and every kind of bad
input fails with one line naming the file, the key and the problem."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from hdforce.cli import main as hdforce
from hdforce.config import (
    EstimatorParams,
    SimulationParams,
    SynthesisParams,
    VelocityObserverParams,
    load_config,
    parse_config,
)
from hdforce.config.schema import render
from hdforce.errors import ConfigError

A = "config/config_a.yaml"
IDEAL_A = "config/ideal/config_a.yaml"


def test_paper_configurations_load() -> None:
    a = load_config(A)
    b = load_config("config/config_b.yaml")
    c = load_config("config/config_c.yaml")
    assert a.joint_names == b.joint_names == ("joint1", "joint2")
    assert c.joint_names == ("joint1", "joint2", "joint3") and c.constraint.type == "line"
    # the same controller section for c, but for its link observer's bandwidth (its light third
    # link needs 70 Hz: docs/stability.md, "A held link")
    assert c.controller.velocity_observer.link_bandwidth == 70.0
    # and for a's free-space baseline, which keeps the links' Coulomb step, and its faster
    # force integral (docs/calibration.md, "The link's friction step in the baseline"): the
    # two settings a has and b and c have not
    assert a.controller.estimator.baseline_friction_step
    assert not b.controller.estimator.baseline_friction_step
    assert a.controller.force.integral_gain == 2.0 * b.controller.force.integral_gain
    # and for b's held link's tracker (its joint2, which the constraint holds; a and c have
    # none: docs/calibration.md, "A link the constraint holds")
    assert b.controller.estimator.held_tracker_hz == 5.0
    assert a.controller.estimator.held_tracker_hz == c.controller.estimator.held_tracker_hz == 0
    b_estimator = dataclasses.replace(b.controller.estimator, held_tracker_hz=0.0)
    a_shared = dataclasses.replace(a.controller, estimator=b_estimator,
                                   force=b.controller.force)
    assert dataclasses.replace(
        c.controller, velocity_observer=dataclasses.replace(
            c.controller.velocity_observer,
            link_bandwidth=a.controller.velocity_observer.link_bandwidth)) == a_shared
    assert a.plant.module("joint2").mounting == "base"
    assert b.plant.module("joint2").mounting == "serial"
    assert a.constraint.type == "line" and b.constraint.type == "joint_cosine"
    # otherwise one set of controller parameters for all
    assert a_shared == dataclasses.replace(b.controller, estimator=b_estimator)
    # realistic by default: the controllers are told the data sheet, not the plant
    for cfg in (a, b, c):
        assert cfg.nominal != cfg.plant
        for mod, told in zip(cfg.plant.modules, cfg.nominal.modules, strict=True):
            assert told.harmonic_drive.K_fo == 1.0e4 and mod.harmonic_drive.K_fo == 9.0e3
            assert not mod.transmission.ideal and told.transmission.ideal
            assert mod.encoders.link_bits == 20 and not mod.encoders.publish_velocity
    # the ideal variants: controllers told the truth, exact encoders with velocities
    for name in ("a", "b", "c"):
        ideal = load_config(f"config/ideal/config_{name}.yaml")
        assert ideal.nominal == ideal.plant
        assert all(m.transmission.ideal and m.encoders.publish_velocity
                   for m in ideal.plant.modules)
        assert ideal.constraint == load_config(f"config/config_{name}.yaml").constraint


def _raw() -> dict[str, Any]:
    return copy.deepcopy(load_config(A).raw)


def _set(raw: dict[str, Any], path: list[Any], value: Any) -> dict[str, Any]:
    node = raw
    for k in path[:-1]:
        node = node.setdefault(k, {}) if isinstance(node, dict) else node[k]
    node[path[-1]] = value
    return raw


@pytest.mark.parametrize(("path", "value", "key", "problem"), [
    (["plant", "modules", 0, "gear_ratio"], -1, "plant.modules[0].gear_ratio", "must be > 1"),
    (["plant", "modules", 1, "harmonic_drive", "K_fo"], "stiff",
     "plant.modules[1].harmonic_drive.K_fo", "must be a number"),
    (["plant", "modules", 0, "link", "mass"], float("nan"), "plant.modules[0].link.mass",
     "must be finite"),
    (["plant", "modules", 0, "name"], "jöint1", "plant.modules[0].name", "letters, digits"),
    (["plant", "modules", 0, "mounting"], "wall", "plant.modules[0].mounting", "one of"),
    (["plant", "modules", 0, "link", "colour"], "red", "plant.modules[0].link.colour",
     "unknown key"),
    (["nominal"], {"joint7": {"link": {"mass": 1.0}}}, "nominal.joint7", "unknown joint"),
    (["constraint", "type"], "sphere", "constraint.type", "one of"),
    (["task", "references", "joint2"], {"type": "spline"}, "task.references.joint2.type",
     "one of"),
    (["initial_state", "q"], {"joint1": 1.0}, "initial_state.q.joint2", "is required"),
    (["simulation", "control_period"], 0.0007, "simulation.control_period",
     "whole multiple"),
    (["controller", "synthesis", "disc_radius"], 20.0, "controller.synthesis.disc_radius",
     "must be < disc_center"),
    (["controller", "law"], "pid", "controller.law", "one of"),
    (["plant", "modules", 0, "gear_ratio"], 10**400, "plant.modules[0].gear_ratio",
     "must be finite"),
    (["plant", "modules", 0, "encoders", "link_bits"], 41, "plant.modules[0].encoders.link_bits",
     "must be <= 40, got 41"),
    (["plant", "modules", 0, "encoders", "link_bits"], 2.0,
     "plant.modules[0].encoders.link_bits", "must be an integer"),
    (["plant", "modules", 0, "encoders", "publish_velocity"], "yes",
     "plant.modules[0].encoders.publish_velocity", "must be true or false"),
    (["plant", "modules", 1, "harmonic_drive"], [1, 2], "plant.modules[1].harmonic_drive",
     "must be a mapping"),
    (["plant", "modules", 0, "transmission", "kinematic_error"], [{"order": 1, "amplitude": 0}] * 5,
     "plant.modules[0].transmission.kinematic_error", "at most 4 harmonics"),
    (["plant", "modules", 0, "transmission", "catalog"],
     {"K1": 1.0, "K2": 1.0, "K3": 1.0, "T1": 2.0, "T2": 1.0},
     "plant.modules[0].transmission.catalog.T2", "must be > T1"),
    (["plant", "gravity"], [0.0], "plant.gravity", "must be a list of 2 numbers"),
    (["nominal", "joint1", "transmission"], {}, "nominal.joint1.transmission", "is plant only"),
    (["plant", "modules", 0, "harmonic_drive", "load_friction"], 0.01,
     "plant.modules[0].harmonic_drive.load_friction", "goes under plant.modules[0].transmission"),
    (["nominal", "joint1", "harmonic_drive", "load_friction"], 1.5,
     "nominal(merged).modules[0].harmonic_drive.load_friction", "must be < 1"),
    (["controller", "estimator", "balance_blend_hz"], 150.0,
     "controller.estimator.balance_blend_hz", "at most a tenth of the control rate"),
    (["nominal", "joint1", "gear_ratio"], 0.5, "nominal(merged).modules[0].gear_ratio",
     "must be > 1"),
    (["task", "force", "type"], "on_constraint", "task.force.type", "one of"),
    (["task", "references", "joint1", "value"], 1.0, "task.references.joint1.value",
     "unknown key"),
    (["simulation", "seed"], -1, "simulation.seed", "must be >= 0"),
    (["controller", "rate_hz"], 1000.0, "controller.rate_hz",
     "the control rate is 1 / simulation.control_period"),
    (["simulation", "control_period"], 0.002, "controller.velocity_observer.motor_bandwidth",
     "must be below the Nyquist frequency of the control period (250 Hz"),
    (["controller", "rbf", "h", "centers"], [[0, 0, 0]], "controller.rbf.h.centers",
     "must be a list of 7 centers"),
    (["controller", "gains_file"], "", "controller.gains_file", "non-empty string or null"),
    (["controller", "estimator", "saturation_fraction"], 1.0,
     "controller.estimator.saturation_fraction", "must be < 1"),
    (["controller", "estimator", "hysteresis_tracker_hz"], 600.0,
     "controller.estimator.hysteresis_tracker_hz", "must be below the Nyquist frequency"),
    (["controller", "estimator", "baseline_filter_hz"], -1.0,
     "controller.estimator.baseline_filter_hz", "must be >= 0"),
    (["controller", "estimator", "hysteresis_input"], "observer",
     "controller.estimator.hysteresis_input", "one of"),
    (["colour"], "red", "colour", "unknown key"),
])
def test_bad_values_name_the_file_and_key(path: list[Any], value: Any, key: str,
                                          problem: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(_set(_raw(), path, value), "cfg.yaml")
    msg = str(info.value)
    assert msg.startswith(f"cfg.yaml: {key}: "), msg
    assert problem in msg
    assert "\n" not in msg


def test_nominal_overrides_are_one_edit_and_gravity_too() -> None:
    raw = copy.deepcopy(load_config(IDEAL_A).raw)
    raw["nominal"] = {"joint1": {"link": {"mass": 2.4}}, "gravity": [0.0, -9.0]}
    cfg = parse_config(raw, "cfg.yaml")
    assert cfg.nominal.module("joint1").link.mass == 2.4
    assert cfg.plant.module("joint1").link.mass == 2.0
    assert cfg.nominal.gravity == (0.0, -9.0) and cfg.plant.gravity == (0.0, -9.81)


def test_single_neuron_networks_are_valid() -> None:
    raw = _raw()
    raw["controller"]["rbf"] = {"neurons": 1}
    cfg = parse_config(raw, "cfg.yaml")
    assert cfg.controller.rbf.f.from_task and cfg.controller.rbf.neurons == 1
    from hdforce.rbf_centers import module_rbf_params

    placed = module_rbf_params(cfg, "joint1")
    assert len(placed.f.centers) == len(placed.g.centers) == len(placed.h.centers) == 1
    assert placed.h.centers == ((0.0, 0.0, 0.0),)


def test_yaml_floats_and_files(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text(Path(A).read_text())
    assert load_config(p).plant.modules[0].harmonic_drive.K_fo == 9.0e3  # "9.0e3" is a number
    p.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match=r"c.yaml: invalid YAML at line"):
        load_config(p)
    with pytest.raises(ConfigError, match=r"nosuch.yaml: no such file"):
        load_config(tmp_path / "nosuch.yaml")


def test_save_round_trip(tmp_path: Path) -> None:
    cfg = load_config(A).with_overrides({"task": {"smooth_start": 0.5}})
    back = cfg.save(tmp_path / "x.yaml")
    assert back.task == cfg.task and back.plant == cfg.plant
    assert yaml.safe_load((tmp_path / "x.yaml").read_text())["task"]["smooth_start"] == 0.5


def test_run_refuses_a_task_its_constraint_cannot_serve(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    """joint2 follows the surface (on_constraint) and there is none: one line before any
    node starts (a joint module used to exit while starting, and the run with it)."""
    raw = copy.deepcopy(load_config(A).raw)
    raw["constraint"] = {"type": "none"}
    bad = parse_config(raw, A).save(tmp_path / "free.yaml")
    assert hdforce(["run", "--config", str(bad.path), "--duration", "1", "--out",
                    str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "task.references.joint2" in err[0], err
    assert "on_constraint needs a constraint" in err[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv", [
    ["calibrate", "--config", A, "--duration", "0"],
    ["run", "--config", A, "--duration", "inf", "--out", "/tmp/never"],
    ["run", "--config", A, "--duration", "2", "--out", "/tmp/never", "--window", "3", "1"],
])
def test_bad_durations_and_windows_exit_2(argv: list[str],
                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert hdforce(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hdforce: error: --")


def test_defaults_are_the_dataclasses_defaults() -> None:
    """Sections left out of a file take their dataclasses' defaults (written once, there)."""
    raw = _raw()
    del raw["simulation"], raw["controller"]
    cfg = parse_config(raw, "cfg.yaml")
    assert cfg.simulation == SimulationParams()
    assert cfg.controller.velocity_observer == VelocityObserverParams()
    assert cfg.controller.synthesis == SynthesisParams()
    assert cfg.controller.estimator == EstimatorParams()
    assert cfg.controller.law == "project" and cfg.controller.gains_file is None
    assert cfg.controller.rbf.neurons == 7 and cfg.controller.rbf.sigma == 0.01
    assert cfg.controller.rbf.f.from_task and cfg.controller.model == "chain"


def test_committed_json_schema_is_current() -> None:
    """docs/config.schema.json is what ``python -m hdforce.config.schema`` writes."""
    committed = Path("docs/config.schema.json").read_text()
    assert committed == render(), "regenerate: python -m hdforce.config.schema " \
                                  "docs/config.schema.json"
    schema = json.loads(committed)
    assert set(schema["properties"]) == set(load_config(A).raw)
    module = schema["$defs"]["ModuleParams"]
    assert module["properties"]["gear_ratio"]["exclusiveMinimum"] == 1
    assert module["additionalProperties"] is False

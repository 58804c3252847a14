"""Gains YAML (hdforce.gains), gains_for (hdforce.controller_gains), ``hdforce gains``."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from hdforce.cli import main
from hdforce.config import SynthesisParams, load_config
from hdforce.controller_gains import gains_for
from hdforce.errors import GainsError
from hdforce.gains import Gains, load_gains, save_gains, synthesis_fingerprint
from hdforce.lmi import synthesize

ROOT = Path(__file__).resolve().parents[1]
CONFIG_A = ROOT / "config" / "config_a.yaml"


@pytest.fixture(scope="module")
def gains() -> Gains:
    return synthesize(SynthesisParams())


def _write_config(tmp_path: Path, controller: dict[str, object], name: str = "cfg.yaml"
                  ) -> Path:
    data = yaml.safe_load(CONFIG_A.read_text())
    data["controller"].update(controller)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_round_trip_is_exact(tmp_path: Path, gains: Gains) -> None:
    f = tmp_path / "g.yaml"
    save_gains(gains, f)
    back = load_gains(f)
    for name in ("A_c", "B_c", "C_c", "D_c", "P", "B_e", "poles"):
        np.testing.assert_array_equal(getattr(back, name), getattr(gains, name))
    for name in ("gamma", "gamma_min", "hinf_norm", "solve_time_s", "plant", "fingerprint",
                 "solver", "cvxpy_version"):
        assert getattr(back, name) == getattr(gains, name)


def test_fingerprint_of_parsed_settings(tmp_path: Path) -> None:
    implicit = load_config(_write_config(tmp_path, {}, "a.yaml"))
    explicit = load_config(_write_config(tmp_path, {"synthesis": {"disc_center": 15.0}},
                                         "b.yaml"))
    changed = load_config(_write_config(tmp_path, {"synthesis": {"weight_control": 0.2}},
                                        "c.yaml"))
    fp = synthesis_fingerprint
    assert fp(implicit.controller.synthesis) == fp(explicit.controller.synthesis)
    assert fp(implicit.controller.synthesis) != fp(changed.controller.synthesis)


def test_load_checks_freshness(tmp_path: Path, gains: Gains) -> None:
    f = tmp_path / "g.yaml"
    save_gains(gains, f)
    fresh = load_config(_write_config(tmp_path, {}, "fresh.yaml"))
    assert load_gains(f, fresh).fingerprint == gains.fingerprint
    stale = load_config(_write_config(tmp_path, {"synthesis": {"disc_radius": 10.0}},
                                      "stale.yaml"))
    with pytest.raises(GainsError) as info:
        load_gains(f, stale)
    msg = str(info.value)
    assert "\n" not in msg and str(f) in msg and "stale gains" in msg
    assert "regenerate with hdforce gains" in msg


@pytest.mark.parametrize(("edit", "expect"), [
    (lambda d: d.pop("A_c"), "A_c: is required"),
    (lambda d: d.__setitem__("B_c", [[1.0, 2.0]]), "B_c: has shape 1x2, expected 3x2"),
    (lambda d: d["D_c"][0].__setitem__(1, float("nan")), "D_c: has non-finite"),
    (lambda d: d.__setitem__("P", [[1.0] * 5] * 5), "P: has shape 5x5, expected 6x6"),
    (lambda d: d["poles"].__setitem__("real", [0.0]), "poles: must hold 6"),
    (lambda d: d.__setitem__("gamma", "big"), "gamma: must be a number"),
    (lambda d: d.__setitem__("format_version", 99), "format_version"),
])
def test_malformed_files_are_rejected(tmp_path: Path, gains: Gains, edit: object,
                                      expect: str) -> None:
    f = tmp_path / "g.yaml"
    save_gains(gains, f)
    data = yaml.safe_load(f.read_text())
    edit(data)  # type: ignore[operator]
    f.write_text(yaml.safe_dump(data))
    with pytest.raises(GainsError) as info:
        load_gains(f)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(f)) and expect in msg


def test_missing_and_garbage_files(tmp_path: Path) -> None:
    with pytest.raises(GainsError, match="no such gains file"):
        load_gains(tmp_path / "nope.yaml")
    f = tmp_path / "bad.yaml"
    f.write_text("[1, 2")
    with pytest.raises(GainsError, match="invalid YAML"):
        load_gains(f)
    f.write_text("- 1\n- 2\n")
    with pytest.raises(GainsError, match="must be a mapping"):
        load_gains(f)


def test_gains_for(tmp_path: Path, gains: Gains) -> None:
    # No gains file: synthesized for the configuration.
    cfg = load_config(_write_config(tmp_path, {}, "none.yaml"))
    g = gains_for(cfg)
    assert g.fingerprint == synthesis_fingerprint(cfg.controller.synthesis)
    # A fresh file (relative to the config's directory) is loaded, not re-synthesized: the
    # marker value in the file comes back.
    marked = dataclasses.replace(gains, solve_time_s=123.0)
    save_gains(marked, tmp_path / "gains.yaml")
    cfg = load_config(_write_config(tmp_path, {"gains_file": "gains.yaml"}, "with.yaml"))
    assert gains_for(cfg).solve_time_s == 123.0
    # A stale file is not used: fresh gains matching the configuration instead.
    cfg = load_config(_write_config(
        tmp_path, {"gains_file": "gains.yaml", "synthesis": {"disc_radius": 10.0}},
        "stale.yaml"))
    g = gains_for(cfg)
    assert g.solve_time_s != 123.0
    assert g.fingerprint == synthesis_fingerprint(cfg.controller.synthesis)
    assert np.all(np.abs(g.poles + 15.0) < 10.0)


def test_cli_gains_in_process(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "g.yaml"
    assert main(["gains", "--config", str(CONFIG_A), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    g = load_gains(out, load_config(CONFIG_A))
    assert f"{g.gamma:.6g}" in text and f"{g.hinf_norm:.6g}" in text
    assert "closed-loop eigenvalues" in text and "solve time" in text
    # the data sheet's loop has room: every check over 6 dB and damping 0.05
    assert "loop: spectral radius" in text and "thin margins" not in text


def test_cli_gains_paper_literal_fails_with_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = _write_config(tmp_path, {"synthesis": {"plant": "paper_literal"}})
    out = tmp_path / "g.yaml"
    assert main(["gains", "--config", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not stabilizable" in err and "e1_qdot + q" in err
    assert not out.exists()


def test_cli_bad_config_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = _write_config(tmp_path, {"synthesis": {"disc_radius": 20.0}})
    assert main(["gains", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "controller.synthesis.disc_radius" in err
    assert main(["gains", "--config", str(tmp_path / "missing.yaml")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_cli_subprocess(tmp_path: Path) -> None:
    script = Path(sys.executable).parent / "hdforce"
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "hdforce.cli"]
    out = tmp_path / "g.yaml"
    env = dict(os.environ)
    ok = subprocess.run([*cmd, "gains", "--config", str(CONFIG_A), "--out", str(out)],
                        capture_output=True, text=True, timeout=120, env=env, check=False)
    assert ok.returncode == 0, ok.stderr
    assert "gamma" in ok.stdout and out.exists()
    cfg = _write_config(tmp_path, {"synthesis": {"plant": "paper_literal"}})
    bad = subprocess.run([*cmd, "gains", "--config", str(cfg)], capture_output=True,
                         text=True, timeout=120, env=env, check=False)
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr


class _Boom:
    """A subcommand that fails at run time (registered for one test only)."""

    def add_parser(self, subparsers: object) -> None:
        subparsers.add_parser("boom", help="fails")  # type: ignore[attr-defined]

    def run(self, args: object) -> int:
        raise RuntimeError("kaput\nsecond line")


BOOM = _Boom()


def test_cli_registry_and_exit_codes(monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    import hdforce.cli as cli

    assert main(["--help"]) == 0
    assert "gains" in capsys.readouterr().out
    assert main(["no-such-command"]) == 2
    capsys.readouterr()
    monkeypatch.setitem(cli.COMMANDS, "boom", (f"{__name__}:BOOM", "fails"))
    assert main(["boom"]) == 1
    err = capsys.readouterr().err
    assert err == "hdforce: runtime failure: RuntimeError: kaput\n"

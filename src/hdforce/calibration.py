"""``calibration.yaml``: what ``hdforce identify`` found, and its overlay on ``nominal``.

File format (YAML)::

    hdforce_calibration: 1
    config: config_a                     # the configuration it was identified for
    source: experiment | bag PATH
    hysteresis_input: link_tracker       # the estimator input the hysteresis element was
                                         # fitted for (absent in files before it: the
                                         # low-pass, deflection_lowpass)
    nominal:                             # exactly the shape of a configuration's nominal
      joint1:
        harmonic_drive: {K_fo, C_f, K_go, C_g, kinematic_error: [...], hysteresis: {...}}
        friction: {motor_viscous, motor_coulomb}
    fit:                                 # how well each parameter is known (not overlaid)
      joint1:
        std_error: {K_fo: ..., ...}      # one standard error per identified parameter
        held: {K_go: ..., ...}           # held at the nominal value
        not_identified: {name: "value ± se"}
        residual_rms: ...                # N·m
        torque_rms: ...                  # N·m
        samples: ...

:func:`apply_calibration` deep-merges ``nominal`` into a configuration's ``nominal`` section
and validates the result: an error names the calibration file and the key. A hysteresis
element fitted for one input (``controller.estimator.hysteresis_input``) is refused by a
configuration that runs the other: the element is not the same.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from hdforce.atomic_file import replaced_atomically
from hdforce.config import Config, ConfigError, read_yaml
from hdforce.identification import DriveFit

#: Format version of the file.
VERSION = 1

_TOP_KEYS = ("hdforce_calibration", "config", "source", "hysteresis_input", "nominal", "fit",
             "identify_seconds")
#: The element's input of a file that does not say (written before the key existed).
LEGACY_HYSTERESIS_INPUT = "deflection_lowpass"


def calibration_document(fits: Sequence[DriveFit], *, config_name: str, source: str,
                         hysteresis_input: str, seconds: float | None = None
                         ) -> dict[str, Any]:
    """The YAML document of ``fits`` (see the module docstring); ``hysteresis_input`` is the
    estimator input (``controller.estimator.hysteresis_input``) the fit was made for."""
    doc: dict[str, Any] = {"hdforce_calibration": VERSION, "config": config_name,
                           "source": source, "hysteresis_input": hysteresis_input}
    if seconds is not None:
        doc["identify_seconds"] = round(float(seconds), 3)
    doc["nominal"] = {f.joint: f.nominal_section() for f in fits}
    doc["fit"] = {f.joint: {"std_error": dict(f.std_errors), "held": dict(f.held),
                            "not_identified": dict(f.not_identified),
                            "residual_rms": f.residual_rms, "torque_rms": f.torque_rms,
                            "samples": f.samples} for f in fits}
    plain: dict[str, Any] = _plain(doc)
    return plain


def _plain(x: Any) -> Any:
    """Python floats/ints/strs only (numpy scalars do not dump as plain YAML)."""
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, bool) or x is None or isinstance(x, str):
        return x
    if isinstance(x, int):
        return int(x)
    return float(x)


def write_calibration(path: str | Path, doc: Mapping[str, Any]) -> Path:
    """Write ``doc`` to ``path`` (atomically); the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with replaced_atomically(p) as tmp:
        tmp.write_text("# hdforce calibration: `hdforce identify` output; overlay with "
                       "--calibration\n" + yaml.safe_dump(dict(doc), sort_keys=False))
    return p


def load_calibration(path: str | Path) -> dict[str, Any]:
    """Read and check the top level of a calibration file; its document.

    Raises
    ------
    ConfigError
        One line naming the file, the key and the problem.
    """
    file = str(path)
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise ConfigError(file, "", "no such calibration file") from None
    except OSError as exc:
        raise ConfigError(file, "", f"cannot read: {exc.strerror}") from None
    try:
        doc = read_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "?"
        raise ConfigError(file, "", f"invalid YAML at {where}") from None
    if not isinstance(doc, Mapping):
        raise ConfigError(file, "", "a calibration file is a mapping with hdforce_calibration, "
                                    "nominal and fit")
    if doc.get("hdforce_calibration") != VERSION:
        raise ConfigError(file, "hdforce_calibration",
                          f"must be {VERSION} (an `hdforce identify` output), got "
                          f"{doc.get('hdforce_calibration')!r}")
    for key in doc:
        if key not in _TOP_KEYS:
            raise ConfigError(file, str(key), "unknown key")
    hys_input = doc.get("hysteresis_input", LEGACY_HYSTERESIS_INPUT)
    if hys_input not in ("link_tracker", "deflection_lowpass"):
        raise ConfigError(file, "hysteresis_input", f"must be link_tracker or "
                                                    f"deflection_lowpass, got {hys_input!r}")
    nominal = doc.get("nominal")
    if not isinstance(nominal, Mapping) or not nominal:
        raise ConfigError(file, "nominal", "is required: a mapping joint -> parameters")
    for joint, entry in nominal.items():
        if not isinstance(entry, Mapping):
            raise ConfigError(file, f"nominal.{joint}", "must be a mapping")
        for key in entry:
            if key not in ("harmonic_drive", "friction", "rotor_inertia"):
                raise ConfigError(file, f"nominal.{joint}.{key}",
                                  "a calibration sets harmonic_drive, friction and "
                                  "rotor_inertia only")
    return dict(doc)


def apply_calibration(config: Config, path: str | Path) -> Config:
    """``config`` with the calibration at ``path`` overlaid on its ``nominal`` section.

    Raises
    ------
    ConfigError
        The file is malformed, names a joint the configuration does not have, a value is
        invalid, or its hysteresis element was fitted for another estimator input than the
        configuration runs (the message names the calibration file and the key).
    """
    file = str(path)
    doc = load_calibration(path)
    nominal: Mapping[str, Any] = doc["nominal"]
    for joint in nominal:
        if joint not in config.joint_names:
            raise ConfigError(file, f"nominal.{joint}",
                              f"unknown joint for {config.path}; known: "
                              f"{', '.join(config.joint_names)}")
    try:
        out = config.with_overrides({"nominal": dict(nominal)})
    except ConfigError as exc:
        raise ConfigError(file, exc.key, exc.problem) from None
    fitted = doc.get("hysteresis_input", LEGACY_HYSTERESIS_INPUT)
    runs = config.controller.estimator.hysteresis_input
    with_element = [j for j, entry in nominal.items()
                    if (entry.get("harmonic_drive") or {}).get("hysteresis")]
    if with_element and fitted != runs:
        raise ConfigError(file, "hysteresis_input",
                          f"the hysteresis element ({', '.join(with_element)}) was fitted for "
                          f"the estimator input {fitted}, and {config.path} runs {runs} "
                          f"(controller.estimator.hysteresis_input): identify again, or set "
                          f"it to {fitted}")
    return out


def describe(doc: Mapping[str, Any]) -> list[str]:
    """Human-readable lines: per joint the identified values with their standard errors."""
    lines: list[str] = []
    for joint, entry in doc["nominal"].items():
        fit = doc.get("fit", {}).get(joint, {})
        se = fit.get("std_error", {})
        hd = entry["harmonic_drive"]
        parts = [f"K_fo {hd['K_fo']:.6g} ± {se.get('K_fo', math.nan):.2g} N·m/rad",
                 f"C_f {hd['C_f']:.4g}" + (f" ± {se['C_f']:.2g}" if "C_f" in se else " (held)")]
        for h in hd.get("kinematic_error", []):
            parts.append(f"ke {h['order']}x {h['amplitude'] * 1e6:.1f} µrad "
                         f"@ {h['phase']:.3f} rad")
        hys = hd.get("hysteresis")
        if hys:
            parts.append(f"hysteresis {hys['torque']:.3g} N·m / {hys['stiffness']:.3g} N·m/rad")
        lines.append(f"  {joint}: " + ", ".join(parts))
        if fit:
            lines.append(f"  {joint}: residual {fit.get('residual_rms', math.nan):.3g} N·m rms "
                         f"(torque {fit.get('torque_rms', math.nan):.3g} N·m rms, "
                         f"{fit.get('samples', 0)} samples)")
        for name, shown in fit.get("not_identified", {}).items():
            lines.append(f"  {joint}: not identified: {name} ({shown}); held or left out")
    return lines

"""The whole configuration: :class:`Config`, :func:`load_config` and :func:`parse_config`.

Validation is in two steps: pydantic validates each section against its dataclasses
(:mod:`hdforce.config.robot`, :mod:`~hdforce.config.sections`, :mod:`~hdforce.config.controller`),
then the checks that relate keys to each other (joint names across sections, ``nominal``
overrides, the constraint on the robot, the control period a multiple of the physics step) run
here. Every failure is one :class:`~hdforce.errors.ConfigError` line naming the file and key.
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from typing import Annotated, Any, ClassVar

import yaml
from pydantic import ConfigDict

from hdforce.config._node import Node, number, read_yaml
from hdforce.config._schema import FORBID, MAP, STR, adapter, kind, validate
from hdforce.config.controller import (
    ControllerParams,
    ControllerSection,
    RbfNetParams,
    RbfNetSection,
    RbfParams,
)
from hdforce.config.robot import RobotParams, TransmissionParams
from hdforce.config.sections import (
    ConstantSignal,
    InitialState,
    OnConstraintSignal,
    Signal,
    SimulationParams,
    TaskParams,
    TaskSection,
)
from hdforce.constraints import ConstraintParams, parse_constraint
from hdforce.errors import ConfigError


@dataclass(frozen=True)
class ConfigFile:
    """An hdforce configuration file (YAML; all quantities in SI units).

    ``plant`` holds the true parameters the simulator uses; ``nominal`` per-module overrides
    (``nominal.<joint>.<key>``, and ``gravity``) that give the parameters controllers are told.
    The top level of the JSON Schema and of the keys :func:`parse_config` accepts; it validates
    the sections one by one (each with its own key prefix).
    """

    __pydantic_config__: ClassVar[ConfigDict] = FORBID

    name: Annotated[str, STR]
    plant: RobotParams
    constraint: Annotated[dict[str, Any], MAP]
    task: TaskSection
    initial_state: InitialState
    nominal: Annotated[dict[str, Any], MAP] | None = None
    simulation: SimulationParams = field(default_factory=SimulationParams)
    controller: ControllerSection = field(default_factory=ControllerSection)


#: The top-level keys of a configuration file (:class:`ConfigFile`).
TOP_KEYS = tuple(f.name for f in fields(ConfigFile))
_REQUIRED_TOP = tuple(f.name for f in fields(ConfigFile)
                      if f.default is MISSING and f.default_factory is MISSING)


@dataclass(frozen=True)
class Config:
    """A validated configuration.

    Attributes
    ----------
    name : str
    path : str
        The file it was loaded from.
    plant : RobotParams
        True parameters (simulator only).
    nominal : RobotParams
        Parameters controllers are given.
    constraint : ConstraintParams
    task : TaskParams
    initial : InitialState
    simulation : SimulationParams
    controller : ControllerParams
    raw : dict
        The parsed YAML, for fingerprints and derived files.
    """

    name: str
    path: str
    plant: RobotParams
    nominal: RobotParams
    constraint: ConstraintParams
    task: TaskParams
    initial: InitialState
    simulation: SimulationParams
    controller: ControllerParams
    raw: dict[str, Any] = field(repr=False, compare=False, default_factory=dict)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.plant.names

    def controller_view(self) -> Config:
        """What a joint module may know: this configuration with the plant replaced by the
        nominal parameters (which never carry the plant-only drive effects) and the ``plant``
        section of ``raw`` removed. Two configurations that differ only in what the
        controllers are not told give equal views."""
        raw = {k: v for k, v in self.raw.items() if k not in ("plant", "nominal")}
        raw["nominal"] = "<nominal parameters only>"
        return replace(self, plant=self.nominal, raw=raw)

    def fingerprint(self, *sections: str) -> str:
        """SHA-256 (hex, 16 chars) of the named top-level sections (all when none)."""
        keys = sections or tuple(sorted(self.raw))
        payload = {k: self.raw.get(k) for k in keys}
        text = json.dumps(payload, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def save(self, path: str | Path) -> Config:
        """Write the configuration as YAML to ``path``; the Config loaded back from there.

        Other processes load configurations by path: a modified Config (``with_overrides``)
        must be saved before it is handed to a node in another process.
        """
        p = Path(path)
        p.write_text(yaml.safe_dump(self.raw, sort_keys=False))
        return load_config(p)

    def with_overrides(self, overrides: Mapping[str, Any]) -> Config:
        """A new validated Config with ``overrides`` deep-merged into the raw YAML."""
        raw = copy.deepcopy(self.raw)
        _deep_merge(raw, overrides)
        return parse_config(raw, self.path)


def _deep_merge(base: dict[str, Any], extra: Mapping[str, Any]) -> None:
    for k, v in extra.items():
        if isinstance(v, Mapping) and isinstance(base.get(k), dict):
            _deep_merge(base[k], v)
        else:
            base[k] = copy.deepcopy(v)

def load_config(path: str | Path) -> Config:
    """Load and validate a configuration file.

    Raises
    ------
    ConfigError
        One line naming the file, the key and the problem.
    """
    p = Path(path)
    file = str(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(file, "", "no such file") from None
    except OSError as exc:
        raise ConfigError(file, "", f"cannot read: {exc.strerror}") from None
    try:
        data = read_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "?"
        raise ConfigError(file, "", f"invalid YAML at {where}") from None
    return parse_config(data, file)




def parse_config(data: Any, file: str = "<config>") -> Config:
    """Validate already-parsed YAML ``data`` (see :func:`load_config`)."""
    top = _mapping(data, file, "")
    for key in _REQUIRED_TOP:
        if key not in top:
            raise ConfigError(file, key, "is required")
    for key in top:
        if key not in TOP_KEYS:
            raise ConfigError(file, str(key), "unknown key")
    name = top["name"]
    if not isinstance(name, str) or not name:
        raise ConfigError(file, "name", f"must be a non-empty string, got {kind(name)}")
    plant = _robot(top["plant"], file, "plant")
    nominal = _nominal(top["plant"], top.get("nominal") or {}, file)
    constraint = parse_constraint(Node(top["constraint"], "constraint", file), plant)
    task = _task(top["task"], plant, file)
    initial = _initial(top["initial_state"], plant, file)
    simulation = _simulation(top.get("simulation", {}), file)
    controller = _controller(top.get("controller", {}), file)
    nyquist = 0.5 / simulation.control_period
    for section, key in (("velocity_observer", "link_bandwidth"),
                         ("velocity_observer", "motor_bandwidth"),
                         ("estimator", "hysteresis_tracker_hz"),
                         ("estimator", "held_tracker_hz"),
                         ("estimator", "baseline_filter_hz")):
        bw = getattr(getattr(controller, section), key)
        if bw >= nyquist:
            raise ConfigError(file, f"controller.{section}.{key}",
                              f"must be below the Nyquist frequency of the control period "
                              f"({nyquist:g} Hz for simulation.control_period "
                              f"{simulation.control_period:g} s), got {bw:g} Hz")
    blend = controller.estimator.balance_blend_hz
    if blend > 0.2 * nyquist:
        raise ConfigError(file, "controller.estimator.balance_blend_hz",
                          f"must be at most a tenth of the control rate ({0.2 * nyquist:g} Hz "
                          f"for simulation.control_period {simulation.control_period:g} s), "
                          f"got {blend:g} Hz")
    if plant.modules[0].mounting != "serial":
        raise ConfigError(file, "plant.modules[0].mounting",
                          "the first module is on the base: use serial")
    return Config(name=name, path=file, plant=plant, nominal=nominal, constraint=constraint,
                  task=task, initial=initial, simulation=simulation, controller=controller,
                  raw=copy.deepcopy(dict(top)))


def _mapping(data: Any, file: str, key: str) -> Mapping[str, Any]:
    if not isinstance(data, Mapping):
        raise ConfigError(file, key or "<top>", f"must be a mapping, got {kind(data)}")
    return data


def _robot(data: Any, file: str, key: str) -> RobotParams:
    robot = validate(adapter(RobotParams), data, file, key)
    seen: set[str] = set()
    for i, mod in enumerate(robot.modules):
        where = f"{key}.modules[{i}]"
        if mod.name in seen:
            raise ConfigError(file, f"{where}.name", f"duplicate module name {mod.name!r}")
        seen.add(mod.name)
        _check_transmission(mod.transmission, file, f"{where}.transmission")
        if key == "plant":
            for name in ("kinematic_error", "hysteresis", "load_friction"):
                if name in _raw_harmonic_drive(data, i):
                    raise ConfigError(file, f"{where}.harmonic_drive.{name}",
                                      f"is what a controller is told (nominal); the simulated "
                                      f"drive's own goes under {where}.transmission")
    return robot


def _raw_harmonic_drive(data: Any, i: int) -> Mapping[str, Any]:
    try:
        hd = data["modules"][i]["harmonic_drive"]
    except (KeyError, IndexError, TypeError):
        return {}
    return hd if isinstance(hd, Mapping) else {}


def _check_transmission(t: TransmissionParams, file: str, key: str) -> None:
    if t.compliance == "catalog" and t.catalog is None:
        raise ConfigError(file, f"{key}.catalog", "is required")
    if t.catalog is not None and not t.catalog.T2 > t.catalog.T1:
        raise ConfigError(file, f"{key}.catalog.T2",
                          f"must be > T1 = {t.catalog.T1:g}, got {t.catalog.T2:g}")


def _nominal(plant: Mapping[str, Any], nominal: Any, file: str) -> RobotParams:
    """Nominal parameters: the plant's, with per-module overrides ``nominal.<joint>.<key>``."""
    over_all = _mapping(nominal, file, "nominal")
    raw = copy.deepcopy(dict(plant))
    names = [m.get("name") if isinstance(m, Mapping) else None for m in raw["modules"]]
    for joint, over in over_all.items():
        if joint == "gravity":
            raw["gravity"] = over
            continue
        over = _mapping(over, file, f"nominal.{joint}")
        if joint not in names:
            raise ConfigError(file, f"nominal.{joint}",
                              f"unknown joint; known: {', '.join(map(str, names))}")
        for key in ("name", "mounting"):
            if key in over:
                raise ConfigError(file, f"nominal.{joint}.{key}",
                                  "cannot be overridden in nominal")
        if "transmission" in over:
            raise ConfigError(file, f"nominal.{joint}.transmission",
                              "is plant only: the controllers are told the paper's drive law "
                              "(harmonic_drive) only")
        i = names.index(joint)
        merged = copy.deepcopy(dict(raw["modules"][i]))
        _deep_merge(merged, over)
        raw["modules"][i] = merged
    # What a controller is told never includes the plant-only drive effects.
    for m in raw["modules"]:
        if isinstance(m, dict):
            m.pop("transmission", None)
    # Re-validate with the nominal key path so that errors point at the override.
    try:
        return _robot(raw, file, "nominal")
    except ConfigError as exc:
        raise ConfigError(file, exc.key.replace("nominal.modules", "nominal(merged).modules"),
                          exc.problem) from None


def _signal(data: Any, file: str, key: str, allow_on_constraint: bool) -> Signal:
    kinds = ("sinusoid", "constant", "on_constraint") if allow_on_constraint else (
        "sinusoid", "constant")
    n = _mapping(data, file, key)
    kind_ = n.get("type")
    if "type" not in n:
        raise ConfigError(file, f"{key}.type", "is required")
    if not isinstance(kind_, str) or not kind_:
        raise ConfigError(file, f"{key}.type", f"must be a non-empty string, got {kind(kind_)}")
    if kind_ not in kinds:
        raise ConfigError(file, f"{key}.type", f"must be one of {', '.join(kinds)}; "
                                               f"got {kind_!r}")
    if kind_ == "constant":
        c = validate(adapter(ConstantSignal), n, file, key)
        return Signal(type="constant", offset=c.value)
    if kind_ == "on_constraint":
        validate(adapter(OnConstraintSignal), n, file, key)
        return Signal(type="on_constraint")
    return validate(adapter(Signal), n, file, key)


def _unknown_joint(file: str, key: str, robot: RobotParams) -> ConfigError:
    return ConfigError(file, key, f"unknown joint; known: {', '.join(robot.names)}")


def _task(data: Any, robot: RobotParams, file: str) -> TaskParams:
    section = validate(adapter(TaskSection), data, file, "task")
    refs: dict[str, Signal] = {}
    where = "task.references"
    for joint, value in section.references.items():
        if joint not in robot.names:
            raise _unknown_joint(file, f"{where}.{joint}", robot)
        refs[joint] = _signal(value, file, f"{where}.{joint}", allow_on_constraint=True)
    for joint in robot.names:
        if joint not in refs:
            raise ConfigError(file, f"{where}.{joint}",
                              "is required (every module needs a reference)")
    on = [j for j, s in refs.items() if s.type == "on_constraint"]
    if len(on) > 1:
        raise ConfigError(file, f"{where}.{on[0]}", "at most one module may use on_constraint")
    force = _signal(section.force, file, "task.force", allow_on_constraint=False)
    return TaskParams(references=refs, force=force, smooth_start=section.smooth_start)


def _initial(data: Any, robot: RobotParams, file: str) -> InitialState:
    state = validate(adapter(InitialState), data, file, "initial_state")
    for key, values in (("q", state.q), ("qdot", state.qdot)):
        for joint in values:
            if joint not in robot.names:
                raise _unknown_joint(file, f"initial_state.{key}.{joint}", robot)
    for joint in robot.names:
        if joint not in state.q:
            raise ConfigError(file, f"initial_state.q.{joint}", "is required")
    return InitialState(q={j: state.q[j] for j in robot.names},
                        qdot={j: state.qdot.get(j, 0.0) for j in robot.names})


def _simulation(data: Any, file: str) -> SimulationParams:
    sim = validate(adapter(SimulationParams), data, file, "simulation")
    ratio = sim.control_period / sim.physics_dt
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(file, "simulation.control_period",
                          f"must be a whole multiple of physics_dt ({sim.physics_dt:g} s), "
                          f"got {sim.control_period:g} s")
    return sim


def _controller(data: Any, file: str) -> ControllerParams:
    if isinstance(data, Mapping) and "rate_hz" in data:
        raise ConfigError(file, "controller.rate_hz", "was removed: the control rate is "
                                                      "1 / simulation.control_period")
    c = validate(adapter(ControllerSection), data, file, "controller")
    s = c.synthesis
    if s.disc_radius >= s.disc_center:
        raise ConfigError(file, "controller.synthesis.disc_radius",
                          "must be < disc_center so the disc lies in the left half plane")
    r = c.rbf
    scalars = {f.name: getattr(r, f.name) for f in fields(RbfParams)
               if f.name not in ("f", "g", "h")}
    key = "controller.rbf"
    rbf = RbfParams(f=_rbf_net(r.f, 2, r.neurons, file, f"{key}.f"),
                    g=_rbf_net(r.g, 1, r.neurons, file, f"{key}.g"),
                    h=_rbf_net(r.h, 3, r.neurons, file, f"{key}.h"), **scalars)
    rest = {f.name: getattr(c, f.name) for f in fields(ControllerParams) if f.name != "rbf"}
    return ControllerParams(rbf=rbf, **rest)


def _rbf_net(sec: RbfNetSection, dim: int, neurons: int, file: str, key: str) -> RbfNetParams:
    if sec.centers is None:      # placed by each module from the task (hdforce.rbf_centers)
        return RbfNetParams(centers=(), width=sec.width, rate=sec.rate)
    if len(sec.centers) != neurons:
        raise ConfigError(file, f"{key}.centers", f"must be a list of {neurons} centers")
    rows = []
    for i, c in enumerate(sec.centers):
        row = [c] if isinstance(c, (int, float)) and not isinstance(c, bool) and dim == 1 \
            else c
        if not isinstance(row, Sequence) or isinstance(row, str) or len(row) != dim:
            raise ConfigError(file, f"{key}.centers[{i}]", f"must be a list of {dim} numbers")
        rows.append(tuple(number(v, file, f"{key}.centers[{i}][{j}]")
                          for j, v in enumerate(row)))
    return RbfNetParams(centers=tuple(rows), width=sec.width, rate=sec.rate)

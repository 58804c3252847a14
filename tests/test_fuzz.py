"""Property-based fuzzing (hypothesis) of everything that reads outside input.

* random sensor_msgs/JointState messages into the joint module's and the bridge's message
  handling (with and without a link key): never an exception, and every message is accounted
  for: rejected and counted, or taken (stored as a half sample, answered, or applied);
* random YAML (random text, and the real configuration with random values put at random
  places) into the configuration loader: a Config or one ConfigError line, nothing else;
* random truncations and byte flips of a run's bag into ``hdforce bag info``, ``bag repair``
  and ``report``: exit 0, or exit 2 with one line on stderr (exit 1 would be an uncaught
  exception turned into a "runtime failure").
"""

from __future__ import annotations

import contextlib
import io
import math
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hdforce.baseline import FreeSpaceBaseline
from hdforce.config import load_config
from hdforce.errors import HdforceError

CONFIG = "config/config_a.yaml"
KEY = bytes(range(32))

# derandomize: CI runs the same examples every time (a failure reproduces; a random draw
# found that `hdforce report` exited 1 on a byte-flipped message, fixed in bag_cmd).
FUZZ = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
names = st.lists(st.sampled_from(["joint1", "joint2", "", "intruder", "jöint1", "j" * 300]),
                 max_size=3)
small_stamps = st.sampled_from([0, 1, 999_999, 1_000_000, 2_000_000, 10**12])


@st.composite
def joint_states(draw: Any) -> Any:
    from sensor_msgs.msg import JointState

    from hdforce.ros_common import set_stamp

    msg = JointState()
    if draw(st.booleans()):
        ns = draw(small_stamps)
        set_stamp(msg.header.stamp, ns)
    else:
        msg.header.stamp.sec = draw(st.integers(-2**31, 2**31 - 1))
        msg.header.stamp.nanosec = draw(st.integers(0, 2**32 - 1))
    msg.header.frame_id = draw(st.one_of(st.text(max_size=40),
                                         st.text("0123456789abcdef", min_size=32,
                                                 max_size=32)))
    msg.name = draw(names)
    msg.position = draw(st.lists(st.one_of(floats, st.just(1.0)), max_size=3))
    msg.velocity = draw(st.lists(floats, max_size=3))
    msg.effort = draw(st.lists(st.one_of(floats, st.floats(-5, 5)), max_size=3))
    return msg


@pytest.fixture(scope="module")
def context() -> Iterator[Any]:
    import rclpy
    from rclpy.context import Context

    from hdforce.ros_common import ensure_local_discovery

    ensure_local_discovery()
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.fixture(scope="module")
def key_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from hdforce.link_auth import write_key_file

    return write_key_file(KEY, tmp_path_factory.mktemp("key") / "link.key")


def module_node(ctx: Any, tmp: Path, key_file: Path | None) -> Any:
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter

    from hdforce.nodes.joint_module import JointModuleNode

    cfg = load_config(CONFIG)
    t = np.linspace(0.0, 30.0, 31)
    b = FreeSpaceBaseline.from_samples(t, np.zeros((31, 2)), list(cfg.joint_names), "test")
    bpath = tmp / f"baseline{uuid.uuid4().hex[:6]}.npz"
    b.save(bpath)
    node = JointModuleNode("joint1", CONFIG, baseline_file=str(bpath),
                           node_name=f"joint1_fuzz_{uuid.uuid4().hex[:8]}", context=ctx,
                           parameter_overrides=[Parameter("link_key_file", value=str(
                               key_file or ""))])
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    node.trigger_activate()
    return node


def _module_state(node: Any) -> tuple[Any, ...]:
    c = node.counters
    return (c.non_finite, c.backwards, c.missing_partner, c.wrong_joint, c.repeated,
            c.law_errors, c.unauthenticated, node.answered, id(node._motor), id(node._link))


@pytest.mark.parametrize("keyed", [False, True], ids=["open", "link_key"])
def test_fuzz_joint_module_message_handling(context: Any, key_file: Path, tmp_path: Path,
                                            keyed: bool) -> None:
    node = module_node(context, tmp_path, key_file if keyed else None)

    @FUZZ
    @given(msg=joint_states(), motor=st.booleans())
    def check(msg: Any, motor: bool) -> None:
        before = _module_state(node)
        unauth = node.counters.unauthenticated
        node._on_half(msg, motor)        # the subscription callback's body, minus the drain
        after = _module_state(node)
        assert after != before, "a message was neither taken nor counted"
        if keyed:   # a random tag never verifies: every message is counted as unauthenticated
            assert node.counters.unauthenticated == unauth + 1

    try:
        check()
    finally:
        node.destroy_node()


@pytest.mark.parametrize("keyed", [False, True], ids=["open", "link_key"])
def test_fuzz_bridge_command_handling(context: Any, key_file: Path, keyed: bool) -> None:
    from hdforce_sim.bridge_node import REJECT_REASONS, SimBridgeNode

    from hdforce.link_auth import LinkAuth

    cfg = load_config(CONFIG)
    counted = ("commands_accepted", "duplicates", "ignored_braked",
               *(f"rejected_{r}" for r in REJECT_REASONS))
    auth = LinkAuth(KEY)
    bridge = SimBridgeNode(cfg, context=context, node_name=f"fuzz_bridge_{keyed:d}",
                           link_key_file=str(key_file) if keyed else "")

    from sensor_msgs.msg import JointState

    # The accepting path is always reached (explicit examples run first): both modules'
    # well-formed, signed answers to the first sample. Which random draws reach it varies:
    # a full-suite CI run drew none (commands_accepted 0) where an isolated run drew some.
    @FUZZ
    @example(msg=JointState(), joint=0, sign=True, wellformed=True, effort=0.5, stamp=0)
    @example(msg=JointState(), joint=1, sign=True, wellformed=True, effort=-0.5, stamp=0)
    @given(msg=joint_states(), joint=st.integers(0, 1), sign=st.booleans(),
           wellformed=st.booleans(), effort=st.floats(-1e3, 1e3), stamp=small_stamps)
    def check(msg: Any, joint: int, sign: bool, wellformed: bool, effort: float,
              stamp: int) -> None:
        from hdforce.ros_common import set_stamp

        if wellformed:   # so that the accepting paths are reached too
            msg.name = [bridge.names[joint]]
            msg.effort = [effort]
            set_stamp(msg.header.stamp, stamp)
        if sign:
            auth.sign(msg, f"/{bridge.names[joint]}/effort_command")
        before = sum(bridge.counters[k] for k in counted)
        unauth = bridge.counters["rejected_unauthenticated"]
        bridge._on_command(joint, msg)
        after = sum(bridge.counters[k] for k in counted)
        assert after == before + 1 or bridge.finished
        if keyed and not sign:
            assert bridge.counters["rejected_unauthenticated"] == unauth + 1

    try:
        check()
        assert bridge.counters["commands_accepted"] > 0
        assert (bridge.counters["rejected_unauthenticated"] > 0) == keyed
    finally:
        bridge.destroy_node()


# ---------------------------------------------------------------------------------------------
# Configuration loader

yaml_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), floats,
                         st.text(max_size=12))
yaml_values = st.recursive(yaml_scalars, lambda c: st.one_of(
    st.lists(c, max_size=3), st.dictionaries(st.text(max_size=8), c, max_size=3)), max_leaves=6)


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


def _load_or_config_error(path: Path) -> None:
    try:
        load_config(path)
    except HdforceError as exc:
        text = str(exc)
        assert text and "\n" not in text.strip(), text
        assert str(path) in text or path.name in text, text


@FUZZ
@given(text=st.text(max_size=300))
def test_fuzz_config_loader_random_text(tmp_path: Path, text: str) -> None:
    path = tmp_path / "random.yaml"
    path.write_bytes(text.encode("utf-8", "surrogatepass"))
    _load_or_config_error(path)


RAW = yaml.safe_load(Path(CONFIG).read_text())
PATHS = _paths(RAW)[1:]


@settings(FUZZ, max_examples=60)
@given(where=st.sampled_from(PATHS), value=yaml_values, delete=st.booleans())
def test_fuzz_config_loader_random_values(tmp_path: Path, where: tuple[Any, ...], value: Any,
                                          delete: bool) -> None:
    import copy

    raw = copy.deepcopy(RAW)
    parent = raw
    for k in where[:-1]:
        parent = parent[k]
    if delete and isinstance(parent, dict):
        del parent[where[-1]]
    else:
        parent[where[-1]] = value
    path = tmp_path / "mutated.yaml"
    path.write_text(yaml.safe_dump(raw, allow_unicode=True))
    _load_or_config_error(path)


# ---------------------------------------------------------------------------------------------
# Bags


@pytest.fixture(scope="module")
def run_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small bag shaped like a run's: the configuration in custom_data, ground truth,
    telemetry and /clock for 60 samples."""
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    from hdforce import ros_common as common
    from hdforce.bag import BagWriter
    from hdforce.control_law import ModuleTelemetry
    from hdforce.nodes import run_monitor as rm

    cfg = load_config(CONFIG)
    bag = tmp_path_factory.mktemp("bag") / "bag"
    data = {rm.KEY_CONFIG_PATH: CONFIG, rm.KEY_CONFIG_YAML: Path(CONFIG).read_text(),
            rm.KEY_DURATION: "0.06", rm.KEY_MODE: "lockstep", rm.KEY_FREE_SPACE: "false",
            rm.KEY_IN_PROCESS: "true"}
    fields = ModuleTelemetry.field_names()
    from geometry_msgs.msg import Vector3Stamped

    with BagWriter(bag, "mcap", custom_data=data) as w:
        topics = {"/clock": "rosgraph_msgs/msg/Clock",
                  common.JOINT_TRUTH_TOPIC: "sensor_msgs/msg/JointState",
                  common.CONSTRAINT_FORCE_TOPIC: "geometry_msgs/msg/Vector3Stamped",
                  **{f"/{j}/telemetry": "sensor_msgs/msg/JointState" for j in cfg.joint_names}}
        for t, ty in topics.items():
            w.add_topic(t, ty)
        for k in range(60):
            ns = k * 1_000_000
            c = Clock()
            common.set_stamp(c.clock, ns)
            w.write("/clock", serialize_message(c), ns)
            w.write(common.JOINT_TRUTH_TOPIC, serialize_message(common.joint_state(
                ns, cfg.joint_names, [1.0, 1.0], [0.0, 0.0], [0.5, 0.25])), ns)
            f = Vector3Stamped()
            common.set_stamp(f.header.stamp, ns)
            f.vector.x = math.sin(k * 1e-3) * 10.0
            w.write(common.CONSTRAINT_FORCE_TOPIC, serialize_message(f), ns)
            for j in cfg.joint_names:
                w.write(f"/{j}/telemetry", serialize_message(common.joint_state(
                    ns, fields, [0.1] * len(fields))), ns)
    return bag


def _cli(args: list[str]) -> tuple[int, str]:
    from hdforce.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(args)
    return code, err.getvalue()


@pytest.mark.parametrize("commands", [
    pytest.param((("bag", "info"), ("bag", "repair")), id="info_repair"),
    pytest.param((("bag", "repair"), ("report",)), id="repair_report")])
def test_fuzz_bag_truncations_and_byte_flips(run_bag: Path, tmp_path_factory: Any,
                                             commands: tuple[tuple[str, ...], ...]) -> None:
    # report draws the figures (seconds per example): fewer examples there
    examples = 6 if ("report",) in commands else 15

    @settings(max_examples=examples, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.function_scoped_fixture,
                                     HealthCheck.too_slow])
    @given(data=st.data())
    def check(data: Any) -> None:
        corrupt_and_run(run_bag, tmp_path_factory.mktemp("corrupt"), data, commands)

    check()


def corrupt_and_run(run_bag: Path, work: Path, data: Any,
                    commands: tuple[tuple[str, ...], ...]) -> None:
    bag = work / "bag"
    shutil.copytree(run_bag, bag)
    target = data.draw(st.sampled_from(sorted(p.name for p in bag.iterdir())), label="file")
    path = bag / target
    raw = bytearray(path.read_bytes())
    if data.draw(st.booleans(), label="truncate") and raw:
        raw = raw[:data.draw(st.integers(0, len(raw) - 1), label="cut")]
    else:
        for _ in range(data.draw(st.integers(1, 8), label="flips")):
            if raw:
                i = data.draw(st.integers(0, len(raw) - 1), label="at")
                raw[i] ^= data.draw(st.integers(1, 255), label="xor")
    path.write_bytes(bytes(raw))
    for cmd in commands:
        args = [*cmd, str(bag)] + (["--out", str(work / "report")] if cmd == ("report",)
                                   else [])
        code, err = _cli(args)
        assert code in (0, 2), (args, code, err)
        assert len(err.strip().splitlines()) <= 1, (args, err)
        if code == 2:
            assert err.startswith("hdforce: error:"), err

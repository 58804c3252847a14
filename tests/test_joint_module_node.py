"""Tier 2: the joint-module lifecycle node in-process, with a private rclpy Context.

A fake bridge (publishers on the module's encoder topics, a subscription to its command topic)
drives the node; every rejection case is checked, and the node's graph footprint is its own two
encoder topics.
"""

from __future__ import annotations

import copy
import math
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hdforce.baseline import FreeSpaceBaseline
from hdforce.config import load_config

CONFIG = "config/config_a.yaml"


@pytest.fixture
def baseline_file(tmp_path: Path) -> Path:
    cfg = load_config(CONFIG)
    t = np.linspace(0.0, 30.0, 31)
    b = FreeSpaceBaseline.from_samples(t, np.zeros((31, 2)), list(cfg.joint_names), "test")
    path = tmp_path / "baseline.npz"
    b.save(path)
    return path


class FakeBridge:
    """Publishes encoder pairs of one joint and collects the commands."""

    def __init__(self, ctx: Any, joint: str) -> None:
        from rclpy.node import Node
        from sensor_msgs.msg import JointState

        from hdforce import ros_common as common

        self.node = Node("fake_bridge", context=ctx)
        self.joint = joint
        self.motor = self.node.create_publisher(JointState, common.motor_encoder_topic(joint),
                                                common.CONTROL_QOS)
        self.link = self.node.create_publisher(JointState, common.link_encoder_topic(joint),
                                               common.CONTROL_QOS)
        self.commands: list[tuple[int, float]] = []
        self.node.create_subscription(JointState, common.effort_command_topic(joint),
                                      self._on_cmd, common.CONTROL_QOS)

    def _on_cmd(self, msg: Any) -> None:
        from hdforce import ros_common as common

        self.commands.append((common.stamp_ns(msg), float(msg.effort[0])))

    def send(self, ns: int, motor: float, link: float, *, motor_vel: float = 0.0,
             link_vel: float = 0.0, name: str | None = None, only: str = "") -> None:
        from hdforce import ros_common as common

        if only != "link":
            m = common.encoder_message(ns, self.joint, motor, motor_vel)
            if name is not None:
                m.name = [name]
            self.motor.publish(m)
        if only != "motor":
            lk = common.encoder_message(ns, self.joint, link, link_vel)
            if name is not None:
                lk.name = [name]
            self.link.publish(lk)


def _setup(ros_context: Any, baseline_file: Path, joint: str = "joint1", config: str = CONFIG,
           **kwargs: Any) -> tuple[Any, FakeBridge, Any]:
    from conftest import make_executor, spin_until
    from rclpy.lifecycle import TransitionCallbackReturn

    from hdforce.nodes.joint_module import JointModuleNode

    # A unique node name: graph queries by name must not see another test's node.
    node = JointModuleNode(joint, config, baseline_file=str(baseline_file),
                           node_name=f"{joint}_module_{uuid.uuid4().hex[:8]}",
                           context=ros_context, **kwargs)
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    node.trigger_activate()
    bridge = FakeBridge(ros_context, joint)
    ex = make_executor(ros_context, [node, bridge.node])
    # wait for discovery both ways
    assert spin_until(ex, lambda: bridge.motor.get_subscription_count() > 0
                      and bridge.node.count_publishers(f"/{joint}/effort_command") > 0, 10.0)
    return node, bridge, ex


N = 100.0  # gear ratio of config a


def test_answers_each_sample_with_its_stamp(ros_context: Any, baseline_file: Path) -> None:
    from conftest import spin_until

    node, bridge, ex = _setup(ros_context, baseline_file)
    for k in range(5):
        bridge.send(k * 1_000_000, N * 1.0 + 0.01, 1.0)
        assert spin_until(ex, lambda k=k: len(bridge.commands) > k, 5.0)
    assert [ns for ns, _ in bridge.commands] == [k * 1_000_000 for k in range(5)]
    assert all(math.isfinite(v) for _, v in bridge.commands)
    assert node.answered == 5
    node.destroy_node()
    bridge.node.destroy_node()


def test_repeated_stamp_gets_the_same_answer_without_a_new_step(ros_context: Any,
                                                               baseline_file: Path) -> None:
    from conftest import spin_until

    node, bridge, ex = _setup(ros_context, baseline_file)
    bridge.send(0, N + 0.01, 1.0)
    assert spin_until(ex, lambda: len(bridge.commands) == 1, 5.0)
    steps = node.law.steps
    bridge.send(0, N + 0.01, 1.0)
    assert spin_until(ex, lambda: len(bridge.commands) == 2, 5.0)
    assert bridge.commands[0] == bridge.commands[1]
    assert node.law.steps == steps
    assert node.counters.repeated >= 1
    node.destroy_node()
    bridge.node.destroy_node()


def test_rejections_keep_the_last_safe_state(ros_context: Any, baseline_file: Path) -> None:
    from conftest import spin_until

    node, bridge, ex = _setup(ros_context, baseline_file)
    bridge.send(1_000_000, N + 0.01, 1.0)
    assert spin_until(ex, lambda: len(bridge.commands) == 1, 5.0)
    first = bridge.commands[0][1]
    steps = node.law.steps
    # NaN: rejected, answered with the last motor torque, law untouched
    bridge.send(2_000_000, math.nan, 1.0)
    assert spin_until(ex, lambda: len(bridge.commands) == 2, 5.0)
    assert bridge.commands[1] == (2_000_000, first)
    assert node.counters.non_finite == 1
    assert node.law.steps == steps
    # stamp going backwards: rejected, no answer
    bridge.send(500_000, N + 0.01, 1.0)
    assert spin_until(ex, lambda: node.counters.backwards == 1, 5.0)
    # wrong joint name on the topic: rejected
    bridge.send(3_000_000, N + 0.01, 1.0, name="joint7")
    assert spin_until(ex, lambda: node.counters.wrong_joint >= 2, 5.0)
    # a half whose partner never comes, then a complete newer sample
    bridge.send(4_000_000, N + 0.01, 1.0, only="motor")
    spin_until(ex, lambda: False, 0.2)
    bridge.send(5_000_000, N + 0.01, 1.0)
    assert spin_until(ex, lambda: any(ns == 5_000_000 for ns, _ in bridge.commands), 5.0)
    assert node.counters.missing_partner == 1
    assert node.law.steps == steps + 1
    node.destroy_node()
    bridge.node.destroy_node()


def test_bytes_that_are_no_joint_state_are_rejected(ros_context: Any,
                                                   baseline_file: Path) -> None:
    """The encoder subscriptions are raw (hdforce.wire): junk on the topic is counted as
    malformed and touches nothing; the next real sample is answered."""
    from conftest import spin_until

    node, bridge, ex = _setup(ros_context, baseline_file)
    bridge.send(1_000_000, N + 0.01, 1.0)
    assert spin_until(ex, lambda: len(bridge.commands) == 1, 5.0)
    steps = node.law.steps
    bridge.motor.publish(b"\x00\x01\x00\x00\x01\x02")        # raw bytes, not a JointState
    assert spin_until(ex, lambda: node.counters.malformed == 1, 5.0)
    assert node.law.steps == steps and len(bridge.commands) == 1
    bridge.send(2_000_000, N + 0.01, 1.0)
    assert spin_until(ex, lambda: len(bridge.commands) == 2, 5.0)
    assert bridge.commands[1][0] == 2_000_000 and node.law.steps == steps + 1
    node.destroy_node()
    bridge.node.destroy_node()


def test_configure_fails_with_one_line_for_unknown_joint(ros_context: Any) -> None:
    from rclpy.lifecycle import TransitionCallbackReturn

    from hdforce.nodes.joint_module import JointModuleNode

    node = JointModuleNode("joint9", CONFIG, context=ros_context)
    assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    assert "unknown joint 'joint9'" in node.last_error
    assert "\n" not in node.last_error
    node.destroy_node()


def test_constrained_run_without_baseline_is_refused(ros_context: Any) -> None:
    from rclpy.lifecycle import TransitionCallbackReturn

    from hdforce.nodes.joint_module import JointModuleNode

    node = JointModuleNode("joint1", CONFIG, context=ros_context)
    assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    assert "baseline_file" in node.last_error
    node.destroy_node()


def test_subscribes_to_its_own_encoders_only(ros_context: Any, baseline_file: Path) -> None:
    node, bridge, _ex = _setup(ros_context, baseline_file)
    topics = {name for name, _ in node.get_subscriber_names_and_types_by_node(
        node.get_name(), node.get_namespace())}
    assert topics <= {"/joint1/motor_encoder", "/joint1/link_encoder", "/parameter_events",
                      "/clock"}
    assert {"/joint1/motor_encoder", "/joint1/link_encoder"} <= topics
    node.destroy_node()
    bridge.node.destroy_node()


def test_console_script_reads_a_params_file(tmp_path: Path) -> None:
    import subprocess
    import sys

    from conftest import ros_env

    params = tmp_path / "params.yaml"
    params.write_text(
        "/**:\n  ros__parameters:\n    joint: joint9\n"
        f"    config: {Path(CONFIG).resolve()}\n")
    proc = subprocess.run(
        [sys.executable, "-m", "hdforce.nodes.joint_module_main", "--ros-args",
         "--params-file", str(params)], env=ros_env(), capture_output=True, text=True,
        timeout=60)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert lines == [lines[0]] and "unknown joint 'joint9'" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_rejoin_follows_the_brake_by_stamp(ros_context: Any, baseline_file: Path) -> None:
    """A lagging module may get the release (stamped r) before its sample r: sample r is
    still answered held (the bridge applies that answer at the release), and the law runs
    from r + 1 on, continuing from the state that answered r."""
    from conftest import make_executor, spin_until
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState

    from hdforce import ros_common as common
    from hdforce.control_law import ModuleSample
    from hdforce.nodes.joint_module import JointModuleNode

    node = JointModuleNode("joint1", CONFIG, baseline_file=str(baseline_file),
                           node_name=f"joint1_module_{uuid.uuid4().hex[:8]}",
                           context=ros_context,
                           parameter_overrides=[Parameter("rejoin", value=True)])
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    node.trigger_activate()
    bridge = FakeBridge(ros_context, "joint1")
    brake = bridge.node.create_publisher(JointState, common.brake_topic("joint1"),
                                         common.LATCHED_QOS)
    ex = make_executor(ros_context, [node, bridge.node])
    try:
        assert spin_until(ex, lambda: bridge.motor.get_subscription_count() > 0
                          and brake.get_subscription_count() > 0
                          and bridge.node.count_publishers("/joint1/effort_command") > 0, 10.0)
        from hdforce.reference import TaskReference

        ms = 1_000_000
        link = float(TaskReference(load_config(CONFIG)).at(0.003).q_d[0])   # on the task
        motor = N * (link + 0.002)      # a loaded spring: the holding torque is not 0
        for k in range(3):              # braked: every sample answered held
            bridge.send(k * ms, motor, link)
            assert spin_until(ex, lambda k=k: len(bridge.commands) > k, 5.0)
        assert node.held_samples == 3
        hold = bridge.commands[-1][1]
        assert abs(hold) > 0.01
        # the release of sample 3 overtakes sample 3
        brake.publish(common.joint_state(3 * ms, ["joint1"], position=[0.0]))
        assert spin_until(ex, lambda: not node._hold, 5.0)
        bridge.send(3 * ms, motor, link)
        assert spin_until(ex, lambda: len(bridge.commands) > 3, 5.0)
        assert node.held_samples == 4 and bridge.commands[3] == (3 * ms, hold)
        # the law's next step continues from the state that answered sample 3
        law_at_3 = copy.deepcopy(node.law)
        bridge.send(4 * ms, motor, link)
        assert spin_until(ex, lambda: len(bridge.commands) > 4, 5.0)
        assert node.held_samples == 4            # the law ran on sample 4
        expected = law_at_3.update(ModuleSample(stamp=0.004, motor_angle=motor,
                                                motor_velocity=0.0, link_angle=link,
                                                link_velocity=0.0), 0.001)
        assert bridge.commands[4] == (4 * ms, expected.motor_torque)
    finally:
        node.destroy_node()
        bridge.node.destroy_node()


def test_the_held_link_logs_its_contact_switches(ros_context: Any, tmp_path: Path) -> None:
    """Config b's joint2, calibrated with a hysteresis element: held still on its reference
    with the constraint torque the baseline asks for, the law is in contact (the held link's
    tracker); moved 2 mrad off, it is not. The node counts and logs both switches."""
    from conftest import spin_until
    from rclpy.parameter import Parameter

    from hdforce.calibration import apply_calibration
    from hdforce.reference import TaskReference

    config_b = "config/config_b.yaml"
    cal = tmp_path / "calibration.yaml"
    cal.write_text("hdforce_calibration: 1\nhysteresis_input: link_tracker\nnominal:\n"
                   "  joint2: {harmonic_drive: {hysteresis: {torque: 0.8, "
                   "stiffness: 5.0e4}}}\n")
    cfg = apply_calibration(load_config(config_b), cal)
    ref = TaskReference(cfg)
    t = np.linspace(0.0, 10.0, 1001)
    # τ_free = τ_d along the task: at zero deflection (τ̂ = 0) τ̂_c = τ_d exactly
    tau_d = np.array([[0.0, float(ref.at(float(x)).tau_d[1])] for x in t])
    bpath = tmp_path / "baseline.npz"
    FreeSpaceBaseline.from_samples(t, tau_d, list(cfg.joint_names), "test").save(bpath)
    node, bridge, ex = _setup(ros_context, bpath, "joint2", config_b, parameter_overrides=[
        Parameter("calibration_file", value=str(cal))])
    q_held = float(ref.at(5.0).q_d[1])
    assert abs(ref.at(3.0).tau_d[1]) > 1.0
    start = 3_000_000_000
    for k in range(10):                                   # held on the surface
        bridge.send(start + k * 1_000_000, N * q_held, q_held)
        assert spin_until(ex, lambda k=k: len(bridge.commands) > k, 5.0)
    assert node.contact_switches == 1 and "contact switches 1 (in contact)" in node.summary()
    for k in range(10, 20):                               # pushed 2 mrad off it
        q = q_held + 2e-3
        bridge.send(start + k * 1_000_000, N * q, q)
        assert spin_until(ex, lambda k=k: len(bridge.commands) > k, 5.0)
    assert node.contact_switches == 2 and node.summary().endswith("contact switches 2")
    node.destroy_node()
    bridge.node.destroy_node()

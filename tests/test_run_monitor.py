"""RunStreams (the run monitor's pure evaluation streams) and RunMonitor's bad-input handling."""

from __future__ import annotations

import math
from typing import Any

import pytest
from rclpy.serialization import serialize_message

from hdforce import ros_common as common
from hdforce.nodes.run_monitor import RunMonitor, RunStreams
from hdforce.wire import WireError


def test_streams_read_the_cdr_that_rclpy_writes() -> None:
    s = RunStreams(("joint1", "joint2"))
    truth = common.joint_state(5_000_000, ["joint1", "joint2"], [0.1, math.pi], [1e-9, -2.5],
                               [3.25, -4.0])
    s.feed(common.JOINT_TRUTH_TOPIC, serialize_message(truth), 1)
    drive = common.joint_state(5_000_000, ["joint1", "joint2"], position=[1e-5, 2e-5],
                               effort=[0.5, 0.25])
    s.feed(common.DRIVE_TRUTH_TOPIC, serialize_message(drive), 2)
    assert s.truth[5_000_000] == ([0.1, math.pi], [3.25, -4.0], [1e-9, -2.5])
    assert s.drive[5_000_000] == [0.5, 0.25]


def test_a_second_simulators_truth_is_counted_and_not_mixed_in() -> None:
    s = RunStreams(("joint1",))
    own = common.joint_state(7_000_000, ["joint1"], [0.1], [0.0], [1.0])
    foreign = common.joint_state(7_000_000, ["joint1"], [2.0], [0.0], [-5.0])
    s.feed(common.JOINT_TRUTH_TOPIC, serialize_message(own), 1)
    s.feed(common.JOINT_TRUTH_TOPIC, serialize_message(foreign), 2)
    assert s.conflicting_samples == 1
    assert s.truth[7_000_000] == ([0.1], [1.0], [0.0])


def test_streams_refuse_bytes_that_are_no_joint_state() -> None:
    s = RunStreams(("joint1",))
    with pytest.raises(WireError):
        s.feed(common.JOINT_TRUTH_TOPIC, b"\x00\x01\x00\x00\x01", 1)
    assert s.truth == {}


def test_monitor_records_but_does_not_evaluate_a_message_that_does_not_decode(
        ros_context: Any) -> None:
    mon = RunMonitor(("joint1",), None, context=ros_context, node_name="monitor_bad_input")
    try:
        mon.on_message(common.JOINT_TRUTH_TOPIC, b"junk", 1)      # no exception escapes
        assert mon.undecodable == 1 and mon.streams.truth == {}
        good = common.joint_state(1_000_000, ["joint1"], [0.5], [0.0], [1.0])
        mon.on_message(common.JOINT_TRUTH_TOPIC, serialize_message(good), 2)
        assert mon.streams.truth[1_000_000] == ([0.5], [1.0], [0.0])
    finally:
        mon.destroy_node()


"""Bag IO without a graph: every project message type round-trips, repair, bad input.

The messages are serialized with rclpy's own serialization and checked against two
independent decoders: rclpy (deserialize_message) and rosbags' Jazzy typestore; the mcap files
are also read with the independent ``mcap`` reader (mcap-ros2-support decoder).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from conftest import ros_env

from hdforce.bag import WRITER_DEPTH, BagReader, BagWriter
from hdforce.bag_repair import repair_bag
from hdforce.errors import BagError


def project_messages() -> list[tuple[str, str, Any]]:
    """One message of every topic type the project publishes, with non-trivial values."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PointStamped, Vector3Stamped, WrenchStamped
    from rosgraph_msgs.msg import Clock

    from hdforce import ros_common as common
    from hdforce.control_law import ModuleTelemetry

    ns = 1_234_567_891
    clock = Clock()
    common.set_stamp(clock.clock, ns)
    enc = common.encoder_message(ns, "joint1", 0.123456789012345, -1.5e-7)
    cmd = common.effort_message(ns, "joint1", -3.25)
    fields = ModuleTelemetry.field_names()
    tele = common.joint_state(ns, fields, position=[float(i) * math.pi for i in
                                                    range(len(fields))])
    truth = common.joint_state(ns, ["joint1", "joint2"], position=[1.0, -0.5],
                               velocity=[0.25, 1e-9], effort=[12.5, -7.75])
    force = Vector3Stamped()
    common.set_stamp(force.header.stamp, ns)
    force.vector.x = 9.87654321
    wrench = WrenchStamped()
    common.set_stamp(wrench.header.stamp, ns)
    wrench.header.frame_id = "world"
    wrench.wrench.force.x, wrench.wrench.force.y = 1.5, -2.5
    point = PointStamped()
    common.set_stamp(point.header.stamp, ns)
    point.point.x, point.point.y = 1.1, 0.7
    status = DiagnosticArray()
    common.set_stamp(status.header.stamp, ns)
    st = DiagnosticStatus(name="sim_bridge", message="ok", hardware_id="sim")
    st.level = DiagnosticStatus.WARN
    st.values = [KeyValue(key="steps", value="2000"), KeyValue(key="late", value="0")]
    status.status = [st]
    return [
        ("/clock", "rosgraph_msgs/msg/Clock", clock),
        ("/joint1/motor_encoder", "sensor_msgs/msg/JointState", enc),
        ("/joint1/effort_command", "sensor_msgs/msg/JointState", cmd),
        ("/joint1/telemetry", "sensor_msgs/msg/JointState", tele),
        ("/sim/joint_truth", "sensor_msgs/msg/JointState", truth),
        ("/sim/constraint_force", "geometry_msgs/msg/Vector3Stamped", force),
        ("/sim/contact_force", "geometry_msgs/msg/WrenchStamped", wrench),
        ("/sim/end_effector", "geometry_msgs/msg/PointStamped", point),
        ("/sim/status", "diagnostic_msgs/msg/DiagnosticArray", status),
    ]


def _same_fields(a: Any, b: Any) -> bool:
    """Field-by-field equality of an rclpy message and one decoded by another library."""
    import numpy as np

    for name in a.get_fields_and_field_types():
        va, vb = getattr(a, name), getattr(b, name)
        if hasattr(va, "get_fields_and_field_types"):
            if not _same_fields(va, vb):
                return False
        elif isinstance(va, (list, tuple)) and va and hasattr(va[0],
                                                             "get_fields_and_field_types"):
            if len(va) != len(vb) or not all(
                    _same_fields(x, y) for x, y in zip(va, vb, strict=True)):
                return False
        elif isinstance(va, (list, tuple)) or hasattr(va, "tolist"):
            if list(np.asarray(va).tolist()) != list(np.asarray(vb).tolist()):
                return False
        elif isinstance(va, bytes) and len(va) == 1:  # rclpy byte/char -> int elsewhere
            if va[0] != vb:
                return False
        elif va != vb:
            return False
    return True


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_every_project_type_round_trips(tmp_path: Path, storage: str) -> None:
    from rclpy.serialization import deserialize_message, serialize_message

    msgs = project_messages()
    bag = tmp_path / "bag"
    with BagWriter(bag, storage, custom_data={"k": "v\nw"}) as w:
        for i, (topic, msgtype, msg) in enumerate(msgs):
            w.add_topic(topic, msgtype)
            w.write(topic, serialize_message(msg), 1000 + i)
    with BagReader(bag) as r:
        assert r.storage == storage
        assert r.custom_data == {"k": "v\nw"}
        assert {t: (i.msgtype, i.count) for t, i in r.topics.items()} == {
            t: (ty, 1) for t, ty, _ in msgs}
        assert r.topics["/clock"].qos[0].depth == WRITER_DEPTH == 1000
        got = list(r.messages())
    assert [(t, ts) for t, ts, _ in got] == [(t, 1000 + i) for i, (t, _, _) in enumerate(msgs)]
    for (topic, _, msg), (_, _, data) in zip(msgs, got, strict=True):
        assert deserialize_message(data, type(msg)) == msg, topic


def test_mcap_bag_reads_with_the_independent_mcap_reader(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rclpy.serialization import serialize_message

    msgs = project_messages()
    bag = tmp_path / "bag"
    with BagWriter(bag, "mcap") as w:
        for i, (topic, msgtype, msg) in enumerate(msgs):
            w.add_topic(topic, msgtype)
            w.write(topic, serialize_message(msg), 1000 + i)
    with open(bag / "bag.mcap", "rb") as f:
        decoded = [(ch.topic, m.log_time, d) for _, ch, m, d in
                   make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    assert [(t, ts) for t, ts, _ in decoded] == [(t, 1000 + i) for i, (t, _, _) in
                                                 enumerate(msgs)]
    for (topic, _, msg), (_, _, d) in zip(msgs, decoded, strict=True):
        assert _same_fields(msg, d), topic


def _write_then_die(bag: Path, storage: str, n_flushed: int, n_pending: int) -> None:
    """A child process writes ``n_flushed`` messages, flushes, writes more, and _exit()s."""
    code = f"""
import os
from rclpy.serialization import serialize_message
from hdforce.bag import BagWriter
from hdforce.ros_common import encoder_message
w = BagWriter({str(bag)!r}, {storage!r}, custom_data={{"run": "x"}}, flush_interval=1e9)
w.add_topic("/joint1/motor_encoder", "sensor_msgs/msg/JointState")
for k in range({n_flushed + n_pending}):
    if k == {n_flushed}:
        w.flush()
    w.write("/joint1/motor_encoder", serialize_message(encoder_message(k, "joint1", k, 0.0)),
            10_000 + k)
os._exit(0)
"""
    subprocess.run([sys.executable, "-c", code], check=True, env=ros_env(), timeout=60)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_repair_keeps_exactly_what_was_flushed(tmp_path: Path, storage: str) -> None:
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    bag = tmp_path / "bag"
    _write_then_die(bag, storage, 300, 50)
    with pytest.raises(BagError, match=r"not closed.*bag repair"):
        BagReader(bag)
    rep = repair_bag(bag)
    assert rep.repaired and rep.messages == 300
    assert rep.damaged is not None and rep.damaged.is_dir()
    with BagReader(bag) as r:
        assert r.custom_data["run"] == "x"
        stamps = [deserialize_message(d, JointState).header.stamp.nanosec
                  for _, _, d in r.messages()]
    assert stamps == list(range(300))
    again = repair_bag(bag)
    assert not again.repaired


def test_repair_cuts_a_truncated_chunk(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    _write_then_die(bag, "mcap", 200, 1)
    file = bag / "bag.mcap"
    # The file ends with the chunk of 200 messages and its message index (one channel);
    # cut the chunk in the middle of its last message.
    index_size = 1 + 8 + 2 + 4 + 16 * 200
    with open(file, "r+b") as f:
        f.truncate(file.stat().st_size - index_size - 30)
    rep = repair_bag(bag)
    assert rep.repaired and rep.messages == 199
    with BagReader(bag) as r:
        assert sum(1 for _ in r.messages()) == 199


def test_repair_of_a_finished_truncated_bag(tmp_path: Path) -> None:
    from rclpy.serialization import serialize_message

    from hdforce.ros_common import encoder_message

    bag = tmp_path / "bag"
    with BagWriter(bag, "mcap", flush_interval=0.0) as w:
        w.add_topic("/joint1/link_encoder", "sensor_msgs/msg/JointState")
        for k in range(100):
            w.write("/joint1/link_encoder", serialize_message(
                encoder_message(k, "joint1", 0.0, 0.0)), 5 + k)
    file = bag / "bag.mcap"
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match="truncated"):
        BagReader(bag)
    rep = repair_bag(bag)
    assert rep.repaired and 0 < rep.messages < 100
    with BagReader(bag) as r:
        assert r.message_count == rep.messages


def _cli(*args: str) -> tuple[int, str, str]:
    proc = subprocess.run([sys.executable, "-m", "hdforce.cli", *args], capture_output=True,
                          text=True, env=ros_env(), timeout=60)
    return proc.returncode, proc.stdout, proc.stderr


def _unknown_type_bag(path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/foo", "foo_msgs/msg/Bar", msgdef="int32 x\n",
                             rihs01="RIHS01_" + "0" * 64)
        w.write(c, 1, b"\x00\x01\x00\x00\x07\x00\x00\x00")


def test_bad_input_is_one_line_and_non_zero(tmp_path: Path) -> None:
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "metadata.yaml").write_text("hello: [world\n")
    text_file = tmp_path / "notes.txt"
    text_file.write_text("not a bag")
    unknown = tmp_path / "unknown"
    _unknown_type_bag(unknown)
    sound = tmp_path / "sound"
    with BagWriter(sound, "mcap") as w:
        w.add_topic("/clock", "rosgraph_msgs/msg/Clock")
    cut = tmp_path / "cut"
    _write_then_die(cut, "mcap", 20, 0)
    cases = [
        (("report", str(tmp_path / "missing"), "--out", str(tmp_path / "o")), "no such bag"),
        (("replay", str(foreign)), "unreadable"),
        (("replay", str(text_file)), "not a rosbag2 bag"),
        (("bag", "info", str(cut)), "bag repair"),
        (("replay", str(unknown), "--delay", "0"), "unknown to the ROS 2 Jazzy typestore"),
        (("replay", str(sound), "--topics", "/nope", "--delay", "0"), "no topic /nope"),
        (("replay", str(sound), "--redrive", "joint9"), "joint 'joint9' is not in the bag"),
        (("report", str(sound), "--out", str(tmp_path / "o")), "holds no configuration"),
        (("record", "--out", str(sound)), "exists already"),
        (("bag", "repair", str(tmp_path / "missing")), "no such bag"),
    ]
    for args, expected in cases:
        rc, out, err = _cli(*args)
        assert rc == 2, (args, rc, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and expected in lines[0], (args, err)
        assert "Traceback" not in err
    with pytest.raises(BagError, match="unknown to the ROS 2 Jazzy typestore"):
        BagWriter(tmp_path / "w", "mcap").add_topic("/foo", "foo_msgs/msg/Bar")
    assert os.path.isdir(tmp_path / "w")


# ---------------------------------------------------------------------------------------------
# The flush adapter over rosbags' private writer state (hdforce.rosbags_flush)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_flush_reaches_the_disk_with_the_pinned_rosbags(tmp_path: Path, storage: str) -> None:
    """Fails when the pinned rosbags changes the internals the flush uses: BagWriter checks
    them at open (BagError naming the attribute), and what a flush wrote is read back here,
    while the bag is still open, by readers that share no code with rosbags."""
    import sqlite3

    from hdforce import rosbags_flush

    bag = tmp_path / "bag"
    w = BagWriter(bag, storage, flush_interval=1e9)
    w.add_topic("/x", "std_msgs/msg/String")
    payloads = [b"\x00\x01\x00\x00" + bytes([k]) * 8 for k in range(5)]
    for k, data in enumerate(payloads):
        w.write("/x", data, 1_000 + k)
    w.flush()
    if storage == "mcap":
        import io

        from mcap.exceptions import EndOfFile
        from mcap.records import Message
        from mcap.stream_reader import StreamReader

        raw = (bag / "bag.mcap").read_bytes()        # no summary or footer yet: a stream
        seen = []
        try:
            for rec in StreamReader(io.BytesIO(raw)).records:
                if isinstance(rec, Message):
                    seen.append(rec.data)
        except EndOfFile:
            pass
        assert seen == payloads
    else:
        conn = sqlite3.connect(bag / "bag.db3")
        try:
            rows = conn.execute("SELECT timestamp, data FROM messages ORDER BY id").fetchall()
        finally:
            conn.close()
        assert rows == [(1_000 + k, d) for k, d in enumerate(payloads)]
    w.close()
    with BagReader(bag) as r:
        assert r.message_count == len(payloads)
    # the check itself names what is missing, in one line
    with pytest.raises(BagError, match=r"has no Writer\.storage \(" + storage):
        rosbags_flush.check_internals(object(), storage, "somewhere")

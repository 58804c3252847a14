"""Recording and replaying through ROS 2: the recorder node, SIGKILL, replay, re-drive, report.

* every topic type of the project goes through real publishers into a :class:`Recorder` and
  comes back identical (rclpy and, independently, rosbags' typestore decode the wire bytes),
  with the publisher's QoS;
* a real ``hdforce record`` process is killed with SIGKILL while a publisher streams numbered
  messages: ``hdforce bag repair`` gives a bag with a gap-free run that holds every message
  published more than one second before the kill, and the independent ``mcap`` reader decodes
  it message for message like rosbags;
* ``replay_bag`` publishes a bag at its pace (optionally driving /clock) into a live subscriber;
* on a short lockstep run of the graph: ``hdforce replay --redrive`` is bit-identical (and
  reports a difference for a perturbed baseline), and ``hdforce report`` equals the run's own
  ``metrics.json``.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import make_executor, ros_env, spin_until
from test_bag_io import _same_fields, project_messages

from hdforce.bag import BagReader, BagWriter
from hdforce.bag_repair import repair_bag


def test_recorder_round_trips_every_project_type(ros_context: Any, tmp_path: Path) -> None:
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message

    from hdforce.bag import typestore
    from hdforce.nodes.recorder import Recorder, message_class
    from hdforce.ros_common import CONTROL_QOS

    msgs = project_messages()
    best_effort = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    pub_node = Node("bag_test_publisher", context=ros_context)
    pubs = {t: pub_node.create_publisher(message_class(ty), t,
                                         best_effort if t == "/sim/end_effector"
                                         else CONTROL_QOS)
            for t, ty, _ in msgs}
    pubs["/extra/point"] = pub_node.create_publisher(message_class(
        "geometry_msgs/msg/PointStamped"), "/extra/point", CONTROL_QOS)
    bag = tmp_path / "bag"
    # Typed topics are subscribed at once; "/extra/point" is found by discovery.
    typed = [(t, ty) for t, ty, _ in msgs if t != "/sim/end_effector"]
    rec = Recorder(bag, "mcap", typed, wanted=["/sim/end_effector", "/extra/point"],
                   context=ros_context)
    # The default of `hdforce record`: every topic discovery shows.
    everything = Recorder(tmp_path / "all", "sqlite3", discover_all=True, context=ros_context,
                          node_name="hdforce_recorder_all")
    ex = make_executor(ros_context, [pub_node, rec, everything])
    try:
        assert spin_until(ex, lambda: not rec.missing and all(
            p.get_subscription_count() >= 2 for p in pubs.values()), 10.0)
        for t, _, m in msgs:
            pubs[t].publish(m)
        extra = msgs[7][2]
        pubs["/extra/point"].publish(extra)
        assert spin_until(ex, lambda: rec.messages >= len(msgs) + 1 and
                          everything.messages >= len(msgs) + 1, 10.0)
    finally:
        rec.close()
        everything.close()
        ex.shutdown()
        rec.destroy_node()
        everything.destroy_node()
        pub_node.destroy_node()
    store = typestore()
    with BagReader(bag) as r:
        assert set(r.topics) == {t for t, _, _ in msgs} | {"/extra/point"}
        be = r.topics["/sim/end_effector"].qos
        # Discovery carries reliability and durability, not history/depth (as in rosbag2).
        assert be and be[0].reliability.name == "BEST_EFFORT"
        assert be[0].durability.name == "VOLATILE"
        assert r.topics["/clock"].qos[0].reliability.name == "RELIABLE"
        got = {t: d for t, _, d in r.messages()}
    with BagReader(tmp_path / "all") as r:
        assert r.storage == "sqlite3"
        assert {t: i.msgtype for t, i in r.topics.items()} == {
            **{t: ty for t, ty, _ in msgs}, "/extra/point": "geometry_msgs/msg/PointStamped"}
        assert {t: d for t, _, d in r.messages()} == got
    for topic, msgtype, msg in [*msgs, ("/extra/point", "geometry_msgs/msg/PointStamped",
                                        extra)]:
        data = got[topic]
        assert deserialize_message(data, type(msg)) == msg, topic
        assert _same_fields(msg, store.deserialize_cdr(data, msgtype)), topic


# ---------------------------------------------------------------------------------------------
# SIGKILL


def _mcap_messages(file: Path) -> list[tuple[str, int, Any]]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(ch.topic, m.log_time, d) for _, ch, m, d in reader.iter_decoded_messages()]


@pytest.mark.parametrize("storage,kill_window", [("mcap", (1.2, 2.2)), ("sqlite3", (1.2, 2.2)),
                                                 ("mcap", (0.0, 0.0))])
def test_sigkilled_recorder_loses_at_most_the_last_second(
        ros_context: Any, tmp_path: Path, storage: str, kill_window: tuple[float, float]
        ) -> None:
    from rclpy.node import Node
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    from hdforce.ros_common import CONTROL_QOS, encoder_message

    bag = tmp_path / "bag"
    topic = "/joint1/motor_encoder"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hdforce.cli", "record", "--out", str(bag), "--storage",
         storage, topic], env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    node = Node("kill_test_publisher", context=ros_context)
    pub = node.create_publisher(JointState, topic, CONTROL_QOS)
    published: list[float] = []
    try:
        ex = make_executor(ros_context, [node])
        assert spin_until(ex, lambda: pub.get_subscription_count() >= 1, 30.0), \
            "the recorder never subscribed"
        ex.shutdown()
        # seeded: the same kill time on every run (per storage and window)
        kill_after = random.Random(f"{storage}{kill_window}").uniform(*kill_window)
        t0 = time.monotonic()
        kill_wall = None
        k = 0
        while True:
            now = time.monotonic()
            if kill_wall is None and now - t0 >= kill_after:
                proc.send_signal(signal.SIGKILL)
                kill_wall = now
            if kill_wall is not None and now - kill_wall > 0.3:
                break
            pub.publish(encoder_message(k, "joint1", float(k), 0.0))
            published.append(time.monotonic())
            k += 1
            time.sleep(0.002)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        assert proc.stdout is not None
        proc.stdout.close()
        node.destroy_node()
    assert proc.returncode == -signal.SIGKILL
    rep = repair_bag(bag)
    assert rep.repaired
    with BagReader(bag) as r:
        assert topic in r.topics
        rows = list(r.messages())
    seqs = [deserialize_message(d, JointState).header.stamp.nanosec for _, _, d in rows]
    assert kill_wall is not None
    # Reliable delivery: a gap-free run of what was published. (A volatile reader may miss
    # the very first samples while it matches the new writer: the run starts within 0.5 s.)
    first = seqs[0] if seqs else 0
    assert seqs == list(range(first, first + len(seqs)))
    assert not seqs or published[first] - published[0] < 0.5
    # The kill lost at most what was published in the last second before it.
    lost = published[first + len(seqs):]
    assert not lost or lost[0] > kill_wall - 1.0, (first, len(seqs), len(published))
    if storage == "mcap":
        independent = _mcap_messages(bag / "bag.mcap")
        assert [(t, ts) for t, ts, _ in independent] == [(t, ts) for t, ts, _ in rows]
        assert [int(m.header.stamp.nanosec) for _, _, m in independent] == seqs
        assert all(list(m.position) == [float(s)]
                   for (_, _, m), s in zip(independent, seqs, strict=True))


# ---------------------------------------------------------------------------------------------
# Replay


def test_replay_publishes_at_the_recorded_pace_with_clock(tmp_path: Path) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.qos import QoSProfile
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from hdforce.nodes.replay import replay_bag
    from hdforce.ros_common import CONTROL_QOS, encoder_message, time_to_ns

    bag = tmp_path / "bag"
    n, step_ns, t0 = 200, 2_000_000, 1_700_000_000_000_000_000
    sent = [serialize_message(encoder_message(k, "joint1", k * 0.5, -k * 0.25))
            for k in range(n)]
    with BagWriter(bag, "mcap") as w:
        w.add_topic("/joint1/link_encoder", "sensor_msgs/msg/JointState")
        for k, data in enumerate(sent):
            w.write("/joint1/link_encoder", data, t0 + k * step_ns)
    # Subscriber and replayer on two contexts; the subscriber spins in a thread.
    sub_ctx, pub_ctx = Context(), Context()
    rclpy.init(context=sub_ctx)
    rclpy.init(context=pub_ctx)
    got: list[bytes] = []
    clocks: list[int] = []
    stop = threading.Event()
    sub_node = Node("replay_test_sub", context=sub_ctx)
    deep = QoSProfile(depth=1000, reliability=CONTROL_QOS.reliability)
    sub_node.create_subscription(JointState, "/joint1/link_encoder", got.append, deep,
                                 raw=True)
    sub_node.create_subscription(Clock, "/clock", lambda m: clocks.append(time_to_ns(m.clock)),
                                 deep)
    ex = make_executor(sub_ctx, [sub_node])

    def spin() -> None:
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.01)

    thread = threading.Thread(target=spin)
    thread.start()
    try:
        with BagReader(bag) as r:
            res = replay_bag(r, rate=2.0, clock=True, context=pub_ctx, startup_delay=1.5)
        deadline = time.monotonic() + 5.0
        while len(got) < n and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        thread.join()
        ex.shutdown()
        sub_node.destroy_node()
        rclpy.shutdown(context=sub_ctx)
        rclpy.shutdown(context=pub_ctx)
    assert res.counts == {"/joint1/link_encoder": n}
    assert got == sent
    assert clocks == [t0 + k * step_ns for k in range(n)]
    # Never ahead of the recorded pace (the span is (n-1) steps, replayed twice as fast).
    assert res.wall_s >= (n - 1) * step_ns / 1e9 / 2.0


# ---------------------------------------------------------------------------------------------
# A real (short, lockstep, in-process) run of the graph


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from hdforce.config import load_config
    from hdforce.run_cmd import execute_run

    root = tmp_path_factory.mktemp("bagrun")
    old = os.environ.get("HDFORCE_CACHE_DIR")
    os.environ["HDFORCE_CACHE_DIR"] = str(root / "cache")
    try:
        execute_run(load_config(Path(__file__).parent.parent / "config" / "config_b.yaml"),
                    1.0, root / "run", in_process=True, progress=False, log=lambda s: None)
    finally:
        if old is None:
            os.environ.pop("HDFORCE_CACHE_DIR", None)
        else:
            os.environ["HDFORCE_CACHE_DIR"] = old
    return root / "run"


def test_report_from_the_bag_equals_the_runs_metrics(lockstep_run: Path, tmp_path: Path
                                                     ) -> None:
    from hdforce.cli import main

    out = tmp_path / "report"
    assert main(["report", str(lockstep_run / "bag"), "--out", str(out)]) == 0
    run = json.loads((lockstep_run / "metrics.json").read_text())
    rep = json.loads((out / "metrics.json").read_text())
    figures = [Path(p).name for p in run.pop("figures")]
    assert [Path(p).name for p in rep.pop("figures")] == figures
    assert figures and all((out / name).stat().st_size > 0 for name in figures)
    assert rep.pop("bag") == run.pop("bag")
    assert rep == run
    assert run["samples_in_window"] > 0 and run["loop"]["cycles"] > 900


def test_redrive_is_bit_identical_and_detects_a_difference(
        lockstep_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import dataclasses

    from hdforce.baseline import FreeSpaceBaseline
    from hdforce.cli import main

    bag = str(lockstep_run / "bag")
    assert main(["replay", bag, "--redrive", "joint1"]) == 0
    out = capsys.readouterr().out
    assert "largest difference: 0 N·m (0 differing, 0 unanswered" in out
    assert "commands compared" in out and " 0 commands compared" not in out
    # The same module with a perturbed free-space baseline must not match.
    with BagReader(bag) as r:
        base = r.custom_data["hdforce.baseline_path"]
    b = FreeSpaceBaseline.load(Path(base))
    shifted = dataclasses.replace(b, torque=b.torque + 0.05)
    path = tmp_path / "shifted.npz"
    shifted.save(path)
    assert main(["replay", bag, "--redrive", "joint1", "--baseline", str(path)]) == 1
    cap = capsys.readouterr()
    line = next(ln for ln in cap.out.splitlines() if ln.startswith("largest difference"))
    assert float(line.split()[2]) > 0
    assert "commands differ" in cap.err

"""Recorder throughput: messages per second recorded without loss at 1 kHz, 6-module robot.

A publisher process stands in for the graph of an N-module robot (default 6): every topic of
the run (per module: motor and link encoders, effort command, telemetry; the ground truth and
``/clock``; ``/sim/status`` at 10 Hz) gets one message per tick, with realistic content and the
tick number in the stamp, at the given rate (default 1 kHz, wall clock). A real ``hdforce record``
process records them; after the publisher stops it is stopped with SIGINT and the bag is read
back. Printed: the publisher's achieved tick rate, messages published, recorded, lost (per
topic when any), and messages per second recorded.

    python scripts/bench_recorder.py [--modules 6] [--rate 1000] [--duration 10]
                                     [--storage mcap|sqlite3] [--depth 1000]

The publishers use the project's QoS (reliable, keep last 1000) unless ``--depth`` is given: a
reliable keep-last writer drops what its reader has not acknowledged when ``depth`` newer
samples follow, so a recorder process starved of CPU for more than ``depth`` periods loses
messages whatever its own queue depth.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

PUBLISHER = r"""
import json, sys, time
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from hdforce.control_law import ModuleTelemetry
from hdforce import ros_common as common
from hdforce.nodes.recorder import message_class, run_topics

names = [f"joint{i + 1}" for i in range(int(sys.argv[1]))]
rate, duration, depth = float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
common.ensure_local_discovery()
ctx = Context(); rclpy.init(context=ctx)
node = Node("bench_graph", context=ctx)
topics = run_topics(names)
from rclpy.qos import QoSProfile
qos = common.CONTROL_QOS if depth == common.CONTROL_QOS.depth else QoSProfile(
    reliability=common.CONTROL_QOS.reliability, history=common.CONTROL_QOS.history,
    depth=depth, durability=common.CONTROL_QOS.durability)
pubs = {t: node.create_publisher(message_class(ty), t, qos,
                                 event_callbacks=common.QUIET_PUBLISHER) for t, ty in topics}
fields = ModuleTelemetry.field_names()
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, Vector3Stamped, WrenchStamped
from rosgraph_msgs.msg import Clock
msgs = {}
for t, ty in topics:
    if t == common.CLOCK_TOPIC:
        msgs[t] = Clock()
    elif ty == "sensor_msgs/msg/JointState":
        j = t.split("/")[1]
        if t.endswith("/telemetry"):
            msgs[t] = common.joint_state(0, fields, position=[0.1] * len(fields))
        elif t.endswith("/effort_command"):
            msgs[t] = common.effort_message(0, j, 0.5)
        elif t.endswith("_encoder"):
            msgs[t] = common.encoder_message(0, j, 0.1, 0.2)
        else:
            msgs[t] = common.joint_state(0, names, position=[0.1] * len(names),
                                         velocity=[0.2] * len(names), effort=[0.3] * len(names))
    elif t == common.STATUS_TOPIC:
        a = DiagnosticArray()
        st = DiagnosticStatus(name="sim_bridge")
        st.values = [KeyValue(key=f"k{i}", value="0") for i in range(16)]
        a.status = [st]
        msgs[t] = a
    else:
        msgs[t] = message_class(ty)()
ex = SingleThreadedExecutor(context=ctx); ex.add_node(node)
deadline = time.monotonic() + 60
while any(p.get_subscription_count() < 1 for p in pubs.values()):
    if time.monotonic() > deadline:
        print(json.dumps({"error": "recorder never subscribed"})); sys.exit(1)
    ex.spin_once(timeout_sec=0.05)
time.sleep(0.5)
counts = {t: 0 for t in pubs}
period = 1.0 / rate
n_ticks = int(duration * rate)
status_every = max(1, int(rate / 10))
t0 = time.monotonic()
behind = 0
for k in range(n_ticks):
    due = t0 + k * period
    now = time.monotonic()
    if due > now:
        time.sleep(due - now)
    elif now - due > period:
        behind += 1
    ns = k * 1_000_000
    for t, m in msgs.items():
        if t == common.STATUS_TOPIC and k % status_every:
            continue
        if t == common.CLOCK_TOPIC:
            common.set_stamp(m.clock, ns)
        else:
            common.set_stamp(m.header.stamp, ns)
        pubs[t].publish(m)
        counts[t] += 1
elapsed = time.monotonic() - t0
time.sleep(1.0)
print(json.dumps({"counts": counts, "elapsed": elapsed, "ticks": n_ticks, "behind": behind}))
node.destroy_node(); rclpy.shutdown(context=ctx)
"""


def main() -> int:
    import json

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--modules", type=int, default=6)
    ap.add_argument("--rate", type=float, default=1000.0, help="ticks per second")
    ap.add_argument("--duration", type=float, default=10.0, help="wall seconds of publishing")
    ap.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    ap.add_argument("--depth", type=int, default=1000,
                    help="publisher history depth (1000: the project's CONTROL_QOS)")
    args = ap.parse_args()

    from hdforce.bag import BagReader
    from hdforce.nodes.recorder import run_topics

    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
    env["PYTHONUNBUFFERED"] = "1"
    names = [f"joint{i + 1}" for i in range(args.modules)]
    topics = [t for t, _ in run_topics(names)]
    with tempfile.TemporaryDirectory(prefix="hdforce-bench-rec-") as tmp:
        bag = Path(tmp) / "bag"
        rec = subprocess.Popen([sys.executable, "-m", "hdforce.cli", "record", "--out",
                                str(bag), "--storage", args.storage, *topics], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            pub = subprocess.run([sys.executable, "-c", PUBLISHER, str(args.modules),
                                  repr(args.rate), repr(args.duration), str(args.depth)],
                                 env=env,
                                 capture_output=True, text=True, timeout=args.duration + 120)
            rec.send_signal(signal.SIGINT)
            out, _ = rec.communicate(timeout=60)
        finally:
            if rec.poll() is None:
                rec.kill()
                rec.wait()
        lines = [ln for ln in pub.stdout.splitlines() if ln.startswith("{")]
        if pub.returncode != 0 or not lines:
            print(f"publisher failed: {pub.stderr.strip()[-500:]}")
            return 1
        info = json.loads(lines[-1])
        if rec.returncode != 0:
            print(f"recorder failed ({rec.returncode}): {out.strip()[-500:]}")
            return 1
        recorded: dict[str, set[int]] = {t: set() for t in topics}
        from rclpy.serialization import deserialize_message

        from hdforce.nodes.recorder import message_class
        from hdforce.ros_common import CLOCK_TOPIC, time_to_ns

        with BagReader(bag) as r:
            for topic, _, data in r.messages():
                msg = deserialize_message(data, message_class(r.topics[topic].msgtype))
                stamp = msg.clock if topic == CLOCK_TOPIC else msg.header.stamp
                recorded[topic].add(time_to_ns(stamp))
            size = sum(f.stat().st_size for f in bag.iterdir())
    published = info["counts"]
    total_pub = sum(published.values())
    total_rec = sum(len(v) for v in recorded.values())
    elapsed = info["elapsed"]
    print(f"{args.modules}-module robot, {len(topics)} topics, {args.storage}, "
          f"{args.duration:g} s at {args.rate:g} Hz, publisher depth {args.depth}")
    print(f"publisher: {info['ticks']} ticks in {elapsed:.2f} s = "
          f"{info['ticks'] / elapsed:.0f} ticks/s ({info['behind']} ticks > 1 period late)")
    print(f"published {total_pub} messages ({total_pub / elapsed:.0f} msg/s)")
    print(f"recorded  {total_rec} distinct messages, lost {total_pub - total_rec} "
          f"({100.0 * (total_pub - total_rec) / max(1, total_pub):.3f} %), bag "
          f"{size / 1e6:.1f} MB")
    for t in topics:
        if len(recorded[t]) != published[t]:
            every = 1 if t != "/sim/status" else max(1, int(args.rate / 10))
            missing = sorted(set(range(0, info["ticks"], every)) -
                             {ns // 1_000_000 for ns in recorded[t]})
            print(f"  {t}: published {published[t]}, recorded {len(recorded[t])}; missing "
                  f"ticks {missing[0]}..{missing[-1]}" if missing else "")
    print(f"throughput: {total_rec / elapsed:.0f} messages/s recorded"
          + (" without loss" if total_rec == total_pub else " (with loss)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``hdforce record``, ``replay``, ``report`` and ``bag``: recording runs and using the bags.

    hdforce record --out BAG [--storage mcap|sqlite3] [--config CONFIG] [--duration S] [TOPIC ...]
    hdforce replay BAG [--rate R] [--topics TOPIC ...] [--clock]
    hdforce replay BAG --redrive JOINT [--config C] [--gains G] [--baseline B]
    hdforce report BAG --out DIR [--window T0 T1] [--config CONFIG]
    hdforce bag repair BAG
    hdforce bag info BAG

``record`` records the named topics, or every topic of the graph (with ``--config``, every topic
of that configuration's run is subscribed before it starts), until Ctrl-C / SIGTERM or
``--duration`` wall seconds. ``replay`` publishes a bag back at its recorded pace; with
``--redrive`` it re-runs one joint module on the recorded encoder stream and exits 1 when its
commands differ from the recorded ones. ``report`` writes the ``metrics.json`` and figures of
``hdforce run`` from a bag alone. ``bag repair`` turns what a killed recorder left into a bag.
Bad input (a missing, truncated or foreign bag, an unknown topic or type) is one line on
stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any

from hdforce.errors import BagError, HdforceError

_RECORD_HELP = "record topics of the running graph to a rosbag2 bag"
_REPLAY_HELP = "replay a bag onto its topics, or re-drive one joint module from it"
_REPORT_HELP = "metrics.json and figures of a run, from its bag alone"
_BAG_HELP = "bag tools: repair (after a killed recorder), info"


class _Ros:
    """A private rclpy context with SIGINT/SIGTERM turned into a stop flag."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        from hdforce.ros_common import ensure_local_discovery

        ensure_local_discovery()
        self.stopped = False
        self.ctx = Context()
        rclpy.init(context=self.ctx, signal_handler_options=SignalHandlerOptions.NO)
        self._old = {s: signal.signal(s, self._on_signal) for s in
                     (signal.SIGINT, signal.SIGTERM)}

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.stopped = True

    def close(self) -> None:
        import rclpy

        if self.ctx.ok():
            rclpy.shutdown(context=self.ctx)
        for s, h in self._old.items():
            signal.signal(s, h)


# ---------------------------------------------------------------------------------------------
# record


class _RecordCommand:
    def add_parser(self, subparsers: Any) -> None:
        p = subparsers.add_parser("record", help=_RECORD_HELP, description=_RECORD_HELP)
        p.add_argument("--out", required=True, help="bag directory to create")
        p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
        p.add_argument("--config", default=None,
                       help="subscribe every topic of this configuration's run at once")
        p.add_argument("--duration", type=float, default=None,
                       help="stop after this many wall seconds (default: Ctrl-C / SIGTERM)")
        p.add_argument("--flush-interval", type=float, default=0.25,
                       help="longest time (s) data stays unwritten (crash safety)")
        p.add_argument("topics", nargs="*", metavar="TOPIC",
                       help="topics to record (default: every topic of the graph)")

    def run(self, args: argparse.Namespace) -> int:
        from hdforce.nodes.recorder import Recorder, run_topic_type, run_topics
        from hdforce.ros_common import make_executor

        out = Path(args.out)
        if out.exists():
            raise BagError(f"{out}: exists already; a bag is never overwritten")
        if args.duration is not None and not args.duration > 0:
            raise HdforceError(f"--duration must be > 0, got {args.duration}")
        if not args.flush_interval > 0:
            raise HdforceError(f"--flush-interval must be > 0, got {args.flush_interval}")
        typed: list[tuple[str, str]] = []
        wanted: list[str] = []
        for t in args.topics:
            if not t.startswith("/"):
                t = "/" + t
            kind = run_topic_type(t)
            if kind is not None:
                typed.append((t, kind))
            else:
                wanted.append(t)
        if args.config is not None:
            from hdforce.config import load_config

            names = load_config(args.config).joint_names
            if not args.topics:
                typed = run_topics(names)
        ros = _Ros()
        rec: Any = None
        executor: Any = None
        try:
            rec = Recorder(out, args.storage, typed, wanted=wanted,
                           discover_all=not args.topics, context=ros.ctx,
                           flush_interval=args.flush_interval)
            executor = make_executor(ros.ctx)
            executor.add_node(rec)
            print(f"recording to {out} ({args.storage}); Ctrl-C to stop", flush=True)
            t_end = math.inf if args.duration is None else time.monotonic() + args.duration
            last_print = time.monotonic()
            while not ros.stopped and time.monotonic() < t_end:
                executor.spin_once(timeout_sec=0.05)
                now = time.monotonic()
                if now - last_print >= 5.0:
                    print(f"  ... {rec.messages} messages on {len(rec.topics)} topics",
                          flush=True)
                    last_print = now
            # Take what is still queued in the middleware (until 0.2 s pass without news).
            quiet_until = time.monotonic() + 0.2
            drain_end = time.monotonic() + 2.0
            seen = rec.messages
            while time.monotonic() < min(quiet_until, drain_end):
                executor.spin_once(timeout_sec=0.02)
                if rec.messages != seen:
                    seen = rec.messages
                    quiet_until = time.monotonic() + 0.2
            missing = rec.missing
            rec.close()
            print(f"recorded {rec.messages} messages on {len(rec.topics)} topics to {out}")
            for topic in sorted(rec.counts):
                print(f"  {topic}: {rec.counts[topic]}")
            if missing:
                raise BagError(f"{out}: topic(s) {', '.join(missing)} never appeared in the "
                               f"graph; nothing was recorded for them")
        finally:
            if rec is not None:
                rec.close()
                rec.destroy_node()
            if executor is not None:
                executor.shutdown()
            ros.close()
        return 0


# ---------------------------------------------------------------------------------------------
# replay


class _ReplayCommand:
    def add_parser(self, subparsers: Any) -> None:
        p = subparsers.add_parser("replay", help=_REPLAY_HELP, description=_REPLAY_HELP)
        p.add_argument("bag", metavar="BAG")
        p.add_argument("--rate", type=float, default=1.0,
                       help="pace factor: 2 replays twice as fast as recorded")
        p.add_argument("--topics", nargs="+", metavar="TOPIC", default=None,
                       help="topics to replay (default: all but /clock)")
        p.add_argument("--clock", action="store_true",
                       help="drive /clock (the recorded stream, else the bag time)")
        p.add_argument("--delay", type=float, default=1.0,
                       help="wall seconds for discovery before the first message")
        p.add_argument("--redrive", metavar="JOINT", default=None,
                       help="re-run this joint module on the recorded encoders and compare "
                            "its commands with the recorded ones")
        p.add_argument("--config", default=None, help="(--redrive) override the bag's config")
        p.add_argument("--gains", default=None, help="(--redrive) override the bag's gains")
        p.add_argument("--baseline", default=None,
                       help="(--redrive) override the bag's free-space baseline")

    def run(self, args: argparse.Namespace) -> int:
        from hdforce.bag import BagReader
        from hdforce.nodes.replay import redrive, replay_bag

        with BagReader(args.bag) as bag:
            if args.redrive is not None:
                ros = _Ros()
                try:
                    res = redrive(bag, args.redrive, config=args.config, gains=args.gains,
                                  baseline=args.baseline, context=ros.ctx)
                finally:
                    ros.close()
                rate = res.samples / res.wall_s if res.wall_s > 0 else math.nan
                print(f"re-drive {res.joint}: {res.samples} samples in {res.wall_s:.2f} s "
                      f"({rate:.0f} samples/s), {res.compared} commands compared")
                print(f"largest difference: {res.max_abs_diff:.17g} N·m "
                      f"({res.differing} differing, {res.missing_redriven} unanswered, "
                      f"{res.missing_recorded} without a recorded command)")
                if res.identical:
                    print("commands are bit-identical to the recorded ones")
                    return 0
                if res.samples_missing and res.first_gap_stamp_ns is not None:
                    print(f"the bag lacks {res.samples_missing} encoder sample(s) (first gap "
                          f"before t = {res.first_gap_stamp_ns / 1e9:.3f} s; the recorder "
                          f"lost them): after a gap the module's state differs from the "
                          f"recorded run's", file=sys.stderr)
                print("commands differ from the recorded ones", file=sys.stderr)
                return 1
            if not args.delay >= 0:
                raise HdforceError(f"--delay must be >= 0, got {args.delay}")
            if not (args.rate > 0 and math.isfinite(args.rate)):
                raise HdforceError(f"--rate must be a positive number, got {args.rate}")
            topics = None
            if args.topics is not None:
                topics = [t if t.startswith("/") else "/" + t for t in args.topics]
            ros = _Ros()
            try:
                stopped = ros

                res2 = replay_bag(bag, rate=args.rate, topics=topics, clock=args.clock,
                                  context=ros.ctx, startup_delay=args.delay,
                                  stop=lambda: stopped.stopped)
            finally:
                ros.close()
        print(f"replayed {res2.total} messages on {len(res2.counts)} topics: "
              f"{res2.bag_span_s:.3f} s of bag in {res2.wall_s:.3f} s wall")
        return 0


# ---------------------------------------------------------------------------------------------
# report


def report_from_bag(bag_path: Path, out: Path, *, window: tuple[float, float] | None = None,
                    config_path: str | None = None) -> dict[str, Any]:
    """``metrics.json`` and the figures of a run, from its bag alone; the metrics."""
    from hdforce import ros_common as common
    from hdforce.bag import BagReader
    from hdforce.config import load_config, parse_config, read_yaml
    from hdforce.evaluation import compute_metrics, plot_latency, plot_run
    from hdforce.nodes.graph import FaultLog, parse_brakes
    from hdforce.nodes.run_monitor import (
        KEY_BASELINE_PATH,
        KEY_CALIBRATION_PATH,
        KEY_CONFIG_PATH,
        KEY_CONFIG_YAML,
        KEY_DURATION,
        KEY_FAULTS,
        KEY_LOOP,
        KEY_MODE,
        RunStreams,
    )

    with BagReader(bag_path) as bag:
        cd = bag.custom_data
        if config_path is not None:
            config = load_config(config_path)
        elif KEY_CONFIG_YAML in cd:
            config = parse_config(read_yaml(cd[KEY_CONFIG_YAML]),
                                  cd.get(KEY_CONFIG_PATH, "<bag>"))
        else:
            raise BagError(f"{bag_path}: the bag holds no configuration (not recorded by "
                           f"`hdforce run`); pass --config")
        if common.JOINT_TRUTH_TOPIC not in bag.topics:
            raise BagError(f"{bag_path}: no topic {common.JOINT_TRUTH_TOPIC}: the bag has no "
                           f"ground truth to evaluate")
        streams = RunStreams(config.joint_names)
        wanted = [common.CLOCK_TOPIC, common.JOINT_TRUTH_TOPIC, common.CONSTRAINT_FORCE_TOPIC,
                  common.DRIVE_TRUTH_TOPIC, common.DRIVE_PARTS_TOPIC, common.STATUS_TOPIC,
                  *[f"/{j}/telemetry" for j in config.joint_names]]
        present = [t for t in wanted if t in bag.topics]
        bag.check_types(present)
        for topic, ts, data in bag.messages(present):
            try:
                streams.feed(topic, data, ts)
            except Exception as exc:  # rclpy raises RCLError / RuntimeError on bad CDR
                raise BagError(f"{bag_path}: corrupt message on {topic} at {ts} ns: "
                               f"{type(exc).__name__}") from None
        record = streams.record()
        if record.time.size == 0:
            raise BagError(f"{bag_path}: no ground-truth sample in the bag")
        if KEY_LOOP in cd:
            loop = json.loads(cd[KEY_LOOP])
        else:
            status = dict(streams.status)
            span = streams.wall_span
            sim_span = float(record.time[-1] - record.time[0])
            missed = 0
            for k in ("timeouts", "missing", "late"):
                try:
                    missed += int(status.get(k, "0"))
                except ValueError:
                    pass
            loop = {"mode": cd.get(KEY_MODE, "unknown"), "processes": None,
                    "cycles": int(record.time.size),
                    "real_time_factor": sim_span / span if span and span > 0 else math.nan,
                    "missed_commands": missed, "bridge_counters": status}
        # the run's faults as `run` listed them; a bag cut short has only the bridge's brakes
        # (recorded on /sim/status)
        faults = json.loads(cd[KEY_FAULTS]) if KEY_FAULTS in cd else \
            FaultLog().merge(parse_brakes(dict(streams.status)))
        duration = float(cd[KEY_DURATION]) if KEY_DURATION in cd else float(record.time[-1])
        baseline = cd.get(KEY_BASELINE_PATH)
        calibration = cd.get(KEY_CALIBRATION_PATH)
    t1 = float(record.time[-1])
    win = window if window is not None else (min(5.0, t1), t1)
    metrics = compute_metrics(config, record, win, loop, faults)
    metrics["duration_s"] = duration
    metrics["baseline_file"] = baseline
    metrics["calibration_file"] = calibration
    metrics["bag"] = str(bag_path)
    out.mkdir(parents=True, exist_ok=True)
    metrics["figures"] = [str(p) for p in [*plot_run(config, record, out),
                                           *plot_latency(loop, out)]]
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str) + "\n")
    return metrics


class _ReportCommand:
    def add_parser(self, subparsers: Any) -> None:
        p = subparsers.add_parser("report", help=_REPORT_HELP, description=_REPORT_HELP)
        p.add_argument("bag", metavar="BAG")
        p.add_argument("--out", required=True, help="output directory")
        p.add_argument("--window", type=float, nargs=2, metavar=("T0", "T1"),
                       help="evaluation window (s); default [min(5, end), end] as `run`")
        p.add_argument("--config", default=None,
                       help="configuration (default: the one stored in the bag)")

    def run(self, args: argparse.Namespace) -> int:
        from hdforce.run_cmd import summary_table

        out = Path(args.out)
        metrics = report_from_bag(Path(args.bag), out,
                                  window=tuple(args.window) if args.window else None,
                                  config_path=args.config)
        if "force_error_n" in metrics and "loop" in metrics and \
                metrics["loop"].get("processes") is not None:
            print(summary_table(metrics))
        print(f"metrics: {out / 'metrics.json'}")
        print(f"figures: {', '.join(metrics['figures'])}")
        return 0


# ---------------------------------------------------------------------------------------------
# bag repair / info


class _BagCommand:
    def add_parser(self, subparsers: Any) -> None:
        p = subparsers.add_parser("bag", help=_BAG_HELP, description=_BAG_HELP)
        sub = p.add_subparsers(dest="bag_command", metavar="ACTION", required=True)
        r = sub.add_parser("repair", help="make a bag of what a killed recorder left")
        r.add_argument("bag", metavar="BAG")
        r.add_argument("--force", action="store_true",
                       help="rewrite even a bag that reads fine")
        i = sub.add_parser("info", help="topics, types, counts and duration of a bag")
        i.add_argument("bag", metavar="BAG")

    def run(self, args: argparse.Namespace) -> int:
        from hdforce.bag import BagReader
        from hdforce.bag_repair import repair_bag

        if args.bag_command == "repair":
            rep = repair_bag(Path(args.bag), force=args.force)
            if not rep.repaired:
                print(f"{rep.path}: {rep.note} ({rep.messages} messages, {rep.topics} topics)")
                return 0
            print(f"repaired {rep.path}: {rep.messages} messages on {rep.topics} topics"
                  + (f" ({rep.note})" if rep.note else ""))
            print(f"damaged original kept in {rep.damaged}")
            return 0
        with BagReader(args.bag) as bag:
            span = max(0, bag.end_ns - bag.start_ns) / 1e9 if bag.message_count else 0.0
            print(f"{bag.path}: {bag.storage}, {bag.message_count} messages, {span:.3f} s")
            for t in sorted(bag.topics):
                info = bag.topics[t]
                print(f"  {t}  {info.msgtype}  {info.count}")
            for k in sorted(bag.custom_data):
                v = bag.custom_data[k]
                print(f"  custom_data {k}: " + (v if len(v) <= 60 and "\n" not in v
                                                 else f"<{len(v)} characters>"))
        return 0


RECORD = _RecordCommand()
REPLAY = _ReplayCommand()
REPORT = _ReportCommand()
BAG = _BagCommand()

#!/usr/bin/env python3
"""Benchmark of the platform's real-time floor: what any 1 kHz wall-clock loop gets here.

Three measurements, none of which runs project control code:

* **timer wake-up**: a thread sleeps until each tick of a wall clock at each rate and records
  how late it woke (``time.sleep`` to an absolute tick, as a timer-driven loop does). A wake-up
  more than one period late means a sample that cannot be published on time, whatever the
  loop then does.
* **a spinning thread**: a thread that never sleeps reads the clock for ``--spin`` seconds;
  every gap between two readings longer than 100 µs is time the vCPU was taken away (by the
  host or by the guest kernel). The ``steal`` column of ``/proc/stat`` over the whole benchmark
  is the host's share.
* **the zero-work graph**: the topic contract of one control cycle at each rate, across three
  processes, with no physics and no law: a bridge publishes the four encoder readings of two
  modules (``/<joint>/motor_encoder``, ``/<joint>/link_encoder``, the project's QoS and CDR
  templates, raw bytes) on the wall clock, and each module process answers the pair with an
  effort command at once. A command that reaches the bridge after the next sample was
  published is *late*; one that never does is *missing* (the definitions of
  ``loop.late_commands`` in an ``hdforce run``). This is the floor of the real graph: its
  bridge and modules do all of this and their physics and law on top.

``--rt-priority P`` runs every thread of the three graph processes (and the timer thread)
under SCHED_FIFO P and pins the bridge to CPU 1 and both modules to CPU 0 (the best row of
docs/realtime.md). ``--json`` prints one JSON object.

Every process runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a private
``ROS_DOMAIN_ID``.

    python scripts/bench_platform.py [--rates 1000,500,200] [--cycles 5000] [--spin 5]
                                     [--rt-priority 50] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("ROS_DOMAIN_ID", str(190 + os.getpid() % 40))
if not os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"):
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

#: The two modules of the zero-work graph.
JOINTS = ("joint1", "joint2")
#: Cycles before the figures count (discovery, first deliveries, caches).
WARMUP = 200
#: A module child that has taken nothing for this long (s) after its first sample stops.
IDLE_EXIT_S = 3.0
#: ... and one that has taken nothing at all for this long (s).
STARTUP_EXIT_S = 90.0


def percentiles_us(values: list[float]) -> dict[str, float]:
    """p50, p99, p99.9 and max of ``values`` (s) in µs; NaN without values."""
    if not values:
        return {"p50": float("nan"), "p99": float("nan"), "p99_9": float("nan"),
                "max": float("nan")}
    v = sorted(values)
    n = len(v) - 1
    return {"p50": round(1e6 * v[int(0.5 * n)], 1), "p99": round(1e6 * v[int(0.99 * n)], 1),
            "p99_9": round(1e6 * v[int(0.999 * n)], 1), "max": round(1e6 * v[-1], 1)}


def cpu_seconds() -> float:
    """User plus system CPU time of this process (s)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def proc_stat_cpu() -> list[int]:
    """The aggregate ``cpu`` line of /proc/stat (jiffies: user nice system idle iowait irq
    softirq steal ...); empty where there is none."""
    try:
        with open("/proc/stat") as f:
            first = f.readline().split()
    except OSError:
        return []
    return [int(x) for x in first[1:]] if first and first[0] == "cpu" else []


def apply_sched(priority: int | None, cpus: tuple[int, ...] | None, who: str) -> None:
    """SCHED_FIFO and CPU affinity for every thread of this process (hdforce.scheduling)."""
    from hdforce.scheduling import Scheduling, apply_scheduling

    request = Scheduling(fifo_priority=priority, cpus=cpus)
    if request.requested:
        for line in apply_scheduling(request, who):
            print(line, file=sys.stderr)


def timer_wakeup(rate: float, cycles: int) -> dict[str, Any]:
    """Sleep to each tick of a ``rate`` Hz wall clock ``cycles`` times; how late it woke."""
    period = 1.0 / rate
    late: list[float] = []
    t0 = time.monotonic() + 0.01
    for k in range(cycles):
        tick = t0 + k * period
        delay = tick - time.monotonic()
        if delay > 0.0:
            time.sleep(delay)
        late.append(time.monotonic() - tick)
    over = sum(1 for x in late if x > period)
    return {"rate_hz": rate, "cycles": cycles, "late_by_more_than_a_period": over,
            "late_fraction": over / cycles, "overshoot_us": percentiles_us(late)}


def spinning_gaps(duration: float) -> dict[str, Any]:
    """Read the clock without sleeping for ``duration`` s; the gaps longer than 100 µs."""
    gaps: list[float] = []
    end = time.monotonic() + duration
    last = time.monotonic()
    while last < end:
        now = time.monotonic()
        if now - last > 100e-6:
            gaps.append(now - last)
        last = now
    return {"duration_s": duration, "gaps_over_100us": len(gaps),
            "gaps_over_1ms": sum(1 for g in gaps if g > 1e-3),
            "time_in_gaps_fraction": sum(gaps) / duration,
            "longest_gap_us": round(1e6 * max(gaps), 1) if gaps else 0.0}


# ------------------------------------------------------------------------------------------
# The zero-work graph

def module_child(joint: str, cycles: int, priority: int | None, cpus: tuple[int, ...] | None
                 ) -> int:
    """Child: answer each (motor, link) pair of ``joint`` with an effort command at once."""
    apply_sched(priority, cpus, joint)
    import rclpy
    from rclpy.context import Context
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from sensor_msgs.msg import JointState

    from hdforce.ros_common import (
        CONTROL_QOS,
        effort_command_topic,
        link_encoder_topic,
        motor_encoder_topic,
    )
    from hdforce.wire import JointStateTemplate, decode_joint_state

    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f"bench_{joint}", context=ctx)
    subs = [node.create_subscription(JointState, topic(joint), lambda _m: None, CONTROL_QOS,
                                     raw=True)
            for topic in (motor_encoder_topic, link_encoder_topic)]
    pub = node.create_publisher(JointState, effort_command_topic(joint), CONTROL_QOS)
    template = JointStateTemplate((joint,), 0, 0, 1)
    handles = [s.handle for s in subs]
    wait_set = _rclpy.WaitSet(2, 0, 0, 0, 0, 0, ctx.handle)
    halves: list[int | None] = [None, None]
    parent = os.getppid()
    empty_wakes = 0
    answered = 0
    c0 = cpu_seconds()
    last_take = time.monotonic()
    while answered < cycles:
        took = False
        for i, h in enumerate(handles):
            if halves[i] is None:
                with h:
                    got = h.take_message(JointState, True)
                if got is not None:
                    halves[i] = decode_joint_state(got[0]).stamp_ns
                    last_take = time.monotonic()
                    took = True
        empty_wakes = 0 if took else empty_wakes + 1
        first, second = halves
        if first is not None and second is not None:
            if first == second:
                pub.publish(template.fill(first, effort=(0.0,)))
                answered += 1
                if answered == WARMUP:
                    c0 = cpu_seconds()
                halves = [None, None]
            elif first < second:        # a half was lost: drop the older one
                halves[0] = None
            else:
                halves[1] = None
            continue
        now = time.monotonic()
        if (answered and now - last_take > IDLE_EXIT_S) or now - last_take > STARTUP_EXIT_S \
                or os.getppid() != parent:
            break       # the bridge is done, or gone
        wait_set.clear_entities()
        for i, h in enumerate(handles):
            if halves[i] is None:
                wait_set.add_subscription(h)
        if empty_wakes > 100:
            # the wait set keeps waking with nothing to take: never spin (under SCHED_FIFO
            # a spinning module would starve the other one on its CPU)
            time.sleep(0.001)
        wait_set.wait(500_000_000)
    counted = max(1, answered - WARMUP)
    print(json.dumps({"joint": joint, "answered": answered,
                      "cpu_us_per_cycle": round(1e6 * (cpu_seconds() - c0) / counted, 1)}),
          flush=True)
    time.sleep(0.5)      # let the last commands be acknowledged
    node.destroy_node()
    rclpy.shutdown(context=ctx)
    return 0


def zero_work_graph(rate: float, cycles: int, priority: int | None) -> dict[str, Any]:
    """The bridge side of the zero-work graph at ``rate`` Hz; the late and missing commands."""
    import rclpy
    from rclpy.context import Context
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from sensor_msgs.msg import JointState

    from hdforce.ros_common import (
        CONTROL_QOS,
        effort_command_topic,
        link_encoder_topic,
        motor_encoder_topic,
    )
    from hdforce.wire import JointStateTemplate, decode_joint_state

    total = cycles + WARMUP
    pin = priority is not None
    children = []
    for joint in JOINTS:
        cmd = [sys.executable, __file__, "--module", joint, "--cycles", str(total)]
        if priority is not None:
            cmd += ["--rt-priority", str(priority)]
        children.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True,
                                         env=dict(os.environ), cwd=ROOT))
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("bench_bridge", context=ctx)
        pubs = [node.create_publisher(JointState, topic(j), CONTROL_QOS)
                for j in JOINTS for topic in (motor_encoder_topic, link_encoder_topic)]
        subs = [node.create_subscription(JointState, effort_command_topic(j), lambda _m: None,
                                         CONTROL_QOS, raw=True) for j in JOINTS]
        templates = [JointStateTemplate((j,), 1, 1, 0) for j in JOINTS for _ in range(2)]
        handles = [s.handle for s in subs]
        wait_set = _rclpy.WaitSet(len(handles), 0, 0, 0, 0, 0, ctx.handle)
        deadline = time.monotonic() + 60.0
        while any(p.get_subscription_count() == 0 for p in pubs) or \
                any(node.count_publishers(effort_command_topic(j)) == 0 for j in JOINTS):
            if time.monotonic() > deadline or any(c.poll() is not None for c in children):
                raise RuntimeError("bench_platform: the module processes did not connect")
            time.sleep(0.05)
        time.sleep(0.5)
        if pin:
            apply_sched(priority, (1,), "bridge")
        period = 1.0 / rate
        period_ns = round(period * 1e9)
        published = [0.0] * total
        arrived: list[list[float | None]] = [[None] * total for _ in JOINTS]

        def take_commands() -> None:
            now = time.monotonic()
            for i, h in enumerate(handles):
                while True:
                    with h:
                        got = h.take_message(JointState, True)
                    if got is None:
                        break
                    k = decode_joint_state(got[0]).stamp_ns // period_ns
                    if 0 <= k < total and arrived[i][k] is None:
                        arrived[i][k] = now

        c0 = cpu_seconds()
        t0 = time.monotonic() + 0.01
        for k in range(total):
            if k == WARMUP:
                c0 = cpu_seconds()
            tick = t0 + k * period
            while True:
                take_commands()
                now = time.monotonic()
                if now >= tick:
                    break
                wait_set.clear_entities()
                for h in handles:
                    wait_set.add_subscription(h)
                wait_set.wait(max(0, int((tick - now) * 1e9)))
            published[k] = time.monotonic()
            for p, t in zip(pubs, templates, strict=True):
                p.publish(t.fill(k * period_ns, position=(0.0,), velocity=(0.0,)))
        bridge_cpu = cpu_seconds() - c0
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            take_commands()
            time.sleep(0.005)
    finally:
        rclpy.shutdown(context=ctx)
    modules: dict[str, Any] = {}
    for joint, child in zip(JOINTS, children, strict=True):
        try:
            out, _ = child.communicate(timeout=IDLE_EXIT_S + 10.0)
        except subprocess.TimeoutExpired:
            child.kill()
            out, _ = child.communicate()
        lines = [line for line in out.splitlines() if line.startswith("{")]
        modules[joint] = json.loads(lines[-1]) if lines else {"joint": joint, "answered": 0}
    late = missing = 0
    latency: list[float] = []
    for i in range(len(JOINTS)):
        for k in range(WARMUP, total - 1):
            a = arrived[i][k]
            if a is None:
                missing += 1
                continue
            latency.append(a - published[k])
            if a > published[k + 1]:
                late += 1
    answers = len(JOINTS) * (cycles - 1)
    return {"rate_hz": rate, "cycles": cycles, "commands": answers, "late": late,
            "missing": missing, "late_or_missing_fraction": (late + missing) / answers,
            "latency_us": percentiles_us(latency),
            "cpu_us_per_cycle": {"bridge": round(1e6 * bridge_cpu / cycles, 1),
                                 **{j: modules[j].get("cpu_us_per_cycle") for j in JOINTS}}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rates", default="1000,500,200",
                        help="loop rates (Hz), comma-separated (default 1000,500,200)")
    parser.add_argument("--cycles", type=int, default=5000, help="cycles per rate")
    parser.add_argument("--spin", type=float, default=5.0, help="seconds of the spinning test")
    parser.add_argument("--rt-priority", type=int, default=None,
                        help="SCHED_FIFO priority; also pins the bridge to CPU 1, modules to 0")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--module", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.cycles < 2:
        parser.error("--cycles must be at least 2")
    if args.module:
        cpus = (0,) if args.rt_priority is not None else None
        return module_child(args.module, args.cycles, args.rt_priority, cpus)
    try:
        rates = [float(r) for r in args.rates.split(",")]
    except ValueError:
        parser.error(f"--rates {args.rates!r}: expected numbers such as 1000,500")
    if not rates or min(rates) <= 0.0:
        parser.error(f"--rates {args.rates!r}: rates must be > 0")
    stat0 = proc_stat_cpu()
    result: dict[str, Any] = {"cpus": os.cpu_count(), "rt_priority": args.rt_priority,
                              "timer_wakeup": [], "zero_work_graph": []}
    if args.rt_priority is not None:
        apply_sched(args.rt_priority, None, "timer")
    for rate in rates:
        result["timer_wakeup"].append(timer_wakeup(rate, args.cycles))
    # the spinning thread stays at the default policy: a SCHED_FIFO spinner is throttled by
    # the kernel's real-time bandwidth limit, which is not what is measured here
    if args.rt_priority is not None:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    result["spinning"] = spinning_gaps(args.spin)
    for rate in rates:
        result["zero_work_graph"].append(zero_work_graph(rate, args.cycles, args.rt_priority))
        if args.rt_priority is not None:   # the bridge side pinned this process: undo it
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            os.sched_setaffinity(0, range(os.cpu_count() or 1))
    stat1 = proc_stat_cpu()
    if len(stat0) > 7 and len(stat1) > 7:
        busy = sum(stat1) - sum(stat0)
        result["steal_fraction"] = (stat1[7] - stat0[7]) / busy if busy > 0 else 0.0
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"{result['cpus']} CPUs, SCHED_FIFO {args.rt_priority or 'off'}; host steal "
          f"{100 * result.get('steal_fraction', float('nan')):.1f} % of CPU time")
    for t in result["timer_wakeup"]:
        o = t["overshoot_us"]
        print(f"timer wake-up at {t['rate_hz']:g} Hz: late by more than a period "
              f"{100 * t['late_fraction']:.2f} % ({t['late_by_more_than_a_period']} of "
              f"{t['cycles']}); overshoot p50 {o['p50']:.0f} µs, p99 {o['p99']:.0f}, "
              f"p99.9 {o['p99_9']:.0f}, max {o['max']:.0f}")
    s = result["spinning"]
    print(f"spinning thread, {s['duration_s']:g} s: {s['gaps_over_100us']} gaps > 100 µs "
          f"({s['gaps_over_1ms']} > 1 ms), longest {s['longest_gap_us']:.0f} µs, "
          f"{100 * s['time_in_gaps_fraction']:.2f} % of the time")
    for g in result["zero_work_graph"]:
        lat = g["latency_us"]
        cpu = g["cpu_us_per_cycle"]
        print(f"zero-work graph at {g['rate_hz']:g} Hz: late {g['late']}, missing "
              f"{g['missing']} of {g['commands']} commands "
              f"({100 * g['late_or_missing_fraction']:.2f} %); latency p50 {lat['p50']:.0f} µs, "
              f"p99 {lat['p99']:.0f}, max {lat['max']:.0f}; CPU µs per cycle: bridge "
              f"{cpu['bridge']}, " + ", ".join(f"{j} {cpu[j]}" for j in JOINTS))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Running the node graph: the bridge and one joint-module node per module, with a monitor.

:func:`run_graph` starts the bridge and the joint modules either as separate processes (the
default: true decentralization over DDS, one process per node) or all in this process on one
executor (``in_process=True``), records the run through a :class:`RunMonitor`, waits until the
bridge reaches the duration, and stops every process it started — also on Ctrl-C and when a
child dies. It returns the collected streams and the loop figures.

:func:`ensure_baseline` produces the free-space baseline of eq. 15 by a free-space run of the
same task (constraint removed, force control off) and caches it in a file keyed by the
configuration's content and the law's source.
"""

from __future__ import annotations

import hashlib
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from hdforce.baseline import FreeSpaceBaseline, coulomb_step_shapes
from hdforce.config import Config
from hdforce.errors import HdforceError
from hdforce.evaluation import RunRecord
from hdforce.ros_common import (
    NS_PER_S,
    ensure_local_discovery,
    link_encoder_topic,
    motor_encoder_topic,
)
from hdforce.scheduling import Scheduling, single_threaded_math
from hdforce.scheduling import describe as describe_scheduling


class RunError(HdforceError):
    """A run could not be completed (a node failed to start, a child died, no data)."""


@dataclass
class RunOptions:
    """What to run.

    Attributes
    ----------
    config : Config
    duration : float
        Simulation seconds.
    mode : {"lockstep", "realtime"}
    in_process : bool
        All nodes in this process on one executor.
    free_space : bool
        Constraint removed and force control off (the baseline run).
    gains_file, baseline_file : Path or None
    bag_path : Path or None
        Where to record the run (must not exist); None records nothing.
    storage : {"mcap", "sqlite3"}
    progress : bool
        Draw a progress bar on stderr.
    startup_timeout : float
        Wall seconds for every node to come up.
    log_dir : Path or None
        Where the child processes' output goes (``<node>.log``); None discards it.
    probe : callable or None
        Called with the monitor node at every spin of the run (tests inspect the ROS graph).
    decimation : int or None
        Publish ground truth, ``/clock`` and telemetry every N samples (default 1 in lockstep,
        10 in real time: on 2 cores the recorder's load otherwise starves the 1 kHz loop; the
        runner's fault timing then has N samples' resolution). In real time
        the monitor also records only the evaluation streams (``/clock``, ``/sim/*``,
        telemetry), not the encoders and commands.
    stop_on_fault : bool
        A joint module's process that dies ends the run with a :class:`RunError` (the
        behaviour before faults were events). By default the death is recorded as a fault,
        the bridge brakes the module after its command timeout and the run goes on.
    kill_at : dict of str to float
        Fault injection (experiments, tests): node name (a joint or ``sim_bridge``) ->
        simulation time (s) at which this runner sends it SIGKILL. Across processes only.
    link_auth : bool
        Bind the modules and the bridge to each other with a fresh per-run link key
        (:mod:`hdforce.link_auth`); False runs them unauthenticated (the
        behaviour before; experiments). Set by the runner: ``link_key_file`` (the file, removed
        at the end of the run).
    calibration_file : Path or None
        ``hdforce identify``'s output, overlaid on every module's nominal parameters
        (``config`` must already carry it: :func:`hdforce.calibration.apply_calibration`).
    netns : NetnsPlan or None
        Separate hosts (:mod:`hdforce.netns`): every node in its namespace of this plan (the
        runner creates and removes them); across processes only.
    cut_link_at : dict of str to float
        Fault injection with ``netns``: node -> simulation time (s) at which its link is cut
        (``eth0`` of its namespace set down).
    rejoin : dict of str to tuple of float
        Fault recovery (experiments, tests): joint -> (restart, enable) simulation times (s):
        the runner restarts the joint's module with ``--rejoin`` at the first and calls the
        bridge's ``/<joint>/enable`` from the second on (until it is granted).
    """

    config: Config
    duration: float
    mode: str = "lockstep"
    in_process: bool = False
    free_space: bool = False
    gains_file: Path | None = None
    baseline_file: Path | None = None
    bag_path: Path | None = None
    storage: str = "mcap"
    progress: bool = True
    startup_timeout: float = 60.0
    log_dir: Path | None = None
    probe: Callable[[Any], None] | None = None
    decimation: int | None = None
    stop_on_fault: bool = False
    kill_at: dict[str, float] = field(default_factory=dict)
    link_auth: bool = True
    link_key_file: Path | None = None
    calibration_file: Path | None = None
    netns: Any = None
    cut_link_at: dict[str, float] = field(default_factory=dict)
    rejoin: dict[str, tuple[float, float]] = field(default_factory=dict)
    scheduling: dict[str, Scheduling] = field(default_factory=dict)
    cpu_parts: bool = False

    @property
    def recording_decimation(self) -> int:
        """Ground truth and telemetry every N samples: 1 in lockstep, 10 in real time."""
        if self.decimation is not None:
            return self.decimation
        return 10 if self.mode == "realtime" else 1


@dataclass
class RunResult:
    """What a run produced."""

    record: RunRecord
    loop: dict[str, Any]
    status: dict[str, str] = field(default_factory=dict)
    bag_path: Path | None = None
    #: What went wrong during the run and what was done about it (:class:`FaultLog` entries).
    faults: list[dict[str, Any]] = field(default_factory=list)


class FaultLog:
    """The faults of one run: process deaths seen by the runner and the bridge's brakes.

    An entry is a dict: ``what`` (one line), ``node``, ``t`` (simulation s when it was seen),
    ``response`` (what the graph did about it).
    """

    def __init__(self) -> None:
        self.exits: list[dict[str, Any]] = []
        self.notes: dict[str, list[str]] = {}

    def note(self, node: str, text: str) -> None:
        """What was done later about ``node``'s fault (a restart, an enable)."""
        self.notes.setdefault(node, []).append(text)

    def process_exit(self, node: str, status: int | None, t: float, injected: bool) -> None:
        """A child process ``node`` exited with ``status`` at simulation time ``t`` (s)."""
        what = f"process exited with status {status}"
        if injected:
            what += " (SIGKILL injected by the runner)"
        self.exits.append({"what": what, "node": node, "t": t, "response": ""})

    def link_cut(self, node: str, t: float) -> None:
        """The runner cut ``node``'s link (its namespace's ``eth0`` down) at ``t`` (s)."""
        self.exits.append({"what": "link cut (eth0 of its namespace set down by the runner)",
                           "node": node, "t": t, "response": ""})

    def merge(self, brakes: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """Every fault, with the bridge's brakes (``joint``, ``t``, ``why``) as responses.

        A brake of a module whose process died answers that death; any other brake (a module
        that stopped answering, a cut link) is a fault of its own.
        """
        out: list[dict[str, Any]] = []
        used: set[int] = set()
        for e in self.exits:
            entry = dict(e)
            for k, b in enumerate(brakes):
                if k not in used and b.get("joint") == e["node"]:
                    used.add(k)
                    entry["response"] = (f"brake engaged by the bridge at t = "
                                         f"{float(b.get('t', math.nan)):.3f} s ({b.get('why')})")
                    break
            else:
                entry["response"] = ("not braked: the run ended before the bridge's command "
                                     "timeout" if e["node"] != "sim_bridge" else "run stopped")
            if e["node"] in self.notes:
                entry["response"] += "; " + "; ".join(self.notes.pop(e["node"]))
            out.append(entry)
        for k, b in enumerate(brakes):
            if k not in used:
                out.append({"what": str(b.get("why")), "node": str(b.get("joint")),
                            "t": float(b.get("t", math.nan)),
                            "response": "brake engaged by the bridge: rotor held, motor "
                                        "torque 0 for the rest of the run"})
        out.sort(key=lambda e: (e["t"] if math.isfinite(e["t"]) else math.inf))
        return out


def process_cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` so far (``/proc``); None when it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
    except (OSError, IndexError):
        return None
    # after "pid (comm)": state is field 3, utime and stime are fields 14 and 15 (proc(5))
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class CpuMeter:
    """CPU time per control cycle of every process of a run, from the first cycle to the last.

    :meth:`sample` is called at every bookkeeping pass of the run loop with the latest clock
    stamp; each process's figure is its CPU time between the first sample that saw the clock
    running and its own last sample, over the control cycles in between (the startup, i.e.
    imports and discovery, is left out). ``runner`` is this process (the run monitor and, in
    one process, every node).
    """

    def __init__(self) -> None:
        self.first: dict[str, tuple[int, float]] = {}
        self.last: dict[str, tuple[int, float]] = {}
        #: Policy and CPU set of each process as the OS reports it (read at its first sample).
        self.scheduling: dict[str, str] = {}

    def sample(self, clock_ns: int, children: list[tuple[str, Any]]) -> None:
        if clock_ns < 0:
            return
        now = [("runner", time.process_time())]
        for name, proc in children:
            c = process_cpu_seconds(proc.pid) if proc.poll() is None else None
            if c is not None:
                now.append((name, c))
        pids = {name: proc.pid for name, proc in children}
        for name, c in now:
            if name not in self.first:
                self.scheduling[name] = describe_scheduling(pids.get(name, 0))
            self.first.setdefault(name, (clock_ns, c))
            self.last[name] = (clock_ns, c)

    def per_cycle(self, period: float) -> dict[str, float]:
        """µs of CPU per control cycle per process (processes seen over ≥ 100 cycles)."""
        out = {}
        for name, (ns0, c0) in self.first.items():
            ns1, c1 = self.last[name]
            cycles = (ns1 - ns0) / NS_PER_S / period
            if cycles >= 100:
                out[name] = round(1e6 * (c1 - c0) / cycles, 1)
        return out


def latency_figures(status: dict[str, str]) -> dict[str, Any]:
    """``latency_us`` {p50, p99, max} (command arrival minus sample publication, wall clock, µs),
    ``late_commands`` and, in real time, ``warmup_cycles``, from the bridge's ``/sim/status``;
    ``latency_histogram`` (``edges_us``, ``counts``) when the final status has it."""
    import json

    def num(key: str) -> float:
        try:
            return float(status.get(key, "nan"))
        except ValueError:
            return math.nan

    out: dict[str, Any] = {
        "latency_us": {k: num(f"latency_{k}_us") for k in ("p50", "p99", "max")},
        "late_commands": _int(status.get("late")),
    }
    if "warmup_cycles" in status:
        out["warmup_cycles"] = _int(status.get("warmup_cycles"))
    try:
        hist = json.loads(status.get("latency_histogram", "null"))
    except ValueError:
        hist = None
    if isinstance(hist, dict):
        out["latency_histogram"] = hist
    return out


def recording_figures(status: dict[str, str], counts: dict[str, int], topics: list[str],
                      conflicting_truth_samples: int = 0) -> dict[str, Any]:
    """What the run's recorder kept of each encoder topic in ``topics``.

    Parameters
    ----------
    status : dict of str to str
        The bridge's final ``/sim/status`` values: each encoder topic carried
        ``samples_published + republished`` messages.
    counts : dict of str to int
        Messages the recorder received per topic.
    topics : list of str
        The encoder topics.
    conflicting_truth_samples : int
        Ground-truth samples that arrived twice (:class:`RunStreams`'s count).

    Returns
    -------
    dict
        ``encoder_messages_published`` (per topic), ``encoder_messages_recorded`` (sum over
        ``topics``), ``encoder_messages_lost`` ({topic: count}, only topics that lost any) and
        ``conflicting_truth_samples``. A loss means the recorder stalled for longer than its
        writers' history (:data:`hdforce.bag.WRITER_DEPTH` samples): the bag is incomplete.
    """
    published = _int(status.get("samples_published")) + _int(status.get("republished"))
    lost = {t: published - counts.get(t, 0) for t in topics if counts.get(t, 0) < published}
    return {"encoder_messages_published": published,
            "encoder_messages_recorded": sum(counts.get(t, 0) for t in topics),
            "encoder_messages_lost": lost,
            "conflicting_truth_samples": conflicting_truth_samples}


def recording_warnings(recording: dict[str, Any]) -> list[str]:
    """One line per problem :func:`recording_figures` found (none for a whole recording)."""
    out = []
    conflicts = recording["conflicting_truth_samples"]
    if conflicts:
        out.append(f"{conflicts} ground-truth samples arrived twice: a second simulator "
                   f"publishes on this ROS domain (another run?); the metrics may mix the two "
                   f"runs: run with a ROS_DOMAIN_ID of its own")
    lost = recording["encoder_messages_lost"]
    if lost:
        out.append(f"the recorder lost {sum(lost.values())} encoder messages "
                   f"({', '.join(f'{t}: {n}' for t, n in lost.items())}): it stalled for more "
                   f"than the writers' history; the bag is incomplete")
    return out


def parse_brakes(status: dict[str, str]) -> list[dict[str, Any]]:
    """The bridge's brakes from its ``/sim/status`` values (key ``faults``, JSON)."""
    import json

    try:
        value = json.loads(status.get("faults", "[]"))
    except ValueError:
        return []
    return [b for b in value if isinstance(b, dict)] if isinstance(value, list) else []


def child_env() -> dict[str, str]:
    """The environment of child processes: ours, with discovery kept on this machine."""
    ensure_local_discovery()
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["PYTHONUNBUFFERED"] = "1"
    # one math thread per loop process (hdforce.scheduling.MATH_THREADS_ENV)
    return single_threaded_math(env)


class _Progress:
    """Simulated seconds of the run as a tqdm bar on stderr (refreshed every 0.1 s on a
    terminal, every 5 s in a log)."""

    def __init__(self, total: float, enabled: bool) -> None:
        self.bar: tqdm[Any] | None = None
        if enabled and total > 0:
            self.bar = tqdm(total=total, unit="s", file=sys.stderr,
                            mininterval=0.1 if sys.stderr.isatty() else 5.0,
                            bar_format="{l_bar}{bar}| {n:.2f}/{total:g} s [{elapsed}<{remaining}]")

    def update(self, t: float) -> None:
        if self.bar is not None:
            self.bar.update(min(t, self.bar.total) - self.bar.n)

    def done(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _module_args(opts: RunOptions, joint: str) -> list[str]:
    args = ["--config", opts.config.path, "--joint", joint]
    if opts.link_key_file is not None:
        args += ["--link-key-file", str(opts.link_key_file)]
    if opts.gains_file is not None:
        args += ["--gains", str(opts.gains_file)]
    if opts.calibration_file is not None:
        args += ["--calibration", str(opts.calibration_file)]
    if opts.baseline_file is not None and not opts.free_space:
        args += ["--baseline", str(opts.baseline_file)]
    if opts.free_space:
        args.append("--free-space")
    if joint in opts.scheduling:
        args += opts.scheduling[joint].args()
    args += ["--ros-args", "-p", f"telemetry_decimation:={opts.recording_decimation}"]
    if opts.cpu_parts:
        args += ["-p", "cpu_parts:=true"]
    return args


def _prefix(opts: RunOptions, node: str) -> list[str]:
    if opts.netns is None:
        return []
    from hdforce.netns import exec_prefix

    return exec_prefix(opts.netns, node)


def _bridge_args(opts: RunOptions) -> list[str]:
    args = ["--config", opts.config.path, "--mode", opts.mode, "--duration",
            repr(float(opts.duration)), "--startup-timeout", repr(float(opts.startup_timeout)),
            "--wait-for-recorder", "--truth-decimation", str(opts.recording_decimation)]
    if opts.link_key_file is not None:
        args += ["--link-key-file", str(opts.link_key_file)]
    if opts.free_space:
        args.append("--free-space")
    if opts.mode == "realtime":   # the monitor is evaluation-only there (RunMonitor)
        args.append("--recorder-evaluation-only")
    if "sim_bridge" in opts.scheduling:
        args += opts.scheduling["sim_bridge"].args()
    if opts.cpu_parts:
        args += ["--ros-args", "-p", "cpu_parts:=true"]
    return args


def module_cpu_parts(log: Path) -> dict[str, float] | None:
    """The ``cpu parts`` figures (µs per sample) of a joint module's last summary line in its
    log (``JointModuleNode.summary`` with ``cpu_parts``), or None."""
    import json

    try:
        text = log.read_text(errors="replace")
    except OSError:
        return None
    marker = "cpu parts (us per sample): "
    k = text.rfind(marker)
    if k < 0:
        return None
    try:
        parts = json.loads(text[k + len(marker):].splitlines()[0])
    except (ValueError, IndexError):
        return None
    return parts if isinstance(parts, dict) else None


def _with_module_parts(opts: RunOptions, result: RunResult) -> RunResult:
    """With ``cpu_parts``: ``loop.cpu_parts_us`` per process, the bridge's from its final
    status, each module's from the summary it logged when it stopped."""
    if not opts.cpu_parts:
        return result
    parts: dict[str, dict[str, float]] = {}
    bridge = {k[4:-3]: float(v) for k, v in result.status.items()
              if k.startswith("cpu_") and k.endswith("_us")}
    if bridge:
        parts["sim_bridge"] = bridge
    if opts.log_dir is not None and not opts.in_process:
        for j in opts.config.joint_names:
            got = module_cpu_parts(opts.log_dir / f"{j}.log")
            if got is not None:
                parts[j] = got
    result.loop["cpu_parts_us"] = parts
    return result


def run_graph(opts: RunOptions) -> RunResult:
    """Run the graph (see the module docstring).

    Raises
    ------
    RunError
        A node failed to start, a child died before the end, or no sample was recorded.
    """
    if opts.netns is None:
        return _with_module_parts(opts, _run_graph(opts))
    if opts.cpu_parts:
        raise RunError("cpu_parts: not collected across network namespaces (the monitor runs "
                       "in another process)")
    if opts.in_process:
        raise RunError("separate hosts (netns) need one process per node, not --in-process")
    if opts.probe is not None:
        raise RunError("separate hosts (netns): no probe (the monitor runs in another process)")
    # The recorder (the monitor) runs in its own namespace, in a fresh process: Fast DDS in a
    # process that already had a participant (e.g. the baseline run's) did not discover
    # across the namespaces. On an interruption here it gets SIGINT, stops its children and
    # reports back.
    import multiprocessing

    mp = multiprocessing.get_context("spawn")
    parent, child = mp.Pipe(duplex=False)
    worker = mp.Process(target=_netns_worker, args=(opts, child), name="hdforce-recorder")
    worker.start()
    child.close()
    try:
        while True:
            try:
                if parent.poll(0.2):
                    ok, value = parent.recv()
                    break
            except EOFError:
                raise RunError(f"the recorder process exited with status {worker.exitcode} "
                               f"without a result") from None
            if not worker.is_alive() and not parent.poll(0.5):
                raise RunError(f"the recorder process exited with status {worker.exitcode} "
                               f"without a result")
    except BaseException:
        if worker.is_alive() and worker.pid is not None:
            os.kill(worker.pid, signal.SIGINT)   # it stops and cleans up its children
        worker.join(20.0)
        if worker.is_alive():
            worker.terminate()
            worker.join(10.0)
        raise
    worker.join(30.0)
    if not ok:
        raise value
    result: RunResult = value
    return result


def _netns_worker(opts: RunOptions, conn: Any) -> None:
    from hdforce import netns

    try:
        with netns.entered(opts.netns.namespace("recorder")), \
                netns.environ(netns.NAMESPACE_ENV):
            result = _run_graph(opts)
        conn.send((True, result))
    except HdforceError as exc:
        conn.send((False, RunError(str(exc))))
    except BaseException as exc:  # reported to the parent as one line
        conn.send((False, RunError(f"{type(exc).__name__}: {exc}")))
    finally:
        conn.close()


#: Wall seconds between two checks of the children and the schedule (kills, cuts, rejoins)
#: during a run.
BOOKKEEPING_PERIOD = 0.01
#: After the bridge stops, the runner keeps dispatching messages for at least this long (s) ...
DRAIN_S = 0.5
#: ... and, across processes, until the bridge's final status has come, at most this long (s).
DRAIN_MAX_S = 3.0


def _run_graph(opts: RunOptions) -> RunResult:
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from hdforce.nodes.run_monitor import RunMonitor, run_custom_data
    from hdforce.ros_common import make_executor

    ensure_local_discovery()
    config = opts.config
    names = config.joint_names
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    children: list[tuple[str, subprocess.Popen[bytes]]] = []
    logs: list[Any] = []
    interrupted = {"flag": False}

    def on_signal(signum: int, frame: Any) -> None:
        interrupted["flag"] = True

    old_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    encoder_topics = [t for j in names for t in (motor_encoder_topic(j), link_encoder_topic(j))]
    monitor = None
    bridge = None
    modules: list[Any] = []
    executor = make_executor(ctx)
    wall0 = time.monotonic()
    fault_log = FaultLog()
    injected: set[str] = set()
    key_dir: str | None = None
    if opts.link_auth and opts.link_key_file is None:
        import dataclasses
        import tempfile

        from hdforce.link_auth import new_key, write_key_file

        key_dir = tempfile.mkdtemp(prefix="hdforce-key-")   # 0700
        opts = dataclasses.replace(opts, link_key_file=write_key_file(
            new_key(), Path(key_dir) / "link.key"))
    try:
        monitor = RunMonitor(names, opts.bag_path, opts.storage, context=ctx,
                             custom_data=run_custom_data(opts) if opts.bag_path else None,
                             evaluation_only=opts.mode == "realtime")
        executor.add_node(monitor)
        if opts.in_process:
            from hdforce_sim.bridge_node import SimBridgeNode
            from rclpy.lifecycle import TransitionCallbackReturn
            from rclpy.parameter import Parameter

            from hdforce.nodes.joint_module import JointModuleNode

            for j in names:
                node = JointModuleNode(
                    j, config.path, str(opts.gains_file or ""),
                    str(opts.baseline_file or "") if not opts.free_space else "",
                    opts.free_space, context=ctx, parameter_overrides=[
                        Parameter("telemetry_decimation", value=opts.recording_decimation),
                        Parameter("link_key_file", value=str(opts.link_key_file or "")),
                        Parameter("calibration_file",
                                  value=str(opts.calibration_file or "")),
                        Parameter("cpu_parts", value=opts.cpu_parts)])
                modules.append(node)            # destroyed in the finally block either way
                if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                    raise RunError(f"joint module {j} failed to configure: {node.last_error}")
                if node.trigger_activate() != TransitionCallbackReturn.SUCCESS:
                    raise RunError(f"joint module {j} failed to activate")
                executor.add_node(node)
            bridge = SimBridgeNode(config, mode=opts.mode, context=ctx,
                                   constrained=not opts.free_space, duration=opts.duration,
                                   startup_timeout=opts.startup_timeout,
                                   wait_for_recorder=True,
                                   recorder_takes_loop=opts.mode != "realtime",
                                   cpu_parts=opts.cpu_parts,
                                   truth_decimation=opts.recording_decimation,
                                   link_key_file=str(opts.link_key_file or ""))
            executor.add_node(bridge)
            finished: Callable[[], bool] = lambda: bool(bridge.finished)  # noqa: E731
            processes = 1
        else:
            env = child_env()
            log_dir = opts.log_dir
            if log_dir is not None:
                log_dir.mkdir(parents=True, exist_ok=True)
            for j in names:
                out = open(log_dir / f"{j}.log", "wb") if log_dir else subprocess.DEVNULL
                if log_dir:
                    logs.append(out)
                children.append((j, subprocess.Popen(
                    [*_prefix(opts, j), sys.executable, "-m", "hdforce.nodes.joint_module_main",
                     *_module_args(opts, j)], env=env, stdout=out, stderr=subprocess.STDOUT)))
            # The modules' command and telemetry writers must be known to the monitor before
            # the first sample, or the bag misses the first answers.
            from hdforce.nodes.joint_module import telemetry_topic
            from hdforce.ros_common import effort_command_topic

            wanted = [t for j in names for t in (effort_command_topic(j), telemetry_topic(j))]
            deadline = time.monotonic() + opts.startup_timeout
            while any(monitor.count_publishers(t) < 1 for t in wanted):
                if interrupted["flag"]:
                    raise RunError("interrupted")
                _check_children(children, "while starting", log_dir)
                if time.monotonic() > deadline:
                    raise RunError(f"the joint modules did not come up within "
                                   f"{opts.startup_timeout:g} s")
                executor.spin_once(timeout_sec=0.05)
            if opts.probe is not None:
                opts.probe(monitor)
            out = open(log_dir / "sim_bridge.log", "wb") if log_dir else subprocess.DEVNULL
            if log_dir:
                logs.append(out)
            bridge_proc = subprocess.Popen(
                [*_prefix(opts, "sim_bridge"), sys.executable, "-m", "hdforce_sim.bridge_main",
                 *_bridge_args(opts)],
                env=env, stdout=out, stderr=subprocess.STDOUT)
            children.append(("sim_bridge", bridge_proc))
            finished = lambda: bridge_proc.poll() is not None  # noqa: E731
            processes = len(children)
        progress = _Progress(opts.duration, opts.progress)
        if (opts.kill_at or opts.rejoin) and opts.in_process:
            raise RunError("fault injection (kill_at) needs one process per node")
        unknown = set(opts.kill_at) - {c[0] for c in children}
        if unknown:
            raise RunError(f"kill_at: unknown node(s) {', '.join(sorted(unknown))}")
        pending_kills = dict(opts.kill_at)
        pending_cuts = dict(opts.cut_link_at)
        from hdforce.nodes.rejoin_runner import Rejoiner

        rejoin = Rejoiner(opts.rejoin, monitor, fault_log.note,
                          lambda name: _start_rejoin(opts, name, logs))
        if pending_cuts and (opts.netns is None or set(pending_cuts) - set(names)):
            raise RunError("cut_link_at: needs netns and joint names")
        dead: set[str] = set()
        cpu = CpuMeter()
        while not finished():
            if interrupted["flag"]:
                raise RunError("interrupted")
            sim_t = max(0, monitor.last_clock_ns) / NS_PER_S
            cpu.sample(monitor.last_clock_ns, children)
            for name, proc in children:
                if name in pending_kills and sim_t >= pending_kills[name]:
                    del pending_kills[name]
                    if proc.poll() is None:
                        proc.kill()
                        proc.wait()
                        injected.add(name)
            for name in [n for n, t in pending_cuts.items() if sim_t >= t]:
                del pending_cuts[name]
                from hdforce.netns import cut_link_command

                subprocess.run(cut_link_command(opts.netns, name), check=True,
                               capture_output=True, timeout=30)
                fault_log.link_cut(name, sim_t)
            modules_alive = [c for c in children if c[0] != "sim_bridge" and c[0] not in dead]
            if opts.stop_on_fault:
                _check_children(modules_alive, "before the end of the run", opts.log_dir)
            for name, proc in modules_alive:
                if proc.poll() is not None:
                    dead.add(name)
                    fault_log.process_exit(name, proc.returncode, sim_t, name in injected)
                    print(f"hdforce: fault: {name} exited with status {proc.returncode} at "
                          f"t = {sim_t:.3f} s; the bridge brakes it and the run goes on",
                          file=sys.stderr)
            rejoin.step(sim_t, children, dead)
            # The bookkeeping above (a waitpid per child) runs every BOOKKEEPING_PERIOD;
            # in between, every message is dispatched (one per spin_once).
            book = time.monotonic() + BOOKKEEPING_PERIOD
            executor.spin_once(timeout_sec=0.05)
            while time.monotonic() < book and not interrupted["flag"]:
                executor.spin_once(timeout_sec=0.01)
            if opts.probe is not None:
                opts.probe(monitor)
            progress.update(max(0, monitor.last_clock_ns) / NS_PER_S)
        # Drain what is still in flight: at least DRAIN_S, and across processes until the
        # bridge's final /sim/status (the only one with its latency histogram) is in and,
        # when the run records the encoders, every encoder message it published, up to
        # DRAIN_MAX_S. Under floods of foreign messages (tests/test_faults_hostile.py) the
        # runner once stopped after 0.5 s with the status of 867 of the run's 1,001 cycles,
        # and once with the last 108 samples of every encoder topic still in flight.
        t0 = time.monotonic()
        while True:
            waited = time.monotonic() - t0
            final = bridge is not None or (
                "latency_histogram" in monitor.status
                and (opts.mode == "realtime" or not recording_figures(
                    monitor.status, monitor.counts, encoder_topics)["encoder_messages_lost"]))
            if waited >= DRAIN_MAX_S or (waited >= DRAIN_S and final):
                break
            executor.spin_once(timeout_sec=0.02)
        progress.done()
        if bridge is not None and bridge.failure:
            raise RunError(f"sim_bridge: {bridge.failure}")
        if not opts.in_process and children[-1][1].returncode != 0:
            if "sim_bridge" in injected:
                raise RunError("sim_bridge was killed (injected fault): the run cannot go on "
                               "without its simulator")
            _check_children(children[-1:], "", opts.log_dir)
        record = monitor.record()
        if record.time.size == 0:
            raise RunError("no sample was recorded (did the bridge start?)")
        status = dict(monitor.status)
        if bridge is not None:
            status.update({k: str(v) for k, v in bridge.counters.items()})
            status["safe_state"] = ",".join(bridge.safe_state)
        span = monitor.wall_span
        sim_span = float(record.time[-1] - record.time[0])
        missed = sum(_int(status.get(k)) for k in ("timeouts", "missing", "late"))
        loop = {
            "mode": opts.mode,
            "processes": processes,
            "cycles": _int(status.get("samples_published")) or int(record.time.size),
            "real_time_factor": sim_span / span if span and span > 0 else math.nan,
            "missed_commands": missed,
            "wall_time_s": time.monotonic() - wall0,
            "cpu_us_per_cycle": cpu.per_cycle(config.simulation.control_period),
            "scheduling": cpu.scheduling,
            **latency_figures(status),
            "recording": recording_figures(status, monitor.counts, encoder_topics,
                                           monitor.streams.conflicting_samples),
            "bridge_counters": status,
        }
        for line in recording_warnings(loop["recording"]):
            print(f"hdforce: warning: {line}", file=sys.stderr)
        brakes = list(bridge.faults) if bridge is not None else parse_brakes(status)
        faults = fault_log.merge(brakes)
        loop["faults"] = len(faults)
        if opts.rejoin:
            # the release's sample as the bridge recorded it in its brake (the runner's own
            # view of /clock when the enable answer came may be a sample later)
            released = {b["joint"]: b["released_t"] for b in brakes if "released_t" in b}
            loop["rejoin"] = {j: {"restarted_t": rejoin.restarted_at.get(j, math.nan),
                                  "enabled_t": released.get(
                                      j, rejoin.enabled_at.get(j, math.nan)),
                                  "enable_refused": rejoin.refused.get(j, 0)}
                              for j in opts.rejoin}
        monitor.set_loop(loop)
        monitor.set_faults(faults)
        return RunResult(record=record, loop=loop, status=status,
                         bag_path=opts.bag_path, faults=faults)
    finally:
        for _, proc in children:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for _, proc in children:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for f in logs:
            f.close()
        if monitor is not None:
            monitor.close()
        for node in [*modules, bridge, monitor]:
            if node is not None:
                node.destroy_node()
        executor.shutdown()
        if ctx.ok():
            rclpy.shutdown(context=ctx)
        for s, h in old_handlers.items():
            signal.signal(s, h)
        if key_dir is not None:
            import shutil

            shutil.rmtree(key_dir, ignore_errors=True)


def _start_rejoin(opts: RunOptions, name: str, logs: list[Any]) -> subprocess.Popen[bytes]:
    """Start joint ``name``'s module again, with ``--rejoin`` (log ``<name>.rejoin.log``)."""
    args = _module_args(opts, name)
    k = args.index("--ros-args")
    out: Any = subprocess.DEVNULL
    if opts.log_dir is not None:
        out = open(opts.log_dir / f"{name}.rejoin.log", "wb")
        logs.append(out)
    return subprocess.Popen([*_prefix(opts, name), sys.executable, "-m",
                             "hdforce.nodes.joint_module_main", *args[:k], "--rejoin", *args[k:]],
                            env=child_env(), stdout=out, stderr=subprocess.STDOUT)


def _check_children(children: list[tuple[str, subprocess.Popen[bytes]]], when: str,
                    log_dir: Path | None) -> None:
    """RunError naming the first child that has exited (with its log file)."""
    for name, proc in children:
        if proc.poll() is not None:
            where = f" (see {log_dir / name}.log)" if log_dir else ""
            raise RunError(f"{name} exited with status {proc.returncode}"
                           f"{' ' + when if when else ''}{where}")


def _int(value: str | None) -> int:
    try:
        return int(value) if value is not None else 0
    except ValueError:
        return 0


# ---------------------------------------------------------------------------------------------
# Free-space baseline (eq. 15)

_SIM_SOURCES = ("model.py", "passive.c", "passive.py", "physics.py")
_LAW_SOURCES = ("control_law.py", "estimator.py", "baseline.py", "rbf.py", "rbf_centers.py",
                "reference.py", "lmi.py", "dynamics.py", "harmonic_drive.py", "kinematics.py",
                "config/controller.py")   # the controller's defaults (not in the raw YAML)


def cache_dir() -> Path:
    """``$HDFORCE_CACHE_DIR`` or ``~/.cache/hdforce``."""
    env = os.environ.get("HDFORCE_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "hdforce"


def baseline_key(config: Config, duration: float) -> str:
    """Key of the free-space baseline: everything that shapes the free-space motion."""
    h = hashlib.sha256()
    # The constraint too: the free-space run follows the same reference, whose on-constraint
    # module is solved from the constraint's geometry.
    h.update(config.fingerprint("plant", "nominal", "constraint", "task", "initial_state",
                                "simulation", "controller").encode())
    h.update(repr(float(duration)).encode())
    core = Path(__file__).resolve().parent.parent
    import hdforce_sim

    sim = Path(hdforce_sim.__file__).resolve().parent
    for p in [*(core / name for name in _LAW_SOURCES),
              *(sim / name for name in _SIM_SOURCES)]:
        if p.exists():
            h.update(p.read_bytes())
    gf = config.controller.gains_file
    if gf is not None:
        gp = Path(gf) if Path(gf).is_absolute() else Path(config.path).resolve().parent / gf
        if gp.exists():
            h.update(gp.read_bytes())
    return h.hexdigest()[:20]


def _calibrated(config: Config, joint: str) -> bool:
    """Whether ``joint``'s estimator was told a calibrated drive: a kinematic-error model or a
    hysteresis element (neither is on a data sheet)."""
    hd = config.nominal.module(joint).harmonic_drive
    return bool(hd.kinematic_error) or hd.hysteresis.torque > 0.0


def baseline_from_record(config: Config, record: RunRecord, key: str) -> FreeSpaceBaseline:
    """τ_free per joint over time from a free-space run's telemetry (the modules' own τ̂);
    the joints whose estimator was told a calibrated drive (a kinematic error or a hysteresis
    element) through the
    zero-phase low-pass ``controller.estimator.baseline_filter_hz``, which, with
    ``baseline_friction_step``, keeps their link's Coulomb friction step out of the filter
    (:meth:`FreeSpaceBaseline.low_passed`, :func:`coulomb_step_shapes`;
    docs/calibration.md)."""
    ok = np.all(np.isfinite(record.tau_hat), axis=1)
    if not np.any(ok):
        raise RunError("the free-space run produced no torque estimates")
    raw = FreeSpaceBaseline.from_samples(record.time[ok], record.tau_hat[ok],
                                         list(config.joint_names), key)
    calibrated = [j for j in config.joint_names if _calibrated(config, j)]
    est = config.controller.estimator
    steps = None
    if est.baseline_friction_step and calibrated and est.baseline_filter_hz > 0.0:
        steps = coulomb_step_shapes(config, raw.time, calibrated)
    return raw.low_passed(est.baseline_filter_hz, calibrated, steps=steps)


def ensure_baseline(config: Config, duration: float, *, gains_file: Path | None = None,
                    in_process: bool = False, force: bool = False, progress: bool = True,
                    log: Callable[[str], None] = print,
                    calibration_file: Path | None = None) -> Path:
    """The cached free-space baseline for ``config`` and ``duration``; run it when missing.

    The free-space run is always lockstep (deterministic), with the constraint removed and
    force control off.
    """
    key = baseline_key(config, duration)
    path = cache_dir() / "baselines" / f"{config.name}-{key}.npz"
    if path.exists() and not force:
        return path
    log(f"free-space baseline: running {config.name} in free space for {duration:g} s "
        f"(cached in {path})")
    result = run_graph(RunOptions(config=config, duration=duration, mode="lockstep",
                                  in_process=in_process, free_space=True,
                                  gains_file=gains_file, progress=progress,
                                  calibration_file=calibration_file))
    baseline = baseline_from_record(config, result.record, key)
    path.parent.mkdir(parents=True, exist_ok=True)
    baseline.save(path)      # written aside and renamed (FreeSpaceBaseline.save)
    return path


"""``hdforce run`` and ``hdforce calibrate``: the paper's section 5 as a distributed ROS 2 run.

    hdforce run --config CONFIG --duration S --out DIR [--mode lockstep|realtime] [--in-process]
                [--window T0 T1] [--no-bag] [--storage mcap|sqlite3] [--hosts localhost|netns]
                [--kill NODE@T] [--cut-link NODE@T] [--rejoin-after S] [--enable-after S]
    hdforce calibrate --config CONFIG [--duration S] [--force]

``run`` synthesizes (or loads) the gains, makes sure the free-space baseline of eq. 15 exists
(``calibrate`` makes it; it is cached by configuration content), starts the bridge and one process
per joint module (or everything in this process with ``--in-process``), records the run to
``DIR/bag``, and writes ``DIR/metrics.json``, the figures ``DIR/*.png`` and a summary table.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path
from typing import Any

from hdforce.config import Config, load_config
from hdforce.errors import HdforceError
from hdforce.scheduling import Scheduling, parse_cpus


def _fmt(x: float, scale: float = 1.0, digits: int = 4) -> str:
    return "nan" if not math.isfinite(x) else f"{x * scale:.{digits}g}"


def summary_table(metrics: dict[str, Any]) -> str:
    """A plain-text table of the main figures of a run."""
    lines = [f"{metrics['config']} ({metrics['law']}), window "
             f"[{metrics['window_s'][0]:g}, {metrics['window_s'][1]:g}] s, "
             f"{metrics['loop']['mode']}, {metrics['loop']['processes']} process(es)"]
    f = metrics["force_error_n"]
    lines.append(f"  force error            max {_fmt(f['max'])} N   rms {_fmt(f['rms'])} N")
    for j, s in metrics["position_error_rad"].items():
        lines.append(f"  {j:<8} position error max {_fmt(s['max'], 1e3)} mrad   rms "
                     f"{_fmt(s['rms'], 1e3)} mrad")
    for j, s in metrics["torque_estimate_error_nm"].items():
        lines.append(f"  {j:<8} torque est. err max {_fmt(s['max'])} N·m   rms "
                     f"{_fmt(s['rms'])} N·m ({_fmt(s['rms_percent_of_peak'], 1, 3)} % of peak "
                     f"{_fmt(s['peak_true_torque'], 1, 4)} N·m)")
        causes = metrics.get("torque_estimate_causes", {}).get(j)
        if causes:
            lines.append(f"  {j:<8}   causes (rms, % of peak): " + ", ".join(
                f"{name.replace('_', ' ')} {_fmt(c['rms_percent_of_peak'], 1, 3)}"
                for name, c in causes.items()))
    for j, s in metrics.get("velocity_estimate_error_rad_s", {}).items():
        lines.append(f"  {j:<8} velocity est. err max {_fmt(s['max'])} rad/s   rms "
                     f"{_fmt(s['rms'])} rad/s")
    lp = metrics["loop"]
    lines.append(f"  loop: {lp['cycles']} cycles, real-time factor "
                 f"{_fmt(lp['real_time_factor'], 1, 3)}, missed commands "
                 f"{lp['missed_commands']}")
    for fault in metrics.get("faults", []):
        lines.append(f"  fault: {fault['node']} at t = {fault['t']:.3f} s: {fault['what']}; "
                     f"{fault['response']}")
    return "\n".join(lines)


def execute_run(config: Config, duration: float, out: Path, *, mode: str = "lockstep",
                in_process: bool = False, window: tuple[float, float] | None = None,
                bag: bool = True, storage: str = "mcap", progress: bool = True,
                log: Any = print, stop_on_fault: bool = False,
                kill_at: dict[str, float] | None = None, hosts: str = "localhost",
                cut_link_at: dict[str, float] | None = None,
                rejoin: dict[str, tuple[float, float]] | None = None,
                calibration: Path | None = None,
                scheduling: dict[str, Scheduling] | None = None,
                cpu_parts: bool = False) -> dict[str, Any]:
    """Run the task once and write metrics, figures and the bag into ``out``; the metrics.

    ``calibration`` (``hdforce identify``'s output) is overlaid on ``config``'s nominal
    parameters for every module (and for the free-space baseline they use).
    """
    from hdforce.controller_gains import gains_for
    from hdforce.evaluation import compute_metrics, plot_latency, plot_run
    from hdforce.gains import save_gains
    from hdforce.nodes.graph import RunOptions, ensure_baseline, run_graph
    from hdforce.reference import TaskReference

    # The task's references against the constraint (e.g. an on_constraint reference with no
    # constraint): one line here, not a module that exits while starting.
    TaskReference(config)
    out.mkdir(parents=True, exist_ok=True)
    if calibration is not None:
        from hdforce.calibration import apply_calibration

        config = apply_calibration(config, calibration)
        log(f"calibration: {calibration} overlaid on the nominal parameters")
    gains = gains_for(config)
    gains_path = out / "gains.yaml"
    save_gains(gains, gains_path)
    log(f"gains: gamma {gains.gamma:.4g}, independent H-inf norm {gains.hinf_norm:.4g} "
        f"({gains_path})")
    baseline = None
    if config.constraint.active:
        baseline = ensure_baseline(config, duration, gains_file=gains_path,
                                   in_process=in_process, progress=progress, log=log,
                                   calibration_file=calibration)
    bag_path = out / "bag" if bag else None
    if bag_path is not None and bag_path.exists():
        shutil.rmtree(bag_path)
    log(f"run: {config.name}, {duration:g} s, {mode}, "
        f"{'in one process' if in_process else 'one process per node'}")
    opts = RunOptions(config=config, duration=duration, mode=mode, in_process=in_process,
                      gains_file=gains_path, baseline_file=baseline, bag_path=bag_path,
                      storage=storage, progress=progress, log_dir=out / "logs",
                      stop_on_fault=stop_on_fault, kill_at=dict(kill_at or {}),
                      cut_link_at=dict(cut_link_at or {}), rejoin=dict(rejoin or {}),
                      calibration_file=calibration, scheduling=dict(scheduling or {}),
                      cpu_parts=cpu_parts)
    if hosts == "netns":
        import dataclasses

        from hdforce import netns

        if in_process:
            raise HdforceError("--hosts netns needs one process per node (not --in-process)")
        with netns.namespaces([*config.joint_names, "sim_bridge", "recorder"]) as plan:
            log(f"hosts: one network namespace per node, {plan.prefix}* on {plan.subnet} "
                f"(bridge br0 in {plan.switch}), discovery SUBNET inside")
            result = run_graph(dataclasses.replace(opts, netns=plan))
    else:
        if cut_link_at:
            raise HdforceError("--cut-link needs --hosts netns")
        result = run_graph(opts)
    t1 = float(result.record.time[-1])
    win = window if window is not None else (min(5.0, t1), t1)
    metrics = compute_metrics(config, result.record, win, result.loop, result.faults)
    metrics["duration_s"] = duration
    metrics["baseline_file"] = str(baseline) if baseline else None
    metrics["calibration_file"] = str(calibration) if calibration else None
    metrics["bag"] = str(bag_path) if bag_path else None
    metrics["figures"] = [str(p) for p in [*plot_run(config, result.record, out),
                                           *plot_latency(result.loop, out)]]
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str) + "\n")
    return metrics


def _check_duration(duration: float) -> None:
    if not (math.isfinite(duration) and duration > 0):
        raise HdforceError(f"--duration must be a finite number of seconds > 0, got {duration}")


def _parse_kills(items: list[str], joints: tuple[str, ...], option: str = "--kill"
                 ) -> dict[str, float]:
    """``["joint2@25"]`` -> ``{"joint2": 25.0}``; a one-line HdforceError when malformed."""
    out: dict[str, float] = {}
    for item in items:
        node, sep, t = item.partition("@")
        try:
            when = float(t)
        except ValueError:
            when = math.nan
        if not sep or node not in joints or not (math.isfinite(when) and when >= 0):
            raise HdforceError(f"{option} {item!r}: expected NODE@T with NODE one of "
                               f"{', '.join(joints)} and T >= 0 simulation seconds")
        out[node] = when
    return out


def parse_scheduling(priority: int | None, affinity: list[str],
                     joints: tuple[str, ...]) -> dict[str, Scheduling]:
    """The loop nodes' scheduling requests of ``--rt-priority P`` (every loop node: the bridge
    and each module) and ``--cpu-affinity NODE=CPUS`` (repeatable); a one-line HdforceError
    when malformed."""
    nodes = ("sim_bridge", *joints)
    cpus: dict[str, tuple[int, ...]] = {}
    for item in affinity:
        node, sep, text = item.partition("=")
        if not sep or node not in nodes:
            raise HdforceError(f"--cpu-affinity {item!r}: expected NODE=CPUS with NODE one of "
                               f"{', '.join(nodes)}")
        try:
            cpus[node] = parse_cpus(text)
        except HdforceError as exc:
            raise HdforceError(f"--cpu-affinity {item!r}: {exc}") from None
    if priority is None and not cpus:
        return {}
    try:
        return {n: Scheduling(priority, cpus.get(n)) for n in nodes}
    except HdforceError as exc:
        raise HdforceError(f"--rt-priority {priority}: {exc}") from None


class _RunCommand:
    def add_parser(self, subparsers: Any) -> None:
        p = subparsers.add_parser("run", help="run the task on the distributed node graph",
                                  description=__doc__.split("\n\n")[0])
        p.add_argument("--config", required=True)
        p.add_argument("--duration", type=float, default=20.0, help="simulation seconds")
        p.add_argument("--out", required=True, help="output directory")
        p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
        p.add_argument("--in-process", action="store_true",
                       help="all nodes in this process on one executor")
        p.add_argument("--window", type=float, nargs=2, metavar=("T0", "T1"),
                       help="evaluation window (s); default [5, duration]")
        p.add_argument("--no-bag", action="store_true", help="do not record a bag")
        p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
        p.add_argument("--quiet", action="store_true", help="no progress bar")
        p.add_argument("--stop-on-fault", action="store_true",
                       help="a joint module that dies ends the run (exit 2); by default the "
                            "bridge brakes it, the run goes on and metrics.json lists the fault")
        p.add_argument("--calibration", default=None, metavar="CALIBRATION.yaml",
                       help="`hdforce identify` output: overlay it on every module's nominal "
                            "parameters")
        p.add_argument("--kill", action="append", default=[], metavar="NODE@T",
                       help="fault injection: SIGKILL node NODE (joint name) at simulation "
                            "time T s (repeatable)")
        p.add_argument("--hosts", choices=("localhost", "netns"), default="localhost",
                       help="netns: every node in a network namespace of its own, created for "
                            "the run and removed afterwards (needs root)")
        p.add_argument("--cut-link", action="append", default=[], metavar="NODE@T",
                       help="with --hosts netns: cut joint NODE's link at simulation time T s")
        p.add_argument("--rejoin-after", type=float, default=None, metavar="S",
                       help="with --kill: restart each killed module with --rejoin S "
                            "simulation seconds after its kill")
        p.add_argument("--enable-after", type=float, default=1.0, metavar="S",
                       help="with --rejoin-after: call the bridge's /<joint>/enable S "
                            "simulation seconds after the restart (default 1)")
        p.add_argument("--rt-priority", type=int, default=None, metavar="P",
                       help="run the bridge and every module with SCHED_FIFO priority P "
                            "(1-99) where permitted; the recorder stays below")
        p.add_argument("--cpu-parts", action="store_true",
                       help="measure each loop node's CPU per cycle by part (executor, take, "
                            "law/physics, publish) into metrics.json loop.cpu_parts_us "
                            "(docs/realtime.md; costs a few µs per cycle)")
        p.add_argument("--cpu-affinity", action="append", default=[], metavar="NODE=CPUS",
                       help="pin a loop node (sim_bridge or a joint) to CPUS, e.g. "
                            "sim_bridge=1 (repeatable)")

    def run(self, args: argparse.Namespace) -> int:
        _check_duration(args.duration)
        if args.window is not None and not (math.isfinite(args.window[0]) and
                                            math.isfinite(args.window[1]) and
                                            args.window[0] < args.window[1]):
            raise HdforceError(f"--window must be two finite times T0 < T1, got "
                               f"{args.window[0]} {args.window[1]}")
        config = load_config(args.config)
        kill_at = _parse_kills(args.kill, config.joint_names)
        cuts = _parse_kills(args.cut_link, config.joint_names, "--cut-link")
        rejoin: dict[str, tuple[float, float]] = {}
        if args.rejoin_after is not None:
            for v, name in ((args.rejoin_after, "--rejoin-after"),
                            (args.enable_after, "--enable-after")):
                if not (math.isfinite(v) and v > 0):
                    raise HdforceError(f"{name} must be a finite number of seconds > 0, got {v}")
            if not kill_at:
                raise HdforceError("--rejoin-after needs --kill NODE@T")
            rejoin = {j: (t + args.rejoin_after, t + args.rejoin_after + args.enable_after)
                      for j, t in kill_at.items()}
        scheduling = parse_scheduling(args.rt_priority, args.cpu_affinity, config.joint_names)
        if scheduling and args.in_process:
            raise HdforceError("--rt-priority/--cpu-affinity need one process per node "
                               "(not --in-process)")
        if args.cpu_parts and (args.in_process or args.hosts == "netns"):
            raise HdforceError("--cpu-parts needs one process per node on this host (not "
                               "--in-process or --hosts netns)")
        out = Path(args.out)
        metrics = execute_run(config, args.duration, out, mode=args.mode,
                              in_process=args.in_process,
                              window=tuple(args.window) if args.window else None,
                              bag=not args.no_bag, storage=args.storage,
                              progress=not args.quiet, stop_on_fault=args.stop_on_fault,
                              kill_at=kill_at, hosts=args.hosts, cut_link_at=cuts,
                              rejoin=rejoin, scheduling=scheduling, cpu_parts=args.cpu_parts,
                              calibration=Path(args.calibration) if args.calibration else None)
        print(summary_table(metrics))
        print(f"metrics: {out / 'metrics.json'}")
        print(f"figures: {', '.join(metrics['figures'])}")
        if metrics.get("bag"):
            print(f"bag: {metrics['bag']}")
        sys.stdout.flush()
        return 0


class _CalibrateCommand:
    def add_parser(self, subparsers: Any) -> None:
        p = subparsers.add_parser(
            "calibrate", help="record the free-space baseline of eq. 15 (cached)",
            description="Run the task in free space and cache the modules' torque estimates "
                        "as the baseline tau_free of eq. 15.")
        p.add_argument("--config", required=True)
        p.add_argument("--duration", type=float, default=20.0)
        p.add_argument("--force", action="store_true", help="re-run even when cached")
        p.add_argument("--in-process", action="store_true")

    def run(self, args: argparse.Namespace) -> int:
        from hdforce.controller_gains import gains_for
        from hdforce.gains import save_gains
        from hdforce.nodes.graph import cache_dir, ensure_baseline

        _check_duration(args.duration)
        config = load_config(args.config)
        gains_path = cache_dir() / "gains" / f"{config.name}-{config.fingerprint()}.yaml"
        gains_path.parent.mkdir(parents=True, exist_ok=True)
        save_gains(gains_for(config), gains_path)
        path = ensure_baseline(config, args.duration, gains_file=gains_path,
                               in_process=args.in_process, force=args.force)
        print(f"baseline: {path}")
        return 0


RUN = _RunCommand()
CALIBRATE = _CalibrateCommand()

"""Console script ``hdforce-sim-bridge``: run :class:`~hdforce_sim.bridge_node.SimBridgeNode`.

Usage::

    hdforce-sim-bridge --config config/config_a.yaml [--mode lockstep|realtime]
                       [--duration SIM_S] [--command-timeout WALL_S]
                       [--startup-timeout WALL_S] [--no-ground-truth] [--free-space]
                       [--link-key-file KEY] [--sched-fifo P] [--cpus CPUS]
                       [--ros-args -p name:=value ...]

``--sched-fifo P`` and ``--cpus CPUS`` ask for a SCHED_FIFO priority and a CPU set
(:mod:`hdforce.scheduling`), applied before rclpy starts where the OS permits; where it does not,
one line says so and the bridge runs on with the default scheduler.

Exit status: 0 when ``duration`` is reached or on SIGINT/SIGTERM (node destroyed, context shut
down); 2 on a bad configuration or parameter, printed as one line on stderr (no traceback);
1 when the physics diverged (one line).
The discovery range defaults to LOCALHOST (:func:`hdforce.ros_common.ensure_local_discovery`).
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Sequence
from types import FrameType
from typing import Any, NoReturn

from hdforce.scheduling import single_threaded_math

single_threaded_math()   # before numpy is imported (hdforce.scheduling.MATH_THREADS_ENV)
from hdforce.errors import HdforceError, first_line  # noqa: E402
from hdforce.ros_common import ensure_local_discovery, make_executor  # noqa: E402
from hdforce.scheduling import add_scheduling_arguments, apply_from_args  # noqa: E402


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (exit status 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="hdforce-sim-bridge",
                description="MuJoCo simulation bridge of hdforce (ROS 2).")
    p.add_argument("--config", help="configuration file (else the 'config' parameter)")
    p.add_argument("--mode", choices=("lockstep", "realtime"))
    p.add_argument("--duration", type=float, help="simulation seconds; 0 = forever")
    p.add_argument("--command-timeout", type=float, help="wall seconds before the safe state")
    p.add_argument("--startup-timeout", type=float,
                   help="wall seconds to wait for the first commands")
    p.add_argument("--no-ground-truth", action="store_true", help="do not publish /sim/*")
    p.add_argument("--truth-decimation", type=int,
                   help="publish /sim/* ground truth and /clock every N samples")
    p.add_argument("--wait-for-recorder", action="store_true",
                   help="start only when a recorder subscribes to every topic")
    p.add_argument("--recorder-evaluation-only", action="store_true",
                   help="with --wait-for-recorder: the recorder takes only the evaluation "
                        "topics (not the encoders), as in a real-time run")
    p.add_argument("--free-space", action="store_true",
                   help="simulate without the constraint (free-space baseline runs)")
    p.add_argument("--link-key-file",
                   help="the run's link key: accept only commands tagged with it and tag the "
                        "encoder samples (docs/threat_model.md)")
    add_scheduling_arguments(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (see the module docstring)."""
    ensure_local_discovery()
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.signals import SignalHandlerOptions
    from rclpy.utilities import remove_ros_args

    full = list(sys.argv if argv is None else ["hdforce-sim-bridge", *argv])
    args = _parser().parse_args(remove_ros_args(full)[1:])
    try:   # before rclpy.init: the middleware's threads inherit the policy
        for line in apply_from_args(args, "sim_bridge"):
            print(f"hdforce-sim-bridge: {line}", file=sys.stderr)
    except HdforceError as exc:
        print(f"hdforce-sim-bridge: {exc}", file=sys.stderr)
        return 2
    stop = {"requested": False}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop["requested"] = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rclpy.init(args=full, signal_handler_options=SignalHandlerOptions.NO)
    node: Any = None
    status = 0
    try:
        from hdforce.config import load_config
        from hdforce_sim.bridge_node import SimBridgeNode

        config = load_config(args.config) if args.config else None
        params: dict[str, Any] = {}
        if args.mode:
            params["mode"] = args.mode
        if args.duration is not None:
            params["duration"] = args.duration
        if args.command_timeout is not None:
            params["command_timeout"] = args.command_timeout
        if args.startup_timeout is not None:
            params["startup_timeout"] = args.startup_timeout
        if args.truth_decimation is not None:
            params["truth_decimation"] = args.truth_decimation
        if args.wait_for_recorder:
            params["wait_for_recorder"] = True
        if args.recorder_evaluation_only:
            params["recorder_takes_loop"] = False
        if args.no_ground_truth:
            params["publish_ground_truth"] = False
        if args.link_key_file:
            params["link_key_file"] = args.link_key_file
        node = SimBridgeNode(config, constrained=not args.free_space, **params)
        executor = make_executor()
        executor.add_node(node)
        while not stop["requested"] and not node.finished and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        if stop["requested"] and not node.finished:
            node.get_logger().info("signal received: stopping")
            node.finish()
        if node.failure is not None:
            print(f"hdforce-sim-bridge: {node.failure}", file=sys.stderr)
            status = 1
    except HdforceError as exc:
        print(f"hdforce-sim-bridge: {exc}", file=sys.stderr)
        status = 2
    except ParameterException as exc:  # e.g. a parameter of the wrong type from --ros-args
        print(f"hdforce-sim-bridge: parameter: {type(exc).__name__}: {first_line(exc)}",
              file=sys.stderr)
        status = 2
    except Exception as exc:  # a runtime failure: one line, exit 1, never a traceback
        print(f"hdforce-sim-bridge: runtime failure: {type(exc).__name__}: {first_line(exc)}",
              file=sys.stderr)
        status = 1
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for s, h in old.items():
            signal.signal(s, h)
    return status


if __name__ == "__main__":
    sys.exit(main())

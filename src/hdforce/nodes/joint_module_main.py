"""``hdforce-joint-module``: run one joint module's lifecycle node in its own process.

    hdforce-joint-module --config CONFIG --joint joint1 [--gains G.yaml] [--baseline B.npz]
                         [--free-space] [--no-autostart] [--link-key-file KEY] [--rejoin]
                         [--calibration CALIBRATION.yaml] [--sched-fifo P] [--cpus CPUS]
                         [--ros-args ...]

By default the node configures and activates itself; ``--no-autostart`` leaves it unconfigured
for a lifecycle manager. ``--ros-args --params-file P.yaml`` works as usual (parameters: joint,
config, gains_file, baseline_file, free_space, telemetry_decimation, rejoin,
calibration_file). Exits 0 on SIGINT/SIGTERM (at the latest 10 s after it, even when the
shutdown hangs; at once on a second signal), 2 with one line when the configuration, gains,
baseline or calibration are bad. ``--rejoin``: join a running graph
(:mod:`hdforce.nodes.joint_module`, "Brake and rejoin"). ``--sched-fifo P``/``--cpus CPUS``: a
SCHED_FIFO priority and CPU set where the OS permits (:mod:`hdforce.scheduling`; one line where
not, and the module runs on with the default scheduler); a malformed value exits 2.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import sys
from types import FrameType


def main(argv: list[str] | None = None) -> int:
    from hdforce.scheduling import single_threaded_math

    single_threaded_math()   # before numpy is imported (hdforce.scheduling.MATH_THREADS_ENV)
    import rclpy
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.logging import LoggingSeverity  # type: ignore[attr-defined]
    from rclpy.signals import SignalHandlerOptions

    from hdforce.errors import first_line
    from hdforce.nodes.joint_module import JointModuleNode
    from hdforce.ros_common import ensure_local_discovery, make_executor
    from hdforce.scheduling import SchedulingError, add_scheduling_arguments, apply_from_args

    args_in = sys.argv[1:] if argv is None else argv
    ros_args: list[str] = []
    if "--ros-args" in args_in:
        k = args_in.index("--ros-args")
        args_in, ros_args = args_in[:k], args_in[k:]
    parser = argparse.ArgumentParser(prog="hdforce-joint-module", description=__doc__.split(
        "\n")[0])
    parser.add_argument("--config", default="", help="configuration YAML")
    parser.add_argument("--joint", default="", help="module name, e.g. joint1")
    parser.add_argument("--gains", default="", help="gains YAML (default: synthesize)")
    parser.add_argument("--baseline", default="", help="free-space baseline .npz")
    parser.add_argument("--free-space", action="store_true",
                        help="no force control (records the baseline)")
    parser.add_argument("--no-autostart", action="store_true",
                        help="do not configure and activate")
    parser.add_argument("--calibration", default="",
                        help="calibration YAML from `hdforce identify`, overlaid on nominal")
    parser.add_argument("--link-key-file", default="",
                        help="the run's link key: accept only encoder samples tagged with it "
                             "and tag the commands (docs/threat_model.md)")
    parser.add_argument("--rejoin", action="store_true",
                        help="join a running graph: synchronize on its samples, hold "
                             "(bumpless) until the bridge's /<joint>/enable releases the brake")
    add_scheduling_arguments(parser)
    args = parser.parse_args(args_in)
    if args.joint and not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", args.joint):
        print(f"hdforce-joint-module: --joint {args.joint!r}: a joint name is letters, digits "
              f"and _ starting with a letter (it names ROS topics)", file=sys.stderr)
        return 2

    try:   # before rclpy.init: the middleware's threads inherit the policy
        for line in apply_from_args(args, args.joint or "joint module"):
            print(f"hdforce-joint-module: {line}", file=sys.stderr)
    except SchedulingError as exc:
        print(f"hdforce-joint-module: {exc}", file=sys.stderr)
        return 2
    ensure_local_discovery()
    rclpy.init(args=["hdforce-joint-module", *ros_args],
               signal_handler_options=SignalHandlerOptions.NO)
    stop = {"flag": False}

    def _stop(signum: int, frame: FrameType | None) -> None:
        # A second signal, or a shutdown that hangs (DDS teardown with the peers gone) for
        # 10 s, ends the process anyway: a module must never outlive a SIGTERM.
        if stop["flag"]:
            os._exit(128 + signum)
        stop["flag"] = True
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.alarm(10)

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    node = None
    code = 0
    try:
        try:
            from rclpy.parameter import Parameter


            overrides = [Parameter("rejoin", value=True)] if args.rejoin else []
            if args.calibration:
                overrides.append(Parameter("calibration_file", value=args.calibration))
            if args.link_key_file:
                overrides.append(Parameter("link_key_file", value=args.link_key_file))
            node = JointModuleNode(args.joint, args.config, args.gains, args.baseline,
                                   args.free_space, parameter_overrides=overrides)
        except Exception as exc:  # e.g. an invalid node name from --joint, a mistyped -p
            print(f"hdforce-joint-module: {type(exc).__name__}: {first_line(exc)}",
                  file=sys.stderr)
            return 2
        if not args.no_autostart:
            # The failure is printed once, below, as the command's one line.
            node.get_logger().set_level(LoggingSeverity.FATAL)
            ok = node.trigger_configure() == TransitionCallbackReturn.SUCCESS
            node.get_logger().set_level(LoggingSeverity.INFO)
            if not ok:
                print(f"hdforce-joint-module: {node.last_error}", file=sys.stderr)
                return 2
            node.trigger_activate()
        executor = make_executor()
        executor.add_node(node)
        while not stop["flag"] and rclpy.ok():  # type: ignore[attr-defined]
            executor.spin_once(timeout_sec=0.1)
        node.get_logger().info(node.summary())
    except Exception as exc:  # a runtime failure: one line, exit 1
        print(f"hdforce-joint-module: runtime failure: {type(exc).__name__}: "
              f"{first_line(exc)}", file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():  # type: ignore[attr-defined]
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())

"""The ``hdforce`` command (console script ``hdforce.cli:main``).

Subcommands are registered in :data:`COMMANDS`: name -> (target, one-line help). A target is
``"module"`` or ``"module:attr"``; the module (or the object ``attr`` in it) provides

``add_parser(subparsers) -> None``
    adds the subcommand's parser: ``subparsers.add_parser(name, help=...)`` and its options;
``run(args: argparse.Namespace) -> int``
    does the work and returns the exit status (0 success, 1 runtime failure).

Only the module of the chosen subcommand is imported (so ``hdforce gains`` never imports rclpy
or mujoco). To add a subcommand, write its module and add one line to :data:`COMMANDS`.

Errors: :class:`~hdforce.errors.HdforceError` (bad configuration, stale gains, infeasible
synthesis, ...) prints its one-line message to stderr and exits 2; any other exception is a
runtime failure: one line to stderr, exit 1. Never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol

from hdforce.errors import HdforceError, first_line

if TYPE_CHECKING:       # only the chosen subcommand's modules are imported at run time
    from hdforce.config import Config
    from hdforce.gains import Gains


class Subcommand(Protocol):
    """What a subcommand target provides."""

    def add_parser(self, subparsers: Any) -> None: ...

    def run(self, args: argparse.Namespace) -> int: ...


#: name -> (target "module" or "module:attr", one-line help). Keep the order of ``--help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "gains": ("hdforce.cli:GAINS",
              "synthesize the controller gains (LMI, section 4.2) and write them as YAML"),
    "run": ("hdforce.run_cmd:RUN", "run the task on the distributed node graph"),
    "calibrate": ("hdforce.run_cmd:CALIBRATE",
                  "record the free-space baseline of eq. 15 (cached)"),
    "identify": ("hdforce.identify_cmd:IDENTIFY",
                 "identify each module's harmonic drive from its own data (self-calibration)"),
    "record": ("hdforce.bag_cmd:RECORD", "record topics of the running graph to a bag"),
    "replay": ("hdforce.bag_cmd:REPLAY", "replay a bag, or re-drive one joint module from it"),
    "report": ("hdforce.bag_cmd:REPORT", "metrics.json and figures of a run, from its bag"),
    "bag": ("hdforce.bag_cmd:BAG", "bag tools: repair (after a killed recorder), info"),
}


def _load(target: str) -> Subcommand:
    module_name, _, attr = target.partition(":")
    module = importlib.import_module(module_name)
    obj: Subcommand = getattr(module, attr) if attr else module
    return obj


class _GainsCommand:
    """``hdforce gains --config CONFIG [--calibration CAL.yaml] [--out GAINS.yaml] [--no-loop]``.

    After the synthesis, each module's sampled loop is checked (:mod:`hdforce.loop_stability`:
    spectral radius, gain and delay margins at 8 points of the task) and one ``loop:`` line
    per module is printed and written to the gains file's ``loop`` section, followed by the
    same check with the link held by the constraint, on the plant's true parameters, and on
    the drive stiffened by its hysteresis element (the plant's; a calibrated module's own).
    ``--calibration`` overlays ``hdforce identify``'s output on the nominal parameters first,
    as ``hdforce run --calibration`` does: the loop that run will drive.
    """

    def add_parser(self, subparsers: Any) -> None:
        p = subparsers.add_parser("gains", help=COMMANDS["gains"][1],
                                  description=COMMANDS["gains"][1])
        p.add_argument("--config", required=True, help="configuration YAML")
        p.add_argument("--calibration", default=None, metavar="CALIBRATION.yaml",
                       help="hdforce identify's output, overlaid on the nominal parameters "
                            "(the loop is checked with the calibrated estimator)")
        p.add_argument("--out", default=None,
                       help="gains YAML to write (default: print only)")
        p.add_argument("--no-loop", action="store_true",
                       help="skip the stability check of the sampled loop")

    def run(self, args: argparse.Namespace) -> int:
        import numpy as np

        from hdforce.config import load_config
        from hdforce.gains import save_gains
        from hdforce.lmi import synthesize

        config = load_config(args.config)
        if args.calibration is not None:
            from hdforce.calibration import apply_calibration
            config = apply_calibration(config, args.calibration)
        g = synthesize(config.controller.synthesis)
        loop_lines: list[str] = []
        if not args.no_loop:
            g, loop_lines = _with_loop(config, g)
        if args.out is not None:
            save_gains(g, args.out)
        s = config.controller.synthesis
        print(f"plant: {g.plant}  disc D({s.disc_center:g}, {s.disc_radius:g})  "
              f"fingerprint: {g.fingerprint}")
        print(f"gamma (LMI, {s.gamma_margin:g} x gamma_min = {g.gamma_min:.6g}): {g.gamma:.6g}")
        print(f"closed-loop H-infinity norm (independent, Hamiltonian): {g.hinf_norm:.6g}")
        poles = ", ".join(
            f"{p.real:.4g}" if abs(p.imag) < 1e-12 else f"{p.real:.4g}{p.imag:+.4g}j"
            for p in g.poles)
        print(f"closed-loop eigenvalues (1/s): {poles}")
        ctrl = ", ".join(f"{p.real:.4g}" if abs(p.imag) < 1e-12 else
                         f"{p.real:.4g}{p.imag:+.4g}j" for p in np.linalg.eigvals(g.A_c))
        print(f"controller A_c eigenvalues (1/s): {ctrl}")
        print(f"solve time: {g.solve_time_s * 1e3:.1f} ms ({g.solver}, cvxpy "
              f"{g.cvxpy_version})")
        for line in loop_lines:
            print(line)
        if args.out is not None:
            print(f"wrote {args.out}")
        return 0


def _with_loop(config: Config, g: Gains) -> tuple[Gains, list[str]]:
    """``g`` with its ``loop`` section for ``config`` (:func:`hdforce.loop_stability.
    loop_report`), and the lines to print: one per module and check."""
    import dataclasses

    from hdforce import loop_stability as ls

    section, lines = ls.loop_report(config, g)
    return dataclasses.replace(g, loop=section), lines


GAINS = _GainsCommand()


def _chosen(argv: Sequence[str]) -> str | None:
    for token in argv:
        if token.startswith("-"):
            continue
        return token if token in COMMANDS else None
    return None


def build_parser(argv: Sequence[str]) -> tuple[argparse.ArgumentParser, Subcommand | None]:
    """The top-level parser; only the chosen subcommand's module is imported."""
    parser = argparse.ArgumentParser(
        prog="hdforce",
        description="Torque-sensorless force/position decentralized control (hdforce).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = _chosen(argv)
    target: Subcommand | None = None
    for name, (path, help_text) in COMMANDS.items():
        if name == chosen:
            target = _load(path)
            target.add_parser(sub)
        else:
            sub.add_parser(name, help=help_text, add_help=False)
    return parser, target


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``hdforce`` command; returns the exit status."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    try:
        parser, target = build_parser(args_list)
        args = parser.parse_args(args_list)
        if target is None:  # pragma: no cover - argparse rejects unknown commands first
            parser.error(f"unknown command {args.command!r}")
            return 2
        return int(target.run(args))
    except HdforceError as exc:
        print(f"hdforce: error: {_one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hdforce: interrupted", file=sys.stderr)
        return 130
    except SystemExit as exc:  # argparse: usage errors (2) and --help (0)
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 2)
    except Exception as exc:
        print(f"hdforce: runtime failure: {type(exc).__name__}: {_one_line(str(exc))}",
              file=sys.stderr)
        return 1


def _one_line(text: str) -> str:
    return first_line(text) or "(no message)"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

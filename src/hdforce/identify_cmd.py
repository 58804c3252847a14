"""``hdforce identify``: each module identifies its own harmonic drive (self-calibration).

    hdforce identify --config CONFIG --out calibration.yaml [--duration S] [--in-process]
                     [--no-loop]
    hdforce identify --config CONFIG --bag BAG --out calibration.yaml

Without ``--bag`` it runs an excitation experiment in the graph: lockstep, free space (the
constraint removed), each module tracking its own slow sinusoid of 0.5 rad about its initial
angle (distinct frequencies, so that the load, the deflection and the wave-generator angle all
sweep: 39-52 wave-generator revolutions per module in the default 20 s), records it in
``<out dir>/identify/bag`` and fits. With ``--bag`` it fits a bag that ``hdforce run`` or
``hdforce identify`` recorded (lockstep: the encoders and commands of every sample). Each
module's fit uses that module's own topics only (:mod:`hdforce.identification`). It writes
``calibration.yaml`` (:mod:`hdforce.calibration`) and one figure per module next to it, then
prints the stability check of the calibrated loop (``hdforce gains --calibration``'s lines;
``--no-loop`` skips it): in micro-motion a calibrated estimate is stiffer than the data
sheet's, and its margins are thinner (docs/stability.md, "A calibrated module"). Bad
input (a bag without a module's topics, a corrupt bag, an excitation too weak for K_fo) is one
line and exit 2.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import itertools
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from hdforce.config import Config, load_config, parse_config
from hdforce.errors import BagError, HdforceError
from hdforce.identification import (
    DriveFit,
    IdentificationOptions,
    ModuleRecording,
    fit_curves,
    identify_drive,
)

#: Excitation amplitude about each module's initial angle (rad, link side).
EXCITATION_AMPLITUDE = 0.5
#: Command timeout (wall s) of the excitation run (lockstep).
EXCITATION_COMMAND_TIMEOUT = 30.0
#: Default excitation length (simulation s). 20 s fit K_fo within 0.1 % and the hysteresis
#: element within 7 % of a 30 s excitation's values, in two thirds of its simulated time
#: (docs/calibration.md, "Why 20 s").
EXCITATION_DURATION = 20.0
#: Excitation frequencies (rad/s) of modules 1, 2, 3, ... (incommensurate).
EXCITATION_OMEGAS = (0.5, 0.37, 0.29, 0.23, 0.19, 0.16)


def check_excitation_duration(seconds: float, what: str) -> float:
    """``seconds`` if it is a usable excitation length, else HdforceError naming ``what``."""
    if not (math.isfinite(seconds) and seconds > 10.0):
        raise HdforceError(f"{what} must be > 10 simulation seconds (the excitation starts "
                           f"with a 2 s blend), got {seconds}")
    return seconds


def excitation_config(config: Config) -> Config:
    """``config`` with the task replaced by the identification excitation (free space)."""
    raw = copy.deepcopy(config.raw)
    refs = {}
    for i, j in enumerate(config.joint_names):
        w = EXCITATION_OMEGAS[i % len(EXCITATION_OMEGAS)]
        refs[j] = {"type": "sinusoid", "offset": float(config.initial.q[j]),
                   "sin": EXCITATION_AMPLITUDE, "omega": w}
    raw["task"] = {"smooth_start": 2.0, "references": refs,
                   "force": {"type": "constant", "value": 0.0}}
    raw["name"] = f"{config.name}-identify"
    # lockstep: the wall clock does not matter, and a module starved by a loaded machine must
    # not be braked in the middle of the excitation
    sim = dict(raw.get("simulation") or {})
    sim["command_timeout"] = max(float(sim.get("command_timeout", 1.0)),
                                 EXCITATION_COMMAND_TIMEOUT)
    raw["simulation"] = sim
    return parse_config(raw, config.path)


def brake_times(bag_custom_data: dict[str, str]) -> dict[str, float]:
    """Per joint, the simulation time (s) of its first brake in a recorded run (none: absent)."""
    import json

    from hdforce.nodes.graph import parse_brakes
    from hdforce.nodes.run_monitor import KEY_LOOP

    try:
        counters = json.loads(bag_custom_data.get(KEY_LOOP, "{}")).get("bridge_counters", {})
    except (ValueError, AttributeError):
        return {}
    out: dict[str, float] = {}
    for f in parse_brakes(counters if isinstance(counters, dict) else {}):
        try:
            j, t = str(f["joint"]), float(f["t"])
        except (KeyError, TypeError, ValueError):
            continue
        out[j] = min(out.get(j, math.inf), t)
    return out


def recordings_from_bag(bag_path: Path, config: Config
                        ) -> dict[str, list[ModuleRecording]]:
    """Each module's own encoder angles and applied motor torque from a recorded run.

    The commands are saturated at the module's (nominal) motor limit, as the drive applies
    them. Samples are joined by stamp (first message of each; a stamp with two different
    messages on one topic, i.e. a second writer, is a :class:`BagError`); a sample that lost a
    message (a recorder under load drops some) splits the run into gap-free segments. Samples from a
    module's first brake on (the run's fault record) are dropped: a braked rotor is held by a
    torque its module does not know.
    """
    from hdforce.bag import BagReader
    from hdforce.ros_common import (
        effort_command_topic,
        link_encoder_topic,
        motor_encoder_topic,
    )
    from hdforce.wire import WireError, decode_joint_state

    bag = BagReader(bag_path)
    braked = brake_times(bag.custom_data)
    out: dict[str, list[ModuleRecording]] = {}
    for j in config.joint_names:
        topics = {"motor": motor_encoder_topic(j), "link": link_encoder_topic(j),
                  "cmd": effort_command_topic(j)}
        for t in topics.values():
            if t not in bag.topics:
                raise BagError(f"{bag_path}: no topic {t}: cannot identify {j} (the bag must "
                               f"hold each module's encoders and commands: a lockstep "
                               f"`hdforce run` or `hdforce identify` bag)")
        series: dict[str, dict[int, float]] = {k: {} for k in topics}
        kinds = {v: k for k, v in topics.items()}
        for topic, _t, data in bag.messages(list(topics.values())):
            try:
                msg = decode_joint_state(data)   # 8× faster than rosbags' deserializer here
            except WireError as exc:
                raise BagError(f"{bag_path}: {topic}: a message does not deserialize as "
                               f"sensor_msgs/msg/JointState ({exc})") from None
            ns = msg.stamp_ns
            kind = kinds[topic]
            values = msg.effort if kind == "cmd" else msg.position
            if len(values) != 1:
                continue
            value = float(values[0])
            known = series[kind].setdefault(ns, value)
            if known != value and not (math.isnan(known) and math.isnan(value)):
                # a republished sample repeats itself; a different value is a second writer
                raise BagError(
                    f"{bag_path}: {topic}: two different messages for the sample at "
                    f"t = {ns * 1e-9:.3f} s: a second writer on the topic (another run on "
                    f"the same ROS domain?); identification needs the module's own data only")
        stamps = sorted(set(series["motor"]) & set(series["link"]) & set(series["cmd"]))
        if j in braked:
            stamps = [x for x in stamps if x < round(braked[j] * 1e9)]
        if len(stamps) < 2:
            raise BagError(f"{bag_path}: {j}: fewer than 2 samples with both encoders and a "
                           f"command")
        s = np.array(stamps, dtype=np.int64)
        step = int(np.median(np.diff(s)))
        breaks = np.flatnonzero(np.diff(s) != step)
        edges = np.concatenate([[0], breaks + 1, [s.size]])
        limit = config.nominal.module(j).motor_torque_limit
        segments = []
        for lo, hi in itertools.pairwise(edges):
            keep = stamps[int(lo):int(hi)]
            if len(keep) < 2:
                continue
            segments.append(ModuleRecording(
                joint=j, time=np.array(keep, dtype=float) * 1e-9,
                motor_angle=np.array([series["motor"][x] for x in keep]),
                link_angle=np.array([series["link"][x] for x in keep]),
                motor_torque=np.clip([series["cmd"][x] for x in keep], -limit, limit)))
        out[j] = segments
    return out


def plot_fit(rec: list[ModuleRecording], config: Config, fit: DriveFit, path: Path) -> Path:
    """Torque-deflection (measured vs fitted) and kinematic error vs wave-generator angle."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = fit_curves(rec, config.nominal.module(fit.joint), fit, IdentificationOptions(
        element_input=config.controller.estimator))
    step = max(1, c.deflection.size // 20000)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    a1.plot(c.deflection[::step] * 1e3, c.torque_measured[::step], ",", alpha=0.4,
            label="measured (rotor balance)")
    a1.plot(c.deflection[::step] * 1e3, c.torque_fitted[::step], ",", label="fitted model")
    a1.set_xlabel("deflection δ (mrad)")
    a1.set_ylabel("transmitted torque (N·m)")
    a1.set_title(f"{fit.joint}: torque vs deflection")
    a1.legend(loc="best", markerscale=20)
    order = np.argsort(c.wave_generator_angle)
    a2.plot(c.wave_generator_angle[::step], c.ke_measured[::step] * 1e6, ",", alpha=0.4,
            label="measured")
    a2.plot(c.wave_generator_angle[order], c.ke_fitted[order] * 1e6, "-", label="fitted")
    a2.set_xlabel("wave-generator angle θ_m mod 2π (rad)")
    a2.set_ylabel("kinematic error (µrad)")
    a2.set_title(f"{fit.joint}: kinematic error")
    a2.legend(loc="best", markerscale=20)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


#: The excitation run publishes ground truth and telemetry every N samples only: the fit reads
#: the encoders and commands (full rate), never the truth, and the bridge's truth messages are
#: most of its per-cycle cost (docs/calibration.md).
TRUTH_DECIMATION = 100


def identify(config: Config, out: Path, *, bag: Path | None = None,
             duration: float = EXCITATION_DURATION,
             in_process: bool = False, progress: bool = True,
             log: Any = print) -> dict[str, Any]:
    """Run (or read) the excitation, fit each module and write ``out``; the document.

    Raises
    ------
    HdforceError
        Another identify is running its excitation in ``out``'s directory (see
        :func:`_work_dir_lock`), or the bag or the fit fails.
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    source = f"bag {bag}" if bag is not None else "experiment"
    work = out.parent / "identify"
    with _work_dir_lock(work) if bag is None else contextlib.nullcontext():
        if bag is None:
            bag = _excite(config, work, duration, in_process, progress, log)
        return _fit(config, out, bag, source, log)


@contextlib.contextmanager
def _work_dir_lock(work: Path) -> Iterator[None]:
    """Hold ``work`` (the excitation's config, gains, bag and logs) for one identify at a
    time: a second one with its ``--out`` in the same directory would overwrite the first
    one's excitation config while its nodes load it, and fit one configuration's data
    under the other's name (measured: two at once made config b's calibration from config
    a's excitation). The lock is the kernel's (``flock``): a killed run leaves none behind.

    Raises
    ------
    HdforceError
        Another identify holds ``work``.
    """
    import fcntl

    work.mkdir(parents=True, exist_ok=True)
    with open(work / ".lock", "w") as fd:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise HdforceError(f"{work}: another hdforce identify is using this directory "
                               f"(give this one an --out in another directory)") from None
        yield


def _excite(config: Config, work: Path, duration: float, in_process: bool, progress: bool,
            log: Any) -> Path:
    """Run the excitation experiment in ``work``; its bag."""
    from hdforce.controller_gains import gains_for
    from hdforce.gains import save_gains
    from hdforce.nodes.graph import RunOptions, run_graph

    exc = excitation_config(config).save(work / "excitation.yaml")
    gains_path = work / "gains.yaml"
    save_gains(gains_for(exc), gains_path)
    bag = work / "bag"
    if bag.exists():
        import shutil

        shutil.rmtree(bag)
    log(f"identify: excitation run, {duration:g} s in free space, lockstep "
        f"({'one process' if in_process else 'one process per node'})")
    result = run_graph(RunOptions(config=exc, duration=duration, mode="lockstep",
                                  in_process=in_process, free_space=True,
                                  gains_file=gains_path, bag_path=bag, progress=progress,
                                  log_dir=work / "logs", decimation=TRUTH_DECIMATION))
    for f in result.faults:
        log(f"identify: fault during the excitation: {f['node']} at t = {f['t']:.3f} s: "
            f"{f['what']}; its samples from then on are not used")
    return bag


def _fit(config: Config, out: Path, bag: Path, source: str, log: Any) -> dict[str, Any]:
    """Fit each module from ``bag``, write ``out`` and its figures; the document."""
    from hdforce.calibration import calibration_document, describe, write_calibration

    t0 = time.monotonic()
    recs = recordings_from_bag(bag, config)
    # the hysteresis element is fitted for the input the estimator will run it with
    # (IdentificationOptions: the same low-pass, or the tracker's target, the true deflection)
    options = IdentificationOptions(element_input=config.controller.estimator)
    fits = []
    for j, segs in recs.items():
        samples = sum(r.time.size for r in segs)
        if len(segs) > 1:
            log(f"  {j}: {samples} samples in {len(segs)} gap-free segments (the recording "
                f"lost messages)")
        fits.append(identify_drive(segs, config.nominal.module(j), options))
    seconds = time.monotonic() - t0
    doc = calibration_document(fits, config_name=config.name, source=source, seconds=seconds,
                               hysteresis_input=config.controller.estimator.hysteresis_input)
    write_calibration(out, doc)
    figures = [plot_fit(recs[f.joint], config, f, out.with_name(f"{out.stem}_{f.joint}.png"))
               for f in fits]
    for line in describe(doc):
        log(line)
    log(f"fit: {seconds:.1f} s for {len(fits)} module(s)")
    log(f"calibration: {out}")
    log(f"figures: {', '.join(str(p) for p in figures)}")
    return doc


def calibrated_loop_lines(config: Config, calibration: Path) -> list[str]:
    """The stability check of the loop ``hdforce run --calibration`` will drive (what
    ``hdforce gains --calibration`` prints): the calibration overlaid on ``config``, the gains
    synthesized, each module's checks (:func:`hdforce.loop_stability.loop_report`)."""
    from hdforce import loop_stability as ls
    from hdforce.calibration import apply_calibration
    from hdforce.lmi import synthesize

    calibrated = apply_calibration(config, calibration)
    _, lines = ls.loop_report(calibrated, synthesize(calibrated.controller.synthesis))
    return [f"the calibrated loop ({calibration} overlaid; hdforce gains --calibration "
            f"checks the same):", *lines]


class _IdentifyCommand:
    def add_parser(self, subparsers: Any) -> None:
        p = subparsers.add_parser(
            "identify", help="identify each module's harmonic drive (self-calibration)",
            description=__doc__.split("\n\n")[0])
        p.add_argument("--config", required=True)
        p.add_argument("--out", required=True, help="calibration YAML to write")
        p.add_argument("--bag", default=None,
                       help="fit this recorded run instead of running the excitation")
        p.add_argument("--duration", type=float, default=EXCITATION_DURATION,
                       help="excitation length (simulation seconds)")
        p.add_argument("--in-process", action="store_true")
        p.add_argument("--quiet", action="store_true", help="no progress bar")
        p.add_argument("--no-loop", action="store_true",
                       help="skip the stability check of the calibrated loop")

    def run(self, args: argparse.Namespace) -> int:
        check_excitation_duration(args.duration, "--duration")
        config = load_config(args.config)
        bag = Path(args.bag) if args.bag else None
        if bag is not None and not bag.exists():
            raise BagError(f"{bag}: no such bag")
        identify(config, Path(args.out), bag=bag, duration=args.duration,
                 in_process=args.in_process, progress=not args.quiet)
        if not args.no_loop:
            for line in calibrated_loop_lines(config, Path(args.out)):
                print(line)
        sys.stdout.flush()
        return 0


IDENTIFY = _IdentifyCommand()

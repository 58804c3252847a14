"""CPU affinity and SCHED_FIFO priority of a loop process, applied where the OS permits.

A node of the 1 kHz loop (the bridge, a joint module) can ask, when it starts and before rclpy
creates its middleware threads, for

* a **SCHED_FIFO priority** (1-99, ``os.sched_setscheduler``): it then preempts every ordinary
  process the moment a sample or a command wakes it, instead of waiting for its time slice;
  the middleware's threads, created after it, inherit the policy. Linux's real-time throttling
  (``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by default) keeps a runaway loop from freezing
  the machine;
* a **CPU set** (``os.sched_setaffinity``).

Both apply to every thread the process has at that moment (``/proc/self/task``), so it does not
matter whether rclpy was already initialized. Where the OS refuses (no ``CAP_SYS_NICE`` and no
``ulimit -r``, a CPU that does not exist, a platform without these calls) nothing is changed
and :func:`apply_scheduling` says so in one line; the node runs on with the default scheduler.
``hdforce run --rt-priority P [--cpu-affinity NODE=CPUS]`` passes the request to each loop node
(``--sched-fifo P --cpus CPUS`` of ``hdforce-sim-bridge`` and ``hdforce-joint-module``); the
runner itself (monitor, recorder) stays at the default policy, below the loop.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from typing import Any

from hdforce.errors import HdforceError

#: Thread-pool sizes of the math libraries in a loop process: one. The loop's matrices are tiny
#: (a module's controller is 3x3), so a BLAS thread pool only adds wake-ups, and OpenBLAS's
#: workers spin-wait: under SCHED_FIFO they starve the thread that waits for them (measured: a
#: module's first ``scipy.linalg.expm`` took the CPU for over a minute).
MATH_THREADS_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def single_threaded_math(env: dict[str, str] | None = None) -> dict[str, str]:
    """Set :data:`MATH_THREADS_ENV` in ``env`` (default ``os.environ``) where not set already;
    call before numpy is imported. Returns ``env``."""
    target = os.environ if env is None else env
    for key, value in MATH_THREADS_ENV.items():
        target.setdefault(key, value)
    return target  # type: ignore[return-value]


#: SCHED_FIFO priorities Linux accepts.
FIFO_PRIORITIES = range(1, 100)


class SchedulingError(HdforceError):
    """A scheduling request that is malformed (not one the OS refused)."""


@dataclass(frozen=True)
class Scheduling:
    """What a loop process asks of the scheduler.

    Attributes
    ----------
    fifo_priority : int or None
        SCHED_FIFO priority (1-99); None: the default policy.
    cpus : tuple of int or None
        CPU numbers the process may run on; None: all.
    """

    fifo_priority: int | None = None
    cpus: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.fifo_priority is not None and self.fifo_priority not in FIFO_PRIORITIES:
            raise SchedulingError(f"SCHED_FIFO priority {self.fifo_priority}: must be 1-99")
        if self.cpus is not None and (not self.cpus or min(self.cpus) < 0):
            raise SchedulingError(f"CPU set {self.cpus}: must list CPU numbers >= 0")

    @property
    def requested(self) -> bool:
        """True when a priority or a CPU set is asked for."""
        return self.fifo_priority is not None or self.cpus is not None

    def args(self) -> list[str]:
        """The command-line options of a loop node's main that ask for this."""
        out: list[str] = []
        if self.fifo_priority is not None:
            out += ["--sched-fifo", str(self.fifo_priority)]
        if self.cpus is not None:
            out += ["--cpus", ",".join(str(c) for c in self.cpus)]
        return out


def parse_cpus(text: str) -> tuple[int, ...]:
    """CPU numbers of ``"0,2-3"`` (comma-separated numbers and ranges).

    Raises
    ------
    SchedulingError
        Anything else, with the text quoted.
    """
    cpus: set[int] = set()
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError(part)
                cpus.update(range(lo, hi + 1))
            else:
                cpus.add(int(part))
    except ValueError:
        raise SchedulingError(f"CPU set {text!r}: expected numbers and ranges such as "
                              f"'0,2-3'") from None
    if not cpus or min(cpus) < 0:
        raise SchedulingError(f"CPU set {text!r}: expected CPU numbers >= 0")
    return tuple(sorted(cpus))


def _threads() -> list[int]:
    try:
        return sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        return [0]


def apply_scheduling(request: Scheduling, who: str) -> list[str]:
    """Apply ``request`` to every thread of this process, as far as the OS permits.

    Parameters
    ----------
    request : Scheduling
    who : str
        The process's name in the messages (e.g. ``sim_bridge``).

    Returns
    -------
    list of str
        One line per part: what was applied, or why it was not (nothing changed then).
    """
    lines: list[str] = []
    if request.cpus is not None:
        cpus = ",".join(map(str, request.cpus))
        error = _on_every_thread("sched_setaffinity", request.cpus)
        lines.append(f"{who}: CPU affinity {cpus}" if error is None else
                     f"{who}: CPU affinity {cpus} not applied ({error}; this machine has CPUs "
                     f"{_available_cpus()})")
    if request.fifo_priority is not None:
        p = request.fifo_priority
        error = _on_every_thread("sched_setscheduler", getattr(os, "SCHED_FIFO", 1),
                                 os.sched_param(p) if hasattr(os, "sched_param") else None)
        if error == "Operation not permitted":
            error = "not permitted: needs CAP_SYS_NICE or an rtprio limit, `ulimit -r`"
        lines.append(f"{who}: SCHED_FIFO priority {p}" if error is None else
                     f"{who}: SCHED_FIFO {p} not applied ({error}); running with the default "
                     f"scheduler")
    return lines


def _on_every_thread(call: str, *args: Any) -> str | None:
    """``os.<call>(tid, *args)`` for every thread of this process; None when done, else why
    not. The main thread comes first, so a refusal shows before any other thread changed; a
    thread that ended in the meantime is skipped."""
    fn = getattr(os, call, None)
    if fn is None:
        return f"this platform has no {call}"
    for tid in _threads():
        try:
            fn(tid, *args)
        except ProcessLookupError:
            continue
        except OSError as exc:
            return str(exc.strerror)
    return None


def _available_cpus() -> str:
    try:
        return ",".join(str(c) for c in sorted(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return "unknown"


def current_policy(pid: int = 0) -> str:
    """The policy and priority of ``pid``'s main thread (0: the calling thread), e.g.
    ``SCHED_FIFO 80`` or ``SCHED_OTHER``; ``unknown`` where the OS does not say."""
    try:
        policy = os.sched_getscheduler(pid)
        prio = os.sched_getparam(pid).sched_priority
    except (AttributeError, OSError):
        return "unknown"
    names = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO",
             os.SCHED_RR: "SCHED_RR", os.SCHED_BATCH: "SCHED_BATCH",
             os.SCHED_IDLE: "SCHED_IDLE"}
    name = names.get(policy, f"policy {policy}")
    return f"{name} {prio}" if prio else name


def describe(pid: int = 0) -> str:
    """``SCHED_FIFO 80, CPUs 1``: what the OS applies to ``pid`` (0: the calling thread)."""
    try:
        cpus = ",".join(str(c) for c in sorted(os.sched_getaffinity(pid)))
    except (AttributeError, OSError):
        cpus = "unknown"
    return f"{current_policy(pid)}, CPUs {cpus}"


def add_scheduling_arguments(parser: argparse.ArgumentParser) -> None:
    """``--sched-fifo P`` and ``--cpus CPUS`` on a loop node's argument parser."""
    parser.add_argument("--sched-fifo", type=int, default=None, metavar="P",
                        help="run with SCHED_FIFO priority P (1-99) where permitted")
    parser.add_argument("--cpus", default=None, metavar="CPUS",
                        help="run on these CPUs only, e.g. 1 or 0,1 (where permitted)")


def scheduling_from_args(args: argparse.Namespace) -> Scheduling:
    """The :class:`Scheduling` of parsed ``--sched-fifo``/``--cpus`` (SchedulingError)."""
    cpus = parse_cpus(args.cpus) if args.cpus is not None else None
    return Scheduling(args.sched_fifo, cpus)


def apply_from_args(args: argparse.Namespace, who: str) -> list[str]:
    """Parse and apply a loop node's scheduling options (SchedulingError when malformed)."""
    request = scheduling_from_args(args)
    return apply_scheduling(request, who) if request.requested else []

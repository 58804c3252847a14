"""hdforce.scheduling: parsing, and applying SCHED_FIFO / CPU affinity in a child process."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from hdforce.scheduling import (
    Scheduling,
    SchedulingError,
    apply_scheduling,
    parse_cpus,
    single_threaded_math,
)


def test_parse_cpus() -> None:
    assert parse_cpus("1") == (1,)
    assert parse_cpus("0,2-3") == (0, 2, 3)
    assert parse_cpus(" 3 , 1 ") == (1, 3)
    for bad in ("", "a", "3-1", "-1", "1,,2"):
        with pytest.raises(SchedulingError, match="CPU set"):
            parse_cpus(bad)


def test_scheduling_validates_and_renders_node_options() -> None:
    assert Scheduling(80, (1,)).args() == ["--sched-fifo", "80", "--cpus", "1"]
    assert Scheduling().args() == [] and not Scheduling().requested
    with pytest.raises(SchedulingError, match="1-99"):
        Scheduling(0)
    with pytest.raises(SchedulingError, match="1-99"):
        Scheduling(100)


_CHILD = """
import json, os, threading, time
from hdforce.scheduling import Scheduling, apply_scheduling, current_policy
ev = threading.Event()
t = threading.Thread(target=ev.wait); t.start()        # a thread that exists already
lines = apply_scheduling(Scheduling({prio}, {cpus}), "child")
other = os.sched_getscheduler(t.native_id), sorted(os.sched_getaffinity(t.native_id))
ev.set(); t.join()
print(json.dumps({{"lines": lines, "policy": current_policy(),
                  "cpus": sorted(os.sched_getaffinity(0)), "other": other}}))
"""


def _child(prio: int | None, cpus: tuple[int, ...] | None) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD.format(prio=prio, cpus=cpus)],
                         capture_output=True, text=True, timeout=60, check=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux only")
def test_fifo_is_applied_to_every_thread_or_refused_with_one_line() -> None:
    got = _child(1, None)
    [line] = got["lines"]
    if "not permitted" in line or "not applied" in line:
        assert got["policy"] == "SCHED_OTHER"       # refused: nothing changed
        assert "default scheduler" in line
    else:
        assert line == "child: SCHED_FIFO priority 1"
        assert got["policy"] == "SCHED_FIFO 1"
        assert got["other"][0] == os.SCHED_FIFO     # the thread that existed before, too


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux only")
def test_affinity_is_applied_or_refused_with_the_available_cpus() -> None:
    cpu = min(os.sched_getaffinity(0))
    got = _child(None, (cpu,))
    assert got["lines"] == [f"child: CPU affinity {cpu}"]
    assert got["cpus"] == [cpu] and got["other"][1] == [cpu]
    got = _child(None, (4096,))                      # no such CPU
    [line] = got["lines"]
    assert "not applied" in line and "this machine has CPUs" in line
    assert got["cpus"] == sorted(os.sched_getaffinity(0))


def test_nothing_requested_changes_nothing() -> None:
    assert apply_scheduling(Scheduling(), "x") == []


def test_single_threaded_math_keeps_what_the_user_set() -> None:
    env = {"OPENBLAS_NUM_THREADS": "4"}
    single_threaded_math(env)
    assert env == {"OPENBLAS_NUM_THREADS": "4", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.mark.parametrize("argv, message", [
    (["hdforce.nodes.joint_module_main", "--joint", "joint1", "--cpus", "x"], "CPU set 'x'"),
    (["hdforce.nodes.joint_module_main", "--joint", "joint1", "--sched-fifo", "0"], "1-99"),
    (["hdforce_sim.bridge_main", "--sched-fifo", "120"], "1-99"),
])
def test_a_malformed_request_is_one_line_and_exit_2(argv: list[str], message: str) -> None:
    from conftest import ros_env

    out = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True,
                         timeout=60, env=ros_env())
    assert out.returncode == 2
    assert message in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_run_refuses_a_malformed_affinity() -> None:
    from hdforce.errors import HdforceError
    from hdforce.run_cmd import parse_scheduling

    with pytest.raises(HdforceError, match="NODE=CPUS with NODE one of sim_bridge, joint1"):
        parse_scheduling(None, ["joint9=1"], ("joint1", "joint2"))
    plan = parse_scheduling(80, ["sim_bridge=1"], ("joint1", "joint2"))
    assert plan["sim_bridge"] == Scheduling(80, (1,))
    assert plan["joint1"] == Scheduling(80, None)
    assert parse_scheduling(None, [], ("joint1",)) == {}

"""hdforce.cpu_parts: exclusive attribution of thread CPU time to nested parts."""

from __future__ import annotations

import time

import pytest

from hdforce import cpu_parts
from hdforce.cpu_parts import CpuParts


class FakeClock:
    def __init__(self) -> None:
        self.ns = 0

    def __call__(self) -> int:
        return self.ns


def test_nested_regions_are_exclusive(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = FakeClock()
    monkeypatch.setattr(cpu_parts.time, "thread_time_ns", clock)
    p = CpuParts(("executor", "take", "law", "publish"))
    clock.ns = 1_000                  # configuration: dropped by reset
    p.reset()
    for _ in range(4):                # four cycles
        clock.ns += 3_000             # executor
        outer = p.switch("take")
        clock.ns += 2_000
        inner = p.switch("law")
        clock.ns += 10_000
        p.switch(inner)
        clock.ns += 1_000             # take again, after the law
        inner = p.switch("publish")
        clock.ns += 4_000
        p.switch(inner)
        p.switch(outer)
    assert p.per_cycle_us(4) == {"executor": 3.0, "take": 3.0, "law": 10.0, "publish": 4.0}


def test_disabled_makes_no_reading(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom() -> int:
        raise AssertionError("read the clock")

    p = CpuParts(("executor", "x"), enabled=False)
    monkeypatch.setattr(cpu_parts.time, "thread_time_ns", boom)
    assert p.switch("x") == "executor"
    assert p.per_cycle_us(10) == {}


def test_a_thread_that_sleeps_spends_nothing() -> None:
    p = CpuParts(("executor", "sleep"))
    p.switch("sleep")
    time.sleep(0.05)
    p.switch("executor")
    assert p.per_cycle_us(1)["sleep"] < 20_000       # 50 ms asleep is not 50 ms of CPU


def test_parts_are_required() -> None:
    with pytest.raises(ValueError):
        CpuParts(())


def test_a_module_summary_line_is_read_back(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from hdforce.nodes.graph import module_cpu_parts

    log = tmp_path / "joint1.log"
    log.write_text("[INFO] [1.0] [joint1_module]: joint1: answered 3 samples; held 0; cpu parts "
                   '(us per sample): {"executor": 50.5, "take": 20.0, "law": 99.0, '
                   '"publish": 30.0}\nhdforce-joint-module: bye\n')
    assert module_cpu_parts(log) == {"executor": 50.5, "take": 20.0, "law": 99.0,
                                     "publish": 30.0}
    log.write_text("joint1: answered 3 samples; held 0\n")
    assert module_cpu_parts(log) is None
    assert module_cpu_parts(tmp_path / "missing.log") is None

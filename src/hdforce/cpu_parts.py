"""Thread CPU time of a loop's parts (take, law, publish, physics, record), per control cycle.

A node of the loop that is asked to (its ``cpu_parts`` parameter) marks where each part of its
work begins with :meth:`CpuParts.switch`; the figures are the thread CPU time
(``time.thread_time_ns``: the time the thread ran, not the time it waited) summed per part and
divided by the control cycles, in µs. Each reading costs a system call (2.5 µs measured on this
project's 2-core machine), so it is off by default and on in ``scripts/bench_graph.py``.

What a process spends outside its parts (the executor's own work between callbacks, the
middleware's threads) is its total CPU per cycle (``loop.cpu_us_per_cycle``, from ``/proc``)
minus the sum of its main thread's parts.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence


class CpuParts:
    """Thread CPU time attributed to one current part at a time.

    :meth:`switch` closes the running part (adds the thread CPU time since the last switch to
    it) and opens another; it returns the part it closed, so a nested region restores it:
    ``prev = parts.switch("law"); ...; parts.switch(prev)``. Time between regions (the
    executor's own work between callbacks) goes to the first part, ``executor`` by convention.
    Thread CPU time does not advance while the thread blocks, so waiting costs nothing here.

    Parameters
    ----------
    parts : sequence of str
        The part names, in the order they are reported; the first is the one between regions.
    enabled : bool
        When False every call is a no-op (no system call).
    """

    def __init__(self, parts: Sequence[str], enabled: bool = True) -> None:
        if not parts:
            raise ValueError("CpuParts needs at least one part")
        self.enabled = enabled
        self._ns: dict[str, int] = dict.fromkeys(parts, 0)
        self._current = parts[0]
        self._last = time.thread_time_ns() if enabled else 0

    def reset(self) -> None:
        """Zero every part (call when the loop starts: configuration is not a cycle's)."""
        for k in self._ns:
            self._ns[k] = 0
        self._current = next(iter(self._ns))
        if self.enabled:
            self._last = time.thread_time_ns()

    def switch(self, part: str) -> str:
        """Close the running part and open ``part``; returns the closed one."""
        prev = self._current
        if self.enabled:
            now = time.thread_time_ns()
            self._ns[prev] += now - self._last
            self._last = now
            self._current = part
        return prev

    def per_cycle_us(self, cycles: int) -> dict[str, float]:
        """µs of thread CPU per control cycle for each part (empty when disabled or no
        cycle); the running part is counted up to now."""
        if not self.enabled or cycles <= 0:
            return {}
        self.switch(self._current)
        return {k: round(v / 1e3 / cycles, 1) for k, v in self._ns.items()}

    def json(self, cycles: int) -> str:
        """:meth:`per_cycle_us` as one JSON object."""
        return json.dumps(self.per_cycle_us(cycles))

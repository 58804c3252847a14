"""The bridge's real-time side: a lockstep warm-up, the wall clock, and command latency.

Real time (``mode: realtime``) starts with a **warm-up in lockstep**: the first
``warmup_cycles`` samples are stepped as in lockstep (each waits for every module's answer),
so that every module has answered samples (its first law steps, the middleware's first
deliveries, its caches) before any deadline counts. Only then does the wall clock start: sample
``k`` is due at ``t0 + (k - k_warm) · T``, the physics applies at each control period the command
each module holds, and a module whose commands stop coming, or answer samples more than
``max_command_age`` old, is braked (the stale-command watchdog stays as it was).

:class:`LatencyLog` records, for every command the bridge accepts, its **latency**: the wall
time from the publication of the sample it answers to its arrival at the bridge (µs), in both
modes. The run's ``metrics.json`` reports ``loop.latency_us: {p50, p99, max}`` and
``loop.late_commands`` (real time: commands that arrived after the next sample was published).

No rclpy here: :class:`LatencyLog` is plain numpy, :class:`RealtimeControl` drives a
:class:`~hdforce_sim.bridge_node.SimBridgeNode` through its attributes.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

#: Samples whose publication time is remembered (a command answering an older one gets no
#: latency figure: it is late by more than this many control periods anyway).
RING = 4096

#: Histogram bin edges of the latency figure (µs): 10 per decade from 10 µs to 10 s.
HISTOGRAM_EDGES_US = tuple(float(10 ** (1 + k / 10)) for k in range(61))

#: Most control periods the real-time loop steps in one timer callback to catch up.
MAX_CATCH_UP = 5


class LatencyLog:
    """Wall-clock latency of accepted commands: arrival minus their sample's publication.

    Storage is allocated once: the latest ``capacity`` latencies are kept (a ring), so a run of
    any length holds at most ``capacity`` figures (8 MB at the default) and recording one is
    O(1). :meth:`summary` and :meth:`histogram` are over those.

    Parameters
    ----------
    ring : int
        How many recent samples' publication times are kept.
    capacity : int
        How many latencies are kept (the latest).
    """

    def __init__(self, ring: int = RING, capacity: int = 1_000_000) -> None:
        self.ring = ring
        self._k = np.full(ring, -1, dtype=np.int64)
        self._wall = np.zeros(ring)
        self._lat = np.zeros(capacity)
        self.count = 0            # latencies recorded so far (the ring keeps the latest)

    def published(self, k: int, wall: float) -> None:
        """Sample ``k`` was published at monotonic wall time ``wall`` (s)."""
        j = k % self.ring
        self._k[j] = k
        self._wall[j] = wall

    def arrived(self, k: int, wall: float) -> float | None:
        """A command answering sample ``k`` arrived at ``wall`` (s); its latency (µs) or None
        when the sample's publication is no longer known."""
        j = k % self.ring
        if k < 0 or self._k[j] != k:
            return None
        lat = 1e6 * (wall - float(self._wall[j]))
        self._lat[self.count % self._lat.size] = lat
        self.count += 1
        return lat

    @property
    def samples_us(self) -> np.ndarray:
        """The latencies kept (µs), oldest first once the ring has wrapped."""
        n = self._lat.size
        if self.count <= n:
            return self._lat[:self.count]
        i = self.count % n
        return np.concatenate((self._lat[i:], self._lat[:i]))

    def summary(self) -> dict[str, float]:
        """``p50``, ``p99``, ``max`` (µs) and ``count``; NaN figures without any command."""
        x = self.samples_us
        if x.size == 0:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan, "count": 0}
        p50, p99 = np.percentile(x, [50.0, 99.0])
        return {"p50": round(float(p50), 1), "p99": round(float(p99), 1),
                "max": round(float(x.max()), 1), "count": int(x.size)}

    def histogram(self) -> dict[str, list[float] | list[int]]:
        """Counts over :data:`HISTOGRAM_EDGES_US` (below the first edge and above the last are
        folded into the end bins)."""
        edges = np.asarray(HISTOGRAM_EDGES_US)
        counts, _ = np.histogram(np.clip(self.samples_us, edges[0], edges[-1]), bins=edges)
        return {"edges_us": [round(e, 3) for e in HISTOGRAM_EDGES_US],
                "counts": [int(c) for c in counts]}


class RealtimeControl:
    """Warm-up, wall clock and watchdog of a real-time bridge.

    Parameters
    ----------
    bridge : SimBridgeNode
        The bridge (its physics, counters, braking state and timers are used directly).
    warmup_cycles : int
        Samples stepped in lockstep before the wall clock starts (0: none).
    """

    def __init__(self, bridge: Any, warmup_cycles: int) -> None:
        self.bridge = bridge
        self.warmup_cycles = warmup_cycles
        self.warming = True
        self.base_k = 0          # sample index the wall clock counts from (moved by overruns)
        self.warmed_k = 0        # the sample at which the wall clock started
        self.t0 = 0.0

    def after_lockstep_step(self) -> None:
        """Called after each warm-up step: start the wall clock once the warm-up is done."""
        b = self.bridge
        if self.warming and b.k >= self.warmup_cycles:
            self.begin()

    def begin(self) -> None:
        """Start the wall clock at the current sample (already published in lockstep)."""
        b = self.bridge
        self.warming = False
        now = time.monotonic()
        self.t0 = now
        self.base_k = self.warmed_k = b.k
        # what each module answered last (the sample before this one) is what it holds
        for i in range(b.n):
            b.held_ns[i] = b.stamp_ns - b.period_ns if b.k > 0 else -1
            b.last_command_wall[i] = now
        b.timer.cancel()
        b.timer = b.create_timer(b.physics.control_period, self.tick)
        b.get_logger().info(f"real time from t = {b.stamp_ns / 1e9:.3f} s on (warm-up: "
                            f"{b.k} samples in lockstep)")

    def command(self, i: int, ns: int, value: float) -> None:
        """A valid command of module ``i`` answering sample ``ns`` (unbraked)."""
        b = self.bridge
        current = b.stamp_ns
        if ns > current:
            b._reject(i, "future", f"stamp {ns} ns is after the latest sample {current} ns")
            return
        if ns == b.held_ns[i]:
            b.counters["duplicates"] += 1
            return
        if ns < b.held_ns[i]:
            b._reject(i, "stale", f"stamp {ns} ns is older than the command held "
                                  f"({b.held_ns[i]} ns)")
            return
        now = time.monotonic()
        if ns < current:
            b.counters["late"] += 1
        b.latency.arrived(ns // b.period_ns, now)
        b.cmd[i] = value
        b.held_ns[i] = ns
        b.last_command_wall[i] = now
        b.counters["commands_accepted"] += 1

    def tick(self) -> None:
        """The wall-clock timer: the watchdog, then every control period that is due."""
        outer = self.bridge.cpu.switch("timers")
        try:
            self._tick()
        finally:
            self.bridge.cpu.switch(outer)

    def _tick(self) -> None:
        b = self.bridge
        if b.finished:
            return
        now = time.monotonic()
        for i in range(b.n):
            if b.braked[i]:
                continue
            limit = b.startup_timeout if b.held_ns[i] < 0 else b.command_timeout
            if now - b.last_command_wall[i] > limit:
                b._engage_safe_state(i, f"no command within {limit:g} s")
        due = int((now - self.t0) / b.physics.control_period) + self.base_k - b.k
        if due > MAX_CATCH_UP:
            b.counters["overruns"] += due - MAX_CATCH_UP
            self.base_k -= due - MAX_CATCH_UP
            due = MAX_CATCH_UP
        for _ in range(due):
            self.advance()
            if b.finished:
                return

    def advance(self) -> None:
        """One control period: apply the held commands, step, publish the next sample."""
        b = self.bridge
        current = b.stamp_ns
        tau = np.zeros(b.n)
        for i in range(b.n):
            if b.braked[i]:
                continue
            if b.held_ns[i] != current:
                b.counters["missing"] += 1
                # Watchdog: a command that answers a sample older than max_command_age is
                # worse than none (a controller acting on stale samples destabilizes the
                # drive), so the module goes to its safe state.
                if b.held_ns[i] >= 0 and b.max_command_age_ns > 0 and \
                        current - b.held_ns[i] > b.max_command_age_ns:
                    b._engage_safe_state(
                        i, f"its commands answer samples more than "
                           f"{b.max_command_age_ns / 1e6:g} ms old")
                    continue
            if b.held_ns[i] >= 0:
                tau[i] = b.cmd[i]
                b.applied_ns[i] = b.held_ns[i]
        if not b._step_physics(tau):
            return
        b._publish_sample()
        b._check_duration()

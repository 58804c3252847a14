"""The runner's side of a module that comes back (``hdforce run --kill J@T --rejoin-after S``).

:class:`Rejoiner` restarts a killed joint module with ``--rejoin`` at a simulation time, then
calls the bridge's ``/<joint>/enable`` (std_srvs/Trigger) from a later simulation time on,
every 0.25 wall seconds, until it is granted; refusals (the module is not answering yet) are
counted and the last reason kept. In lockstep the bridge holds the simulation at the first
refused request until the module answers (:mod:`hdforce_sim.rejoin`), so the release lands at
the scheduled simulation time however long the restart took in wall time. What happened is
noted on the joint's fault.
"""

from __future__ import annotations

import math
import subprocess
import time
from collections.abc import Callable
from typing import Any

#: Wall seconds between two enable requests.
RETRY = 0.25


class Rejoiner:
    """Restart and enable the modules of ``pending``.

    Parameters
    ----------
    pending : dict of str to (float, float)
        joint -> (restart, enable) simulation times (s).
    node : rclpy Node
        Where the service clients live (the runner's monitor, spun by the runner).
    note : callable
        ``note(joint, text)``: appended to the joint's fault response.
    start : callable
        ``start(joint) -> Popen``: starts the module with ``--rejoin``.
    """

    def __init__(self, pending: dict[str, tuple[float, float]], node: Any,
                 note: Callable[[str, str], None],
                 start: Callable[[str], subprocess.Popen[bytes]]) -> None:
        self.pending = dict(pending)
        self.node = node
        self.note = note
        self.start = start
        self.enabling: dict[str, float] = {}
        self.clients: dict[str, Any] = {}
        self.futures: dict[str, Any] = {}
        self.last_try: dict[str, float] = {}
        self.refused: dict[str, int] = {}
        self.last_refusal: dict[str, str] = {}
        #: joint -> simulation time (s) of the restart and of the granted enable.
        self.restarted_at: dict[str, float] = {}
        self.enabled_at: dict[str, float] = {}

    def step(self, sim_t: float, children: list[tuple[str, subprocess.Popen[bytes]]],
             dead: set[str]) -> None:
        """Called at every spin of the runner with the simulation time ``sim_t`` (s)."""
        if not self.pending and not self.enabling:
            return
        from std_srvs.srv import Trigger

        from hdforce.ros_common import enable_service

        for name in [n for n, (t, _) in self.pending.items() if sim_t >= t and n in dead]:
            self.enabling[name] = max(sim_t, self.pending.pop(name)[1])
            children[[c[0] for c in children].index(name)] = (name, self.start(name))
            dead.discard(name)
            self.restarted_at[name] = sim_t
            self.note(name, f"restarted with --rejoin at t = {sim_t:.3f} s")
            self.clients[name] = self.node.create_client(Trigger, enable_service(name))
        for name, t_enable in list(self.enabling.items()):
            fut = self.futures.get(name)
            if fut is not None and fut.done():
                del self.futures[name]
                res = fut.result()
                if res is not None and res.success:
                    del self.enabling[name]
                    self.enabled_at[name] = sim_t   # fallback: graph.py takes the bridge's own
                    n = self.refused.get(name, 0)
                    self.note(name, f"{res.message} (/{name}/enable, refused {n} time(s) "
                                    f"before" + (f": {self.last_refusal[name]})" if n else ")"))
                    continue
                self.refused[name] = self.refused.get(name, 0) + 1
                self.last_refusal[name] = res.message if res is not None else "no response"
            if sim_t >= t_enable and name not in self.futures and \
                    time.monotonic() - self.last_try.get(name, -math.inf) >= RETRY:
                self.last_try[name] = time.monotonic()
                self.futures[name] = self.clients[name].call_async(Trigger.Request())

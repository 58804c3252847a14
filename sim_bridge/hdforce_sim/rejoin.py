"""The bridge's side of a module that comes back: brake state and ``/<joint>/enable``.

A braked module stays braked until someone asks for it: the bridge offers a
``std_srvs/srv/Trigger`` service ``/<joint>/enable`` per module. The request is refused
(``success=False`` and the reason in ``message``) while the module is not answering, i.e. no
valid (authenticated, well-formed) command of it came within the command timeout, or its
latest command answers a sample more than :data:`MAX_LAG` control periods old. Granted, the
brake is released at the current sample: in lockstep the module's command for that sample,
when it already came, is applied, else the bridge waits for it.

Lockstep hold: in lockstep (and the real-time warm-up) a refused request also holds the
simulation at the current sample r - it republishes r and does not step - until the module
answers r, and releases it there, or until ``enable_hold`` wall seconds have passed (then it
stays braked and the run steps on; requests refuse without holding until the module is braked
again, so that a caller retrying for a module that never comes back cannot stall the run). A
module restarted with ``--rejoin`` takes wall seconds to come up while the others keep the
lockstep going; without the hold, where it rejoins, and so the transient it rejoins into,
would depend on the host's speed. The refusal says that the
simulation holds; a later request, after the release, is answered with the release.

The bridge publishes each module's brake state on ``/<joint>/brake`` (latched; released at
t = 0 at the start, engaged at a brake, released at an enable), so that a module holds its
holding torque, without winding up its integrators, while its commands are ignored
(:mod:`hdforce.nodes.joint_module`).
"""

from __future__ import annotations

import time
from typing import Any

from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from hdforce import ros_common as common

#: Most control periods a braked module's latest command may lag the current sample and
#: still count as answering.
MAX_LAG = 20


class RejoinControl:
    """Brake-state publishers, the enable services and what braked modules answer.

    Parameters
    ----------
    bridge : SimBridgeNode
        The bridge (its publishers, counters and braking state are used directly).
    """

    def __init__(self, bridge: Any) -> None:   # a SimBridgeNode (no import: no cycle)
        self.bridge = bridge
        n = bridge.n
        self.answer_wall = [-1.0] * n     # wall time of a braked module's latest command
        self.answer_ns = [-1] * n         # and the stamp it answers
        self.answer_value = [0.0] * n
        #: Lockstep hold: module index -> wall time (monotonic s) the hold began.
        self.holding: dict[int, float] = {}
        #: Module index -> the release message of a hold, for the next enable request.
        self.held_release: dict[int, str] = {}
        #: Modules whose hold ran out in their present brake: no second hold until the next.
        self.hold_spent: set[int] = set()
        self.pubs = [bridge.create_publisher(JointState, common.brake_topic(j),
                                             common.LATCHED_QOS,
                                             event_callbacks=common.QUIET_PUBLISHER)
                     for j in bridge.names]
        self.services = [bridge.create_service(Trigger, common.enable_service(j),
                                               self._enable_callback(i))
                         for i, j in enumerate(bridge.names)]
        for i in range(n):
            self.publish(i, 0)

    def publish(self, i: int, ns: int | None = None) -> None:
        """Publish module ``i``'s brake state as of sample ``ns`` (default: the current)."""
        b = self.bridge
        msg = common.joint_state(b.stamp_ns if ns is None else ns, [b.names[i]],
                                 position=[1.0 if b.braked[i] else 0.0])
        if b.auth is not None:
            b.auth.sign(msg, common.brake_topic(b.names[i]))
        self.pubs[i].publish(msg)

    def braked(self, i: int) -> None:
        """Module ``i`` was just braked: a new brake episode (one hold allowed again)."""
        self.hold_spent.discard(i)
        self.held_release.pop(i, None)
        self.holding.pop(i, None)

    def braked_command(self, i: int, ns: int, value: float) -> None:
        """A valid command of braked module ``i`` (ignored, but it shows the module answers)."""
        self.bridge.counters["ignored_braked"] += 1
        self.answer_wall[i] = time.monotonic()
        self.answer_ns[i] = ns
        self.answer_value[i] = value
        b = self.bridge
        if i in self.holding and ns == b.stamp_ns:
            held = self.answer_wall[i] - self.holding.pop(i)
            self.held_release[i] = (f"{self._release(i)} (the lockstep held {held:.1f} s "
                                    f"wall for its answer)")
            if b._all_answered():
                b._advance_lockstep()

    def check_holds(self, now: float) -> bool:
        """End the holds older than ``enable_hold`` wall seconds (``now``: monotonic s);
        True when one ended."""
        b = self.bridge
        ended = False
        for i, start in list(self.holding.items()):
            if now - start > b.enable_hold:
                del self.holding[i]
                self.hold_spent.add(i)
                ended = True
                b.get_logger().error(
                    f"{b.names[i]}: no answer to the sample at t = "
                    f"{common.ns_to_seconds(b.stamp_ns):.3f} s within the enable hold of "
                    f"{b.enable_hold:g} s: still braked; the lockstep steps on (no "
                    f"further hold until it is braked again)")
        return ended

    def refusal(self, i: int) -> str:
        """Why module ``i`` cannot be enabled now ('' when it can)."""
        b = self.bridge
        if self.answer_wall[i] < 0:
            return "no valid command of it since it was braked"
        age = time.monotonic() - self.answer_wall[i]
        if age > b.command_timeout:
            return (f"its last command came {age:.1f} s ago (command timeout "
                    f"{b.command_timeout:g} s)")
        lag = (b.stamp_ns - self.answer_ns[i]) // b.period_ns
        if lag > MAX_LAG:
            return f"its commands answer samples {lag} control periods old (at most {MAX_LAG})"
        return ""

    def enable(self, i: int) -> tuple[bool, str]:
        """Release module ``i``'s brake if it answers; (success, message)."""
        b = self.bridge
        joint = b.names[i]
        if b.finished:
            return False, f"{joint}: the run is finished"
        if not b.braked[i]:
            if i in self.held_release:
                return True, self.held_release.pop(i)
            return True, f"{joint} is not braked: nothing to release"
        why = self.refusal(i)
        if not why:
            return True, self._release(i)
        why = f"{joint} is not answering: {why}; still braked"
        lockstep = b.realtime is None or b.realtime.warming
        if not lockstep or b.enable_hold <= 0 or i in self.hold_spent:
            return False, why
        if i not in self.holding:
            self.holding[i] = time.monotonic()
            b.get_logger().warning(
                f"{joint}: enable requested while not answering: the lockstep holds at t = "
                f"{common.ns_to_seconds(b.stamp_ns):.3f} s until it answers (at most "
                f"{b.enable_hold:g} s)")
        return False, (f"{why}; the lockstep holds at t = "
                       f"{common.ns_to_seconds(b.stamp_ns):.3f} s until it answers")

    def _release(self, i: int) -> str:
        """Release module ``i``'s brake at the current sample; the enable message."""
        b = self.bridge
        joint = b.names[i]
        b.braked[i] = False
        b.physics.set_brake(i, False)
        b.safe_state.remove(joint)
        now = time.monotonic()
        b.last_command_wall[i] = now
        if b.realtime is None or b.realtime.warming:     # lockstep (or the warm-up)
            b.got[i] = self.answer_ns[i] == b.stamp_ns
            b.cmd[i] = self.answer_value[i]
        else:
            b.held_ns[i] = self.answer_ns[i]
            b.cmd[i] = self.answer_value[i]
        b.counters["enabled"] += 1
        t = common.ns_to_seconds(b.stamp_ns)
        for fault in reversed(b.faults):
            if fault["joint"] == joint and "released_t" not in fault:
                fault["released_t"] = t
                break
        self.publish(i)
        b.get_logger().warning(f"{joint}: enabled at t = {t:.3f} s: brake released")
        return f"{joint} enabled at t = {t:.3f} s"

    def _enable_callback(self, i: int) -> Any:
        def callback(request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
            response.success, response.message = self.enable(i)
            if not response.success:
                self.bridge.get_logger().warning(f"enable refused: {response.message}",
                                                 throttle_duration_sec=1.0)
            return response
        return callback

"""Shared ROS 2 utilities of the hdforce nodes: discovery, QoS, topic names, stamps, JointState.

Everything here is a thin helper around rclpy message types; no control or physics logic.

Discovery
    :func:`ensure_local_discovery` must be called before every ``rclpy.init`` of the project:
    it sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the user set a value, so that no
    discovery traffic leaves the machine (docs/design.md §4).
QoS
    Every writer of the project offers reliable, keep last :data:`hdforce.bag.WRITER_DEPTH`
    (1000), volatile: :data:`CONTROL_QOS` for the encoder and command topics, :data:`TRUTH_QOS`
    for what only recorders read (``/sim/*`` ground truth, telemetry, ``/clock``). A reliable
    keep-last writer overwrites the samples a reader has not acknowledged once its history is
    full, so the history bounds how long a CPU-starved recorder may stall without losing
    messages: with keep last 10 a fresh-clone CI run's recorder lost 187 of 6,004 encoder
    messages; 1000 samples are 1 s at 1 kHz. The deeper history did not raise the publish cost
    (docs/design.md §4). Controllers read with :data:`SENSOR_QOS` (keep last 1).
Stamps
    Simulation time is handled as integer nanoseconds (``int``) so that a sample's stamp and the
    stamp of the command answering it compare exactly (no float round trip): sample ``k`` of a
    run with control period ``period_ns`` has stamp ``k * period_ns``.
JointState
    :func:`joint_state` fills a message from Python lists (cheaper than numpy arrays: ~8 µs vs
    ~14 µs, docs/design.md §4). Encoder messages carry no effort (the system is torque-sensorless).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

from builtin_interfaces.msg import Time
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from hdforce.bag import WRITER_DEPTH

#: Environment variable that limits DDS discovery (docs/design.md §4).
DISCOVERY_RANGE_ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE"

def reliable_qos(depth: int) -> QoSProfile:
    """Reliable, keep last ``depth``, volatile: every profile of the project."""
    return QoSProfile(  # type: ignore[no-untyped-call]
        reliability=ReliabilityPolicy.RELIABLE,
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        durability=DurabilityPolicy.VOLATILE,
    )


#: The encoder and command topics' writers: reliable, keep last 1000 (see the module docstring:
#: a recorder stalled for fewer than 1000 samples loses none).
CONTROL_QOS = reliable_qos(WRITER_DEPTH)

#: What only recorders read (``/sim/*`` ground truth, telemetry, ``/clock``): the same depth.
TRUTH_QOS = reliable_qos(WRITER_DEPTH)

#: A controller's encoder subscriptions: keep last 1. A controller must act on the freshest
#: sample: in lockstep only one sample is ever outstanding, and in real time a module that fell
#: behind must skip to the newest sample rather than work through a backlog of stale ones (with
#: depth 10 a late module answered samples up to 10 ms old).
SENSOR_QOS = reliable_qos(1)

#: ``event_callbacks=`` of publishers / subscriptions on the 1 kHz path: no QoS event handlers.
#: rclpy's default handlers (incompatible QoS / type warnings) add two entities per publisher or
#: subscription to every executor wait set, which is rebuilt on each ``spin_once``; without
#: them the lockstep loop runs markedly faster (``scripts/bench_bridge.py``). The price: a
#: peer with incompatible QoS is not warned about.
QUIET_PUBLISHER = PublisherEventCallbacks(use_default_callbacks=False)
QUIET_SUBSCRIPTION = SubscriptionEventCallbacks(use_default_callbacks=False)

#: Simulation time (rosgraph_msgs/Clock).
CLOCK_TOPIC = "/clock"
#: sensor_msgs/JointState: name = joints, position = true module angles (rad), velocity (rad/s),
#: effort = true transmitted joint torques (N·m, link side).
JOINT_TRUTH_TOPIC = "/sim/joint_truth"
#: sensor_msgs/JointState: name = joints, position = true harmonic-drive deflection (rad, link
#: side), effort = applied (saturated) motor torques (N·m, motor side).
DRIVE_TRUTH_TOPIC = "/sim/drive_truth"
#: sensor_msgs/JointState: name = ``<joint>/<part>`` for each joint and each of
#: :data:`DRIVE_PARTS`, position = the values (the transmitted torque's causes).
DRIVE_PARTS_TOPIC = "/sim/drive_parts"
#: The parts on :data:`DRIVE_PARTS_TOPIC`, per joint, in this order: spring, hysteresis and
#: damping torque (N·m, link side), kinematic error (rad), true motor and link angle (rad).
DRIVE_PARTS: tuple[str, ...] = ("spring_torque", "hysteresis_torque", "damping_torque",
                                "kinematic_error", "motor_angle", "link_angle")
#: sensor_msgs/JointState: name = joints, effort = τ_c = J_Φᵀ f in module coordinates (N·m).
CONSTRAINT_TORQUE_TOPIC = "/sim/constraint_torque"
#: geometry_msgs/Vector3Stamped: x = the scalar constraint force f (N); y = z = 0.
CONSTRAINT_FORCE_TOPIC = "/sim/constraint_force"
#: geometry_msgs/WrenchStamped: force.x, force.y = Cartesian force of the environment on the
#: end effector (N); torque = 0.
CONTACT_FORCE_TOPIC = "/sim/contact_force"
#: geometry_msgs/PointStamped: end-effector position (m), z = 0.
END_EFFECTOR_TOPIC = "/sim/end_effector"
#: diagnostic_msgs/DiagnosticArray: the bridge's counters.
STATUS_TOPIC = "/sim/status"

GROUND_TRUTH_TOPICS: tuple[str, ...] = (
    JOINT_TRUTH_TOPIC, DRIVE_TRUTH_TOPIC, DRIVE_PARTS_TOPIC, CONSTRAINT_TORQUE_TOPIC,
    CONSTRAINT_FORCE_TOPIC, CONTACT_FORCE_TOPIC, END_EFFECTOR_TOPIC, STATUS_TOPIC)

NS_PER_S = 1_000_000_000


def make_executor(context: Any = None) -> Any:
    """The executor every hdforce process spins: rclpy's events executor (``spin_once`` only).

    ``rclpy.experimental.EventsExecutor`` dispatches each message from a queue filled by the
    middleware's callbacks instead of rebuilding a wait set of every entity on each
    ``spin_once`` as ``SingleThreadedExecutor`` does. Its ``spin()`` is broken in this build
    (busy when idle, deaf to signals; docs/design.md §4), so callers loop on
    ``spin_once(timeout_sec=...)``. ``HDFORCE_EXECUTOR=single`` selects the
    ``SingleThreadedExecutor`` instead (for comparisons: ``scripts/bench_graph.py``).
    Measured in this build: the events executor fails ("null argument to internal routine") on
    a subscription callback that takes the message info, so every callback takes the message
    only (the recorder reads the info of what it drains itself).
    """
    if os.environ.get("HDFORCE_EXECUTOR", "events") == "single":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    from rclpy.experimental import EventsExecutor  # type: ignore[attr-defined]

    return EventsExecutor(context=context)


def ensure_local_discovery() -> None:
    """Set ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the user set a value.

    Call before every ``rclpy.init`` (the middleware reads it when the context starts).
    """
    if not os.environ.get(DISCOVERY_RANGE_ENV):
        os.environ[DISCOVERY_RANGE_ENV] = "LOCALHOST"


# ---------------------------------------------------------------------------------------------
# Topic names


def motor_encoder_topic(joint: str) -> str:
    """``/<joint>/motor_encoder``: motor-side angle and velocity (rad, rad/s, before the gear)."""
    return f"/{joint}/motor_encoder"


def link_encoder_topic(joint: str) -> str:
    """``/<joint>/link_encoder``: link-side angle and velocity (rad, rad/s)."""
    return f"/{joint}/link_encoder"


def effort_command_topic(joint: str) -> str:
    """``/<joint>/effort_command``: motor torque command (N·m, motor side) in ``effort[0]``."""
    return f"/{joint}/effort_command"


# ---------------------------------------------------------------------------------------------
# Stamps (integer nanoseconds)


def brake_topic(joint: str) -> str:
    """``/<joint>/brake``: the bridge's brake state of the module (JointState, ``position[0]``
    1.0 engaged / 0.0 released, stamped with the sample from which it holds; tagged with the
    link key; latched: :data:`LATCHED_QOS`)."""
    return f"/{joint}/brake"


def enable_service(joint: str) -> str:
    """``/<joint>/enable`` (std_srvs/Trigger, at the bridge): release a braked module that
    answers again."""
    return f"/{joint}/enable"


#: The brake state: reliable, transient local, keep last 1 (a module that joins later gets the
#: latest state).
LATCHED_QOS = QoSProfile(  # type: ignore[no-untyped-call]
    reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=1,
    durability=DurabilityPolicy.TRANSIENT_LOCAL)


def seconds_to_ns(seconds: float) -> int:
    """Nearest integer nanoseconds of ``seconds`` (s)."""
    return round(seconds * NS_PER_S)


def ns_to_seconds(ns: int) -> float:
    """Seconds (float) of ``ns`` integer nanoseconds."""
    return ns / NS_PER_S


def ns_to_time(ns: int) -> Time:
    """builtin_interfaces/Time of ``ns`` (>= 0) integer nanoseconds."""
    sec, nanosec = divmod(ns, NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


def set_stamp(stamp: Time, ns: int) -> None:
    """Write ``ns`` integer nanoseconds into an existing Time message (no allocation)."""
    sec, nanosec = divmod(ns, NS_PER_S)
    stamp.sec = sec
    stamp.nanosec = nanosec


def time_to_ns(stamp: Time) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time (exact)."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def stamp_ns(msg: JointState) -> int:
    """Integer nanoseconds of ``msg.header.stamp``."""
    s = msg.header.stamp
    return int(s.sec) * NS_PER_S + int(s.nanosec)


# ---------------------------------------------------------------------------------------------
# JointState


def joint_state(ns: int, names: Sequence[str], position: Sequence[float] | None = None,
                velocity: Sequence[float] | None = None,
                effort: Sequence[float] | None = None) -> JointState:
    """A JointState stamped ``ns`` (integer nanoseconds) from Python sequences.

    Parameters
    ----------
    ns : int
        Stamp, integer nanoseconds of simulation time.
    names : sequence of str
        Joint names (length n).
    position, velocity, effort : sequence of float, optional
        Length n each when given (rad, rad/s, N·m); an omitted field stays empty.
    """
    msg = JointState()
    set_stamp(msg.header.stamp, ns)
    msg.name = list(names)
    if position is not None:
        msg.position = list(position)
    if velocity is not None:
        msg.velocity = list(velocity)
    if effort is not None:
        msg.effort = list(effort)
    return msg


def encoder_message(ns: int, joint: str, angle: float, velocity: float = math.nan) -> JointState:
    """One encoder reading: name = [joint], position = [angle], velocity = [velocity] (empty
    when NaN: a real encoder gives angles only), no effort."""
    msg = JointState()
    set_stamp(msg.header.stamp, ns)
    msg.name = [joint]
    msg.position = [angle]
    msg.velocity = [] if math.isnan(velocity) else [velocity]
    return msg


def effort_message(ns: int, joint: str, motor_torque: float) -> JointState:
    """A command: name = [joint], effort = [motor_torque] (N·m, motor side), stamp ``ns``."""
    msg = JointState()
    set_stamp(msg.header.stamp, ns)
    msg.name = [joint]
    msg.effort = [motor_torque]
    return msg


def single_value(values: Sequence[float]) -> float | None:
    """The one finite value of a length-1 field, or None (empty, longer, NaN or inf)."""
    if len(values) != 1:
        return None
    x = float(values[0])
    return x if math.isfinite(x) else None

"""A simple holding controller for one joint module (tests and the temporary demo).

It subscribes to its module's two encoder topics, pairs the motor and link readings by stamp,
and answers every complete sample on ``/<joint>/effort_command`` with the sample's stamp. A
repeated stamp (the bridge republishes an unanswered sample) is answered with the same command.

Law (collocated motor-side PD around the rotor angle that holds the initial link angle ``q0``)::

    tau_g   = G_i(q0) from the nominal parameters             (static gravity torque, link side)
    theta_r = N (q0 + delta(tau_g) + e_I)                      (rotor angle that holds q0)
    tau_m   = Kp (theta_r - theta_m) - Kd theta_m_dot + tau_g / N     (N·m, motor side)
    e_I    += Ki (q0 - q) dt                                   (slow link-angle integral)

with ``delta`` the harmonic drive's deflection (eq. 13, :class:`hdforce.harmonic_drive.Compliance`)
and G from :class:`hdforce.dynamics.ChainDynamics` evaluated at the initial angles of all modules
(each module knows the configured initial state; no other module's measurement is used). The
PD is collocated (rotor angle and rotor velocity), which keeps it passive through the flexible
transmission; the link-side equivalent stiffness is ``Kp N²``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from rclpy.context import Context
from rclpy.node import Node
from sensor_msgs.msg import JointState

from hdforce import ros_common as common
from hdforce.config import Config
from hdforce.dynamics import ChainDynamics
from hdforce.harmonic_drive import Compliance

#: Default link-side equivalent stiffness Kp N² (N·m/rad) and damping ratio.
LINK_STIFFNESS = 3000.0
DAMPING_RATIO = 0.8
#: Integral rate (1/s) of the link-angle error.
INTEGRAL_RATE = 2.0


class HoldingController(Node):
    """Holds module ``joint`` at its initial link angle.

    Parameters
    ----------
    config : Config
        Nominal parameters (``config.nominal``), initial state and control period.
    joint : str
        The module's name.
    context : rclpy Context, optional
    link_stiffness : float
        Kp N² (N·m/rad, link side).
    integral_rate : float
        Ki (1/s); 0 disables the integral.
    node_name : str, optional
        Default ``hold_<joint>``.

    Attributes
    ----------
    answered : int
        Samples answered (distinct stamps).
    repeats : int
        Repeated stamps answered again.
    """

    def __init__(self, config: Config, joint: str, *, context: Context | None = None,
                 link_stiffness: float = LINK_STIFFNESS, integral_rate: float = INTEGRAL_RATE,
                 node_name: str | None = None, **node_kwargs: Any) -> None:
        node_kwargs.setdefault("start_parameter_services", False)
        super().__init__(node_name or f"hold_{joint}", context=context, **node_kwargs)
        nominal = config.nominal
        i = nominal.index(joint)
        mod = nominal.module(joint)
        self.joint = joint
        self.N = mod.gear_ratio
        self.limit = mod.motor_torque_limit
        q_init = np.array([config.initial.q[j] for j in nominal.names])
        self.tau_g = float(ChainDynamics(nominal).gravity_torque(q_init)[i])
        self.delta_g = Compliance(mod.harmonic_drive, mod.gear_ratio).deflection(self.tau_g)
        inertia = float(ChainDynamics(nominal).mass_matrix(q_init)[i, i])
        self.Kp = link_stiffness / self.N**2
        kd_link = 2.0 * DAMPING_RATIO * math.sqrt(link_stiffness * inertia)
        self.Kd = kd_link / self.N**2
        self.Ki = integral_rate
        self.dt = config.simulation.control_period
        self.q0: float | None = None
        self.e_int = 0.0
        self._motor: dict[int, tuple[float, float]] = {}
        self._link: dict[int, tuple[float, float]] = {}
        self._last_ns = -1
        self._last_cmd = 0.0
        self.answered = 0
        self.repeats = 0
        self._last_motor_angle: float | None = None
        qos = common.CONTROL_QOS
        self.pub = self.create_publisher(JointState, common.effort_command_topic(joint), qos,
                                         event_callbacks=common.QUIET_PUBLISHER)
        self.create_subscription(JointState, common.motor_encoder_topic(joint), self._on_motor,
                                 qos, event_callbacks=common.QUIET_SUBSCRIPTION)
        self.create_subscription(JointState, common.link_encoder_topic(joint), self._on_link,
                                 qos, event_callbacks=common.QUIET_SUBSCRIPTION)

    def _on_motor(self, msg: JointState) -> None:
        self._on_reading(self._motor, msg)

    def _on_link(self, msg: JointState) -> None:
        self._on_reading(self._link, msg)

    def _on_reading(self, store: dict[int, tuple[float, float]], msg: JointState) -> None:
        if len(msg.position) != 1 or len(msg.velocity) > 1:
            return
        ns = common.stamp_ns(msg)
        # Encoders give angles only by default: NaN velocity, differenced in _answer.
        vel = float(msg.velocity[0]) if msg.velocity else math.nan
        store[ns] = (float(msg.position[0]), vel)
        if ns in self._motor and ns in self._link:
            motor = self._motor.pop(ns)
            link = self._link.pop(ns)
            # Drop readings older than this pair (their partner will never come).
            for d in (self._motor, self._link):
                for old in [s for s in d if s < ns]:
                    del d[old]
            self._answer(ns, motor, link)

    def command(self, theta_m: float, theta_m_dot: float, q: float) -> float:
        """One update of the law; returns the saturated motor torque (N·m, motor side)."""
        if self.q0 is None:
            self.q0 = q
        theta_r = self.N * (self.q0 + self.delta_g + self.e_int)
        tau = self.Kp * (theta_r - theta_m) - self.Kd * theta_m_dot + self.tau_g / self.N
        self.e_int += self.Ki * (self.q0 - q) * self.dt
        return max(-self.limit, min(self.limit, tau))

    def _answer(self, ns: int, motor: tuple[float, float], link: tuple[float, float]) -> None:
        if ns == self._last_ns:
            self.repeats += 1
            tau = self._last_cmd
        elif ns < self._last_ns:
            return
        else:
            w = motor[1]
            if math.isnan(w):
                prev = self._last_motor_angle
                w = 0.0 if prev is None else (motor[0] - prev) / self.dt
            self._last_motor_angle = motor[0]
            tau = self.command(motor[0], w, link[0])
            self._last_ns = ns
            self._last_cmd = tau
            self.answered += 1
        self.pub.publish(common.effort_message(ns, self.joint, tau))

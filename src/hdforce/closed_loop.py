"""The lockstep loop without middleware: Physics and one JointModuleLaw per module.

This is exactly what the bridge and the joint-module nodes do in lockstep (sample k -> every
module's command stamped k -> step), minus DDS. Each law sees only its own module's
:class:`~hdforce.control_law.ModuleSample`; ground truth is collected for evaluation only. It is
used by tests (the laws' closed-loop behaviour without ROS) and to cross-check the ROS graph
(a lockstep run through DDS gives bit-identical commands).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from hdforce_sim.physics import Physics

from hdforce.baseline import FreeSpaceBaseline
from hdforce.config import Config
from hdforce.control_law import JointModuleLaw, ModuleSample, ModuleTelemetry
from hdforce.controller_gains import gains_for
from hdforce.evaluation import RunRecord
from hdforce.gains import Gains


def module_sample(sample: Any, i: int) -> ModuleSample:
    """Module ``i``'s :class:`ModuleSample` of a :meth:`Physics.sample` (its two encoders)."""
    return ModuleSample(stamp=sample.stamp, motor_angle=float(sample.motor_angle[i]),
                        motor_velocity=float(sample.motor_velocity[i]),
                        link_angle=float(sample.link_angle[i]),
                        link_velocity=float(sample.link_velocity[i]))


def simulate(config: Config, duration: float, *, constrained: bool = True,
             baseline: FreeSpaceBaseline | None = None, gains: Gains | None = None
             ) -> RunRecord:
    """Run the task for ``duration`` simulated seconds; the aligned streams.

    Parameters
    ----------
    config : Config
    duration : float
        Simulation seconds.
    constrained : bool
        False: free space (the baseline run); force control is then off.
    baseline : FreeSpaceBaseline, optional
        τ_free for the constrained run; without it force control is off.
    gains : Gains, optional
        Default: :func:`hdforce.controller_gains.gains_for`.
    """
    g = gains if gains is not None else gains_for(config)
    names = config.joint_names
    n = len(names)
    laws = [JointModuleLaw(config, j, g, baseline if constrained else None) for j in names]
    physics = Physics(config, constrained=constrained)
    period = config.simulation.control_period
    steps = round(duration / period) + 1
    fields = ModuleTelemetry.field_names()
    t = np.zeros(steps)
    q = np.zeros((steps, n))
    tau = np.zeros((steps, n))
    f = np.zeros(steps)
    tau_hat = np.zeros((steps, n))
    motor = np.zeros((steps, n))
    qdot = np.zeros((steps, n))
    parts = np.zeros((steps, n, 6))
    tele = {j: np.zeros((steps, len(fields))) for j in names}
    cmd = np.zeros(n)
    try:
        for k in range(steps):
            s = physics.sample()
            gt = physics.ground_truth()
            for i, law in enumerate(laws):
                c = law.update(module_sample(s, i), period)
                cmd[i] = c.motor_torque
                tele[names[i]][k] = c.telemetry.values()
                tau_hat[k, i] = c.telemetry.tau_hat
            t[k] = s.stamp
            q[k] = gt.link_angle
            qdot[k] = gt.link_velocity
            parts[k] = np.stack([gt.spring_torque, gt.hysteresis_torque, gt.damping_torque,
                                 gt.kinematic_error, gt.motor_angle, gt.link_angle], axis=1)
            tau[k] = gt.joint_torque
            f[k] = gt.constraint_force
            motor[k] = physics.set_motor_torques(cmd)
            if not all(math.isfinite(x) for x in q[k]):
                raise FloatingPointError(f"the simulation diverged at t = {s.stamp:g} s")
            physics.step()
    finally:
        physics.close()
    return RunRecord(names=names, time=t, link_angle=q, joint_torque=tau, constraint_force=f,
                     tau_hat=tau_hat, motor_torque=motor, telemetry=tele,
                     telemetry_fields=fields, link_velocity=qdot, drive_parts=parts)

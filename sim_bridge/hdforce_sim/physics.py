"""The simulated robot: MuJoCo physics of harmonic-drive joint modules (no rclpy here).

:class:`Physics` is what the sim bridge steps (docs/architecture.md, "Physics"). It owns one
``MjModel`` built by :func:`hdforce_sim.model.build_model`, registers the harmonic-drive /
friction / brake parameters with the passive-force callback (:mod:`hdforce_sim.passive`), and
reports encoder samples and the ground truth in module coordinates.

Encoders (``sample``)
    Angles: true angle plus seeded Gaussian noise (``*_noise_std``, rad) when the std is > 0,
    then rounded to the nearest of ``2**bits`` counts per revolution when ``bits`` > 0.
    Velocities: none (NaN) unless the module's ``encoders.publish_velocity`` asks for them (the
    paper's idealized reproduction); then the true velocity, rounded to the angle's resolution
    per control period (``res / control_period``) when ``bits`` > 0.
Initial state
    ``config.initial`` module angles and velocities; each rotor is placed so that its spring
    carries the module's static gravity torque ``G(q0)`` (so a motor command of ``G/N`` holds
    the arm near rest), kinematic error included, and turns at ``N q̇0``; hysteresis states
    start at 0. The constraint's slider starts on the end effector. :meth:`Physics.reset`
    returns there and re-seeds the noise.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from hdforce.config import Config
from hdforce.errors import SimulationError

from .drive import Spring, kinematic_error
from .model import BuiltModel, build_model, make_params, springs
from .passive import PassiveParams, backend

FloatArray = NDArray[np.float64]

#: Largest |Φ(q0)| (m, or the constraint's units) accepted for a constrained initial state.
INITIAL_PHI_TOLERANCE = 1e-6


@dataclass(frozen=True)
class EncoderSample:
    """What the bridge publishes, module coordinates.

    Attributes
    ----------
    stamp : float
        Simulation time (s).
    motor_angle, motor_velocity : (n,) arrays
        Rotor angle (rad, before the gear) and velocity (rad/s), quantized/noisy as configured.
        A velocity is NaN for a module whose encoders publish none (the default).
    link_angle, link_velocity : (n,) arrays
        Module (link-side) angle (rad) and velocity (rad/s), as above.
    """

    stamp: float
    motor_angle: FloatArray
    motor_velocity: FloatArray
    link_angle: FloatArray
    link_velocity: FloatArray


@dataclass(frozen=True)
class GroundTruth:
    """Evaluation only; never given to a controller.

    Attributes
    ----------
    stamp : float
        Simulation time (s).
    joint_torque : (n,) array
        True transmitted torque, link side (N·m): spring + hysteresis + damping.
    deflection : (n,) array
        True deflection ``theta_m / N + kinematic_error - q`` (rad).
    spring_torque, hysteresis_torque, damping_torque : (n,) arrays
        The parts of ``joint_torque`` (N·m).
    kinematic_error : (n,) array
        The drive's kinematic error at the present wave-generator angle (rad, link side).
    motor_angle, motor_velocity : (n,) arrays
        True rotor angles (rad) and velocities (rad/s).
    link_angle, link_velocity : (n,) arrays
        True module angles (rad) and velocities (rad/s).
    constraint_torque : (n,) array
        τ_c, the environment's torque on the robot in module coordinates (N·m).
    constraint_force : float
        f of τ_c = J_Φᵀ f (least squares) for the configured Φ (N); 0 in free space.
    normal_force : (2,) array
        Cartesian force of the environment on the end effector (N).
    end_effector : (2,) array
        End-effector position (m).
    motor_torque : (n,) array
        Applied (saturated) motor torque (N·m, motor side).
    """

    stamp: float
    joint_torque: FloatArray
    deflection: FloatArray
    link_angle: FloatArray
    link_velocity: FloatArray
    constraint_torque: FloatArray
    constraint_force: float
    normal_force: FloatArray
    end_effector: FloatArray
    motor_torque: FloatArray
    spring_torque: FloatArray
    hysteresis_torque: FloatArray
    damping_torque: FloatArray
    kinematic_error: FloatArray
    motor_angle: FloatArray
    motor_velocity: FloatArray


def _unregister(address: int) -> None:
    backend().unregister(address)


class Physics:
    """MuJoCo physics of ``config.plant`` on ``config.constraint``.

    Parameters
    ----------
    config : Config
    constrained : bool
        False simulates free space whatever the configuration's constraint.
    seed : int or None
        Seed of the encoder noise; None uses ``config.simulation.seed``.

    Attributes
    ----------
    names : tuple of str
        Module names.
    n : int
    physics_dt, control_period : float
        Integrator step and sample period (s).
    built : BuiltModel
        The model and its addresses (for tests and tools).
    model : mujoco.MjModel
    data : mujoco.MjData
        The live state (do not modify between steps).

    Raises
    ------
    SimulationError
        When the model cannot be built, or the initial state is off the constraint.
    """

    def __init__(self, config: Config, *, constrained: bool = True,
                 seed: int | None = None) -> None:
        self.config = config
        self.built: BuiltModel = build_model(config, constrained)
        self.model = self.built.model
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)
        self.names = config.plant.names
        self.n = len(self.names)
        self.physics_dt = config.simulation.physics_dt
        self.control_period = config.simulation.control_period
        self._substeps = config.simulation.substeps
        self._seed = config.simulation.seed if seed is None else seed
        self._springs = springs(config)
        mods = config.plant.modules
        self._mods = mods
        #: Whether each module's encoders publish velocities (ideal reproduction only).
        self.publishes_velocity = tuple(m.encoders.publish_velocity for m in mods)
        self._N = np.array([m.gear_ratio for m in mods])
        self._limit = np.array([m.motor_torque_limit for m in mods])
        self._enc = [m.encoders for m in mods]
        self._chain = self.built.chain
        self._backend = backend()
        self.params: PassiveParams = make_params(config, self.built)
        self._backend.register(self.model, self.params)
        self._address = int(self.model._address)
        self._finalizer = weakref.finalize(self, _unregister, self._address)
        self._qpos0, self._qvel0 = self._initial_state()
        self._applied = np.zeros(self.n)
        self._k = 0
        self._rng = np.random.default_rng(self._seed)
        self.reset()

    # ----------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Simulation time (s): control periods stepped since the last reset."""
        return float(self._k * self.control_period)

    @property
    def gear_ratios(self) -> FloatArray:
        """Each module's gear ratio N (n,)."""
        return self._N.copy()

    @property
    def springs(self) -> tuple[Spring, ...]:
        """Each module's true spring law (the simulator's own model)."""
        return self._springs

    @property
    def passive_backend(self) -> str:
        """``"c"`` or ``"python"``."""
        return self._backend.kind

    def close(self) -> None:
        """Unregister from the passive callback (also done when garbage collected)."""
        self._finalizer()

    def __enter__(self) -> Physics:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------------------------
    def _initial_state(self) -> tuple[FloatArray, FloatArray]:
        cfg = self.config
        b = self.built
        q0 = np.array([cfg.initial.q[m] for m in self.names])
        qd0 = np.array([cfg.initial.qdot[m] for m in self.names])
        if b.constraint != "none":
            phi = b.phi.phi(q0)
            if abs(phi) > INITIAL_PHI_TOLERANCE:
                raise SimulationError(
                    f"{cfg.path}: initial_state.q: is off the {b.constraint} constraint "
                    f"(phi = {phi:.3g}, tolerance {INITIAL_PHI_TOLERANCE:g})")
        r0 = self._chain.relative_from_module(q0)
        rd0 = self._chain.relative_from_module(qd0)
        d = self._scratch
        mujoco.mj_resetData(self.model, d)
        d.qpos[b.link_qadr] = r0
        d.qvel[:] = 0.0
        d.qpos[b.rotor_qadr] = self._N * q0
        mujoco.mj_forward(self.model, d)
        G = self._chain.module_torques_from_relative(d.qfrc_bias[b.link_dadr])
        delta0 = np.array([c.deflection(float(g))
                           for c, g in zip(self._springs, G, strict=True)])
        qpos = d.qpos.copy()
        qvel = np.zeros(self.model.nv)
        theta0 = self._N * (q0 + delta0)
        # theta/N + ke(theta) = q0 + delta0: a contraction (N |ke'| << 1), a few iterations.
        for i, mod in enumerate(self._mods):
            if mod.transmission.kinematic_error:
                for _ in range(50):
                    theta0[i] = self._N[i] * (q0[i] + delta0[i]
                                              - kinematic_error(mod, float(theta0[i])))
        qpos[b.rotor_qadr] = theta0
        qvel[b.link_dadr] = rd0
        qvel[b.rotor_dadr] = self._N * qd0
        if len(b.slider_qadr):
            sq, sv = b.phi.slider_state(q0.tolist(), qd0.tolist())
            qpos[b.slider_qadr] = sq
            qvel[b.slider_dadr] = sv
        return qpos, qvel

    def reset(self) -> None:
        """Return to the initial state: brakes released, motor torques zero, noise re-seeded."""
        d = self.data
        mujoco.mj_resetData(self.model, d)
        d.qpos[:] = self._qpos0
        d.qvel[:] = self._qvel0
        d.ctrl[:] = 0.0
        for i in range(self.n):
            self.params.brake_on[i] = 0
        self._applied = np.zeros(self.n)
        self._k = 0
        self._rng = np.random.default_rng(self._seed)
        self._bad_qacc = 0
        mujoco.mj_forward(self.model, d)

    def set_motor_torques(self, tau_m: FloatArray) -> FloatArray:
        """Command the motors (N·m, motor side) until the next call.

        Parameters
        ----------
        tau_m : (n,) array

        Returns
        -------
        (n,) array
            The applied torques, saturated at each module's ``motor_torque_limit``.

        Raises
        ------
        ValueError
            On a wrong shape or a value that is not finite.
        """
        tau = np.asarray(tau_m, dtype=float)
        if tau.shape != (self.n,):
            raise ValueError(f"motor torques must have shape ({self.n},), got {tau.shape}")
        if not np.all(np.isfinite(tau)):
            bad = self.names[int(np.flatnonzero(~np.isfinite(tau))[0])]
            raise ValueError(f"motor torque of {bad} is not finite: {list(tau)}")
        applied: FloatArray = np.clip(tau, -self._limit, self._limit)
        self.data.ctrl[self.built.actuator] = applied
        self._applied = applied
        return applied.copy()

    def set_brake(self, index: int, engaged: bool) -> None:
        """Engage (hold the rotor at its present angle) or release module ``index``'s brake."""
        if not 0 <= index < self.n:
            raise ValueError(f"brake index must be in [0, {self.n}), got {index}")
        if engaged:
            if not self.params.brake_on[index]:
                self.params.brake_angle[index] = float(
                    self.data.qpos[self.built.rotor_qadr[index]])
                self.params.brake_on[index] = 1
        else:
            self.params.brake_on[index] = 0

    def step(self) -> None:
        """Advance one control period (``control_period / physics_dt`` RK4 steps).

        Raises
        ------
        SimulationError
            When the integration diverged.
        """
        m, d = self.model, self.data
        self._backend.install()
        for _ in range(self._substeps):
            mujoco.mj_step(m, d)
        self._k += 1
        bad = int(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        if bad != self._bad_qacc or not np.all(np.isfinite(d.qpos)):
            self._bad_qacc = bad
            raise SimulationError(f"physics diverged at t = {self.time:.6f} s "
                                  f"(MuJoCo reset the state)")

    # ----------------------------------------------------------------------------------
    def module_angles(self) -> tuple[FloatArray, FloatArray]:
        """True module angles (rad) and velocities (rad/s), each (n,)."""
        b = self.built
        return (self._chain.module_from_relative(self.data.qpos[b.link_qadr]),
                self._chain.module_from_relative(self.data.qvel[b.link_dadr]))

    def _encode(self, angle: FloatArray, vel: FloatArray,
                which: str) -> tuple[FloatArray, FloatArray]:
        a = angle.copy()
        v = vel.copy()
        for i, enc in enumerate(self._enc):
            std = enc.motor_noise_std if which == "motor" else enc.link_noise_std
            bits = enc.motor_bits if which == "motor" else enc.link_bits
            if std > 0.0:
                a[i] += std * self._rng.standard_normal()
            if bits > 0:
                res = 2.0 * math.pi / float(2 ** bits)
                a[i] = round(a[i] / res) * res
                vres = res / self.control_period
                v[i] = round(v[i] / vres) * vres
            if not enc.publish_velocity:
                v[i] = math.nan
        return a, v

    def sample(self) -> EncoderSample:
        """The encoder pair of every module at the present time (see the module docstring)."""
        b = self.built
        q, qd = self.module_angles()
        th = self.data.qpos[b.rotor_qadr].copy()
        w = self.data.qvel[b.rotor_dadr].copy()
        ma, mv = self._encode(th, w, "motor")
        la, lv = self._encode(q, qd, "link")
        return EncoderSample(stamp=self.time, motor_angle=ma, motor_velocity=mv,
                             link_angle=la, link_velocity=lv)

    def forward_scratch(self) -> mujoco.MjData:
        """A scratch ``MjData`` holding ``mj_forward`` of the present state (no side effect on
        the live data, so calling it never changes the trajectory)."""
        s, d = self._scratch, self.data
        s.time = d.time
        s.qpos[:] = d.qpos
        s.qvel[:] = d.qvel
        s.act[:] = d.act
        s.ctrl[:] = d.ctrl
        s.qacc_warmstart[:] = d.qacc_warmstart
        mujoco.mj_forward(self.model, s)
        return s

    def ground_truth(self) -> GroundTruth:
        """The true transmitted torques and constraint force at the present time."""
        b = self.built
        s = self.forward_scratch()
        _, parts = self._backend.eval(self.params, s.qpos, s.qvel, s.act, self.model.nv,
                                      self.n)
        q, qd = self.module_angles()
        ke = parts[:, 4].copy()
        delta = s.qpos[b.rotor_qadr] / self._N + ke - q
        if b.constraint == "none":
            tau_c = np.zeros(self.n)
            f = 0.0
            normal = np.zeros(2)
        else:
            tau_c = self._chain.module_torques_from_relative(s.qfrc_constraint[b.link_dadr])
            J = b.phi.jacobian(q)
            jj = float(J @ J)
            f = float(J @ tau_c) / jj if jj > 0.0 else 0.0
            normal = b.phi.force_vector(q, f)
        return GroundTruth(stamp=self.time, joint_torque=parts[:, 0].copy(), deflection=delta,
                           link_angle=q, link_velocity=qd, constraint_torque=tau_c,
                           constraint_force=f, normal_force=normal,
                           end_effector=self._chain.end_effector(q),
                           motor_torque=self._applied.copy(),
                           spring_torque=parts[:, 1].copy(),
                           hysteresis_torque=parts[:, 2].copy(),
                           damping_torque=parts[:, 3].copy(), kinematic_error=ke,
                           motor_angle=s.qpos[b.rotor_qadr].copy(),
                           motor_velocity=s.qvel[b.rotor_dadr].copy())

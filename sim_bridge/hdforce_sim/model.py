"""The MuJoCo model of a chain of harmonic-drive joint modules, built in code (``mujoco.MjSpec``).

Layout (planar, x-y plane, every hinge axis z, gravity ``config.plant.gravity``):

* Module ``i`` has a link body ``<name>_link`` on hinge ``<name>/link`` (the *relative* angle
  ``r_i`` of its link to the previous link, or to the world for module 0) placed at the end of
  the previous link, and a rotor body ``<name>_rotor`` on hinge ``<name>/rotor`` (the motor angle
  ``theta_m_i`` relative to the rotor's stator) with ``rotor_inertia`` about z and ``rotor_mass``
  on its axis.
* ``serial`` module: the rotor's stator is the previous link (world for module 0), at the joint.
  ``base`` module (docs/design.md §5): the rotor sits on the world at the origin, its gear
  drives the absolute angle of its link (parallelogram or belt). In both cases the module angle
  is ``q = T r`` (:class:`hdforce.kinematics.PlanarChain`) and the deflection is
  ``theta_m / N - q``; the spring itself is applied by the passive callback
  (:mod:`hdforce_sim.passive`), not by MuJoCo elements.
* A motor actuator ``<name>/motor`` (gear 1, motor-side torque, unlimited: saturation is done
  by :class:`hdforce_sim.physics.Physics`) on each rotor hinge.
* For a module whose drive has hysteresis, an actuator ``<name>/hysteresis`` with user dynamics
  and no force (gain 0): its activation is the Dahl hysteresis torque, integrated by RK4 from
  ``mjcb_act_dyn`` (:mod:`hdforce_sim.passive`).
* Site ``end_effector`` at the end of the last link.
* Constraint (bilateral, frictionless, docs/design.md §5): the mechanism
  the constraint type describes (:meth:`hdforce.constraints.base.Constraint.placement`, plain
  data), built here without naming a type: light slider bodies (``SLIDER_MASS``, gravity
  compensated), each on one slide or hinge joint, ``connect`` equalities between pairs of
  sites (one of them the end-effector site), and for a held module angle ``q_j = q*`` a
  ``joint`` equality on the relative angles (``q = T r``: ``r_j = q* - r_k`` when q_j also
  contains one other relative angle r_k). Equalities use solref ``(2 physics_dt, 1)`` and
  solimp ``(0.9999, 0.9999, 0.001)``.
* RK4 integrator at ``physics_dt``; contacts disabled (there are no collision geoms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from hdforce.config import Config
from hdforce.constraints import Constraint, Placement, make_constraint
from hdforce.errors import SimulationError
from hdforce.kinematics import PlanarChain

from .drive import CatalogSpring, PaperSpring, Spring, spring_of
from .passive import MAXH, MAXN, PassiveParams, callback_suspended

IntArray = NDArray[np.int64]

#: Mass (kg) of the slider body that carries the constraint.
SLIDER_MASS = 1e-3
#: Inertia (kg·m²) of the slider body about its center of mass.
SLIDER_INERTIA = 1e-8
#: Equality impedance (docs/design.md §5).
SOLIMP = (0.9999, 0.9999, 0.001, 0.5, 2.0)
#: Brake natural frequency times physics_dt (RK4 is accurate well below 1).
BRAKE_OMEGA_DT = 0.5


@dataclass(frozen=True)
class BuiltModel:
    """A compiled model and where its pieces live.

    Attributes
    ----------
    model : mujoco.MjModel
    chain : PlanarChain
    phi : Constraint
        The configured constraint's Φ (also when free space was built).
    constraint : str
        The type that was built (``none`` for free space).
    placement : Placement
        The mechanism that was built.
    rotor_qadr, rotor_dadr, link_qadr, link_dadr : (n,) int arrays
        qpos / qvel addresses of each module's rotor and link hinges.
    actuator : (n,) int array
        Actuator id of each module's motor.
    hysteresis_actuator, hysteresis_adr : (n,) int arrays
        Actuator id and activation address of each module's hysteresis state, -1 for none.
    slider_qadr, slider_dadr : (k,) int arrays
        qpos / qvel addresses of the placement's slider joints (in its order; empty without).
    ee_site : int
        Site id of the end effector.
    held_angle : float
        The held module angle q* (rad) of a placement with a hold, NaN otherwise.
    """

    model: mujoco.MjModel
    chain: PlanarChain
    phi: Constraint
    constraint: str
    placement: Placement
    rotor_qadr: IntArray
    rotor_dadr: IntArray
    link_qadr: IntArray
    link_dadr: IntArray
    actuator: IntArray
    hysteresis_actuator: IntArray
    hysteresis_adr: IntArray
    slider_qadr: IntArray
    slider_dadr: IntArray
    ee_site: int
    held_angle: float


def _inertial(body: mujoco.MjsBody, mass: float, com: float, inertia: float) -> None:
    body.explicitinertial = True
    body.mass = mass
    body.ipos = [com, 0.0, 0.0]
    body.inertia = [inertia, inertia, inertia]


def build_model(config: Config, constrained: bool = True) -> BuiltModel:
    """Build and compile the MuJoCo model of ``config.plant`` (see the module docstring).

    Parameters
    ----------
    config : Config
    constrained : bool
        False builds free space whatever ``config.constraint`` says.

    Raises
    ------
    SimulationError
        One line, when the configuration cannot be simulated.
    """
    robot = config.plant
    n = len(robot.modules)
    if n > MAXN:
        raise SimulationError(f"{config.path}: plant.modules: at most {MAXN} modules can be "
                              f"simulated, got {n}")
    chain = PlanarChain(robot)
    phi = make_constraint(config.constraint, robot)
    ctype = config.constraint.type if constrained else "none"
    q0 = [config.initial.q[m] for m in robot.names]
    placement = phi.placement(q0) if constrained else Placement()
    dt = config.simulation.physics_dt

    spec = mujoco.MjSpec()
    spec.modelname = config.name
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.compiler.autolimits = True
    spec.option.timestep = dt
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    spec.option.gravity = [robot.gravity[0], robot.gravity[1], 0.0]
    spec.option.disableflags = int(mujoco.mjtDisableBit.mjDSBL_CONTACT)

    world = spec.worldbody
    parent = world
    prev_length = 0.0
    for i, mod in enumerate(robot.modules):
        stator = world if (mod.mounting == "base" or i == 0) else parent
        rotor_pos = [0.0 if mod.mounting == "base" else prev_length, 0.0, 0.0]
        rotor = stator.add_body(name=f"{mod.name}_rotor", pos=rotor_pos)
        _inertial(rotor, mod.rotor_mass, 0.0, mod.rotor_inertia)
        rotor.add_joint(name=f"{mod.name}/rotor", type=mujoco.mjtJoint.mjJNT_HINGE,
                        axis=[0.0, 0.0, 1.0])
        link = parent.add_body(name=f"{mod.name}_link", pos=[prev_length, 0.0, 0.0])
        ln = mod.link
        _inertial(link, ln.mass, ln.com, ln.inertia)
        link.add_joint(name=f"{mod.name}/link", type=mujoco.mjtJoint.mjJNT_HINGE,
                       axis=[0.0, 0.0, 1.0])
        link.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.02, 0.0, 0.0],
                      fromto=[0.0, 0.0, 0.0, ln.length, 0.0, 0.0], contype=0, conaffinity=0)
        act = spec.add_actuator(name=f"{mod.name}/motor", target=f"{mod.name}/rotor",
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.gainprm[0] = 1.0
        if mod.transmission.hysteresis.torque > 0.0:
            hys = spec.add_actuator(name=f"{mod.name}/hysteresis", target=f"{mod.name}/rotor",
                                    trntype=mujoco.mjtTrn.mjTRN_JOINT)
            hys.dyntype = mujoco.mjtDyn.mjDYN_USER
            hys.actdim = 1
            hys.gainprm[0] = 0.0
        parent = link
        prev_length = ln.length
    parent.add_site(name="end_effector", pos=[prev_length, 0.0, 0.0])

    held_angle = _add_placement(spec, placement, chain, robot.names, 2.0 * dt, config.path)
    try:
        with callback_suspended():
            model = spec.compile()
    except Exception as exc:  # mujoco raises ValueError with a multi-line text
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise SimulationError(f"{config.path}: cannot build the MuJoCo model: {first}") from None

    def jnt(name: str) -> tuple[int, int]:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        return int(model.jnt_qposadr[jid]), int(model.jnt_dofadr[jid])

    names = robot.names
    rot = [jnt(f"{m}/rotor") for m in names]
    lnk = [jnt(f"{m}/link") for m in names]
    acts = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{m}/motor")
            for m in names]
    hys_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{m}/hysteresis")
               for m in names]
    hys_adr = [int(model.actuator_actadr[a]) if a >= 0 else -1 for a in hys_ids]
    sliders = [jnt(f"{b.name}/{b.joint}") for b in placement.bodies]
    return BuiltModel(
        model=model, chain=chain, phi=phi, constraint=ctype, placement=placement,
        rotor_qadr=np.array([a for a, _ in rot], dtype=np.int64),
        rotor_dadr=np.array([b for _, b in rot], dtype=np.int64),
        link_qadr=np.array([a for a, _ in lnk], dtype=np.int64),
        link_dadr=np.array([b for _, b in lnk], dtype=np.int64),
        actuator=np.array(acts, dtype=np.int64),
        hysteresis_actuator=np.array(hys_ids, dtype=np.int64),
        hysteresis_adr=np.array(hys_adr, dtype=np.int64),
        slider_qadr=np.array([a for a, _ in sliders], dtype=np.int64),
        slider_dadr=np.array([b for _, b in sliders], dtype=np.int64),
        ee_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "end_effector"),
        held_angle=held_angle)


_SLIDER_AXES = {"slide_x": (mujoco.mjtJoint.mjJNT_SLIDE, [1.0, 0.0, 0.0]),
                "slide_y": (mujoco.mjtJoint.mjJNT_SLIDE, [0.0, 1.0, 0.0]),
                "hinge": (mujoco.mjtJoint.mjJNT_HINGE, [0.0, 0.0, 1.0])}


def _add_placement(spec: mujoco.MjSpec, placement: Placement, chain: PlanarChain,
                   names: tuple[str, ...], timeconst: float, path: str) -> float:
    """Add the constraint's mechanism to ``spec``; the held module angle (rad) or NaN."""
    solref = [timeconst, 1.0]
    bodies = {"world": spec.worldbody}
    for sb in placement.bodies:
        body = bodies[sb.parent].add_body(
            name=sb.name, pos=[sb.pos[0], sb.pos[1], 0.0],
            quat=[math.cos(0.5 * sb.angle), 0.0, 0.0, math.sin(0.5 * sb.angle)])
        body.explicitinertial = True
        body.mass = SLIDER_MASS
        body.ipos = [sb.com[0], sb.com[1], 0.0]
        body.inertia = [SLIDER_INERTIA] * 3
        body.gravcomp = 1.0
        kind, axis = _SLIDER_AXES[sb.joint]
        body.add_joint(name=f"{sb.name}/{sb.joint}", type=kind, axis=axis)
        for site, (x, y) in sb.sites:
            body.add_site(name=site, pos=[x, y, 0.0])
        bodies[sb.name] = body
    for site1, site2 in placement.connects:
        eq = spec.add_equality(type=mujoco.mjtEq.mjEQ_CONNECT, objtype=mujoco.mjtObj.mjOBJ_SITE,
                               name1=site1, name2=site2)
        eq.data = np.zeros(len(eq.data))
        eq.solref = solref
        eq.solimp = list(SOLIMP)
    if placement.hold is None:
        return math.nan
    j, angle = placement.hold
    # q_j = T[j] r: one joint equality holds it when q_j = r_j (+ r_k for one other k)
    row = chain.T[j]
    others = [k for k in range(chain.n) if k != j and abs(row[k]) > 1e-12]
    if abs(row[j] - 1.0) > 1e-12 or len(others) > 1 or any(
            abs(row[k] - 1.0) > 1e-12 for k in others):
        raise SimulationError(f"{path}: constraint.joint: cannot hold module "
                              f"{names[j]!r} with one joint equality")
    eq = spec.add_equality(name="constraint", type=mujoco.mjtEq.mjEQ_JOINT,
                           objtype=mujoco.mjtObj.mjOBJ_JOINT, name1=f"{names[j]}/link")
    poly = np.zeros(len(eq.data))
    poly[0] = angle
    if others:
        poly[1] = -1.0
        eq.name2 = f"{names[others[0]]}/link"
    eq.data = poly
    eq.solref = solref
    eq.solimp = list(SOLIMP)
    return angle


def springs(config: Config) -> tuple[Spring, ...]:
    """Each module's true spring law (``config.plant``, the simulator's own model)."""
    return tuple(spring_of(m) for m in config.plant.modules)


def make_params(config: Config, built: BuiltModel) -> PassiveParams:
    """The passive callback's parameters for ``built`` (brakes released).

    The brake is a spring-damper on the rotor, critically damped at the natural frequency
    ``BRAKE_OMEGA_DT / physics_dt`` of the rotor inertia alone.
    """
    p = PassiveParams()
    robot = config.plant
    n = len(robot.modules)
    p.n = n
    omega_b = BRAKE_OMEGA_DT / config.simulation.physics_dt
    p.hys_rate_max = 1.0 / config.simulation.physics_dt
    for i, (mod, spring) in enumerate(zip(robot.modules, springs(config), strict=True)):
        p.rotor_qadr[i] = int(built.rotor_qadr[i])
        p.rotor_dadr[i] = int(built.rotor_dadr[i])
        p.link_qadr[i] = int(built.link_qadr[i])
        p.link_dadr[i] = int(built.link_dadr[i])
        for j in range(n):
            p.T[i * MAXN + j] = float(built.chain.T[i, j])
        hd = mod.harmonic_drive
        p.N[i] = mod.gear_ratio
        p.K_fo[i], p.C_f[i], p.K_go[i], p.C_g[i] = hd.K_fo, hd.C_f, hd.K_go, hd.C_g
        paper = PaperSpring.from_params(hd, mod.gear_ratio)
        p.tau_lim[i] = paper.torque_limit
        p.d_lim[i] = paper.deflection(paper.torque_limit)
        p.k_end[i] = paper.stiffness(paper.torque_limit)
        tr = mod.transmission
        p.spring_type[i] = 1 if isinstance(spring, CatalogSpring) else 0
        if isinstance(spring, CatalogSpring):
            p.cat_K1[i], p.cat_K2[i], p.cat_K3[i] = spring.K1, spring.K2, spring.K3
            p.cat_T1[i], p.cat_T2[i] = spring.T1, spring.T2
        if len(tr.kinematic_error) > MAXH:
            raise SimulationError(f"{config.path}: plant.modules[{i}].transmission."
                                  f"kinematic_error: at most {MAXH} harmonics")
        p.ke_n[i] = len(tr.kinematic_error)
        for k, h in enumerate(tr.kinematic_error):
            p.ke_order[i * MAXH + k] = float(h.order)
            p.ke_amp[i * MAXH + k] = h.amplitude
            p.ke_phase[i * MAXH + k] = h.phase
        p.damping[i] = tr.damping
        p.drive_coulomb[i] = tr.friction.coulomb
        p.drive_load[i] = tr.friction.load
        p.hys_act[i] = int(built.hysteresis_actuator[i])
        p.hys_adr[i] = int(built.hysteresis_adr[i])
        p.hys_tau[i] = tr.hysteresis.torque if tr.hysteresis.torque > 0.0 else 1.0
        p.hys_sigma[i] = tr.hysteresis.stiffness
        fr = mod.friction
        p.link_viscous[i], p.link_coulomb[i] = fr.link_viscous, fr.link_coulomb
        p.motor_viscous[i], p.motor_coulomb[i] = fr.motor_viscous, fr.motor_coulomb
        p.vscale[i] = fr.coulomb_velocity_scale
        # The rotor turns N times faster: its Coulomb law is smoothed over N times the scale.
        p.mvscale[i] = fr.coulomb_velocity_scale * mod.gear_ratio
        p.brake_on[i] = 0
        p.brake_angle[i] = 0.0
        p.brake_k[i] = mod.rotor_inertia * omega_b * omega_b
        p.brake_c[i] = 2.0 * mod.rotor_inertia * omega_b
    return p

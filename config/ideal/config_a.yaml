# IDEAL variant of configuration a (the paper's idealized world, for reproducing its figures):
# the simulated drive is exactly the law the controllers are told (eqs. 9-13, no kinematic
# error, hysteresis, damping or internal friction), the encoders are exact and also hand out the
# true velocities, and the controllers are told the true parameters. config/config_a.yaml is
# the realistic default.
# Configuration a of the paper (section 5, Fig. 3a): a 2-module arm whose end effector rides in
# a frictionless slot on the wall x = 1 m (eq. 74: l1 cos q1 + l2 cos q2 - 1 = 0, with q2 the
# absolute angle of link 2, so module 2 is a base-mounted drive; DESIGN section 5).
# l2 = 1/cos(1) - 1 puts the paper's q(0) = (1, 1) on the wall.
name: ideal_config_a

plant:
  gravity: [0.0, -9.81]          # m/s^2, the arm moves in a vertical plane
  modules:
    - name: joint1
      mounting: serial
      gear_ratio: 100.0
      harmonic_drive: {K_fo: 1.0e4, C_f: 0.01, K_go: 4.0, C_g: 2.0}
      rotor_inertia: 3.0e-5      # kg m^2, motor side
      rotor_mass: 0.2            # kg
      friction: {link_viscous: 0.2, link_coulomb: 0.1, motor_viscous: 1.0e-5,
                 motor_coulomb: 1.0e-3, coulomb_velocity_scale: 0.01}
      motor_torque_limit: 1.5    # N m, motor side (150 N m at the link)
      encoders: {motor_bits: 0, link_bits: 0, publish_velocity: true}   # ideal: exact angles and velocities
      link: {length: 1.0, mass: 2.0, com: 0.5, inertia: 0.16666667}
    - name: joint2
      mounting: base
      gear_ratio: 100.0
      harmonic_drive: {K_fo: 1.0e4, C_f: 0.01, K_go: 4.0, C_g: 2.0}
      rotor_inertia: 3.0e-5
      rotor_mass: 0.2
      friction: {link_viscous: 0.2, link_coulomb: 0.1, motor_viscous: 1.0e-5,
                 motor_coulomb: 1.0e-3, coulomb_velocity_scale: 0.01}
      motor_torque_limit: 1.5
      encoders: {motor_bits: 0, link_bits: 0, publish_velocity: true}
      link: {length: 0.85081572, mass: 1.5, com: 0.42540786, inertia: 0.09048596}

# What the controllers are told; per-module overrides of the plant, e.g.
#   nominal: {joint1: {link: {mass: 2.4}}}
nominal: {}

constraint:
  type: line                     # phi = n . (p - point): the wall x = 1
  point: [1.0, 0.0]
  normal: [1.0, 0.0]

task:
  smooth_start: 2.0              # s, quintic blend from q(0) onto the task
  references:
    joint1: {type: sinusoid, cos: 0.5, sin: 0.3, omega: 1.0}   # eq. 75
    joint2: {type: on_constraint}                               # eq. 76
  force: {type: sinusoid, sin: 10.0, omega: 1.0}                # eq. 77, N

initial_state:
  q: {joint1: 1.0, joint2: 1.0}
  qdot: {joint1: 0.0, joint2: 0.0}

simulation:
  physics_dt: 0.0005
  control_period: 0.001
  seed: 0
  command_timeout: 1.0

controller:
  law: project

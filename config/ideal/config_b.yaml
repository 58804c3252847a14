# IDEAL variant of configuration b (the paper's idealized world, for reproducing its figures):
# the simulated drive is exactly the law the controllers are told (eqs. 9-13, no kinematic
# error, hysteresis, damping or internal friction), the encoders are exact and also hand out the
# true velocities, and the controllers are told the true parameters. config/config_b.yaml is
# the realistic default.
# Configuration b of the paper (section 5, Fig. 3b): a serial 2-module arm whose end effector
# rides on a circle about the base. The paper's constraint l1 + l2 cos q2 - 1.5 = 0 fixes the
# relative elbow angle q2 = 2 pi / 3, which needs l1 - l2/2 = 1.5 (DESIGN section 5).
# The paper's q(0) = (1, 1) is not on it; the nearest state on the circle is (1, 2 pi / 3).
name: ideal_config_b

plant:
  gravity: [0.0, -9.81]
  modules:
    - name: joint1
      mounting: serial
      gear_ratio: 100.0
      harmonic_drive: {K_fo: 1.0e4, C_f: 0.01, K_go: 4.0, C_g: 2.0}
      rotor_inertia: 3.0e-5
      rotor_mass: 0.2
      friction: {link_viscous: 0.2, link_coulomb: 0.1, motor_viscous: 1.0e-5,
                 motor_coulomb: 1.0e-3, coulomb_velocity_scale: 0.01}
      motor_torque_limit: 1.5
      encoders: {motor_bits: 0, link_bits: 0, publish_velocity: true}
      link: {length: 1.925, mass: 2.0, com: 0.9625, inertia: 0.61760417}
    - name: joint2
      mounting: serial
      gear_ratio: 100.0
      harmonic_drive: {K_fo: 1.0e4, C_f: 0.01, K_go: 4.0, C_g: 2.0}
      rotor_inertia: 3.0e-5
      rotor_mass: 0.2
      friction: {link_viscous: 0.2, link_coulomb: 0.1, motor_viscous: 1.0e-5,
                 motor_coulomb: 1.0e-3, coulomb_velocity_scale: 0.01}
      motor_torque_limit: 1.5
      encoders: {motor_bits: 0, link_bits: 0, publish_velocity: true}
      link: {length: 0.85, mass: 1.5, com: 0.425, inertia: 0.09031250}

nominal: {}

constraint:
  type: joint_cosine             # phi = 0.425 + 0.85 cos(q2) = l1 + l2 cos q2 - 1.5
  joint: joint2
  offset: 0.425
  coefficient: 0.85

task:
  smooth_start: 2.0
  references:
    joint1: {type: sinusoid, cos: 0.8, omega: 1.0}             # eq. 78
    joint2: {type: on_constraint}                               # eq. 79: 2 pi / 3
  force: {type: constant, value: 5.0}                           # eq. 80, N

initial_state:
  q: {joint1: 1.0, joint2: 2.0943951}
  qdot: {joint1: 0.0, joint2: 0.0}

simulation:
  physics_dt: 0.0005
  control_period: 0.001
  seed: 0
  command_timeout: 1.0

controller:
  law: project

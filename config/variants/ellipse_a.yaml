# Configuration a on a curved workpiece: the wall x = 1 m of config/ideal/config_a.yaml replaced
# by an ellipse (hdforce.constraints.ellipse) with semi-axes 1 m (x) and 2 m (y) centred at
# (0, tan 1), so the paper's q(0) = (1, 1) (end effector at (1, tan 1)) is the end of its x
# axis, where |grad phi| = 1 and f is the normal force in N. Over the task the end effector
# moves down to y = 0.30 m, where the surface has come 0.22 m in from x = 1.
# Everything else is config/ideal/config_a.yaml (the paper's idealized world).
name: ellipse_a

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
  type: ellipse                  # phi = (a/2)((x/a)^2 + (y'/b)^2 - 1), y' = y - tan(1)
  center: [0.0, 1.5574077246549023]
  semi_axes: [1.0, 2.0]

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

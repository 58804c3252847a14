# Configuration b of the paper (section 5, Fig. 3b): a serial 2-module arm whose end effector
# rides on a circle about the base. The paper's constraint l1 + l2 cos q2 - 1.5 = 0 fixes the
# relative elbow angle q2 = 2 pi / 3, which needs l1 - l2/2 = 1.5 (DESIGN section 5).
# The paper's q(0) = (1, 1) is not on it; the nearest state on the circle is (1, 2 pi / 3).
#
# REALISTIC plant (the default), the same drive and sensor imperfections as config_a.yaml
# (see there); config/ideal/config_b.yaml is the paper's idealized world.
name: config_b

plant:
  gravity: [0.0, -9.81]
  modules:
    - name: joint1
      mounting: serial
      gear_ratio: 100.0
      harmonic_drive: {K_fo: 9.0e3, C_f: 0.01, K_go: 4.0, C_g: 2.0}   # data sheet: K_fo 1.0e4
      rotor_inertia: 3.3e-5
      rotor_mass: 0.2
      friction: {link_viscous: 0.25, link_coulomb: 0.2, motor_viscous: 1.2e-5,
                 motor_coulomb: 1.5e-3, coulomb_velocity_scale: 0.01}
      motor_torque_limit: 1.5
      encoders: {motor_bits: 17, link_bits: 20, motor_noise_std: 1.0e-5, link_noise_std: 2.0e-6}
      transmission:              # plant only: never told to a controller
        kinematic_error:         # rad, link side, vs the wave-generator angle
          - {order: 1, amplitude: 4.0e-5, phase: 0.4}
          - {order: 2, amplitude: 1.2e-4, phase: -0.9}
        hysteresis: {torque: 0.8, stiffness: 5.0e4}   # N m, N m/rad: ~0.6 arcmin wide loop
        damping: 2.0                                  # N m s/rad on the deflection rate
        friction: {coulomb: 5.0e-4, load: 0.01}       # inside the drive, motor side
      link: {length: 1.925, mass: 2.2, com: 0.9625, inertia: 0.67936459}
    - name: joint2
      mounting: serial
      gear_ratio: 100.0
      harmonic_drive: {K_fo: 9.0e3, C_f: 0.01, K_go: 4.0, C_g: 2.0}   # data sheet: K_fo 1.0e4
      rotor_inertia: 3.3e-5
      rotor_mass: 0.2
      friction: {link_viscous: 0.25, link_coulomb: 0.2, motor_viscous: 1.2e-5,
                 motor_coulomb: 1.5e-3, coulomb_velocity_scale: 0.01}
      motor_torque_limit: 1.5
      encoders: {motor_bits: 17, link_bits: 20, motor_noise_std: 1.0e-5, link_noise_std: 2.0e-6}
      transmission:              # plant only: never told to a controller
        kinematic_error:         # rad, link side, vs the wave-generator angle
          - {order: 1, amplitude: 4.0e-5, phase: 0.4}
          - {order: 2, amplitude: 1.2e-4, phase: -0.9}
        hysteresis: {torque: 0.8, stiffness: 5.0e4}   # N m, N m/rad: ~0.6 arcmin wide loop
        damping: 2.0                                  # N m s/rad on the deflection rate
        friction: {coulomb: 5.0e-4, load: 0.01}       # inside the drive, motor side
      link: {length: 0.85, mass: 1.65, com: 0.425, inertia: 0.09934375}

# What the controllers are told: the data sheet and the design values.
nominal:
  joint1:
    harmonic_drive: {K_fo: 1.0e4, C_f: 0.01, K_go: 4.0, C_g: 2.0}
    rotor_inertia: 3.0e-5
    friction: {link_viscous: 0.2, link_coulomb: 0.1, motor_viscous: 1.0e-5,
               motor_coulomb: 1.0e-3, coulomb_velocity_scale: 0.01}
    link: {length: 1.925, mass: 2.0, com: 0.9625, inertia: 0.61760417}
  joint2:
    harmonic_drive: {K_fo: 1.0e4, C_f: 0.01, K_go: 4.0, C_g: 2.0}
    rotor_inertia: 3.0e-5
    friction: {link_viscous: 0.2, link_coulomb: 0.1, motor_viscous: 1.0e-5,
               motor_coulomb: 1.0e-3, coulomb_velocity_scale: 0.01}
    link: {length: 0.85, mass: 1.5, com: 0.425, inertia: 0.09031250}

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
  # The drive's hysteresis stiffens it for small motions (K_s + σ_h: about 5.8e4 instead of
  # 8.3e3 N·m/rad). With the schema's defaults (150 Hz observers, torque gain 3, damping 100)
  # config a's transmission mode then sat at 101-116 Hz with ζ 0.02-0.06, and the calibrated
  # config a rang at ~100 Hz (0.33 N of its 0.38 N rms force error). These settings give
  # ζ 0.34-0.46 there in this configuration (`hdforce gains`: the micro-motion check,
  # docs/stability.md).
  # The link velocity comes from the module's own torque balance (τ̂ and the nominal link model)
  # above 35 Hz and from the encoder below: the 20-bit encoder's noise, which the 300 Hz
  # tracking observer passed on to the inner loop's damping (150 N·m·s/rad × 3.4e-3 rad/s),
  # falls about 10x (docs/calibration.md, "The model-based link observer").
  velocity_observer: {link_bandwidth: 35.0, link_input: torque, motor_bandwidth: 300.0}
  # In contact the constraint holds joint2's link still (within 1e-5 rad), so a calibrated
  # joint2's hysteresis element can take the link angle through a 5 Hz tracker instead of
  # the 20 Hz one, whose noise relaxed the element towards the centre of its loop: joint2's
  # estimate 1.75 -> 0.84 % of peak, force 0.089 -> 0.075 N rms in process. The law switches
  # back when contact is lost: on a free link the slow tracker makes the micro-motion loop
  # unstable at ~29 Hz (docs/calibration.md, "A link the constraint holds").
  estimator: {held_tracker_hz: 5.0}
  transmission: {torque_gain: 2.0, damping: 150.0}

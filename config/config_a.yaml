# Configuration a of the paper (section 5, Fig. 3a): a 2-module arm whose end effector rides in
# a frictionless slot on the wall x = 1 m (eq. 74: l1 cos q1 + l2 cos q2 - 1 = 0, with q2 the
# absolute angle of link 2, so module 2 is a base-mounted drive; DESIGN section 5).
# l2 = 1/cos(1) - 1 puts the paper's q(0) = (1, 1) on the wall.
#
# REALISTIC plant (the default): the simulated drives are not what the controllers are told.
# Each unit's flexspline is 10 % softer than its data sheet, it has a kinematic error of about
# 1.1 arcmin peak to peak (1x and 2x the wave-generator revolution), Dahl hysteresis, structural
# damping and load-dependent friction inside the drive; links are 10 % heavier (a payload) and
# the friction is higher than nominal; encoders are 17-bit (motor) / 20-bit (link) with noise and
# give angles only. `nominal` restores the data-sheet values the controllers are told.
# config/ideal/config_a.yaml is the paper's idealized world.
name: config_a

plant:
  gravity: [0.0, -9.81]          # m/s^2, the arm moves in a vertical plane
  modules:
    - name: joint1
      mounting: serial
      gear_ratio: 100.0
      harmonic_drive: {K_fo: 9.0e3, C_f: 0.01, K_go: 4.0, C_g: 2.0}   # data sheet: K_fo 1.0e4
      rotor_inertia: 3.3e-5      # kg m^2, motor side (data sheet 3.0e-5)
      rotor_mass: 0.2            # kg
      friction: {link_viscous: 0.25, link_coulomb: 0.2, motor_viscous: 1.2e-5,
                 motor_coulomb: 1.5e-3, coulomb_velocity_scale: 0.01}
      motor_torque_limit: 1.5    # N m, motor side (150 N m at the link)
      encoders: {motor_bits: 17, link_bits: 20, motor_noise_std: 1.0e-5, link_noise_std: 2.0e-6}
      transmission:              # plant only: never told to a controller
        kinematic_error:         # rad, link side, vs the wave-generator angle
          - {order: 1, amplitude: 4.0e-5, phase: 0.4}
          - {order: 2, amplitude: 1.2e-4, phase: -0.9}
        hysteresis: {torque: 0.8, stiffness: 5.0e4}   # N m, N m/rad: ~0.6 arcmin wide loop
        damping: 2.0                                  # N m s/rad on the deflection rate
        friction: {coulomb: 5.0e-4, load: 0.01}       # inside the drive, motor side
      link: {length: 1.0, mass: 2.2, com: 0.5, inertia: 0.18333333}
    - name: joint2
      mounting: base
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
      link: {length: 0.85081572, mass: 1.65, com: 0.42540786, inertia: 0.09953456}

# What the controllers are told: the data sheet and the design values.
nominal:
  joint1:
    harmonic_drive: {K_fo: 1.0e4, C_f: 0.01, K_go: 4.0, C_g: 2.0}
    rotor_inertia: 3.0e-5
    friction: {link_viscous: 0.2, link_coulomb: 0.1, motor_viscous: 1.0e-5,
               motor_coulomb: 1.0e-3, coulomb_velocity_scale: 0.01}
    link: {length: 1.0, mass: 2.0, com: 0.5, inertia: 0.16666667}
  joint2:
    harmonic_drive: {K_fo: 1.0e4, C_f: 0.01, K_go: 4.0, C_g: 2.0}
    rotor_inertia: 3.0e-5
    friction: {link_viscous: 0.2, link_coulomb: 0.1, motor_viscous: 1.0e-5,
               motor_coulomb: 1.0e-3, coulomb_velocity_scale: 0.01}
    link: {length: 0.85081572, mass: 1.5, com: 0.42540786, inertia: 0.09048596}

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
  # The drive's hysteresis stiffens it for small motions (K_s + σ_h: about 5.8e4 instead of
  # 8.3e3 N·m/rad). With the schema's defaults (150 Hz observers, torque gain 3, damping 100)
  # config a's transmission mode then sat at 101-116 Hz with ζ 0.02-0.06, and the calibrated
  # config a rang at ~100 Hz (0.33 N of its 0.38 N rms force error). These settings give
  # ζ 0.30-0.47 there in this configuration (`hdforce gains`: the micro-motion check,
  # docs/stability.md).
  # The link velocity comes from the module's own torque balance (τ̂ and the nominal link model)
  # above 35 Hz and from the encoder below: the 20-bit encoder's noise, which the 300 Hz
  # tracking observer passed on to the inner loop's damping (150 N·m·s/rad × 3.4e-3 rad/s),
  # falls about 10x (docs/calibration.md, "The model-based link observer").
  velocity_observer: {link_bandwidth: 35.0, link_input: torque, motor_bandwidth: 300.0}
  # Calibrated, the force error at the links' velocity reversals came from the free-space
  # baseline's 1.5 Hz filter, which smeared the link's Coulomb flip over ~0.3 s, and from a
  # force integral too slow for joint2's kinematic error at 2-10 Hz: the step kept and the
  # integral twice as fast, 0.135 -> 0.112 N rms in process (docs/calibration.md, "The link's
  # friction step in the baseline"). 150 1/s gave 0.107 N but ran away with the paper's
  # tau_g = command (11.6 N) and doubled the data-sheet position error; 100 1/s gives 1.26 N
  # there. The price, in `hdforce gains --calibration`: joint2's micro-motion gain margin at
  # ~160 Hz, 2.48 -> 2.38 dB on the plant's parameters (0.89 -> 0.69 dB on the nominal ones,
  # which have no drive damping). Config b and c did not gain.
  estimator: {baseline_friction_step: true}
  force: {integral_gain: 100.0}
  transmission: {torque_gain: 2.0, damping: 150.0}

# Configuration c (the project's, not the paper's): a serial 3-module planar arm in the vertical
# plane whose end effector rides in a frictionless slot on an inclined surface, a 30 degree ramp
# (normal (-sin 30, cos 30)) through the end effector's position at q(0) = (0.6, 1.5, -1.5)
# (tip (0.91666, 1.59400) m; link 3 at 34.4 degrees, 4.4 degrees from the ramp: dPhi/dq3 =
# 0.60 m). Modules 1 and 2 track sinusoids about q(0); module 3 is the on_constraint module;
# the desired force is an offset plus a sinusoid. Links (uniform rods): 1.0 / 0.8 / 0.6 m,
# 2.0 / 1.5 / 1.0 kg. The bent elbow keeps the decentralized loops' coupling moderate: the
# largest eigenvalue of (M + J_r)^-1 diag(M + J_r) (J_r the reflected rotor inertias) along the
# task is 2.7 (config a: 2.0); an extended pose (0.6, 0.5, -1.3) with a 0.5 m, 1 kg last link
# had 4.6 and the same controller went unstable in free space within 2.5 s.
# The controller section is the same as configurations a and b.
#
# REALISTIC plant (the default), the same drive and sensor imperfections as config_a.yaml
# (see there); config/ideal/config_c.yaml is the idealized world.
name: config_c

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
      link: {length: 0.8, mass: 1.65, com: 0.4, inertia: 0.08800000}
    - name: joint3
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
      link: {length: 0.6, mass: 1.1, com: 0.3, inertia: 0.03300000}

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
    link: {length: 0.8, mass: 1.5, com: 0.4, inertia: 0.08000000}
  joint3:
    harmonic_drive: {K_fo: 1.0e4, C_f: 0.01, K_go: 4.0, C_g: 2.0}
    rotor_inertia: 3.0e-5
    friction: {link_viscous: 0.2, link_coulomb: 0.1, motor_viscous: 1.0e-5,
               motor_coulomb: 1.0e-3, coulomb_velocity_scale: 0.01}
    link: {length: 0.6, mass: 1.0, com: 0.3, inertia: 0.03000000}

constraint:
  type: line                     # phi = n . (p - point): a 30 degree ramp
  point: [0.91666010, 1.59399545]
  normal: [-0.50000000, 0.86602540]

task:
  smooth_start: 2.0              # s, quintic blend from q(0) onto the task
  references:
    joint1: {type: sinusoid, offset: 0.6, sin: 0.15, omega: 1.0}
    joint2: {type: sinusoid, offset: 1.5, sin: -0.2, omega: 1.0}
    joint3: {type: on_constraint}
  force: {type: sinusoid, offset: 5.0, sin: 3.0, omega: 1.0}   # N

initial_state:
  q: {joint1: 0.6, joint2: 1.5, joint3: -1.5}
  qdot: {joint1: 0.0, joint2: 0.0, joint3: 0.0}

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
  # ζ 0.13-0.52 there in this configuration (`hdforce gains`: the micro-motion check,
  # docs/stability.md).
  # The link velocity comes from the module's own torque balance (τ̂ and the nominal link model)
  # above the link observer's bandwidth and from the encoder below (docs/calibration.md, "The
  # model-based link observer"). Configs a and b use 35 Hz; here joint3's light link (M_33
  # 0.12 kg·m², its spring mode sqrt(K/M_33) at 46 Hz) made the locked-link check unstable at
  # 35 Hz (18 Hz, ζ -0.25) and nearly so at 50 Hz (ζ 0.004); 70 Hz gives ζ 0.27 (`hdforce gains`).
  velocity_observer: {link_bandwidth: 70.0, link_input: torque, motor_bandwidth: 300.0}
  transmission: {torque_gain: 2.0, damping: 150.0}

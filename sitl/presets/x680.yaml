# x680: a realistic 680 mm, 1.8 kg quadrotor with a one-joint arm (the class of airframe the paper flew).
# Every number is an engineering estimate for this class of vehicle unless a source is given.
# Hover: 1.8 kg * 9.80665 / 4 = 4.41 N per rotor = 0.368 of 12 N (the reference ArduPilot capture hovers
# at thrust 0.3688); with expo 0.65 and spin 0.15..0.95 that is about 1575 us per motor.
name: x680                       # the preset name `--vehicle x680` selects
physics_step_s: 0.001            # 1 kHz fixed RK4 step (issue: default 1 kHz); stable for the stiffest contact mode here
body:
  mass_kg: 1.8                   # SPEC Table 1 / the paper's experiment: 1.8 kg all-up, arm included
  ixx_kg_m2: 0.03                # SPEC section 2: a real 680 mm, 1.8 kg quad is about 0.03
  iyy_kg_m2: 0.03                # symmetric X frame, same as roll
  izz_kg_m2: 0.05                # SPEC section 2: about 0.05 (yaw inertia ~ roll + pitch of a flat frame)
  gravity_m_s2: 9.80665          # standard gravity
rotors:
  motor_arm_m: 0.34              # 680 mm motor-to-motor diagonal / 2 (SPEC section 2)
  motor_thrust_max_n: 12.0       # ~1.2 kgf per motor (4114-class motor, 13-15 in prop, 4S): thrust/weight 2.7
  motor_time_constant_s: 0.03    # 20-50 ms for this motor/prop size (SPEC section 2); mid value
  motor_spin_min: 0.15           # ArduPilot MOT_SPIN_MIN default (reference capture: 0.15)
  motor_spin_max: 0.95           # ArduPilot MOT_SPIN_MAX default (reference capture: 0.95)
  motor_thrust_expo: 0.65        # ArduPilot MOT_THST_EXPO default (reference capture: 0.65)
  motor_yaw_torque_per_thrust_m: 0.016  # rotor drag torque / thrust ~ C_Q D / C_T for a 13 in prop (0.01-0.02 m)
arm:
  arm_length_m: 0.4              # SPEC Table 1: l = 0.4 m
  arm_base_offset_m: 0.1         # SPEC Table 1: d = 0.1 m below the centre
  arm_mass_kg: 0.1               # carbon tube, servo horn and rubber tip
  arm_inertia_about_joint_kg_m2: 0.00533  # uniform rod about its end: m l^2 / 3 = 0.1 * 0.16 / 3
  servo_rate_limit_rad_s: 6.0    # a standard high-torque servo: ~0.17 s per 60 deg
  servo_time_constant_s: 0.03    # servo position loop lag, ~30 ms
  joint_min_rad: -1.5708         # -90 deg: arm pointing straight up (mechanical stop)
  joint_max_rad: 2.3562          # +135 deg: arm pointing down and back (mechanical stop)
aero:
  air_density_kg_m3: 1.225       # ISA sea level
  drag_area_x_m2: 0.04           # frontal area: centre plate, battery, gear, motors (~0.2 m x 0.2 m)
  drag_area_y_m2: 0.04           # symmetric frame
  drag_area_z_m2: 0.12           # top view: plate, four arms, motors and part of the prop discs
  drag_cd_x: 1.0                 # bluff body
  drag_cd_y: 1.0                 # bluff body
  drag_cd_z: 1.2                 # flat plate-like top view
gear:
  gear_foot_x_m: 0.10            # skid gear of a 680 frame: feet 0.2 m apart fore-aft
  gear_foot_y_m: 0.12            # and 0.24 m apart side to side
  gear_height_m: 0.20            # feet 0.2 m below the centre of mass (arm at 0 rad clears the ground)
  ground_stiffness_n_m: 3000.0   # per foot: sinks 1.5 mm under the static weight
  ground_damping_n_s_m: 60.0     # per foot: vertical mode about 0.8 of critical
  ground_tangential_stiffness_n_m: 3000.0  # per foot stick spring, same as the normal one
  ground_tangential_damping_n_s_m: 60.0    # per foot stick damping
  ground_mu: 0.8                 # rubber feet on concrete/grass
  crash_touchdown_speed_m_s: 3.0 # a landing faster than 3 m/s breaks the gear (issue: "e.g. 3 m/s")
  crash_tilt_deg: 30.0           # the gear tips over beyond atan(0.10 / 0.20) = 27 deg
  body_crash_radius_m: 0.15      # centre plate and battery around the centre of mass
sensors:
  attitude_rate_hz: 400.0        # ArduPilot's fast loop on a Pixhawk-class controller
  attitude_delay_s: 0.002        # IMU filter + EKF output lag
  attitude_noise_rad: 0.002      # ~0.1 deg attitude estimate jitter
  gyro_noise_rad_s: 0.005        # filtered MEMS gyro noise
  position_rate_hz: 100.0        # motion capture as fused by the flight controller
  position_delay_s: 0.01         # motion capture + link latency
  position_noise_m: 0.001        # motion capture: ~1 mm
  velocity_noise_m_s: 0.005      # differentiated motion capture
  load_cell_rate_hz: 80.0        # HX711 load-cell amplifier at its fast rate
  load_cell_delay_s: 0.0125      # one conversion period
  load_cell_noise_n: 0.05        # small tip load cell through an HX711
  load_cell_bias_n: 0.1          # residual tare error

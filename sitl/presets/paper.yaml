# paper: the vehicle of Table 1 of the seed paper (Fang et al., Sensors 2023) as restated in SPEC section 2.
# Table 1 gives mass, inertias, gravity and the arm geometry only; everything else (rotors, servo, drag,
# gear, sensors) is taken from the x680 preset, the 680 mm airframe of the paper's flight experiment.
# Note the inertias are ~40x a real 680 mm quadrotor's, so this vehicle turns slowly on real rotors.
name: paper                      # the preset name `--vehicle paper` selects
physics_step_s: 0.001            # 1 kHz fixed RK4 step, as the x680
body:
  mass_kg: 1.8                   # Table 1
  ixx_kg_m2: 1.24                # Table 1
  iyy_kg_m2: 1.24                # Table 1
  izz_kg_m2: 2.48                # Table 1
  gravity_m_s2: 9.8              # Table 1
rotors:
  motor_arm_m: 0.34              # not in Table 1: the experiment's 680 mm frame (the paper takes r = 1 in Eq. 3)
  motor_thrust_max_n: 12.0       # not in Table 1: x680's rotors, thrust/weight 2.7
  motor_time_constant_s: 0.03    # not in Table 1 (the paper has no motor lag): x680's 30 ms
  motor_spin_min: 0.15           # ArduPilot MOT_SPIN_MIN default
  motor_spin_max: 0.95           # ArduPilot MOT_SPIN_MAX default
  motor_thrust_expo: 0.65        # ArduPilot MOT_THST_EXPO default
  motor_yaw_torque_per_thrust_m: 0.016  # not in Table 1: x680's props
arm:
  arm_length_m: 0.4              # Table 1: l
  arm_base_offset_m: 0.1         # Table 1: d, below the centre
  arm_mass_kg: 0.1               # not in Table 1 (the paper neglects the arm): x680's arm
  arm_inertia_about_joint_kg_m2: 0.00533  # uniform 0.1 kg rod of 0.4 m about its end
  servo_rate_limit_rad_s: 6.0    # not in Table 1: x680's servo
  servo_time_constant_s: 0.03    # not in Table 1: x680's servo
  joint_min_rad: -1.5708         # -90 deg, arm up
  joint_max_rad: 2.3562          # +135 deg, arm down and back
aero:
  air_density_kg_m3: 1.225       # ISA sea level
  drag_area_x_m2: 0.04           # x680's frame (the paper has no drag)
  drag_area_y_m2: 0.04           # x680's frame
  drag_area_z_m2: 0.12           # x680's frame
  drag_cd_x: 1.0                 # bluff body
  drag_cd_y: 1.0                 # bluff body
  drag_cd_z: 1.2                 # flat plate-like top view
gear:
  gear_foot_x_m: 0.10            # x680's skid gear
  gear_foot_y_m: 0.12            # x680's skid gear
  gear_height_m: 0.20            # x680's skid gear
  ground_stiffness_n_m: 3000.0   # per foot: sinks 1.5 mm under the static weight
  ground_damping_n_s_m: 60.0     # per foot
  ground_tangential_stiffness_n_m: 3000.0  # per foot stick spring
  ground_tangential_damping_n_s_m: 60.0    # per foot stick damping
  ground_mu: 0.8                 # rubber feet
  crash_touchdown_speed_m_s: 3.0 # as the x680
  crash_tilt_deg: 30.0           # as the x680
  body_crash_radius_m: 0.15      # as the x680
sensors:
  attitude_rate_hz: 400.0        # as the x680
  attitude_delay_s: 0.002        # as the x680
  attitude_noise_rad: 0.002      # as the x680
  gyro_noise_rad_s: 0.005        # as the x680
  position_rate_hz: 100.0        # motion capture, as the paper assumes the positions known
  position_delay_s: 0.01         # as the x680
  position_noise_m: 0.001        # as the x680
  velocity_noise_m_s: 0.005      # as the x680
  load_cell_rate_hz: 80.0        # as the x680 (the paper measures force on the target side only)
  load_cell_delay_s: 0.0125      # as the x680
  load_cell_noise_n: 0.05        # as the x680
  load_cell_bias_n: 0.1          # as the x680

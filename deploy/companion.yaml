# uam fly: the companion's configuration on the vehicle (installed as /etc/uam/companion.yaml by install.sh).
# Every key is optional except link.endpoint; an unknown key or a value out of range stops `uam fly` before it
# sends anything, with a message naming the key. `uam fly --config FILE --check` validates a file.
# Frames: positions in the autopilot's local NED frame (m); the mission frame has its origin at the target point.

link:
  endpoint: /dev/serial0,921600   # Pi UART (GPIO 14/15) to the flight controller's TELEM port, SERIALn_BAUD = 921
  source_system: 1                # the vehicle's system id (companions share it)
  source_component: 191           # MAV_COMP_ID_ONBOARD_COMPUTER
  signing_key_file: null          # MAVLink 2 signing key (32 bytes, 64 hex digits or a passphrase), null = off
  heartbeat_hz: 1.0

autopilot:
  flavor: auto                    # auto (from HEARTBEAT) | ardupilot | px4
  attitude_rate_hz: 100.0         # ATTITUDE stream; the loop runs on each sample
  position_rate_hz: 50.0          # LOCAL_POSITION_NED (motion capture or other external position)
  status_rate_hz: 2.0
  attitude_target_rate_hz: 10.0   # ATTITUDE_TARGET: its thrust echoes each setpoint's (the loop delay, below)
  link_timeout_s: 0.0             # 0: wait for the first HEARTBEAT for ever (one log line a minute); > 0: exit 5 then

vehicle:                          # weigh and measure: the force is only as right as the mass (SPEC section 5)
  mass_kg: 1.8                    # all-up, arm and battery included
  gravity_m_s2: 9.80665
  arm_length_m: 0.4               # joint to tip
  arm_base_offset_m: 0.1          # joint below the centre of mass
  thrust_max_n: 48.0              # 4 x 12 N
  motor_time_constant_s: 0.03

target:                           # where the contact point is, from the survey or the motion-capture model
  point_ned_m: [3.0, 0.0, -1.0]
  inclination_deg: 30.0           # 0 = floor below, 90 = wall ahead
  azimuth_deg: 0.0                # direction the vehicle faces the surface, clockwise from north

control:
  method: rbfnn                   # rbfnn (NGFTSMC + adaptive RBF) | ngftsmc (model-based equivalent control)
  rate_hz: 100.0                  # 50-250 Hz
  trigger: attitude               # attitude: one cycle per ATTITUDE sample | fixed: a timer
  deadline_periods: 2.0           # no ATTITUDE this long: run anyway on stale data (the supervisor sees it)
  tilt_max_deg: 40.0
  force_trim_gain_1_s: 4.0        # integral of the force error seen by the estimator
  force_trim_max_n: 4.0
  contact_error_gain: 1.3         # tangent loop gain scale while the tip is on the target
  contact_lateral_gain: 1.3       # and sideways on top (a pinned vehicle walks round the tip by yaw)
  attitude_feedforward: false     # planned pitch rate as SET_ATTITUDE_TARGET body-rate feed-forward

thrust_model:
  kind: linear                    # linear (ArduPilot/PX4 linearise thrust) | expo (MOT_THST_EXPO curve)
  hover_throttle: 0.37            # first guess; the hover calibration measures it before contact
  expo: 0.65
  thrust_max_n: 48.0
  throttle_min: 0.0
  throttle_max: 0.9

hover_calibration:
  window_s: 2.0
  vz_max_m_s: 0.1
  tilt_max_deg: 5.0

mission:
  force_n: 10.0                   # the paper's flight: ramp to 10 N over 5 s, hold 5 s
  ramp_s: 5.0
  hold_s: 5.0
  release_s: 3.0                  # ramp down slowly enough for the autopilot to follow the pitch back
  preload_n: 1.0
  contact_force_n: 0.8
  contact_still_m_s: 0.025        # contact, and the ramp's start, need |velocity along n| under this for
                                  # contact_confirm_s (0.2 s): a bouncing touch is not contact. Raise it if the EKF's
                                  # velocity noise at rest on the target is larger (else the approach aborts saying so)
  standoff_m: 0.3                 # tip distance from the surface before the approach
  approach_speed_m_s: 0.1
  takeoff: false                  # on the vehicle the pilot takes off and engages (switches to GUIDED_NOGPS /
                                  # OFFBOARD) near the target; true only in a rehearsal
  land_after: false               # hover at standoff after the task and hand back to the pilot
  stow_joint_rad: 0.0

servo:
  backend: mavlink                # mavlink (DO_SET_SERVO through the FC) | pca9685 (I2C board) | gpio (Pi PWM pin)
  servo_number: 9                 # FC output (ArduPilot SERVO9_FUNCTION = 0)
  pwm_min_us: 1100.0
  pwm_max_us: 1900.0
  angle_at_min_rad: 0.0           # calibrate on the bench: joint angle at each end of travel
  angle_at_max_rad: 1.5708
  angle_min_rad: 0.0
  angle_max_rad: 1.5708
  rate_limit_rad_s: 3.0

load_cell:
  enabled: false                  # a tip load cell reporting NAMED_VALUE_FLOAT "TIPF" from its own component
  component: 158
  name: TIPF

safety:
  force_max_n: 20.0
  tilt_max_deg: 45.0
  position_error_max_m: 0.5
  telemetry_stale_s: 0.3
  telemetry_stale_wall_s: 0.3
  telemetry_frozen_s: 0.25        # attitude or position repeated bit for bit this long in the air: a hung estimator
  telemetry_late_max_s: 0.15      # an ATTITUDE this much later than the on-time ones of the last 10 s: a late link
  telemetry_late_for_s: 0.2       # ... for this long in the air: an abort (the force dropped)
  position_jump_max_m: 0.1        # one position sample this far off its predecessor's velocity: an estimator reset
  contact_loss_s: 0.2
  contact_loss_force_n: 2.0
  contact_loss_travel_m: 0.05     # the centre this far past where it touched, along -n: the surface gave way
  tip_slip_max_m: 0.025           # the tip this far along the surface within tip_slip_window_s: sliding off
  tip_slip_window_s: 0.1
  loop_delay_max_s: 0.055         # setpoint sent to its thrust echoed back (ATTITUDE_TARGET): the loop's round trip
  loop_delay_for_s: 1.5           # ... this long over (or unmeasured near the contact): an abort before pressing
  setpoint_gap_max_s: 0.25        # wall time without a setpoint while flying; keep below GUID_TIMEOUT / COM_OF_LOSS_T

log:
  dir: /var/lib/uam/runs          # one folder per flight: <UTC time>/flight.mcap (opens in Foxglove)

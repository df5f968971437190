# Limits of `uam review FLIGHT.mcap --check deploy/review-limits.yaml`: exit 0 when all hold, 1 listing each
# failed one. Keys are the metric keys of `uam review --json` (dotted for per-phase metrics); each takes max,
# min or equals, and `if_present: true` when only some logs carry the metric (ground truth: rehearsals only;
# the load cell: where fitted). Forces in N, times in s, angles in deg.
limits:
  mission_end: {in: [done, handed_back], why: "the mission ended as planned: landed and disarmed, or handed back to the pilot after the task"}
  abort_count: {max: 0, why: "no safety abort, no mission abort"}
  log_truncated: {equals: false, why: "a complete log (the companion was not killed)"}
  contact_lost: {equals: false, why: "contact kept through ramp, hold and release"}
  # issue 4: in the hold the true force stays within 0.5 N of the target
  phases.hold.force_error_max_n: {max: 0.5, if_present: true, why: "hold force vs ground truth"}
  phases.hold.load_cell_force_error_max_n: {max: 0.6, if_present: true, why: "hold force vs the load cell"}
  phases.hold.estimate_force_error_max_n: {max: 0.6, why: "hold force vs the on-board estimate"}
  phases.ramp.force_error_rms_n: {max: 0.75, if_present: true, why: "the ramp follows the profile"}
  phases.hold.settling_time_s: {max: 2.0, why: "settled within 2 % of the force 2 s into the hold"}
  phases.hold.overshoot_n: {max: 1.0}
  phases.hold.position_error_along_max_m: {max: 0.05, why: "the tip stays where it touched"}
  max_tilt_deg: {max: 40.0}
  tilt_saturated_s: {max: 0.5}
  thrust_saturated_s: {max: 0.5}
  servo_tracking_max_us: {max: 100.0, if_present: true}
  link_loss_pct: {max: 1.0, if_present: true}
  link_rejected_frames: {max: 0}
  # timing: generous, the machines that fly rehearsals are shared; the vehicle's own figures are far lower
  latency_p99_ms: {max: 50.0, if_present: true}
  loop_delay_p99_ms: {max: 40.0, if_present: true, why: "setpoint to its echo: the abort is at 55 ms; the real ArduPilot's p90 is 22 ms"}

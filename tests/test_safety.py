"""The safety supervisor: thresholds, debounce timings, latching, NaN treated as a fault."""

import dataclasses
import math

import pytest

from companion.control.params import from_mapping
from companion.safety import AbortCause, SafetyInputs, SafetyLimits, SafetySupervisor, SafetyVerdict

LIMITS = SafetyLimits()


def ok(**kw) -> SafetyInputs:
    """A healthy cycle in hold at 10 N; override fields with keywords."""
    base = SafetyInputs(
        t_s=10.0,
        in_contact_phase=True,
        in_hold=True,
        airborne=True,
        force_estimate_n=10.0,
        load_cell_force_n=None,
        tilt_rad=math.radians(20.0),
        position_error_m=0.05,
        attitude_age_vehicle_s=0.01,
        attitude_age_wall_s=0.01,
        position_age_vehicle_s=0.02,
        position_age_wall_s=0.02,
        non_finite=False,
        operator_abort=None,
        setpoint_gap_s=0.01,
    )
    return dataclasses.replace(base, **kw)


def step(**kw) -> SafetyVerdict | None:
    return SafetySupervisor(LIMITS).step(ok(**kw))


def test_defaults_are_the_briefs():
    assert (LIMITS.force_max_n, LIMITS.tilt_max_deg, LIMITS.position_error_max_m) == (20.0, 45.0, 0.5)
    assert (LIMITS.telemetry_stale_s, LIMITS.contact_loss_s, LIMITS.contact_loss_force_n) == (0.3, 0.2, 2.0)
    assert LIMITS.setpoint_gap_max_s == 0.25


def test_healthy_is_fine():
    assert step() is None


@pytest.mark.parametrize(
    ("field", "below", "at", "cause"),
    [
        ("force_estimate_n", 19.999, 20.0, AbortCause.FORCE_LIMIT),
        ("load_cell_force_n", 19.999, 20.0, AbortCause.FORCE_LIMIT),
        ("tilt_rad", math.radians(44.999), math.radians(45.0), AbortCause.TILT_LIMIT),
        ("tilt_rad", -math.radians(44.999), -math.radians(45.0), AbortCause.TILT_LIMIT),
        ("position_error_m", 0.4999, 0.5, AbortCause.POSITION_ERROR),
        ("attitude_age_vehicle_s", 0.2999, 0.3, AbortCause.TELEMETRY_STALE),
        ("attitude_age_wall_s", 0.2999, 0.3, AbortCause.TELEMETRY_STALE),
        ("position_age_vehicle_s", 0.2999, 0.3, AbortCause.TELEMETRY_STALE),
        ("position_age_wall_s", 0.2999, 0.3, AbortCause.TELEMETRY_STALE),
    ],
)
def test_each_threshold_fires_at_and_not_below(field, below, at, cause):
    assert step(**{field: below}) is None
    v = step(**{field: at})
    assert v is not None and v.cause is cause
    assert v.t_s == 10.0


def test_messages_name_value_and_limit():
    assert step(force_estimate_n=21.5).message == "contact force 21.50 N (estimate) reached the limit 20 N"
    assert "load cell" in step(force_estimate_n=3.0, load_cell_force_n=25.0).message
    assert step(tilt_rad=math.radians(50)).message == "tilt 50.0 deg reached the limit 45 deg"
    assert "position_age_wall_s 0.400 s" in step(position_age_wall_s=0.4).message
    assert "wall time 0.3 s" in step(position_age_wall_s=0.4).message
    assert step(operator_abort="SIGINT").message == "operator abort: SIGINT"


def test_force_limit_uses_the_larger_of_estimate_and_load_cell():
    assert step(force_estimate_n=21.0, load_cell_force_n=10.0).cause is AbortCause.FORCE_LIMIT
    assert step(force_estimate_n=10.0, load_cell_force_n=21.0).cause is AbortCause.FORCE_LIMIT
    assert step(force_estimate_n=None, load_cell_force_n=19.0) is None
    # Outside the contact phases only the load cell counts: the estimate reads free-flight accelerations as force.
    free = dict(in_contact_phase=False, in_hold=False)
    assert step(**free, force_estimate_n=35.0) is None
    assert step(**free, force_estimate_n=35.0, load_cell_force_n=20.0).cause is AbortCause.FORCE_LIMIT
    assert step(**free, force_estimate_n=math.nan).cause is AbortCause.NON_FINITE_TELEMETRY  # NaN is still a fault


def test_position_error_untracked_is_not_checked():
    assert step(position_error_m=None) is None


def test_stale_only_matters_airborne():
    grounded = dict(airborne=False, in_hold=False, in_contact_phase=False)
    assert step(attitude_age_wall_s=math.inf, **grounded) is None
    assert step(attitude_age_wall_s=math.inf).cause is AbortCause.TELEMETRY_STALE


@pytest.mark.parametrize(
    ("kw", "cause"),
    [
        (dict(operator_abort="SIGTERM"), AbortCause.OPERATOR),
        (dict(link_lost=True), AbortCause.LINK_LOST),
        (dict(non_finite=True), AbortCause.NON_FINITE_TELEMETRY),
    ],
)
def test_flag_causes(kw, cause):
    assert step(**kw).cause is cause


def test_a_mode_change_or_a_disarm_is_not_an_abort_cause():
    # the rule (safety.py docstring): the autopilot or the pilot owns the vehicle then; the mission hands over
    assert not {"AUTOPILOT_MODE", "DISARMED_IN_FLIGHT"} & {c.name for c in AbortCause}
    assert not {"armed", "attitude_mode"} & {f.name for f in dataclasses.fields(SafetyInputs)}


def test_priority_when_several_fire():
    v = step(operator_abort="button", force_estimate_n=30.0, tilt_rad=1.2)
    assert v.cause is AbortCause.OPERATOR
    assert step(force_estimate_n=30.0, tilt_rad=1.2).cause is AbortCause.FORCE_LIMIT


@pytest.mark.parametrize(
    "field",
    [
        "t_s",
        "force_estimate_n",
        "load_cell_force_n",
        "tilt_rad",
        "position_error_m",
        "attitude_age_vehicle_s",
        "attitude_age_wall_s",
        "position_age_vehicle_s",
        "position_age_wall_s",
    ],
)
def test_nan_is_a_fault_never_fine(field):
    for airborne in (True, False):
        v = step(**{field: math.nan}, airborne=airborne, in_hold=airborne)
        assert v is not None and v.cause is AbortCause.NON_FINITE_TELEMETRY
        assert field in v.message


def test_contact_loss_debounce_exact():
    sup = SafetySupervisor(LIMITS)
    assert sup.step(ok(t_s=0.0)) is None
    # Force drops below 2 N at t = 1.0; 0.2 s later (not before) the contact counts lost.
    t = 1.0
    for _ in range(20):  # 1.00 .. 1.19 s
        assert sup.step(ok(t_s=t, force_estimate_n=1.0)) is None
        t += 0.01
    v = sup.step(ok(t_s=t, force_estimate_n=1.0))
    assert v is not None and v.cause is AbortCause.CONTACT_LOST
    assert t == pytest.approx(1.2)
    assert "for 0.200 s" in v.message


def test_contact_loss_timer_resets_on_recovery_and_outside_hold():
    sup = SafetySupervisor(LIMITS)
    assert sup.step(ok(t_s=0.0, force_estimate_n=1.9)) is None
    assert sup.step(ok(t_s=0.15, force_estimate_n=2.0)) is None  # exactly at 2 N counts as contact
    assert sup.step(ok(t_s=0.19, force_estimate_n=1.0)) is None  # timer restarts here
    assert sup.step(ok(t_s=0.35, force_estimate_n=1.0)) is None
    assert sup.step(ok(t_s=0.38, force_estimate_n=1.0, in_hold=False)) is None  # ramp: not checked, reset
    assert sup.step(ok(t_s=0.40, force_estimate_n=1.0)) is None
    assert sup.step(ok(t_s=0.59, force_estimate_n=1.0)) is None
    assert sup.step(ok(t_s=0.60, force_estimate_n=1.0)).cause is AbortCause.CONTACT_LOST


def test_contact_loss_uses_load_cell_and_missing_force_counts_as_lost():
    sup = SafetySupervisor(LIMITS)
    assert sup.step(ok(t_s=0.0, force_estimate_n=0.5, load_cell_force_n=9.0)) is None
    assert sup.step(ok(t_s=0.5, force_estimate_n=0.5, load_cell_force_n=9.0)) is None
    assert sup.step(ok(t_s=0.6, force_estimate_n=None)) is None
    v = sup.step(ok(t_s=0.8, force_estimate_n=None))
    assert v.cause is AbortCause.CONTACT_LOST and "no force measurement" in v.message


def test_late_cycles_are_harmless_until_the_setpoint_gap_nears_the_autopilots_timeout():
    sup = SafetySupervisor(LIMITS)
    # a busy host: every cycle late, gaps of up to 0.2 s between setpoints: no abort
    for k in range(200):
        assert sup.step(ok(t_s=k * 0.01, setpoint_gap_s=0.2 if k % 10 == 0 else 0.03)) is None
    v = sup.step(ok(t_s=2.0, setpoint_gap_s=0.25))
    assert v.cause is AbortCause.SETPOINT_GAP and "no setpoint sent for 0.250 s" in v.message
    # on the ground (nothing flown) a gap means nothing
    assert step(airborne=False, in_hold=False, in_contact_phase=False, setpoint_gap_s=5.0) is None


def test_latches_first_abort_without_new_events():
    sup = SafetySupervisor(LIMITS)
    assert sup.step(ok(t_s=1.0)) is None and not sup.tripped_now
    first = sup.step(ok(t_s=1.01, tilt_rad=1.0))
    assert first.cause is AbortCause.TILT_LIMIT and sup.tripped_now
    later = sup.step(ok(t_s=1.02, force_estimate_n=50.0))
    assert later is first and not sup.tripped_now
    assert sup.step(ok(t_s=1.03)) is first  # healthy again: still latched
    assert sup.verdict is first
    sup.reset()
    assert sup.step(ok(t_s=2.0)) is None and sup.verdict is None


def test_limits_validated():
    with pytest.raises(ValueError, match="force_max_n"):
        SafetyLimits(force_max_n=-1.0)
    with pytest.raises(ValueError, match="setpoint_gap_max_s"):
        SafetyLimits(setpoint_gap_max_s=0.0)
    with pytest.raises(ValueError, match="contact_loss_force_n"):
        SafetyLimits(force_max_n=5.0, contact_loss_force_n=6.0)
    with pytest.raises(ValueError, match="unknown key"):
        from_mapping(SafetyLimits, {"force_max": 20})
    assert from_mapping(SafetyLimits, {"tilt_max_deg": 30}).tilt_max_deg == 30


def test_contact_loss_by_travel_past_the_surface():
    # a surface that gives way: the force estimate still reads the commanded force, the centre moves through
    assert step(in_contact_phase=True, in_hold=True, force_estimate_n=10.0, normal_travel_m=0.049) is None
    v = step(in_contact_phase=True, in_hold=True, force_estimate_n=10.0, normal_travel_m=0.05)
    assert v is not None and v.cause == AbortCause.CONTACT_LOST and "0.050 m past the surface" in v.message
    # only in contact phases
    assert step(in_contact_phase=False, in_hold=False, normal_travel_m=0.5) is None


def test_late_telemetry_aborts_once_it_has_lasted_in_the_air_only():
    sup = SafetySupervisor(SafetyLimits())
    assert sup.step(ok(t_s=1.0, telemetry_late_s=0.149)) is None
    assert sup.step(ok(t_s=1.01, telemetry_late_s=0.3)) is None  # late from here
    assert sup.step(ok(t_s=1.2, telemetry_late_s=0.3)) is None  # 0.19 s
    v = sup.step(ok(t_s=1.21, telemetry_late_s=0.3))
    assert v is not None and v.cause == AbortCause.TELEMETRY_LATE and "0.300 s later" in v.message
    sup = SafetySupervisor(SafetyLimits())
    for k in range(30):  # late, then on time, then late again: each run counted from its own start
        t = 1.0 + 0.01 * k
        assert sup.step(ok(t_s=t, telemetry_late_s=0.0 if k == 15 else 0.3)) is None
    ground = dict(airborne=False, in_contact_phase=False, in_hold=False)
    sup = SafetySupervisor(SafetyLimits())
    assert all(sup.step(ok(t_s=1.0 + 0.01 * k, telemetry_late_s=1.0, **ground)) is None for k in range(50))
    v = step(telemetry_late_s=math.nan)
    assert v is not None and v.cause == AbortCause.NON_FINITE_TELEMETRY
    # timed on the companion's clock where given: a backlog of late samples handed over in 5 ms spans 0.4 s of
    # vehicle time, and is no abort
    sup = SafetySupervisor(SafetyLimits())
    for k in range(20):
        assert sup.step(ok(t_s=1.0 + 0.02 * k, wall_s=50.0 + 0.00025 * k, telemetry_late_s=0.4 - 0.02 * k)) is None


def test_frozen_telemetry_and_a_position_jump_abort_in_the_air_only():
    v = step(telemetry_frozen_s=0.25)
    assert v is not None and v.cause == AbortCause.TELEMETRY_FROZEN and "repeated for 0.250 s" in v.message
    assert step(telemetry_frozen_s=0.249) is None
    v = step(position_jump_m=0.1)
    assert v is not None and v.cause == AbortCause.POSITION_JUMP and "jumped 0.100 m" in v.message
    assert step(position_jump_m=0.099) is None
    ground = dict(airborne=False, in_contact_phase=False, in_hold=False)
    assert step(telemetry_frozen_s=5.0, **ground) is None and step(position_jump_m=3.0, **ground) is None


def test_a_slow_loop_aborts_once_it_has_lasted_in_the_air_only():
    """The setpoints' round trip (companion/mavlink/echo.py) at the limit for loop_delay_for_s: LOOP_DELAY; below it,
    or on the ground, never; a run broken by one round trip under the limit starts again."""
    lim = SafetyLimits()
    assert (lim.loop_delay_max_s, lim.loop_delay_for_s) == (0.055, 1.5)
    sup = SafetySupervisor(lim)
    assert all(sup.step(ok(t_s=1.0 + 0.01 * k, loop_delay_s=0.054)) is None for k in range(300))
    sup = SafetySupervisor(lim)
    assert sup.step(ok(t_s=1.0, loop_delay_s=0.055)) is None  # over from here
    assert sup.step(ok(t_s=2.49, loop_delay_s=0.06)) is None
    v = sup.step(ok(t_s=2.5, loop_delay_s=0.06))
    assert v is not None and v.cause == AbortCause.LOOP_DELAY
    assert "echoed by the autopilot 0.060 s after they were sent, for 1.500 s" in v.message
    sup = SafetySupervisor(lim)
    for k in range(240):  # over, then one under, then over again: each run counted from its own start
        assert sup.step(ok(t_s=1.0 + 0.01 * k, loop_delay_s=0.01 if k == 100 else 0.07)) is None
    ground = dict(airborne=False, in_contact_phase=False, in_hold=False)
    sup = SafetySupervisor(lim)
    assert all(sup.step(ok(t_s=1.0 + 0.01 * k, loop_delay_s=1.0, **ground)) is None for k in range(300))
    v = step(loop_delay_s=math.nan)
    assert v is not None and v.cause == AbortCause.NON_FINITE_TELEMETRY


def test_an_unmeasured_loop_near_the_contact_is_an_abort_elsewhere_not():
    """Approaching or in contact (delay_critical) a round trip must be measured: none for loop_delay_for_s is an
    abort (an autopilot that does not echo, or ignores, the setpoints); in the other phases it is no fault."""
    sup = SafetySupervisor(SafetyLimits())
    assert all(sup.step(ok(t_s=1.0 + 0.01 * k, loop_delay_s=None)) is None for k in range(300))
    sup = SafetySupervisor(SafetyLimits())
    assert sup.step(ok(t_s=1.0, loop_delay_s=None, delay_critical=True)) is None
    assert sup.step(ok(t_s=2.49, loop_delay_s=None, delay_critical=True)) is None
    v = sup.step(ok(t_s=2.5, loop_delay_s=None, delay_critical=True))
    assert v is not None and v.cause == AbortCause.LOOP_DELAY and "loop delay unmeasured for 1.500 s" in v.message
    sup = SafetySupervisor(SafetyLimits())
    for k in range(300):  # measured and within the limit near the contact: no fault
        assert sup.step(ok(t_s=1.0 + 0.01 * k, loop_delay_s=0.02, delay_critical=True)) is None


def test_contact_loss_by_the_tip_sliding_along_the_surface():
    """The tip's slide along the surface within the slip window at the limit: CONTACT_LOST, in contact phases."""
    assert step(tip_slip_m=0.0249) is None
    v = step(tip_slip_m=0.025)
    assert v is not None and v.cause == AbortCause.CONTACT_LOST
    assert "the tip slid 0.025 m along the surface" in v.message
    assert step(in_contact_phase=False, in_hold=False, tip_slip_m=0.5) is None
    v = step(tip_slip_m=math.nan)
    assert v is not None and v.cause == AbortCause.NON_FINITE_TELEMETRY


def test_a_command_cut_by_a_limit_in_the_ramp_or_the_hold_is_a_force_out_of_reach():
    """The ramp's or the hold's thrust command cut by the tilt or the thrust limit for command_cut_max_s without a
    break (the cycle counts it): the force is out of the vehicle's reach, an abort that releases it."""
    assert LIMITS.command_cut_max_s == 1.0
    assert step(command_cut_s=0.99) is None
    v = step(command_cut_s=1.0)
    assert v is not None and v.cause == AbortCause.FORCE_OUT_OF_REACH
    assert "cut by the tilt or the thrust limit for 1.000 s" in v.message
    v = step(command_cut_s=math.nan)
    assert v is not None and v.cause == AbortCause.NON_FINITE_TELEMETRY

"""The ArduPilot flavour's realism rules in process (pure pieces and the flavour on the x680 world)."""

from __future__ import annotations

import math
import statistics

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m

from companion.control.frames import quat_from_euler
from sitl.autopilot.mixer import MixerParams, QuadXMixer, inverse_thrust_curve
from sitl.autopilot.types import AxisDemands
from sitl.autopilot.voltage import RestingVoltageEstimator, VoltageCompensation
from sitl.harness import Sim, ack_of
from sitl.physics.battery import Battery, BatteryParams


def test_battery_sags_at_once_and_then_over_its_time_constant_and_stays_full_when_off() -> None:
    b = Battery(BatteryParams(sag=True))
    b.step(28.0, 0.001)
    assert b.voltage_v == pytest.approx(12.6 - 28.0 * 0.015, abs=0.01)
    for _ in range(10_000):
        b.step(28.0, 0.001)  # 10 s: one time constant
    assert 12.6 - b.voltage_v == pytest.approx(28.0 * 0.015 + 28.0 * 0.0235 * (1 - math.exp(-1)), abs=0.05)
    off = Battery(BatteryParams())
    off.step(28.0, 10.0)
    assert off.voltage_v == pytest.approx(12.6) and off.charge_used_ah == pytest.approx(28.0 * 10.0 / 3600.0)


def test_voltage_compensation_off_without_volt_max_and_lift_max_rule() -> None:
    comp = VoltageCompensation()
    comp.update(11.0, 0.0, 0.0, 0.65, 0.0025)
    assert comp.lift_max == comp.v_filt == 1.0
    for _ in range(4000):  # 10 s: the 0.5 Hz filter has settled
        comp.update(11.97, 12.6, 9.9, 0.65, 0.0025)
    v = 11.97 / 12.6
    assert comp.v_filt == pytest.approx(v, rel=1e-6)
    assert comp.lift_max == pytest.approx(v * 0.35 + 0.65 * v * v, rel=1e-6)
    comp.update(5.0, 12.6, 9.9, 0.65, 0.0025)  # clamped to MIN, not followed below it
    assert comp.v_filt > 9.9 / 12.6 - 1e-9


def test_resting_voltage_learns_the_resistance_from_a_current_step() -> None:
    est = RestingVoltageEstimator(12.6)
    est.update(12.6 - 0.015 * 2.0, 2.0, 0.1)
    for _ in range(50):
        est.update(12.6 - 0.015 * 28.0, 28.0, 0.1)
    assert 0.0 < est.resistance_ohm <= 0.015 + 1e-9
    assert est.resting_v > 12.6 - 0.015 * 28.0


def test_compensated_mixer_divides_the_command_by_v_filt() -> None:
    mixer = QuadXMixer(MixerParams())
    plain = mixer.mix(AxisDemands(0.0, 0.0, 0.0, 0.37), True, 1.0)
    v = 0.95
    lift = v * 0.35 + 0.65 * v * v
    comp = mixer.mix(AxisDemands(0.0, 0.0, 0.0, 0.37), True, 1.0, lift_max=lift, v_filt=v)
    p = mixer.params
    x = inverse_thrust_curve(0.37, p.thst_expo) / v
    assert comp.pwm_us[0] == pytest.approx(1000.0 + 1000.0 * (p.spin_min + (p.spin_max - p.spin_min) * x))
    assert comp.pwm_us[0] > plain.pwm_us[0] and comp.thrust_fraction[0] == pytest.approx(0.37)


def _hover_thrust(sag: bool) -> list[float]:
    """1 s means of the throttle that holds altitude (ATTITUDE_TARGET.thrust), over 20 s of hold."""
    s = Sim(arming_settle_s=0.0, position_source_delay_s=0.5, battery=BatteryParams(sag=sag))
    s.cmd(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE_TARGET, 40000)
    s.run(1.0)
    s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 20)
    assert ack_of(s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == 0
    s.run(4.5, (1, 0, 0, 0), 0.8)
    means = []
    for _ in range(16):
        t = s.t
        s.run(1.0, (1, 0, 0, 0), 0.5)
        means.append(statistics.fmean(msg.thrust for _, msg in s.sent("ATTITUDE_TARGET", t)))
    return means


def test_hover_throttle_falls_about_3_percent_in_10_s_with_sag_and_holds_without() -> None:
    sag = _hover_thrust(True)
    fall = 1.0 - statistics.fmean(sag[13:15]) / statistics.fmean(sag[3:5])
    assert 0.02 < fall < 0.05, sag
    flat = _hover_thrust(False)
    assert abs(1.0 - statistics.fmean(flat[13:15]) / statistics.fmean(flat[3:5])) < 0.01, flat


def test_angle_boost_from_the_body_lean_not_the_target_and_off_with_atc_angle_boost_0() -> None:
    for boost in (1, 0):
        s = Sim(arming_settle_s=0.0, position_source_delay_s=0.5, param_values={"GUID_OPTIONS": 8})
        s.f.params.set("ATC_ANGLE_BOOST", boost)
        s.run(1.0)
        s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 20)
        s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        s.run(2.6, (1, 0, 0, 0), 0.2)  # spooled up, still on the ground
        # a 20 deg target the body has not reached yet: the boost follows the body (level): none
        s.setpoint(quat_from_euler((0.0, -20 * math.pi / 180, 0.0)), 0.2)
        s.run(0.003)
        assert s.f._mixer_output is not None
        assert statistics.fmean(s.f._motor_fraction) == pytest.approx(0.2, abs=0.01)
        # hold the vehicle tilted in the air and compare the collective with the command
        s.run(3.0, (1, 0, 0, 0), 0.6)
        s.run(1.0, quat_from_euler((0.0, -20 * math.pi / 180, 0.0)), 0.4)
        _, x, y, _ = s.world.state().q_wxyz
        cos_tilt = 1.0 - 2.0 * (x * x + y * y)
        expected = 0.4 / cos_tilt if boost else 0.4
        assert statistics.fmean(s.f._motor_fraction) == pytest.approx(expected, abs=0.01)


def test_spool_time_and_arming_delay_set_when_thrust_leaves_zero() -> None:
    s = Sim(arming_settle_s=0.0, position_source_delay_s=0.5, arming_delay_s=1.0)
    s.f.params.set("MOT_SPOOL_TIME", 1.0)
    s.cmd(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE_TARGET, 10000)
    s.run(1.0)
    s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 20)
    s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    t_arm = s.t
    s.run(2.5, (1, 0, 0, 0), 0.6)
    first = min(t for t, msg in s.sent("ATTITUDE_TARGET", t_arm) if msg.thrust > 0.0)
    assert first - t_arm == pytest.approx(1.0 + 1.0, abs=0.02)  # arming delay + MOT_SPOOL_TIME


def test_rc_override_release_and_timeout_centre_the_stick() -> None:
    s = Sim(arming_settle_s=0.0, position_source_delay_s=0.5)
    s.run(1.0)
    keep = 65535
    s.send(m.MAVLink_rc_channels_override_message(1, 1, keep, keep, 1900, keep, keep, keep, keep, keep))
    assert s.f._pilot_climb_rate_m_s() == pytest.approx(2.5)
    s.send(m.MAVLink_rc_channels_override_message(1, 1, keep, keep, keep, keep, keep, keep, keep, keep))
    assert s.f._pilot_climb_rate_m_s() == pytest.approx(2.5)  # 65535: left alone
    s.run(3.1)
    assert s.f._pilot_climb_rate_m_s() == 0.0  # RC_OVERRIDE_TIME 3 s: the stick counts as centred again
    s.send(m.MAVLink_rc_channels_override_message(1, 1, keep, keep, 1100, keep, keep, keep, keep, keep))
    assert s.f._pilot_climb_rate_m_s() == pytest.approx(-2.5)
    s.send(m.MAVLink_rc_channels_override_message(1, 1, keep, keep, 0, keep, keep, keep, keep, keep))
    assert s.f._pilot_climb_rate_m_s() == 0.0  # 0: released

"""ArduPilot flavour against the reference capture's behaviour, closed loop on the real x680 world."""

from __future__ import annotations

import itertools
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m

from companion.control.frames import euler_from_quat, quat_from_euler
from sitl.autopilot.ardupilot import CopterMode
from sitl.autopilot.flavour import ArmServoMap, FlavourConfig
from sitl.harness import Sim, ack_of
from sitl.physics.types import LoadCellSample


def hover_sim(**config: object) -> Sim:
    """Armed in GUIDED_NOGPS with thrust setpoints, climbed to about 2-3 m and settled in climb-rate hold."""
    s = Sim(arming_settle_s=0.0, position_source_delay_s=0.5, **config)
    s.run(1.0)
    s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 20)
    assert ack_of(s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == 0
    s.run(4.5, (1, 0, 0, 0), 0.8)  # climb-rate mode: 0.8 -> +1.5 m/s once spooled (after 2.5 s)
    s.run(2.0, (1, 0, 0, 0), 0.5)  # hold
    return s


def test_boot_heartbeats_no_streams_and_banner() -> None:
    s = Sim()
    s.run(12.0)
    hbs = s.sent("HEARTBEAT")
    assert [round(t, 3) for t, _ in hbs] == [float(k) for k in range(1, 12)]
    first = hbs[0][1]
    assert (first.type, first.autopilot, first.base_mode, first.custom_mode, first.system_status) == (2, 3, 89, 0, 1)
    assert (hbs[1][1].system_status, hbs[2][1].base_mode, hbs[2][1].system_status) == (1, 81, 3)
    types = {o.msg.get_type() for _, o in s.log if o.component == 1}
    assert types == {"HEARTBEAT", "STATUSTEXT", "TIMESYNC", "GPS_GLOBAL_ORIGIN", "HOME_POSITION"}
    assert "ArduPilot Ready" in s.texts() and len([x for x in s.texts() if "origin set" in x]) == 2
    ts = s.sent("TIMESYNC")
    assert len(ts) == 1 and ts[0][1].tc1 == 0 and ts[0][1].ts1 == 10_000_000_000


def test_mode_change_ack_and_extra_heartbeat() -> None:
    s = Sim()
    s.run(3.0)
    out = s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 20)
    ack = ack_of(out)
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (176, 0, 1, 191)
    hb = [o.msg for o in out if o.msg.get_type() == "HEARTBEAT"]
    assert len(hb) == 1 and (hb[0].base_mode, hb[0].custom_mode, hb[0].system_status) == (81, 20, 3)
    s.run(1.0)
    assert (s.heartbeat().base_mode, s.heartbeat().custom_mode) == (89, 20)
    assert ack_of(s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 17)).result == 4  # a mode not emulated
    out = s.send(m.MAVLink_set_mode_message(1, 1, 9))
    assert (ack_of(out).command, ack_of(out).result, s.f.mode) == (11, 0, CopterMode.LAND)


def test_arming_refused_while_settling_then_accepted_then_auto_disarm() -> None:
    s = Sim()  # default settle 15 s
    s.run(11.9)
    s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 20)
    out = s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack_of(out).result == 4
    text = [o.msg for o in out if o.msg.get_type() == "STATUSTEXT"]
    assert [(x.severity, x.text) for x in text] == [(2, "Arm: Accels inconsistent")]
    assert not s.f.armed
    s.run(15.5 - s.t)
    out = s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack_of(out).result == 0 and s.f.armed
    assert [o.msg.get_type() for o in out] == [
        "COMMAND_ACK",
        "GPS_GLOBAL_ORIGIN",
        "HOME_POSITION",
        "STATUSTEXT",
    ] and out[-1].msg.text == "Arming motors"
    armed_at = s.t
    s.run(1.0)
    assert (s.heartbeat().base_mode, s.heartbeat().system_status) == (217, 3)
    s.run(8.9)
    assert s.f.armed
    s.run(0.2)
    assert not s.f.armed
    disarm_t = [t for t, msg in s.sent("STATUSTEXT") if msg.text == "Disarming motors"]
    # resolution: one main-loop period (400 Hz, as ArduCopter)
    assert disarm_t and abs(disarm_t[0] - armed_at - 10.0) <= 0.0026
    pv = [msg for _, msg in s.sent("PARAM_VALUE") if msg.param_id == "MOT_THST_HOVER"]
    assert len(pv) == 1 and pv[0].param_type == 9 and abs(pv[0].param_value - 0.39) < 1e-6
    assert s.heartbeat().base_mode == 89


def test_force_arm_and_disarm_refused_in_flight() -> None:
    s = Sim()
    s.run(2.0)
    assert ack_of(s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)).result == 0
    s2 = hover_sim()
    assert not s2.f.land_complete
    assert ack_of(s2.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 0)).result == 4 and s2.f.armed
    assert ack_of(s2.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)).result == 0 and not s2.f.armed


def test_spool_up_delay_after_arming() -> None:
    s = Sim(arming_settle_s=0.0, position_source_delay_s=0.5, param_values={"GUID_OPTIONS": 8})
    s.run(3.0)
    s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 20)
    s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    t_arm = s.t
    s.run(0.4)
    s.run(1.5, (1, 0, 0, 0), 0.6)  # to t_arm + 1.9
    assert s.last.motor_pwm_us == (1000.0, 1000.0, 1000.0, 1000.0)
    assert s.f._msg_attitude_target().thrust == 0.0
    assert s.heartbeat().base_mode == 209  # setpoints took over (still in the arming delay)
    s.run(t_arm + 2.25 - s.t, (1, 0, 0, 0), 0.6)
    pwm = s.last.motor_pwm_us
    assert len(set(pwm)) == 1 and abs(pwm[0] - 1075.0) < 2.0  # half way up the 0.5 s ramp to MOT_SPIN_MIN
    s.run(0.3, (1, 0, 0, 0), 0.6)
    assert min(s.last.motor_pwm_us) > 1600.0
    assert abs(s.f._msg_attitude_target().thrust - 0.6) < 1e-9
    s.run(1.5, (1, 0, 0, 0), 0.6)
    assert s.heartbeat().system_status == 4 and s.world.state().pos_ned_m[2] < -0.5


def test_stream_rates_follow_set_message_interval_per_link() -> None:
    s = Sim(position_source_delay_s=3.0)
    s.f.add_link(1)
    s.run(1.0)
    for msg_id, interval in ((30, 10_000), (31, 10_000), (32, 20_000), (36, 100_000), (1, 500_000)):
        assert ack_of(s.cmd(m.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval)).result == 0
    t0 = s.t
    s.run(4.0)
    counts = {
        n: len(s.sent(n, t0, link=0)) for n in ("ATTITUDE", "ATTITUDE_QUATERNION", "SERVO_OUTPUT_RAW", "SYS_STATUS")
    }
    assert counts == {"ATTITUDE": 400, "ATTITUDE_QUATERNION": 400, "SERVO_OUTPUT_RAW": 40, "SYS_STATUS": 8}
    assert all(o.link == 0 for _, o in s.log if o.msg.get_type() == "ATTITUDE")
    lp = s.sent("LOCAL_POSITION_NED", t0)
    assert lp and min(t for t, _ in lp) >= 3.0 - 1e-9  # only once the position source is up
    assert len(s.sent("LOCAL_POSITION_NED", 3.0)) == 100  # 50 Hz over 2 s
    ms = [msg.time_boot_ms for _, msg in s.sent("ATTITUDE", t0)]
    assert {b - a for a, b in itertools.pairwise(ms)} == {10}
    s.cmd(m.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1)
    s.cmd(m.MAV_CMD_SET_MESSAGE_INTERVAL, 31, 0)  # ArduPilot's default for it here: off
    t1 = s.t
    s.run(0.5)
    assert not s.sent("ATTITUDE", t1) and not s.sent("ATTITUDE_QUATERNION", t1)
    assert ack_of(s.cmd(m.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 1000)).result == 2


def test_request_message_autopilot_version_and_unknown_command() -> None:
    s = Sim()
    s.run(0.5)
    out = s.cmd(m.MAV_CMD_REQUEST_MESSAGE, 148)
    assert ack_of(out).result == 0 and out[0].msg.get_type() == "COMMAND_ACK"
    av = out[1].msg
    assert (av.get_type(), av.flight_sw_version, av.capabilities) == ("AUTOPILOT_VERSION", 0x04070000, 64495)
    assert bytes(av.flight_custom_version) == b"90700977" and out[1].link == 0
    ack = ack_of(s.cmd(31999))
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (31999, 3, 1, 191)
    assert ack_of(s.cmd(m.MAV_CMD_REQUEST_MESSAGE, 32)).result == 4  # no position yet
    out = s.cmd(m.MAV_CMD_DO_SEND_BANNER)
    assert ack_of(out).result == 0 and out[1].msg.text == "ArduCopter V4.7.0-dev (90700977)"


def test_param_protocol_types_quirk_and_list() -> None:
    s = Sim()
    expected = {
        "GUID_OPTIONS": (0.0, 6),
        "GUID_TIMEOUT": (3.0, 9),
        "MOT_THST_HOVER": (0.39, 9),
        "MOT_THST_EXPO": (0.65, 9),
        "MOT_SPIN_MIN": (0.15, 9),
        "MOT_SPIN_MAX": (0.95, 9),
        "SERVO9_FUNCTION": (0.0, 4),
        "ANGLE_MAX": (3000.0, 4),
        "ATC_ANG_PIT_P": (4.5, 9),
    }
    for name, (value, ptype) in expected.items():
        (o,) = s.send(m.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        pv = o.msg
        assert (pv.param_id, pv.param_type, pv.param_index, pv.param_count) == (name, ptype, 65535, s.f.params.count)
        assert abs(pv.param_value - value) < 1e-6
    (o,) = s.send(m.MAVLink_param_set_message(1, 1, b"GUID_OPTIONS", 8.0, 6))
    assert (o.msg.param_value, o.msg.param_type, o.link) == (8.0, 6, None)
    (o,) = s.send(m.MAVLink_param_set_message(1, 1, b"SERVO9_FUNCTION", 0.0, 4))
    assert (o.msg.param_value, o.msg.param_type) == (0.0, 9)  # unchanged default: group entry's type
    (o,) = s.send(m.MAVLink_param_set_message(1, 1, b"SERVO9_FUNCTION", 5.0, 4))
    assert (o.msg.param_value, o.msg.param_type) == (5.0, 4)
    (o,) = s.send(m.MAVLink_param_set_message(1, 1, b"ANGLE_MAX", 99999.0, 4))
    assert o.msg.param_value == 8000.0  # clamped to the range
    (o,) = s.send(m.MAVLink_param_set_message(1, 1, b"ANGLE_MAX", 3000.0, 4))
    assert o.msg.param_type == 4  # top-level scalar: no quirk
    assert s.send(m.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, 9)) == []
    assert s.f.params.value("GUID_OPTIONS") == 8.0
    (o,) = s.send(m.MAVLink_param_request_read_message(1, 1, b"", 3))
    assert o.msg.param_index == 3 and o.msg.param_id == s.f.params.names()[3]
    s.send(m.MAVLink_param_request_list_message(1, 1))
    s.run(0.3)
    listed = [msg for _, msg in s.sent("PARAM_VALUE") if msg.param_index != 65535][1:]  # [0]: the read above
    assert [p.param_index for p in listed] == list(range(s.f.params.count))
    assert len({p.param_id for p in listed}) == s.f.params.count


def test_non_unit_quaternion_ignored_and_timeout_not_refreshed() -> None:
    s = hover_sim()
    t_last = s.t
    pitch_q2 = tuple(2.0 * c for c in quat_from_euler((0.0, math.radians(-10.0), 0.0)))
    s.run(2.5, pitch_q2, 0.5)
    _, pitch, _ = euler_from_quat(s.world.state().q_wxyz)
    assert abs(math.degrees(pitch)) < 0.5 and not s.f._fallback.active
    s.run(0.6, pitch_q2, 0.5)  # past t_last + GUID_TIMEOUT although |q| = 2 messages kept coming
    assert s.f._fallback.active and s.t - t_last > 3.0
    s.f.setpoint_received()  # clear the flag
    # lockstep pays a period for every setpoint received, taken or not; the ignored one does not refresh the timeout
    s.setpoint(pitch_q2, 0.5)
    assert s.f.setpoint_received() and not s.f.setpoint_received()
    assert s.f._fallback.active
    s.setpoint((1, 0, 0, 0), 0.5)
    assert s.f.setpoint_received() and not s.f.setpoint_received()


def test_guid_timeout_levels_keeps_yaw_and_holds_altitude_then_resumes() -> None:
    s = hover_sim()
    q_roll = quat_from_euler((math.radians(5.0), 0.0, math.radians(30.0)))
    s.run(2.0, q_roll, 0.5)
    t_last = s.t - 0.02
    alt0 = s.world.state().pos_ned_m[2]
    s.run(2.9)
    target_roll, _, target_yaw = euler_from_quat(s.f.attitude.target_q_wxyz)
    assert abs(math.degrees(target_roll) - 5.0) < 0.2  # held until GUID_TIMEOUT
    s.run(0.45)
    target_roll, _, target_yaw = euler_from_quat(s.f.attitude.target_q_wxyz)
    assert s.t - t_last > 3.0 and abs(math.degrees(target_roll)) < 1.0
    assert abs(math.degrees(target_yaw) - 30.0) < 1.0
    s.run(2.0)
    roll, _, yaw = euler_from_quat(s.world.state().q_wxyz)
    assert abs(math.degrees(roll)) < 0.5 and abs(math.degrees(yaw) - 30.0) < 2.0
    assert abs(s.world.state().pos_ned_m[2] - alt0) < 0.15
    assert (s.heartbeat().base_mode, s.heartbeat().custom_mode) == (209, 20)  # no mode change
    s.run(0.5, quat_from_euler((math.radians(-5.0), 0.0, math.radians(30.0))), 0.5)
    assert not s.f._fallback.active
    assert math.degrees(euler_from_quat(s.f.attitude.target_q_wxyz)[0]) < -4.0


def test_thrust_as_climb_rate_or_thrust_by_guid_options() -> None:
    s = Sim()
    f = s.f
    assert [f.climb_rate_from_thrust(t) for t in (0.5, 1.0, 0.0, 0.75, 0.25, 2.0)] == [0.0, 2.5, -1.5, 1.25, -0.75, 2.5]
    h = hover_sim()
    h.run(1.0, (1, 0, 0, 0), 0.5)
    assert abs(h.world.state().vel_ned_m_s[2]) < 0.15  # 0.5 = hold
    h.run(2.0, (1, 0, 0, 0), 0.9)  # +2.0 m/s
    assert abs(-h.world.state().vel_ned_m_s[2] - 2.0) < 0.2
    assert abs(h.f._msg_attitude_target().thrust - 0.9) > 0.2  # the climb loop's throttle, not the field
    h.send(m.MAVLink_param_set_message(1, 1, b"GUID_OPTIONS", 8.0, 6))
    h.run(0.2, (1, 0, 0, 0), 0.3)
    assert abs(h.f._msg_attitude_target().thrust - 0.3) < 1e-9


def test_do_set_servo_drives_servo_output_and_arm_angle() -> None:
    s = Sim(
        arm_servo=ArmServoMap(servo=9, pwm_min_us=1100, pwm_max_us=1900, angle_at_min_rad=0.0, angle_at_max_rad=1.2)
    )
    s.cmd(m.MAV_CMD_SET_MESSAGE_INTERVAL, 36, 100_000)
    s.run(0.2)
    assert s.sent("SERVO_OUTPUT_RAW")[-1][1].servo9_raw == 0 and s.last.servo_angle_cmd_rad == 0.0
    assert ack_of(s.cmd(m.MAV_CMD_DO_SET_SERVO, 9, 1900)).result == 0
    t0 = s.t
    s.run(0.15)
    raw = s.sent("SERVO_OUTPUT_RAW", t0)[0][1]
    assert (raw.servo9_raw, raw.servo1_raw) == (1900, 1000)
    assert s.last.servo_angle_cmd_rad == pytest.approx(1.2) and s.last.servo_pwm_us[9] == 1900
    s.cmd(m.MAV_CMD_DO_SET_SERVO, 9, 1500)
    s.run(0.01)
    assert s.last.servo_angle_cmd_rad == pytest.approx(0.6)
    assert ack_of(s.cmd(m.MAV_CMD_DO_SET_SERVO, 2, 1500)).result == 4  # a motor output


def test_land_mode_descends_touches_down_and_disarms() -> None:
    s = hover_sim()
    alt0 = -s.world.state().pos_ned_m[2]
    out = s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 9)
    hb = next(o.msg for o in out if o.msg.get_type() == "HEARTBEAT")
    assert (hb.base_mode, hb.custom_mode, hb.system_status) == (217, 9, 4)
    s.run(2.5)
    assert abs(s.world.state().vel_ned_m_s[2] - 0.5) < 0.08
    t_mode = s.t
    s.run(alt0 / 0.5 + 2.0)
    assert s.world.state().on_ground and s.f.armed
    s.run(4.0)
    assert not s.f.armed and "Disarming motors" in s.texts(t_mode)
    assert (s.heartbeat().base_mode, s.heartbeat().system_status) == (89, 3)
    assert not s.world.state().crashed


def test_ground_truth_and_load_cell_components() -> None:
    s = Sim(ground_truth_component=42, load_cell_component=158)
    s.load_cell = LoadCellSample(0.0, 1.5)
    s.run(1.0)
    s.load_cell = LoadCellSample(1.0, 2.5)
    s.run(1.001)  # through t = 2.000
    truth = s.sent("DEBUG_FLOAT_ARRAY", component=42)
    assert len(truth) == 200 and all(msg.name == "CTRUTH" and msg.array_id == 1 for _, msg in truth)
    assert not s.sent("NAMED_VALUE_FLOAT", component=42) and not s.sent("DEBUG_VECT", component=42)  # one a sample
    assert len(s.sent("HEARTBEAT", component=42)) == 2
    assert not s.sent("DEBUG_FLOAT_ARRAY") and not s.sent("NAMED_VALUE_FLOAT")  # not from the autopilot
    tipf = [msg for _, msg in s.sent("NAMED_VALUE_FLOAT", component=158)]
    assert [(x.name, x.value, x.time_boot_ms) for x in tipf] == [("TIPF", 1.5, 0), ("TIPF", 2.5, 1000)]
    assert len(s.sent("HEARTBEAT", component=158)) == 2


def test_timesync_reply() -> None:
    s = Sim()
    s.run(0.5)
    (o,) = s.send(m.MAVLink_timesync_message(0, 123456))
    assert (o.msg.tc1, o.msg.ts1, o.link) == (round(s.t * 1e9), 123456, 0)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="attitude_controller"):
        FlavourConfig(attitude_controller="pid")
    with pytest.raises(ValueError, match="arming_settle_s"):
        FlavourConfig(arming_settle_s=-1.0)
    with pytest.raises(ValueError, match="NOPE"):
        Sim(param_values={"NOPE": 1.0})
    with pytest.raises(ValueError, match="GUID_TIMEOUT"):
        Sim(param_values={"GUID_TIMEOUT": 99.0})

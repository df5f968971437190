"""PX4 flavour: announcement, default streams, OFFBOARD entry rules, offboard loss, arming, parameters."""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import ardupilotmega as m

from sitl.autopilot.px4 import LAND, LOITER, OFFBOARD, Px4Flavour, custom_mode_of
from sitl.harness import Sim, ack_of


def px4(**config: object) -> Sim:
    return Sim(Px4Flavour, **config)


def offboard_hover(**config: object) -> Sim:
    s = px4(arming_settle_s=0.0, position_source_delay_s=0.5, **config)
    s.run(1.0)
    s.run(1.2, (1, 0, 0, 0), 0.3)  # stream first (thrust 0.3 while disarmed: nothing happens)
    assert ack_of(s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 6)).result == 0
    assert ack_of(s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == 0
    s.run(2.5, (1, 0, 0, 0), 0.40)  # x680 hovers at 0.368 (1.8 kg, 4 x 12 N): climbs
    s.run(1.0, (1, 0, 0, 0), 0.33)  # brakes
    s.run(1.0, (1, 0, 0, 0), 0.368)
    return s


def test_heartbeat_announces_px4_and_default_streams_run() -> None:
    s = px4(position_source_delay_s=0.5)
    s.run(2.0005)
    hb = s.sent("HEARTBEAT")[-1][1]
    assert (hb.type, hb.autopilot, hb.custom_mode, hb.base_mode, hb.system_status) == (
        2,
        12,
        (4 << 16) | (3 << 24),
        1 | 4 | 8 | 16,
        3,
    )
    assert custom_mode_of(OFFBOARD) == 6 << 16 and custom_mode_of(LAND) == (4 << 16) | (6 << 24)
    counts = {n: len(s.sent(n, 1.0)) for n in ("ATTITUDE", "ATTITUDE_QUATERNION", "ALTITUDE", "EXTENDED_SYS_STATE")}
    assert counts == {"ATTITUDE": 101, "ATTITUDE_QUATERNION": 51, "ALTITUDE": 11, "EXTENDED_SYS_STATE": 6}
    assert len(s.sent("LOCAL_POSITION_NED", 1.0)) == 31 and s.sent("SERVO_OUTPUT_RAW") and s.sent("SYS_STATUS")
    s.cmd(m.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 5000)
    t0 = s.t
    s.run(1.0)
    assert len(s.sent("ATTITUDE", t0)) == 200


def test_offboard_refused_without_stream_accepted_with_one() -> None:
    s = px4()
    s.run(1.0)
    out = s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 6)
    assert ack_of(out).result == 1  # TEMPORARILY_REJECTED, as Commander answers
    assert [(o.msg.severity, o.msg.text) for o in out[1:]] == [(2, "Switching to Offboard is currently not available")]
    s.run(0.5, (1, 0, 0, 0), 0.0, rate_hz=50)  # only 0.5 s of stream: not yet
    assert ack_of(s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 6)).result == 1
    s.run(0.6, (1, 0, 0, 0), 0.0, rate_hz=50)
    assert ack_of(s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 6)).result == 0 and s.f.mode == OFFBOARD
    assert s.heartbeat().custom_mode == 6 << 16
    s2 = px4()
    s2.run(1.5, (1, 0, 0, 0), 0.0, rate_hz=1.0)  # 1 Hz is too slow
    assert ack_of(s2.cmd(m.MAV_CMD_DO_SET_MODE, 1, 6)).result == 1
    assert ack_of(s2.cmd(m.MAV_CMD_DO_SET_MODE, 1, 1)).result == 1  # Manual: no RC


def test_offboard_flight_and_loss_action_lands() -> None:
    s = offboard_hover()
    assert -s.world.state().pos_ned_m[2] > 0.5 and s.heartbeat().system_status == 4
    assert s.heartbeat().base_mode == 1 | 4 | 8 | 16 | 128
    t_last = s.t
    s.run(0.9)
    assert s.f.mode == OFFBOARD
    s.run(0.2)
    assert s.f.mode == LAND and s.f.failsafe and s.heartbeat().system_status == 5
    assert any("Offboard control lost" in x for x in s.texts(t_last))
    s.run(3.0)
    assert abs(s.world.state().vel_ned_m_s[2] - 0.7) < 0.15  # MPC_LAND_SPEED
    s.run(-s.world.state().pos_ned_m[2] / 0.7 + 5.0)
    assert not s.f.armed and "Disarmed by landing" in s.texts(t_last)


def test_offboard_loss_hold_action() -> None:
    s = offboard_hover(param_values={"COM_OBL_RC_ACT": 5})
    s.run(1.002)  # COM_OF_LOSS_T: the last setpoint is flown until then
    assert s.f.mode == LOITER and s.f.failsafe
    alt = s.world.state().pos_ned_m[2]
    s.run(4.0)
    assert abs(s.world.state().pos_ned_m[2] - alt) < 0.3 and abs(s.world.state().vel_ned_m_s[2]) < 0.1


def test_arming_refused_then_accepted_and_preflight_auto_disarm() -> None:
    s = px4(arming_settle_s=2.0)
    s.run(1.0)
    out = s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    # 51 characters: one STATUSTEXT carries the first 50 (no chunking)
    assert ack_of(out).result == 1 and out[1].msg.text == "Arming denied: Resolve system health failures firs"
    s.run(1.5)
    out = s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack_of(out).result == 0 and "Armed by external command" in [o.msg.text for o in out[1:2]]
    assert s.heartbeat().base_mode & 128 and s.heartbeat().system_status == 4
    s.run(9.9)
    assert s.f.armed
    s.run(0.2)
    assert not s.f.armed and "Disarmed by auto preflight disarming" in s.texts()
    assert ack_of(s.cmd(31999)).result == 3


def test_disarm_refused_in_air() -> None:
    s = offboard_hover()
    out = s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack_of(out).result == 1 and out[1].msg.text == "Disarming denied: not landed" and s.f.armed


def test_px4_params_bytewise_and_indexed() -> None:
    s = px4()
    (o,) = s.send(m.MAVLink_param_request_read_message(1, 1, b"COM_OBL_RC_ACT", -1))
    pv = o.msg
    assert pv.param_type == 6 and pv.param_index == s.f.params.index_of("COM_OBL_RC_ACT")
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4
    (o,) = s.send(m.MAVLink_param_request_read_message(1, 1, b"COM_OF_LOSS_T", -1))
    assert (o.msg.param_type, o.msg.param_value) == (9, 1.0)
    raw = struct.unpack("<f", struct.pack("<i", 5))[0]
    (o,) = s.send(m.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", raw, 6))
    assert s.f.params.value("COM_OBL_RC_ACT") == 5.0
    av = ack_of(s.cmd(m.MAV_CMD_REQUEST_MESSAGE, 148))
    assert av.result == 0

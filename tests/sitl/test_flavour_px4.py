"""PX4 flavour: announcement, default streams, OFFBOARD entry rules, offboard loss, arming, parameters."""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import ardupilotmega as m

from sitl.autopilot.ardupilot import ArduPilotFlavour
from sitl.autopilot.attitude import ArduAttitudeController, ArduAttitudeParams
from sitl.autopilot.climb import ClimbRateController, ClimbRateParams
from sitl.autopilot.flavour import Flavour, FlavourConfig, Outgoing
from sitl.autopilot.mixer import MixerParams, QuadXMixer
from sitl.autopilot.px4 import LAND, LOITER, OFFBOARD, Px4Flavour, custom_mode_of
from sitl.physics.presets import load_preset
from sitl.physics.types import LoadCellSample
from sitl.physics.world import World, WorldScenario

# The same harness as test_flavour_ardupilot.py (test modules are not importable under --import-mode=importlib).
GCS = (1, 191)


def _from(msg: m.MAVLink_message, src: tuple[int, int] = GCS) -> m.MAVLink_message:
    msg._header = m.MAVLink_header(msg.id, srcSystem=src[0], srcComponent=src[1])
    return msg


class Sim:
    """A flavour on the real world at 1 kHz; records (time, Outgoing) of everything sent."""

    def __init__(self, flavour_cls: type[Flavour] = Px4Flavour, **config: object) -> None:
        self.world = World(load_preset("x680"), WorldScenario(), 7)
        att = ArduAttitudeParams()
        self.f = flavour_cls(
            FlavourConfig(**config),  # type: ignore[arg-type]
            ArduAttitudeController(att),
            QuadXMixer(MixerParams()),
            ClimbRateController(ClimbRateParams()),
            att.ardupilot_params() if flavour_cls is ArduPilotFlavour else None,
        )
        self.f.add_link(0)
        self.log: list[tuple[float, Outgoing]] = []
        self.last = None
        self.load_cell: LoadCellSample | None = None

    @property
    def t(self) -> float:
        return self.world.time_s

    def send(self, msg: m.MAVLink_message, link: int = 0) -> list[Outgoing]:
        out = self.f.handle_message(self.t, _from(msg), link)
        self.log.extend((self.t, o) for o in out)
        return out

    def cmd(self, command: int, *params: float, link: int = 0) -> list[Outgoing]:
        p = [*params, *([0.0] * (7 - len(params)))]
        return self.send(m.MAVLink_command_long_message(1, 1, command, 0, *p), link)

    def setpoint(self, q: tuple[float, ...], thrust: float, type_mask: int = 7) -> None:
        self.send(m.MAVLink_set_attitude_target_message(0, 1, 1, type_mask, list(q), 0.0, 0.0, 0.0, thrust))

    def run(self, seconds: float, q: tuple[float, ...] | None = None, thrust: float = 0.0, rate_hz: float = 50.0):
        every = round(1000 / rate_hz)
        for i in range(round(seconds * 1000)):
            if q is not None and i % every == 0:
                self.setpoint(q, thrust)
            w = self.world
            self.last = self.f.tick(self.t, w.state(), w.attitude_sample(), w.position_sample(), self.load_cell)
            self.log.extend((self.t, o) for o in self.last.outgoing)
            w.step(self.last.motor_pwm_us, self.last.servo_angle_cmd_rad)
        return self.last

    def sent(self, mtype: str, since: float = 0.0, component: int = 1, link: int | None = None):
        return [
            (t, o.msg)
            for t, o in self.log
            if t >= since
            and o.msg.get_type() == mtype
            and o.component == component
            and (link is None or o.link in (None, link))
        ]

    def heartbeat(self) -> m.MAVLink_message:
        return self.f._msg_heartbeat()

    def texts(self, since: float = 0.0) -> list[str]:
        return [msg.text for _, msg in self.sent("STATUSTEXT", since)]


def ack_of(out: list[Outgoing]) -> m.MAVLink_message:
    acks = [o.msg for o in out if o.msg.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1
    return acks[0]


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

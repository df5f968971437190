"""Typed telemetry: decoding, non-finite rejection, ages on both clocks (pure, from pymavlink-built frames), and the
load cell and ground truth decoded from the real SITL."""

import asyncio
import dataclasses
import math
import socket
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.link import Frame, LinkConfig, open_link
from companion.mavlink.telemetry import (
    ATTITUDE,
    ATTITUDE_QUATERNION,
    GROUND_TRUTH,
    LOAD_CELL,
    LOCAL_POSITION,
    SERVO_OUTPUT,
    STATUSTEXT,
    VEHICLE_STATUS,
    Attitude,
    Telemetry,
    TelemetrySources,
)
from sitl.loopback import driving, free_udp_port, sitl_process, until_vehicle_ms


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 60.0))


NAN = float("nan")


def rx(msg, t_mono_s: float, system: int = 1, component: int = 1) -> Frame:
    """A received frame as the link delivers it (packed and decoded by pymavlink, so headers are real)."""
    mav = mavlink.MAVLink(None, system, component)
    raw = msg.pack(mav)
    decoded = mavlink.MAVLink(None, 0, 0).parse_buffer(raw)
    return Frame(decoded[0], raw, t_mono_s, "rx")


def attitude(ms: int, roll=0.1, pitch=-0.2, yaw=1.5, p=0.01, q=-0.02, r=0.03):
    return mavlink.MAVLink_attitude_message(ms, roll, pitch, yaw, p, q, r)


def local_position(ms: int, x=1.0, y=-2.0, z=-3.0, vx=0.1, vy=0.2, vz=-0.3):
    return mavlink.MAVLink_local_position_ned_message(ms, x, y, z, vx, vy, vz)


def test_attitude_decoded_in_frd_with_vehicle_time():
    tel = Telemetry()
    assert tel.update(rx(attitude(1234), 10.0)) == ATTITUDE
    s = tel.latest(ATTITUDE)
    assert s.t_mono_s == 10.0 and s.t_vehicle_s == pytest.approx(1.234)
    assert s.value == Attitude(
        pytest.approx(0.1), pytest.approx(-0.2), pytest.approx(1.5), pytest.approx(0.01), pytest.approx(-0.02),
        pytest.approx(0.03),
    )  # fmt: skip
    assert tel.vehicle_time_s == pytest.approx(1.234)


def test_quaternion_position_servo_values_in_mavlink_frames():
    tel = Telemetry()
    q = mavlink.MAVLink_attitude_quaternion_message(500, 0.9, 0.1, -0.2, 0.3, 0.4, -0.5, 0.6, [0.0] * 4)
    assert tel.update(rx(q, 1.0)) == ATTITUDE_QUATERNION
    aq = tel.latest(ATTITUDE_QUATERNION).value
    assert aq.q_wxyz == pytest.approx((0.9, 0.1, -0.2, 0.3)) and aq.rates_frd_rad_s == pytest.approx((0.4, -0.5, 0.6))
    assert tel.update(rx(local_position(520), 1.1)) == LOCAL_POSITION
    lp = tel.latest(LOCAL_POSITION).value
    assert lp.pos_ned_m == pytest.approx((1.0, -2.0, -3.0)) and lp.vel_ned_m_s == pytest.approx((0.1, 0.2, -0.3))
    pwm = list(range(1000, 1016))
    servo = mavlink.MAVLink_servo_output_raw_message(530_000, 0, *pwm)
    assert tel.update(rx(servo, 1.2)) == SERVO_OUTPUT
    s = tel.latest(SERVO_OUTPUT)
    assert s.value.pwm_us == tuple(pwm) and s.t_vehicle_s == pytest.approx(0.53)
    assert tel.vehicle_time_s == pytest.approx(0.53)


def test_servo_time_usec_wrap_is_unwrapped_against_vehicle_time():
    tel = Telemetry()
    tel.update(rx(attitude(4_300_000), 1.0))  # 4300 s of vehicle time: past the uint32 us wrap (4294.97 s)
    wrapped_us = 4_300_000_000 - 2**32
    tel.update(rx(mavlink.MAVLink_servo_output_raw_message(wrapped_us, 0, *([1500] * 16)), 1.0))
    assert tel.latest(SERVO_OUTPUT).t_vehicle_s == pytest.approx(4300.0)


@pytest.mark.parametrize(
    ("kind", "msg", "field"),
    [
        (ATTITUDE, attitude(100, pitch=NAN), "pitch"),
        (ATTITUDE, attitude(100, r=math.inf), "yawspeed"),
        (ATTITUDE_QUATERNION, mavlink.MAVLink_attitude_quaternion_message(100, 1, 0, NAN, 0, 0, 0, 0, [0] * 4), "q3"),
        (LOCAL_POSITION, local_position(100, vz=NAN), "vz"),
    ],
)
def test_non_finite_sample_is_rejected_counted_and_the_old_one_kept(kind, msg, field):
    tel = Telemetry()
    good = {
        ATTITUDE: attitude(50),
        ATTITUDE_QUATERNION: mavlink.MAVLink_attitude_quaternion_message(50, 1, 0, 0, 0, 0, 0, 0, [0] * 4),
        LOCAL_POSITION: local_position(50),
    }[kind]
    assert tel.update(rx(good, 1.0)) == kind
    assert tel.update(rx(msg, 2.0)) is None
    assert tel.rejected_non_finite[kind] == 1
    rej = tel.last_rejected(kind)
    assert rej.field == field and rej.t_mono_s == 2.0 and rej.t_vehicle_s == pytest.approx(0.1)
    kept = tel.latest(kind)
    assert kept.t_mono_s == 1.0 and all(math.isfinite(v) for v in _flat(kept.value))


def _flat(value):
    out = []
    for v in dataclasses.astuple(value):
        out.extend(v if isinstance(v, tuple) else [v])
    return out


def test_ages_on_both_clocks_and_freshness():
    tel = Telemetry()
    tel.update(rx(attitude(1000), 100.0))
    age = tel.age_s(ATTITUDE, 100.05)
    assert age.wall_s == pytest.approx(0.05) and age.vehicle_s == 0.0
    assert tel.is_fresh(ATTITUDE, 100.05, 0.1)
    # the vehicle clock moves on (another stream), the attitude stream stops: stale in vehicle time even though
    # the wall clock barely moved (what a lockstep simulation shows)
    tel.update(rx(local_position(1500), 100.06))
    age = tel.age_s(ATTITUDE, 100.06)
    assert age.vehicle_s == pytest.approx(0.5) and age.wall_s == pytest.approx(0.06)
    assert not tel.is_fresh(ATTITUDE, 100.06, 0.1) and tel.is_fresh(LOCAL_POSITION, 100.06, 0.1)
    # and stale on the wall clock alone (the link went quiet)
    assert not tel.is_fresh(LOCAL_POSITION, 101.0, 0.1)
    assert tel.age_s(LOCAL_POSITION, 101.0).wall_s == pytest.approx(0.94)
    # never received: no age, never fresh
    assert tel.age_s(SERVO_OUTPUT, 100.0) is None and not tel.is_fresh(SERVO_OUTPUT, 100.0, 10.0)
    with pytest.raises(ValueError, match="unknown"):
        tel.latest("attitudes")


def test_heartbeat_only_from_the_autopilot_component():
    tel = Telemetry()
    gcs = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    assert tel.update(rx(gcs, 1.0, system=255, component=190)) is None
    truth_hb = mavlink.MAVLink_heartbeat_message(0, 8, 0, 0, 4, 3)
    assert tel.update(rx(truth_hb, 1.0, component=25)) is None
    assert tel.latest(VEHICLE_STATUS) is None
    ap = mavlink.MAVLink_heartbeat_message(2, 3, 209, 20, 4, 3)
    assert tel.update(rx(ap, 2.0)) == VEHICLE_STATUS
    st = tel.latest(VEHICLE_STATUS)
    assert (st.value.autopilot, st.value.vehicle_type, st.value.base_mode, st.value.custom_mode) == (3, 2, 209, 20)
    assert st.value.armed and st.value.system_status == 4 and st.t_vehicle_s is None
    tel.update(rx(mavlink.MAVLink_heartbeat_message(2, 3, 89, 20, 3, 3), 3.0))
    assert not tel.latest(VEHICLE_STATUS).value.armed


def test_sources_for_link_take_only_the_configured_flight_controller():
    link = LinkConfig("udpin:127.0.0.1:14550", autopilot_system=7, autopilot_component=3)
    tel = Telemetry(TelemetrySources.for_link(link, load_cell_component=158))
    assert (tel.sources.vehicle_system, tel.sources.autopilot_component) == (7, 3)
    forged = mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)  # as the default 1/1 autopilot would send
    assert tel.update(rx(forged, 1.0)) is None
    assert tel.update(rx(attitude(100), 1.0, system=7, component=1)) is None
    assert tel.latest(VEHICLE_STATUS) is None and tel.latest(ATTITUDE) is None
    assert tel.update(rx(mavlink.MAVLink_heartbeat_message(2, 3, 209, 4, 4, 3), 2.0, 7, 3)) == VEHICLE_STATUS
    assert tel.update(rx(attitude(200), 2.0, system=7, component=3)) == ATTITUDE
    # the load cell and the truth rig are components of the flight controller's system
    assert tel.update(rx(nvf(200, b"TIPF", 4.0), 2.0, system=7, component=158)) == LOAD_CELL
    assert tel.update(rx(truth(200_000, fn=9.0), 2.0, system=7, component=25)) == GROUND_TRUTH
    assert tel.update(rx(nvf(200, b"TIPF", 5.0), 2.0, system=1, component=158)) is None
    assert tel.latest(LOAD_CELL).value.force_n == pytest.approx(4.0)


def nvf(ms: int, name: bytes, value: float):
    return mavlink.MAVLink_named_value_float_message(ms, name, value)


def truth(t_us: int, force=(0.0, 0.0, 0.0), pen=0.0, fn=0.0, slip=0.0, name=b"CTRUTH"):
    data = [*force, pen, fn, slip] + [0.0] * 52
    return mavlink.MAVLink_debug_float_array_message(t_us, name, 1, data)


def test_ground_truth_is_one_frame_a_sample_and_load_cell():
    tel = Telemetry()
    assert tel.latest(GROUND_TRUTH) is None
    assert tel.update(rx(truth(110_000, (1.0, -2.0, 8.0), 0.002, 9.5, 1.0), 1.01, component=25)) == GROUND_TRUTH
    gt = tel.latest(GROUND_TRUTH)
    assert gt.value.force_ned_n == pytest.approx((1.0, -2.0, 8.0)) and gt.value.normal_force_n == pytest.approx(9.5)
    assert gt.value.penetration_m == pytest.approx(0.002) and gt.value.slipping is True
    assert gt.t_vehicle_s == pytest.approx(0.11)
    # the MAVLink 2 frame as the SITL sends it: the trailing zeros of `data` trimmed off the wire, restored on decode
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    frame = truth(120_000, (0.5, 0.0, 0.0), 0.0, 0.0, 0.0).pack(enc)
    assert len(frame) < 60  # not the 246-byte full array
    (decoded,) = mavlink.MAVLink(None).parse_buffer(frame)
    assert tel.update(rx(decoded, 1.02, component=25)) == GROUND_TRUTH
    assert tel.latest(GROUND_TRUTH).value.slipping is False
    assert tel.latest(GROUND_TRUTH).value.force_ned_n == pytest.approx((0.5, 0.0, 0.0))
    # a non-finite part rejects the whole sample, naming the part; the last good one stays
    assert tel.update(rx(truth(130_000, fn=NAN), 1.03, component=25)) is None
    assert tel.rejected_non_finite[GROUND_TRUTH] == 1 and tel.last_rejected(GROUND_TRUTH).field == "fn"
    assert tel.latest(GROUND_TRUTH).value.force_ned_n == pytest.approx((0.5, 0.0, 0.0))
    # another array name from the rig's component is not truth
    assert tel.update(rx(truth(140_000, fn=3.0, name=b"OTHER"), 1.04, component=25)) is None
    # load cell: TIPF from component 158 only
    assert tel.update(rx(nvf(130, b"TIPF", 4.25), 1.03, component=158)) == LOAD_CELL
    assert tel.update(rx(nvf(130, b"TIPF", 9.0), 1.03, component=25)) is None
    assert tel.update(rx(nvf(130, b"OTHER", 1.0), 1.03, component=158)) is None
    lc = tel.latest(LOAD_CELL)
    assert lc.value.force_n == pytest.approx(4.25) and lc.t_vehicle_s == pytest.approx(0.13)
    assert tel.update(rx(nvf(140, b"TIPF", math.inf), 1.04, component=158)) is None
    assert tel.rejected_non_finite[LOAD_CELL] == 1
    # the peripherals' stamps do not move the autopilot's clock
    assert tel.vehicle_time_s is None


def test_statustext_history_other_systems_and_sent_frames_ignored():
    tel = Telemetry()
    assert tel.update(rx(mavlink.MAVLink_statustext_message(2, b"Arm: Accels inconsistent", 0, 0), 5.0)) == STATUSTEXT
    assert tel.update(rx(attitude(100), 5.0, system=2)) is None
    f = rx(attitude(100), 5.0)
    assert tel.update(Frame(f.msg, f.raw, 5.0, "tx")) is None
    assert tel.latest(ATTITUDE) is None
    (st,) = tel.statustexts
    assert (st.severity, st.text, st.t_mono_s, st.source) == (2, "Arm: Accels inconsistent", 5.0, (1, 1))


def test_load_cell_and_ground_truth_from_the_sitl():
    port = free_udp_port()

    async def main():
        tel = Telemetry()
        async with open_link(LinkConfig(f"udpout:127.0.0.1:{port}")) as link:
            link.add_listener(tel.update)
            async with driving(link):
                assert (await link.command_long(1, 1, 511, (30, 10000))).accepted
                assert await until_vehicle_ms(link, 1500) is not None
                await asyncio.sleep(0)
        gt, lc, att = tel.latest(GROUND_TRUTH), tel.latest(LOAD_CELL), tel.latest(ATTITUDE)
        assert gt is not None and lc is not None and att is not None
        v = gt.value
        # resting on the ground, away from the target: no contact
        assert v.force_ned_n == pytest.approx((0.0, 0.0, 0.0), abs=1e-9) and v.normal_force_n == 0.0
        assert v.penetration_m == 0.0 and v.slipping is False
        assert math.isfinite(lc.value.force_n) and abs(lc.value.force_n) < 2.0  # noise and bias only
        # every component stamps simulation time: the truth and load cell are as recent as the autopilot
        assert abs(gt.t_vehicle_s - tel.vehicle_time_s) <= 0.05 and abs(lc.t_vehicle_s - tel.vehicle_time_s) <= 0.1
        assert tel.is_fresh(ATTITUDE, asyncio.get_running_loop().time(), 0.5)
        assert sum(tel.rejected_non_finite.values()) == 0

    with sitl_process(["--mavlink", f"udpin:127.0.0.1:{port}", "--load-cell", "--lockstep"], startup_s=1.0):
        run(main())


CAPTURE = Path(__file__).resolve().parent / "data" / "reference" / "ardupilot-guided-nogps.tlog"


def capture_frames() -> list[bytes]:
    """The raw frames of the reference tlog (8-byte big-endian us timestamp + frame, repeated)."""
    if not CAPTURE.is_file():
        pytest.fail(f"reference capture {CAPTURE} not present (it ships in tests/data/reference/)")
    data = CAPTURE.read_bytes()
    out, i = [], 0
    while i < len(data):
        i += 8
        magic, length = data[i], data[i + 1]
        if magic == 0xFD:
            n = 10 + length + 2 + (13 if data[i + 2] & 1 else 0)
        else:
            n = 6 + length + 2
        out.append(data[i : i + n])
        i += n
    return out


def test_real_ardupilot_capture_decodes_through_the_link_and_telemetry():
    frames = capture_frames()
    ours = sum(1 for f in frames if f[0] == 0xFD and (f[5], f[6]) == (1, 191))
    assert len(frames) == 18142 + 2419 and ours == 2419

    async def main():
        port = free_udp_port()
        tel = Telemetry()
        kinds: list[str | None] = []
        modes: set[int] = set()
        async with open_link(LinkConfig(f"udpin:127.0.0.1:{port}")) as link:
            link.add_listener(lambda f: kinds.append(tel.update(f)))
            link.add_listener(lambda f: f.msg.get_type() == "HEARTBEAT" and modes.add(f.msg.custom_mode))
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.connect(("127.0.0.1", port))
            deadline = time.monotonic() + 30.0
            for n, raw in enumerate(frames, start=1):
                sock.send(raw)  # one frame per datagram
                if n % 100 == 0 or n == len(frames):
                    # let the receiver catch up: loopback UDP drops datagrams once the socket buffer is full
                    while link.stats.rx_frames + link.stats.rx_echo < n and time.monotonic() < deadline:
                        await asyncio.sleep(0.0005)
            sock.close()
        st = link.stats
        assert st.rx_echo == ours  # the capture's client was 1/191, as we are
        assert st.rx_frames == len(frames) - ours
        assert st.rx_bad_crc == st.rx_bad_prefix == st.rx_truncated == st.rx_bad_other == st.rx_unknown_id == 0
        assert sum(tel.rejected_non_finite.values()) == 0
        assert kinds.count(ATTITUDE) == st.rx_by_type["ATTITUDE"] > 5000
        assert kinds.count(LOCAL_POSITION) == st.rx_by_type["LOCAL_POSITION_NED"] > 1000
        status = tel.latest(VEHICLE_STATUS).value
        assert (status.autopilot, status.vehicle_type) == (3, 2)
        assert {0, 20, 9} <= modes  # STABILIZE, GUIDED_NOGPS, LAND
        texts = [s.text for s in tel.statustexts]
        assert "Arm: Accels inconsistent" in texts and "Arming motors" in texts
        assert tel.vehicle_time_s > 100.0  # ArduPilot's boot time at the end of the 106 s capture

    run(main())


def test_attitude_target_throttle_from_the_autopilot_only_and_finite():
    from companion.mavlink.telemetry import ATTITUDE_TARGET, AttitudeTarget

    tel = Telemetry()
    target = mavlink.MAVLink_attitude_target_message(2000, 0, [1, 0, 0, 0], 0.0, 0.0, 0.0, 0.4712)
    assert tel.update(rx(target, 5.0)) == ATTITUDE_TARGET
    assert tel.latest(ATTITUDE_TARGET).value == AttitudeTarget(pytest.approx(0.4712))
    assert tel.latest(ATTITUDE_TARGET).t_vehicle_s == pytest.approx(2.0)
    nan = mavlink.MAVLink_attitude_target_message(2100, 0, [1, 0, 0, 0], 0.0, 0.0, 0.0, NAN)
    assert tel.update(rx(nan, 5.1)) is None
    assert tel.rejected_non_finite[ATTITUDE_TARGET] == 1
    other = mavlink.MAVLink_attitude_target_message(2200, 0, [1, 0, 0, 0], 0.0, 0.0, 0.0, 0.9)
    assert tel.update(rx(other, 5.2, component=191)) is None  # not the flight controller's
    assert tel.latest(ATTITUDE_TARGET).value.thrust == pytest.approx(0.4712)
    # a replayed or duplicated older frame (an earlier stamp) does not replace the newest sample
    replay = mavlink.MAVLink_attitude_target_message(1500, 0, [1, 0, 0, 0], 0.0, 0.0, 0.0, 0.9)
    assert tel.update(rx(replay, 5.3)) is None
    assert tel.update(rx(target, 5.4)) is None  # the same frame again
    assert tel.latest(ATTITUDE_TARGET).value.thrust == pytest.approx(0.4712)
    assert tel.out_of_order[ATTITUDE_TARGET] == 2

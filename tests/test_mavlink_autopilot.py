"""The autopilot flavours against the real SITL (ArduPilot and PX4): preflight, streams, modes, arming refusals with
their reasons, landing, and the SET_ATTITUDE_TARGET encoding."""

import asyncio
import contextlib
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.autopilot import (
    ArduPilotCopter,
    CommandRefused,
    FlavourSettings,
    NotReady,
    PreflightError,
    Px4,
    detect_flavour,
    make_autopilot,
    wait_for_autopilot,
)
from companion.mavlink.link import Frame, LinkConfig, open_link
from companion.mavlink.telemetry import ATTITUDE, VEHICLE_STATUS, Telemetry, VehicleStatus
from sitl.loopback import driving, free_udp_port, sitl_process, until_vehicle_ms


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 60.0))


def status(autopilot: int, custom_mode: int = 0) -> VehicleStatus:
    return VehicleStatus(autopilot, 2, 81, custom_mode, 3, False)


def sitl_args(port: int, *extra: str) -> list[str]:
    return ["--mavlink", f"udpin:127.0.0.1:{port}", "--lockstep", "--seed", "1", *extra]


@contextlib.asynccontextmanager
async def session(port: int):
    tel = Telemetry()
    async with open_link(LinkConfig(f"udpout:127.0.0.1:{port}")) as link:
        link.add_listener(tel.update)
        async with driving(link) as d:
            yield link, tel, d


# ---- pure ------------------------------------------------------------------------------------------------------


def test_detect_flavour_from_heartbeat():
    assert detect_flavour(status(3)) == "ardupilot"
    assert detect_flavour(status(12)) == "px4"
    with pytest.raises(ValueError, match="autopilot type 0"):
        detect_flavour(status(0))
    assert isinstance(make_autopilot("px4"), Px4) and isinstance(make_autopilot("ardupilot"), ArduPilotCopter)
    with pytest.raises(ValueError, match="allowed: ardupilot, px4"):
        make_autopilot("inav")


def test_is_attitude_mode_per_flavour():
    ardu, px4 = ArduPilotCopter(), Px4()
    assert ardu.is_attitude_mode(status(3, 20)) and not ardu.is_attitude_mode(status(3, 4))
    assert px4.is_attitude_mode(status(12, 6 << 16))
    assert not px4.is_attitude_mode(status(12, (4 << 16) | (3 << 24)))  # AUTO.LOITER
    assert not px4.is_attitude_mode(status(12, 6))  # main mode lives in bits 16-23


def test_settings_validated():
    with pytest.raises(ValueError, match="command_timeout_s"):
        FlavourSettings(command_timeout_s=0.0)
    with pytest.raises(ValueError, match="command_retries"):
        FlavourSettings(command_retries=1.5)


def test_attitude_target_encoding_and_type_mask():
    async def main():
        async with open_link(LinkConfig(f"udpin:127.0.0.1:{free_udp_port()}")) as link:
            ap = ArduPilotCopter()
            q = (math.cos(0.1), 0.0, math.sin(0.1), 0.0)
            m = ap.attitude_target(link, 1234, q, 0.42)
            assert m.get_type() == "SET_ATTITUDE_TARGET" and (m.target_system, m.target_component) == (1, 1)
            assert m.type_mask == 7 and m.time_boot_ms == 1234
            assert list(m.q) == pytest.approx(q) and m.thrust == pytest.approx(0.42)
            m = ap.attitude_target(link, 1, q, 0.5, (0.1, -0.2, 0.3))
            assert m.type_mask == 0 and (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate) == pytest.approx(
                (0.1, -0.2, 0.3)
            )
            # round trip through the wire: what the autopilot decodes
            raw = m.pack(link.mav)
            back = mavlink.MAVLink(None, 0, 0).parse_buffer(raw)[0]
            assert back.type_mask == 0 and list(back.q) == pytest.approx(q, abs=1e-7)
            for bad in (
                lambda: ap.attitude_target(link, 1, (1.0, 0.0, math.nan, 0.0), 0.5),
                lambda: ap.attitude_target(link, 1, (2.0, 0.0, 0.0, 0.0), 0.5),
                lambda: ap.attitude_target(link, 1, (1.0, 0.0, 0.0, 0.0), 1.2),
                lambda: ap.attitude_target(link, 1, (1.0, 0.0, 0.0, 0.0), math.nan),
                lambda: ap.attitude_target(link, 1, (1.0, 0.0, 0.0, 0.0), 0.5, (0.0, math.inf, 0.0)),
            ):
                with pytest.raises(ValueError):
                    bad()

    run(main())


# ---- ArduPilot ---------------------------------------------------------------------------------------------------


def test_ardupilot_preflight_refuses_without_thrust_option():
    port = free_udp_port()

    async def main():
        async with session(port) as (link, tel, _):
            ap = ArduPilotCopter()
            with pytest.raises(PreflightError) as err:
                await ap.preflight(link, tel)
            msg = str(err.value)
            assert "GUID_OPTIONS = 0" in msg and "bit 3" in msg and "set GUID_OPTIONS = 8" in msg
            # once set, it passes
            assert await link.param_set("GUID_OPTIONS", 9, mavlink.MAV_PARAM_TYPE_INT32) == 9.0
            await ap.preflight(link, tel)
            # and reads the angle boost ArduPilot applies to the thrust (issue 11, finding 6)
            assert ap.angle_boost is True  # ATC_ANGLE_BOOST defaults to 1
            assert await link.param_set("ATC_ANGLE_BOOST", 0, mavlink.MAV_PARAM_TYPE_INT8) == 0.0
            await ap.preflight(link, tel)
            assert ap.angle_boost is False

    with sitl_process(sitl_args(port), startup_s=1.0):
        run(main())


def test_ardupilot_streams_mode_arm_refusal_arm_disarm_land(tmp_path):
    cfg = tmp_path / "sitl.yaml"
    cfg.write_text("autopilot: {param_values: {GUID_OPTIONS: 8}, arming_settle_s: 6.0}\n")
    port = free_udp_port()

    async def main():
        async with session(port) as (link, tel, _):
            ap = ArduPilotCopter()
            st = await wait_for_autopilot(link, tel, 10.0)
            assert st is not None and detect_flavour(st) == "ardupilot"
            await ap.preflight(link, tel)
            refused = await ap.request_streams(link, {mavlink.MAVLINK_MSG_ID_ATTITUDE: 100.0, 12345: 10.0})
            assert list(refused) == [12345] and refused[12345].result == mavlink.MAV_RESULT_DENIED
            assert await link.wait_for(lambda m: m.get_type() == "ATTITUDE", 5.0) is not None
            await ap.enter_attitude_mode(link, tel, lambda: 0.0)
            assert ap.is_attitude_mode(tel.latest(VEHICLE_STATUS).value)
            # before arming_settle_s of simulation time: refused with ArduPilot's reason
            assert tel.vehicle_time_s < 6.0
            with pytest.raises(CommandRefused) as err:
                await ap.arm(link, tel)
            r = err.value.result
            assert r.result == mavlink.MAV_RESULT_FAILED and "Arm: Accels inconsistent" in r.statustexts
            assert "Arm: Accels inconsistent" in str(err.value)
            assert await until_vehicle_ms(link, 6100) is not None
            result = await ap.arm(link, tel)
            assert result.accepted and "Arming motors" in result.statustexts
            hb = await link.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.base_mode & 128, 10.0)
            assert hb is not None and tel.latest(VEHICLE_STATUS).value.armed
            assert (await ap.disarm(link, tel)).accepted  # on the ground: accepted
            assert (await ap.land(link)).accepted
            hb = await link.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 9, 10.0)
            assert hb is not None and not ap.is_attitude_mode(tel.latest(VEHICLE_STATUS).value)
            # LAND is not armable: the refusal carries the reason
            with pytest.raises(CommandRefused, match="Mode not armable"):
                await ap.arm(link, tel)

    with sitl_process([*sitl_args(port), "--config", str(cfg)], startup_s=1.0):
        run(main())


# ---- PX4 ---------------------------------------------------------------------------------------------------------


def test_px4_offboard_needs_streaming_first_then_arm_and_land(tmp_path):
    cfg = tmp_path / "sitl.yaml"
    cfg.write_text("flavor: px4\nautopilot: {arming_settle_s: 6.0}\n")
    port = free_udp_port()

    async def main():
        tel = Telemetry()
        async with open_link(LinkConfig(f"udpout:127.0.0.1:{port}")) as link:
            link.add_listener(tel.update)
            px4 = Px4()
            sent: list[Frame] = []
            link.add_listener(lambda f: f.direction == "tx" and f.msg.get_type() == "COMMAND_LONG" and sent.append(f))
            # the companion's own guard: nothing goes out before 1 s of setpoints
            with pytest.raises(NotReady, match=r"needs 1\.0 s"):
                await px4.enter_attitude_mode(link, tel, lambda: 0.4)
            assert sent == []
            # PX4 itself refuses OFFBOARD without a setpoint stream, with its reason
            with pytest.raises(CommandRefused) as err:
                await px4.enter_attitude_mode(link, tel, lambda: 5.0)
            r = err.value.result
            assert r.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            assert "Switching to Offboard is currently not available" in r.statustexts
            async with driving(link) as d:
                assert await link.wait_for(lambda m: m.get_type() == "ATTITUDE", 5.0) is not None  # default stream
                # right after the first setpoints went out (the driver answers each ATTITUDE, so simulated time
                # runs fast from here: checked later, the stream may already be a second old)
                with pytest.raises(NotReady):
                    await px4.enter_attitude_mode(link, tel, d.streamed_s)
                st = await wait_for_autopilot(link, tel, 10.0)
                assert st is not None and detect_flavour(st) == "px4"
                await px4.preflight(link, tel)  # nothing to check
                assert d.first_ms is not None
                assert await until_vehicle_ms(link, d.first_ms + 1200) is not None
                await px4.enter_attitude_mode(link, tel, d.streamed_s)
                st = tel.latest(VEHICLE_STATUS).value
                assert px4.is_attitude_mode(st) and st.custom_mode == 6 << 16
                with pytest.raises(CommandRefused) as err:
                    await px4.arm(link, tel)
                assert err.value.result.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                assert any(t.startswith("Arming denied: Resolve system health") for t in err.value.result.statustexts)
                assert await until_vehicle_ms(link, 6100) is not None
                assert (await px4.arm(link, tel)).accepted
                assert (await px4.land(link)).accepted
                hb = await link.wait_for(
                    lambda m: (
                        m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and (m.custom_mode >> 16) & 0xFF == 4
                    ),
                    5.0,
                )
                assert hb is not None and (hb.custom_mode >> 24) & 0xFF == 6  # AUTO.LAND
                assert (await px4.disarm(link, tel, force=True)).accepted
                assert tel.is_fresh(ATTITUDE, asyncio.get_running_loop().time(), 1.0)

    with sitl_process([*sitl_args(port), "--config", str(cfg)], startup_s=1.0):
        run(main())

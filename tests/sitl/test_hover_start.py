"""The hover start and the emulated pilot (`autopilot.start_airborne`, `autopilot.pilot_handover_s`): the vehicle
flies from t = 0 in the flavour's hold mode, the pilot's mode switch hands it over to the attitude mode (refused by
PX4 until a setpoint stream is up) and takes it back; the configs that cannot be flown are refused."""

from __future__ import annotations

import math
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m

from sitl.app import build_world_and_flavour
from sitl.autopilot.ardupilot import CopterMode
from sitl.autopilot.px4 import LOITER, OFFBOARD
from sitl.config import config_from_mapping
from sitl.harness import with_source

START_NED = (2.0, 0.5, -1.5)


def _hover_start(flavor: str, wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0), **autopilot: Any) -> Any:
    cfg = config_from_mapping(
        {
            "flavor": flavor,
            "scenario": {
                "initial_on_ground": False,
                "initial_pos_ned_m": list(START_NED),
                "wind": {"mean_ned_m_s": list(wind_ned_m_s)},
            },
            "autopilot": {"start_airborne": True, **autopilot},
        }
    )
    world, flavour = build_world_and_flavour(cfg)
    flavour.add_link(0)
    return world, flavour


def _run(world: Any, flavour: Any, seconds: float, setpoint_hz: float = 0.0) -> list[Any]:
    """Step at 1 kHz; with setpoint_hz a level SET_ATTITUDE_TARGET at the hover thrust that often. The autopilot's
    (component 1) messages sent."""
    sent: list[Any] = []
    every = round(1000 / setpoint_hz) if setpoint_hz else 0
    for i in range(round(seconds * 1000)):
        t = world.time_s
        if every and i % every == 0:
            sp = m.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, flavour.hover_throttle())
            flavour.handle_message(t, with_source(sp), 0)
        out = flavour.tick(t, world.state, world.attitude_sample(), world.position_sample(), None, world.imu_truth)
        sent += [o.msg for o in out.outgoing if o.component == 1]
        world.step(out.motor_pwm_us, out.servo_angle_cmd_rad)
    return sent


@pytest.mark.parametrize("flavor", ["ardupilot", "px4"])
def test_a_hover_start_flies_from_t0_in_the_hold_mode(flavor: str) -> None:
    world, flavour = _hover_start(flavor)
    sent = _run(world, flavour, 3.0)
    st = world.state()
    assert flavour.armed and not flavour.land_complete
    assert flavour.mode == (CopterMode.LOITER if flavor == "ardupilot" else LOITER)
    # held near where it started: the hold mode flies it (the rotors began at the autopilot's hover throttle)
    assert abs(st.pos_ned_m[2] - START_NED[2]) < 0.25, st.pos_ned_m
    assert abs(st.pos_ned_m[0] - START_NED[0]) < 0.1 and abs(st.pos_ned_m[1] - START_NED[1]) < 0.1
    beats = [msg for msg in sent if msg.get_type() == "HEARTBEAT"]
    assert beats and all(b.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED for b in beats)
    states = [msg.landed_state for msg in sent if msg.get_type() == "EXTENDED_SYS_STATE"]
    assert m.MAV_LANDED_STATE_ON_GROUND not in states
    assert any(msg.get_type() == "GPS_GLOBAL_ORIGIN" for msg in sent)  # the position source is up from the start
    if flavor == "ardupilot":  # booted long ago: no boot banner
        texts = [msg.text for msg in sent if msg.get_type() == "STATUSTEXT"]
        assert "ArduPilot Ready" not in texts
        assert beats[0].system_status == m.MAV_STATE_ACTIVE


@pytest.mark.parametrize("flavor", ["ardupilot", "px4"])
def test_the_hold_mode_holds_its_point_in_wind(flavor: str) -> None:
    # 4.4 m/s towards the north-west: PX4's Hold as its auto loiter holds the point it was entered at (before, the
    # emulation only held the altitude, and a hover start beside a wall drifted into it in 1.7 s)
    world, flavour = _hover_start(flavor, (3.9, -2.1, 0.0))
    worst = 0.0
    for _ in range(6):
        _run(world, flavour, 1.0)
        n, e, d = world.state().pos_ned_m
        worst = max(worst, math.hypot(n - START_NED[0], e - START_NED[1]))
    assert worst < 0.2, worst
    assert abs(d - START_NED[2]) < 0.1


def test_the_ardupilot_pilot_hands_over_at_its_time_and_takes_back() -> None:
    world, flavour = _hover_start("ardupilot", pilot_handover_s=1.0)
    _run(world, flavour, 0.99)
    assert flavour.mode == CopterMode.LOITER
    _run(world, flavour, 0.02)
    assert flavour.mode == CopterMode.GUIDED_NOGPS
    assert flavour.pilot_log == [(1.0, "the pilot switched to the attitude mode")]
    _run(world, flavour, 1.0, setpoint_hz=100.0)
    assert flavour.armed and not flavour.land_complete
    flavour.pilot_take_back()
    _run(world, flavour, 0.01)
    assert flavour.mode == CopterMode.LOITER
    assert flavour.pilot_log[-1][1] == "the pilot switched to the hold mode"


def test_the_px4_pilot_gets_offboard_only_once_the_setpoint_stream_is_up() -> None:
    world, flavour = _hover_start("px4", pilot_handover_s=0.5)
    sent = _run(world, flavour, 1.5)
    assert flavour.mode == LOITER  # no stream: every try refused, as PX4 refuses OFFBOARD
    refused = [msg.text for msg in sent if msg.get_type() == "STATUSTEXT" and "Offboard" in msg.text]
    assert len(refused) >= 2  # tried again every 0.5 s
    assert len(flavour.pilot_log) == 1 and "refused" in flavour.pilot_log[0][1]  # the log says it once
    _run(world, flavour, 1.6, setpoint_hz=50.0)  # a stream for over a second: the next try is accepted
    assert flavour.mode == OFFBOARD
    assert flavour.pilot_log[-1][1] == "the pilot switched to the attitude mode"


@pytest.mark.parametrize(
    ("raw", "words"),
    [
        ({"autopilot": {"start_airborne": True}}, "disagree"),
        ({"scenario": {"initial_on_ground": False}}, "disagree"),
        ({"autopilot": {"pilot_handover_s": 1.0}}, "needs start_airborne"),
        (
            {"scenario": {"initial_on_ground": False}, "autopilot": {"start_airborne": True, "pilot_handover_s": -1}},
            "pilot_handover_s",
        ),
        (
            {"scenario": {"initial_on_ground": False}, "autopilot": {"start_airborne": True, "pilot_handover_s": "x"}},
            "pilot_handover_s",
        ),
        ({"scenario": {"initial_on_ground": False}, "autopilot": {"start_airborne": 1}}, "true or false"),
        (
            {"scenario": {"initial_on_ground": False}, "autopilot": {"start_airborne": True, "position_source": False}},
            "needs position_source",
        ),
        (
            {
                "scenario": {"initial_on_ground": False},
                "autopilot": {"start_airborne": True, "pilot_handover_s": 3600.5},
            },
            "pilot_handover_s",
        ),
    ],
)
def test_a_hover_start_config_that_cannot_be_flown_is_refused(raw: dict[str, Any], words: str) -> None:
    with pytest.raises(ValueError, match=words):
        config_from_mapping(raw)


def test_a_hover_start_at_the_edge_of_its_ranges() -> None:
    # the latest hand-over accepted (an hour in) is flown as given; the feet must clear the ground
    _world, flavour = _hover_start("ardupilot", pilot_handover_s=3600.0)
    assert flavour._pilot_next_s == 3600.0
    cfg = config_from_mapping(
        {
            "scenario": {"initial_on_ground": False, "initial_pos_ned_m": [0.0, 0.0, -0.15]},
            "autopilot": {"start_airborne": True},
        }
    )
    with pytest.raises(ValueError, match=r"feet 0\.05 m in the ground"):
        build_world_and_flavour(cfg)
    low = config_from_mapping(
        {
            "scenario": {"initial_on_ground": False, "initial_pos_ned_m": [0.0, 0.0, -0.3]},
            "autopilot": {"start_airborne": True},
        }
    )
    world, flavour = build_world_and_flavour(low)  # 0.1 m of clearance: flown, and held off the ground
    flavour.add_link(0)
    _run(world, flavour, 2.0)
    assert flavour.armed and not flavour.land_complete and world.state().pos_ned_m[2] < -0.2


def test_servo_output_raw_time_wraps_as_ardupilots_32_bit_micros() -> None:
    _world, flavour = _hover_start("ardupilot")
    flavour._now_us = 2**32 + 5_000  # past 71.6 min of uptime: the uint32 wraps instead of failing to pack
    msg = flavour._msg_servo_output_raw()
    assert msg.time_usec == 5_000
    msg.pack(m.MAVLink(None, 1, 1))

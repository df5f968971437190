"""Issue 15's fault injection, the simulation's part (sitl/faults.py): telemetry, vehicle and target faults, each
with its written outcome shown by a flight (SITL and companion in one process, lockstep, the default mission; the
hold starts at about 34.3 s of simulated time, the faults at 35.3 s).

Written outcomes:
| fault                                        | outcome                                                              |
|----------------------------------------------|----------------------------------------------------------------------|
| telemetry NaN for 0.3 s in the hold          | abort (non_finite_telemetry): back off, return, land                 |
| telemetry frozen for 2 s in the hold         | abort (telemetry_frozen) after 0.25 s: back off, return, land        |
| position jumps 0.3 m in the hold             | abort (position_jump) at once: back off, return, land                |
| one motor at 85 %, the thrust sagging 1 %/s  | keep holding within 0.5 N (the autopilot's attitude loop and the     |
| for 4 s, the servo at a tenth of its speed   | companion's force loop take them up)                                 |
| the target turns 10 deg, a wet patch         | keep holding within 0.5 N                                            |
| (friction 0.05) for 3 s, in the hold         |                                                                      |
| the servo stuck stowed from the start        | no contact by the end of the approach: abort, return, land           |
| a frictionless surface from the approach on  | the tip slides off in the ramp: abort (contact_lost), the force      |
|                                              | dropped at once: return, land; never the body striking the target   |
|                                              | (it did before: the force was released over 1.5 s into nothing)      |
| the target retreats 0.3 m in the hold        | abort (contact_lost): test_rehearse.py                               |
| a ground station's LAND in the hold          | the autopilot lands the vehicle propped on its arm, the companion    |
| (autopilot_land), both flavours              | hands over (PX4: after the tip's slide abort), never a crash         |
| garbage, mutated, duplicated, reordered      | keep holding: test_link_faults.py                                    |
| frames on the link; 5 % lost both ways       |                                                                      |
| a 2 s link outage in the hold                | abort when the link is back: test_link_faults.py                     |
Each flight's log holds the fault (the SITL's truth rig says "SIM fault <kind> on/off"), the reaction (the safety
event, the phases) and control cycles with no gap beyond the fault's own."""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.log.reader import read_log
from companion.log.topics import CONTROL_CYCLE
from companion.mavlink.link import Frame
from companion.mavlink.telemetry import ATTITUDE, LOCAL_POSITION, Telemetry
from sitl.config import config_from_mapping
from sitl.faults import Fault, FaultInjector, faults_from_raw
from sitl.physics.presets import load_preset
from sitl.physics.world import World, WorldScenario

HOLD_FAULT_S = 35.3  # 1 s into the default mission's hold


# ---- the schedule and its parts ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"faults": {"kind": "telemetry_nan"}}, "expected a list"),
        ({"faults": [{"kind": "gremlin", "start_s": 1}]}, "faults[0].kind = 'gremlin'; allowed: telemetry_freeze"),
        ({"faults": [{"kind": "motor_weak", "motor": 5}]}, "faults[0]: Fault.motor = 5 is out of range"),
        ({"faults": [{"kind": "motor_weak", "tilt_deg": 5}]}, "key(s) tilt_deg not of motor_weak"),
        ({"faults": [{"kind": "telemetry_nan", "duration_s": 0}]}, "Fault.duration_s = 0"),
        ({"faults": [{"kind": "telemetry_nan", "start_s": -1}]}, "Fault.start_s = -1"),
        ({"faults": [{"kind": "position_jump", "offset_ned_m": [1, 2]}]}, "offset_ned_m"),
        ({"faults": ["telemetry_nan"]}, "faults[0] = 'telemetry_nan': expected a mapping"),
    ],
)
def test_bad_fault_entries_are_refused_naming_the_entry(raw: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError) as e:
        config_from_mapping(raw)
    assert message in str(e.value), str(e.value)


def test_a_fault_schedule_parses_with_each_kinds_keys() -> None:
    cfg = config_from_mapping(
        {"faults": [{"kind": "motor_weak", "start_s": 2, "motor": 3, "thrust_scale": 0.5}, {"kind": "servo_stuck"}]}
    )
    a, b = cfg.faults
    assert (a.kind, a.start_s, a.motor, a.thrust_scale, a.end_s) == ("motor_weak", 2, 3, 0.5, math.inf)
    assert b.kind == "servo_stuck" and b.start_s == 0.0
    assert faults_from_raw(None) == ()


def _world() -> World:
    return World(load_preset("x680"), WorldScenario(), seed=1)


def _attitude(t_ms: int, roll: float) -> Any:
    return mavlink.MAVLink_attitude_message(t_ms, roll, 0.1, 0.2, 0.01, 0.02, 0.03)


def _position(t_ms: int, x: float, vx: float = 0.0) -> Any:
    return mavlink.MAVLink_local_position_ned_message(t_ms, x, 1.0, -2.0, vx, 0.0, 0.0)


def test_telemetry_faults_change_the_companions_messages_only_in_their_window() -> None:
    faults = (
        Fault("telemetry_freeze", start_s=1.0, duration_s=1.0),
        Fault("telemetry_nan", start_s=3.0, duration_s=0.5),
        Fault("position_jump", start_s=5.0, offset_ned_m=(0.0, 0.3, 0.0)),
    )
    inj = FaultInjector(faults, _world())
    inj.world_step(0.5)
    assert not inj.telemetry_active and inj.message(_attitude(500, 0.1)).roll == pytest.approx(0.1)
    inj.world_step(1.0)
    assert [m.text for m in inj.announcements] == ["SIM fault telemetry_freeze on"]
    first = inj.message(_attitude(1000, 0.1))
    later = inj.message(_attitude(1500, 0.7))
    assert later.time_boot_ms == 1500 and later.roll == first.roll == pytest.approx(0.1)  # values held, stamp on
    inj.world_step(2.0)
    assert inj.announcements[-1].text == "SIM fault telemetry_freeze off"
    assert inj.message(_attitude(2000, 0.7)).roll == pytest.approx(0.7)
    inj.world_step(3.2)
    nan = inj.message(_position(3200, 4.0))
    assert math.isnan(nan.x) and math.isnan(nan.vz) and nan.time_boot_ms == 3200
    inj.world_step(6.0)
    msg = _position(6000, 4.0)
    jumped = inj.message(msg)
    assert (jumped.x, jumped.y, jumped.z) == pytest.approx((4.0, 1.3, -2.0)) and msg.y == 1.0  # a copy is changed
    assert inj.message(_attitude(6000, 0.2)).roll == pytest.approx(0.2)  # the jump is the position's only


def test_vehicle_and_target_faults_act_on_the_world_and_end_as_written() -> None:
    w = _world()
    base_rate, base_mu, n0 = w.servo.rate_limit_rad_s, w.target_friction, w.target_normal_ned
    faults = (
        Fault("motor_weak", start_s=1.0, duration_s=1.0, motor=2, thrust_scale=0.5),
        Fault("battery_sag", start_s=1.0, duration_s=2.0, thrust_loss_per_s=0.1),
        Fault("servo_slow", start_s=1.0, duration_s=1.0, rate_scale=0.25),
        Fault("friction_drop", start_s=1.0, duration_s=1.0, friction=0.05),
        Fault("target_tilt", start_s=1.0, tilt_deg=10.0, tilt_rate_deg_s=10.0),
        Fault("servo_stuck", start_s=1.0, duration_s=1.0),
    )
    inj = FaultInjector(faults, w)
    inj.world_step(1.0)
    assert w.servo.rate_limit_rad_s == pytest.approx(0.25 * base_rate) and w.target_friction == 0.05
    assert inj.servo_active and inj.servo_command(1.0) == w.servo.angle_rad
    inj.world_step(1.5)
    assert w.rotors._scales == pytest.approx((0.95, 0.5 * 0.95, 0.95, 0.95))
    turned = math.degrees(math.acos(sum(a * b for a, b in zip(w.target_normal_ned, n0, strict=True))))
    assert turned == pytest.approx(5.0, abs=1e-6)
    inj.world_step(2.0)
    assert w.servo.rate_limit_rad_s == base_rate and w.target_friction == base_mu and not inj.servo_active
    assert w.rotors._scales == pytest.approx((0.9, 0.9, 0.9, 0.9))  # the motor's fault over, the sag on
    inj.world_step(3.0)
    assert w.rotors._scales is None  # all healthy again: the rotors' own arithmetic, exactly
    turned = math.degrees(math.acos(sum(a * b for a, b in zip(w.target_normal_ned, n0, strict=True))))
    assert turned == pytest.approx(10.0, abs=1e-6)  # and it stays turned


def test_a_weakened_motor_gives_its_share_of_the_thrust() -> None:
    w = _world()
    w.rotors.set_thrust_scales((1.0, 0.5, 1.0, 1.0))
    for _ in range(200):
        w.rotors.update((1600.0, 1600.0, 1600.0, 1600.0))
    t = w.rotors.thrusts_n
    assert t[1] == pytest.approx(0.5 * t[0]) and t[0] == pytest.approx(t[2])
    with pytest.raises(ValueError, match="four shares"):
        w.rotors.set_thrust_scales((1.0, 1.2, 1.0, 1.0))


# ---- the companion's detectors --------------------------------------------------------------------------------


def _frame(msg: Any) -> Frame:
    raw = msg.pack(mavlink.MAVLink(None, 1, 1))
    return Frame(mavlink.MAVLink(None, 0, 0).parse_buffer(raw)[0], raw, 0.0, "rx")


def test_telemetry_measures_how_long_values_have_repeated_and_the_largest_position_step() -> None:
    tel = Telemetry()
    for k in range(5):
        tel.update(_frame(_attitude(1000 + 20 * k, 0.1 + 0.001 * k)))
    assert tel.frozen_s(ATTITUDE) == 0.0
    for k in range(5, 20):
        tel.update(_frame(_attitude(1000 + 20 * k, 0.2)))  # a hung estimator: the same values, stamps going on
    assert tel.frozen_s(ATTITUDE) == pytest.approx(0.28)
    tel.update(_frame(_attitude(1400, 0.3)))
    assert tel.frozen_s(ATTITUDE) == 0.0
    # positions carried on by their velocity (1 m/s): steps of float rounding; then one 0.3 m jump
    for k in range(5):
        tel.update(_frame(_position(1000 + 20 * k, 0.02 * k, 1.0)))
    assert tel.take_position_step_peak() < 1e-6
    tel.update(_frame(_position(1100, 0.1 + 0.3, 1.0)))
    assert tel.take_position_step_peak() == pytest.approx(0.3, abs=1e-6)
    assert tel.take_position_step_peak() == 0.0  # taken: reset
    tel.update(_frame(_position(2000, 5.0, 1.0)))  # after a gap longer than CLOCK_JUMP_S: not compared
    tel.update(_frame(_position(2020, 5.02, 1.0)))
    assert tel.take_position_step_peak() < 1e-6 and tel.latest(LOCAL_POSITION) is not None


# ---- flights: each fault's written outcome --------------------------------------------------------------------


def _cycle_times(run: Path) -> list[float]:
    """The vehicle times of the control cycles from the take-off on, or from a hover start's calibration (before it
    the link is coming up, or the pilot still has the vehicle)."""
    times, flying = [], False
    for r in read_log(run / "flight.mcap", [CONTROL_CYCLE]):
        flying = flying or r.payload["phase"] in ("takeoff", "calibrate")
        if flying:
            times.append(float(r.payload["t_vehicle_s"]))
    return times


def assert_log_complete(run: Path, s: dict[str, Any], kinds: list[str], gap_allowed_s: float = 0.0) -> None:
    """The log holds each fault's start (and end where it ended), is not truncated, and its control cycles have no
    gap beyond the fault's own (`gap_allowed_s`) plus a few periods."""
    texts = [e["text"] for e in s["sim_events"]]
    for kind in kinds:
        assert f"SIM fault {kind} on" in texts, texts
    assert s["log_truncated"] is False and s["crash"] is None, (s["log_truncated"], s["crash"])
    times = _cycle_times(run)
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert max(gaps) <= gap_allowed_s + 0.05, max(gaps)


def assert_abort_sequence(code: int, s: dict[str, Any], cause: str, in_phase: str = "hold") -> None:
    assert s["aborts"] and s["aborts"][0]["cause"] == cause, s["aborts"]
    phases = [p["phase"] for p in s["phase_log"]]
    assert phases[phases.index(in_phase) + 1] == "abort", phases
    # backed off, flown home and landed; or, blind longer than blind_handover_s of wall time (a frozen stream on a
    # busy host), handed to the autopilot's land mode where it is: a safe end either way
    assert phases[-3:] in (["return", "land", "done"], ["abort", "land", "done"]), phases
    assert s["passed"] is False and code == 1


@pytest.mark.parametrize(
    ("fault", "cause", "gap_s"),
    [
        (f"{{kind: telemetry_nan, start_s: {HOLD_FAULT_S}, duration_s: 0.3}}", "non_finite_telemetry", 0.3),
        (f"{{kind: telemetry_freeze, start_s: {HOLD_FAULT_S}, duration_s: 2.0}}", "telemetry_frozen", 0.0),
        (f"{{kind: position_jump, start_s: {HOLD_FAULT_S}, offset_ned_m: [0.0, 0.3, 0.0]}}", "position_jump", 0.0),
    ],
    ids=["nan", "frozen", "position-jump"],
)
def test_a_telemetry_fault_in_the_hold_ends_in_the_abort_sequence(
    tmp_path: Path, rehearse_helpers: Any, fault: str, cause: str, gap_s: float
) -> None:
    code, s = rehearse_helpers.rehearse(tmp_path, "--in-process", "--sitl-extra", f"{{faults: [{fault}]}}")
    assert_abort_sequence(code, s, cause)
    assert HOLD_FAULT_S - 0.05 <= s["aborts"][0]["t_s"] <= HOLD_FAULT_S + 0.35, s["aborts"]  # within its limit
    assert_log_complete(tmp_path / "run", s, [fault.split("kind: ")[1].split(",")[0]], gap_s)


def test_vehicle_faults_in_the_hold_are_held_through(tmp_path: Path, rehearse_helpers: Any) -> None:
    faults = (
        f"[{{kind: motor_weak, start_s: {HOLD_FAULT_S}, motor: 2, thrust_scale: 0.85}},"
        f" {{kind: battery_sag, start_s: {HOLD_FAULT_S}, duration_s: 4.0, thrust_loss_per_s: 0.01}},"
        " {kind: servo_slow, start_s: 0.0, rate_scale: 0.1}]"
    )
    code, s = rehearse_helpers.rehearse(tmp_path, "--in-process", "--sitl-extra", f"{{faults: {faults}}}")
    rehearse_helpers.assert_flight_met_limits(code, s)
    assert_log_complete(tmp_path / "run", s, ["motor_weak", "battery_sag", "servo_slow"])


def test_the_target_turning_and_a_wet_patch_in_the_hold_are_held_through(tmp_path: Path, rehearse_helpers: Any) -> None:
    faults = (
        f"[{{kind: target_tilt, start_s: {HOLD_FAULT_S}, tilt_deg: 10.0, tilt_rate_deg_s: 5.0}},"
        f" {{kind: friction_drop, start_s: {HOLD_FAULT_S}, duration_s: 3.0, friction: 0.05}}]"
    )
    code, s = rehearse_helpers.rehearse(tmp_path, "--in-process", "--sitl-extra", f"{{faults: {faults}}}")
    rehearse_helpers.assert_flight_met_limits(code, s)
    assert_log_complete(tmp_path / "run", s, ["target_tilt", "friction_drop"])


def test_a_servo_stuck_stowed_ends_in_the_no_contact_abort(tmp_path: Path, rehearse_helpers: Any) -> None:
    code, s = rehearse_helpers.rehearse(
        tmp_path, "--in-process", "--sitl-extra", "{faults: [{kind: servo_stuck, start_s: 0.0}]}"
    )
    assert [a["message"] for a in s["aborts"]] == [
        "abort in approach: no contact by the end of the approach: is the target where configured?"
    ]
    phases = [p["phase"] for p in s["phase_log"]]
    assert "contact" not in phases and phases[-3:] == ["return", "land", "done"] and code == 1
    assert_log_complete(tmp_path / "run", s, ["servo_stuck"])


def test_a_frictionless_surface_ends_in_the_contact_lost_abort_never_a_crash(
    tmp_path: Path, rehearse_helpers: Any
) -> None:
    """Below the operating range (friction >= 0.2; 0.05 still holds): with no friction at all the tip creeps down the
    slope from the first newtons and slides off in the ramp; contact is taken lost once the centre has moved 5 cm
    past the surface. Before, the abort went on pushing the force it had (released over 1.5 s) into nothing, and
    0.2 s later the body struck the target; now a lost contact drops the force at once."""
    code, s = rehearse_helpers.rehearse(
        tmp_path, "--in-process", "--sitl-extra", "{faults: [{kind: friction_drop, start_s: 30.0, friction: 0.0}]}"
    )
    assert_abort_sequence(code, s, "contact_lost", in_phase="ramp")
    assert_log_complete(tmp_path / "run", s, ["friction_drop"])


def test_a_force_out_of_the_vehicles_reach_ends_in_the_abort_never_a_crash(
    tmp_path: Path, rehearse_helpers: Any
) -> None:
    """Outside the operating range: 13.1 N on an 80.5 deg slope with the vehicle 18 % lighter than configured (the
    validator plans on the configured mass; the real one needs more tilt than the 40 deg limit gives). The ramp's
    command is cut by the tilt limit; before, the force trim wound up to its bound on the shortfall, kept the command
    there through the release, the vehicle pivoted about the tip past 45 deg and a rotor struck the target (a
    campaign run). Now the trim does not integrate a shortfall the limit cuts, and a command cut for 1 s without a
    break is the force_out_of_reach abort (written outcome): released, backed off, handed back; no crash."""
    code, s = rehearse_helpers.rehearse(
        tmp_path,
        "--in-process",
        "--start",
        "hover",
        "--slope-deg",
        "80.5",
        "--force-n",
        "13.1",
        "--mass-error",
        "-0.18",
        "--load-cell",
    )
    assert s["aborts"] and s["aborts"][0]["cause"] == "force_out_of_reach", s["aborts"]
    assert "cut by the tilt or the thrust limit for 1.000 s" in s["aborts"][0]["message"]
    phases = [p["phase"] for p in s["phase_log"]]
    assert phases[phases.index("ramp") + 1] == "abort" and phases[-1] == "pilot", phases
    assert s["crash"] is None and s["log_truncated"] is False and s["max_tilt_deg"] < 45.0
    assert code == 1 and s["exit_code"] == 3


@pytest.mark.parametrize(("flavor", "land_s"), [("ardupilot", 17.5), ("px4", 18.5)])
def test_a_ground_stations_land_mid_hold_lands_the_vehicle_propped_on_its_arm(
    tmp_path: Path, rehearse_helpers: Any, flavor: str, land_s: float
) -> None:
    """A ground station commands LAND half a second into the hold (`autopilot_land`): the autopilot takes the vehicle
    and lands it where it is, on the 30 deg target. PX4's mode change reaches the companion with its next 1 Hz
    HEARTBEAT, and its levelling slides the tip first: the tip's slide is an abort (its setpoints no longer taken).
    That abort stowed the arm at once, and the body came down onto the target (a suite run: "body hit the target",
    the vehicle never landed). Now the arm stays posed until the tip is clear of the surface (written outcome): the
    autopilot lands the vehicle propped on it and disarms; the companion hands over, never cuts thrust, ends."""
    faults = f"{{faults: [{{kind: autopilot_land, start_s: {land_s}}}]}}"
    code, s = rehearse_helpers.rehearse(
        tmp_path, "--in-process", "--start", "hover", "--flavor", flavor, "--sitl-extra", faults
    )
    assert code == 1  # handed over before the task's end: not a pass, a safe end
    phases = s["phase_log"]
    names = [p["phase"] for p in phases]
    after = names[names.index("hold") :]
    assert after in (["hold", "pilot", "done"], ["hold", "abort", "pilot", "done"]), names
    assert phases[-1]["why"] == "landed and disarmed by the autopilot / pilot", phases[-1]
    assert s["crash"] is None and s["log_truncated"] is False and s["exit_code"] == 3
    assert_log_complete(tmp_path / "run", s, ["autopilot_land"])

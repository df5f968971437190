"""Replay of the real ArduCopter capture's client side against our ArduPilot flavour; compares the wire.

The client's recorded messages (1/191) are handed to the flavour at their capture times while the World
steps at 1 kHz (`sitl.replay`); our vehicle flies the recorded SET_ATTITUDE_TARGETs open loop, so its
trajectory differs from the captured one: what is compared is the wire semantics (ACKs, texts, modes,
stream rates, parameters), never the altitude. Every remaining difference is listed in `DOCUMENTED_*`
below with its reason, and in the notes (`/tmp/notes/replay.md` for the lead).

Config: arming_settle_s 23.57 s (the capture's SYS_STATUS pre-arm health bit came at 23.47 s capture
time, i.e. 23.57 s after boot, between the refused arm at 11.94 s and the accepted one at 25.85 s);
position_source_delay_s 20.02 s (the capture's EKF origin, GPS_GLOBAL_ORIGIN time_usec 20021988).
Capture time = sim time - 0.1 s (the vehicle booted 0.1 s before the first frame).
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from sitl.autopilot.flavour import FlavourConfig
from sitl.config import SitlConfig
from sitl.physics.contact import TargetParams
from sitl.physics.world import WorldScenario
from sitl.replay import Capture, ReplayResult, TimedMessage, load_capture, replay

# one xdist worker runs this module's tests: the capture replayed once for the tests of this module
pytestmark = pytest.mark.xdist_group("reference-replay")

# the reference capture ships with the tests (a copy of the real ArduPilot flight; its notes beside it)
CAPTURE = Path(__file__).resolve().parent / "data" / "reference" / "ardupilot-guided-nogps.tlog"
ARMING_SETTLE_S = 23.57
POSITION_SOURCE_DELAY_S = 20.02
LAND_COMMAND_S = 94.519  # capture time of DO_SET_MODE 9
REPLAY_CAP_S = 300.0  # capture-clock limit for our (higher, so later) landing

# HEARTBEAT (base_mode, custom_mode, system_status) the capture shows and we do not: ArduPilot's LAND keeps
# the motors armed after land_complete until they have spooled down to ground idle (about MOT_SPOOL_TIME),
# and a HEARTBEAT fell in that gap; our flavour disarms on the tick land_complete is set.
DOCUMENTED_MISSING_HEARTBEATS = {(217, 9, 3)}
# STATUSTEXTs only one side sends
DOCUMENTED_CAPTURE_ONLY_TEXTS = {
    "Frame: QUAD/PLUS",  # the captured SITL was a "+" quad; our vehicle is an X (we send "Frame: QUAD/X")
    "EKF3 IMU0 MAG0 in-flight yaw alignment complete",  # EKF internals not emulated
    "EKF3 IMU1 MAG0 in-flight yaw alignment complete",
}
DOCUMENTED_OURS_ONLY_TEXTS = {"Frame: QUAD/X"}
# the 33 boot PARAM_VALUEs (calibration results, device ids) and those at the origin (MIS_TOTAL, BARO*)
CALIBRATION_PARAM_PREFIXES = ("ESC_", "RELAY", "COMPASS_", "CAM", "BARO", "INS_", "EK3_", "MIS_")
TRUTH_COMPONENT = 25  # FlavourConfig.ground_truth_component: the truth rig, absent on the real vehicle
TRUTH_TYPES = {"HEARTBEAT", "DEBUG_FLOAT_ARRAY"}


def text_of(msg: Any) -> str:
    raw = msg.text
    s = raw.decode("ascii", "replace") if isinstance(raw, bytes | bytearray) else str(raw)
    return s.rstrip("\x00")


def name_of(msg: Any) -> str:
    raw = msg.param_id
    s = raw.decode("ascii", "replace") if isinstance(raw, bytes | bytearray) else str(raw)
    return s.rstrip("\x00")


def hb_tuple(msg: Any) -> tuple[int, int, int]:
    return (msg.base_mode, msg.custom_mode, msg.system_status)


def hb_changes(msgs: list[TimedMessage]) -> list[tuple[float, tuple[int, int, int]]]:
    """(time, tuple) each time the HEARTBEAT tuple changes, starting with the first one."""
    out: list[tuple[float, tuple[int, int, int]]] = []
    for m in msgs:
        k = hb_tuple(m.msg)
        if not out or out[-1][1] != k:
            out.append((m.time_s, k))
    return out


def rate_hz(msgs: list[TimedMessage], t0: float, t1: float) -> float:
    return sum(1 for m in msgs if t0 <= m.time_s < t1) / (t1 - t0)


def first_after(msgs: list[TimedMessage], t: float, pred: Any = None) -> TimedMessage:
    for m in msgs:
        if m.time_s >= t and (pred is None or pred(m.msg)):
            return m
    raise LookupError(f"no message after {t} s")


def until(msgs: list[TimedMessage], t: float) -> list[TimedMessage]:
    return [m for m in msgs if m.time_s <= t]


def is_disarm_text(m: TimedMessage) -> bool:
    return m.type == "STATUSTEXT" and m.time_s > LAND_COMMAND_S and text_of(m.msg) == "Disarming motors"


@pytest.fixture(scope="module")
def capture() -> Capture:
    if not CAPTURE.is_file():
        pytest.fail(f"reference capture {CAPTURE} not present (it ships in tests/data/reference/)")
    return load_capture(CAPTURE)


@pytest.fixture(scope="module")
def ours(capture: Capture) -> ReplayResult:
    """The whole replay once (about 15 s wall): to the capture's end, then on until our LAND disarms."""
    cfg = SitlConfig(
        autopilot=FlavourConfig(arming_settle_s=ARMING_SETTLE_S, position_source_delay_s=POSITION_SOURCE_DELAY_S),
        # the captured vehicle flew in the open: no target for the open-loop trajectory to run into
        scenario=WorldScenario(target=TargetParams(enabled=False)),
    )
    return replay(capture, cfg, until_s=REPLAY_CAP_S, stop_when=is_disarm_text, stop_grace_s=2.0)


# ---- the loader itself --------------------------------------------------------------------------------------


def test_capture_split_matches_the_summary(capture: Capture) -> None:
    # the md: 18142 frames received, 2419 sent, 105.9 s
    assert (len(capture.vehicle), len(capture.client)) == (18142, 2419)
    assert capture.duration_s == pytest.approx(105.9, abs=0.05)
    kinds = Counter(m.type for m in capture.client)
    assert kinds == {"SET_ATTITUDE_TARGET": 2282, "HEARTBEAT": 107, "COMMAND_LONG": 19, "PARAM_REQUEST_READ": 9,
                     "PARAM_SET": 2}  # fmt: skip
    assert capture.client[0].time_s == 0.0 and capture.client[0].type == "HEARTBEAT"
    assert all(a.time_s <= b.time_s for a, b in itertools.pairwise(capture.vehicle))


def test_replay_delivers_every_client_message_within_one_tick(capture: Capture, ours: ReplayResult) -> None:
    assert len(ours.delivered) == len(capture.client)
    for sent, got in zip(capture.client, ours.delivered, strict=True):
        assert sent.msg is got.msg
        assert 0.0 <= got.time_s - sent.time_s <= 0.001 + 1e-9


# ---- COMMAND_ACK -----------------------------------------------------------------------------------------------


def test_every_command_long_gets_the_captured_ack_within_one_tick(capture: Capture, ours: ReplayResult) -> None:
    cmds = capture.of_type("COMMAND_LONG", client=True)
    assert len(cmds) == 19
    cap_acks, our_acks = capture.of_type("COMMAND_ACK"), ours.of_type("COMMAND_ACK")
    assert len(our_acks) == len(cap_acks) == 19
    results = []
    for c, ca, oa in zip(cmds, cap_acks, our_acks, strict=True):
        assert ca.msg.command == oa.msg.command == c.msg.command
        assert oa.msg.result == ca.msg.result, f"command {c.msg.command} at {c.time_s:.3f} s"
        assert (oa.msg.target_system, oa.msg.target_component) == (ca.msg.target_system, ca.msg.target_component)
        assert 0.0 <= ca.time_s - c.time_s < 0.007  # the real one: 1-6 ms
        assert 0.0 <= oa.time_s - c.time_s <= 0.001 + 1e-9  # ours: the tick it arrived in
        results.append((c.msg.command, oa.msg.result))
    # the md's list: refused arm 4, unknown command 3, everything else 0
    assert results.count((400, 4)) == 1 and results.count((31999, 3)) == 1
    assert sum(1 for _, r in results if r == 0) == 17


# ---- STATUSTEXT ------------------------------------------------------------------------------------------------


def test_refused_arm_text_and_arming_disarming_texts(capture: Capture, ours: ReplayResult) -> None:
    for log in (capture.of_type("STATUSTEXT"), ours.of_type("STATUSTEXT")):
        refused = [m for m in log if text_of(m.msg) == "Arm: Accels inconsistent"]
        assert len(refused) == 1 and refused[0].msg.severity == 2
        assert refused[0].time_s == pytest.approx(11.94, abs=0.01)
        arming = [m.time_s for m in log if text_of(m.msg) == "Arming motors"]
        assert arming == pytest.approx([25.85, 43.53], abs=0.01)
        disarming = [m for m in log if text_of(m.msg) == "Disarming motors"]
        assert len(disarming) == 2 and all(m.msg.severity == 6 for m in disarming)
        # auto-disarm on the ground 10 s (DISARM_DELAY) after the arm without setpoints
        assert disarming[0].time_s - arming[0] == pytest.approx(10.0, abs=0.01)
        assert disarming[1].time_s > LAND_COMMAND_S


def test_statustext_set_matches_except_documented(capture: Capture, ours: ReplayResult) -> None:
    cap = Counter(text_of(m.msg) for m in capture.of_type("STATUSTEXT") if not text_of(m.msg).startswith("SIM "))
    our = Counter(text_of(m.msg) for m in ours.of_type("STATUSTEXT"))
    for t in DOCUMENTED_CAPTURE_ONLY_TEXTS:
        del cap[t]
    for t in DOCUMENTED_OURS_ONLY_TEXTS:
        del our[t]
    assert our == cap
    # and the boot banner comes at the capture's times (within 10 ms)
    boot_cap = [(m.time_s, text_of(m.msg)) for m in capture.of_type("STATUSTEXT") if m.time_s < 10.0]
    boot_our = [(m.time_s, text_of(m.msg)) for m in ours.of_type("STATUSTEXT") if m.time_s < 10.0]
    assert [t for _, t in boot_our] == [t for _, t in boot_cap] and len(boot_cap) == 16
    assert [t for t, _ in boot_our] == pytest.approx([t for t, _ in boot_cap], abs=0.01)


# ---- HEARTBEAT -------------------------------------------------------------------------------------------------


def test_heartbeat_state_sequence_matches(capture: Capture, ours: ReplayResult) -> None:
    cap = hb_changes(capture.of_type("HEARTBEAT"))
    our = hb_changes(ours.of_type("HEARTBEAT"))
    assert [k for _, k in cap] == [
        (89, 0, 1), (81, 0, 3), (81, 20, 3), (89, 20, 3), (217, 20, 3), (89, 20, 3), (217, 20, 3),
        (209, 20, 3), (209, 20, 4), (217, 9, 4), (217, 9, 3), (89, 9, 3),
    ]  # fmt: skip
    expected = [(t, k) for t, k in cap if k not in DOCUMENTED_MISSING_HEARTBEATS]
    assert [k for _, k in our] == [k for _, k in expected]
    assert {k for _, k in our} == {k for _, k in cap} - DOCUMENTED_MISSING_HEARTBEATS
    for (tc, k), (to, _) in zip(expected, our, strict=True):
        if tc <= LAND_COMMAND_S + 0.1:  # until LAND; after it our (higher) vehicle lands later
            assert to == pytest.approx(tc, abs=1.5), f"HEARTBEAT {k}"
    # both send at 1 Hz (+ the extra one with each mode change's ACK)
    for log in (until(capture.of_type("HEARTBEAT"), 105.0), until(ours.of_type("HEARTBEAT"), 105.0)):
        assert len(log) == pytest.approx(105 + 2, abs=2)
        assert (log[0].msg.type, log[0].msg.autopilot) == (2, 3)


def test_mode_change_sends_the_extra_heartbeat_with_the_ack(capture: Capture, ours: ReplayResult) -> None:
    for log, hbs in ((capture.of_type("COMMAND_ACK"), capture.of_type("HEARTBEAT")),
                     (ours.of_type("COMMAND_ACK"), ours.of_type("HEARTBEAT"))):  # fmt: skip
        for ack in (a for a in log if a.msg.command == 176):
            hb = first_after(hbs, ack.time_s - 0.002)
            assert hb.time_s - ack.time_s < 0.002
        mode_acks = [a.time_s for a in log if a.msg.command == 176]
        guided = first_after(hbs, mode_acks[0] - 0.002)
        assert hb_tuple(guided.msg) == (81, 20, 3)  # sent before GUIDED_NOGPS's first loop has set bit 8
        land = first_after(hbs, LAND_COMMAND_S)
        assert hb_tuple(land.msg) == (217, 9, 4) and land.time_s - LAND_COMMAND_S < 0.005


# ---- which messages --------------------------------------------------------------------------------------------


def test_message_types_sent_match(capture: Capture, ours: ReplayResult) -> None:
    cap_types = {m.type for m in capture.vehicle}
    our_types = {m.type for m in ours.sent if m.component == 1}
    assert our_types == cap_types
    assert {m.component for m in ours.sent} == {1, TRUTH_COMPONENT}  # no load cell fitted
    assert {m.type for m in ours.sent if m.component == TRUTH_COMPONENT} == TRUTH_TYPES
    # unrequested one-offs, counted over the capture's span
    end = capture.duration_s
    for t in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN", "AUTOPILOT_VERSION", "TIMESYNC", "COMMAND_ACK"):
        assert len(until(ours.of_type(t), end)) == len(capture.of_type(t)), t
    origin_c, origin_o = capture.of_type("GPS_GLOBAL_ORIGIN"), ours.of_type("GPS_GLOBAL_ORIGIN")
    for c, o in zip(origin_c, origin_o, strict=True):  # at the origin and at each arming
        assert o.time_s == pytest.approx(c.time_s, abs=0.01)
        assert (o.msg.latitude, o.msg.longitude, o.msg.altitude) == (c.msg.latitude, c.msg.longitude, c.msg.altitude)
        assert o.msg.time_usec == pytest.approx(c.msg.time_usec, abs=2e4)  # time since boot, both


def test_no_streams_until_requested(capture: Capture, ours: ReplayResult) -> None:
    # before the first SET_MESSAGE_INTERVAL (10.92 s) only HEARTBEAT, STATUSTEXT, PARAM_VALUE, TIMESYNC
    cap = {m.type for m in capture.vehicle if m.time_s < 10.9}
    our = {m.type for m in ours.sent if m.component == 1 and m.time_s < 10.9}
    assert cap == {"HEARTBEAT", "STATUSTEXT", "PARAM_VALUE", "TIMESYNC"}
    assert our == cap - {"PARAM_VALUE"}  # the 33 calibration PARAM_VALUEs at boot are not emulated


# ---- stream rates ----------------------------------------------------------------------------------------------

# (message, window start, window end, nominal Hz): windows begin after the request (+ the capture's ~1 s start
# delay) and end before the next change; LOCAL_POSITION_NED once the capture's EKF used a position (41.5 s)
STREAM_WINDOWS = (
    ("ATTITUDE", 14.5, 105.0, 100.0),
    ("ATTITUDE_QUATERNION", 14.5, 23.9, 100.0),
    ("ATTITUDE_QUATERNION", 25.5, 105.0, 10.0),
    ("LOCAL_POSITION_NED", 43.0, 105.0, 50.0),
    ("SERVO_OUTPUT_RAW", 14.5, 105.0, 10.0),
    ("SYS_STATUS", 14.5, 105.0, 2.0),
    ("VFR_HUD", 25.5, 105.0, 5.0),
    ("ATTITUDE_TARGET", 25.5, 105.0, 25.0),
    ("EKF_STATUS_REPORT", 12.5, 105.0, 1.0),
)


@pytest.mark.parametrize(("mtype", "t0", "t1", "nominal_hz"), STREAM_WINDOWS)
def test_stream_rates_match_capture(
    capture: Capture, ours: ReplayResult, mtype: str, t0: float, t1: float, nominal_hz: float
) -> None:
    cap = rate_hz(capture.of_type(mtype), t0, t1)
    our = rate_hz(ours.of_type(mtype), t0, t1)
    assert cap == pytest.approx(nominal_hz, rel=0.02)  # the md's measured rates
    assert our == pytest.approx(cap, rel=0.10)


def test_streams_start_after_set_message_interval(capture: Capture, ours: ReplayResult) -> None:
    # ours starts a requested stream at once; the real one took 0.96-0.98 s here (a 1 Hz stream already ran)
    for mtype in ("ATTITUDE", "ATTITUDE_QUATERNION", "SERVO_OUTPUT_RAW", "SYS_STATUS"):
        c, o = capture.of_type(mtype)[0].time_s, ours.of_type(mtype)[0].time_s
        assert 12.94 <= o <= 12.97 and 13.9 <= c <= 13.95, mtype
    # LOCAL_POSITION_NED waits for a position estimate in both; ours has one from the origin (20.02 s boot)
    assert capture.of_type("LOCAL_POSITION_NED")[0].time_s == pytest.approx(41.53, abs=0.01)
    origin_s = ours.of_type("GPS_GLOBAL_ORIGIN")[0].time_s
    assert origin_s == pytest.approx(POSITION_SOURCE_DELAY_S - ours.boot_offset_s, abs=0.002)
    assert 0.0 <= ours.of_type("LOCAL_POSITION_NED")[0].time_s - origin_s < 0.020  # the next 50 Hz slot


# (enabled, health) SYS_STATUS sensor bitmask changes: capture value -> (ours instead, why)
SYS_AHRS, SYS_XY, SYS_Z = 0x00200000, 0x4000, 0x2000
DOCUMENTED_SYS_STATUS = {
    # the capture's AHRS bit came 2.5 s after its EKF origin (22.47 s); ours comes with the origin (19.97 s)
    22.47: "AHRS with the origin",
    # the capture's XY+Z position-control bits came on as soon as the |q| = 2 setpoints arrived (86.97 s) and
    # stayed until valid ones resumed; ours: only the altitude-hold bit, once GUID_TIMEOUT has run out (89.97 s)
    86.97: "Z bit at the timeout",
}


def _sys_changes(log: list[TimedMessage], end_s: float) -> list[tuple[float, tuple[int, int]]]:
    out: list[tuple[float, tuple[int, int]]] = []
    for m in until(log, end_s):
        k = (m.msg.onboard_control_sensors_enabled, m.msg.onboard_control_sensors_health)
        if not out or out[-1][1] != k:
            out.append((m.time_s, k))
    return out


def test_sys_status_sensor_bits_follow_the_capture(capture: Capture, ours: ReplayResult) -> None:
    cap = _sys_changes(capture.of_type("SYS_STATUS"), 105.0)
    our = _sys_changes(ours.of_type("SYS_STATUS"), 105.0)
    assert all(m.msg.onboard_control_sensors_present == 0x5371FC2F for m in ours.of_type("SYS_STATUS"))
    assert len(cap) == len(our) == 9
    assert cap[0][1] == our[0][1]  # the first SYS_STATUS (ours: at the request, theirs: 0.96 s later)
    for (tc, kc), (to, ko) in zip(cap[1:], our[1:], strict=True):
        why = next((w for t, w in DOCUMENTED_SYS_STATUS.items() if abs(t - tc) < 0.05), None)
        if why is None:
            assert ko == kc and to == pytest.approx(tc, abs=0.6), f"SYS_STATUS change at {tc:.2f} s"
        elif why == "AHRS with the origin":
            assert ko == kc and kc[0] & SYS_AHRS and to == pytest.approx(POSITION_SOURCE_DELAY_S - 0.1, abs=0.5)
        else:
            assert kc[0] & (SYS_XY | SYS_Z) == SYS_XY | SYS_Z
            assert ko[0] == kc[0] & ~SYS_XY and to - tc == pytest.approx(3.0, abs=0.6)
    # the pre-arm-check health bit at the arming settle time (the capture: 23.47 s)
    prearm = first_after(ours.of_type("SYS_STATUS"), 0.0, lambda msg: msg.onboard_control_sensors_health & 1 << 28)
    assert 0.0 <= prearm.time_s - (ARMING_SETTLE_S - 0.1) < 0.5


def test_ekf_status_flags(capture: Capture, ours: ReplayResult) -> None:
    for log, using_position_s in ((capture, 41.92), (ours, POSITION_SOURCE_DELAY_S - 0.1)):
        flags = [(m.time_s, m.msg.flags) for m in log.of_type("EKF_STATUS_REPORT")]
        assert {f for t, f in flags if t < using_position_s - 0.01} == {0x00A7}  # attitude, vel, vert pos
        assert {f for t, f in flags if t > using_position_s + 1.01} == {0x033F}  # + horizontal position


# ---- parameters -----------------------------------------------------------------------------------------------


def test_param_answers_match(capture: Capture, ours: ReplayResult) -> None:
    reqs = [m for m in capture.client if m.type in ("PARAM_REQUEST_READ", "PARAM_SET")]
    assert len(reqs) == 11
    cap_pv, our_pv = capture.of_type("PARAM_VALUE"), ours.of_type("PARAM_VALUE")
    seen = []
    for r in reqs:
        name = name_of(r.msg)
        c = first_after(cap_pv, r.time_s, lambda msg, n=name: name_of(msg) == n)
        o = first_after(our_pv, r.time_s, lambda msg, n=name: name_of(msg) == n)
        assert o.time_s - r.time_s <= 0.001 + 1e-9  # ours: the same tick; theirs: 5-100 ms
        assert math.isclose(o.msg.param_value, c.msg.param_value, rel_tol=1e-6, abs_tol=1e-9), name
        assert (o.msg.param_type, o.msg.param_index) == (c.msg.param_type, c.msg.param_index), name
        seen.append((r.type, name, c.msg.param_value, c.msg.param_type))
    # the type-9 quirk: setting SERVO9_FUNCTION to its unchanged default answers as a float
    assert ("PARAM_SET", "SERVO9_FUNCTION", 0.0, 9) in seen and ("PARAM_SET", "GUID_OPTIONS", 8.0, 6) in seen
    assert ("PARAM_REQUEST_READ", "SERVO9_FUNCTION", 0.0, 4) in seen


def test_unrequested_param_values(capture: Capture, ours: ReplayResult) -> None:
    cap = [m for m in capture.of_type("PARAM_VALUE") if not name_of(m.msg).startswith(CALIBRATION_PARAM_PREFIXES)]
    our = ours.of_type("PARAM_VALUE")
    # MOT_THST_HOVER follows every "Disarming motors" at once, in both
    for log, texts in ((cap, capture.of_type("STATUSTEXT")), (our, ours.of_type("STATUSTEXT"))):
        disarms = [m.time_s for m in texts if text_of(m.msg) == "Disarming motors"]
        hover = [m for m in log if name_of(m.msg) == "MOT_THST_HOVER" and m.time_s > 25.0]
        assert [m.time_s for m in hover] == pytest.approx(disarms, abs=0.002)
        assert all(m.msg.param_type == 9 and m.msg.param_value == pytest.approx(0.39) for m in hover)
    # STAT_RUNTIME about every 30 s (the real one: 30.3, 61.4, 92.4 s), integer type 6, value = seconds
    for log in (until(cap, 95.0), until(our, 95.0)):
        runtime = [m for m in log if name_of(m.msg) == "STAT_RUNTIME"]
        assert len(runtime) == 3 and all(m.msg.param_type == 6 for m in runtime)
        assert all(abs(m.msg.param_value - m.time_s) < 1.0 for m in runtime)
    # nothing else: the calibration ones are documented as not emulated
    assert len([m for m in capture.of_type("PARAM_VALUE") if m.time_s < 3.5]) == 33
    assert {name_of(m.msg) for m in cap} == {name_of(m.msg) for m in our}


# ---- the ignored non-unit quaternion -----------------------------------------------------------------------------


def _bad_q_window(capture: Capture) -> tuple[TimedMessage, TimedMessage, TimedMessage]:
    sats = capture.of_type("SET_ATTITUDE_TARGET", client=True)
    bad = [i for i, m in enumerate(sats) if abs(math.sqrt(sum(c * c for c in m.msg.q)) - 1.0) > 1e-3]
    assert bad == list(range(bad[0], bad[-1] + 1))  # one contiguous window
    return sats[bad[0] - 1], sats[bad[0]], sats[bad[-1]]


def _fallback_start(log: list[TimedMessage], last_valid: TimedMessage) -> float:
    """First ATTITUDE_TARGET whose thrust leaves the last valid setpoint's (the altitude hold took over)."""
    thrust = last_valid.msg.thrust
    at = first_after(log, last_valid.time_s + 0.1, lambda msg: abs(msg.thrust - thrust) > 1e-3)
    return at.time_s - last_valid.time_s


def test_non_unit_quaternion_silently_ignored_and_timeout_runs_on(capture: Capture, ours: ReplayResult) -> None:
    last_valid, first_bad, last_bad = _bad_q_window(capture)
    assert first_bad.time_s == pytest.approx(86.5, abs=0.05) and last_bad.time_s - first_bad.time_s > 3.9
    t0, t1 = first_bad.time_s, last_bad.time_s + 0.05
    for sent in (capture.vehicle, ours.sent):
        inside = {m.type for m in sent if t0 <= m.time_s <= t1 and m.component == 1}
        assert "COMMAND_ACK" not in inside and "STATUSTEXT" not in inside
        targets = [m for m in sent if m.type == "ATTITUDE_TARGET" and t0 <= m.time_s <= t1]
        # the pitch -10 deg in the bad quaternion never reaches the target (the last valid one is level)
        assert max(abs(2.0 * m.msg.q[2]) for m in targets) < math.radians(0.1)
        hbs = [hb_tuple(m.msg) for m in sent if m.type == "HEARTBEAT" and m.component == 1 and t0 <= m.time_s <= t1]
        assert set(hbs) == {(209, 20, 4)}  # no mode change, still under attitude control
    # the timeout fallback starts GUID_TIMEOUT = 3.0 s after the last valid setpoint in both
    assert _fallback_start(capture.of_type("ATTITUDE_TARGET"), last_valid) == pytest.approx(3.0, abs=0.1)
    assert _fallback_start(ours.of_type("ATTITUDE_TARGET"), last_valid) == pytest.approx(3.0, abs=0.1)


def test_setpoint_gap_timeout_levels_the_target(capture: Capture, ours: ReplayResult) -> None:
    # step 7: the last setpoint before the 5 s gap is roll +5 deg; at GUID_TIMEOUT the target levels
    sats = capture.of_type("SET_ATTITUDE_TARGET", client=True)
    gaps = [(a, b) for a, b in itertools.pairwise(sats) if b.time_s - a.time_s > 4.0]
    assert len(gaps) == 1
    last = gaps[0][0]
    assert last.time_s == pytest.approx(72.5, abs=0.1)

    def roll_deg(msg: Any) -> float:
        w, x, y, z = msg.q
        return math.degrees(math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)))

    assert roll_deg(last.msg) == pytest.approx(5.0, abs=0.01)
    for log in (capture.of_type("ATTITUDE_TARGET"), ours.of_type("ATTITUDE_TARGET")):
        before = [m for m in log if last.time_s + 0.5 < m.time_s < last.time_s + 2.9]
        assert all(roll_deg(m.msg) == pytest.approx(5.0, abs=0.05) for m in before)  # held
        levelled = first_after(log, last.time_s, lambda msg: roll_deg(msg) < 1.0)
        assert 3.0 <= levelled.time_s - last.time_s <= 3.5  # the real one: < 1 deg by +3.26 s


# ---- LAND -------------------------------------------------------------------------------------------------------


def _touchdown_s(log: list[TimedMessage], after_s: float) -> float:
    """First LOCAL_POSITION_NED after `after_s` back at the pre-takeoff height (+5 cm)."""
    ground = log[0].msg.z
    return first_after(log, after_s, lambda msg: msg.z > ground - 0.05).time_s


def test_land_sequence(capture: Capture, ours: ReplayResult) -> None:
    for sent_all, acks, hbs, lpn, texts in (
        (capture.vehicle, capture.of_type("COMMAND_ACK"), capture.of_type("HEARTBEAT"),
         capture.of_type("LOCAL_POSITION_NED"), capture.of_type("STATUSTEXT")),
        (ours.sent, ours.of_type("COMMAND_ACK"), ours.of_type("HEARTBEAT"),
         ours.of_type("LOCAL_POSITION_NED"), ours.of_type("STATUSTEXT")),
    ):  # fmt: skip
        ack = first_after(acks, LAND_COMMAND_S)
        assert (ack.msg.command, ack.msg.result) == (176, 0)
        touchdown = _touchdown_s(lpn, LAND_COMMAND_S)
        # descent: LAND_SPEED 0.5 m/s over the last 2 m (below LAND_ALT_LOW in both)
        last_2m = [m for m in lpn if touchdown - 4.0 <= m.time_s <= touchdown - 0.5]
        assert sum(m.msg.vz for m in last_2m) / len(last_2m) == pytest.approx(0.5, abs=0.05)
        disarm = first_after(texts, LAND_COMMAND_S, lambda msg: text_of(msg) == "Disarming motors")
        assert 0.5 < disarm.time_s - touchdown < 3.0  # the real one: 2.1 s (land detector + spool down)
        after = [hb_tuple(m.msg) for m in hbs if m.time_s > LAND_COMMAND_S]
        assert after[0] == (217, 9, 4) and after[-1] == (89, 9, 3)
        assert first_after(hbs, disarm.time_s).msg.base_mode == 89
        # no other mode, and nothing disarmed before the touchdown
        assert {k[1] for k in after} == {9}
        assert all(k[0] == 217 for k, m in zip(after, [m for m in hbs if m.time_s > LAND_COMMAND_S], strict=True)
                   if m.time_s < touchdown)  # fmt: skip
        del sent_all


# ---- the spool-up and the arm servo ---------------------------------------------------------------------------


def test_motors_wait_two_seconds_after_arming_then_spool(capture: Capture, ours: ReplayResult) -> None:
    for log in (capture.of_type("SERVO_OUTPUT_RAW"), ours.of_type("SERVO_OUTPUT_RAW")):
        idle = [m for m in log if 43.6 < m.time_s < 45.5]
        assert idle and all(m.msg.servo1_raw == 1000 for m in idle)
        spinning = first_after(log, 43.53, lambda msg: msg.servo1_raw > 1000)
        assert spinning.time_s - 43.53 == pytest.approx(2.0, abs=0.15)


def test_do_set_servo_visible_in_servo_output_raw(capture: Capture, ours: ReplayResult) -> None:
    for log in (capture.of_type("SERVO_OUTPUT_RAW"), ours.of_type("SERVO_OUTPUT_RAW")):
        assert all(m.msg.servo9_raw == 0 for m in log if m.time_s < 81.49)
        up = first_after(log, 81.494, lambda msg: msg.servo9_raw == 1900)
        down = first_after(log, 83.501, lambda msg: msg.servo9_raw == 1100)
        assert up.time_s - 81.494 < 0.11 and down.time_s - 83.501 < 0.11  # the next 10 Hz sample

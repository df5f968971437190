"""Issue 15, fault injection on the link: the faults are real bytes on their way, drawn from the seed; the companion
takes a duplicated or overtaken sample as no news (telemetry and the hover calibration); and a flight whose telemetry
is fuzzed (garbage and mutated frames, duplicates, reordering) keeps its loop on rate and holds the force."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.control.thrust_model import HoverCalibrationParams, HoverCalibrator, ThrustModel, ThrustModelParams
from companion.mavlink.link import Frame
from companion.mavlink.telemetry import ATTITUDE, CLOCK_RESET_SAMPLES, Telemetry
from sitl.config import config_from_mapping
from sitl.linkfaults import FaultyTransport, LinkFaultParams


class Recorder:
    """A Transport that keeps what is sent on it and hands `feed` to whoever started it."""

    name = "recorder"

    def __init__(self) -> None:
        self.sent: list[bytes] = []
        self.receive: Any = None

    def start(self, receive: Any) -> None:
        self.receive = receive

    def send(self, data: bytes) -> bool:
        self.sent.append(data)
        return True

    def feed(self, data: bytes) -> None:
        self.receive(data, ("peer",))

    def close(self) -> None:
        pass


def frames(n: int) -> list[bytes]:
    return [bytes([0xFD, 9, 0, 0, i % 256, 1, 1, 30, 0, 0]) + bytes(range(11)) for i in range(n)]


def run_faults(params: LinkFaultParams, seed: int = 3, n: int = 4000, t_s: float = 0.0) -> tuple[Any, list, list]:
    inner = Recorder()
    ft = FaultyTransport(inner, params, seed, lambda: t_s)
    up: list[bytes] = []
    ft.start(lambda d, _src: up.append(d))
    for f in frames(n):
        ft.send(f)
        inner.feed(f)
    return ft, inner.sent, up


def test_each_fault_hits_its_share_of_the_datagrams_and_the_same_seed_draws_the_same_faults() -> None:
    p = LinkFaultParams(loss=0.1, duplicate=0.1, reorder=0.1, corrupt=0.1, garbage=0.5, mutate=0.5)
    ft, down, up = run_faults(p)
    n = 4000
    for c in (ft.down.counts, ft.up.counts):
        for share, count in ((0.1, c.lost), (0.1 * 0.9, c.corrupted), (0.5, c.garbage), (0.5, c.mutated)):
            assert abs(count / n - share) < 0.03, (share, count, c)
        assert c.reordered > 0.05 * n and c.duplicated > 0.05 * n, c
    c = ft.down.counts
    delivered = c.passed + c.duplicated + c.reordered + c.garbage + c.mutated
    assert delivered - 1 <= len(down) <= delivered  # (the last one may still be held back)
    sent = set(frames(n))
    order = [d[4] for d in down if d in sent]  # reordered: a datagram delivered after the one behind it
    assert any(b < a for a, b in itertools.pairwise(order))
    # the same seed: the same bytes both ways; another seed: other faults
    _, down2, up2 = run_faults(p)
    assert down2 == down and up2 == up
    _, down3, _ = run_faults(p, seed=4)
    assert down3 != down


def test_a_direction_and_an_outage_are_honoured() -> None:
    ft, down, up = run_faults(LinkFaultParams(loss=0.3, direction="to_companion"), n=500)
    assert ft.up.counts.lost == 0 and len(up) == 500 and ft.down.counts.lost > 100
    ft, down, up = run_faults(LinkFaultParams(garbage=1.0, direction="to_sitl"), n=500)
    assert len(down) == 500 and len(up) == 1000
    outage = LinkFaultParams(outage_start_s=10.0, outage_s=2.0)
    assert outage.active and outage.in_outage(10.0) and outage.in_outage(11.99) and not outage.in_outage(12.0)
    ft, down, up = run_faults(outage, n=50, t_s=11.0)
    assert down == [] and up == [] and ft.down.counts.outage == 50
    _, down, _ = run_faults(outage, n=50, t_s=12.5)
    assert len(down) == 50


def test_telemetry_back_after_a_gap_says_how_long_it_was_gone() -> None:
    """In lockstep nothing ages while nothing arrives: the first sample after an outage carries the gap it closed
    (the supervisor takes it as the stream's age: stale for that long), while its own age is that of a current one."""
    tel = Telemetry()
    for k in range(3):
        tel.update(attitude_frame(1000 + 10 * k, 0.1))
    assert tel.age_s(ATTITUDE, 0.0).gap_s == pytest.approx(0.01)  # a sample closes its period's gap
    tel.update(attitude_frame(3020, 0.1))  # 2 s later: waits for the next to confirm it (CLOCK_JUMP_S)
    tel.update(attitude_frame(3030, 0.1))
    age = tel.age_s(ATTITUDE, 0.0)
    assert age.gap_s == pytest.approx(2.01) and age.vehicle_s == pytest.approx(0.0)
    tel.update(attitude_frame(3040, 0.1))
    assert tel.age_s(ATTITUDE, 0.0).gap_s == pytest.approx(0.01)


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"loss": 0.9}, "loss = 0.9 is out of range"),
        ({"direction": "sideways"}, "direction = 'sideways'; allowed: both, to_companion, to_sitl"),
        ({"outage_start_s": -1}, "outage_start_s = -1"),
        ({"losss": 0.1}, "losss"),
    ],
)
def test_bad_link_fault_settings_are_refused(raw: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=None) as e:
        config_from_mapping({"link_faults": raw})
    assert message in str(e.value), str(e.value)


def test_uam_sitl_refuses_link_faults_it_could_not_apply(tmp_path: Path) -> None:
    import subprocess
    import sys

    cfg = tmp_path / "sitl.yaml"
    cfg.write_text("link_faults: {loss: 0.1}\n")
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "sitl", "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "link_faults apply to the in-process transport only" in out.stderr, out.stderr


# ---- the companion takes a duplicate or an overtaken sample as no news -----------------------------------------


def attitude_frame(t_ms: int, roll: float, received_s: float | None = None) -> Frame:
    """An ATTITUDE from the flight controller (1/1), packed and decoded by pymavlink as the link delivers it,
    received at `received_s` (default: its stamp)."""
    raw = mavlink.MAVLink_attitude_message(t_ms, roll, 0.0, 0.0, 0.0, 0.0, 0.0).pack(mavlink.MAVLink(None, 1, 1))
    t = t_ms * 1e-3 if received_s is None else received_s
    return Frame(mavlink.MAVLink(None, 0, 0).parse_buffer(raw)[0], raw, t, "rx")


def test_lateness_is_how_much_later_than_the_on_time_samples_one_arrives() -> None:
    """A steady latency and a clock offset cancel out; a latency spike shows as its size and ends with it; a host
    that paused the companion hands it a backlog late only at its start; a reboot starts the window again."""
    tel = Telemetry()
    offset = 123.4  # the companion's clock against the autopilot's
    for k in range(500):  # 10 s at 50 Hz, 30-50 ms late (30 ms and up to 20 ms of jitter)
        tel.update(attitude_frame(1000 + 20 * k, 0.1, 1.0 + 0.02 * k + offset + 0.03 + 0.02 * ((k * 7) % 10) / 10))
        assert tel.late_s <= 0.02 + 1e-9
    lates = []
    for k in range(500, 550):  # 0.3 s more for 1 s
        tel.update(attitude_frame(1000 + 20 * k, 0.1, 1.0 + 0.02 * k + offset + 0.33))
        lates.append(tel.late_s)
    assert min(lates) >= 0.28 and max(lates) <= 0.31
    tel.update(attitude_frame(1000 + 20 * 550, 0.1, 1.0 + 0.02 * 550 + offset + 0.03))
    assert tel.late_s <= 0.02 + 1e-9  # over: on time again
    # the companion paused 0.4 s: ten samples handed over at once, the newest on time
    t_resume = 1.0 + 0.02 * 570 + offset + 0.03
    for k in range(551, 571):
        tel.update(attitude_frame(1000 + 20 * k, 0.1, t_resume))
    assert tel.late_s <= 0.02 + 1e-9
    # a reboot: the autopilot's clock starts again near 0, the offsets jump by its old time: not late
    for k in range(CLOCK_RESET_SAMPLES + 5):
        tel.update(attitude_frame(100 + 20 * k, 0.1, t_resume + 0.02 * (k + 1)))
    assert tel.late_s <= 0.02 + 1e-9


def test_telemetry_keeps_the_newest_sample_whatever_order_frames_arrive_in() -> None:
    tel = Telemetry()
    assert tel.update(attitude_frame(1000, 0.1)) == ATTITUDE
    assert tel.update(attitude_frame(1020, 0.2)) == ATTITUDE
    assert tel.update(attitude_frame(1010, 0.15)) is None  # overtaken on the way: no news, the state kept
    assert tel.update(attitude_frame(1020, 0.2)) is None  # a duplicate: no news
    latest = tel.latest(ATTITUDE)
    assert latest is not None and latest.value.roll_rad == pytest.approx(0.2) and latest.t_vehicle_s == 1.02
    assert tel.out_of_order[ATTITUDE] == 2
    # one frame stamped 3 s ahead (corrupted, or forged on an unsigned link) is not taken: it neither holds the
    # genuine stream back nor moves the vehicle time (which would make every other kind look stale)
    assert tel.update(attitude_frame(4020, 9.9)) is None
    assert tel.clock_jumps[ATTITUDE] == 1 and tel.vehicle_time_s == pytest.approx(1.02)
    assert tel.update(attitude_frame(1040, 0.3)) == ATTITUDE
    assert tel.latest(ATTITUDE).value.roll_rad == pytest.approx(0.3) and tel.vehicle_time_s == pytest.approx(1.04)
    # the stream resuming after a 2 s gap: the first sample waits, the next confirms it
    assert tel.update(attitude_frame(3040, 0.4)) is None
    assert tel.update(attitude_frame(3060, 0.5)) == ATTITUDE
    assert tel.latest(ATTITUDE).value.roll_rad == pytest.approx(0.5) and tel.vehicle_time_s == pytest.approx(3.06)
    # the autopilot's clock restarting (a reboot): CLOCK_RESET_SAMPLES successive samples behind are the new time
    for k in range(CLOCK_RESET_SAMPLES - 1):
        assert tel.update(attitude_frame(100 + 20 * k, 0.6)) is None
    assert tel.update(attitude_frame(100 + 20 * (CLOCK_RESET_SAMPLES - 1), 0.7)) == ATTITUDE
    assert tel.latest(ATTITUDE).value.roll_rad == pytest.approx(0.7)
    assert tel.vehicle_time_s == pytest.approx(0.1 + 0.02 * (CLOCK_RESET_SAMPLES - 1))


def test_a_repeated_or_older_sample_does_not_restart_the_hover_calibration() -> None:
    model = ThrustModel(ThrustModelParams(), 17.65)
    p = HoverCalibrationParams()
    cal = HoverCalibrator(model, p)
    t = 0.0
    out = None
    k = 0
    while out is None and t < p.timeout_s:
        out = cal.update(t, 0.37, 17.65, 0.0, 0.0)
        if k % 7 == 3:  # a deadline cycle or a duplicated frame: the same time again, then an older one
            assert cal.update(t, 0.37, 17.65, 0.0, 0.0) is None
            assert cal.update(t - 0.005, 0.37, 17.65, 0.0, 0.0) is None
        t += 0.01
        k += 1
    assert out is not None and not hasattr(out, "reason"), out  # calibrated after one window, not refused
    assert math.isclose(out.hover_throttle, 0.37, rel_tol=1e-9)  # type: ignore[union-attr]
    assert t <= p.window_s + 0.05


# ---- a flight with its telemetry fuzzed -----------------------------------------------------------------


def test_a_flight_whose_telemetry_is_fuzzed_keeps_its_loop_on_rate_and_holds(
    tmp_path: Path, rehearse_helpers: Any
) -> None:
    """Every datagram to the companion comes with a random one (half open like a MAVLink 2 frame) and a copy with one
    bit flipped; 5 % are duplicated and 0.5 % overtaken by the next. The companion drops what does not parse (each
    datagram parsed on its own), takes duplicates and overtaken samples as no news, and flies the mission: written
    outcome "recover and keep holding". (The faults go one way: the SITL, like ArduPilot, parses its link as one
    byte stream, where a garbage datagram can swallow the next setpoint.)"""
    h = rehearse_helpers
    faults = "{link_faults: {garbage: 1.0, mutate: 1.0, duplicate: 0.05, reorder: 0.005, direction: to_companion}}"
    code, s = h.rehearse(tmp_path, "--in-process", "--sitl-extra", faults)
    h.assert_flight_met_limits(code, s)
    assert s["loop_rate_hz"] >= 90.0, s["loop_rate_hz"]  # 100 Hz less the overtaken samples' cycles
    sitl_log = (tmp_path / "run" / "sitl.log").read_text()
    line = next(x for x in sitl_log.splitlines() if "link faults:" in x)
    counts = dict(kv.rsplit(" ", 1) for kv in line.split("to the companion: ")[1].split(";")[0].split(", "))
    assert int(counts["garbage"]) > 5000 and int(counts["mutated"]) > 5000 and int(counts["reordered"]) > 10, line


def test_a_lossy_link_both_ways_is_held_through(tmp_path: Path, rehearse_helpers: Any) -> None:
    """5 % of the datagrams lost and 1 % corrupted, each way: the companion keeps holding (written outcome). In
    lockstep time moves when the companion waits (sitl/inprocess.py), so a lost setpoint or ATTITUDE costs the
    flight a period, as on the vehicle, and no wall time."""
    h = rehearse_helpers
    code, s = h.rehearse(tmp_path, "--in-process", "--sitl-extra", "{link_faults: {loss: 0.05, corrupt: 0.01}}")
    h.assert_flight_met_limits(code, s)
    line = next(x for x in (tmp_path / "run" / "sitl.log").read_text().splitlines() if "link faults:" in x)
    assert line.count("lost") == 2, line


@pytest.mark.parametrize(
    ("start", "outage_start_s"),
    # from the ground the hold starts at ~34.3 s; from hover (the operator flow, no landing of its own) at ~16.6 s
    [("ground", 35.3), ("hover", 18.5)],
)
def test_a_link_outage_in_the_hold_ends_in_the_autopilots_land_mode(
    tmp_path: Path, rehearse_helpers: Any, start: str, outage_start_s: float
) -> None:
    """Nothing either way for 2 s of the hold, with the deployment's GUID_TIMEOUT (0.5 s, deploy/ardupilot.param, as
    every rehearsal's ArduPilot has it): the autopilot flies the last setpoint, then levels and holds its altitude
    (the contact is let go). The companion
    runs the vehicle's wall-time limits in-process (its clock is the simulation's): 0.3 s into the outage the
    telemetry is stale and it aborts, blind; after blind_handover_s (1 s) without a position it hands the vehicle to
    the autopilot's land mode, a request the outage loses and the land phase asks again once the link is back; the
    autopilot lands it (written outcome: the companion's exit 3, the autopilot's landing; no crash, the log
    complete). With ArduPilot's default GUID_TIMEOUT of 3 s the vehicle, flying the last setpoint open loop against
    the surface, struck it 1.7 s into the outage: the deployment's value matters (not a test: the SITL's outcome)."""
    h = rehearse_helpers
    # GUID_TIMEOUT 0.5 s: the rehearsal's, the deployment's
    sitl = f"{{link_faults: {{outage_start_s: {outage_start_s}, outage_s: 2.0}}}}"
    code, s = h.rehearse(tmp_path, "--in-process", "--start", start, "--sitl-extra", sitl)
    assert (tmp_path / "run" / "sitl.yaml").read_text().count("GUID_TIMEOUT: 0.5") == 1
    assert s["aborts"] and s["aborts"][0]["cause"] == "telemetry_stale", s["aborts"]
    t_abort = s["aborts"][0]["t_s"]
    assert "wall" in s["aborts"][0]["message"] and outage_start_s - 0.1 <= t_abort <= outage_start_s + 0.1, s["aborts"]
    phases = [p["phase"] for p in s["phase_log"]]
    assert phases[phases.index("hold") + 1 :] == ["abort", "land", "done"], phases
    land = next(p for p in s["phase_log"] if p["phase"] == "land")  # stamped with the last vehicle time heard
    assert "no valid position for 1 s in the abort" in land["why"], land
    assert s["crash"] is None and s["log_truncated"] is False and s["exit_code"] == 3 and code == 1


def _assert_the_hold_aborted(code: int, s: dict[str, Any], cause: str, says: str, when_s: tuple[float, float]) -> None:
    """The hold ended in the abort sequence for `cause` (its message saying `says`, between `when_s`): backed off,
    returned, landed; no crash, the log complete, exit 1."""
    assert s["aborts"] and s["aborts"][0]["cause"] == cause, s["aborts"]
    assert says in s["aborts"][0]["message"] and when_s[0] <= s["aborts"][0]["t_s"] <= when_s[1], s["aborts"]
    phases = [p["phase"] for p in s["phase_log"]]
    assert phases[phases.index("hold") + 1] == "abort" and phases[-3:] == ["return", "land", "done"], phases
    assert s["crash"] is None and s["log_truncated"] is False and code == 1


def test_telemetry_delays_keep_the_order_and_release_each_datagram_when_due() -> None:
    now = [0.0]
    inner = Recorder()
    p = LinkFaultParams(latency_s=0.03, jitter_s=0.02, latency_start_s=1.0, latency_window_s=1.0)
    ft = FaultyTransport(inner, p, 5, lambda: now[0])
    ft.start(lambda d, _src: None)
    sent = frames(300)
    for k, f in enumerate(sent):
        now[0] = 0.9 + 0.005 * k
        ft.send(f)
    now[0] = 10.0
    ft.release_due()
    assert inner.sent == sent  # every datagram, in order
    assert ft.down.counts.delayed == 200  # those sent in the window (1.0 <= t < 2.0)
    # held until due: at 1.02 s nothing sent since 1.0 s is out (30 ms at least)
    inner2 = Recorder()
    ft2 = FaultyTransport(inner2, LinkFaultParams(latency_s=0.03), 5, lambda: now[0])
    now[0] = 1.0
    ft2.send(sent[0])
    now[0] = 1.02
    ft2.release_due()
    assert inner2.sent == []
    now[0] = 1.03
    ft2.release_due()
    assert inner2.sent == [sent[0]]


def test_setpoint_delays_reach_the_sitl_in_order_when_released_between_periods() -> None:
    """Toward the SITL the delay holds what the companion sent until `release_due` (called between the simulation's
    periods) finds it due; telemetry is not delayed when only that direction is."""
    now = [0.0]
    inner = Recorder()
    got: list[bytes] = []
    ft = FaultyTransport(inner, LinkFaultParams(latency_s=0.02, jitter_s=0.01, direction="to_sitl"), 7, lambda: now[0])
    ft.start(lambda d, _src: got.append(d))
    sent = frames(50)
    for k, f in enumerate(sent):
        now[0] = 0.01 * k
        inner.feed(f)
        ft.release_due()
        ft.send(f)  # telemetry: straight through
    assert inner.sent == sent and ft.down.counts.delayed == 0
    assert len(got) < 50 and got == sent[: len(got)]  # the newest still on the way, what arrived in order
    now[0] = 0.49 + 0.02
    ft.release_due()
    assert len(got) < 50  # the last one sent at 0.49 s waits 20-30 ms
    now[0] = 0.49 + 0.03
    ft.release_due()
    assert got == sent and ft.up.counts.delayed == 50


def test_link_latency_and_a_latency_spike_are_held_through(tmp_path: Path, rehearse_helpers: Any) -> None:
    """Every datagram to the companion 30-50 ms late (30 ms and up to 20 ms of jitter, the order kept), every one
    from it (the setpoints) 20-25 ms late, and a telemetry spike of 0.1 s more for 1 s of the hold: the companion
    keeps holding (written outcome; seen 0.20 N at most). (Setpoints 50 ms late are too late for the force loop:
    test_setpoints_too_late_for_the_force_loop_end_in_an_abort_before_the_contact.)"""
    h = rehearse_helpers
    # the steady latencies from hover (the task alone, handed over and back); the spike, timed into the hold at
    # 35.3 s, on the whole mission from the ground
    faults = "{link_faults: {latency_s: 0.03, jitter_s: 0.02, direction: to_companion}}"
    code, s = h.rehearse(tmp_path / "steady", "--in-process", "--start", "hover", "--sitl-extra", faults)
    # the jitter hands the companion 0 or 2 ATTITUDEs in some periods, and it answers one a period: ~75 % of the
    # clean flight's hold samples (372 seen), a lockstep artifact (on the vehicle the loop runs on every sample)
    h.assert_flight_met_limits(code, s, min_hold_samples=300, end="pilot")
    setpoints = "{link_faults: {latency_s: 0.02, jitter_s: 0.005, direction: to_sitl}}"
    code, s = h.rehearse(tmp_path / "setpoints", "--in-process", "--start", "hover", "--sitl-extra", setpoints)
    h.assert_flight_met_limits(code, s, end="pilot")
    log = (tmp_path / "setpoints" / "run" / "sitl.log").read_text()
    line = next(x for x in log.splitlines() if "link faults:" in x)
    assert "from it: passed" in line and "delayed" in line.split("from it:")[1], line
    spike = "{link_faults: {latency_s: 0.1, latency_start_s: 35.3, latency_window_s: 1.0, direction: to_companion}}"
    code, s = h.rehearse(tmp_path / "spike", "--in-process", "--sitl-extra", spike)
    h.assert_flight_met_limits(code, s)
    line = next(x for x in (tmp_path / "spike" / "run" / "sitl.log").read_text().splitlines() if "link faults:" in x)
    assert "delayed 10" in line, line  # the second's datagrams, 100 Hz


def test_a_latency_spike_too_long_to_hold_ends_in_the_abort_sequence(tmp_path: Path, rehearse_helpers: Any) -> None:
    """The telemetry 0.3 s late for 1 s of the hold: held on, it cost 1.2 N of force error with no abort (a state
    that old, pressing). The companion measures each ATTITUDE's lateness against the on-time ones (receive time
    minus stamp, telemetry.Lateness) and aborts once it has been 0.15 s late for 0.2 s: the force dropped, back
    off, return, land (written outcome), no crash, the log complete."""
    h = rehearse_helpers
    spike = "{link_faults: {latency_s: 0.3, latency_start_s: 35.3, latency_window_s: 1.0, direction: to_companion}}"
    code, s = h.rehearse(tmp_path, "--in-process", "--sitl-extra", spike)
    _assert_the_hold_aborted(code, s, "telemetry_late", "later than the on-time samples", (35.4, 35.7))
    assert s["phases"]["hold"]["force_error_max_n"] <= 0.5, s["phases"]["hold"]  # up to the abort


def _assert_handed_back_after_abort(code: int, s: dict[str, Any], cause: str, says: str, phase: str) -> None:
    """From hover: the abort (`cause`, its message saying `says`) in `phase`, then backed off and given back to the
    pilot (the operator flow's safe end: the companion's exit 3, the rehearsal's 1); no crash, the log complete."""
    assert s["aborts"] and s["aborts"][0]["cause"] == cause and says in s["aborts"][0]["message"], s["aborts"]
    phases = [p["phase"] for p in s["phase_log"]]
    assert phases[phases.index(phase) + 1] == "abort" and phases[-1] == "pilot", phases
    assert s["crash"] is None and s["log_truncated"] is False and s["passed"] is False and code == 1, s["failures"]
    assert s["exit_code"] == 3


def test_setpoints_too_late_for_the_force_loop_end_in_an_abort_before_the_contact(
    tmp_path: Path, rehearse_helpers: Any
) -> None:
    """Every setpoint 50 ms late on its way to the autopilot (the round trip 60 ms in lockstep, 50 ms held): held on,
    the force loop slid the tip off the target at the end of the ramp, and the body struck it 0.7 s later (the
    centre's travel past the surface tripped the abort 0.4 s after the slide began: too late). The companion
    measures the round trip from ATTITUDE_TARGET's echo of each setpoint's thrust (companion/mavlink/echo.py) and
    aborts once it has been 55 ms or more for 1.5 s (written outcome): in the calibration, long before the approach,
    backed off and handed back to the pilot; never in contact, no crash."""
    late = "{link_faults: {latency_s: 0.05, direction: to_sitl}}"
    code, s = rehearse_helpers.rehearse(tmp_path, "--in-process", "--start", "hover", "--sitl-extra", late)
    _assert_handed_back_after_abort(code, s, "loop_delay", "echoed by the autopilot 0.060 s after", "calibrate")
    assert "contact" not in [p["phase"] for p in s["phase_log"]] and s["max_tilt_deg"] < 10.0


def test_a_tip_sliding_off_the_target_is_an_abort_at_once(tmp_path: Path, rehearse_helpers: Any) -> None:
    """The same late setpoints with the loop-delay limit lifted (0.2 s): the tip starts to slide off the target as
    the hold begins. The tip's slide along the surface (2.5 cm within 0.1 s, the tip where the measured attitude and
    the commanded joint put it) is a lost contact (written outcome): the force dropped at once, backed off, handed
    back; no crash (before it, the centre's travel past the surface tripped 0.3 s later and the body struck the
    target)."""
    late = "{link_faults: {latency_s: 0.05, direction: to_sitl}}"
    lifted = "{safety: {loop_delay_max_s: 0.2}}"
    code, s = rehearse_helpers.rehearse(
        tmp_path, "--in-process", "--start", "hover", "--sitl-extra", late, "--companion-extra", lifted
    )
    _assert_handed_back_after_abort(code, s, "contact_lost", "the tip slid", "hold")


def test_an_autopilot_that_does_not_echo_the_setpoints_is_never_pressed_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """An autopilot whose ATTITUDE_TARGET does not echo the setpoints' thrust (another firmware, a stream that
    reports something else): the loop's round trip is never measured, so it cannot be checked. From the approach
    on that lasts 1.5 s and is the loop_delay abort (written outcome): backed off and handed back before any
    contact, no crash. Flown in this process (the SITL's ATTITUDE_TARGET patched to a constant thrust)."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from companion.cli import main
    from sitl.autopilot.builders import MessageBuilders

    def no_echo(self: Any) -> Any:
        q = self.attitude.target_q_wxyz
        return mav.MAVLink_attitude_target_message(self._time_boot_ms, 0, list(q), 0.0, 0.0, 0.0, 0.4321)

    monkeypatch.setattr(MessageBuilders, "_msg_attitude_target", no_echo)
    code = main(["rehearse", "--in-process", "--start", "hover", "--json", "--out", str(tmp_path / "run")])
    s = json.loads(capsys.readouterr().out)
    assert code == 1 and s["exit_code"] == 3
    assert s["aborts"] and s["aborts"][0]["cause"] == "loop_delay", s["aborts"]
    assert "loop delay unmeasured for 1.5" in s["aborts"][0]["message"], s["aborts"]
    names = [p["phase"] for p in s["phase_log"]]
    assert names[names.index("approach") + 1] == "abort" and "contact" not in names and names[-1] == "pilot", names
    assert s["crash"] is None and s["log_truncated"] is False

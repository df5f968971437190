"""`uam rehearse` end to end, through the real rehearsal path: the CLI starts `uam sitl` and `uam fly` as separate
processes talking MAVLink over loopback UDP (lockstep), flies the whole mission and scores the force against the
SITL's ground truth. Issue 4's acceptance: in the hold phase the true force stays within 0.5 N of 10 N and contact is
never lost, on defaults (30 deg slope, friction, fan), at 0, 60 and 90 deg, with PX4, with +-15 % thrust-model error
and with +-20 % mass error when the load cell is on."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

HOLD_LIMIT_N = 0.5


def start_rehearsal(tmp_path: Path, *args: str, gcs: bool = False) -> subprocess.Popen[str]:
    """`uam rehearse --json --out <tmp_path>/run ARGS` started as a process (`finish_rehearsal` waits for it)."""
    gcs_args = [] if gcs else ["--no-gcs"]
    cmd = [sys.executable, "-m", "companion.cli", "rehearse", *gcs_args, "--json", "--out", str(tmp_path / "run")]
    return subprocess.Popen([*cmd, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop_rehearsal(proc: subprocess.Popen[str]) -> None:
    """End a rehearsal still running: SIGINT (its KeyboardInterrupt stops the SITL and companion it started),
    SIGKILL after 20 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


def finish_rehearsal(tmp_path: Path, proc: subprocess.Popen[str], flown: bool = True) -> tuple[int, dict[str, Any]]:
    """(exit status, JSON summary) of a rehearsal `start_rehearsal` started, once it has ended (400 s at most)."""
    out = tmp_path / "run"
    try:
        stdout, stderr = proc.communicate(timeout=400)
    except subprocess.TimeoutExpired:
        stop_rehearsal(proc)
        raise AssertionError("the rehearsal did not end within 400 s") from None
    try:
        summary = json.loads(stdout)
    except json.JSONDecodeError:
        raise AssertionError(f"no JSON summary (exit {proc.returncode}): {stdout[-2000:]} {stderr[-2000:]}") from None
    assert (out / "sitl.yaml").is_file() and (out / "companion.yaml").is_file()
    assert (out / "flight.mcap").is_file() or not flown
    assert json.loads((out / "summary.json").read_text())["passed"] == summary["passed"]
    return proc.returncode, summary


def rehearse(tmp_path: Path, *args: str, gcs: bool = False, flown: bool = True) -> tuple[int, dict[str, Any]]:
    return finish_rehearsal(tmp_path, start_rehearsal(tmp_path, *args, gcs=gcs), flown)


def assert_flight_met_limits(code: int, s: dict[str, Any], min_hold_samples: float = 400, end: str = "done") -> None:
    """`end`: the mission's last phase: done (landed and disarmed), or pilot for `--start hover` (taken back)."""
    hold = s["phases"]["hold"]
    detail = f"hold {hold}, failures {s['failures']}"
    assert hold["samples"] >= min_hold_samples, detail  # 5 s at 100 Hz, less the phase edges
    assert hold["force_error_max_n"] <= HOLD_LIMIT_N, detail
    assert s["contact_lost"] is False, detail
    assert s["aborts"] == [], detail
    assert [p["phase"] for p in s["phase_log"]][-1] == end, detail
    assert "ramp" in s["phases"] and s["phases"]["ramp"]["force_error_rms_n"] >= 0.0  # reported
    assert s["passed"] is True and code == 0, detail


def test_default_rehearsal_holds_10_n_within_half_a_newton(tmp_path: Path) -> None:
    code, s = rehearse(tmp_path, gcs=True)
    assert_flight_met_limits(code, s)
    # MAVSDK (its C++ core in-process) watched the flight on the SITL's second endpoint, as an operator would
    g = s["ground_station"]
    assert g["connected"] and g["error"] is None, g
    assert g["armed_seen"] == [False, True], g
    assert g["modes"][0] == "STABILIZED" and "LAND" in g["modes"], g  # boot mode, then the landing
    assert g["attitude_samples"] > 100 and 25.0 < g["max_tilt_deg"] < 35.0, g
    # issue 13: the pilot's ground station (MAVSDK, a real third-party client) hears the companion's phases,
    # which the companion sends to the autopilot and the SITL routes on as ArduPilot does
    texts = [t for _, t in g["status_texts"]]
    assert "uam hold: holding 10 N" in texts and any(t.startswith("uam done") for t in texts), g["status_texts"]
    phases = [p["phase"] for p in s["phase_log"]]
    assert phases == [
        "wait_link", "preflight", "arm", "takeoff", "calibrate", "goto_standoff", "approach", "contact", "ramp",
        "hold", "release", "retract", "hover", "return", "land", "done",
    ]  # fmt: skip
    assert 28.0 < s["max_tilt_deg"] < 35.0  # the 10 N equilibrium on a 30 deg slope pitches 29 deg (SPEC section 3)
    assert 95.0 < s["loop_rate_hz"] < 105.0
    assert s["latency_p99_ms"] is not None and s["compute_p99_ms"] is not None
    assert any("configured mass" in w for w in s["warnings"])  # no load cell: the summary says what that means
    # issue 4 wanted it under a minute here: it takes 10-20 s on a quiet 2-core host, but the tests must pass on a
    # loaded one (two busy loops beside it: ~2-3x), so the bound is generous; the figure is in the README
    assert s["wall_time_s"] < 180.0


@pytest.mark.parametrize(
    "args",
    [
        # the slope's two ends from the ground: take-off, the transit, and the return to land beside a floor target
        # and a wall; the other variants start in hover at the standoff point (the task alone, a third of the time)
        ("--slope-deg", "0"),
        ("--slope-deg", "60", "--start", "hover"),
        ("--slope-deg", "90"),
        ("--flavor", "px4", "--start", "hover"),
        ("--thrust-error", "0.15", "--start", "hover"),
        # 15 % weaker motors: the least attitude authority at the low collective of a 30 deg slope (seeds 1-4:
        # 0.17-0.18 N, issue 4 notes)
        ("--thrust-error", "-0.15", "--start", "hover"),
        # ArduPilot with ATC_ANGLE_BOOST = 0: the companion reads it at preflight and pre-compensates no boost
        # (before, it always divided by the lean's cosine: 14 % too much thrust at the hold's 29 deg)
        ("--sitl-extra", "{autopilot: {param_values: {ATC_ANGLE_BOOST: 0}}}", "--start", "hover"),
    ],
    ids=["floor", "slope60", "wall", "px4", "thrust+15%", "thrust-15%", "no-angle-boost"],
)
def test_rehearsal_variants_hold_within_half_a_newton(tmp_path: Path, args: tuple[str, ...]) -> None:
    # in-process (the same MAVLink bytes on an in-memory transport, lockstep): the UDP path is the default
    # rehearsal's and the paced rate test's; this saves the processes' start and the sockets (~4 s of CPU a flight)
    code, s = rehearse(tmp_path, "--in-process", *args)
    assert_flight_met_limits(code, s, end="pilot" if "hover" in args else "done")


@pytest.mark.parametrize("flavor", ["ardupilot", "px4"])
def test_a_hover_start_flies_the_task_between_the_pilots_hand_over_and_take_back(tmp_path: Path, flavor: str) -> None:
    code, s = rehearse(tmp_path, "--in-process", "--start", "hover", "--flavor", flavor)
    assert_flight_met_limits(code, s, end="pilot")
    phases = [p["phase"] for p in s["phase_log"]]
    assert phases == [
        "wait_link", "preflight", "arm", "calibrate", "goto_standoff", "approach", "contact", "ramp", "hold",
        "release", "retract", "hover", "pilot",
    ]  # fmt: skip
    by_phase = {p["phase"]: p for p in s["phase_log"]}
    assert by_phase["calibrate"]["why"] == "engaged by the operator: calibrating"
    assert by_phase["calibrate"]["t_s"] >= 2.0  # not before the emulated pilot's hand-over
    assert by_phase["pilot"]["t_s"] - by_phase["hover"]["t_s"] < 1.0  # taken back as soon as it hovered
    sitl_log = (tmp_path / "run" / "sitl.log").read_text()
    # ArduPilot takes the switch at once; PX4 only once the companion's setpoint stream has run 1 s (retried 0.5 s on)
    handed = "2.000" if flavor == "ardupilot" else "2.500"
    assert f"emulated pilot: switched to the attitude mode at sim time {handed} s" in sitl_log
    assert "emulated pilot: switched to the hold mode" in sitl_log
    comp_log = (tmp_path / "run" / "companion.log").read_text()
    assert "operator: the pilot has the vehicle back: exiting" in comp_log
    assert s["flight_time_s"] < 35.0  # no take-off, transit or landing (the ground start flies about 58 s)


def test_the_wall_time_limit_ends_an_in_process_flight_that_waits(tmp_path: Path) -> None:
    # arming refused for 600 s of simulation, and the companion told to wait that long: the rehearsal's wall-time limit
    # cancels it. Before, the cancel was lost in asyncio.wait_for (CPython 3.11, gh-86296: the companion's attitude wait
    # timed out in the same loop iteration, as it always does on the lockstep loop's period grid) and a waiting flight
    # ran on past any limit (seen: a passive companion until the SITL failed at 4295 s of simulation, ~10 minutes)
    proc = start_rehearsal(
        tmp_path, "--in-process", "--timeout-s", "4", "--sitl-extra", "{autopilot: {arming_settle_s: 600}}",
        "--companion-extra", "{mission: {arm_timeout_s: 600}}",
    )  # fmt: skip
    code, s = finish_rehearsal(tmp_path, proc)
    assert code == 1 and s["passed"] is False
    assert s["failures"][0] == "the flight did not finish within 4 s of wall time"
    # the limit plus the log's close and the scoring; generous for a loaded host
    assert s["wall_time_s"] < 60.0, s["wall_time_s"]
    assert [p["phase"] for p in s["phase_log"]][-1] == "arm"


def test_a_hover_start_the_companion_never_takes_is_ended_by_the_pilot(tmp_path: Path) -> None:
    # the pilot switches to GUIDED_NOGPS before the companion has seen any other mode: it stays passive, waiting for
    # a fresh hand-over (hours, as an operator may take). The rehearsal's pilot takes the vehicle back 10 s after the
    # hand-over and the operator stops the companion: the run ends in seconds, not at the wall-time limit
    early = "{autopilot: {pilot_handover_s: 0}}"
    code, s = rehearse(tmp_path, "--in-process", "--start", "hover", "--sitl-extra", early)
    assert code == 1 and s["passed"] is False
    assert s["exit_code"] == 3  # the companion stopped before the task: exit 3, as a signal there
    assert [p["phase"] for p in s["phase_log"]][-1] == "arm"
    assert "the mission ended in phase arm" in s["failures"]
    comp_log = (tmp_path / "run" / "companion.log").read_text()
    assert "staying passive until a fresh hand-over" in comp_log
    assert "did not take the vehicle within 10 s of the pilot's hand-over" in comp_log
    assert "operator: the pilot has the vehicle back: exiting" in comp_log
    # taken back 10 s after this run's own hand-over (at 0 s here, not the default 2 s)
    sitl_log = (tmp_path / "run" / "sitl.log").read_text()
    assert re.search(r"switched to the hold mode at sim time 10\.[0-2]\d* s", sitl_log), sitl_log[-500:]
    assert s["wall_time_s"] < 60.0, s["wall_time_s"]


@pytest.mark.parametrize(
    ("rate", "flavor"),
    # issue 10 B: both ends of the supported 50-250 Hz on both autopilots, each end in lockstep (here) and paced at
    # real time (next test)
    [("50", "ardupilot"), ("250", "px4")],
    ids=["50Hz-ardupilot-lockstep", "250Hz-px4-lockstep"],
)
def test_every_supported_control_rate_flies_the_default_mission(tmp_path: Path, rate: str, flavor: str) -> None:
    code, s = rehearse(tmp_path, "--rate-hz", rate, "--flavor", flavor, "--in-process")
    hz = float(rate)
    # lockstep: the SITL waits for each setpoint, so the loop runs on each ATTITUDE sample whatever the host's
    # speed (223-239 Hz measured at 250 Hz): the 5 s hold holds at least 70 % of rate * 5 s samples
    assert_flight_met_limits(code, s, 0.7 * 5.0 * hz)
    assert 0.8 * hz < s["loop_rate_hz"] < 1.05 * hz, s["loop_rate_hz"]


def test_every_supported_control_rate_flies_the_default_mission_paced(tmp_path: Path) -> None:
    """The other ends, paced at real time (the vehicle's own pace: wall-time staleness limits as on the vehicle):
    50 Hz on PX4 and 250 Hz on ArduPilot. A paced flight lasts its 56 s of flight whatever the host, on about a
    third of a core, so the two fly at once (each its own SITL and companion, its own ports and folder)."""
    cases = {"50Hz-px4": ("50", "px4"), "250Hz-ardupilot": ("250", "ardupilot")}
    procs = {
        name: start_rehearsal(tmp_path / name, "--rate-hz", rate, "--flavor", flavor, "--realtime")
        for name, (rate, flavor) in cases.items()
    }
    try:
        results = {name: finish_rehearsal(tmp_path / name, proc) for name, proc in procs.items()}
    finally:
        for proc in procs.values():  # the other flight, when one failed
            stop_rehearsal(proc)
    for name, (rate, _) in cases.items():
        code, s = results[name]
        # paced at real time the rate the loop reaches is the host's speed, not a property of the code: CI's host
        # ran this 250 Hz loop at 123 Hz (616 hold samples) and still held the force. That figure is a benchmark's
        # (`uam bench companion --realtime`); the test asks the flight to hold, at no less than the 50 Hz floor of
        # the supported range's samples
        assert_flight_met_limits(code, s, 0.7 * 5.0 * 50.0)
        assert s["loop_rate_hz"] <= 1.05 * float(rate), (name, s["loop_rate_hz"])


def test_a_hard_first_touch_bounces_and_contact_and_the_ramp_wait_for_the_vehicle_to_be_still(tmp_path: Path) -> None:
    """Issue 10: at 50 Hz on PX4 paced, about one run in nine lost contact at the ramp's start. The first touch
    bounces; the thrust-and-attitude estimate reads the loop's push, not the contact, so mid-bounce it read >= 0.8 N
    with the tip in the air, contact was taken, and with the normal force-controlled the bounce kept on at the 1 N
    preload into the ramp. The fastest approach the config accepts (0.25 m/s) makes that bounce every time: before
    the fix every rate and flavour lost contact at 0.2 m/s (50 Hz PX4: the true force 0-6 N through the preload).
    Contact and the ramp now wait for the vehicle to be still along the normal."""
    from companion.log.reader import read_log_report
    from companion.log.topics import CONTROL_CYCLE

    extra = "{mission: {approach_speed_m_s: 0.25}}"
    code, s = rehearse(tmp_path, "--in-process", "--rate-hz", "50", "--flavor", "px4", "--companion-extra", extra)
    assert_flight_met_limits(code, s, 0.7 * 5.0 * 50.0)
    records = read_log_report(tmp_path / "run" / "flight.mcap", [CONTROL_CYCLE]).records
    cycles = [r.payload for r in records]
    touch = max(float(p["truth_normal_force_n"] or 0.0) for p in cycles if p["phase"] == "approach")
    assert touch >= 8.0, touch  # a hard touch (at 0.1 m/s: 4-7 N), so the bounce this is about happened
    ramp = [float(p["truth_normal_force_n"] or 0.0) for p in cycles if p["phase"] == "ramp"]
    assert min(ramp) > 0.5, min(ramp)  # the ramp started on a settled contact


def test_an_approach_faster_than_a_touch_can_be_held_is_refused_before_anything_flies(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # at 0.5 m/s (the old limit) the first touch peaked at 28 N, the tip slipped and contact was lost in the ramp
    line = refused(capsys, "--in-process", "--companion-extra", "{mission: {approach_speed_m_s: 0.3}}")
    assert line == (
        "uam rehearse: the companion would refuse its config: mission: MissionParams.approach_speed_m_s = 0.3 is out "
        "of range; allowed: [0.01, 0.25] (m/s)"
    ), line


@pytest.mark.parametrize(
    ("mass_error", "seed", "start"),
    [
        ("0.2", "1", "ground"),  # the heavy vehicle's lift-off seeds the thrust scale
        ("-0.2", "1", "hover"),  # the light one handed over in hover: the autopilot's throttle seeds it
        # seed 3 missed (0.72 N: a 60 ms dip late in the hold, the throttle near its floor as a gust pushed)
        # until the lift-off seeded the thrust scale (issue 15 notes); seeds 1-5 then: 0.20-0.27 N
        ("-0.2", "3", "ground"),
    ],
)
def test_rehearsal_mass_error_with_load_cell_holds_within_half_a_newton(
    tmp_path: Path, mass_error: str, seed: str, start: str
) -> None:
    # Without the load cell a 20 % mass error is a 2 N force error (next test). With it, its ratio to the
    # thrust-and-attitude estimate measures the scale (m_true / m_configured): fed forward, and the contact centre
    # swung to the lean of the force commanded, the hold meets the same limits as on defaults (seeds 1-4: 0.22-0.49
    # N, issue 4 notes).
    args = ("--mass-error", mass_error, "--load-cell", "--seed", seed, "--start", start)
    code, s = rehearse(tmp_path, "--in-process", *args)
    assert_flight_met_limits(code, s, end="pilot" if start == "hover" else "done")
    assert abs(s["phases"]["hold"]["force_error_mean_n"]) <= 0.3, s["phases"]["hold"]  # without the cell: ~2 N
    assert not any("configured mass" in w for w in s["warnings"])  # the load cell answers that warning


def test_mass_error_without_load_cell_shows_up_as_a_force_error_and_a_warning(tmp_path: Path) -> None:
    # SPEC section 5: hover calibrates only the thrust-to-weight ratio, so a 20 % heavier vehicle pushes 20 % harder
    code, s = rehearse(tmp_path, "--in-process", "--mass-error", "0.2", "--start", "hover")
    hold = s["phases"]["hold"]
    assert 1.5 < hold["force_error_mean_n"] < 2.5, hold  # about +20 % of 10 N
    assert any("configured mass" in w and "+20%" in w for w in s["warnings"]), s["warnings"]
    assert s["passed"] is False and code == 1


def test_a_heavy_weak_vehicle_lifts_off_and_climbs_on_the_thrust_that_lifted_it(tmp_path: Path) -> None:
    """The operating range's corner (issue 15): 18 % heavier with 15 % weaker motors needs 1.39 times the configured
    thrust. The open-loop lift-off ramp stopped at 1.25 (no lift-off within 10 s: handed to the land mode); up to 1.6
    it lifted off but climbed on the configured model and lagged 0.5 m (a position_error abort in the take-off). Now
    the lift-off seeds the thrust scale (ControlCycle._seed_thrust_scale): the climb, the hover calibration and the
    whole mission are flown, the seed within 3 % of the calibration's scale. The hold itself misses 0.5 N here
    (1.04 N with the load cell; issue 15 notes): asserted is the flight, not the hold's accuracy."""
    code, s = rehearse(tmp_path, "--in-process", "--mass-error", "0.18", "--thrust-error", "-0.15", "--load-cell")
    assert s["aborts"] == [] and s["crash"] is None, (s["aborts"], s["crash"])
    assert code in (0, 1) and all(f.startswith("hold force error") for f in s["failures"]), s["failures"]
    phases = [p["phase"] for p in s["phase_log"]]
    assert phases[phases.index("takeoff") :] == [
        "takeoff",
        "calibrate",
        "goto_standoff",
        "approach",
        "contact",
        "ramp",
        "hold",
        "release",
        "retract",
        "hover",
        "return",
        "land",
        "done",
    ], phases
    assert s["contact_lost"] is False
    log = (tmp_path / "run" / "companion.log").read_text()
    seed = float(re.search(r"lift-off: thrust scale (\d\.\d+) until the hover calibration", log).group(1))
    calibrated = float(re.search(r"hover calibration: hover throttle [\d.]+, thrust scale (\d\.\d+)", log).group(1))
    assert 0.65 < seed < 0.8 and abs(seed / calibrated - 1.0) <= 0.03, (seed, calibrated)


def test_target_retreat_in_hold_is_a_contact_loss_abort(tmp_path: Path) -> None:
    # the hold starts at about 34.3 s of simulated time on defaults; the target gives way ~1 s into it
    sitl = "{scenario: {target_retreat_start_s: 35.3, target_retreat_m: 0.3}}"
    code, s = rehearse(tmp_path, "--in-process", "--sitl-extra", sitl)
    assert s["passed"] is False and code == 1
    causes = [a["cause"] for a in s["aborts"]]
    assert causes == ["contact_lost"], s["aborts"]
    phases = [p["phase"] for p in s["phase_log"]]
    assert phases[phases.index("hold") + 1] == "abort"
    assert phases[-3:] == ["return", "land", "done"]  # backed off, returned and landed: a safe end
    assert s["crash"] is None and s["sim_events"] == [], (s["crash"], s["sim_events"])


# ---- issue 10: refusals up front, child failures, mission aborts ----------------------------------------


def refused_by_subprocess(*args: str) -> str:
    """Run `uam rehearse ARGS`; assert it refused at once (exit 2, one line on stderr, nothing started)."""
    proc = subprocess.run(
        [sys.executable, "-m", "companion.cli", "rehearse", "--no-gcs", "--out", "/nonexistent/never", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and proc.stdout == "", (proc.returncode, proc.stdout, proc.stderr)
    assert lines[0].startswith("uam rehearse: ") and "Traceback" not in lines[0], lines[0]
    return lines[0]


def refused(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    """`uam rehearse ARGS` in this process (the same path less the interpreter start): exit 2, one line."""
    from companion.cli import main

    assert main(["rehearse", "--no-gcs", "--out", "/nonexistent/never", *args]) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and out == "", (out, err)
    assert lines[0].startswith("uam rehearse: "), lines[0]
    return lines[0]


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        (("--force-n", "-5"), r"--force-n = -5\.0 is out of range; allowed: \(0, 60\] \(N\)"),
        (("--slope-deg", "120"), r"--slope-deg = 120\.0 is out of range; allowed: \[0, 90\]"),
        (("--rate-hz", "0"), r"--rate-hz = 0\.0 is out of range; allowed: \[50, 250\] \(Hz\)"),
        (("--rate-hz", "1000"), r"--rate-hz = 1000\.0 is out of range"),
        (("--rate-hz", "49.9"), r"--rate-hz = 49\.9 is out of range"),
        (("--rate-hz", "250.1"), r"--rate-hz = 250\.1 is out of range"),
        (("--timeout-s", "-1"), r"--timeout-s = -1\.0 is out of range"),
        (("--mass-error", "5"), r"--mass-error = 5\.0 is out of range; allowed: \[-0\.5, 1\]"),
        (("--wind-m-s", "nan"), r"--wind-m-s = nan is not finite"),
        (("--gust-m-s", "inf"), r"--gust-m-s = inf is not finite"),
        (("--thrust-error", "-0.9"), r"--thrust-error = -0\.9 is out of range"),
        (("--friction", "-0.1"), r"--friction = -0\.1 is out of range"),
        (("--ramp-s", "nan"), r"--ramp-s = nan is not finite"),
        (("--hold-s", "-1"), r"--hold-s = -1\.0 is out of range"),
        (("--speedup", "0"), r"--speedup = 0\.0 is out of range"),
        (("--seed", "-1"), r"--seed = -1 is out of range"),
        # issue 10 A: accepted before, ended in a tilt abort with the rotor on the target
        (("--ramp-s", "0.5"), r"the companion would refuse its config: mission\.ramp_s = 0\.5 s is too fast"),
        (("--slope-deg", "60", "--force-n", "12"), r"mission\.force_n = 12 N needs 41\.7 deg of tilt"),
        (("--companion-extra", "{log: {dir: 5}}"), r"the companion would refuse its config: log: log\.dir = 5"),
        (("--companion-extra", "[1"), r"--companion-extra is not valid YAML: expected"),
        (("--sitl-extra", "{seed: -3}"), r"the SITL would refuse its config: seed = -3"),
        (("--link-loss", "0.1"), r"--link-loss needs --in-process: over sockets the operating system carries"),
        (("--in-process", "--link-loss", "0.6"), r"--link-loss = 0\.6 is out of range; allowed: \[0, 0\.5\]"),
        (("--jitter-ms", "5"), r"--jitter-ms needs --in-process: over sockets the operating system carries"),
        (("--in-process", "--latency-ms", "-1"), r"--latency-ms = -1\.0 is out of range"),
        (("--inertia-error", "2"), r"--inertia-error = 2\.0 is out of range"),
        (("--sensor-noise", "nan"), r"--sensor-noise = nan is not finite"),
        (("--start", "hover"), r"--start hover needs --in-process: the rehearsal plays the pilot"),
        (
            ("--in-process", "--start", "hover", "--sitl-extra", "{autopilot: {pilot_handover_s: -2}}"),
            r"the SITL would refuse its config: autopilot: FlavourConfig\.pilot_handover_s = -2",
        ),
    ],
)
def test_rehearsal_flags_are_refused_up_front(
    capsys: pytest.CaptureFixture[str], args: tuple[str, ...], pattern: str
) -> None:
    assert re.search(pattern, refused(capsys, *args))


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        (("--rate-hz", "1000"), r"^uam rehearse: --rate-hz = 1000\.0 is out of range"),  # a traceback before
        (("--mass-error", "5"), r"^uam rehearse: --mass-error = 5\.0 is out of range"),  # "did not finish" before
        (("--ramp-s", "0.5"), r"^uam rehearse: the companion would refuse its config: mission\.ramp_s = 0\.5 s"),
    ],
)
def test_rehearsal_refusals_by_subprocess(args: tuple[str, ...], pattern: str) -> None:
    assert re.search(pattern, refused_by_subprocess(*args))


def test_a_child_that_fails_is_reported_with_its_own_reason(tmp_path: Path) -> None:
    # the SITL refuses a preset it cannot find: its own last error line, not "did not finish within 240 s"
    code, s = rehearse(tmp_path, "--sitl-extra", "{vehicle: /nonexistent/preset.yaml}", flown=False)
    assert code == 1 and s["passed"] is False
    first = s["failures"][0]
    assert first.startswith("the SITL exited with status "), s["failures"]
    assert "/nonexistent/preset.yaml" in first and "did not finish" not in first, s["failures"]
    assert s["wall_time_s"] < 90.0  # it ends at once (a few s); generous for a loaded host


def test_a_hover_calibration_timeout_is_among_the_aborts(tmp_path: Path) -> None:
    # 8 m/s of wind tilts the hovering vehicle past the calibration's 5 deg: no steady hover within the (shortened)
    # calibrate timeout, so the mission aborts in CALIBRATE (a phase change, no SAFETY_EVENT): the summary names it
    code, s = rehearse(tmp_path, "--wind-m-s", "8", "--companion-extra", "{mission: {calibrate_timeout_s: 2.5}}")
    assert code == 1 and s["passed"] is False
    assert s["aborts"] == [
        {"t_s": s["aborts"][0]["t_s"], "cause": "abort", "message": "abort in calibrate: hover calibration not done "
         "within 2.5 s"}
    ]  # fmt: skip
    assert "ended early: abort in calibrate: hover calibration not done within 2.5 s" in s["failures"], s["failures"]
    phases = [p["phase"] for p in s["phase_log"]]
    assert phases[phases.index("calibrate") + 1] == "abort" and phases[-1] == "done", phases


def test_no_lift_off_is_among_the_aborts(tmp_path: Path) -> None:
    # 40 % heavier with 15 % weaker motors needs 1.65 of the configured thrust, past the lift-off ramp's 1.6: no
    # lift-off within 10 s, and the mission hands the vehicle to the autopilot's land mode (no abort phase, no
    # SAFETY_EVENT): the summary names it as the flight's end
    code, s = rehearse(tmp_path, "--in-process", "--mass-error", "0.4", "--thrust-error", "-0.15")
    assert code == 1 and s["passed"] is False
    why = "no lift-off within 10 s: handing over to the autopilot's land mode"
    assert s["aborts"] == [{"t_s": s["aborts"][0]["t_s"], "cause": "land", "message": why}], s["aborts"]
    assert f"ended early: {why}" in s["failures"], s["failures"]
    assert [p["phase"] for p in s["phase_log"]][-3:] == ["takeoff", "land", "done"], s["phase_log"]


def test_a_childs_reason_is_its_last_exception_or_error_line(tmp_path: Path) -> None:
    from companion.rehearse import last_error_line

    log = tmp_path / "child.log"
    assert last_error_line(log) is None
    log.write_text("INFO a: started\nWARNING a: phase failed: arm refused\nINFO companion.fly: log: x.mcap\n")
    assert last_error_line(log) == "WARNING a: phase failed: arm refused"
    log.write_text("INFO a\nERROR a: safety: tilt_limit\nWARNING a: phase abort\n")
    assert last_error_line(log) == "ERROR a: safety: tilt_limit"
    log.write_text(
        "INFO a\n  + Exception Group Traceback (most recent call last):\n    | Traceback (most recent call last):\n"
        '    |   File "x.py", line 1, in f\n    | TypeError: f() got an unexpected keyword argument\n'
        "    +------------------------------------\n"
    )
    assert last_error_line(log) == "TypeError: f() got an unexpected keyword argument"


def test_a_sagging_battery_makes_no_false_contact_in_free_air(tmp_path: Path) -> None:
    """Issue 11, finding 2: ArduPilot compensates the battery's sag, so the throttle that hovers falls (~3 % in
    10 s after the hover calibration, the SITL as the real flight) and the thrust-and-attitude estimate reads a
    force with nothing there (here ~0.6 N by the end of the approach). With the target 5 m beyond where it is
    configured and a 0.5 N contact threshold, the old companion took that for contact 0.3 m short of the surface;
    now the bias is tracked to the standoff and along the approach, and contact needs the tip at the surface: the
    approach ends in the no-contact abort, flown home and landed."""
    sitl = "{autopilot: {battery: {sag: true}}, scenario: {target: {point_ned_m: [8.0, 0.0, -1.0]}}}"
    code, s = rehearse(tmp_path, "--sitl-extra", sitl, "--companion-extra", "{mission: {contact_force_n: 0.5}}")
    phases = [p["phase"] for p in s["phase_log"]]
    assert "contact" not in phases, s["phase_log"]
    assert [a["message"] for a in s["aborts"]] == [
        "abort in approach: no contact by the end of the approach: is the target where configured?"
    ]
    assert phases[-3:] == ["return", "land", "done"] and code == 1


def test_arming_refused_by_the_prearm_checks_is_retried_until_it_is_accepted(tmp_path: Path) -> None:
    """Issue 11, finding 4: ArduPilot refuses arming for its first 15 s after boot (the SITL as the real one, with
    its "PreArm: ..." reason); the companion retries with back-off, says why, and flies (before: exit 4 at once)."""
    code, s = rehearse(tmp_path, "--sitl-extra", "{autopilot: {arming_settle_s: 15.0}}")
    assert_flight_met_limits(code, s)
    arm = next(p for p in s["phase_log"] if p["phase"] == "takeoff")
    assert arm["t_s"] >= 15.0
    text = (tmp_path / "run" / "companion.log").read_text()
    assert "arming refused" in text and "(Arm: " in text and "retrying in" in text  # the autopilot's reason


def test_no_position_source_ends_the_preflight_with_a_reason(tmp_path: Path) -> None:
    """Issue 11, finding 4: ArduPilot ACKs the LOCAL_POSITION_NED interval and never sends one without a position
    source; the companion says what it waits for and ends with exit 4 after preflight_timeout_s (before: silent
    for ever)."""
    code, s = rehearse(
        tmp_path,
        "--sitl-extra",
        "{autopilot: {position_source: false}}",
        "--companion-extra",
        "{mission: {preflight_timeout_s: 12.0}}",
        flown=False,
    )
    assert code == 1 and s["passed"] is False
    text = (tmp_path / "run" / "companion.log").read_text()
    assert "waiting 10 s for a position (LOCAL_POSITION_NED)" in text
    assert "preflight not done within 12 s (waiting for a position (LOCAL_POSITION_NED))" in text
    assert "exited with status 4" in " ".join(s["failures"]), s["failures"]


def test_the_progress_follows_the_companions_phase_lines(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import io

    from companion import progress, rehearse

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    log = tmp_path / "companion.log"
    log.write_text(
        "INFO companion.mavlink.link: MAVLink link open\nINFO companion.app: phase wait_link: \n"
        "INFO companion.app: autopilot: ardupilot\nINFO companion.app: phase hold: holding 10 N\nINFO companion.app: ph"
    )
    lines, seen = rehearse._new_lines(log, 0)
    assert lines == ["phase wait_link: ", "phase hold: holding 10 N"]  # the line being written waits
    assert rehearse._new_lines(log, seen) == ([], seen)
    with log.open("a") as f:
        f.write("ase release: hold done: releasing\nERROR companion.app: safety: tilt_limit\n")
    lines, _ = rehearse._new_lines(log, seen)
    assert lines == ["phase release: hold done: releasing", "safety: tilt_limit"]

    monkeypatch.setattr(progress, "SHOW_AFTER_S", 0.0)
    monkeypatch.setattr(progress, "REDRAW_S", 0.0)
    tty = Tty()
    with progress.Progress("uam rehearse", True, stream=tty) as bar:
        watch = rehearse.FlightWatch(bar, echo=True)
        watch([])
        assert "starting the SITL and the companion" in tty.getvalue()
        watch(["phase hold: holding 10 N"])
        assert tty.getvalue().rstrip(" ").endswith(f"phase hold ({rehearse.MISSION_PHASES.index('hold') + 1}/16)")
        assert "\r  phase hold: holding 10 N\n" in tty.getvalue()  # above the status line
        watch(["phase abort: operator"])
        assert tty.getvalue().rstrip(" ").endswith("phase abort")

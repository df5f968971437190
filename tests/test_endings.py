"""How a flight ends when it leaves the rehearsed path (issue 10): a mode change by a third party, a companion
restarted in the air, the flight-controller link dying, a signal while the link is dead, a busy host.

Each test runs the real processes over loopback UDP: `uam sitl` (lockstep unless said otherwise) and `uam fly`
with the configs `uam rehearse` builds, and a ground station of our own (pymavlink) where a third party acts.
What the companion sent is read back from its MCAP log with the mcap library.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from companion import rehearse
from companion.log.reader import LogRecord, read_log_report
from companion.log.topics import CONTROL_CYCLE, MAVLINK_TX, MISSION_PHASE
from companion.mavlink.signing import load_signing_key, write_new_key
from sitl.loopback import free_udp_port, mavlink2, stop_process

PY = sys.executable
FLIGHT_TIMEOUT_S = 150.0  # wall time of one whole flight: ~10-20 s here, generous for a loaded CI machine
MAV_CMD_NAV_LAND = 21


def _args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    rehearse.add_arguments(p)
    return p.parse_args(["--no-gcs", *argv])


class Rig:
    """The SITL and one (or, after a restart, another) companion, started as `uam rehearse` starts them."""

    def __init__(self, out: Path, argv: list[str], stack: contextlib.ExitStack, signed: bool = False) -> None:
        self.out, self.stack = out, stack
        out.mkdir(parents=True, exist_ok=True)
        self.args = _args(argv)
        self.sitl_port, self.gcs_port = free_udp_port(), free_udp_port()
        sitl_cfg, comp_cfg = rehearse.build_configs(self.args, self.sitl_port, self.gcs_port)
        self.key: bytes | None = None
        if signed:  # one key for the vehicle's links: the SITL requires it, the companion and the GCS sign
            key_file = out / "vehicle.key"
            self.key = load_signing_key(write_new_key(key_file))
            sitl_cfg["signing"] = {"key_file": str(key_file), "require": True}
            comp_cfg["link"]["signing_key_file"] = str(key_file)
        (out / "sitl.yaml").write_text(yaml.safe_dump(sitl_cfg, sort_keys=False))
        (out / "companion.yaml").write_text(yaml.safe_dump(comp_cfg, sort_keys=False))
        self.sitl = stack.enter_context(
            rehearse._process([PY, "-m", "companion.cli", "sitl", "--config", str(out / "sitl.yaml")], out / "sitl.log")
        )
        self.runs = 0

    def companion(self) -> tuple[subprocess.Popen[bytes], Path, Path]:
        self.runs += 1
        log_path = self.out / f"flight{self.runs}.mcap"
        text = self.out / f"companion{self.runs}.log"
        cmd = [PY, "-m", "companion.cli", "fly", "--config", str(self.out / "companion.yaml"), "--log", str(log_path)]
        proc = self.stack.enter_context(rehearse._process(cmd, text))
        return proc, log_path, text

    def ground_station(self) -> Any:
        """A pymavlink ground station (255/190, MAVLink 2) on the SITL's GCS endpoint."""
        mavutil = mavlink2()
        if self.args.flavor == "ardupilot":  # the SITL sends to the GCS port
            conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.gcs_port}", source_system=255)
        else:  # the SITL listens there
            conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.gcs_port}", source_system=255)
        self.stack.callback(conn.close)
        if self.key is not None:
            conn.setup_signing(self.key, sign_outgoing=True)
        conn.mav.heartbeat_send(6, 8, 0, 0, 4)
        return conn


@contextlib.contextmanager
def _rig(out: Path, *argv: str, signed: bool = False) -> Iterator[Rig]:
    with contextlib.ExitStack() as stack:
        yield Rig(out, list(argv), stack, signed)


def _fly_e2e() -> Any:
    # the fly e2e tests' helpers, used as they are (tests/ is not a package)
    spec = importlib.util.spec_from_file_location("_fly_e2e_helpers", Path(__file__).with_name("test_fly_e2e.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


fly_e2e = _fly_e2e()


def _wait_for_line(path: Path, text: str, proc: subprocess.Popen[bytes], timeout_s: float = FLIGHT_TIMEOUT_S) -> None:
    fly_e2e.wait_for_line(path, text, proc, timeout_s)


def _command(conn: Any, command: int, timeout_s: float = 10.0) -> Any:
    """COMMAND_LONG to the flight controller (1/1) until it ACKs (the GCS may not be heard at once)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        conn.mav.heartbeat_send(6, 8, 0, 0, 4)
        conn.mav.command_long_send(1, 1, command, 0, 0, 0, 0, 0, 0, 0, 0)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if ack is not None and ack.command == command:
            return ack
    pytest.fail(f"no COMMAND_ACK for {command} within {timeout_s} s")


def _records(path: Path) -> tuple[list[LogRecord], bool]:
    return read_log_report(path)


def _phases(records: list[LogRecord]) -> list[dict[str, Any]]:
    return [r.payload for r in records if r.topic == MISSION_PHASE]


def _setpoints(records: list[LogRecord]) -> list[dict[str, Any]]:
    return [r.payload for r in records if r.topic == MAVLINK_TX and r.payload["type"] == "SET_ATTITUDE_TARGET"]


def _exit_within(proc: subprocess.Popen[bytes], t0: float, timeout_s: float) -> tuple[int, float]:
    try:
        code = proc.wait(timeout=timeout_s + 30.0)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the companion did not exit within {timeout_s + 30.0:g} s")
    return code, time.monotonic() - t0


# ---- a mode change by a third party ------------------------------------------------------------------------------


@pytest.mark.parametrize("flavor", ["ardupilot", "px4"])
def test_a_ground_stations_signed_land_command_mid_hold_stops_the_setpoints_without_cutting_thrust(
    tmp_path: Path, flavor: str
) -> None:
    """A third party (a ground station with the vehicle's key, so the SITL, which requires signing, obeys it)
    switches the autopilot to LAND mid-hold: the companion stops sending at once and waits for the landing."""
    with _rig(tmp_path, "--flavor", flavor, signed=True) as rig:
        gcs = rig.ground_station()
        comp, log_path, text = rig.companion()
        _wait_for_line(text, "phase hold", comp)
        ack = _command(gcs, MAV_CMD_NAV_LAND)
        assert ack.result == 0
        code, _ = _exit_within(comp, time.monotonic(), FLIGHT_TIMEOUT_S)
    assert code == 3
    records, truncated = _records(log_path)
    assert not truncated
    phases = _phases(records)
    names = [p["phase"] for p in phases]
    # the companion learns of the mode change from the autopilot's 1 Hz HEARTBEAT. Until then the autopilot flies
    # its LAND and may move the tip off the surface; the companion's contact check may see that first (an abort,
    # whose setpoints the autopilot no longer takes): either way the vehicle is handed over within that second
    after = names[names.index("hold") :]
    assert after in (["hold", "pilot", "done"], ["hold", "abort", "pilot", "done"]), names
    if "abort" in after:
        abort = next(p for p in phases if p["phase"] == "abort")
        assert "contact_lost" in abort["why"], abort
    pilot = next(p for p in phases if p["phase"] == "pilot")
    assert f"the autopilot left the attitude mode in {after[-3]}" in pilot["why"], pilot
    assert phases[-1]["why"] == "landed and disarmed by the autopilot / pilot"
    sps = _setpoints(records)
    handed_t = pilot["t_vehicle_s"]
    after = [s for s in sps if s["fields"]["time_boot_ms"] / 1e3 > handed_t + 1e-6]
    assert after == [], f"{len(after)} setpoints sent after the hand-over"
    # up to the hand-over, in the air: never a cut of thrust (pressing down on the slope the collective is about
    # half the hover's); the last setpoint sent is as high as the hold's
    cycles = [r.payload for r in records if r.topic == CONTROL_CYCLE]
    hold = [c["throttle"] for c in cycles if c["phase"] == "hold"]
    assert hold and min(hold) > 0.5 * sorted(hold)[len(hold) // 2]
    assert sps and sps[-1]["fields"]["thrust"] >= min(hold) - 1e-9
    assert not any(c["setpoint_sent"] for c in cycles if c["phase"] in ("pilot", "done"))


# ---- a companion restarted in the air ----------------------------------------------------------------------------


def test_a_companion_restarted_in_the_air_stays_passive_and_sends_no_setpoint(tmp_path: Path) -> None:
    with _rig(tmp_path) as rig:
        gcs = rig.ground_station()
        first, _, text1 = rig.companion()
        _wait_for_line(text1, "phase goto_standoff", first)
        first.kill()  # a crash in the air: the vehicle stays armed in GUIDED_NOGPS
        first.wait(timeout=10.0)
        second, log2, text2 = rig.companion()
        _wait_for_line(text2, "phase pilot", second, 60.0)
        time.sleep(2.0)  # it watches a while: nothing goes out
        assert second.poll() is None
        _command(gcs, MAV_CMD_NAV_LAND)  # the pilot lands it
        code, _ = _exit_within(second, time.monotonic(), FLIGHT_TIMEOUT_S)
    assert code == 3
    assert "found armed at start" in text2.read_text()
    records, truncated = _records(log2)
    assert not truncated
    assert _setpoints(records) == []
    assert [p["phase"] for p in _phases(records)][-2:] == ["pilot", "done"]
    servo = [
        r
        for r in records
        if r.topic == MAVLINK_TX and r.payload["type"] == "COMMAND_LONG" and r.payload["fields"]["command"] == 183
    ]
    assert servo == [], "the arm is not the restarted companion's to move (no DO_SET_SERVO)"


# ---- the flight-controller link dies -----------------------------------------------------------------------------


@pytest.mark.parametrize("clock", ["lockstep", "paced"])
def test_link_death_ends_the_companion_within_15_s_with_a_complete_log(tmp_path: Path, clock: str) -> None:
    # paced at real time, the vehicle's own pace (at 2x a loaded host starved the loop: hover calibration timed out)
    argv = [] if clock == "lockstep" else ["--realtime"]
    with _rig(tmp_path, *argv) as rig:
        comp, log_path, text = rig.companion()
        _wait_for_line(text, "phase hold", comp)
        rig.sitl.kill()
        t0 = time.monotonic()
        code, waited = _exit_within(comp, t0, 15.0)
    assert waited <= 15.0, f"exited {waited:.1f} s after the link died"
    assert code == 5
    records, truncated = _records(log_path)
    assert not truncated
    names = [p["phase"] for p in _phases(records)]
    assert names[-1] == "link_lost", names
    assert "abort" in names[names.index("hold") :]
    assert "no frame from the autopilot" in text.read_text()


def test_sigterm_with_the_link_dead_ends_the_companion_within_5_s(tmp_path: Path) -> None:
    with _rig(tmp_path) as rig:
        comp, log_path, text = rig.companion()
        _wait_for_line(text, "phase hold", comp)
        rig.sitl.kill()
        time.sleep(1.0)
        comp.terminate()
        code, waited = _exit_within(comp, time.monotonic(), 5.0)
    assert waited <= 5.0, f"exited {waited:.1f} s after SIGTERM"
    assert code == 3
    _, truncated = _records(log_path)
    assert not truncated
    assert "SIGTERM: aborting" in text.read_text()


# ---- a busy host ---------------------------------------------------------------------------------------------------


def test_a_busy_host_does_not_end_a_good_flight(tmp_path: Path) -> None:
    """Two CPU-bound processes beside the rehearsal on a 2-core machine: cycles come late, the flight holds."""
    busy = [subprocess.Popen([PY, "-c", "while True: pass"]) for _ in range(2)]
    try:
        cmd = [PY, "-m", "companion.cli", "rehearse", "--out", str(tmp_path / "run"), "--no-gcs", "--json"]
        proc = subprocess.run(cmd, capture_output=True, timeout=FLIGHT_TIMEOUT_S * 2, check=False)
    finally:
        for b in busy:
            stop_process(b, 2.0)
    summary = json.loads(proc.stdout)
    assert summary["passed"], summary["failures"]
    assert summary["aborts"] == []


# ---- the operator flow: a pilot takes off, hands over, takes back -------------------------------------------------

GUIDED, LOITER, LAND, GUIDED_NOGPS = 4, 5, 9, 20
MAV_CMD_DO_SET_MODE, MAV_CMD_NAV_TAKEOFF, MAV_CMD_COMPONENT_ARM_DISARM = 176, 22, 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511


def _pilot_command(conn: Any, command: int, *params: float, timeout_s: float = 40.0) -> None:
    """COMMAND_LONG to 1/1, re-sent until ACCEPTED (ArduPilot refuses arming in its first seconds after boot)."""
    p = [*params, *([0.0] * (7 - len(params)))]
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        conn.mav.heartbeat_send(6, 8, 0, 0, 4)
        conn.mav.command_long_send(1, 1, command, 0, *p)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if ack is not None and ack.command == command:
            if ack.result == 0:
                return
            last = ack.result
            time.sleep(0.5)
    pytest.fail(f"command {command} {params} not accepted within {timeout_s} s (last result {last})")


def _altitude_m(conn: Any, timeout_s: float = 5.0) -> float:
    msg = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=timeout_s)
    assert msg is not None, "no LOCAL_POSITION_NED at the ground station"
    return -float(msg.z)


def _climb_to(conn: Any, height_m: float, timeout_s: float, stick: bool) -> float:
    """Until the vehicle is `height_m` above where it started (LOITER: the pilot's throttle stick up, then
    centred); returns the height reached."""
    ground = _altitude_m(conn)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if stick:  # RC_CHANNELS_OVERRIDE on channel 3 (65535: channels left alone)
            conn.mav.rc_channels_override_send(1, 1, 65535, 65535, 1800, 65535, 65535, 65535, 65535, 65535)
        h = _altitude_m(conn) - ground
        if h >= height_m:
            if stick:
                conn.mav.rc_channels_override_send(1, 1, 65535, 65535, 1500, 65535, 65535, 65535, 65535, 65535)
            return h
    pytest.fail(f"the vehicle did not climb {height_m} m within {timeout_s} s")


class Pilot:
    """The safety pilot's ground station: modes, arming, take-off, as each autopilot takes them."""

    def __init__(self, conn: Any, flavor: str) -> None:
        self.conn, self.flavor = conn, flavor

    def mode(self, name: str) -> None:
        if self.flavor == "ardupilot":
            number = {"guided": GUIDED, "loiter": LOITER, "land": LAND, "attitude": GUIDED_NOGPS}[name]
            _pilot_command(self.conn, MAV_CMD_DO_SET_MODE, 1, number)
        else:  # PX4: main mode, sub mode (AUTO.LOITER = 4.3, OFFBOARD = 6)
            main, sub = {"loiter": (4, 3), "attitude": (6, 0), "land": (4, 6)}[name]
            _pilot_command(self.conn, MAV_CMD_DO_SET_MODE, 1, main, sub)

    def take_off(self, how: str) -> None:
        _pilot_command(self.conn, MAV_CMD_SET_MESSAGE_INTERVAL, 32, 100_000)  # the pilot's own position stream
        if how == "guided":  # ArduPilot GUIDED + NAV_TAKEOFF; PX4 AUTO.LOITER + NAV_TAKEOFF (AUTO.TAKEOFF)
            self.mode("guided" if self.flavor == "ardupilot" else "loiter")
            _pilot_command(self.conn, MAV_CMD_COMPONENT_ARM_DISARM, 1)
            _pilot_command(self.conn, MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5)
            assert _climb_to(self.conn, 1.3, 60.0, stick=False) >= 1.3
        else:  # ArduPilot LOITER on the throttle stick
            self.mode("loiter")
            _pilot_command(self.conn, MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert _climb_to(self.conn, 1.3, 60.0, stick=True) >= 1.3


@pytest.mark.parametrize(
    ("flavor", "takeoff_mode", "take_back_in"),
    [("ardupilot", "guided", "hover"), ("ardupilot", "loiter", "hold"), ("px4", "guided", "hover")],
)
def test_the_operator_flow_ends_when_the_pilot_takes_back_control(
    tmp_path: Path, flavor: str, takeoff_mode: str, take_back_in: str
) -> None:
    """Issue 11, findings 1 and 5: the pilot takes off (ArduPilot: GUIDED with NAV_TAKEOFF, or LOITER on the throttle
    stick; PX4: NAV_TAKEOFF), hands over (GUIDED_NOGPS / OFFBOARD), the companion flies its task, the pilot takes
    back control (LOITER) and lands. Before the hand-over the companion sends nothing to ArduPilot (its old idle
    stream held the vehicle at 0.09 m in GUIDED); a take-back after the completed task ends with exit 0, one
    mid-hold with exit 3."""
    extra = yaml.safe_dump({"mission": {"takeoff": False, "land_after": False}}, default_flow_style=True)
    with _rig(tmp_path, "--flavor", flavor, "--companion-extra", extra) as rig:
        pilot = Pilot(rig.ground_station(), flavor)
        comp, log_path, text = rig.companion()
        _wait_for_line(text, "phase arm", comp)
        pilot.take_off(takeoff_mode)
        time.sleep(1.0)
        assert comp.poll() is None and "phase calibrate" not in text.read_text()  # it waits for the hand-over
        pilot.mode("attitude")
        _wait_for_line(text, f"phase {take_back_in}", comp)
        pilot.mode("loiter")
        _wait_for_line(text, "phase pilot", comp, 30.0)
        pilot.mode("land")
        code, _ = _exit_within(comp, time.monotonic(), FLIGHT_TIMEOUT_S)
    assert code == (0 if take_back_in == "hover" else 3)
    records, truncated = _records(log_path)
    assert not truncated
    names = [p["phase"] for p in _phases(records)]
    assert names[-3:] == [take_back_in, "pilot", "done"], names
    engaged = next(p for p in _phases(records) if p["phase"] == "calibrate")
    sps = _setpoints(records)
    before = [sp for sp in sps if sp["fields"]["time_boot_ms"] / 1e3 < engaged["t_vehicle_s"] - 0.05]
    if flavor == "ardupilot":
        assert before == []  # ArduPilot applies SET_ATTITUDE_TARGET in GUIDED too: nothing before the hand-over
    else:
        assert before  # PX4 needs the stream before OFFBOARD and ignores it in the other modes
    handed = next(p for p in _phases(records) if p["phase"] == "pilot")["t_vehicle_s"]
    assert sps and max(sp["fields"]["time_boot_ms"] for sp in sps) / 1e3 <= handed + 1e-6


def test_the_operator_stop_is_refused_while_the_companion_flies(tmp_path: Path) -> None:
    # `uam rehearse --start hover`'s operator ends the companion once the pilot has the vehicle back; in flight a
    # stop is an abort (a signal's business), never a quiet exit that leaves the vehicle without setpoints
    from companion.app import CompanionApp
    from companion.config import config_from_mapping
    from companion.mission import Phase

    config = config_from_mapping({"link": {"endpoint": "udpout:127.0.0.1:9"}, "log": {"dir": str(tmp_path)}})
    app = CompanionApp(config, "", "companion.yaml", tmp_path / "run" / "flight.mcap")
    app.mission._enter(Phase.HOLD, 10.0)
    assert app.stop("test") is False and not app._stop.is_set()
    app.mission._enter(Phase.PILOT, 11.0)
    assert app.stop("the pilot has the vehicle back") is True and app._stop.is_set()

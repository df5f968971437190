"""End to end: `uam fly` over real MAVLink against `uam sitl` (issue 4, acceptance, second bullet).

Every test runs the real processes on loopback UDP (lockstep SITL, no ground station): config rejection before
anything is sent, the GUID_OPTIONS refusal, the safety triggers (stale telemetry, NaN attitude, operator abort by
MAVLink and by signal, excess force), the MCAP file's completeness read back with the mcap library, and a SIGKILL
mid-hold. The faults on the wire are made by `MavProxy`, a UDP proxy between the companion and the SITL that decodes
the frames with pymavlink and re-encodes what it changes (so the CRC is right). Contact loss by moving the target
away needs a SITL feature that is not there yet and is not tested here.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.records import Schema
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion import rehearse
from companion.log.reader import LogRecord, read_log_report
from companion.log.topics import CONTROL_CYCLE, EVENTS, MAVLINK_RX, MAVLINK_TX, MISSION_PHASE, SAFETY_EVENT, TF, TOPICS
from sitl.loopback import free_udp_port

PY = sys.executable
FLIGHT_TIMEOUT_S = 120.0  # wall time of one whole flight; ~10-20 s here, generous for a loaded CI machine
HOLD_T_S = 35.0  # simulated time inside the hold phase on defaults (hold starts at ~34.3 s and lasts 5 s)
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_USER_1 = 31010
COMPANION_SYSTEM, COMPANION_COMPONENT = 1, 191  # the companion's default source ids (link config)
ATTITUDE_TYPES = frozenset({"ATTITUDE", "ATTITUDE_QUATERNION"})
# topics the companion writes only when something happens: the safety topic only on an abort
WRITTEN_ONLY_ON_ABORT = frozenset({SAFETY_EVENT})


# ---- helpers: processes and logs --------------------------------------------------------------------------------


def _rehearse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    rehearse.add_arguments(p)
    return p.parse_args(argv)


def _rehearse(out: Path, *extra: str) -> tuple[dict[str, Any], int]:
    """`uam rehearse --out OUT --no-gcs --json EXTRA...` as a process: (summary, exit status)."""
    cmd = [PY, "-m", "companion.cli", "rehearse", "--out", str(out), "--no-gcs", "--json", *extra]
    proc = subprocess.run(cmd, capture_output=True, timeout=FLIGHT_TIMEOUT_S + 60.0, check=False)
    assert proc.stdout, f"no summary printed; stderr:\n{proc.stderr.decode(errors='replace')[-3000:]}"
    return json.loads(proc.stdout), proc.returncode


def _records(path: Path) -> tuple[list[LogRecord], bool]:
    return read_log_report(path)


def _topic(records: list[LogRecord], topic: str) -> list[dict[str, Any]]:
    return [r.payload for r in records if r.topic == topic]


def _phases(records: list[LogRecord]) -> list[str]:
    return [p["phase"] for p in _topic(records, MISSION_PHASE)]


def _after(seq: list[str], first: str) -> list[str]:
    assert first in seq, f"{first!r} not in {seq}"
    return seq[seq.index(first) + 1 :]


def wait_for_line(path: Path, text: str, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    """Until `text` is in the file at `path`; fails with its tail when the process ends or time is up."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    tail = path.read_text(errors="replace")[-3000:] if path.exists() else "(no log)"
    pytest.fail(f"{text!r} not seen in {path} (process status {proc.poll()}):\n{tail}")


@contextlib.contextmanager
def _flight(out: Path, argv: list[str] | None = None) -> Iterator[tuple[subprocess.Popen[bytes], Path]]:
    """SITL and companion started as `uam rehearse` does (its configs, its `_process`), so the test has the pid."""
    out.mkdir(parents=True, exist_ok=True)
    args = _rehearse_args(["--no-gcs", *(argv or [])])
    sitl_cfg, comp_cfg = rehearse.build_configs(args, free_udp_port(), free_udp_port())
    (out / "sitl.yaml").write_text(yaml.safe_dump(sitl_cfg, sort_keys=False))
    (out / "companion.yaml").write_text(yaml.safe_dump(comp_cfg, sort_keys=False))
    log_path = out / "flight.mcap"
    with rehearse._process([PY, "-m", "companion.cli", "sitl", "--config", str(out / "sitl.yaml")], out / "sitl.log"):
        cmd = [PY, "-m", "companion.cli", "fly", "--config", str(out / "companion.yaml"), "--log", str(log_path)]
        with rehearse._process(cmd, out / "companion.log") as comp:
            yield comp, log_path


# ---- the proxy --------------------------------------------------------------------------------------------------

# hook(proxy, direction, message) -> None (forward unchanged), [] (drop) or a list of replacement frames (bytes)
Hook = Callable[["MavProxy", str, Any], list[bytes] | None]


def reencode(msg: Any, **fields: Any) -> bytes:
    """`msg` with some fields changed, packed again by pymavlink under the sender's ids and sequence number."""
    values = {name: getattr(msg, name) for name in msg.get_fieldnames()}
    values.update(fields)
    new = type(msg)(**values)
    mav = mavlink2.MAVLink(None, srcSystem=msg.get_srcSystem(), srcComponent=msg.get_srcComponent())
    mav.seq = msg.get_seq()
    return bytes(new.pack(mav))


class MavProxy:
    """UDP proxy between the companion (`udpout` to `port`) and the SITL (`udpin` on `sitl_port`).

    One thread, `select` on two sockets: datagrams from the companion go "up" to the SITL from a socket of our own
    (the SITL answers to it), the SITL's answers go "down" to the companion's address. Each datagram is decoded with
    pymavlink; `hook` sees every message and may drop or replace it. `t_sim_s` is the newest `time_boot_ms` seen
    going down (the simulated time); messages from the companion for which `keep_up` is true are kept in
    `seen_up`. An exception in the hook is recorded in `errors` and the message forwarded unchanged."""

    def __init__(self, sitl_port: int, hook: Hook | None = None, keep_up: Callable[[Any], bool] | None = None) -> None:
        self.sitl_addr = ("127.0.0.1", sitl_port)
        self.hook = hook
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        for s in (self.front, self.back):
            s.setblocking(False)
        self.port = int(self.front.getsockname()[1])
        self.companion_addr: tuple[str, int] | None = None
        self.parsers = {d: mavlink2.MAVLink(None) for d in ("up", "down")}
        for p in self.parsers.values():
            p.robust_parsing = True
        self.t_sim_s = 0.0
        self.counts: dict[tuple[str, str], int] = {}
        self.dropped: dict[str, int] = {}
        self.errors: list[str] = []
        self.seen_up: list[Any] = []  # messages from the companion the test asked to keep (see keep_up)
        self.keep_up = keep_up
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mav-proxy", daemon=True)

    def __enter__(self) -> MavProxy:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.front.close()
        self.back.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for s in ready:
                while True:
                    try:
                        data, addr = s.recvfrom(65536)
                    except (BlockingIOError, ConnectionRefusedError):
                        break
                    if s is self.front:
                        self.companion_addr = addr
                        out = self._filter("up", data)
                        # a peer not (yet, or no longer) listening: UDP loses the datagram, as a radio would
                        if out:
                            with contextlib.suppress(ConnectionRefusedError):
                                self.back.sendto(out, self.sitl_addr)
                    else:
                        out = self._filter("down", data)
                        if out and self.companion_addr is not None:
                            with contextlib.suppress(ConnectionRefusedError):
                                self.front.sendto(out, self.companion_addr)

    def _filter(self, direction: str, data: bytes) -> bytes:
        try:
            msgs = self.parsers[direction].parse_buffer(data) or []
        except Exception as exc:  # a frame pymavlink cannot parse is forwarded untouched and noted
            self.errors.append(f"{direction}: {type(exc).__name__}: {exc}")
            return data
        changed = False
        frames: list[bytes] = []
        for m in msgs:
            kind = m.get_type()
            self.counts[(direction, kind)] = self.counts.get((direction, kind), 0) + 1
            if direction == "down" and hasattr(m, "time_boot_ms") and kind != "BAD_DATA":
                self.t_sim_s = max(self.t_sim_s, m.time_boot_ms / 1000.0)
            if direction == "up" and self.keep_up is not None and self.keep_up(m):
                self.seen_up.append(m)
            repl = None
            if self.hook is not None:
                try:
                    repl = self.hook(self, direction, m)
                except Exception as exc:
                    self.errors.append(f"hook on {direction} {kind}: {type(exc).__name__}: {exc}")
            if repl is None:
                frames.append(bytes(m.get_msgbuf()))
            else:
                changed = True
                if not repl:
                    self.dropped[kind] = self.dropped.get(kind, 0) + 1
                frames.extend(repl)
        if not changed:
            return data
        if sum(len(m.get_msgbuf()) for m in msgs) != len(data):
            self.errors.append(f"{direction}: a changed datagram held bytes outside its frames")
        return b"".join(frames)


def _proxied_rehearsal(
    out: Path, hook: Hook, keep_up: Callable[[Any], bool] | None = None
) -> tuple[dict[str, Any], int, MavProxy]:
    """`uam rehearse` with the SITL on a fixed port and the companion sent to the proxy in front of it."""
    sitl_port, gcs_port = free_udp_port(), free_udp_port()
    with MavProxy(sitl_port, hook, keep_up) as proxy:
        endpoint = yaml.safe_dump({"link": {"endpoint": f"udpout:127.0.0.1:{proxy.port}"}}, default_flow_style=True)
        summary, code = _rehearse(
            out,
            "--companion-port",
            str(sitl_port),
            "--gcs-port",
            str(gcs_port),
            "--companion-extra",
            endpoint,
        )
    return summary, code, proxy


# ---- 1. config errors --------------------------------------------------------------------------------------------


def _base_config(port: int) -> dict[str, Any]:
    _, comp = rehearse.build_configs(_rehearse_args(["--no-gcs"]), port, free_udp_port())
    return comp


@contextlib.contextmanager
def _fake_autopilot() -> Iterator[socket.socket]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.05)
    try:
        yield s
    finally:
        s.close()


def _bytes_received(s: socket.socket, wait_s: float) -> int:
    n = 0
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        try:
            n += len(s.recv(65536))
        except TimeoutError:
            continue
    return n


def _fly(config: Path, log: Path, timeout_s: float = 60.0) -> subprocess.CompletedProcess[bytes]:
    cmd = [PY, "-m", "companion.cli", "fly", "--config", str(config), "--log", str(log)]
    return subprocess.run(cmd, capture_output=True, timeout=timeout_s, check=False)


def _write_bad(path: Path, base: dict[str, Any], case: str) -> tuple[Path, list[str]]:
    """The bad config file for `case` and the words its error message must contain."""
    if case == "unknown_key":
        base["safety"] = {**base["safety"], "force_max_nn": 20.0}
        path.write_text(yaml.safe_dump(base))
        return path, ["force_max_nn"]
    if case == "out_of_range":
        base["safety"] = {**base["safety"], "tilt_max_deg": 120.0}
        path.write_text(yaml.safe_dump(base))
        return path, ["tilt_max_deg", "120"]
    if case == "missing_file":
        return path.with_name("no-such-config.yaml"), ["no-such-config.yaml"]
    if case == "invalid_yaml":
        text = yaml.safe_dump(base) + "safety: {force_max_n: [20.0\n"
        path.write_text(text)
        return path, [path.name]
    raise ValueError(case)


@pytest.mark.parametrize("case", ["unknown_key", "out_of_range", "missing_file", "invalid_yaml"])
def test_config_error_rejected_before_anything_is_sent(tmp_path: Path, case: str) -> None:
    with _fake_autopilot() as autopilot:
        port = int(autopilot.getsockname()[1])
        config, words = _write_bad(tmp_path / "bad.yaml", _base_config(port), case)
        log = tmp_path / "flight.mcap"
        proc = _fly(config, log)
        stderr = proc.stderr.decode(errors="replace")
        assert proc.returncode == 2, stderr
        for w in words:
            assert w in stderr, f"{w!r} not named in: {stderr}"
        assert _bytes_received(autopilot, 1.0) == 0
        assert not log.exists()


def test_valid_config_does_reach_the_fake_autopilot(tmp_path: Path) -> None:
    """The control for the test above: the same harness with a good config does see the companion's bytes."""
    with _fake_autopilot() as autopilot:
        port = int(autopilot.getsockname()[1])
        config = tmp_path / "good.yaml"
        good = _base_config(port)
        good["autopilot"]["link_timeout_s"] = 1.0  # no autopilot will answer: give up soon after the first bytes
        config.write_text(yaml.safe_dump(good))
        cmd = [PY, "-m", "companion.cli", "fly", "--config", str(config), "--log", str(tmp_path / "flight.mcap")]
        with rehearse._process(cmd, tmp_path / "companion.log") as proc:
            data = b""
            deadline = time.monotonic() + 30.0
            while not data and time.monotonic() < deadline and proc.poll() is None:
                with contextlib.suppress(TimeoutError):
                    data = autopilot.recv(65536)
        msgs = mavlink2.MAVLink(None).parse_buffer(data) or []
        assert msgs and msgs[0].get_srcSystem() == COMPANION_SYSTEM
        assert msgs[0].get_srcComponent() == COMPANION_COMPONENT


def test_signal_before_the_autopilot_answers_exits_promptly(tmp_path: Path) -> None:
    with _fake_autopilot() as autopilot:
        config = tmp_path / "good.yaml"
        config.write_text(yaml.safe_dump(_base_config(int(autopilot.getsockname()[1]))))
        cmd = [PY, "-m", "companion.cli", "fly", "--config", str(config), "--log", str(tmp_path / "flight.mcap")]
        with rehearse._process(cmd, tmp_path / "companion.log") as proc:
            autopilot.settimeout(30.0)
            assert autopilot.recv(65536)  # the companion is up and waiting for a HEARTBEAT
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=15.0)
            waited_s = time.monotonic() - t0
        assert proc.returncode is not None and waited_s < 3.0, f"exited {waited_s:.1f} s after SIGTERM"


# ---- 6. (fixture) one default rehearsal, used by several tests --------------------------------------------------


@pytest.fixture
def default_flight(default_udp_flight: tuple[dict[str, Any], int, Path]) -> tuple[dict[str, Any], int, Path]:
    return default_udp_flight  # `uam rehearse --no-gcs --json`, flown once for the session (tests/conftest.py)


ON_THE_DEFAULT_FLIGHT = pytest.mark.xdist_group("default-udp-flight")  # one worker flies it for all its readers


@ON_THE_DEFAULT_FLIGHT
def test_default_flight_passes(default_flight: tuple[dict[str, Any], int, Path]) -> None:
    summary, code, _ = default_flight
    assert code == 0 and summary["passed"], summary["failures"]
    assert summary["aborts"] == []
    assert [p["phase"] for p in summary["phase_log"]][-1] == "done"


@ON_THE_DEFAULT_FLIGHT
def test_default_flight_arms_with_command_400(default_flight: tuple[dict[str, Any], int, Path]) -> None:
    """The control for the GUID_OPTIONS test: a flight that arms shows COMMAND_LONG 400 in /mavlink/tx."""
    _, _, out = default_flight
    records, _ = _records(out / "flight.mcap")
    tx = _topic(records, MAVLINK_TX)
    arms = [p for p in tx if p["type"] == "COMMAND_LONG" and p["fields"]["command"] == MAV_CMD_COMPONENT_ARM_DISARM]
    assert arms and arms[0]["fields"]["param1"] == 1.0


@ON_THE_DEFAULT_FLIGHT
def test_default_flight_takes_off_without_wind_up(default_flight: tuple[dict[str, Any], int, Path]) -> None:
    """Issue 11, finding 3: the climb's reference starts at lift-off, after the autopilot's spool-up (the SITL holds
    the motors at their minimum ~2 s after arming, as ArduPilot does). Before: lift-off at 1.7 m/s against a
    planned 0.6 m/s peak, the z error -0.46 .. +0.41 m."""
    _, _, out = default_flight
    records, _ = _records(out / "flight.mcap")
    phases = _topic(records, MISSION_PHASE)
    takeoff = [c for c in _topic(records, CONTROL_CYCLE) if c["phase"] == "takeoff"]
    ground = [c for c in takeoff if "position_error_m" not in c]  # open-loop thrust ramp, no reference yet
    climb = [c for c in takeoff if "position_error_m" in c]
    assert ground and climb and ground[-1]["t_vehicle_s"] < climb[0]["t_vehicle_s"]
    assert ground[-1]["t_vehicle_s"] - ground[0]["t_vehicle_s"] >= 1.5  # it waited out the spool-up on the ground
    transit = rehearse.build_configs(_rehearse_args(["--no-gcs"]), 1, 2)[1]["mission"].get("transit_speed_m_s", 0.6)
    assert max(c["vel_m_s"][2] for c in climb) <= 1.3 * transit
    assert max(abs(c["position_error_m"][2]) for c in climb) <= 0.15
    assert any(p["phase"] == "takeoff" for p in phases)


class _JsonDecoderFactory(DecoderFactory):
    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        return json.loads if message_encoding == "json" else None


@ON_THE_DEFAULT_FLIGHT
def test_mcap_holds_every_topic(default_flight: tuple[dict[str, Any], int, Path]) -> None:
    _, _, out = default_flight
    with open(out / "flight.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[_JsonDecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = {s.id: s for s in summary.schemas.values()}
        assert set(channels) == set(TOPICS)
        for topic, ch in channels.items():
            assert ch.message_encoding == "json"
            assert schemas[ch.schema_id].name == TOPICS[topic].schema_name
            assert schemas[ch.schema_id].encoding == "jsonschema"
        assert schemas[channels[EVENTS].schema_id].name == "foxglove.Log"
        assert schemas[channels[TF].schema_id].name == "foxglove.FrameTransform"
        counts = {c.topic: summary.statistics.channel_message_counts.get(i, 0) for i, c in summary.channels.items()}
        written = {t for t, n in counts.items() if n > 0}
        assert written == set(TOPICS) - WRITTEN_ONLY_ON_ABORT, counts
        cycles = [m for _, _, _, m in reader.iter_decoded_messages(topics=[CONTROL_CYCLE], log_time_order=False)]
        assert len(cycles) == counts[CONTROL_CYCLE]
        for key in ("t_vehicle_s", "phase", "force_ref_n", "truth_normal_force_n"):
            assert all(key in c for c in cycles), key
        # the controller's channels exist in every cycle it runs (a reference and a state), e.g. all contact phases
        contact = [c for c in cycles if c["phase"] in ("contact", "ramp", "hold", "release")]
        assert contact and all(set(c["channels"]) == {"x", "y", "z"} for c in contact)
        assert {"s", "e", "u", "u_eq", "u_sw", "saturated", "weight_norm"} <= set(contact[0]["channels"]["x"])
        assert all("channels" not in c for c in cycles if c["phase"] == "wait_link")
        hold = [c for c in cycles if c["phase"] == "hold"]
        assert len(hold) >= 400  # 5 s at 100 Hz
        assert all(abs(c["truth_normal_force_n"] - 10.0) < 0.5 for c in hold)
        tfs = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[TF])][:5]
        q = tfs[0]["rotation"]
        assert math.isclose(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2, 1.0, rel_tol=1e-6)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert {"config", "version"} <= set(meta)
        assert meta["version"]["pymavlink"] and meta["version"]["mcap"]


# ---- 2. ArduPilot without GUID_OPTIONS bit 3 ---------------------------------------------------------------------


def test_ardupilot_without_thrust_option_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "run"
    summary, code = _rehearse(out, "--sitl-extra", "{autopilot: {param_values: {GUID_OPTIONS: 0}}}")
    assert code != 0 and not summary["passed"]
    assert summary["exit_code"] == 4
    records, truncated = _records(out / "flight.mcap")
    assert not truncated
    events = [r for r in records if r.topic == EVENTS]
    assert events and all(r.schema_name == "foxglove.Log" for r in events)
    assert any("GUID_OPTIONS" in r.payload["message"] for r in events)
    assert _phases(records)[-1] == "failed"
    tx = _topic(records, MAVLINK_TX)
    assert tx  # the companion did talk (heartbeats, the parameter read)
    assert not [p for p in tx if p["type"] == "COMMAND_LONG" and p["fields"]["command"] == MAV_CMD_COMPONENT_ARM_DISARM]


# ---- 3. faults on the wire, through the proxy --------------------------------------------------------------------


def _assert_abort_after_hold(records: list[LogRecord], cause: str, not_before_s: float) -> None:
    """The first safety event has `cause`, in hold, not before `not_before_s` (vehicle time), and the mission
    went to the abort after the hold."""
    events = _topic(records, SAFETY_EVENT)
    assert events, "no /safety/event record"
    assert events[0]["cause"] == cause, events
    assert events[0]["phase"] == "hold"
    assert events[0]["t_vehicle_s"] >= not_before_s
    assert "abort" in _after(_phases(records), "hold")


def test_stale_attitude_aborts(tmp_path: Path) -> None:
    """No attitude from t = 34 s until 1 s of simulated time or 8 s of wall time have passed, then the stream comes
    back. In lockstep the simulation barely moves without fresh attitude (the companion's deadline is 50 periods
    there, the SITL's guard 0.2 s), so the 5 s wall-time limit of the rehearsal config and the 0.3 s vehicle-time
    limit both come due after ~5 s of wall time: 8 s leaves room for either."""
    gap: dict[str, float] = {}

    def hook(proxy: MavProxy, direction: str, m: Any) -> list[bytes] | None:
        if direction != "down" or m.get_type() not in ATTITUDE_TYPES or proxy.t_sim_s < HOLD_T_S:
            return None
        if "t_sim_s" not in gap:
            gap.update(t_sim_s=proxy.t_sim_s, wall_s=time.monotonic())
        if proxy.t_sim_s < gap["t_sim_s"] + 1.0 and time.monotonic() < gap["wall_s"] + 8.0:
            return []
        return None

    summary, code, proxy = _proxied_rehearsal(tmp_path / "run", hook)
    assert proxy.errors == []
    assert proxy.dropped.get("ATTITUDE", 0) >= 10
    records, _ = _records(tmp_path / "run" / "flight.mcap")
    # stamped with the last attitude sample received, just before the gap
    _assert_abort_after_hold(records, "telemetry_stale", gap["t_sim_s"] - 0.05)
    ev = _topic(records, SAFETY_EVENT)[0]
    assert ev["t_vehicle_s"] <= gap["t_sim_s"]
    assert "attitude_age" in ev["message"]
    # blind for blind_handover_s in the abort: handed to the autopilot's land mode, which landed it
    assert _after(_phases(records), "abort")[-2:] == ["land", "done"]
    land = next(p for p in _topic(records, MISSION_PHASE) if p["phase"] == "land")
    assert "no valid position" in land["why"] and "handing over to the autopilot's land mode" in land["why"]
    assert summary["exit_code"] == 3 and code != 0


def test_nan_attitude_aborts(tmp_path: Path) -> None:
    replaced: list[float] = []

    def hook(proxy: MavProxy, direction: str, m: Any) -> list[bytes] | None:
        if direction == "down" and m.get_type() == "ATTITUDE" and not replaced and m.time_boot_ms >= HOLD_T_S * 1e3:
            replaced.append(m.time_boot_ms / 1e3)
            frame = reencode(m, roll=math.nan)
            back = mavlink2.MAVLink(None).parse_buffer(frame)  # the CRC is right: pymavlink takes it back
            assert back is not None and back[0].get_type() == "ATTITUDE" and math.isnan(back[0].roll)
            return [frame]
        return None

    summary, code, proxy = _proxied_rehearsal(tmp_path / "run", hook)
    assert proxy.errors == [] and len(replaced) == 1
    records, _ = _records(tmp_path / "run" / "flight.mcap")
    rx_nan = [p for p in _topic(records, MAVLINK_RX) if p["type"] == "ATTITUDE" and "roll" in p["non_finite_fields"]]
    assert len(rx_nan) == 1 and rx_nan[0]["fields"]["time_boot_ms"] == round(replaced[0] * 1e3)
    _assert_abort_after_hold(records, "non_finite_telemetry", replaced[0])
    ev = _topic(records, SAFETY_EVENT)[0]
    assert replaced[0] <= ev["t_vehicle_s"] <= replaced[0] + 0.05  # the next cycle at the latest
    assert _after(_phases(records), "abort")[-3:] == ["return", "land", "done"]
    assert summary["exit_code"] == 3 and code != 0


def test_operator_abort_over_mavlink(tmp_path: Path) -> None:
    sent: list[float] = []

    def hook(proxy: MavProxy, direction: str, m: Any) -> list[bytes] | None:
        if direction == "down" and not sent and m.get_type() == "ATTITUDE" and m.time_boot_ms >= HOLD_T_S * 1e3:
            # as if the flight controller (1/1) had routed it from a ground station, addressed to the companion
            mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
            cmd = mav.command_long_encode(COMPANION_SYSTEM, COMPANION_COMPONENT, MAV_CMD_USER_1, 0, 0, 0, 0, 0, 0, 0, 0)
            sent.append(m.time_boot_ms / 1e3)
            return [bytes(m.get_msgbuf()), bytes(cmd.pack(mav))]
        return None

    summary, code, proxy = _proxied_rehearsal(tmp_path / "run", hook, keep_up=lambda m: m.get_type() == "COMMAND_ACK")
    assert proxy.errors == [] and len(sent) == 1
    acks = [m for m in proxy.seen_up if m.command == MAV_CMD_USER_1]
    assert len(acks) == 1 and acks[0].result == 0
    assert (acks[0].target_system, acks[0].target_component) == (1, 1)
    records, _ = _records(tmp_path / "run" / "flight.mcap")
    tx_acks = [p for p in _topic(records, MAVLINK_TX) if p["type"] == "COMMAND_ACK"]
    assert [(p["fields"]["command"], p["fields"]["result"]) for p in tx_acks] == [(MAV_CMD_USER_1, 0)]
    _assert_abort_after_hold(records, "operator", sent[0])
    ev = _topic(records, SAFETY_EVENT)[0]
    assert sent[0] <= ev["t_vehicle_s"] <= sent[0] + 0.05
    assert "31010" in ev["message"]
    assert _after(_phases(records), "abort")[-3:] == ["return", "land", "done"]
    assert summary["exit_code"] == 3 and code != 0


# ---- 4. operator abort by signal ---------------------------------------------------------------------------------


def test_sigint_mid_hold_aborts_and_exits_within_5_s(tmp_path: Path) -> None:
    """The signal starts the operator abort (release, back off) and ends the program within 5 s of wall time,
    leaving the vehicle to the autopilot's setpoint timeout (the issue's bound on every ending)."""
    with _flight(tmp_path) as (comp, log_path):
        wait_for_line(tmp_path / "companion.log", "phase hold", comp, FLIGHT_TIMEOUT_S)
        comp.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        code = comp.wait(timeout=FLIGHT_TIMEOUT_S)
        waited = time.monotonic() - t0
    assert code == 3
    assert waited <= 5.0, f"exited {waited:.1f} s after SIGINT"
    records, truncated = _records(log_path)
    assert not truncated
    hold_t = [p["t_vehicle_s"] for p in _topic(records, MISSION_PHASE) if p["phase"] == "hold"]
    _assert_abort_after_hold(records, "operator", hold_t[0])
    assert "SIGINT" in _topic(records, SAFETY_EVENT)[0]["message"]
    # it stops SIGNAL_EXIT_S of wall time after the signal, somewhere in the abort's own sequence (release and back
    # off, then the return to land): how far it got depends on the host's speed (lockstep runs faster than real time)
    after = _after(_phases(records), "hold")
    assert after[0] == "abort" and set(after) <= {"abort", "return", "land"}, after
    # the force was released and the vehicle backing off when it stopped: the last setpoints are out of contact
    cycles = _topic(records, CONTROL_CYCLE)
    assert cycles[-1]["force_ref_n"] == 0.0


# ---- 5. excess force ---------------------------------------------------------------------------------------------


def test_excess_force_on_the_load_cell_aborts(tmp_path: Path) -> None:
    """The real mass is 20 % above the configured one and the load cell is on: until the fusion has learned the
    ratio the vehicle pushes 1.2 x what it estimates. A 1.4 s ramp to 10 N (about the fastest the feasibility check
    accepts here) outruns the fusion (1.5 s time constant), so the cell reads more than an 11 N limit. (The vehicle
    pivots about the tip as it overshoots, and the tip slides: with the slip check on, that lost contact is caught
    first, 3 cm along the surface at 8.7 N; lifted here, so that the load cell's limit is what is shown.)"""
    out = tmp_path / "run"
    summary, code = _rehearse(
        out,
        "--load-cell",
        "--mass-error",
        "0.2",
        "--ramp-s",
        "1.4",
        "--companion-extra",
        "{safety: {force_max_n: 11.0, tip_slip_max_m: 1.0}}",
    )
    records, _ = _records(out / "flight.mcap")
    events = _topic(records, SAFETY_EVENT)
    assert events and events[0]["cause"] == "force_limit", events
    assert events[0]["phase"] in ("ramp", "hold")
    phases = _phases(records)
    assert "abort" in _after(phases, "ramp")
    assert summary["aborts"][0]["cause"] == "force_limit" and code != 0
    # the abort released the force: no cycle after the abort pushes above the limit
    cycles = _topic(records, CONTROL_CYCLE)
    t_abort = events[0]["t_vehicle_s"]
    late = [c["truth_normal_force_n"] for c in cycles if c["t_vehicle_s"] > t_abort + 1.0 and c["truth_normal_force_n"]]
    assert max(late, default=0.0) < 11.0
    # and flown home: before the force was dropped at once, the 1.5 s release kept the vehicle pivoting about the
    # tip until a rotor struck the target ~1 s after the abort (frozen there, pressing 9.5 N: the check above passed)
    assert summary["crash"] is None, summary["crash"]
    assert [p["phase"] for p in summary["phase_log"]][-3:] == ["return", "land", "done"], summary["phase_log"]


# ---- 7. SIGKILL mid-hold -----------------------------------------------------------------------------------------


def test_sigkill_mid_hold_leaves_a_readable_log(tmp_path: Path) -> None:
    with _flight(tmp_path) as (comp, log_path):
        wait_for_line(tmp_path / "companion.log", "phase hold", comp, FLIGHT_TIMEOUT_S)
        # two flush intervals into the hold: at least one flush has ended a chunk with hold cycles in it (1.0 s,
        # the interval itself, left none on disk in a CI run: the flush that would have was due just after the kill)
        time.sleep(2.0)
        os.kill(comp.pid, signal.SIGKILL)
        killed_ns = time.time_ns()
        assert comp.wait(timeout=10.0) == -signal.SIGKILL
    records, truncated = _records(log_path)
    assert truncated
    hold = [r for r in records if r.topic == CONTROL_CYCLE and r.payload["phase"] == "hold"]
    assert hold
    # the wall clock of the writes (publish time; log times follow the vehicle's clock)
    last_ns = max(r.publish_time_ns for r in records)
    assert killed_ns - 1.5e9 <= last_ns <= killed_ns


def test_missing_hardware_stops_at_start_with_a_message(tmp_path: Path) -> None:
    # a servo backend whose library is not installed (smbus2 is not a dependency here): exit 4 with a one-line
    # reason, no traceback, no byte to the vehicle, no flight. (A serial device that is not there is waited for: a
    # USB flight controller's device appears only when it is powered; see the next test.)
    with _fake_autopilot() as autopilot:
        cases = {
            "pca9685": ({"servo": {"backend": "pca9685"}}, "smbus2"),
        }
        for name, (extra, expect) in cases.items():
            config = _base_config(int(autopilot.getsockname()[1]))
            config = {**config, **{k: {**config.get(k, {}), **v} for k, v in extra.items()}}
            path = tmp_path / f"{name}.yaml"
            path.write_text(yaml.safe_dump(config))
            log = tmp_path / f"{name}.mcap"
            proc = subprocess.run(
                [PY, "-m", "companion.cli", "fly", "--config", str(path), "--log", str(log)],
                capture_output=True,
                text=True,
                timeout=30,
            )
            assert proc.returncode == 4, (name, proc.stderr[-2000:])
            assert "cannot start" in proc.stderr and expect in proc.stderr, (name, proc.stderr[-2000:])
            assert "Traceback" not in proc.stderr, (name, proc.stderr[-2000:])
        assert _bytes_received(autopilot, 0.5) == 0


def test_missing_serial_device_is_waited_for_and_a_signal_ends_the_wait(tmp_path: Path) -> None:
    """The flight controller on USB, not powered yet: no /dev/ttyACM0. The companion waits for it (issue 13: 2, 3),
    says so, and stops at once on SIGTERM."""
    config = _base_config(free_udp_port())
    config["link"] = {"endpoint": str(tmp_path / "ttyNOPE") + ",921600"}
    path = tmp_path / "serial.yaml"
    path.write_text(yaml.safe_dump(config))
    cmd = [PY, "-m", "companion.cli", "fly", "--config", str(path), "--log", str(tmp_path / "flight.mcap")]
    with rehearse._process(cmd, tmp_path / "companion.log") as proc:
        wait_for_line(tmp_path / "companion.log", "cannot open", proc, 30.0)
        assert proc.poll() is None  # still waiting
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=15.0)
        waited_s = time.monotonic() - t0
    text = (tmp_path / "companion.log").read_text()
    assert "ttyNOPE" in text and "retrying every" in text and "Traceback" not in text
    assert waited_s < 3.0 and proc.returncode == 3  # stopped by a signal while not flying

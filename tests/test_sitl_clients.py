"""`uam sitl` against real third-party MAVLink clients: MAVSDK (the `mavsdk` 4.x wheel, MAVSDK's C++ core
in-process, driven through `mavsdk.asyncio`) and MAVProxy (a headless subprocess). Both run against the SITL
paced at real time (`--speedup 1`): their timeouts are wall-clock. Each test starts and stops its clients and
checks that no process, thread or socket is left behind; every wait is bounded.

How they connect (both forms work with MAVSDK 4; the tests use one of each):
- ArduPilot: SITL `udpout:127.0.0.1:P`, MAVSDK `udpin://127.0.0.1:P` (MAVSDK listens);
- PX4: SITL `udpin:127.0.0.1:P`, MAVSDK `udpout://127.0.0.1:P` (MAVSDK connects out, its heartbeats tell
  the SITL where to reply);
- MAVProxy: SITL `udpout:127.0.0.1:P`, `mavproxy.py --master=udpin:127.0.0.1:P`, commands on its stdin.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import AsyncGenerator, Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy  # noqa: F401  # imported before any baseline: its BLAS pool starts one thread per core, once
import pytest
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

from sitl.endpoints import mavlink2
from sitl.loopback import Client, free_udp_port, read_log, sitl_process

T = TypeVar("T")
REAL_TIME = ["--speedup", "1", "--arming-settle-s", "0"]
GEAR_HEIGHT_M = 0.20  # x680 preset: the centre of mass sits 0.2 m above the feet on the ground
COPTER_GUIDED_NOGPS, COPTER_LAND = 20, 9
MAV_MODE_FLAG_SAFETY_ARMED = 128


# ---- resource accounting ---------------------------------------------------------------------------------------


def _children() -> set[int]:
    """Live child processes of this process (from /proc)."""
    me, out = os.getpid(), set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        if int(fields[1]) == me:  # zombies too: a child nobody waited for is left behind
            out.add(int(entry))
    return out


def _resources() -> tuple[int, int, set[int]]:
    """(OS threads, open sockets, child processes) of this process: MAVSDK's C++ threads count too."""
    sockets = 0
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            sockets += os.readlink(f"/proc/self/fd/{fd}").startswith("socket:")
    return len(os.listdir("/proc/self/task")), sockets, _children()


@pytest.fixture
def no_leftovers() -> Iterator[None]:
    """Fail the test if it leaves a thread, socket or process behind (after a grace period of up to 10 s)."""
    mavlink2()  # imports the dialect once, before the baseline
    before = _resources()
    yield
    end = time.monotonic() + 10.0  # MAVSDK's C++ threads can take a while to end on a loaded machine
    after = _resources()
    while after != before and time.monotonic() < end:
        time.sleep(0.1)
        after = _resources()
    assert after == before, f"left behind: (threads, sockets, children) {before} -> {after}"


# ---- MAVSDK ----------------------------------------------------------------------------------------------------


async def _first(
    gen: AsyncGenerator[T, None], what: str, timeout_s: float, cond: Callable[[T], bool] | None = None
) -> T:
    """First item of a MAVSDK subscription (satisfying `cond`) within `timeout_s`; unsubscribes after."""
    async with contextlib.aclosing(gen) as items:
        try:
            async with asyncio.timeout(timeout_s):
                async for item in items:
                    if cond is None or cond(item):
                        return item
        except TimeoutError:
            pass
    raise AssertionError(f"MAVSDK: no {what} within {timeout_s} s")


def _mavsdk() -> Mavsdk:
    return Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))


async def _autopilot(mavsdk: Mavsdk, url: str) -> Any:
    await mavsdk.add_any_connection(url)
    system = await mavsdk.first_autopilot(timeout_s=10.0)
    assert system is not None, f"MAVSDK found no autopilot on {url} within 10 s"
    return system


async def _mavsdk_ardupilot(port: int) -> None:
    async with _mavsdk() as mavsdk:
        system = await _autopilot(mavsdk, f"udpin://127.0.0.1:{port}")
        assert await system.autopilot_type() == Autopilot.ARDUPILOT
        assert await system.get_system_id() == 1
        tel, action = TelemetryAsync(system), ActionAsync(system)
        # ArduPilot streams nothing until asked: MAVSDK asks with SET_MESSAGE_INTERVAL
        await tel.set_rate_attitude_euler(50.0)
        await tel.set_rate_position_velocity_ned(20.0)
        armed, mode, euler, pv = await asyncio.gather(
            _first(tel.subscribe_armed(), "armed state", 5.0),
            _first(tel.subscribe_flight_mode(), "flight mode", 5.0),
            _first(tel.subscribe_attitude_euler(), "attitude", 5.0),
            # LOCAL_POSITION_NED starts when the position source is up (5 s of sim time after boot)
            _first(tel.subscribe_position_velocity_ned(), "position", 10.0),
        )
        assert armed is False
        assert mode == FlightMode.STABILIZED  # ArduPilot Copter boots in STABILIZE
        angles = (euler.roll_deg, euler.pitch_deg, euler.yaw_deg)
        assert all(math.isfinite(a) for a in angles), angles
        assert abs(euler.roll_deg) < 2.0 and abs(euler.pitch_deg) < 2.0, angles  # level on its gear
        assert euler.timestamp_us > 0  # ATTITUDE.time_boot_ms: simulation time since boot
        pos, vel = pv.position, pv.velocity
        assert abs(pos.north_m) < 0.05 and abs(pos.east_m) < 0.05
        assert pos.down_m == pytest.approx(-GEAR_HEIGHT_M, abs=0.05)  # NED: up is negative
        assert max(abs(vel.north_m_s), abs(vel.east_m_s), abs(vel.down_m_s)) < 0.1

        await action.arm()  # raises ActionError unless the COMMAND_ACK is ACCEPTED
        assert await _first(tel.subscribe_armed(), "armed = True", 5.0, lambda a: a) is True
        await action.disarm()  # landed: allowed
        assert await _first(tel.subscribe_armed(), "armed = False", 5.0, lambda a: not a) is False


async def _mavsdk_px4(port: int) -> None:
    async with _mavsdk() as mavsdk:
        system = await _autopilot(mavsdk, f"udpout://127.0.0.1:{port}")
        assert await system.autopilot_type() == Autopilot.PX4
        tel, action = TelemetryAsync(system), ActionAsync(system)
        # PX4 streams by default: no rate request before reading attitude
        armed, mode, euler = await asyncio.gather(
            _first(tel.subscribe_armed(), "armed state", 5.0),
            _first(tel.subscribe_flight_mode(), "flight mode", 5.0),
            _first(tel.subscribe_attitude_euler(), "attitude", 5.0),
        )
        assert armed is False
        assert mode == FlightMode.HOLD  # the emulated PX4 boots in AUTO.LOITER
        assert abs(euler.roll_deg) < 2.0 and abs(euler.pitch_deg) < 2.0  # (False for NaN too)
        await action.arm()
        assert await _first(tel.subscribe_armed(), "armed = True", 5.0, lambda a: a) is True


def _run(coro: Any, timeout_s: float) -> None:
    # asyncio.run joins the executor threads MAVSDK's wrappers use before returning
    asyncio.run(asyncio.wait_for(coro, timeout_s))


def test_mavsdk_reads_ardupilot_telemetry_and_arms(no_leftovers):
    port = free_udp_port()
    with sitl_process(["--mavlink", f"udpout:127.0.0.1:{port}", *REAL_TIME], startup_s=0.3) as proc:
        _run(_mavsdk_ardupilot(port), 30.0)
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    assert "Traceback" not in read_log(proc)


def test_mavsdk_reads_px4_mode_and_arms(no_leftovers):
    port = free_udp_port()
    with sitl_process(["--mavlink", f"udpin:127.0.0.1:{port}", "--flavor", "px4", *REAL_TIME], startup_s=1.0):
        _run(_mavsdk_px4(port), 30.0)


# ---- MAVProxy --------------------------------------------------------------------------------------------------


def _mavproxy_script() -> Path:
    if importlib.util.find_spec("MAVProxy") is None:
        pytest.fail("MAVProxy is not installed: it is a dev dependency (pip install -e '.[dev]')")
    script = Path(sys.executable).parent / "mavproxy.py"
    if not script.is_file():
        pytest.fail(f"MAVProxy is importable but its script {script} is missing (reinstall MAVProxy)")
    return script


class MavProxy:
    """`mavproxy.py` as a headless subprocess: commands go to its stdin, its output to a file we poll."""

    def __init__(self, master: str, home: Path) -> None:
        # the child writes in append mode and the test reads through its own handle: a shared file offset (one
        # TemporaryFile for both, seek(0) to read) let a line the child wrote while the test read land at offset 0,
        # over the start, where a search from the command's offset never found it (seen: "ARMED" lost so)
        self._path = home / "mavproxy.out"
        self._out = open(self._path, "a")
        # HOME, cwd and --state-basedir in a temporary directory: logs and state go there, not into the repo;
        # only the modules needed here, so the run does not depend on parameter downloads and timers
        cmd = [
            sys.executable,
            str(_mavproxy_script()),
            f"--master={master}",
            f"--state-basedir={home}",
            "--default-modules=mode,arm,cmdlong",
        ]
        env = {**os.environ, "HOME": str(home), "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=self._out, stderr=subprocess.STDOUT, text=True, cwd=home, env=env
        )

    def output(self) -> str:
        return self._path.read_text(errors="replace")

    def wait_for(self, text: str, timeout_s: float, after: int = 0) -> int:
        """Wall-time bounded wait until `text` (a regular expression) appears in the output past offset `after`;
        returns the end of the match."""
        pattern = re.compile(text)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            found = pattern.search(self.output(), after)
            if found is not None:
                return found.end()
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"MAVProxy never printed {text!r} (within {timeout_s} s):\n{self.output()[-3000:]}")

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(BrokenPipeError):
                self.proc.stdin.close()  # type: ignore[union-attr]  # EOF on stdin ends MAVProxy
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        self._out.close()


def _introduce(c: Client) -> None:
    """Heartbeats until the SITL answers: a `udpin` endpoint learns where to send from what it receives."""
    for _ in range(10):
        c.heartbeat()
        if c.wait("HEARTBEAT", 1.0, lambda m: m.get_srcSystem() == 1) is not None:
            return
    raise AssertionError("the SITL never answered the pymavlink client's heartbeats")


def _heartbeat(c: Client, cond: Callable[[Any], bool], timeout_s: float = 5.0) -> Any:
    return c.wait("HEARTBEAT", timeout_s, lambda m: m.get_srcComponent() == 1 and cond(m))


def test_mavproxy_sets_mode_arms_and_sees_another_clients_changes(tmp_path, no_leftovers):
    mp_port, gcs_port = free_udp_port(), free_udp_port()
    cwd_tlog = Path.cwd() / "mav.tlog"
    had_tlog = cwd_tlog.exists()
    args = ["--mavlink", f"udpout:127.0.0.1:{mp_port}", "--mavlink", f"udpin:127.0.0.1:{gcs_port}", *REAL_TIME]
    with sitl_process(args, startup_s=1.0):
        mp = MavProxy(f"udpin:127.0.0.1:{mp_port}", tmp_path)
        c = Client(gcs_port)  # a second ground station on the SITL's other link, to check and to command
        try:
            _introduce(c)
            # MAVProxy (heavy Python) can lag the link by seconds on a loaded 2-core machine: generous wall-time
            # waits; the order of what it prints is not guaranteed either (its ACK line and its heartbeat-driven
            # state lines race), so each state line is looked for from the command that caused it
            at = mp.wait_for("online system 1", 20.0)
            # the boot mode (HEARTBEAT.custom_mode 0): MAVProxy may print it before or after "online system 1"
            at = max(at, mp.wait_for("Mode STABILIZE", 15.0))
            # MAVProxy commands the vehicle ...
            sent = len(mp.output())
            mp.send("mode GUIDED_NOGPS")
            mp.wait_for("DO_SET_MODE: ACCEPTED", 15.0, sent)
            assert _heartbeat(c, lambda m: m.custom_mode == COPTER_GUIDED_NOGPS) is not None
            mp.wait_for("Mode GUIDED_NOGPS", 15.0, sent)
            sent = len(mp.output())
            mp.send("arm throttle")
            mp.wait_for("COMPONENT_ARM_DISARM: ACCEPTED", 15.0, sent)
            assert _heartbeat(c, lambda m: m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED) is not None
            at = mp.wait_for(r"(?<!DIS)ARMED", 15.0, sent)  # ARMED, not the end of DISARMED
            # ... and sees what the other client does
            ack = c.command(400, 0)  # disarm (landed)
            assert ack is not None and ack.result == 0
            at = mp.wait_for("DISARMED", 15.0, at)
            ack = c.command(176, 1, COPTER_LAND)  # DO_SET_MODE, custom mode LAND
            assert ack is not None and ack.result == 0
            mp.wait_for("Mode LAND", 15.0, at)
        finally:
            c.close()
            mp.close()
    # MAVProxy logged the session into the temporary state directory, not into the working directory
    assert cwd_tlog.exists() == had_tlog
    tlogs = list(tmp_path.rglob("*.tlog"))
    assert tlogs, sorted(str(p) for p in tmp_path.rglob("*"))
    log = mavlink2().mavlink_connection(str(tlogs[0]))
    modes = set()
    for _ in range(100_000):
        m = log.recv_match(type="HEARTBEAT")
        if m is None:
            break
        if m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
            modes.add(m.custom_mode)
    log.close()
    assert {0, COPTER_GUIDED_NOGPS} <= modes, modes  # (the last heartbeats may still be unflushed)

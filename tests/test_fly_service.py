"""`uam fly` as a service (issue 13: 1-3): the sd_notify protocol, and one flight of the app under a fake
NOTIFY_SOCKET against the SITL over a serial port (a pty bridged to the SITL's UDP endpoint): the flight controller
comes up late, the watchdog is pinged from the control loop while the app waits, READY once the link is up and the
preflight passed, no pings while the loop is stalled (the rest of the app alive), the serial cable re-plugged mid-hover
is reopened, and the mission is flown to the end. One flight, several tests: each asserts one behaviour of it."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import gc
import itertools
import logging
import os
import re
import select
import socket
import sys
import threading
import time
import tty
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any, Self

import pytest
import yaml

from companion import rehearse
from companion.app import EXIT_ABORTED, CompanionApp
from companion.config import config_from_mapping
from companion.mission import Phase
from companion.sdnotify import Notifier, socket_address
from sitl.endpoints import mavlink2
from sitl.loopback import free_udp_port

# one xdist worker runs this module's tests: the service flight, flown once for the tests of this module
pytestmark = pytest.mark.xdist_group("service-flight")

PY = sys.executable


class _Background:
    """A thread running `_run` until the `with` block ends, then `_close`."""

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._close()

    def _run(self) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError


class FakeSystemd(_Background):
    """An AF_UNIX datagram socket standing in for systemd's notify socket: (monotonic time, message) received."""

    def __init__(self, address: str) -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(socket_address(address))
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        super().__init__()

    def _close(self) -> None:
        self.sock.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def times(self, line: str) -> list[float]:
        return [t for t, m in self.messages if line in m.splitlines()]


def _abstract_name() -> str:
    return f"@uam-test-{uuid.uuid4().hex}"


# ---- the protocol ---------------------------------------------------------------------------------------------------


def test_from_env_reads_socket_and_watchdog() -> None:
    n = Notifier.from_env({"NOTIFY_SOCKET": "@sd", "WATCHDOG_USEC": "5000000"}, pid=42)
    assert n.enabled and n.address == "@sd" and n.watchdog_s == 5.0
    assert (
        Notifier.from_env({"NOTIFY_SOCKET": "@sd", "WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "41"}, pid=42).watchdog_s
        is None
    )
    assert (
        Notifier.from_env({"NOTIFY_SOCKET": "@sd", "WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "42"}, pid=42).watchdog_s
        == 5.0
    )
    off = Notifier.from_env({}, pid=42)
    assert not off.enabled and off.watchdog_s is None
    assert not off.ready("x") and not off.watchdog(0.0)  # without systemd: nothing, no error


def test_abstract_and_path_sockets_and_the_ping_rate(tmp_path: Path) -> None:
    assert socket_address("@abc") == "\0abc" and socket_address("/run/x") == "/run/x"
    for address in (_abstract_name(), str(tmp_path / "notify")):
        with FakeSystemd(address) as sd:
            n = Notifier(address, watchdog_s=1.0)
            assert n.ready("link up")
            pings = [n.watchdog(t / 100.0) for t in range(100)]  # 1 s of a 100 Hz loop
            assert sum(pings) == 4  # every watchdog_s / 4
            n.close()
            time.sleep(0.2)
        assert sd.messages[0][1] == "READY=1\nSTATUS=link up"
        assert len(sd.times("WATCHDOG=1")) == 4


def test_a_missing_socket_is_no_error(tmp_path: Path) -> None:
    n = Notifier(str(tmp_path / "nobody"), watchdog_s=1.0)
    assert not n.ready("x") and not n.watchdog(0.0)


# ---- one flight of the app under a fake systemd, over a re-plugged serial port, against the SITL ------------------

SITL_DELAY_S = 62.0  # the SITL starts this long after the companion: over a minute (issue 13's acceptance)
STALL_S = 1.5  # the control loop stalls this long (asynchronously: the link and the procedures keep running)
WATCHDOG_S = 0.4  # WatchdogSec of the fake service: a ping every 0.1 s
# the cable is out this long, mid-hover: longer than the supervisor's wall-time staleness limit set below, so it aborts
# while the cable is out (the SITL meanwhile runs paced, the autopilot's GUID_TIMEOUT levelling and holding)
UNPLUGGED_S = 2.5
STALE_WALL_S = 2.0  # telemetry_stale_wall_s of this flight (the rehearsal's lockstep 5 s; on the vehicle 0.3 s)


class SerialBridge:
    """The flight controller's serial port: a pty (reached through a symlink, as udev names a USB device) bridged to
    the SITL's `udpin` endpoint by a thread. `unplug_when(pred)`: once `pred()` holds, the pty is closed (the
    companion reads EIO), everything is dropped for UNPLUGGED_S, and a new pty appears behind the same name."""

    def __init__(self, path: Path, sitl_port: int) -> None:
        self.path = path
        self.sitl = ("127.0.0.1", sitl_port)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp.setblocking(False)
        self.unplug_pred: Callable[[], bool] | None = None
        self.unplugged_at: float | None = None  # monotonic time the cable came out
        self.unplugged: tuple[float, float] | None = None  # monotonic (out, back in)
        self._plug()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _plug(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        os.symlink(os.ttyname(self.slave), self.path)

    def _unplug(self) -> None:
        os.close(self.master)
        os.close(self.slave)
        os.unlink(self.path)

    def __enter__(self) -> SerialBridge:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._unplug()
        self.udp.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.unplug_pred is not None and self.unplugged is None and self.unplug_pred():
                t_out = self.unplugged_at = time.monotonic()
                self._unplug()
                while time.monotonic() < t_out + UNPLUGGED_S:  # what the SITL sends meanwhile is lost
                    with contextlib.suppress(BlockingIOError, ConnectionRefusedError):
                        self.udp.recv(65536)
                    time.sleep(0.005)
                self._plug()
                self.unplugged = (t_out, time.monotonic())
            ready, _, _ = select.select([self.master, self.udp], [], [], 0.02)
            if self.master in ready:
                with contextlib.suppress(BlockingIOError, OSError):
                    data = os.read(self.master, 65536)
                    with contextlib.suppress(ConnectionRefusedError):
                        self.udp.sendto(data, self.sitl)  # the SITL not up yet: lost, as on a dead UART
            if self.udp in ready:
                with contextlib.suppress(BlockingIOError, ConnectionRefusedError):
                    data = self.udp.recv(65536)
                    with contextlib.suppress(BlockingIOError, OSError):
                        os.write(self.master, data)


class StallingApp(CompanionApp):
    """The app whose control loop, once, a few cycles after READY (in PREFLIGHT / ARM, before any setpoint flows),
    awaits STALL_S before its next cycle."""

    stalled_at: float | None = None
    resumed_at: float | None = None
    _cycles_ready = 0

    async def _wait_for_attitude(self, period_s: float, deadline_periods: float) -> bool:
        if self.preflight_ok and self.stalled_at is None:
            self._cycles_ready += 1
            if self._cycles_ready >= 20 and self._setpoints_since is None:
                self.stalled_at = time.monotonic()
                await asyncio.sleep(STALL_S)
                self.resumed_at = time.monotonic()
        return await super()._wait_for_attitude(period_s, deadline_periods)


class GroundStation(_Background):
    """A pymavlink ground station on the SITL's second endpoint (the SITL sends to it: `udpin` here), sending a
    HEARTBEAT a second as QGroundControl does; keeps what the companion (1/191) sent it through the SITL's routing."""

    def __init__(self, port: int) -> None:
        self.conn = mavlink2().mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.received: list[tuple[float, Any]] = []  # (monotonic time, message) from the companion
        super().__init__()

    def _close(self) -> None:
        self.conn.close()

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb:
                with contextlib.suppress(OSError):
                    self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)  # GCS; nobody to send to before the SITL speaks
                next_hb = time.monotonic() + 1.0
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 191):
                self.received.append((time.monotonic(), msg))

    def of(self, mtype: str) -> list[Any]:
        return [m for _, m in self.received if m.get_type() == mtype]

    def texts(self) -> list[tuple[int, str]]:
        """(severity, text) of every STATUSTEXT, MAVLink 2 chunks (one id, chunk_seq 0, 1, ...) joined."""
        out: list[tuple[int, str]] = []
        last_id = 0
        for m in self.of("STATUSTEXT"):
            if m.id != 0 and m.id == last_id and m.chunk_seq > 0:
                out[-1] = (out[-1][0], f"{out[-1][1]} {m.text}")
            else:
                out.append((m.severity, m.text))
            last_id = m.id
        return out


@dataclasses.dataclass
class ServiceFlight:
    code: int
    app: StallingApp
    sd: FakeSystemd
    bridge: SerialBridge
    t0: float
    phases_after_unplug: list[str]
    log: str
    gcs: GroundStation


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> ServiceFlight:
    """The flight controller (the SITL) comes up SITL_DELAY_S after the companion. The mission's own wait for the
    link is set to its shortest bound (1 s of vehicle time, 2 s of wall time), which used to end the program (exit 4
    via the mission's FAILED, or the autopilot's 10 s link timeout): a companion started a minute before the flight
    controller failed the same way. Here it comes up just over a minute late, past the companion's first
    once-a-minute notice."""
    tmp = tmp_path_factory.mktemp("service")
    p = argparse.ArgumentParser()
    rehearse.add_arguments(p)
    sitl_port, gcs_port = free_udp_port(), free_udp_port()
    sitl_cfg, comp_cfg = rehearse.build_configs(p.parse_args(["--no-gcs"]), sitl_port, gcs_port)
    comp_cfg["mission"]["link_timeout_s"] = 1.0
    comp_cfg["safety"]["telemetry_stale_wall_s"] = STALE_WALL_S
    tty_path = tmp / "ttyFC"
    comp_cfg["link"] = {"endpoint": f"{tty_path},921600", "reconnect_interval_s": 0.1, "outage_s": 0.3}
    (tmp / "sitl.yaml").write_text(yaml.safe_dump(sitl_cfg, sort_keys=False))
    text = yaml.safe_dump(comp_cfg, sort_keys=False)
    config = config_from_mapping(yaml.safe_load(text))
    assert config.autopilot.link_timeout_s == 0.0  # the default: wait for ever
    address = _abstract_name()
    sitl_cmd = [PY, "-m", "companion.cli", "sitl", "--config", str(tmp / "sitl.yaml")]
    switch = sys.getswitchinterval()
    events: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda r: events.append(r.getMessage())  # type: ignore[method-assign]
    companion_log = logging.getLogger("companion")
    level = companion_log.level
    companion_log.setLevel(logging.INFO)
    companion_log.addHandler(handler)
    phases: list[str] = []
    with FakeSystemd(address) as sd, SerialBridge(tty_path, sitl_port) as bridge, GroundStation(gcs_port) as gcs:
        app = StallingApp(config, text, "companion.yaml", tmp / "flight.mcap", Notifier(address, WATCHDOG_S))
        bridge.unplug_pred = lambda: app.mission.phase == Phase.HOVER

        async def watch_phases() -> None:
            while True:
                if bridge.unplugged_at is not None and (not phases or phases[-1] != app.mission.phase.value):
                    phases.append(app.mission.phase.value)
                await asyncio.sleep(0.01)

        async def main() -> int:
            task = asyncio.ensure_future(app.run())
            watcher = asyncio.ensure_future(watch_phases())
            await asyncio.sleep(SITL_DELAY_S)
            try:
                with rehearse._process(sitl_cmd, tmp / "sitl.log"):
                    return await asyncio.wait_for(task, 180.0)
            finally:
                watcher.cancel()

        t0 = time.monotonic()
        try:
            code = asyncio.run(main())
        finally:
            sys.setswitchinterval(switch)
            gc.unfreeze()
            companion_log.removeHandler(handler)
            companion_log.setLevel(level)
        time.sleep(0.1)
    return ServiceFlight(code, app, sd, bridge, t0, phases, "\n".join(events), gcs)


def test_the_flight_is_flown_to_the_end(flight: ServiceFlight) -> None:
    """Flown through the hold to the hover; there the cable's outage is stale telemetry, and the supervisor aborts
    on it: exit 3 after the landing (see below)."""
    assert flight.code == EXIT_ABORTED, flight.log[-3000:]
    assert flight.app.mission.phase == Phase.DONE
    assert flight.app.mission.completed  # the contact task was done before the hover


def test_a_late_flight_controller_is_waited_for_with_the_watchdog_pinged(flight: ServiceFlight) -> None:
    ready, pings = flight.sd.times("READY=1"), flight.sd.times("WATCHDOG=1")
    assert len(ready) == 1 and ready[0] > flight.t0 + SITL_DELAY_S
    # waiting for the late flight controller: pinged all along, every WATCHDOG_S / 4
    before = [t for t in pings if t < flight.t0 + SITL_DELAY_S]
    assert len(before) >= 0.6 * SITL_DELAY_S / (WATCHDOG_S / 4.0)
    assert max(b - a for a, b in itertools.pairwise(before)) < WATCHDOG_S
    assert "phase wait_link: waiting for the flight controller's HEARTBEAT" in flight.log  # no empty reason
    assert "phase failed" not in flight.log
    # one notice a minute while it waits (to the journal and as the service's STATUS), then when it is heard
    assert flight.log.count("waiting 1 min for the flight controller's HEARTBEAT") == 1, flight.log[:2000]
    assert any(m.startswith("STATUS=waiting 1 min") for _, m in flight.sd.messages)
    heard = re.search(r"flight controller heard after (\d+) s", flight.log)
    # the upper bound is the simulator's own start after its delay: ~2 s here, over 10 s once under a suite beside
    # two busy loops (the run in which +10 s failed); the claim is "heard once it speaks", not a start-up time
    assert heard is not None and SITL_DELAY_S <= int(heard.group(1)) <= SITL_DELAY_S + 30.0, flight.log[:2000]


def test_a_stalled_loop_stops_the_watchdog_pings(flight: ServiceFlight) -> None:
    app, pings = flight.app, flight.sd.times("WATCHDOG=1")
    assert app.stalled_at is not None and app.resumed_at is not None
    assert app.stalled_at > flight.sd.times("READY=1")[0]
    assert [t for t in pings if app.stalled_at + 0.05 < t < app.resumed_at - 0.05] == []
    gap = min(t for t in pings if t >= app.resumed_at - 0.05) - max(t for t in pings if t <= app.stalled_at + 0.05)
    assert gap >= STALL_S - 0.1 > WATCHDOG_S  # systemd would have restarted it
    assert [t for t in pings if t > app.resumed_at]


def test_status_follows_the_phases_and_stopping_ends_it(flight: ServiceFlight) -> None:
    statuses = [m for _, m in flight.sd.messages if m.startswith("STATUS=")]
    assert any("hold" in m for m in statuses) and any(m.startswith("STATUS=done") for m in statuses)
    assert "STOPPING=1" in flight.sd.messages[-1][1].splitlines()


def test_the_serial_port_replugged_mid_hover_is_reopened(flight: ServiceFlight) -> None:
    assert flight.bridge.unplugged is not None
    stats = flight.app._link.stats if flight.app._link is not None else None
    assert stats is not None and stats.reconnects == 1 and stats.outages >= 1
    assert "lost: serial read failed" in flight.log and "reopened after" in flight.log
    assert "the autopilot is heard again after" in flight.log
    # reconnecting hides no silence: the gap is stale telemetry to the supervisor, which aborts on it; the abort
    # is flown on the restored link to the landing
    cause = flight.app.mission.abort_cause or ""
    assert cause.startswith("telemetry_stale") and "age_wall_s" in cause, cause
    assert "abort in hover: telemetry_stale" in flight.log
    assert flight.log.index("abort in hover") < flight.log.index("reopened after")  # seen while the cable was out
    assert flight.phases_after_unplug[0] == "hover" and flight.phases_after_unplug[-3:] == ["return", "land", "done"]


def test_the_ground_station_hears_the_phases_the_abort_and_the_force(flight: ServiceFlight) -> None:
    """Issue 13: the companion's STATUSTEXT and NAMED_VALUE_FLOAT reach a ground station on the SITL's other
    endpoint, routed by the SITL as ArduPilot routes them."""
    texts = flight.gcs.texts()
    assert any(s == 6 and t.startswith("uam hold:") for s, t in texts), texts
    assert any(s == 6 and t == "uam goto_standoff: hover calibrated: to the standoff point" for s, t in texts), texts
    assert any(s == 5 and t.startswith("uam done") for s, t in texts), texts
    # the abort happened while the cable was out; its cause is told once the link is back, as critical
    # (a loaded host may also drop the link for a second before the flight: that "link back" is news, severity 6)
    back = [(s, t) for s, t in texts if "link back after" in t]
    with_abort = [(s, t) for s, t in back if "; abort:" in t]
    assert with_abort and with_abort[0][0] == 2 and "abort: telemetry_stale" in with_abort[0][1], texts
    assert all(s == 6 for s, t in back if "; abort:" not in t), texts
    nv = flight.gcs.of("NAMED_VALUE_FLOAT")
    fcmd = [m for m in nv if m.name == "FCMD"]
    fest = [m for m in nv if m.name == "FEST"]
    assert fest and max(m.value for m in fcmd) == pytest.approx(flight.app.config.mission.force_n)
    gaps = sorted(b.time_boot_ms - a.time_boot_ms for a, b in itertools.pairwise(fcmd))
    assert gaps[0] >= 490 and gaps[len(gaps) // 2] <= 520, gaps  # 2 Hz of vehicle time (longer: the cable was out)

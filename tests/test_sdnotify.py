"""systemd notification (issue 13: 1, 2): the sd_notify protocol, and `uam fly` under a fake NOTIFY_SOCKET against the
SITL: the watchdog pinged from the control loop while it waits for a flight controller that comes up late, READY
once the link is up and the preflight passed, no pings while the loop is stalled (the rest of the app alive), and the
flight flown to the end."""

from __future__ import annotations

import argparse
import asyncio
import gc
import itertools
import os
import socket
import sys
import threading
import time
import uuid
from pathlib import Path

import yaml

from companion import rehearse
from companion.app import EXIT_DONE, CompanionApp
from companion.config import config_from_mapping
from companion.mission import Phase
from companion.sdnotify import Notifier, socket_address
from sitl.loopback import free_udp_port

PY = sys.executable


class FakeSystemd:
    """An AF_UNIX datagram socket standing in for systemd's notify socket: (monotonic time, message) received."""

    def __init__(self, address: str) -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(socket_address(address))
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> FakeSystemd:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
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


# ---- the app under a fake systemd, against the SITL --------------------------------------------------------------

SITL_DELAY_S = 4.0  # the SITL starts this long after the companion: twice the mission's shortest wait bound below
STALL_S = 1.5  # the control loop stalls this long (asynchronously: the link and the procedures keep running)
WATCHDOG_S = 0.4  # WatchdogSec of the fake service: a ping every 0.1 s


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


def test_late_flight_controller_ready_watchdog_and_a_stalled_loop(tmp_path: Path) -> None:
    """The flight controller (the SITL) comes up SITL_DELAY_S after the companion. The mission's own wait for the
    link is set to its shortest bound (1 s of vehicle time, 2 s of wall time), which used to end the program (exit 4
    via the mission's FAILED, or the autopilot's 10 s link timeout): a companion started a minute before the flight
    controller failed the same way, so a delay of twice the bound shows what a minute would. It waits instead, pinging
    the watchdog from the loop, sends READY after the preflight, stops the pings while the loop stalls, and flies the
    whole mission (exit 0)."""
    ns = argparse.ArgumentParser()
    rehearse.add_arguments(ns)
    args = ns.parse_args(["--no-gcs"])
    port = free_udp_port()
    sitl_cfg, comp_cfg = rehearse.build_configs(args, port, free_udp_port())
    comp_cfg["mission"]["link_timeout_s"] = 1.0
    (tmp_path / "sitl.yaml").write_text(yaml.safe_dump(sitl_cfg, sort_keys=False))
    text = yaml.safe_dump(comp_cfg, sort_keys=False)
    config = config_from_mapping(yaml.safe_load(text))
    assert config.autopilot.link_timeout_s == 0.0  # the default: wait for ever
    address = _abstract_name()
    sitl_cmd = [PY, "-m", "companion.cli", "sitl", "--config", str(tmp_path / "sitl.yaml")]
    switch = sys.getswitchinterval()
    with FakeSystemd(address) as sd:
        app = StallingApp(config, text, "companion.yaml", tmp_path / "flight.mcap", Notifier(address, WATCHDOG_S))

        async def main() -> int:
            task = asyncio.ensure_future(app.run())
            await asyncio.sleep(SITL_DELAY_S)
            with rehearse._process(sitl_cmd, tmp_path / "sitl.log"):
                return await asyncio.wait_for(task, 120.0)

        t0 = time.monotonic()
        try:
            code = asyncio.run(main())
        finally:
            sys.setswitchinterval(switch)
            gc.unfreeze()
        time.sleep(0.1)
    assert code == EXIT_DONE, (tmp_path / "sitl.log").read_text()[-2000:]
    assert app.mission.phase == Phase.DONE
    ready = sd.times("READY=1")
    pings = sd.times("WATCHDOG=1")
    assert len(ready) == 1 and ready[0] > t0 + SITL_DELAY_S
    # waiting for the late flight controller: pinged all along, every WATCHDOG_S / 4
    before = [t for t in pings if t < t0 + SITL_DELAY_S]
    assert len(before) >= 0.6 * SITL_DELAY_S / (WATCHDOG_S / 4.0)
    assert max(b - a for a, b in itertools.pairwise(before)) < WATCHDOG_S
    # the stall: no ping while the loop waited, pings again after it
    assert app.stalled_at is not None and app.resumed_at is not None and app.stalled_at > ready[0]
    during = [t for t in pings if app.stalled_at + 0.05 < t < app.resumed_at - 0.05]
    assert during == []
    gap = min(t for t in pings if t >= app.resumed_at - 0.05) - max(t for t in pings if t <= app.stalled_at + 0.05)
    assert gap >= STALL_S - 0.1 > WATCHDOG_S  # systemd would have restarted it
    assert [t for t in pings if t > app.resumed_at]
    statuses = [m for _, m in sd.messages if m.startswith("STATUS=")]
    assert any("hold" in m for m in statuses) and any(m.startswith("STATUS=done") for m in statuses)
    assert "STOPPING=1" in sd.messages[-1][1].splitlines()
    assert os.path.getsize(tmp_path / "flight.mcap") > 0

"""Run `uam sitl` as a separate process on loopback and talk to it with pymavlink: what the wire tests,
the benchmark and (later) the rehearsal use. Nothing here is mocked: real process, real sockets."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Iterator, Sequence
from typing import IO, Any

from sitl.endpoints import mavlink2


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def sitl_process(args: Sequence[str], startup_s: float = 0.0) -> Iterator[subprocess.Popen[str]]:
    """Start `uam sitl ARGS` (as `python -m companion.cli`), stop it with SIGTERM on exit."""
    cmd = [sys.executable, "-m", "companion.cli", "sitl", *args]
    # output to a file, not a pipe: a full pipe would block the simulator
    log = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(
        cmd, stdout=log, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"}
    )
    proc.log = log  # type: ignore[attr-defined]
    try:
        if startup_s > 0.0:
            time.sleep(startup_s)
            _wait_until_serving(proc, log)
        if proc.poll() is not None:
            raise RuntimeError(f"uam sitl exited at start ({proc.returncode}): {read_log(proc)[-2000:]}")
        yield proc
    finally:
        stop_process(proc)


SERVING_TIMEOUT_S = 60.0  # a host loaded far beyond its cores has been seen to need over 8 s to start the simulator
SERVING_LINE = b"uam sitl: "  # its first log line, written once every endpoint is open (sitl/app.py)


def _wait_until_serving(proc: subprocess.Popen[str], log: IO[str]) -> None:
    """Until the simulator's first log line (its endpoints are open), it exits, or SERVING_TIMEOUT_S passes. The log
    is read with pread: the child shares the file's offset, which a seek here would move under its writes."""
    deadline = time.monotonic() + SERVING_TIMEOUT_S
    fd = log.fileno()
    while proc.poll() is None and time.monotonic() < deadline:
        if SERVING_LINE in os.pread(fd, 1 << 16, 0):
            return
        time.sleep(0.05)
    if proc.poll() is None:
        raise RuntimeError(f"uam sitl did not open its endpoints within {SERVING_TIMEOUT_S:g} s")


def stop_process(proc: subprocess.Popen[Any], timeout_s: float = 10.0) -> None:
    """SIGTERM (the programs stop cleanly on it, writing their summaries and logs), then SIGKILL after
    `timeout_s`."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def read_log(proc: subprocess.Popen[str]) -> str:
    """What a process started by `sitl_process` printed so far, read with pread (a seek would move the offset the
    child writes at: a line it wrote meanwhile would land over the start)."""
    fd = proc.log.fileno()  # type: ignore[attr-defined]
    chunks, offset = [], 0
    while chunk := os.pread(fd, 1 << 16, offset):
        chunks.append(chunk)
        offset += len(chunk)
    return b"".join(chunks).decode(errors="replace")


class Client:
    """A pymavlink client (system 255 by default) on `udpout:127.0.0.1:PORT` to a SITL `udpin` endpoint."""

    def __init__(self, port: int, system: int = 255, component: int = 190, signing_key: bytes | None = None) -> None:
        mavutil = mavlink2()
        self.mavutil = mavutil
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=system, source_component=component
        )
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self.mav = self.conn.mav
        self.last_boot_ms = 0
        self.statustexts: list[str] = []
        self.acks: list[Any] = []

    def close(self) -> None:
        self.conn.close()

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(6, 8, 0, 0, 4)  # GCS, invalid autopilot

    def recv(self, timeout_s: float = 0.2) -> Any:
        msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if msg is not None:
            self._note(msg)
        return msg

    def _note(self, msg: Any) -> None:
        t = msg.get_type()
        if hasattr(msg, "time_boot_ms"):  # every component stamps simulation time
            self.last_boot_ms = max(self.last_boot_ms, int(msg.time_boot_ms))
        elif hasattr(msg, "time_usec"):  # (the truth rig's DEBUG_FLOAT_ARRAY: microseconds since boot)
            self.last_boot_ms = max(self.last_boot_ms, int(msg.time_usec) // 1000)
        if t == "STATUSTEXT":
            self.statustexts.append(msg.text)
        elif t == "COMMAND_ACK":
            self.acks.append(msg)

    def wait(self, mtype: str | Sequence[str], timeout_s: float = 5.0, cond: Any = None) -> Any:
        """Next message of `mtype` (satisfying `cond`), or None after `timeout_s` of wall time."""
        types = {mtype} if isinstance(mtype, str) else set(mtype)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            msg = self.recv(min(0.2, max(0.0, end - time.monotonic())))
            if msg is not None and msg.get_type() in types and (cond is None or cond(msg)):
                return msg
        return None

    def command(self, command: int, *params: float, timeout_s: float = 5.0) -> Any:
        """COMMAND_LONG to 1/1; returns its COMMAND_ACK (or None)."""
        p = [*params, *([0.0] * (7 - len(params)))]
        self.mav.command_long_send(1, 1, command, 0, *p)
        return self.wait("COMMAND_ACK", timeout_s, lambda m: m.command == command)

    def set_interval(self, msg_id: int, interval_us: float) -> Any:
        return self.command(511, msg_id, interval_us)

    def attitude_target(self, q_wxyz: Sequence[float], thrust: float, type_mask: int = 7) -> None:
        self.mav.set_attitude_target_send(self.last_boot_ms, 1, 1, type_mask, list(q_wxyz), 0.0, 0.0, 0.0, thrust)


class Flight:
    """A lockstep pilot: one SET_ATTITUDE_TARGET per 10 ms of simulation time seen (or per 50 ms of wall
    silence), holding `q`/`thrust`; records every message but the 100 Hz ground truth with its sim time."""

    def __init__(self, client: Client) -> None:
        self.c = client
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.thrust = 0.0
        self.type_mask = 7
        self.log: list[tuple[float, Any]] = []  # (sim s, msg)
        self.alt_m = 0.0
        self.vz_up = 0.0
        self.attitude: Any = None
        self._sent_ms = -1
        self._attitude_ms = -(10**9)

    def _send(self) -> None:
        self._sent_ms = self.c.last_boot_ms
        self.c.attitude_target(self.q, self.thrust, self.type_mask)

    def sim_s(self) -> float:
        return self.c.last_boot_ms / 1000.0

    def tick(self) -> None:
        msg = self.c.recv(0.05)
        if msg is None:
            self._send()
            return
        t = msg.get_type()
        if t not in ("NAMED_VALUE_FLOAT", "DEBUG_VECT", "DEBUG_FLOAT_ARRAY"):
            self.log.append((self.sim_s(), msg))
        if t == "ATTITUDE":
            self.attitude = msg
            self._attitude_ms = msg.time_boot_ms
        # one setpoint per ATTITUDE sample, as a companion that runs its loop on each attitude sample does;
        # without an ATTITUDE stream, one per 10 ms of simulation time seen (the lockstep period)
        if t == "ATTITUDE" or (
            self.c.last_boot_ms >= self._sent_ms + 10 and self.c.last_boot_ms > self._attitude_ms + 20
        ):
            self._send()
        if t == "LOCAL_POSITION_NED":
            self.alt_m, self.vz_up = -msg.z, -msg.vz

    def run(self, sim_s: float, hold_climb_m_s: float | None = None, hover: float = 0.37) -> None:
        end = self.sim_s() + sim_s
        wall_end = time.monotonic() + 60.0
        while self.sim_s() < end and time.monotonic() < wall_end:
            if hold_climb_m_s is not None:  # a P loop on climb rate, as the reference client flew
                self.thrust = min(0.8, max(0.1, hover + 0.15 * (hold_climb_m_s - self.vz_up)))
            self.tick()

    def wait(self, mtype: str, cond: Any = None, timeout_s: float = 20.0) -> Any:
        """Tick until a message of `mtype` (satisfying `cond`) arrives; None after `timeout_s` wall."""
        n = len(self.log)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.tick()
            for _, m in self.log[n:]:
                if m.get_type() == mtype and (cond is None or cond(m)):
                    return m
            n = len(self.log)
        return None

    def messages(self, mtype: str, since_s: float = 0.0) -> list[tuple[float, Any]]:
        return [(t, m) for t, m in self.log if m.get_type() == mtype and t >= since_s]


class LockstepPilot:
    """The benchmark's pilot: the loop of `Flight.run` without its bookkeeping, as a lean companion runs it.

    Every datagram is read straight from the socket and every frame in it decoded by pymavlink's parser
    (no mavutil message table, copies or per-message select); one SET_ATTITUDE_TARGET goes out per ATTITUDE
    received, holding `q` and `thrust`, and one per 50 ms of wall silence (so a stalled SITL is re-prompted,
    as `Flight` does). It keeps only what the climb-rate loop and the benchmark read."""

    def __init__(self, client: Client) -> None:
        self.c = client
        self.q = [1.0, 0.0, 0.0, 0.0]
        self.thrust = 0.0
        self.alt_m = 0.0
        self.vz_up = 0.0
        self.messages = 0  # frames decoded
        self._sock = client.conn.port
        self._mav = client.mav

    def sim_s(self) -> float:
        return self.c.last_boot_ms / 1000.0

    def _send(self) -> None:
        self._mav.set_attitude_target_send(self.c.last_boot_ms, 1, 1, 7, self.q, 0.0, 0.0, 0.0, self.thrust)

    def run(self, sim_s: float, hold_climb_m_s: float | None = None, hover: float = 0.37) -> None:
        """Fly `sim_s` of simulation time (at most 60 s of wall time), with `Flight.run`'s climb-rate loop."""
        c, mav, sock = self.c, self._mav, self._sock
        end = self.sim_s() + sim_s
        wall_end = time.monotonic() + 60.0
        frames = mav.parse_buffer(b"") or []  # what the mavutil connection left buffered
        blocking = sock.gettimeout()
        sock.settimeout(0.05)  # a blocking read with a timeout: one system call per datagram
        try:
            while c.last_boot_ms / 1000.0 < end and time.monotonic() < wall_end:
                if not frames:
                    try:
                        data = sock.recv(65536)
                    except TimeoutError:
                        self._send()
                        continue
                    frames = mav.parse_buffer(data) or []
                self._handle(frames, hold_climb_m_s, hover)
                frames = []
        finally:
            sock.settimeout(blocking)

    def _handle(self, frames: list[Any], hold_climb_m_s: float | None, hover: float) -> None:
        c = self.c
        for msg in frames:
            self.messages += 1
            t = msg.get_type()
            boot_ms = getattr(msg, "time_boot_ms", None)
            if boot_ms is not None and boot_ms > c.last_boot_ms:
                c.last_boot_ms = int(boot_ms)
            if t == "ATTITUDE":
                if hold_climb_m_s is not None:  # a P loop on climb rate, as the reference client flew
                    self.thrust = min(0.8, max(0.1, hover + 0.15 * (hold_climb_m_s - self.vz_up)))
                self._send()
            elif t == "LOCAL_POSITION_NED":
                self.alt_m, self.vz_up = -msg.z, -msg.vz
            elif t == "STATUSTEXT":
                c.statustexts.append(msg.text)


# ---- a lockstep pilot on a companion MAVLink link (tests of companion.mavlink against the SITL) ----------------


class Driver:
    """A lockstep pilot on a link: one level zero-thrust SET_ATTITUDE_TARGET per autopilot ATTITUDE, and one per
    20 ms of wall time without one, so simulation time moves fast and never stalls."""

    def __init__(self, link: Any) -> None:
        self.link = link
        self.sent = 0
        self.first_ms: int | None = None  # vehicle time of the first ATTITUDE answered
        self.last_ms = 0
        self._last_tx = 0.0

    def send(self) -> None:
        msg = self.link.mav.set_attitude_target_encode(self.last_ms, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.0)
        self.link.send(msg)
        self.sent += 1
        self._last_tx = time.monotonic()

    def on_frame(self, frame: Any) -> None:
        m = frame.msg
        if frame.direction == "rx" and m.get_type() == "ATTITUDE" and m.get_srcComponent() == 1:
            self.last_ms = m.time_boot_ms
            if self.first_ms is None:
                self.first_ms = m.time_boot_ms
            self.send()

    def streamed_s(self) -> float:
        """Vehicle seconds of continuous setpoints so far."""
        return 0.0 if self.first_ms is None else (self.last_ms - self.first_ms) / 1000.0

    async def run(self) -> None:
        while True:
            await asyncio.sleep(0.02)
            if time.monotonic() - self._last_tx >= 0.02:
                self.send()


@contextlib.asynccontextmanager
async def driving(link: Any) -> AsyncIterator[Driver]:
    d = Driver(link)
    link.add_listener(d.on_frame)
    task = asyncio.create_task(d.run())
    try:
        yield d
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        link.remove_listener(d.on_frame)


async def until_vehicle_ms(link: Any, ms: int, timeout_s: float = 20.0) -> Any:
    """The first autopilot message stamped at or after `ms` of vehicle time."""
    return await link.wait_for(lambda m: m.get_srcComponent() == 1 and getattr(m, "time_boot_ms", -1) >= ms, timeout_s)

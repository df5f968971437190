"""Run `uam sitl` as a separate process on loopback and talk to it with pymavlink: what the wire tests,
the benchmark and (later) the rehearsal use. Nothing here is mocked: real process, real sockets."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from typing import Any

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
        if proc.poll() is not None:
            raise RuntimeError(f"uam sitl exited at start ({proc.returncode}): {read_log(proc)[-2000:]}")
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def read_log(proc: subprocess.Popen[str]) -> str:
    """What a process started by `sitl_process` printed so far."""
    log = proc.log  # type: ignore[attr-defined]
    log.flush()
    log.seek(0)
    return str(log.read())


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

"""systemd's sd_notify protocol, spoken over the socket directly (it is a few lines; no package needed).

The service manager passes `NOTIFY_SOCKET` (a path, or an abstract socket name starting with '@'); every message is
one datagram of `KEY=VALUE` lines. `uam fly` sends:
- `READY=1` once the link is up and the preflight checks passed (the unit is `Type=notify`);
- `STATUS=...` on every phase change (shown by `systemctl status`);
- `WATCHDOG=1` from the control loop itself, at most every `WATCHDOG_USEC / 4`, so a stalled loop stops them and
  systemd restarts the service after `WatchdogSec` (the unit's `WatchdogSec`, passed as `WATCHDOG_USEC`);
- `STOPPING=1` when the flight is over.

Without `NOTIFY_SOCKET` (run by hand, in the rehearsal, in tests) every call does nothing. Sending never blocks
and never raises: a full or missing socket loses the datagram (logged once), as systemd's own sd_notify does.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)

WATCHDOG_PINGS_PER_TIMEOUT = 4.0  # pings per WatchdogSec: one late cycle or a busy moment never trips it


def socket_address(notify_socket: str) -> str:
    """`NOTIFY_SOCKET`'s value as an AF_UNIX address: '@name' is the abstract name '\\0name'."""
    return "\0" + notify_socket[1:] if notify_socket.startswith("@") else notify_socket


class Notifier:
    """sd_notify to `address` (an AF_UNIX datagram socket path or '@abstract' name; None: do nothing).
    watchdog_s: the service's watchdog timeout (s; None: no watchdog, `watchdog` sends nothing)."""

    def __init__(self, address: str | None, watchdog_s: float | None = None) -> None:
        self.address = address
        self.watchdog_s = watchdog_s if watchdog_s is not None and watchdog_s > 0.0 else None
        self._sock: socket.socket | None = None
        self._failed_logged = False
        self._next_ping_s = -float("inf")
        self.sent = 0

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, pid: int | None = None) -> Notifier:
        """From `NOTIFY_SOCKET`, `WATCHDOG_USEC` and `WATCHDOG_PID` (the watchdog is ours only when WATCHDOG_PID is
        unset or our pid, as sd_watchdog_enabled decides)."""
        env = os.environ if env is None else env
        pid = os.getpid() if pid is None else pid
        address = env.get("NOTIFY_SOCKET") or None
        watchdog_s = None
        usec, wpid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
        if usec.isdigit() and int(usec) > 0 and (not wpid or (wpid.isdigit() and int(wpid) == pid)):
            watchdog_s = int(usec) / 1e6
        return cls(address, watchdog_s)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, **fields: str) -> bool:
        """One datagram of KEY=VALUE lines (`notify(READY="1", STATUS="...")`); False when it was not sent."""
        if self.address is None:
            return False
        text = "\n".join(f"{k}={v.replace(chr(10), ' ')}" for k, v in fields.items())
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(text.encode("utf-8", errors="replace"), socket_address(self.address))
        except OSError as exc:
            if not self._failed_logged:
                self._failed_logged = True
                log.warning("sd_notify to %s failed: %s (further failures are not logged)", self.address, exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str) -> bool:
        return self.notify(READY="1", STATUS=status)

    def status(self, status: str) -> bool:
        return self.notify(STATUS=status)

    def stopping(self, status: str) -> bool:
        return self.notify(STOPPING="1", STATUS=status)

    def watchdog(self, now_s: float) -> bool:
        """A keep-alive, at most every watchdog_s / WATCHDOG_PINGS_PER_TIMEOUT (now_s: a monotonic clock, s).
        Call it from the loop it vouches for: True when a ping went out."""
        if self.watchdog_s is None or self.address is None or now_s < self._next_ping_s:
            return False
        self._next_ping_s = now_s + self.watchdog_s / WATCHDOG_PINGS_PER_TIMEOUT
        return self.notify(WATCHDOG="1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

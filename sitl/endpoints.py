"""MAVLink endpoints of the SITL: UDP (listen or connect), TCP server, serial device, or a given in-memory transport.

Framing, CRC and signing are pymavlink's (`mavutil` connections); this module only opens them from
pymavlink's connection-string syntax, keeps per-link counters, drains them without blocking and
sends messages from a chosen component id. Signing is set up by `companion.mavlink.signing`, as in the
companion: a signature is verified before its timestamp may count, and the endpoints given one `SigningKey`
share one stream-timestamp table, so a signed frame replayed on another link is refused as old.

An endpoint given a `companion.mavlink.transport.Transport` (kind "memory", `MEMORY_SPEC`: one end of an in-memory
pair, no socket) reads and writes whole datagrams on it, with the same pymavlink parsing, signing, counters and
batching as a UDP endpoint: the same bytes as over UDP.
"""

from __future__ import annotations

import collections
import dataclasses
import fcntl
import logging
import os
import re
import select
import time
from collections.abc import Callable
from typing import Any

from companion.mavlink.signing import SigningKey, enable_signing
from companion.mavlink.transport import Address, Transport

log = logging.getLogger(__name__)

KINDS = ("udpin", "udpout", "tcpin", "serial")
# wall time one link's receive may take per poll: ArduPilot's update_receive(max_time_us) default is 1000 us
RECEIVE_BUDGET_S = 0.001

# Messages that command the vehicle: with --require-signing these must carry a valid signature.
COMMAND_MESSAGES = frozenset(
    {
        "COMMAND_LONG",
        "COMMAND_INT",
        "SET_ATTITUDE_TARGET",
        "SET_POSITION_TARGET_LOCAL_NED",
        "SET_POSITION_TARGET_GLOBAL_INT",
        "SET_MODE",
        "PARAM_SET",
        "MANUAL_CONTROL",
        "RC_CHANNELS_OVERRIDE",
        "MISSION_ITEM_INT",
        "SET_HOME_POSITION",
    }
)


def mavlink2() -> Any:
    """Select MAVLink 2 with the ardupilotmega dialect (which includes common) and return mavutil."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    mavutil.set_dialect("ardupilotmega")
    return mavutil


@dataclasses.dataclass(frozen=True, slots=True)
class EndpointSpec:
    kind: str
    address: str  # host:port or device path
    baud: int = 0

    @property
    def connection_string(self) -> str:
        if self.kind == "serial":
            return self.address
        return f"{self.kind}:{self.address}"

    def __str__(self) -> str:
        return f"{self.address},{self.baud}" if self.kind == "serial" else self.connection_string


# an endpoint carried by a given in-memory transport (never parsed from a config: it has no address to open)
MEMORY_SPEC = EndpointSpec("memory", "in-process")


def parse_endpoint(text: str) -> EndpointSpec:
    """`udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcpin:HOST:PORT` or `DEVICE,BAUD` (pymavlink syntax)."""
    for kind in ("udpin", "udpout", "tcpin"):
        if text.startswith(kind + ":"):
            rest = text[len(kind) + 1 :]
            host, sep, port = rest.rpartition(":")
            if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError(f"endpoint {text!r}: expected {kind}:HOST:PORT with a port in 1..65535")
            return EndpointSpec(kind, rest)
    if "," in text:
        device, _, baud = text.rpartition(",")
        if not device.startswith("/") or not baud.isdigit() or int(baud) <= 0:
            raise ValueError(
                f"endpoint {text!r}: expected DEVICE,BAUD with an absolute device path, e.g. /dev/ttyAMA0,921600"
            )
        return EndpointSpec("serial", device, int(baud))
    raise ValueError(
        f"endpoint {text!r} not understood; use udpin:HOST:PORT, udpout:HOST:PORT, tcpin:HOST:PORT or DEVICE,BAUD"
    )


@dataclasses.dataclass(slots=True)
class LinkStats:
    rx_messages: int = 0
    tx_messages: int = 0
    tx_dropped: int = 0
    rx_bad: int = 0
    rejected_signing: int = 0
    bad_reasons: collections.Counter = dataclasses.field(default_factory=collections.Counter)


class Endpoint:
    """One pymavlink connection serving one link (a telemetry port of the emulated flight controller)."""

    def __init__(
        self,
        spec: EndpointSpec,
        link: int,
        system_id: int,
        signing_key: SigningKey | bytes | None = None,
        require_signing: bool = False,
        transport: Transport | None = None,
    ) -> None:
        """`signing_key`: a `SigningKey` shared by all the server's endpoints (one replay table), or raw key
        bytes for an endpoint of its own. `transport`: carry this link on it (an in-memory pair's end) instead
        of opening `spec`."""
        mavutil = mavlink2()
        self.spec, self.link = spec, link
        self.stats = LinkStats()
        self.backlog = False  # the last poll stopped at its budget with input left
        if transport is not None:
            self.conn: Any = _TransportConnection(mavutil, transport, system_id)
        else:
            if spec.kind == "memory":
                raise ValueError(f"endpoint {spec}: a memory endpoint needs a transport")
            kwargs: dict[str, Any] = {"source_system": system_id, "source_component": 1, "autoreconnect": True}
            if spec.kind == "serial":
                kwargs["baud"] = spec.baud
            try:
                self.conn = mavutil.mavlink_connection(spec.connection_string, **kwargs)
            except Exception as exc:  # pymavlink raises plain exceptions for bad addresses/devices
                raise OSError(f"cannot open endpoint {spec}: {exc}") from exc
        self.conn.mav.robust_parsing = True
        self._batch: _DatagramBatch | None = None
        if spec.kind in ("udpin", "udpout") or transport is not None:
            # frames sent within one step go out as one datagram (MAVLink over UDP allows several frames per
            # datagram; pymavlink, MAVSDK and MAVProxy parse them): far fewer syscalls at 1 kHz
            self._batch = _DatagramBatch(self.conn)
            self.conn.mav.file = self._batch
        if spec.kind == "serial":
            # a UART whose reader stalls must drop output, not block the simulator
            # (pyserial leaves the descriptor blocking, so make it non-blocking here)
            fd = self.conn.port.fileno()
            fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) | os.O_NONBLOCK)
            self.conn.mav.file = _NonBlockingSerial(self.conn, self.stats)
        if signing_key is not None:
            key = signing_key if isinstance(signing_key, SigningKey) else SigningKey(signing_key)
            allow = self._allow_unsigned if require_signing else (lambda _mav, _id: True)
            enable_signing(self.conn.mav, key, link_id=link, allow_unsigned=allow)

    def _allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        name = mav_name(msg_id)
        if name in COMMAND_MESSAGES:
            self.stats.rejected_signing += 1
            return False
        return True

    def fileno(self) -> int:
        return int(self.conn.fd)

    def poll(self, max_messages: int, budget_s: float = RECEIVE_BUDGET_S) -> list[Any]:
        """Drain what has arrived without blocking: at most `max_messages`, and parsing stops once `budget_s`
        of wall time is spent, as ArduPilot's GCS_MAVLINK::update_receive stops at its time budget (checked
        per parsed packet or 100 bytes). What is left waits in the socket for the next poll, and a flood beyond
        that overflows the socket's buffer: the link loses frames, the physics keeps its pace. Bad frames are
        counted, not returned. `backlog` tells afterwards whether it stopped with input left (frames may then
        wait in the parser's buffer, where no select() sees them)."""
        out: list[Any] = []
        conn = self.conn
        end = time.perf_counter() + budget_s
        self.backlog = True
        for _ in range(max_messages * 4):
            if len(out) >= max_messages or time.perf_counter() > end:
                break
            try:
                msg = conn.recv_msg()
            except Exception as exc:  # a broken device or socket: count it, keep serving the other links
                self.stats.rx_bad += 1
                self.stats.bad_reasons[f"receive error: {exc}"] += 1
                self.backlog = False
                break
            if msg is None:
                if not self._readable():
                    self.backlog = False
                    break
                continue
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                self.stats.rx_bad += 1
                self.stats.bad_reasons[bad_data_kind(str(getattr(msg, "reason", "")))] += 1
                continue
            if mtype.startswith("UNKNOWN"):
                self.stats.rx_bad += 1
                self.stats.bad_reasons["unknown message id"] += 1
                continue
            self.stats.rx_messages += 1
            out.append(msg)
        return out

    def _readable(self) -> bool:
        if isinstance(self.conn, _TransportConnection):
            return self.conn.readable()
        try:
            r, _, _ = select.select([self.conn.fd], [], [], 0)
        except (OSError, ValueError):
            return False
        return bool(r)

    def send(self, msg: Any, component: int) -> None:
        mav = self.conn.mav
        mav.srcComponent = component
        try:
            mav.send(msg)
        except OSError as exc:
            log.debug("link %d (%s): send failed: %s", self.link, self.spec, exc)
            return
        finally:
            mav.srcComponent = 1
        self.stats.tx_messages += 1

    def forward(self, buf: bytes) -> None:
        """Re-send a frame received on another link, byte for byte (its source ids and signature kept)."""
        try:
            self.conn.mav.file.write(buf)
        except OSError as exc:
            log.debug("link %d (%s): forward failed: %s", self.link, self.spec, exc)
            return
        self.stats.tx_messages += 1

    def flush(self) -> None:
        """Send what `send` queued (UDP); a no-op for streams, which write at once."""
        if self._batch is not None:
            self._batch.flush()

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass


class _DatagramBatch:
    """What pymavlink's encoder writes to for a UDP endpoint: frames collect until `flush` (or until the
    datagram would pass ~1400 bytes, to stay within a typical MTU off loopback)."""

    MAX_DATAGRAM_BYTES = 1400

    def __init__(self, conn: Any) -> None:
        self._conn = conn
        self._parts: list[bytes] = []
        self._size = 0

    def write(self, buf: bytes) -> None:
        if self._size + len(buf) > self.MAX_DATAGRAM_BYTES:
            self.flush()
        self._parts.append(bytes(buf))
        self._size += len(buf)

    def flush(self) -> None:
        if self._parts:
            data = b"".join(self._parts)
            self._parts.clear()
            self._size = 0
            self._conn.write(data)


class _TransportConnection:
    """The part of a pymavlink UDP connection (`mavutil.mavudp`) an `Endpoint` uses, over a given transport: each
    received datagram is queued whole and parsed as `mavudp.recv_msg` parses it (one `parse_char` per call);
    `write` sends one datagram. No descriptor: `fd` is None (the server's select skips it)."""

    fd = None

    def __init__(self, mavutil: Any, transport: Transport, system_id: int) -> None:
        self.transport = transport
        self.mav = mavutil.mavlink.MAVLink(self, srcSystem=system_id, srcComponent=1)
        self._rx: collections.deque[bytes] = collections.deque()
        self.on_input: Callable[[], None] | None = None  # called after each datagram is queued (a driver's wake-up)
        transport.start(self._received)

    def _received(self, data: bytes, _source: Address) -> None:
        self._rx.append(data)
        if self.on_input is not None:
            self.on_input()

    def readable(self) -> bool:
        return bool(self._rx)

    def recv_msg(self) -> Any:
        return self.mav.parse_char(self._rx.popleft() if self._rx else b"")

    def write(self, buf: bytes) -> None:
        self.transport.send(bytes(buf))

    def close(self) -> None:
        self.transport.close()


class _NonBlockingSerial:
    """What pymavlink's encoder writes to for a serial endpoint: drops a frame the device cannot take."""

    def __init__(self, conn: Any, stats: LinkStats) -> None:
        self._conn, self._stats = conn, stats
        self._fd = conn.port.fileno()

    def write(self, buf: bytes) -> None:
        # os.write, not pyserial's write: on a full non-blocking port pyserial retries EAGAIN forever
        try:
            n = os.write(self._fd, bytes(buf))
        except BlockingIOError:
            self._stats.tx_dropped += 1
            return
        except OSError as exc:
            self._stats.tx_dropped += 1
            log.debug("serial %s: write failed: %s", self._conn.device, exc)
            return
        if n < len(buf):
            self._stats.tx_dropped += 1  # the tail of this frame was lost, as on an overrun UART


_NUMBERS = re.compile(r"0x[0-9a-fA-F]+|\d+")


def bad_data_kind(reason: str) -> str:
    """pymavlink's reason for a bad frame without the ids and CRC values it quotes, so that the counters
    hold a few kinds (bad CRC, bad prefix, invalid signature, ...) and not one entry per frame."""
    kind = _NUMBERS.sub("#", reason).strip()
    return kind or "bad data"


def mav_name(msg_id: int) -> str:
    from pymavlink.dialects.v20 import ardupilotmega as dialect

    cls = dialect.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else f"UNKNOWN_{msg_id}"

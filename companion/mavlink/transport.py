"""How MAVLink bytes travel: the `Transport` protocol, an in-memory pair, and the link's own transports.

A `Transport` sends bytes and delivers what it receives, with the sender's address, to one callback; the link
(`companion.mavlink.link.MavlinkLink(config, transport=...)`) and the SITL's endpoints (`sitl.endpoints.Endpoint(...,
transport=...)`) take one instead of opening a socket.

`InMemoryPair` is two ends of a datagram pipe: bytes sent on one end reach the other end's callback as one whole
datagram, byte for byte, exactly as the same `send` over UDP would; delivery is scheduled with `loop.call_soon` on the
running event loop, so the receiver runs later in the same loop, as it does for a socket, never inside the sender's
call (no re-entry into a half-finished send). No sockets, no threads: `uam rehearse --in-process` flies the SITL and
the companion back to back over it.

The link's endpoints (pymavlink connection-string syntax, `parse_endpoint`) are `LinkTransport`s, chosen from the
endpoint's kind in one place (`link_transport`): `UdpListen` (udpin), `UdpConnect` (udpout), `TcpClient` (tcp),
`SerialPort` (a device); a given `Transport` is one through `GivenTransport`. The link sees only the protocol and
its four flags (whole datagrams or a stream, a peer to learn, reopened after a failure, a device waited for), so a
new carrier is a class here, not a branch in the link. Sending never waits: what a transport cannot take now is
refused (False) and the link counts it.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import fcntl
import logging
import os
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

Address = tuple[Any, ...]
Receiver = Callable[[bytes, Address], None]

log = logging.getLogger(__name__)


class Transport(Protocol):
    """A datagram (or byte-stream) carrier for MAVLink frames."""

    @property
    def name(self) -> str:
        """For logs: what this transport is (e.g. "memory:companion")."""
        ...

    def start(self, receive: Receiver) -> None:
        """Deliver every datagram received from now on to `receive(data, source_address)`."""
        ...

    def send(self, data: bytes) -> bool:
        """Hand `data` over without waiting; False when it was dropped (nobody listening, closed)."""
        ...

    def close(self) -> None:
        """Stop sending and delivering; idempotent."""
        ...


class InMemoryEnd:
    """One end of an `InMemoryPair` (a `Transport`)."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.address: Address = ("memory", label)
        self.peer: InMemoryEnd | None = None
        self._receive: Receiver | None = None
        self._closed = False

    @property
    def name(self) -> str:
        return f"memory:{self.label}"

    def start(self, receive: Receiver) -> None:
        if self._closed:
            raise RuntimeError(f"{self.name} is closed")
        self._receive = receive

    def send(self, data: bytes) -> bool:
        """As a UDP send to a peer that may not listen yet: dropped (False) when the other end is not started or
        closed. Needs a running event loop (delivery is `loop.call_soon`)."""
        peer = self.peer
        if self._closed or peer is None or peer._receive is None or peer._closed:
            return False
        asyncio.get_running_loop().call_soon(peer._deliver, bytes(data), self.address)
        return True

    def _deliver(self, data: bytes, source: Address) -> None:
        receive = self._receive
        if receive is not None and not self._closed:  # closed while the datagram was in flight: lost, as on UDP
            receive(data, source)

    def close(self) -> None:
        self._closed = True
        self._receive = None


class InMemoryPair:
    """Two connected `InMemoryEnd`s: `pair.a` and `pair.b`; what one sends, the other receives."""

    def __init__(self, label_a: str = "a", label_b: str = "b") -> None:
        if label_a == label_b:
            raise ValueError(f"InMemoryPair: the ends need different labels (both {label_a!r})")
        self.a, self.b = InMemoryEnd(label_a), InMemoryEnd(label_b)
        self.a.peer, self.b.peer = self.b, self.a


# ---- endpoints and the link's own transports -------------------------------------------------------------------

ENDPOINT_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, DEVICE,BAUD or DEVICE (e.g. /dev/serial0,921600)"
DEFAULT_BAUD = 115200  # pymavlink's default for a serial device given without a baud rate
WRITE_BUFFER_LIMIT_BYTES = 65536  # ~0.7 s of a 921600 baud UART: beyond it a frame is stale, drop it
_SERIAL_READ_BYTES = 4096

Lost = Callable[[str], None]


@dataclasses.dataclass(frozen=True, slots=True)
class Endpoint:
    """A parsed endpoint: kind is "udpin", "udpout", "tcp" or "serial"; host/port for the network kinds,
    device/baud for serial."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def parse_endpoint(text: str) -> Endpoint:
    """Parse a connection string; ValueError naming the value and the accepted forms when it is malformed."""
    if not isinstance(text, str):
        raise ValueError(f"endpoint {text!r} must be a string; accepted forms: {ENDPOINT_FORMS}")
    if not text.strip():
        raise ValueError(f"endpoint {text!r} is empty; accepted forms: {ENDPOINT_FORMS}")
    for kind in ("udpin", "udpout", "tcp"):
        if text.startswith(kind + ":"):
            host, sep, port = text[len(kind) + 1 :].rpartition(":")
            if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError(
                    f"endpoint {text!r}: expected {kind}:HOST:PORT with a port in 1..65535; "
                    f"accepted forms: {ENDPOINT_FORMS}"
                )
            return Endpoint(kind, host=host, port=int(port))
    if text.startswith("/"):
        device, sep, baud = text.rpartition(",")
        if not sep:
            return Endpoint("serial", device=text, baud=DEFAULT_BAUD)
        if not device or not baud.isdigit() or int(baud) <= 0:
            raise ValueError(
                f"endpoint {text!r}: expected DEVICE,BAUD with a positive baud rate; accepted forms: {ENDPOINT_FORMS}"
            )
        return Endpoint("serial", device=device, baud=int(baud))
    raise ValueError(f"endpoint {text!r} not understood; accepted forms: {ENDPOINT_FORMS}")


@runtime_checkable
class LinkTransport(Protocol):
    """A transport as `MavlinkLink` drives it: opened (and, where it `reopens`, reopened after a failure) on the
    running event loop; what it receives goes to `receive(data, source_address)`, a failure of the carrier to
    `lost(why)` (once, after which it is closed). Its flags say how the link treats it:

    - `datagrams`: every delivery is whole frames (UDP, in-memory): a frame cut at its end is dropped, never
      completed by the next one; otherwise a byte stream (TCP, serial) whose frames may span deliveries.
    - `learns_peer`: it has no peer of its own (udpin): the link locks one from the received traffic and names it
      in every `send`; otherwise `send` ignores `to`.
    - `reopens`: a failure is an outage, reopened every `reconnect_interval_s` (TCP, serial).
    - `waits_for_device`: a failed first open is waited for, not an error (a USB flight controller's device appears
      only once it is powered)."""

    datagrams: bool
    learns_peer: bool
    reopens: bool
    waits_for_device: bool

    @property
    def name(self) -> str: ...

    async def open(self, receive: Receiver, lost: Lost) -> None:
        """Open (OSError when it cannot) and deliver from now on."""
        ...

    def send(self, data: bytes, to: Address | None) -> bool:
        """Hand `data` over without waiting; False when it could not take it now (not open, a full buffer, no
        peer), and the frame is dropped."""
        ...

    def close(self) -> None:
        """Stop sending and delivering; idempotent, and a closed transport may be opened again."""
        ...


class _OnEndpoint:
    """A transport an `Endpoint` names: the flags' defaults (a datagram carrier with a peer of its own)."""

    datagrams = True
    learns_peer = False
    reopens = False
    waits_for_device = False

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint

    @property
    def name(self) -> str:
        return str(self.endpoint)


class _AsyncioTransport(_OnEndpoint):
    """An asyncio socket transport; `send` refuses a frame while the kernel's buffer (TCP: asyncio's) holds over
    `WRITE_BUFFER_LIMIT_BYTES`: it would be stale by the time it left."""

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._t: Any = None  # asyncio.DatagramTransport | asyncio.Transport while open

    def _writable(self) -> Any:
        t = self._t
        if t is None or t.is_closing() or t.get_write_buffer_size() > WRITE_BUFFER_LIMIT_BYTES:
            return None
        return t

    def close(self) -> None:
        t, self._t = self._t, None
        if t is not None:
            t.close()


class UdpListen(_AsyncioTransport):
    """`udpin:HOST:PORT`: bound there; replies go to the peer the link locked (nothing is sent before one is)."""

    learns_peer = True

    async def open(self, receive: Receiver, lost: Lost) -> None:
        ep = self.endpoint
        loop = asyncio.get_running_loop()
        self._t, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(receive, self.name), (ep.host, ep.port))

    def send(self, data: bytes, to: Address | None) -> bool:
        t = self._writable()
        if t is None or to is None:
            return False  # nobody has spoken to us yet: no one to reply to
        t.sendto(data, to)
        return True


class UdpConnect(_AsyncioTransport):
    """`udpout:HOST:PORT`: sends there and receives its replies."""

    async def open(self, receive: Receiver, lost: Lost) -> None:
        ep = self.endpoint
        loop = asyncio.get_running_loop()
        self._t, _ = await loop.create_datagram_endpoint(
            lambda: _Datagrams(receive, self.name), remote_addr=(ep.host, ep.port)
        )

    def send(self, data: bytes, to: Address | None) -> bool:
        t = self._writable()
        if t is None:
            return False
        t.sendto(data)
        return True


class TcpClient(_AsyncioTransport):
    """`tcp:HOST:PORT`: a TCP client, a byte stream; a connection the other side drops is lost (and reopened)."""

    datagrams = False
    reopens = True

    async def open(self, receive: Receiver, lost: Lost) -> None:
        ep = self.endpoint
        loop = asyncio.get_running_loop()
        t, _ = await loop.create_connection(lambda: _Stream(self, receive, lost), ep.host, ep.port)
        if t.is_closing():  # dropped by the other side before it was ours: not open
            t.close()
            raise OSError(f"{self.name}: the connection closed as it opened")
        self._t = t

    def send(self, data: bytes, to: Address | None) -> bool:
        t = self._writable()
        if t is None:
            return False
        t.write(data)
        return True


class SerialPort(_OnEndpoint):
    """`DEVICE[,BAUD]`: a serial port (pyserial opens it), non-blocking, watched with `loop.add_reader`. A read
    that fails (EOF, EIO, ENXIO: the cable came out) is lost, and the descriptor unwatched at once: readable at EOF
    for ever, it would spin the loop. A partial write loses the frame's tail, as an overrun UART would."""

    datagrams = False
    reopens = True
    waits_for_device = True

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._port: Any = None
        self._fd = -1
        self._loop: asyncio.AbstractEventLoop | None = None

    async def open(self, receive: Receiver, lost: Lost) -> None:
        import serial  # pyserial, only needed for this transport

        ep = self.endpoint
        try:
            port = serial.Serial(ep.device, ep.baud, timeout=0, write_timeout=0)
        except (serial.SerialException, ValueError) as exc:
            raise OSError(str(exc)) from exc
        fd = port.fileno()
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) | os.O_NONBLOCK)
        self._port, self._fd, self._loop = port, fd, asyncio.get_running_loop()
        self._loop.add_reader(fd, self._readable, receive, lost, ("serial", ep.device))

    def _readable(self, receive: Receiver, lost: Lost, source: Address) -> None:
        try:
            data = os.read(self._fd, _SERIAL_READ_BYTES)
        except BlockingIOError:
            return
        except OSError as exc:
            self.close()
            lost(f"serial read failed: {exc}")
            return
        if not data:
            self.close()
            lost("serial read failed: end of file")
            return
        receive(data, source)

    def send(self, data: bytes, to: Address | None) -> bool:
        if self._port is None:
            return False
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            return False
        except OSError as exc:
            log.debug("serial %s: write failed: %s", self.name, exc)
            return False
        return n == len(data)

    def close(self) -> None:
        port, self._port = self._port, None
        if port is None:
            return
        if self._loop is not None:
            self._loop.remove_reader(self._fd)
        self._fd = -1
        with contextlib.suppress(OSError):
            port.close()


class GivenTransport:
    """A plain `Transport` (an in-memory pair's end, the fault layer over one) as the link's: whole datagrams, never
    reopened; `learns_peer` as the config's endpoint would (udpin: the link locks the first flight controller's
    address it hears, here the pair's other end)."""

    datagrams = True
    reopens = False
    waits_for_device = False

    def __init__(self, inner: Transport, learns_peer: bool) -> None:
        self.inner = inner
        self.learns_peer = learns_peer

    @property
    def name(self) -> str:
        return self.inner.name

    async def open(self, receive: Receiver, lost: Lost) -> None:
        self.inner.start(receive)

    def send(self, data: bytes, to: Address | None) -> bool:
        return self.inner.send(data)

    def close(self) -> None:
        self.inner.close()


_LINK_TRANSPORTS: dict[str, Callable[[Endpoint], LinkTransport]] = {
    "udpin": UdpListen,
    "udpout": UdpConnect,
    "tcp": TcpClient,
    "serial": SerialPort,
}


def link_transport(endpoint: Endpoint) -> LinkTransport:
    """The transport an endpoint names (not yet open)."""
    return _LINK_TRANSPORTS[endpoint.kind](endpoint)


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, receive: Receiver, name: str) -> None:
        self._receive = receive
        self._name = name

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self._receive(data, addr)

    def error_received(self, exc: Exception) -> None:
        # e.g. ECONNREFUSED on udpout while the peer is not up yet: keep going
        log.debug("MAVLink UDP %s: %s", self._name, exc)


class _Stream(asyncio.Protocol):
    def __init__(self, owner: TcpClient, receive: Receiver, lost: Lost) -> None:
        self._owner = owner
        self._receive = receive
        self._lost = lost
        self._source: Address = (owner.endpoint.host, owner.endpoint.port)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._transport = transport

    def data_received(self, data: bytes) -> None:
        self._receive(data, self._source)

    def connection_lost(self, exc: Exception | None) -> None:
        if self._owner._t is not self._transport:
            return  # closed by our side (the link's close, or a failure already reported)
        self._owner._t = None
        self._transport.close()
        self._lost(str(exc or "closed by the autopilot's side"))

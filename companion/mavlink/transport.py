"""What a MAVLink link needs of its transport, and an in-memory one for running two ends in one process.

A `Transport` sends bytes and delivers what it receives, with the sender's address, to one callback; the link
(`companion.mavlink.link.MavlinkLink(config, transport=...)`) and the SITL's endpoints (`sitl.endpoints.Endpoint(...,
transport=...)`) take one instead of opening a socket. The link's own UDP, TCP and serial transports are still
opened by the link from its endpoint string (the default when no transport is given).

`InMemoryPair` is two ends of a datagram pipe: bytes sent on one end reach the other end's callback as one whole
datagram, byte for byte, exactly as the same `send` over UDP would; delivery is scheduled with `loop.call_soon` on the
running event loop, so the receiver runs later in the same loop, as it does for a socket, never inside the sender's
call (no re-entry into a half-finished send). No sockets, no threads: `uam rehearse --in-process` flies the SITL and
the companion back to back over it.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any, Protocol

Address = tuple[Any, ...]
Receiver = Callable[[bytes, Address], None]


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

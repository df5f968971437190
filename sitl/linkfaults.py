"""Link faults between the SITL and the companion: lost, duplicated, reordered and corrupted datagrams, garbage
and mutated frames, telemetry latency, jitter and spikes, and outages (issue 15's fault injection, the link's part).

`FaultyTransport` wraps the SITL's end of the in-memory transport (`uam rehearse --in-process`, `uam campaign`), so
each fault hits real MAVLink bytes on their way, in both directions (telemetry to the companion, setpoints and
commands to the SITL), drawn from the SITL's seed: the same faults on every run of a seed. Over UDP the operating
system's own loopback carries the bytes; `uam sitl` refuses link faults there rather than pretend to apply them.

What each fault does to a flight, each shown by a test in tests/test_link_faults.py:
- garbage and mutated frames, duplication and reordering on the way to the companion, at the rates of a poor radio
  link: the companion drops what does not parse or verify (each datagram parsed on its own; pymavlink's CRC;
  signing where a key is set), takes a duplicate or an overtaken sample as no news, keeps its loop on rate and
  keeps holding (a mutated frame that happens to pass the CRC is a forged frame: the link-trust rules of issue 10
  answer it, signing above all).
- loss and corruption both ways (5 % and 1 %): the companion keeps holding.
- latency (telemetry 30 ms with 20 ms of jitter throughout and 0.1 s more for 1 s of the hold; setpoints 20 ms
  with 5 ms of jitter): the companion keeps holding. A 0.3 s telemetry spike in the hold (held on, 1.2 N of force
  error) is the abort sequence: each ATTITUDE's lateness against the on-time ones (companion/mavlink/telemetry.py,
  `Lateness`) trips the supervisor's `telemetry_late`. Setpoints 50 ms late (a 60 ms round trip; 50 ms held) slid
  the tip off the target at the end of the ramp, and the body struck it: the companion now times each setpoint to
  its thrust's echo in ATTITUDE_TARGET (companion/mavlink/echo.py) and aborts on a round trip of 55 ms or more for
  1.5 s (`loop_delay`), before the approach; a tip that slides all the same is a lost contact at once.
- an outage (nothing in either direction for `outage_s` from `outage_start_s` of simulation time): the autopilot
  flies the last setpoint for its GUID_TIMEOUT, then levels and holds altitude; the companion, on the vehicle's
  wall-time limits, aborts 0.3 s in (stale), hands the vehicle to the autopilot's land mode once blind for 1 s, and
  asks again when the link is back: the autopilot lands it, the log complete.
In lockstep (sitl/inprocess.py) time moves whenever the companion waits, so a setpoint lost on the way to the SITL,
an ATTITUDE lost or still on its way to the companion, and an outage all let the simulation run on as the vehicle
would, with no special case.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import random
from collections.abc import Callable
from typing import Any

from companion.control.params import param, validate
from companion.mavlink.transport import Address, Receiver, Transport

DIRECTIONS = ("both", "to_companion", "to_sitl")


@dataclasses.dataclass(frozen=True, slots=True)
class LinkFaultParams:
    """Per-datagram fault probabilities (each direction draws its own), telemetry delays and one optional outage."""

    loss: float = param(0.0, unit="-", min=0.0, max=0.5, doc="share of datagrams lost")
    duplicate: float = param(0.0, unit="-", min=0.0, max=0.5, doc="share of datagrams delivered twice")
    reorder: float = param(0.0, unit="-", min=0.0, max=0.5, doc="share held back behind the next datagram")
    corrupt: float = param(0.0, unit="-", min=0.0, max=0.5, doc="share with 1-3 bytes flipped")
    garbage: float = param(0.0, unit="-", min=0.0, max=2.0, doc="random datagrams injected per datagram sent")
    mutate: float = param(
        0.0, unit="-", min=0.0, max=2.0, doc="copies of a datagram with one byte changed, injected per datagram"
    )
    direction: str = "both"  # both | to_companion (telemetry) | to_sitl (setpoints, commands)
    outage_start_s: float | None = None  # simulation time of the outage's start (None: no outage)
    outage_s: float = param(0.0, unit="s", min=0.0, max=600.0, doc="how long nothing gets through")
    # in `direction`: each datagram delayed latency_s plus a random share of jitter_s (simulation time; the order
    # kept, as a serial radio keeps it), from latency_start_s (None: the start) for latency_window_s (None: to the
    # end): a steady latency, or a spike
    latency_s: float = param(0.0, unit="s", min=0.0, max=2.0, doc="one-way delay")
    jitter_s: float = param(0.0, unit="s", min=0.0, max=1.0, doc="one-way delay's random part, up to this")
    latency_start_s: float | None = None
    latency_window_s: float | None = None

    def __post_init__(self) -> None:
        validate(self)
        for name in ("latency_start_s", "latency_window_s"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int | float) or not v >= 0.0):
                raise ValueError(f"LinkFaultParams.{name} = {v!r}: a time >= 0 s, or null")
        if self.direction not in DIRECTIONS:
            raise ValueError(f"LinkFaultParams.direction = {self.direction!r}; allowed: {', '.join(DIRECTIONS)}")
        start = self.outage_start_s
        if start is not None and (isinstance(start, bool) or not isinstance(start, int | float) or not start >= 0.0):
            raise ValueError(f"LinkFaultParams.outage_start_s = {start!r}: a time >= 0 s, or null for none")

    @property
    def active(self) -> bool:
        return any((self.loss, self.duplicate, self.reorder, self.corrupt, self.garbage, self.mutate)) or (
            (self.outage_start_s is not None and self.outage_s > 0.0) or self.delays
        )

    @property
    def delays(self) -> bool:
        return self.latency_s > 0.0 or self.jitter_s > 0.0

    def in_latency(self, t_s: float) -> bool:
        start = 0.0 if self.latency_start_s is None else self.latency_start_s
        end = math.inf if self.latency_window_s is None else start + self.latency_window_s
        return self.delays and start <= t_s < end

    def in_outage(self, t_s: float) -> bool:
        start = self.outage_start_s
        return start is not None and start <= t_s < start + self.outage_s


@dataclasses.dataclass(slots=True)
class FaultCounts:
    passed: int = 0
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    garbage: int = 0
    mutated: int = 0
    outage: int = 0
    delayed: int = 0


class _Direction:
    """The faults of one direction: `emit(data, deliver)` hands on what survives, in the order it arrives."""

    def __init__(self, params: LinkFaultParams, rng: random.Random, clock: Callable[[], float]) -> None:
        self.p, self.rng, self.clock = params, rng, clock
        self.counts = FaultCounts()
        self._held: bytes | None = None  # a datagram held back behind the next one (reordering)

    def _flip(self, data: bytes, n: int) -> bytes:
        b = bytearray(data)
        for _ in range(n):
            i = self.rng.randrange(len(b))
            b[i] ^= 1 << self.rng.randrange(8)
        return bytes(b)

    def _extra(self, rate: float) -> int:
        """How many injections `rate` (a mean per datagram, up to 2) makes now."""
        whole = int(rate)
        return whole + (1 if self.rng.random() < rate - whole else 0)

    def emit(self, data: bytes, deliver: Callable[[bytes], None]) -> None:
        p, rng, c = self.p, self.rng, self.counts
        if p.in_outage(self.clock()):
            c.outage += 1
            self._held = None
            return
        for _ in range(self._extra(p.garbage)):
            c.garbage += 1
            junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 280)))
            deliver(b"\xfd" + junk if rng.random() < 0.5 else junk)  # half of them open like a MAVLink 2 frame
        for _ in range(self._extra(p.mutate)):
            c.mutated += 1
            deliver(self._flip(data, 1) if data else data)
        if rng.random() < p.loss:
            c.lost += 1
            return
        if data and rng.random() < p.corrupt:
            c.corrupted += 1  # a flipped bit fails the frame's CRC (or its signature)
            data = self._flip(data, rng.randrange(1, 4))
        if self._held is None and rng.random() < p.reorder:
            c.reordered += 1
            self._held = data
            return
        c.passed += 1
        deliver(data)
        if rng.random() < p.duplicate:
            c.duplicated += 1
            deliver(data)
        if self._held is not None:
            held, self._held = self._held, None
            deliver(held)


class _DelayLine:
    """One direction's latency: what `put` is handed while the latency is on waits `latency_s` plus a random share of
    `jitter_s`, and whatever comes after it waits behind it (the order kept, as a serial radio keeps it); `release`
    hands on what is due. Items are opaque to it (a datagram, or a datagram and its source)."""

    def __init__(self, params: LinkFaultParams, rng: random.Random, counts: FaultCounts) -> None:
        self.p, self.rng, self.counts = params, rng, counts
        self._queue: collections.deque[tuple[float, Any]] = collections.deque()  # (due time, item)
        self._last_due = -math.inf

    def put(self, now: float, item: Any, out: Callable[[Any], bool]) -> bool:
        p = self.p
        delay = p.in_latency(now)
        if not (delay or self._queue):
            return out(item)
        extra = p.latency_s + self.rng.random() * p.jitter_s if delay else 0.0
        self._last_due = max(now + extra, self._last_due)
        self.counts.delayed += delay
        self._queue.append((self._last_due, item))
        return True

    def release(self, now: float, out: Callable[[Any], bool]) -> bool:
        ok, q = True, self._queue
        while q and q[0][0] <= now:
            ok = out(q.popleft()[1]) and ok
        return ok


class FaultyTransport:
    """`inner` (the SITL's end of a link) with `params`' faults on what it sends and what it receives. `clock` is
    the simulation time (s) the outage and the latency are timed on; `seed` draws every fault."""

    def __init__(self, inner: Transport, params: LinkFaultParams, seed: int, clock: Callable[[], float]) -> None:
        self.inner, self.params, self.clock = inner, params, clock
        rng = random.Random(f"uam-link-faults-{seed}")
        none = LinkFaultParams()
        d = params.direction
        self.down = _Direction(params if d != "to_sitl" else none, random.Random(rng.random()), clock)  # to companion
        self.up = _Direction(params if d != "to_companion" else none, random.Random(rng.random()), clock)  # to SITL
        self._down_line = _DelayLine(self.down.p, random.Random(rng.random()), self.down.counts)
        self._up_line = _DelayLine(self.up.p, random.Random(rng.random()), self.up.counts)
        self._receive: Receiver | None = None

    @property
    def name(self) -> str:
        return f"{self.inner.name} (with link faults)"

    def start(self, receive: Receiver) -> None:
        self._receive = receive

        def faulty(data: bytes, source: Address) -> None:
            self.up.emit(data, lambda d: self._up_line.put(self.clock(), (d, source), self._to_sitl))

        self.inner.start(faulty)

    def _to_sitl(self, item: tuple[bytes, Address]) -> bool:
        if self._receive is not None:
            self._receive(*item)
        return True

    def release_due(self) -> bool:
        """Hand on the delayed datagrams whose time has come, each direction in its order (called between the
        simulation's periods: a setpoint released here is read at once); False if a send failed."""
        now = self.clock()
        ok = self._down_line.release(now, self.inner.send)
        self._up_line.release(now, self._to_sitl)
        return ok

    def send(self, data: bytes) -> bool:
        now = self.clock()
        ok = self._down_line.release(now, self.inner.send)

        def deliver(d: bytes) -> None:
            nonlocal ok
            ok = self._down_line.put(now, d, self.inner.send) and ok

        self.down.emit(data, deliver)
        return ok

    def close(self) -> None:
        self.inner.close()

    def summary(self) -> str:
        def line(c: FaultCounts) -> str:
            return ", ".join(f"{k} {v}" for k, v in dataclasses.asdict(c).items() if v or k == "passed")

        return f"to the companion: {line(self.down.counts)}; from it: {line(self.up.counts)}"

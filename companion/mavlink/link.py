"""The companion's MAVLink link: asyncio transports carrying pymavlink's MAVLink 2 codec.

    async with open_link(LinkConfig("udpout:127.0.0.1:14550")) as link:
        link.add_listener(telemetry.update)
        result = await link.command_long(1, 1, 400, (1.0,))

Transports (pymavlink connection-string syntax; `companion.mavlink.transport` has them behind one protocol):
`udpin:HOST:PORT` listens and talks to the flight controller once it is heard (see below), `udpout:HOST:PORT` sends
to that address and receives its replies, `tcp:HOST:PORT` connects as a TCP client, `DEVICE,BAUD` or `DEVICE` opens
a serial port (non-blocking, watched with `loop.add_reader`). `MavlinkLink(config, transport=...)` carries the
frames on a given `companion.mavlink.transport.Transport` instead (an in-memory pair: SITL and companion in one
process).
Receiving never blocks and never polls; sending never waits: a frame the transport cannot take now (no UDP
peer yet, a full serial buffer, a TCP buffer over `WRITE_BUFFER_LIMIT_BYTES`) is dropped and counted.

Framing, CRC and signing are pymavlink's (set up by `companion.mavlink.signing`, shared with the SITL).
Malformed input (garbage, truncated frames, bad CRC, bad signatures, unknown message ids) is counted in
`link.stats` and skipped, never raised. With a signing key, every outgoing frame is signed and every incoming
frame must be correctly signed to reach a listener, a waiter or the telemetry: a wrong signature or a replayed
(not newer) timestamp is dropped (`stats.rx_bad_signature`), and so is an unsigned frame
(`stats.rx_unsigned_dropped`) unless its message is in `UNSIGNED_ALLOWED` (RADIO_STATUS, which a SiK radio
injects unsigned and which can change no mode, arming state or setpoint; counted in `stats.rx_unsigned`).
Only a verified frame advances its stream's timestamp, so a forged one cannot make genuine frames "old".

Outages (a flight-controller reboot, a re-plugged USB cable, a radio fade) are survived, never hidden: a serial port
that fails (EOF, EIO, ENXIO) or is missing at start, and a TCP connection that drops, are reopened every
`reconnect_interval_s`; on every transport, no frame from the flight controller for `outage_s` is logged as an
outage and the first frame after it as its end, with the duration (`stats.outages`, `stats.reconnects`,
`add_restored_listener`). Nothing is reset by a reconnection: the telemetry keeps the ages of its last samples, so
the safety supervisor sees the gap as stale telemetry and the mission's `link_lost_exit_s` counts it.

On `udpin` the reply address is locked to the first sender of a valid (and, with a key, correctly signed)
frame from the flight controller (`LinkConfig.autopilot_system`/`autopilot_component`); until then nothing
is sent and frames of other components are dropped (`stats.rx_before_peer`), after it datagrams from any
other address are dropped unread (`stats.rx_refused_sender`; each new address logged once). Only once the locked
address has been silent for `peer_relock_s` (the flight controller or its router restarted on a new port) may a
new one be locked, by the same rule. Frames from our own system + component (a routing loop echoing us back)
are ignored (`stats.rx_echo`).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import logging
import math
import struct
import time
from collections.abc import AsyncIterator, Callable, Sequence
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.control.params import param, validate
from companion.mavlink.signing import SigningKey, enable_signing, load_signing_key
from companion.mavlink.transport import (
    Address,
    Endpoint,
    GivenTransport,
    LinkTransport,
    Transport,
    link_transport,
    parse_endpoint,
)

log = logging.getLogger(__name__)

Message = mavlink.MAVLink_message
Target = tuple[int, int]  # (system id, component id)

_PARAM_ID_MAX_CHARS = 16
_MAV_PARAM_TYPE_REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
# With a key, the only messages taken unsigned: a SiK radio's RADIO_STATUS (link quality; it cannot change a
# mode, an arming state or a setpoint). Everything else must carry a valid signature.
UNSIGNED_ALLOWED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS})


@dataclasses.dataclass(frozen=True)
class LinkConfig:
    """How the companion connects to the flight controller."""

    endpoint: str
    source_system: int = param(1, unit="-", min=1, max=255, doc="our MAVLink system id (the vehicle's)")
    source_component: int = param(191, unit="-", min=1, max=255, doc="our component id (ONBOARD_COMPUTER)")
    signing_key_file: str | None = None  # MAVLink 2 signing key file (see signing.py); None = no signing
    heartbeat_hz: float = param(1.0, unit="Hz", min=0.1, max=10.0, doc="rate of our own HEARTBEAT")
    autopilot_system: int = param(1, unit="-", min=1, max=255, doc="the flight controller's system id")
    autopilot_component: int = param(1, unit="-", min=1, max=255, doc="the flight controller's component id")
    reconnect_interval_s: float = param(
        1.0, unit="s", min=0.05, max=60.0, doc="serial / TCP: try to reopen a failed or missing port this often"
    )
    outage_s: float = param(
        1.0, unit="s", min=0.1, max=60.0, doc="no frame from the flight controller this long: logged as an outage"
    )
    peer_relock_s: float = param(
        2.0, unit="s", min=0.1, max=60.0, doc="udpin: the flight controller's address silent this long may change"
    )

    def __post_init__(self) -> None:
        validate(self)
        for name in ("source_system", "source_component", "autopilot_system", "autopilot_component"):
            v = getattr(self, name)
            if isinstance(v, bool) or not float(v).is_integer():
                raise ValueError(f"LinkConfig.{name} = {v!r} must be an integer in [1, 255]")
        if self.signing_key_file is not None:
            if not isinstance(self.signing_key_file, str):
                raise ValueError(f"LinkConfig.signing_key_file = {self.signing_key_file!r} must be a path or None")
            try:
                load_signing_key(self.signing_key_file)  # refused now, not when the link opens
            except ValueError as exc:
                raise ValueError(f"LinkConfig.signing_key_file: {exc}") from None
        parse_endpoint(self.endpoint)

    @property
    def parsed_endpoint(self) -> Endpoint:
        return parse_endpoint(self.endpoint)


@dataclasses.dataclass(frozen=True, slots=True)
class Frame:
    """One MAVLink frame that crossed the link. t_mono_s: event-loop time (s) of receipt or hand-over to the
    transport; raw: the exact frame bytes (signature included); direction: "rx" or "tx"."""

    msg: Message
    raw: bytes
    t_mono_s: float
    direction: str


@dataclasses.dataclass(slots=True)
class LinkStats:
    """Counters of one link (mutable: the link updates them in place)."""

    rx_frames: int = 0  # decoded frames delivered to listeners
    tx_frames: int = 0  # frames handed to the transport
    rx_bytes: int = 0  # every byte received, good or bad
    tx_bytes: int = 0
    rx_bad_crc: int = 0
    rx_bad_signature: int = 0  # wrong signature or replayed timestamp, dropped (only with a key)
    rx_bad_prefix: int = 0  # runs of bytes that are not a frame start (garbage)
    rx_truncated: int = 0  # a datagram ended inside a frame
    rx_bad_other: int = 0  # bad length, unknown incompat flags, undecodable payload
    rx_unknown_id: int = 0  # a valid frame of a message id our dialect does not know
    rx_unsigned: int = 0  # unsigned frames accepted while a key is set (UNSIGNED_ALLOWED only)
    rx_unsigned_dropped: int = 0  # unsigned frames dropped while a key is set
    rx_echo: int = 0  # our own frames coming back
    rx_before_peer: int = 0  # udpin: frames of other components dropped before the flight controller was heard
    rx_refused_sender: int = 0  # udpin: datagrams dropped from an address other than the flight controller's
    tx_dropped: int = 0  # frames the transport could not take (no peer, full buffer, closed)
    outages: int = 0  # times the flight controller fell silent for outage_s
    reconnects: int = 0  # serial / TCP ports reopened after a failure
    listener_errors: int = 0
    rx_by_type: collections.Counter[str] = dataclasses.field(default_factory=collections.Counter)


@dataclasses.dataclass(frozen=True, slots=True)
class CommandResult:
    """The outcome of a COMMAND_LONG. result: MAV_RESULT of the final COMMAND_ACK, None when none came;
    statustexts: STATUSTEXT texts from the target system between the first send and the ACK (for a
    refusal also those of severity WARNING or worse within a short grace after it, e.g. ArduPilot's
    "Arm: ..." reasons, which may follow the ACK)."""

    command: int
    result: int | None
    statustexts: tuple[str, ...]
    attempts: int
    progress_pct: int | None = None  # the last MAV_RESULT_IN_PROGRESS progress, if any
    result_param2: int | None = None

    @property
    def accepted(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED

    @property
    def timed_out(self) -> bool:
        return self.result is None

    @property
    def result_name(self) -> str:
        if self.result is None:
            return "NO_ACK"
        entry = mavlink.enums["MAV_RESULT"].get(self.result)
        return entry.name if entry is not None else str(self.result)

    def describe(self) -> str:
        reasons = f" ({'; '.join(self.statustexts)})" if self.statustexts else ""
        return f"command {self.command}: {self.result_name} after {self.attempts} attempt(s){reasons}"


def _param_id(msg: Message) -> str:
    pid = msg.param_id
    return pid.decode("ascii", errors="replace") if isinstance(pid, (bytes, bytearray)) else str(pid)


def _int_bits_as_float(value: float) -> float:
    """PX4's bytewise parameter encoding: the int32's bytes reinterpreted as the float param_value."""
    return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])


def _float_bits_as_int(value: float) -> float:
    return float(struct.unpack("<i", struct.pack("<f", value))[0])


class _MavFile:
    """What pymavlink's encoder writes to: hands each packed frame to the link's transport."""

    def __init__(self, link: MavlinkLink) -> None:
        self._link = link

    def write(self, buf: bytes) -> None:
        self._link._transmit(bytes(buf))


class MavlinkLink:
    """The link. Use `open_link(config)` (or `async with MavlinkLink(config) as link`).

    The endpoint's transport (`companion.mavlink.transport.link_transport`: UDP, TCP or serial) is opened on entry.
    `transport` injects another instead: a `LinkTransport` is driven as it is (its flags say how); a plain
    `Transport` (e.g. one end of an in-memory pair) has its datagrams handled as UDP datagrams of the endpoint's
    kind (udpin: peer locking). The endpoint still names the link in logs and the config."""

    def __init__(self, config: LinkConfig, transport: Transport | LinkTransport | None = None) -> None:
        self.config = config
        self.endpoint = config.parsed_endpoint
        if transport is None:
            self._t: LinkTransport = link_transport(self.endpoint)
        elif isinstance(transport, LinkTransport):
            self._t = transport
        else:
            self._t = GivenTransport(transport, learns_peer=self.endpoint.kind == "udpin")
        self.stats = LinkStats()
        self.mav = mavlink.MAVLink(_MavFile(self), config.source_system, config.source_component)
        self.mav.robust_parsing = True  # bad frames come back as BAD_DATA objects instead of exceptions
        self.mav.set_send_callback(self._on_sent)
        self._signed = config.signing_key_file is not None
        if config.signing_key_file is not None:
            key = SigningKey(load_signing_key(config.signing_key_file))
            enable_signing(self.mav, key, link_id=0, allow_unsigned=self._allow_unsigned)
        self._badsig_seen = 0
        self._listeners: list[Callable[[Frame], None]] = []
        self._waiters: list[tuple[Callable[[Message], bool], asyncio.Future[Message | None]]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._peer: Address | None = None  # a transport that learns_peer (udpin): the flight controller's address
        self._rx_addr: Address | None = None  # the sender of the datagram being parsed
        self._refused_addrs: set[Address] = set()
        self._pending_drop = False  # the frame being sent was dropped by the transport
        self._closed = True
        self._heartbeat_task: asyncio.Task[None] | None = None
        self._reconnect_task: asyncio.Task[None] | None = None
        self._watch_task: asyncio.Task[None] | None = None
        self._last_tx: Frame | None = None
        self._last_fc_rx_s: float | None = None  # event-loop time of the last frame from the flight controller
        self._last_peer_rx_s: float | None = None  # udpin: last datagram from the locked address
        self._outage_since_s: float | None = None  # the flight controller silent since (None: talking)
        self._lost_since_s: float | None = None  # serial / TCP: the port failed at (None: open)
        self._restored_listeners: list[Callable[[float], None]] = []

    # ---- lifecycle -----------------------------------------------------------------------------------------

    async def __aenter__(self) -> MavlinkLink:
        self._loop = asyncio.get_running_loop()
        try:
            await self._open()
        except OSError as exc:
            if not self._t.waits_for_device:
                raise
            # a USB flight controller's device appears only once it is powered: a missing port is waited for
            why = exc.__cause__ or exc
            log.warning("MAVLink %s: cannot open (%s); retrying every %g s", self.endpoint, why, self._retry_s())
            self._lost_since_s = self._loop.time()
        self._closed = False
        self._heartbeat_task = asyncio.create_task(self._heartbeat_loop(), name="mavlink-heartbeat")
        self._watch_task = asyncio.create_task(self._watch_loop(), name="mavlink-watch")
        if self._lost_since_s is not None:
            self._start_reconnect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        tasks = (self._heartbeat_task, self._watch_task, self._reconnect_task)
        self._heartbeat_task = self._watch_task = self._reconnect_task = None
        for task in tasks:
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        self._close()

    def _ids(self) -> tuple[int, int]:
        return self.config.source_system, self.config.source_component

    def _retry_s(self) -> float:
        return self.config.reconnect_interval_s

    # ---- outages and reconnection ------------------------------------------------------------------------------

    def add_restored_listener(self, fn: Callable[[float], None]) -> None:
        """Call `fn(outage_s)` when the flight controller is heard again after an outage (a reopened port or
        frames after a silence of `outage_s`): e.g. to ask again for the streams a rebooted autopilot forgot."""
        self._restored_listeners.append(fn)

    @property
    def connected(self) -> bool:
        """The transport is open (serial / TCP: not waiting to be reopened)."""
        return not self._closed and self._lost_since_s is None

    def _transport_lost(self, why: str) -> None:
        """The transport failed (a serial port gone, a TCP connection dropped): close it, log the outage and, where it
        `reopens`, reopen it in the background."""
        if self._closed or self._lost_since_s is not None:
            return
        self._t.close()
        self._reset_parser()
        self._lost_since_s = self._now()
        if not self._t.reopens:
            log.warning("MAVLink link %s lost: %s; not reopened", self._t.name, why)
            return
        log.warning("MAVLink link %s lost: %s; reopening every %g s", self.endpoint, why, self._retry_s())
        self._start_reconnect()

    def _start_reconnect(self) -> None:
        if self._reconnect_task is None or self._reconnect_task.done():
            self._reconnect_task = asyncio.ensure_future(self._reconnect_loop())

    async def _reconnect_loop(self) -> None:
        notice_at = self._now() + 60.0
        while not self._closed and self._lost_since_s is not None:
            await asyncio.sleep(self._retry_s())
            try:
                await self._open()
            except OSError as exc:
                if self._now() >= notice_at:  # a cable left out: once a minute, not at every try
                    notice_at = self._now() + 60.0
                    log.warning("MAVLink %s still down after %.0f s: %s", self.endpoint, self._down_s(), exc)
                continue
            down_s = self._down_s()
            self._lost_since_s = None
            self.stats.reconnects += 1
            log.warning("MAVLink %s reopened after %.1f s", self.endpoint, down_s)

    def _down_s(self) -> float:
        return 0.0 if self._lost_since_s is None else self._now() - self._lost_since_s

    async def _watch_loop(self) -> None:
        """Outages: no frame from the flight controller for `outage_s` (after it was heard once)."""
        period = min(0.25, self.config.outage_s / 2.0)
        while True:
            await asyncio.sleep(period)
            last, now = self._last_fc_rx_s, self._now()
            if last is not None and self._outage_since_s is None and now - last >= self.config.outage_s:
                self._outage_since_s = last
                self.stats.outages += 1
                log.warning(
                    "MAVLink %s: no frame from the flight controller for %.1f s (outage %d)",
                    self.endpoint,
                    now - last,
                    self.stats.outages,
                )

    def _heard_autopilot(self, t: float) -> None:
        self._last_fc_rx_s = t
        since = self._outage_since_s
        if since is None:
            return
        self._outage_since_s = None
        silent_s = t - since
        log.warning("MAVLink %s: the flight controller is heard again after %.1f s of silence", self.endpoint, silent_s)
        for fn in list(self._restored_listeners):
            try:
                fn(silent_s)
            except Exception:
                self.stats.listener_errors += 1
                log.exception("MAVLink restored-listener %r failed", fn)

    async def _open(self) -> None:
        try:
            await self._t.open(self._on_received, self._transport_lost)
        except OSError as exc:
            raise OSError(f"cannot open MAVLink endpoint {self.endpoint}: {exc.strerror or exc}") from exc
        if self._lost_since_s is None:
            name = self._t.name
            on = name if name == str(self.endpoint) else f"{name} (instead of {self.endpoint})"
            log.info("MAVLink link open on %s as %d/%d", on, *self._ids())

    def _close(self) -> None:
        was_open = not self._closed and self._lost_since_s is None
        self._closed = True
        self._t.close()
        if was_open:  # our own close (the end of the flight): said, as it is no fault
            log.info("MAVLink link %s closed", self._t.name)
        for _, fut in list(self._waiters):
            if not fut.done():
                fut.set_result(None)
        self._waiters.clear()

    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self.config.heartbeat_hz
        hb = self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
        )
        while True:
            self.send(hb)
            await asyncio.sleep(period)

    # ---- listeners and waiters -------------------------------------------------------------------------------

    def add_listener(self, fn: Callable[[Frame], None]) -> None:
        """Call `fn(frame)` synchronously for every decoded received frame and every sent frame."""
        self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[Frame], None]) -> None:
        with contextlib.suppress(ValueError):
            self._listeners.remove(fn)

    def wait_for(self, predicate: Callable[[Message], bool], timeout_s: float) -> asyncio.Future[Message | None]:
        """A future of the next received message satisfying `predicate`, or None after `timeout_s` (s, event-loop
        time) or when the link closes. The waiter is registered at call time, so a message that arrives between
        this call and the `await` is not missed; `await link.wait_for(...)` is the usual form."""
        loop = self._require_loop()
        fut: asyncio.Future[Message | None] = loop.create_future()
        if self._closed:
            fut.set_result(None)
            return fut
        entry = (predicate, fut)
        self._waiters.append(entry)
        handle = loop.call_later(max(timeout_s, 0.0), lambda: fut.done() or fut.set_result(None))

        def _done(_: asyncio.Future[Message | None]) -> None:
            handle.cancel()
            with contextlib.suppress(ValueError):
                self._waiters.remove(entry)

        fut.add_done_callback(_done)
        return fut

    def _require_loop(self) -> asyncio.AbstractEventLoop:
        if self._loop is None:
            raise RuntimeError("the MAVLink link is not open (use `async with open_link(config)`)")
        return self._loop

    # ---- sending ---------------------------------------------------------------------------------------------

    def send(self, msg: Message) -> Frame:
        """Pack `msg` from our system/component (signed when a key is set) and hand it to the transport without
        waiting. Returns the frame; when the transport could not take it, it is counted in `stats.tx_dropped`
        and not shown to listeners."""
        self._last_tx = None
        self.mav.send(msg)  # -> _MavFile.write -> _transmit, then _on_sent
        frame = self._last_tx
        if frame is None:  # dropped: build the frame for the caller anyway
            frame = Frame(msg, bytes(msg.get_msgbuf()), self._now(), "tx")
        return frame

    def _now(self) -> float:
        return self._loop.time() if self._loop is not None else time.monotonic()

    def _transmit(self, data: bytes) -> None:
        ok = self._write(data)
        self._pending_drop = not ok
        if ok:
            self.stats.tx_frames += 1
            self.stats.tx_bytes += len(data)
        else:
            self.stats.tx_dropped += 1

    def _write(self, data: bytes) -> bool:
        if self._closed or self._lost_since_s is not None:
            return False
        return self._t.send(data, self._peer)

    def _on_sent(self, msg: Message) -> None:
        if self._pending_drop:
            return
        frame = Frame(msg, bytes(msg.get_msgbuf()), self._now(), "tx")
        self._last_tx = frame
        self._notify(frame)

    # ---- receiving -------------------------------------------------------------------------------------------

    def _on_received(self, data: bytes, addr: Address) -> None:
        if self._t.learns_peer:
            peer = self._peer
            if peer is not None and addr != peer:
                last = self._last_peer_rx_s
                if last is None or self._now() - last < self.config.peer_relock_s:
                    self._refuse(addr, peer, len(data))
                    return  # unread: not even its signing timestamps reach the codec
                # the locked address fell silent (a restarted flight controller or router, a new port): the next
                # valid (signed) frame from the flight controller locks the new one, as at start
                log.warning(
                    "MAVLink %s: %s:%s silent for %.1f s; a frame from the flight controller may lock a new address",
                    self.endpoint,
                    peer[0],
                    peer[1],
                    self._now() - last,
                )
                self._peer = None
                self._refused_addrs.discard(addr)
            elif peer is not None:
                self._last_peer_rx_s = self._now()
            self._rx_addr = addr
        self._on_bytes(data)
        # a datagram holds whole frames: a frame cut at its end can never be completed
        if self._t.datagrams and self.mav.buf_len() > 0:
            self.stats.rx_truncated += 1
            self._reset_parser()

    def _refuse(self, addr: Address, peer: Address, n_bytes: int) -> None:
        self.stats.rx_bytes += n_bytes
        self.stats.rx_refused_sender += 1
        if addr not in self._refused_addrs:
            self._refused_addrs.add(addr)
            log.warning(
                "MAVLink %s: refusing datagrams from %s:%s (the flight controller is at %s:%s)",
                self.endpoint,
                addr[0],
                addr[1],
                peer[0],
                peer[1],
            )

    def _lock_peer(self, addr: Address) -> None:
        self._peer = addr
        self._last_peer_rx_s = self._now()
        c = self.config
        log.info(
            "MAVLink %s: flight controller %d/%d heard at %s:%s; talking only to that address from now on",
            self.endpoint,
            c.autopilot_system,
            c.autopilot_component,
            addr[0],
            addr[1],
        )

    def _reset_parser(self) -> None:
        # pymavlink keeps its parse state in these attributes; resetting them discards a partial frame
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2

    def _on_bytes(self, data: bytes) -> None:
        self.stats.rx_bytes += len(data)
        try:
            msgs = self.mav.parse_buffer(data)
        except Exception as exc:  # pymavlink may still raise on inputs its robust mode misses
            self.stats.rx_bad_other += 1
            log.debug("MAVLink parse error: %s", exc)
            self._reset_parser()
            return
        if not msgs:
            return
        t = self._now()
        for msg in msgs:
            self._on_message(msg, t)

    def _allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        # pymavlink asks the same question for a frame whose signature failed (right after counting it in
        # badsig_count) and for an unsigned frame. Refused ones come back as BAD_DATA "Invalid signature",
        # counted here and not again in _on_message.
        s = mav.signing
        if s.badsig_count != self._badsig_seen:
            self._badsig_seen = s.badsig_count
            self.stats.rx_bad_signature += 1
            return False
        if msg_id in UNSIGNED_ALLOWED:
            return True
        self.stats.rx_unsigned_dropped += 1
        return False

    def _from_autopilot(self, msg: Message) -> bool:
        c = self.config
        return msg.get_srcSystem() == c.autopilot_system and msg.get_srcComponent() == c.autopilot_component

    def _on_message(self, msg: Message, t: float) -> None:
        st = self.stats
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "CRC" in reason:
                st.rx_bad_crc += 1
            elif "signature" in reason:
                pass  # counted by _allow_unsigned, which refused it
            elif "prefix" in reason:
                st.rx_bad_prefix += 1
            else:
                st.rx_bad_other += 1
            return
        if mtype.startswith("UNKNOWN"):
            st.rx_unknown_id += 1
            return
        if msg.get_srcSystem() == self.config.source_system and msg.get_srcComponent() == self.config.source_component:
            st.rx_echo += 1
            return
        if self._t.learns_peer and self._peer is None:
            if not self._from_autopilot(msg) or self._rx_addr is None:
                st.rx_before_peer += 1
                return
            self._lock_peer(self._rx_addr)
        if self._signed and not msg.get_signed():
            st.rx_unsigned += 1
        if self._from_autopilot(msg):
            self._heard_autopilot(t)
        st.rx_frames += 1
        st.rx_by_type[mtype] += 1
        self._notify(Frame(msg, bytes(msg.get_msgbuf()), t, "rx"))
        if self._waiters:
            for predicate, fut in list(self._waiters):
                if fut.done():
                    continue
                try:
                    hit = predicate(msg)
                except Exception as exc:  # a broken predicate fails its own waiter, not the receive path
                    fut.set_exception(exc)
                    continue
                if hit:
                    fut.set_result(msg)

    def _notify(self, frame: Frame) -> None:
        for fn in list(self._listeners):
            try:
                fn(frame)
            except Exception:
                self.stats.listener_errors += 1
                log.exception("MAVLink listener %r failed on %s", fn, frame.msg.get_type())

    # ---- protocols -------------------------------------------------------------------------------------------

    async def command_long(
        self,
        target_system: int,
        target_component: int,
        command: int,
        params: Sequence[float] = (),
        timeout_s: float = 1.0,
        retries: int = 3,
        progress_timeout_s: float = 5.0,
        statustext_grace_s: float = 0.05,
    ) -> CommandResult:
        """COMMAND_LONG with MAVLink's command protocol: up to `retries` re-sends with `confirmation` 1, 2, ...
        when no COMMAND_ACK arrives within `timeout_s` (s); after MAV_RESULT_IN_PROGRESS no re-send, wait for
        the final ACK (each progress ACK renews `progress_timeout_s`). Never raises for a missing ACK: the
        result says so (`result is None`). `params`: up to 7 floats, the rest are 0."""
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG {command}: {len(params)} params given, at most 7")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        texts: list[str] = []
        acks: asyncio.Queue[Message] = asyncio.Queue()
        me = (self.config.source_system, self.config.source_component)

        def watch(frame: Frame) -> None:
            m = frame.msg
            if frame.direction != "rx" or m.get_srcSystem() != target_system:
                return
            mtype = m.get_type()
            if mtype == "STATUSTEXT" and (not acked or m.severity <= mavlink.MAV_SEVERITY_WARNING):
                texts.append(str(m.text))
            elif (
                mtype == "COMMAND_ACK"
                and m.command == command
                and m.target_system in (0, me[0])
                and m.target_component in (0, me[1])
            ):
                acks.put_nowait(m)

        acked = False  # after the ACK only warnings and worse count (refusal reasons, not chatter)
        self.add_listener(watch)
        attempts, progress = 0, None
        try:
            for confirmation in range(retries + 1):
                self.send(self.mav.command_long_encode(target_system, target_component, command, confirmation, *p))
                attempts += 1
                ack = await _next(acks, timeout_s)
                in_progress = False
                while ack is not None and ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                    in_progress, progress = True, int(ack.progress)
                    ack = await _next(acks, progress_timeout_s)
                if ack is not None:
                    acked = True
                    if ack.result != mavlink.MAV_RESULT_ACCEPTED and statustext_grace_s > 0.0:
                        await asyncio.sleep(statustext_grace_s)  # the reasons may follow the ACK
                    return CommandResult(
                        command, int(ack.result), tuple(texts), attempts, progress, int(ack.result_param2)
                    )
                if in_progress:
                    break  # the command is running: re-sending would start it again
        finally:
            self.remove_listener(watch)
        log.warning(
            "command %d to %d/%d: no COMMAND_ACK after %d attempts", command, target_system, target_component, attempts
        )
        return CommandResult(command, None, tuple(texts), attempts, progress)

    async def param_read(
        self,
        name: str,
        target: Target = (1, 1),
        timeout_s: float = 1.0,
        retries: int = 3,
        bytewise: bool = False,
    ) -> float | None:
        """PARAM_REQUEST_READ by name -> the PARAM_VALUE's value, or None without an answer after the retries.
        bytewise: the autopilot encodes integer parameters bytewise (PX4); decode them."""
        pid = _check_param_name(name)
        for _ in range(retries + 1):
            fut = self.wait_for(_param_value_of(name, target[0]), timeout_s)
            self.send(self.mav.param_request_read_encode(target[0], target[1], pid, -1))
            msg = await fut
            if msg is not None:
                return _decode_param(msg, bytewise)
        return None

    async def param_set(
        self,
        name: str,
        value: float,
        param_type: int,
        target: Target = (1, 1),
        timeout_s: float = 1.0,
        retries: int = 3,
        bytewise: bool = False,
    ) -> float | None:
        """PARAM_SET -> the value the autopilot reports back in PARAM_VALUE (it may differ: clamped, or
        unchanged when refused), or None without an answer after the retries. param_type: MAV_PARAM_TYPE."""
        pid = _check_param_name(name)
        if not math.isfinite(value):
            raise ValueError(f"param_set {name}: value {value!r} is not finite")
        wire = _int_bits_as_float(value) if bytewise and param_type != _MAV_PARAM_TYPE_REAL32 else float(value)
        for _ in range(retries + 1):
            fut = self.wait_for(_param_value_of(name, target[0]), timeout_s)
            self.send(self.mav.param_set_encode(target[0], target[1], pid, wire, param_type))
            msg = await fut
            if msg is not None:
                return _decode_param(msg, bytewise)
        return None


def _check_param_name(name: str) -> bytes:
    if not isinstance(name, str) or not name or len(name) > _PARAM_ID_MAX_CHARS:
        raise ValueError(f"parameter name {name!r} must be 1..{_PARAM_ID_MAX_CHARS} characters")
    return name.encode("ascii")


def _param_value_of(name: str, system: int) -> Callable[[Message], bool]:
    def pred(m: Message) -> bool:
        return m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == system and _param_id(m) == name

    return pred


def _decode_param(msg: Message, bytewise: bool) -> float:
    if bytewise and msg.param_type != _MAV_PARAM_TYPE_REAL32:
        return _float_bits_as_int(msg.param_value)
    return float(msg.param_value)


async def _next(queue: asyncio.Queue[Message], timeout_s: float) -> Message | None:
    try:
        async with asyncio.timeout(timeout_s):
            return await queue.get()
    except TimeoutError:
        return None


@contextlib.asynccontextmanager
async def open_link(
    config: LinkConfig, transport: Transport | LinkTransport | None = None
) -> AsyncIterator[MavlinkLink]:
    """Open the link (on `transport` when given, see MavlinkLink), start its heartbeat; both end with the block."""
    async with MavlinkLink(config, transport) as link:
        yield link

"""Replay a recorded two-way MAVLink capture's client side against the SITL, without sockets.

`load_capture` reads a tlog (8-byte big-endian microsecond timestamp + raw MAVLink 2 frame, both
directions) and splits it into the client's messages and the vehicle's, each stamped with its capture
time in seconds since the first frame. `replay` builds the World and the flavour from a `SitlConfig`,
steps them at the physics rate exactly as `SitlServer.step` / `poll` do, hands every client message to
`flavour.handle_message` at its capture time, and records everything the flavour sends with its
simulation time, so a test can compare the two autopilots' answers message by message.

Time alignment: the flavour boots at simulation time 0; the captured vehicle had booted
`boot_offset_s` before the capture's first frame (the capture's GPS_GLOBAL_ORIGIN.time_usec and
TIMESYNC.ts1 put its boot 0.098-0.100 s before the TCP connect). A client message captured at `t`
is delivered at simulation time `t + boot_offset_s`, and every recorded time of ours is reported back
on the capture's clock (`sim time - boot_offset_s`), so the two logs compare directly.

A message is delivered at the first physics tick at or after its time (as the server's poll between
steps does), so the replay adds at most one physics step (1 ms) of input latency.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from sitl.app import build_world_and_flavour
from sitl.config import SitlConfig

# the capture's vehicle booted this long before the first frame (GPS_GLOBAL_ORIGIN.time_usec 20021988 at
# capture 19.924 s; TIMESYNC.ts1 10001831001 ns at 9.902 s); the flavour's boot banner uses the same 0.1 s
CAPTURE_BOOT_OFFSET_S = 0.1
VEHICLE = (1, 1)  # (system id, component id) of the captured autopilot
CLIENT = (1, 191)  # of the captured companion / ground station


@dataclasses.dataclass(frozen=True, slots=True)
class TimedMessage:
    """A MAVLink message and when it was on the wire (s since the capture's first frame)."""

    time_s: float
    msg: Any  # a pymavlink ardupilotmega MAVLink 2 message
    component: int  # source component id

    @property
    def type(self) -> str:
        return self.msg.get_type()


@dataclasses.dataclass(frozen=True, slots=True)
class Capture:
    """A two-way capture split by direction; times are seconds since its first frame (either direction)."""

    client: tuple[TimedMessage, ...]  # sent by CLIENT (system 1, component 191)
    vehicle: tuple[TimedMessage, ...]  # sent by VEHICLE (system 1, component 1)
    duration_s: float  # time of the last frame

    def of_type(self, msg_type: str, *, client: bool = False) -> list[TimedMessage]:
        return [m for m in (self.client if client else self.vehicle) if m.type == msg_type]


@dataclasses.dataclass(frozen=True, slots=True)
class ReplayResult:
    """What our flavour sent during the replay, on the capture's clock."""

    sent: tuple[TimedMessage, ...]  # every Outgoing (all components), in send order
    delivered: tuple[TimedMessage, ...]  # the client messages as handed to the flavour (delivery time)
    final_state: Any  # the World's WorldState at the end
    boot_offset_s: float
    physics_steps: int

    def of_type(self, msg_type: str, component: int = 1) -> list[TimedMessage]:
        return [m for m in self.sent if m.type == msg_type and m.component == component]


def _iter_tlog(path: Path) -> Iterator[Any]:
    # pymavlink picks MAVLink 2 from the environment at import of its dialect module
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    try:
        while True:
            msg = conn.recv_match()
            if msg is None:
                return
            if msg.get_type() == "BAD_DATA":
                continue
            yield msg
    finally:
        conn.close()


def load_capture(path: Path | str) -> Capture:
    """Read a two-way tlog; frames from neither CLIENT nor VEHICLE are dropped (none in the reference)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"capture {p} not found")
    t0: float | None = None
    client: list[TimedMessage] = []
    vehicle: list[TimedMessage] = []
    last = 0.0
    for msg in _iter_tlog(p):
        if t0 is None:
            t0 = msg._timestamp
        t = msg._timestamp - t0
        last = t
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == CLIENT:
            client.append(TimedMessage(t, msg, src[1]))
        elif src == VEHICLE:
            vehicle.append(TimedMessage(t, msg, src[1]))
    if t0 is None:
        raise ValueError(f"capture {p} holds no MAVLink frame")
    return Capture(tuple(client), tuple(vehicle), last)


def replay(
    capture: Capture,
    config: SitlConfig,
    *,
    boot_offset_s: float = CAPTURE_BOOT_OFFSET_S,
    until_s: float | None = None,
    stop_when: Callable[[TimedMessage], bool] | None = None,
    stop_grace_s: float = 0.0,
    link: int = 0,
) -> ReplayResult:
    """Feed the capture's client messages to the flavour at their capture times while stepping the World.

    until_s: capture time to stop at (default: the capture's last frame); past the last frame the
    simulation runs on without input (our vehicle may land later than the captured one did).
    stop_when: stop early, `stop_grace_s` after the first sent message for which it is true (e.g. the
    "Disarming motors" STATUSTEXT, with a grace for the HEARTBEAT that follows). Mirrors `SitlServer`: per
    physics step, first the messages that have arrived (`handle_message(now)`, replies sent), then
    `tick(now)` and `world.step`. Messages addressed to another system are dropped as the server does;
    the server's "source system == our system id" echo filter is not mirrored, because the captured
    client is system 1 too (component 191) and the real ArduPilot answered it.
    """
    if boot_offset_s < 0.0:
        raise ValueError(f"boot_offset_s = {boot_offset_s!r}; allowed: >= 0 s")
    if stop_grace_s < 0.0:
        raise ValueError(f"stop_grace_s = {stop_grace_s!r}; allowed: >= 0 s")
    world, flavour = build_world_and_flavour(config)
    flavour.add_link(link)
    dt = world.physics_step_s
    end_sim = (capture.duration_s if until_s is None else until_s) + boot_offset_s
    inputs: Sequence[TimedMessage] = capture.client
    sysid = flavour.system_id
    sent: list[TimedMessage] = []
    delivered: list[TimedMessage] = []
    i = 0
    steps = 0
    n_checked = 0  # sent[:n_checked] have been offered to stop_when
    n_steps = int(end_sim / dt) + 1
    stop_at_step: int | None = None
    while steps < n_steps and (stop_at_step is None or steps < stop_at_step):
        now = steps * dt
        # a message is on the wire at sim time t + offset; the 1e-9 keeps float round-off from adding a step
        while i < len(inputs) and inputs[i].time_s + boot_offset_s <= now + 1e-9:
            msg = inputs[i].msg
            i += 1
            if getattr(msg, "target_system", 0) not in (0, sysid):
                continue
            t_capture = now - boot_offset_s
            delivered.append(TimedMessage(t_capture, msg, msg.get_srcComponent()))
            for o in flavour.handle_message(now, msg, link):
                sent.append(TimedMessage(t_capture, o.msg, o.component))
        out = flavour.tick(
            now, world.state(), world.attitude_sample(), world.position_sample(), world.load_cell_sample()
        )
        if out.outgoing:
            t_capture = now - boot_offset_s
            sent.extend(TimedMessage(t_capture, o.msg, o.component) for o in out.outgoing)
        if stop_when is not None and stop_at_step is None and any(stop_when(m) for m in sent[n_checked:]):
            stop_at_step = steps + 1 + round(stop_grace_s / dt)
        n_checked = len(sent)
        world.step(out.motor_pwm_us, out.servo_angle_cmd_rad)
        steps += 1
    return ReplayResult(tuple(sent), tuple(delivered), world.state(), boot_offset_s, steps)

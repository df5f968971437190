"""The SITL's event loop: physics steps, flight-controller emulation ticks, MAVLink endpoints, clock.

Time is simulation time everywhere (message time fields, timeouts). It advances in one of two ways:
- paced: simulation time runs at `speedup` times wall time (1 = real time);
- lockstep: one control period of simulation time per SET_ATTITUDE_TARGET received, so a client that
  answers every telemetry sample with one setpoint gets identical results run after run; if no setpoint
  arrives for `lockstep_guard_s` of wall time the clock advances one period anyway (a client that sends now
  and then, e.g. a companion starved of telemetry, keeps that slow step), and once none has come for
  `LOCKSTEP_IDLE_S` it runs paced at `speedup` times wall time until setpoints flow again: a client that is
  not flying the vehicle (not yet handed it, or handed it back to the autopilot or a pilot) sends none, and
  the autopilot flies on meanwhile (no deadlock while a client starts, stalls, waits or dies).

Routing follows ArduPilot's (libraries/GCS_MAVLink/MAVLink_routing.cpp, `MavlinkRouter` below): a message is
handled by the flight controller when it is addressed to it or broadcast, and re-sent unchanged (signature and all)
on every other link that routes to its target: a broadcast (no target, or target system 0) to every other link on
which anything has been heard, a message for another system or another component of this one to the links that
system or component was heard on. So a companion's STATUSTEXT reaches the ground station on the other endpoint, as
it does through a real autopilot.

Garbage bytes, truncated frames, bad CRCs, unknown or unsigned messages are counted per link and logged
in a summary; they never stop the physics. Each poll reads a bounded number of messages per link, so a
flood cannot stall the simulation either.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import select
import signal
import time
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.transport import Transport
from sitl.autopilot.flavour import Outgoing
from sitl.endpoints import RECEIVE_BUDGET_S, Endpoint, EndpointSpec, LinkStats
from sitl.faults import Fault, FaultInjector

log = logging.getLogger(__name__)
SIM_CRASH_PREFIX = "SIM crash"  # the truth rig's STATUSTEXT when the world crashes: "SIM crash 33.61 s: <reason>"
CRASH_TELL_PERIOD_S = 1.0  # sim time between the repeats of that STATUSTEXT

MAX_MESSAGES_PER_POLL = 200
LOCKSTEP_IDLE_S = 1.0  # lockstep: wall time without any setpoint after which the clock runs paced
STATS_LOG_PERIOD_S = 5.0


# ArduPilot forwards neither radio status (a link's own) nor ADS-B (it has its own stream rate)
NOT_FORWARDED = frozenset({"RADIO", "RADIO_STATUS", "ADSB_VEHICLE"})


class MavlinkRouter:
    """ArduPilot's routing rule (MAVLink_routing.cpp, check_and_forward): routes (system, component) -> links are
    learned from what each link sends; `route` says which other links a received message goes on and whether the
    flight controller handles it itself. Pure: no sockets (the server does the sending)."""

    def __init__(self, system_id: int, component_id: int = 1) -> None:
        self.system_id, self.component_id = system_id, component_id
        self._links_of_component: dict[tuple[int, int], set[int]] = {}
        self._links_of_system: dict[int, set[int]] = {}
        self._active: set[int] = set()  # links on which anything has been heard

    def learn(self, link: int, src_system: int, src_component: int) -> None:
        key = (src_system, src_component)
        links = self._links_of_component.get(key)
        if links is None or link not in links:
            if src_system == 0 or key == (self.system_id, self.component_id):
                return
            self._links_of_component.setdefault(key, set()).add(link)
            self._links_of_system.setdefault(src_system, set()).add(link)
            self._active.add(link)

    def route(
        self, link: int, mtype: str, src_system: int, src_component: int, target_system: int, target_component: int
    ) -> tuple[tuple[int, ...], bool]:
        """(links to re-send it on, handle it locally) for a message received on `link`; a target is -1 when the
        message has no such field."""
        self.learn(link, src_system, src_component)
        if mtype in NOT_FORWARDED:
            return (), True
        if mtype == "HEARTBEAT":
            # every other link except those this sender is known on (ArduPilot: handle_heartbeat)
            known = self._links_of_component.get((src_system, src_component), ())
            return tuple(sorted(self._active - {link} - set(known))), True
        broadcast_system = target_system in (0, -1)
        broadcast_component = target_component in (0, -1)
        match_system = broadcast_system or target_system == self.system_id
        local = match_system and (broadcast_component or target_component == self.component_id)
        if local and not broadcast_system and not broadcast_component:
            return (), True  # for the flight controller alone
        if broadcast_system:
            out = self._active
        elif broadcast_component or not match_system:
            out = self._links_of_system.get(target_system, set())
        else:
            out = self._links_of_component.get((target_system, target_component), set())
        links = tuple(sorted(out - {link}))
        return links, local or (not links and match_system)


class WorldLike(Protocol):
    physics_step_s: float

    def step(self, motor_pwm_us: Sequence[float], servo_angle_cmd_rad: float) -> None: ...
    def state(self) -> Any: ...
    def attitude_sample(self) -> Any: ...
    def position_sample(self) -> Any: ...
    def load_cell_sample(self) -> Any: ...
    def sensor_samples(self) -> tuple[Any, Any, Any]: ...
    def imu_truth(self) -> tuple[Any, Any]: ...


class FlavourLike(Protocol):
    system_id: int

    def add_link(self, link: int) -> None: ...
    def handle_message(self, now_s: float, msg: Any, link: int) -> list[Any]: ...
    # world: the true state, or a function returning it (called only when the flavour reads it)
    def tick(self, now_s: float, world: Any, attitude: Any, position: Any, load_cell: Any, imu: Any = None) -> Any: ...
    def setpoint_received(self) -> bool: ...


@dataclasses.dataclass(frozen=True, slots=True)
class ClockConfig:
    lockstep: bool = False
    speedup: float = 1.0
    control_period_s: float = 0.01  # lockstep: simulation time per received setpoint
    lockstep_guard_s: float = 0.2  # lockstep: wall time without a setpoint before time moves anyway
    duration_s: float | None = None  # simulation time to run, None = until stopped

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speedup) and 0.01 <= self.speedup <= 1000.0):
            raise ValueError(f"speedup = {self.speedup!r}; allowed: [0.01, 1000]")
        if not (math.isfinite(self.control_period_s) and 1e-3 <= self.control_period_s <= 0.1):
            raise ValueError(f"control_period_s = {self.control_period_s!r}; allowed: [0.001, 0.1] s")
        if not (math.isfinite(self.lockstep_guard_s) and 0.001 <= self.lockstep_guard_s <= 10.0):
            raise ValueError(f"lockstep_guard_s = {self.lockstep_guard_s!r}; allowed: [0.001, 10] s")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise ValueError(f"duration_s = {self.duration_s!r}; allowed: > 0 s")


@dataclasses.dataclass(frozen=True, slots=True)
class RunSummary:
    sim_time_s: float
    wall_time_s: float
    physics_steps: int
    links: dict[str, LinkStats]
    crashed: bool
    crash_reason: str | None
    # wall time spent advancing the simulation (flight controller, physics, encoding and sending), without
    # the waits for input: the in-process cost, for comparing with the real-time factor over the wire
    step_wall_s: float = 0.0

    @property
    def real_time_factor(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0.0 else math.inf


GROUND_STATION_FAULT_LINK = 99  # the link the autopilot_land fault's ground station speaks on (none of the endpoints)


def _ground_station_land() -> Any:
    """The autopilot_land fault's command: MAV_CMD_NAV_LAND from a ground station (system 255), here and now."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    return mav.command_long_encode(1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)


class SitlServer:
    """Runs one World and one flight-controller flavour behind a set of MAVLink endpoints."""

    def __init__(
        self,
        world: WorldLike,
        flavour: FlavourLike,
        endpoints: Sequence[EndpointSpec],
        clock: ClockConfig,
        signing_key: bytes | None = None,
        require_signing: bool = False,
        transports: Mapping[int, Transport] | None = None,
        faults: Sequence[Fault] = (),
    ) -> None:
        """`transports`: endpoint index -> a transport that carries that link instead of opening its spec (an
        in-memory pair's end, sitl/inprocess.py). `faults`: the scheduled telemetry, vehicle and target faults
        (sitl/faults.py)."""
        if require_signing and signing_key is None:
            raise ValueError("require_signing needs a signing key")
        if not endpoints:
            raise ValueError("at least one MAVLink endpoint is needed")
        self.world, self.flavour, self.clock = world, flavour, clock
        self.sim_time_s = 0.0
        self.physics_steps = 0
        self._stop = False
        self.step_wall_s = 0.0  # see RunSummary.step_wall_s
        self._links: list[Endpoint] = []
        try:
            for i, spec in enumerate(endpoints):
                given = (transports or {}).get(i)
                self._links.append(Endpoint(spec, i, flavour.system_id, signing_key, require_signing, given))
        except OSError:
            self.close()
            raise
        for ep in self._links:
            flavour.add_link(ep.link)
        self._next_stats_log = STATS_LOG_PERIOD_S
        self._logged_bad = [0] * len(self._links)
        self._last = None  # last TickOutput
        self._setpoints_pending = 0
        self.receive_budget_s = RECEIVE_BUDGET_S  # wall time a poll may parse for (ArduPilot's receive budget)
        self.router = MavlinkRouter(flavour.system_id)
        cfg = getattr(flavour, "config", None)
        self.faults = FaultInjector(faults, world) if faults else None
        self._crash_told_s = -math.inf  # sim time the crash was last told (told again each CRASH_TELL_PERIOD_S)
        self._crash_at_s = math.nan
        self._rig_component = cfg.ground_truth_component if cfg is not None else 25
        self._own_components = {1} | (
            {cfg.ground_truth_component, cfg.load_cell_component} if cfg is not None else set()
        )  # lockstep: SET_ATTITUDE_TARGETs received, not yet paid for in time

    # -- lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> SitlServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for ep in self._links:
            ep.close()
        self._links = []

    def request_stop(self, *_args: object) -> None:
        self._stop = True

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGINT, self.request_stop)
        signal.signal(signal.SIGTERM, self.request_stop)

    # -- one physics step ------------------------------------------------------------------------
    def step(self) -> None:
        """Tick the flight controller, send what it emitted, advance the physics one step."""
        world = self.world
        now = self.sim_time_s
        inj = self.faults
        if inj is not None:
            self._step_faults(inj, now)
        # the state as a function: the flavour builds it only on the steps that read it
        attitude, position, load_cell = world.sensor_samples()
        out = self.flavour.tick(now, world.state, attitude, position, load_cell, world.imu_truth)
        if out.outgoing:  # most steps send nothing
            self._send(out.outgoing if inj is None or not inj.telemetry_active else self._faulted(inj, out.outgoing))
            # A step's frames leave together, as soon as the step has produced them (UDP: one datagram).
            # Sending before the physics step (not at the end of a lockstep period) lets the client decode
            # and answer while the rest of the period is computed: on two cores the messaging overlaps the
            # simulation. The setpoint it sends is handled after the period either way (lockstep semantics).
            self.flush()
        servo = out.servo_angle_cmd_rad
        world.step(out.motor_pwm_us, servo if inj is None or not inj.servo_active else inj.servo_command(servo))
        if now >= self._crash_told_s + CRASH_TELL_PERIOD_S and getattr(world, "crashed", False):
            self._tell_crash(now)
        self.physics_steps += 1
        self.sim_time_s = self.physics_steps * world.physics_step_s
        self._last = out

    def advance(self, duration_s: float) -> None:
        """Several steps (lockstep: one control period); each step's messages leave when it produced them."""
        n = max(1, round(duration_s / self.world.physics_step_s))
        t0 = time.perf_counter()
        try:
            for _ in range(n):
                self.step()
        finally:
            self.step_wall_s += time.perf_counter() - t0

    def flush(self) -> None:
        for ep in self._links:
            ep.flush()

    # -- faults ----------------------------------------------------------------------------------
    def _step_faults(self, inj: FaultInjector, now: float) -> None:
        inj.world_step(now)
        while inj.land_commands:
            inj.land_commands -= 1
            self._send(self.flavour.handle_message(now, _ground_station_land(), GROUND_STATION_FAULT_LINK))
        if inj.announcements:
            for line in inj.log_lines:
                log.warning("%s", line)
            self._send([Outgoing(m, self._rig_component) for m in inj.announcements])
            self.flush()
            inj.announcements.clear()
            inj.log_lines.clear()

    def _tell_crash(self, now: float) -> None:
        """The world crashed: said in the SITL's log once, and from the truth rig (a STATUSTEXT the companion logs)
        once a CRASH_TELL_PERIOD_S while it lies there (a link outage may lose one), so a rehearsal's summary and a
        campaign's row say so whichever process ran the simulation."""
        reason = getattr(self.world, "crash_reason", None) or "unknown"
        if self._crash_told_s == -math.inf:
            log.error("the vehicle crashed at sim time %.3f s: %s", now, reason)
            self._crash_at_s = now
        self._crash_told_s = now
        text = f"{SIM_CRASH_PREFIX} {self._crash_at_s:.2f} s: {reason}"[:50]
        msg = mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_CRITICAL, text.encode())
        self._send([Outgoing(msg, self._rig_component)])
        self.flush()

    @staticmethod
    def _faulted(inj: FaultInjector, outgoing: Sequence[Any]) -> list[Any]:
        return [o if o.component != 1 else dataclasses.replace(o, msg=inj.message(o.msg)) for o in outgoing]

    # -- messages --------------------------------------------------------------------------------
    def _send(self, outgoing: Sequence[Any]) -> None:
        for o in outgoing:
            for ep in self._links:
                if o.link is None or o.link == ep.link:
                    ep.send(o.msg, o.component)

    def poll(self, timeout_s: float) -> int:
        """Wait up to `timeout_s` for input, then handle what arrived on every link. Returns the count."""
        fds = []
        for ep in self._links:
            try:
                fds.append(ep.fileno())
            except (OSError, TypeError, ValueError):
                continue
        if any(ep.backlog for ep in self._links):
            timeout_s = 0.0  # the last poll left input (perhaps in a parser's buffer): no waiting on select
        if timeout_s > 0.0 and fds:
            try:
                select.select(fds, [], [], timeout_s)
            except (OSError, ValueError):
                time.sleep(timeout_s)
        elif timeout_s > 0.0:
            time.sleep(timeout_s)
        handled = 0
        sysid = self.flavour.system_id
        own = self._own_components
        links = self._links
        route = self.router.route if len(links) > 1 else None  # one link: nothing to forward to
        forwarded = False
        for ep in links:
            for msg in ep.poll(MAX_MESSAGES_PER_POLL, self.receive_budget_s):
                src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
                if src_sys == sysid and src_comp in own:
                    continue  # our own traffic echoed back (a routing loop); a companion is 1/191 and is served
                target = getattr(msg, "target_system", -1)
                if route is None:
                    local = target in (-1, 0, sysid)
                else:
                    out, local = route(
                        ep.link, msg.get_type(), src_sys, src_comp, target, getattr(msg, "target_component", -1)
                    )
                    if out:
                        buf = msg.get_msgbuf()
                        for i in out:
                            links[i].forward(buf)
                        forwarded = True
                if not local:
                    continue
                replies = self.flavour.handle_message(self.sim_time_s, msg, ep.link)
                self._send(replies)
                if replies:
                    self.flush()
                handled += 1
                if msg.get_type() == "SET_ATTITUDE_TARGET":
                    self._setpoints_pending += 1
        if forwarded:
            self.flush()
        self._log_stats()
        return handled

    def _log_stats(self) -> None:
        if self.sim_time_s < self._next_stats_log:
            return
        self._next_stats_log = self.sim_time_s + STATS_LOG_PERIOD_S
        for i, ep in enumerate(self._links):
            st = ep.stats
            if st.rx_bad + st.rejected_signing > self._logged_bad[i]:
                self._logged_bad[i] = st.rx_bad + st.rejected_signing
                reasons = ", ".join(f"{k}: {v}" for k, v in st.bad_reasons.most_common(4))
                log.warning(
                    "link %d (%s): dropped %d bad frames (%s), rejected %d unsigned commands so far",
                    ep.link,
                    ep.spec,
                    st.rx_bad,
                    reasons or "-",
                    st.rejected_signing,
                )

    def take_setpoints(self) -> int:
        """The setpoints received since the last call (sitl/inprocess.py: time moves when the companion waits, so
        it only notes that someone is flying)."""
        n, self._setpoints_pending = self._setpoints_pending, 0
        return n

    def pay_setpoint(self) -> bool:
        """Lockstep: one received setpoint buys one control period (then what arrived meanwhile is read); False
        when none is pending."""
        if self._setpoints_pending == 0:
            return False
        self._setpoints_pending -= 1
        self.advance(self.clock.control_period_s)
        self.poll(0.0)
        return True

    # -- the loop --------------------------------------------------------------------------------
    def run(self) -> RunSummary:
        """Run until the duration is reached, a stop is requested, or the vehicle crashed and the
        duration is over."""
        wall0 = time.monotonic()
        clock = self.clock
        end = clock.duration_s
        step_s = self.world.physics_step_s
        guard_deadline = wall0 + clock.lockstep_guard_s
        last_setpoint_wall = wall0
        while not self._stop and (end is None or self.sim_time_s < end - 1e-12):
            if clock.lockstep:
                # every SET_ATTITUDE_TARGET (accepted by the flight controller or not: it is the client's
                # clock tick) buys one control period; the guard keeps time moving without a client
                if self._setpoints_pending == 0:
                    self.poll(max(0.0, min(0.005, guard_deadline - time.monotonic())))
                if self.pay_setpoint():
                    last_setpoint_wall = time.monotonic()
                    guard_deadline = last_setpoint_wall + clock.lockstep_guard_s
                elif time.monotonic() >= guard_deadline:
                    self.advance(clock.control_period_s)
                    now = time.monotonic()
                    if now - last_setpoint_wall >= LOCKSTEP_IDLE_S:  # nobody is flying it: paced
                        guard_deadline = max(guard_deadline + clock.control_period_s / clock.speedup, now)
                    else:
                        guard_deadline = now + clock.lockstep_guard_s
            else:
                target = (time.monotonic() - wall0) * clock.speedup
                behind = target - self.sim_time_s
                if behind >= step_s:
                    # catch up in slices so input is still read often; never past the duration
                    n = min(int(behind / step_s), 20)
                    if end is not None:
                        n = min(n, max(1, round((end - self.sim_time_s) / step_s)))
                    t0 = time.perf_counter()
                    for _ in range(n):
                        self.step()
                    self.step_wall_s += time.perf_counter() - t0
                    self.poll(0.0)
                else:
                    self.poll(min(0.002, (step_s - behind) / clock.speedup))
        state = self.world.state()
        return RunSummary(
            self.sim_time_s,
            time.monotonic() - wall0,
            self.physics_steps,
            {str(ep.spec): ep.stats for ep in self._links},
            bool(getattr(state, "crashed", False)),
            getattr(state, "crash_reason", None),
            self.step_wall_s,
        )

    @property
    def links(self) -> list[Endpoint]:
        return list(self._links)

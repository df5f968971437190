"""The SITL driven from an asyncio event loop, in the companion's process (`uam rehearse --in-process`).

The companion is asyncio, the SITL's own loop (`SitlServer.run`) is synchronous and waits in select(). In lockstep
the simulation advances only when a setpoint arrives (or when the guard timer fires), so it needs no loop of its own:
each datagram the companion sends on the in-memory pair wakes `InProcessSitl`, which handles what arrived
(`SitlServer.poll`) and pays each pending setpoint with one control period (`SitlServer.pay_setpoint`); the frames
that period emitted reach the companion through the pair (`loop.call_soon`), so the companion's receive path runs as
it does for a socket. The guard is an asyncio timer with `SitlServer.run`'s rule: `lockstep_guard_s` of wall time
without a setpoint advances one period, and after `LOCKSTEP_IDLE_S` without one the clock runs paced at `speedup`.

Not a thread: with the GIL's 5 ms switch interval a SITL thread and the companion would hand the interpreter to each
other in 5 ms slices, and lockstep would stall on every setpoint. Paced clocks are refused (lockstep only), and
`clock.duration_s` does not apply: the flight ends when the companion is done.
"""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

from companion.mavlink.signing import SigningKey, load_signing_key
from companion.mavlink.transport import Transport
from sitl.app import build_world_and_flavour
from sitl.config import SitlConfig
from sitl.endpoints import MEMORY_SPEC
from sitl.linkfaults import FaultyTransport
from sitl.server import LOCKSTEP_IDLE_S, SitlServer

log = logging.getLogger(__name__)


class InProcessSitl:
    """The SITL a config describes, behind one link carried by `transport` (its config's endpoints are not
    opened). `start()` in a running event loop, `close()` at the end; `failed` is done (with the reason) if the
    simulation raised."""

    def __init__(self, cfg: SitlConfig, transport: Transport) -> None:
        if not cfg.clock.lockstep:
            raise ValueError(
                "the in-process SITL runs in lockstep only (clock.lockstep: true); a paced one needs uam sitl"
            )
        key = SigningKey(load_signing_key(Path(cfg.signing.key_file))) if cfg.signing.key_file is not None else None
        world, flavour = build_world_and_flavour(cfg)
        self.cfg = cfg
        self.faults: FaultyTransport | None = None
        if cfg.link_faults.active:  # the link's faults on the SITL's end, timed on the simulation's clock
            transport = self.faults = FaultyTransport(
                transport, cfg.link_faults, cfg.seed, lambda: self.server.sim_time_s
            )
        self.server = SitlServer(
            world, flavour, (MEMORY_SPEC,), cfg.clock, key, cfg.signing.require, {0: transport}, cfg.faults
        )
        self.server.links[0].conn.on_input = self._on_input
        if self.faults is not None:
            self.faults.on_setpoints_lost = self._on_setpoints_lost
            self.faults.on_attitude_lost = self._on_attitude_lost
        self._loop: asyncio.AbstractEventLoop | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._guard_deadline = 0.0
        self._last_setpoint = 0.0
        self._wall0 = 0.0
        self.failed: asyncio.Future[str] | None = None
        self.guard_periods = 0  # control periods advanced without a setpoint
        self.stalls = 0  # of those, the ones after waiting the whole guard for a setpoint (see _on_guard)
        self._unanswerable = False  # the period's ATTITUDE was lost on the way: no setpoint will answer it
        # telemetry delayed (latency, jitter): a period whose ATTITUDE is still on the way cannot be answered either
        self._delays = cfg.link_faults.delays and cfg.link_faults.direction != "to_sitl"

    def start(self) -> None:
        loop = self._loop = asyncio.get_running_loop()
        self.failed = loop.create_future()
        self._wall0 = self._last_setpoint = loop.time()
        self._guard_deadline = self._wall0 + self.cfg.clock.lockstep_guard_s
        self._timer = loop.call_at(self._guard_deadline, self._on_guard)
        log.info(
            "uam sitl (in-process): %s flavour, vehicle %s, lockstep, seed %d, over %s",
            self.cfg.flavor,
            self.cfg.vehicle,
            self.cfg.seed,
            self.server.links[0].conn.transport.name,
        )

    def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        server = self.server
        if self._loop is not None:
            wall_s = self._loop.time() - self._wall0
            log.info(
                "stopped at sim time %.3f s after %.3f s wall (%.3f s of it stepping; %d periods on the guard, %d of "
                "them stalls)",
                server.sim_time_s,
                wall_s,
                server.step_wall_s,
                self.guard_periods,
                self.stalls,
            )
            for ep in server.links:
                st = ep.stats
                log.info("link %s: rx %d, tx %d, bad %d", ep.spec, st.rx_messages, st.tx_messages, st.rx_bad)
            if self.faults is not None:
                log.info("link faults: %s", self.faults.summary())
        server.close()

    def _fail(self, exc: BaseException) -> None:
        log.exception("the in-process SITL failed")
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self.failed is not None and not self.failed.done():
            self.failed.set_result(f"{type(exc).__name__}: {exc}")

    def _on_setpoints_lost(self, n: int) -> None:
        """Setpoints the link faults kept from the SITL: lockstep still pays a period for each (the companion sent
        it; time must not stall for the guard on every lost one), then handles what arrived."""
        self.server.add_setpoints_paid_unseen(n)
        self._on_input()

    def _on_attitude_lost(self) -> None:
        """An ATTITUDE the link faults kept from the companion: it will not answer this period with a setpoint, so
        the guard moves time on at once (it does not wait its 0.2 s for a setpoint that cannot come)."""
        self._unanswerable = True
        self._schedule_guard_now()

    def _schedule_guard_now(self) -> None:
        if self._loop is not None:
            if self._timer is not None:
                self._timer.cancel()
            self._timer = self._loop.call_soon(self._on_guard)

    def _release_delayed(self) -> None:
        """The delayed telemetry whose time has come, handed on after each period (sitl/linkfaults.py)."""
        if self.faults is not None and self._delays:
            self.faults.release_due()

    def _on_input(self) -> None:
        """A datagram arrived: handle it; each setpoint among what arrived buys one control period."""
        if self.failed is None or self.failed.done():
            return
        try:
            self.server.poll(0.0)
            paid = False
            mark = 0  # ATTITUDEs handed to the companion before the last period paid
            while True:
                before = self.faults.attitudes_delivered if self.faults is not None else 0
                if not self.server.pay_setpoint():
                    break
                paid, mark = True, before
                self._release_delayed()
        except Exception as exc:  # the simulation's failure ends the rehearsal with its reason
            self._fail(exc)
            return
        if paid and self._delays and self.faults is not None and self.faults.attitudes_delivered == mark:
            self._unanswerable = True  # the last period paid handed the companion no ATTITUDE (a delay): move on
            self._schedule_guard_now()
        if paid:
            assert self._loop is not None
            self._last_setpoint = self._loop.time()
            period = self.cfg.clock.control_period_s if self._in_outage() else self.cfg.clock.lockstep_guard_s
            self._guard_deadline = self._last_setpoint if self._unanswerable else self._last_setpoint + period

    def _on_guard(self) -> None:
        """SitlServer.run's lockstep guard: time moves without setpoints (paced once nobody is flying it)."""
        loop, clock = self._loop, self.cfg.clock
        assert loop is not None
        if loop.time() >= self._guard_deadline or self._unanswerable:
            # a stall: the whole guard waited out for a setpoint within a second of the last one (at the start, at
            # the hand-over to land, or a setpoint lost that nothing paid for)
            stalled = not self._unanswerable and not self._in_outage()
            stalled = stalled and loop.time() - self._last_setpoint < LOCKSTEP_IDLE_S
            self.stalls += stalled
            self._unanswerable = False
            mark = self.faults.attitudes_delivered if self.faults is not None else 0
            try:
                self.server.advance(clock.control_period_s)
                self.guard_periods += 1
                self._release_delayed()
            except Exception as exc:
                self._fail(exc)
                return
            now = loop.time()
            flying = now - self._last_setpoint < LOCKSTEP_IDLE_S
            if self._delays and flying and self.faults is not None and self.faults.attitudes_delivered == mark:
                self._unanswerable = True  # this period too handed the companion no ATTITUDE: on at once
                self._guard_deadline = now
            elif self._in_outage():
                self._guard_deadline = now + clock.control_period_s
            elif now - self._last_setpoint >= LOCKSTEP_IDLE_S:
                self._guard_deadline = max(self._guard_deadline + clock.control_period_s / clock.speedup, now)
            else:
                self._guard_deadline = now + clock.lockstep_guard_s
        self._timer = loop.call_at(self._guard_deadline, self._on_guard)

    def _in_outage(self) -> bool:
        """A link outage (the link faults') is on: nothing the companion sends arrives and it hears nothing, so its
        setpoints cannot move time; the clock then runs at real time (a period per period), as the outage would
        pass for a vehicle in the air."""
        return self.faults is not None and self.faults.params.in_outage(self.server.sim_time_s)

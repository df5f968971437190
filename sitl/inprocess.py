"""The SITL driven from the companion's own asyncio event loop, in its process (`uam rehearse --in-process`), on a
simulated clock: time moves only when the companion has nothing left to do.

`InProcessSitl.run(main)` runs `main` on a `LockstepLoop`: an asyncio event loop whose `time()` is the simulation's
clock. The companion and the SITL share it. Each datagram the companion sends on the in-memory pair wakes
`InProcessSitl`, which handles what arrived (`SitlServer.poll`); whenever the loop would wait (no callback ready, no
socket or thread with news), the SITL advances one control period instead, and the frames that period emitted reach
the companion through the pair (`loop.call_soon`), so its receive path runs as it does for a socket. So every
`asyncio.sleep`, timeout and timer of the companion runs on simulation time, and a flight depends only on its
configs and seed: the same run twice is the same run, to the bit, whatever the host's load (over UDP, `uam sitl`'s
lockstep guard is wall time). Lost, delayed or withheld datagrams, in either direction, need nothing special: the
companion waits, so time moves on.

Once the flight is over (the vehicle armed once and now disarmed, no setpoint for `LOCKSTEP_IDLE_S` of simulation
time) the clock is paced at `clock.speedup` times wall time, as `SitlServer.run` paces it, so a companion closing
its log on a thread is not raced past; before the first arming it runs as fast as the companion answers. Paced
clocks are refused (lockstep only), and `clock.duration_s` does not apply: the flight ends when the companion is
done.

Not a thread: with the GIL's 5 ms switch interval a SITL thread and the companion would hand the interpreter to each
other in 5 ms slices, and lockstep would stall on every setpoint.
"""

from __future__ import annotations

import asyncio
import logging
import math
import selectors
import time
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any, TypeVar

from companion.mavlink.signing import SigningKey, load_signing_key
from companion.mavlink.transport import Transport
from sitl.app import build_world_and_flavour
from sitl.config import SitlConfig
from sitl.endpoints import MEMORY_SPEC
from sitl.linkfaults import FaultyTransport
from sitl.server import LOCKSTEP_IDLE_S, SitlServer

log = logging.getLogger(__name__)

T = TypeVar("T")


class _LockstepSelector(selectors.DefaultSelector):
    """The loop's selector: the operating system is asked what is ready without waiting; when the loop would wait
    (nothing ready, the next timer in the future or none), `idle` moves the simulation instead. With no `idle` (the
    SITL not started, failed or closed) the wait is real, and `on_real_wait` is told how long it was."""

    def __init__(self) -> None:
        super().__init__()
        self.idle: Callable[[Callable[[float], list[Any]]], list[Any]] | None = None
        self.on_real_wait: Callable[[float], None] = lambda _s: None

    def select(self, timeout: float | None = None) -> list[Any]:
        events = super().select(0)
        if events or (timeout is not None and timeout <= 0.0):
            return events
        if self.idle is not None:
            return self.idle(lambda wait_s: super(_LockstepSelector, self).select(wait_s))
        t0 = time.monotonic()
        events = super().select(timeout)
        self.on_real_wait(time.monotonic() - t0)
        return events


LOOP_EPOCH_S = 1000.0  # the loop's time at simulation time 0


class LockstepLoop(asyncio.SelectorEventLoop):
    """An event loop whose clock is the simulation's (`sim_clock`, seconds) plus `LOOP_EPOCH_S`, the same on every
    run: a timer's rounding, and so the period it fires in, must not depend on when the run started. A wait with
    nothing to simulate (no SITL attached) adds its real length."""

    def __init__(self, sim_clock: Callable[[], float]) -> None:
        self._sim_clock = sim_clock
        self._base_s = LOOP_EPOCH_S
        self.lockstep_selector = _LockstepSelector()
        self.lockstep_selector.on_real_wait = self._real_wait
        super().__init__(self.lockstep_selector)

    def time(self) -> float:
        return self._base_s + self._sim_clock()

    def _real_wait(self, waited_s: float) -> None:
        self._base_s += waited_s


class InProcessSitl:
    """The SITL a config describes, behind one link carried by `transport` (its config's endpoints are not
    opened). `run(main)` runs a coroutine with it on a `LockstepLoop`; `start()` within it, `close()` at the end;
    `failed` is done (with the reason) if the simulation raised."""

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
        # on the simulation's clock a wall-time budget would leave a setpoint unread past a period as the host's
        # load has it: everything that arrived is read before time moves
        self.server.receive_budget_s = math.inf
        self.server.links[0].conn.on_input = self._on_input
        self._loop: LockstepLoop | None = None
        self._wall0 = 0.0
        self._last_setpoint_sim_s = 0.0
        self._flown = False  # armed at least once
        self.failed: asyncio.Future[str] | None = None
        self.idle_periods = 0  # control periods advanced while the companion waited
        self.paced_periods = 0  # of those, the ones paced at the speedup (nobody flying)

    def run(self, main: Coroutine[Any, Any, T]) -> T:
        """`main` to its end on a `LockstepLoop` on this SITL's clock (asyncio.run's lifecycle otherwise)."""
        with asyncio.Runner(loop_factory=lambda: LockstepLoop(lambda: self.server.sim_time_s)) as runner:
            return runner.run(main)

    def start(self) -> None:
        loop = asyncio.get_running_loop()
        if not isinstance(loop, LockstepLoop):
            raise RuntimeError("the in-process SITL runs on its own event loop: InProcessSitl.run(main)")
        self._loop = loop
        self.failed = loop.create_future()
        self._wall0 = time.monotonic()
        loop.lockstep_selector.idle = self._on_idle
        log.info(
            "uam sitl (in-process): %s flavour, vehicle %s, lockstep, seed %d, over %s",
            self.cfg.flavor,
            self.cfg.vehicle,
            self.cfg.seed,
            self.server.links[0].conn.transport.name,
        )

    def close(self) -> None:
        self._detach()
        server = self.server
        if self._loop is not None:
            log.info(
                "stopped at sim time %.3f s after %.3f s wall (%.3f s of it stepping; %d periods while the companion "
                "waited, %d of them paced)",
                server.sim_time_s,
                time.monotonic() - self._wall0,
                server.step_wall_s,
                self.idle_periods,
                self.paced_periods,
            )
            for ep in server.links:
                st = ep.stats
                log.info("link %s: rx %d, tx %d, bad %d", ep.spec, st.rx_messages, st.tx_messages, st.rx_bad)
            if self.faults is not None:
                log.info("link faults: %s", self.faults.summary())
        server.close()

    def _detach(self) -> None:
        if self._loop is not None:
            self._loop.lockstep_selector.idle = None

    def _fail(self, exc: BaseException) -> None:
        log.exception("the in-process SITL failed")
        self._detach()
        if self.failed is not None and not self.failed.done():
            self.failed.set_result(f"{type(exc).__name__}: {exc}")

    def _on_input(self) -> None:
        """A datagram arrived: handle it (the setpoints among it are the flight controller's; time moves when the
        companion waits, not per setpoint)."""
        if self.failed is None or self.failed.done():
            return
        try:
            self.server.poll(0.0)
            while any(ep.backlog for ep in self.server.links):  # more than a poll's worth arrived
                self.server.poll(0.0)
        except Exception as exc:  # the simulation's failure ends the rehearsal with its reason
            self._fail(exc)
            return
        if self.server.take_setpoints():
            self._last_setpoint_sim_s = self.server.sim_time_s

    def _on_idle(self, wait: Callable[[float], list[Any]]) -> list[Any]:
        """The loop would wait: one control period of simulation. Paced (a real `wait` first, whose events are
        handled before time moves) once the flight is over (armed once, now disarmed, no setpoint for a second)."""
        clock, server = self.cfg.clock, self.server
        armed = server.flavour.armed
        self._flown = self._flown or armed
        over = self._flown and not armed and server.sim_time_s - self._last_setpoint_sim_s >= LOCKSTEP_IDLE_S
        if over:
            events = wait(clock.control_period_s / clock.speedup)
            if events:
                return events
            self.paced_periods += 1
        try:
            server.advance(clock.control_period_s)
            if self.faults is not None:
                self.faults.release_due()
        except Exception as exc:
            self._fail(exc)
            return []
        self.idle_periods += 1
        return []

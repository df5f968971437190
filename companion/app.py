"""`uam fly`: the onboard companion, wired together (CONVENTIONS.md: a thin shell around a pure core).

    link (asyncio transport + pymavlink codec) -> Telemetry (typed, stamped) -> Snapshot -> ControlCycle.step
    (pure, companion/control/cycle.py: force fusion, safety supervisor, mission state machine, flight controller,
    thrust model) -> SET_ATTITUDE_TARGET; arm servo through its backend
    FlightLog (MCAP, its own thread) listens at both edges of the link and takes every cycle's record.

The loop runs on each ATTITUDE sample (or on a timer with `control.trigger: fixed`); when no sample arrives
within `control.deadline_periods` periods it runs anyway on what it has, so a stalled stream is seen as stale
telemetry, not as a frozen loop. Autopilot procedures (streams, preflight, mode, arming, landing) run as their
own task and never block the loop.

Setpoints go out only while the companion owns the vehicle (`MissionOutput.stream`, the rule is in
companion/mission.py): a mode change, a disarm or a restart in the air never makes it send zero or reduced thrust
to a vehicle someone else is flying; it stops sending and waits for the landing.

Endings, each bounded in wall time:
- COMMAND_LONG MAV_CMD_DO_PAUSE_CONTINUE with param1 = 0, or MAV_CMD_USER_1, addressed to the companion: an
  operator abort (release, back off, hover, return, land), flown to its end.
- SIGINT / SIGTERM in flight: the same abort, for at most `SIGNAL_EXIT_S` of wall time; then the companion stops
  sending (the autopilot's own setpoint timeout takes over: ArduPilot GUID_TIMEOUT levels and holds altitude,
  PX4 COM_OF_LOSS_T hands over to its offboard-loss action) and exits 3. A second signal, or a signal when the
  companion is not flying, ends it at once.
- No frame from the autopilot for `mission.link_lost_exit_s` of wall time: exit 5 (EXIT_LINK_LOST) with the log
  closed; the autopilot's failsafe has the vehicle.
- Before the first HEARTBEAT there is nothing to end: waiting for the flight controller is no failure (it may be
  powered long after the Pi); one log line a minute, and exit 5 only when `autopilot.link_timeout_s` > 0 bounds it.

Ground-station feedback, to the autopilot for forwarding (it routes broadcasts to its other links, as the SITL
does): a STATUSTEXT on every phase change (an abort's names its cause; severity by kind, `PHASE_SEVERITY`; split
into MAVLink 2 chunks of 50 characters) and NAMED_VALUE_FLOAT "FCMD" (commanded force, N) and "FEST" (the force the
loop flies on, N) at `FEEDBACK_PERIOD_S` of vehicle time.

Under systemd (`Type=notify`, companion/sdnotify.py): READY once the link is up and the preflight checks passed,
STATUS on every phase change, WATCHDOG pings from the control loop itself (a stalled loop stops them).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

from companion import __version__
from companion.config import CompanionConfig
from companion.control.cycle import ControlCycle, PhaseChange, Snapshot
from companion.log import retention
from companion.log.topics import (
    MISSION_PHASE,
    SAFETY_EVENT,
    TIMING_CYCLE,
    LogLevel,
)
from companion.log.writer import FlightLog, config_metadata
from companion.mavlink import messages as msgs
from companion.mavlink import telemetry as tm
from companion.mavlink.autopilot import (
    AutopilotError,
    CommandRefused,
    FlavourSettings,
    detect_flavour,
    make_autopilot,
    wait_for_autopilot,
)
from companion.mavlink.echo import SetpointEcho
from companion.mavlink.link import Frame, MavlinkLink, open_link
from companion.mavlink.messages import (
    MAV_CMD_DO_PAUSE_CONTINUE,
    MAV_CMD_USER_1,
    MAV_SEVERITY_CRITICAL,
    MAV_SEVERITY_ERROR,
    MAV_SEVERITY_INFO,
    MAV_SEVERITY_NOTICE,
    MAV_SEVERITY_WARNING,
)
from companion.mavlink.transport import Transport
from companion.mission import (
    FLYING_PHASES,
    Action,
    Mission,
    Phase,
)
from companion.sdnotify import Notifier
from companion.servo import ServoBackend, make_backend

log = logging.getLogger(__name__)

MSG_ATTITUDE, MSG_LOCAL_POSITION_NED, MSG_SYS_STATUS, MSG_SERVO_OUTPUT_RAW = 30, 32, 1, 36
MSG_ATTITUDE_TARGET = 83  # its throttle before the hand-over seeds the thrust model (`_follow_autopilot_throttle`)
AUTOPILOT_THROTTLE_MAX_AGE_S = 1.5  # older (wall) says nothing of the hover now: three samples at the 2 Hz status rate
LOOP_DELAY_MAX_AGE_S = 1.0  # a round trip measured longer ago (wall) is no measurement: ten echoes at 10 Hz
MSG_EXTENDED_SYS_STATE = 245
MSG_SYSTEM_TIME = 2

EXIT_DONE = 0  # mission flown to the end (operator flow: the pilot took the vehicle back after the task)
EXIT_ABORTED = 3  # aborted (safety, operator, signal) or handed over to the autopilot / pilot: ended safely
EXIT_FAILED = 4  # refused before flying (preflight, arming) or ended without a safe state
EXIT_LINK_LOST = 5  # the autopilot fell silent: the companion gave up; the autopilot's failsafe has the vehicle
ARM_RETRY_FIRST_S, ARM_RETRY_MAX_S = 1.0, 8.0  # back-off between refused arming attempts (doubling)
SIGNAL_EXIT_S = 4.0  # wall time from the first SIGINT / SIGTERM in flight to the exit (the bound: 5 s)
WAIT_LINK_NOTICE_S = 60.0  # waiting for the flight controller's first HEARTBEAT: one log line a minute
FEEDBACK_PERIOD_S = 0.5  # NAMED_VALUE_FLOAT FCMD / FEST to the ground station: 2 Hz of vehicle time
# MAV_SEVERITY by the phase entered: an abort is critical, a refusal or a lost link an error, a hand-over a warning
PHASE_SEVERITY = {
    Phase.ABORT: MAV_SEVERITY_CRITICAL,
    Phase.FAILED: MAV_SEVERITY_ERROR,
    Phase.LINK_LOST: MAV_SEVERITY_ERROR,
    Phase.PILOT: MAV_SEVERITY_WARNING,
    Phase.DONE: MAV_SEVERITY_NOTICE,
}


@dataclasses.dataclass
class CycleStats:
    """Timing figures of the run (for the summary and `uam bench companion`)."""

    cycles: int = 0
    overruns: int = 0  # cycles longer than the period (counted and logged; not an abort: see safety.py)
    deadline_cycles: int = 0  # cycles run on the deadline (no new attitude sample)
    compute_s: list[float] = dataclasses.field(default_factory=list)
    latency_s: list[float] = dataclasses.field(default_factory=list)


class CompanionApp:
    """One flight. `await run()` returns an exit status (EXIT_*)."""

    wall_clock = staticmethod(time.time)  # s since the epoch: the run folder's time (a test may set it)

    def __init__(
        self,
        config: CompanionConfig,
        config_text: str,
        config_name: str,
        log_path: Path,
        notifier: Notifier | None = None,
        transport: Transport | None = None,
    ) -> None:
        """`transport`: the link's transport instead of the config's endpoint (an in-memory pair's end, for a
        rehearsal with the SITL in this process); None on the vehicle."""
        self.config = config
        self._transport = transport
        # systemd (Type=notify): READY after the preflight, WATCHDOG from the control loop; nothing without systemd
        self.notifier = notifier if notifier is not None else Notifier.from_env()
        self.config_text, self.config_name = config_text, config_name
        self.log_path = log_path
        c = config
        # the law that flies, its state (mission, controller, supervisor, fusion): pure, stepped once a cycle
        self.control = ControlCycle(c)
        # vehicle telemetry from the configured flight controller only (the link drops unsigned frames with a key)
        self.telemetry = tm.Telemetry(tm.TelemetrySources.for_link(c.link, load_cell_component=c.load_cell.component))
        self._fc = (c.link.autopilot_system, c.link.autopilot_component)
        self.stats = CycleStats()
        self.flavour: str | None = None
        self.autopilot: Any = None
        self.preflight_ok: bool | None = None
        self.failure: str | None = None
        self.autopilot_silent: str | None = None  # no HEARTBEAT within a configured autopilot.link_timeout_s
        self.operator_abort: str | None = None
        self._attitude_event = asyncio.Event()
        self._link_restored = asyncio.Event()  # heard again after an outage: ask for the streams again
        self._actions: asyncio.Queue[Action] = asyncio.Queue()
        self._stop = asyncio.Event()
        self._signals = 0
        self._setpoints_since: float | None = None  # monotonic time the setpoint stream started
        self._echo = SetpointEcho()  # each setpoint's thrust as ATTITUDE_TARGET echoes it: the loop's round trip
        self._echo_heard_s: float | None = None  # receive time of the last ATTITUDE_TARGET given to it
        self._last_setpoint_s: float | None = None  # monotonic time of the last setpoint sent
        self._last_fc_rx_s: float | None = None  # monotonic time of the last frame from the autopilot
        self._signal_deadline_s: float | None = None  # first signal in flight: stop by then
        self._link: MavlinkLink | None = None
        self._flog: FlightLog | None = None
        self._landed_state: int | None = None  # EXTENDED_SYS_STATE.landed_state
        self._next_feedback_t: float | None = None  # vehicle time of the next FCMD / FEST
        self._started_mono_s = time.monotonic()
        self._clock_fixed = False  # the start time was taken from SYSTEM_TIME (the Pi's clock is unset)
        self._statustext_id = 0  # MAVLink 2 STATUSTEXT.id of the last multi-chunk text

    @property
    def mission(self) -> Mission:
        return self.control.mission

    # ---- entry -------------------------------------------------------------------------------------------

    async def run(self) -> int:
        # The log writer is a thread: with CPython's default 5 ms GIL switch interval a control cycle could wait
        # that long for the writer to let go; 0.2 ms bounds that wait well inside the loop's budget.
        sys.setswitchinterval(2e-4)
        # Everything built so far (modules, config, controller) lives for the whole flight: freeze it out of the
        # collector, so a cycle's garbage collection scans only what the flight allocates since.
        gc.collect()
        gc.freeze()
        meta = {"config": config_metadata(self.config_text, self.config_name)}
        run_dir = self.log_path.parent
        created = not run_dir.exists()
        run_dir.mkdir(parents=True, exist_ok=True)
        try:
            flight_log = FlightLog(self.log_path, meta, self.config.log.writer.flush_interval_s)
        except BaseException:
            if created:  # a failed start leaves no empty run folder behind
                with contextlib.suppress(OSError):
                    run_dir.rmdir()
            raise
        async with flight_log as flog:
            self._flog = flog
            # From here on a signal is ours: before the link opens too (a serial device still missing is waited
            # for, and a SIGTERM seen with the default action there killed the process with its log unfinished)
            self._install_signals()
            try:
                flog.event(LogLevel.INFO, "uam fly", f"uam {__version__} starting; log {self.log_path}")
                self._log_housekeeping()
                self._servo_backend = self._make_servo_backend()
                async with open_link(self.config.link, self._transport) as link:
                    self._link = link
                    link.add_listener(self._on_frame)
                    link.add_restored_listener(self._on_link_restored)
                    async with asyncio.TaskGroup() as tg:
                        tg.create_task(self._control_loop())
                        tg.create_task(self._procedures())
            finally:
                self._remove_signals()
            code = self._exit_code()
            flog.event(LogLevel.INFO, "uam fly", f"finished: phase {self.mission.phase.value}, exit {code}")
        self.notifier.stopping(f"finished: phase {self.mission.phase.value}, exit {code}")
        self.notifier.close()
        return code

    def _exit_code(self) -> int:
        m = self.mission
        if self.autopilot_silent is not None:
            return EXIT_LINK_LOST
        if m.phase == Phase.FAILED:
            return EXIT_FAILED
        if m.phase == Phase.LINK_LOST:
            return EXIT_LINK_LOST
        clean = m.abort_cause is None and self.operator_abort is None
        if m.phase == Phase.DONE:
            return EXIT_DONE if clean else EXIT_ABORTED
        if self._signals:
            # stopped by a signal: in flight after the bounded abort (the autopilot's setpoint timeout has it),
            # or while not flying (waiting, handed over, landing under the autopilot)
            return EXIT_DONE if clean and m.completed else EXIT_ABORTED
        return EXIT_FAILED

    def _install_signals(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self._on_signal, sig)

    def _remove_signals(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.remove_signal_handler(sig)

    def stop(self, why: str) -> bool:
        """The operator ends a companion that does not fly the vehicle (handed back to the pilot, waiting, landing
        under the autopilot), as a signal ends it there; refused (False, nothing done) while it flies: a stop in
        flight is an abort, a signal's business. `uam rehearse --start hover` ends the operator flow this way once
        the pilot has the vehicle back."""
        if self.mission.phase in FLYING_PHASES:
            return False
        self._signals += 1
        self._event(LogLevel.INFO, f"operator: {why}: exiting")
        self._stop.set()
        return True

    def _on_signal(self, sig: int) -> None:
        self._signals += 1
        name = signal.Signals(sig).name
        if self._signals == 1 and self.mission.phase in FLYING_PHASES:
            self.operator_abort = f"operator: {name}"
            self._signal_deadline_s = asyncio.get_running_loop().time() + SIGNAL_EXIT_S
            self._event(
                LogLevel.WARNING,
                f"{name}: aborting; exit in {SIGNAL_EXIT_S:g} s at the latest (a second signal exits at once)",
            )
        else:
            self._event(LogLevel.WARNING, f"{name}: exiting")
            self._stop.set()

    # ---- receive edge -------------------------------------------------------------------------------------

    def _on_frame(self, frame: Frame) -> None:
        flog = self._flog
        if flog is not None:
            flog.mavlink(frame.direction, frame.msg, frame.raw, frame.t_mono_s)  # type: ignore[arg-type]
        if frame.direction != "rx":
            return
        msg = frame.msg
        if (msg.get_srcSystem(), msg.get_srcComponent()) == self._fc:
            self._last_fc_rx_s = frame.t_mono_s
        kind = self.telemetry.update(frame)
        if kind == tm.ATTITUDE:
            self._attitude_event.set()
        mtype = msg.get_type()
        if mtype == "COMMAND_LONG":
            self._operator_command(msg)
        elif mtype == "EXTENDED_SYS_STATE" and (msg.get_srcSystem(), msg.get_srcComponent()) == self._fc:
            self._landed_state = int(msg.landed_state)
        elif (
            mtype == "SYSTEM_TIME"
            and not self._clock_fixed
            and (msg.get_srcSystem(), msg.get_srcComponent()) == self._fc
        ):
            self._system_time(msg)

    def _operator_command(self, msg: Any) -> None:
        lc = self.config.link
        if msg.target_system != lc.source_system or msg.target_component != lc.source_component:
            return
        abort = (msg.command == MAV_CMD_DO_PAUSE_CONTINUE and msg.param1 == 0.0) or msg.command == MAV_CMD_USER_1
        if abort:
            self.operator_abort = (
                f"operator: MAVLink command {msg.command} from {msg.get_srcSystem()}/{msg.get_srcComponent()}"
            )
        if self._link is not None:
            mav = self._link.mav
            self._link.send(msgs.command_ack(mav, msg.command, abort, msg.get_srcSystem(), msg.get_srcComponent()))

    # ---- autopilot procedures ------------------------------------------------------------------------------

    async def _procedures(self) -> None:
        """Startup and actions, each step raced against the stop request (a signal while waiting for the autopilot
        must end the program at once, not after the step's own timeout)."""
        work = asyncio.ensure_future(self._procedures_inner())
        stop = asyncio.ensure_future(self._stop.wait())
        try:
            await asyncio.wait({work, stop}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for fut in (work, stop):
                if not fut.done():
                    fut.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await work
            with contextlib.suppress(asyncio.CancelledError):
                await stop

    async def _procedures_inner(self) -> None:
        link, c = self._link, self.config
        assert link is not None
        try:
            status = await self._wait_for_autopilot(link)
            if status is None:
                return
            detected = detect_flavour(status)
            self.flavour = detected if c.autopilot.flavor == "auto" else c.autopilot.flavor
            if self.flavour != detected:
                log.warning(
                    "autopilot announces %s, config says %s: flying as %s", detected, self.flavour, self.flavour
                )
            self.autopilot = make_autopilot(
                self.flavour, FlavourSettings(target_system=self._fc[0], target_component=self._fc[1])
            )
            self._event(LogLevel.INFO, f"autopilot: {self.flavour} (HEARTBEAT autopilot {status.autopilot})")
            refused = await self._request_streams(link)
            if MSG_ATTITUDE in refused or MSG_LOCAL_POSITION_NED in refused:
                self.failure = f"the autopilot refused the attitude/position streams: {sorted(refused)}"
                return
            await self.autopilot.preflight(link, self.telemetry)
            refusal = retention.free_space_refusal(self.log_path.parent, c.log.writer.min_free_gb)
            if refusal is not None:
                self.failure = f"preflight: {refusal}"
                return
            if not retention.clock_is_set(self.wall_clock()):
                # no clock source on the Pi: ask for the autopilot's time (a real one once it has GPS or a GCS set it)
                await self.autopilot.request_streams(link, {MSG_SYSTEM_TIME: 1.0})
            self.preflight_ok = True
            self._event(LogLevel.INFO, "preflight checks passed")
            self.notifier.ready(f"link up ({self.flavour} on {link.endpoint}), preflight checks passed")
        except AutopilotError as exc:
            self.failure = f"preflight: {exc}"
            return
        while not self._stop.is_set():
            get = asyncio.ensure_future(self._actions.get())
            stop = asyncio.ensure_future(self._stop.wait())
            restored = asyncio.ensure_future(self._link_restored.wait())
            done, pending = await asyncio.wait({get, stop, restored}, return_when=asyncio.FIRST_COMPLETED)
            for p in pending:
                p.cancel()
            if restored in done and not self._stop.is_set():
                # heard again after an outage: a rebooted autopilot has forgotten the stream rates; asking again
                # is harmless when it has not
                self._link_restored.clear()
                refused = await self._request_streams(link)
                if refused:
                    self._event(LogLevel.WARNING, f"after the outage the autopilot refused streams {sorted(refused)}")
            if get not in done:
                if stop in done:
                    return
                continue
            action = get.result()
            try:
                if action == Action.ARM:
                    await self._arm_with_retries(link)
                elif action == Action.LAND:
                    result = await self.autopilot.land(link)
                    if not result.accepted:
                        self._event(LogLevel.ERROR, f"land refused: {result.describe()}")
            except AutopilotError as exc:
                self.failure = f"{action.value}: {exc}"

    async def _request_streams(self, link: MavlinkLink) -> dict[int, Any]:
        a = self.config.autopilot
        return await self.autopilot.request_streams(
            link,
            {
                MSG_ATTITUDE: a.attitude_rate_hz,
                MSG_LOCAL_POSITION_NED: a.position_rate_hz,
                MSG_SYS_STATUS: a.status_rate_hz,
                MSG_SERVO_OUTPUT_RAW: a.status_rate_hz,
                MSG_EXTENDED_SYS_STATE: a.status_rate_hz,  # landed state: the operator flow
                # the autopilot's throttle (the operator flow's engage) and each setpoint's echo (the loop delay)
                MSG_ATTITUDE_TARGET: a.attitude_target_rate_hz,
            },
        )

    def _on_link_restored(self, silent_s: float) -> None:
        self._event(
            LogLevel.WARNING,
            f"link: the autopilot is heard again after {silent_s:.1f} s of silence (phase {self.mission.phase.value})",
        )
        if self.autopilot is not None:
            self._link_restored.set()
        # what the ground station missed while the link was down: where the mission is, and an abort's cause
        cause = self.mission.abort_cause
        phase = self.mission.phase
        self._statustext(
            MAV_SEVERITY_CRITICAL if cause is not None else PHASE_SEVERITY.get(phase, MAV_SEVERITY_INFO),
            f"uam {phase.value}: link back after {silent_s:.1f} s" + ("" if cause is None else f"; abort: {cause}"),
        )

    async def _wait_for_autopilot(self, link: MavlinkLink) -> tm.VehicleStatus | None:
        """The flight controller's first HEARTBEAT. Waiting for it is no failure (the Pi may boot minutes before
        the flight controller is powered): it waits as long as it takes, one log line a minute, unless
        `autopilot.link_timeout_s` > 0 bounds it (then None, exit 5). The control loop keeps pinging the watchdog
        meanwhile, and the mission is not stepped (its own waits start with the link)."""
        limit_s = self.config.autopilot.link_timeout_s
        waited_s = 0.0
        t0 = asyncio.get_running_loop().time()
        while True:
            chunk_s = WAIT_LINK_NOTICE_S if limit_s <= 0.0 else min(WAIT_LINK_NOTICE_S, limit_s - waited_s)
            status = await wait_for_autopilot(link, self.telemetry, chunk_s, target=self._fc)
            if status is not None:
                if waited_s > 0.0:
                    heard_s = asyncio.get_running_loop().time() - t0
                    self._event(LogLevel.INFO, f"flight controller heard after {heard_s:.0f} s")
                return status
            waited_s += chunk_s
            if 0.0 < limit_s <= waited_s + 1e-9:
                self.autopilot_silent = f"no autopilot HEARTBEAT within autopilot.link_timeout_s = {limit_s:g} s"
                self._event(LogLevel.ERROR, self.autopilot_silent)
                self._stop.set()
                return None
            what = f"waiting {waited_s / 60.0:.0f} min for the flight controller's HEARTBEAT on {link.endpoint}"
            self._event(LogLevel.INFO, f"{what} (system {self._fc[0]}, component {self._fc[1]})")
            self.notifier.status(what)

    async def _arm_with_retries(self, link: MavlinkLink) -> None:
        """Attitude mode, then arming; a refusal (ArduPilot refuses its first ~15 s after boot, pre-arm checks) is
        retried with back-off, its reason logged, for as long as the mission waits in ARM (its arm_timeout_s
        bounds it)."""
        delay_s = ARM_RETRY_FIRST_S
        while not self._stop.is_set() and self.mission.phase == Phase.ARM:
            try:
                await self._wait_setpoints_flowing()
                await self.autopilot.enter_attitude_mode(link, self.telemetry, self._setpoints_flowing_s)
                await self.autopilot.arm(link, self.telemetry)
            except CommandRefused as exc:
                self._event(LogLevel.WARNING, f"{exc}; retrying in {delay_s:g} s")
                await asyncio.sleep(delay_s)
                delay_s = min(2.0 * delay_s, ARM_RETRY_MAX_S)
                continue
            self._event(LogLevel.INFO, "armed in the attitude mode")
            return

    def _signal_deadline_passed(self, now: float) -> bool:
        deadline = self._signal_deadline_s
        if deadline is None or now < deadline:
            return False
        self._event(
            LogLevel.WARNING,
            f"signal: {SIGNAL_EXIT_S:g} s passed in {self.mission.phase.value}: stopping the setpoints and exiting "
            "(the autopilot's setpoint timeout takes over)",
        )
        return True

    def _setpoints_flowing_s(self) -> float:
        if self._setpoints_since is None:
            return 0.0
        return asyncio.get_running_loop().time() - self._setpoints_since

    async def _wait_setpoints_flowing(self) -> None:
        """PX4 needs a setpoint stream for at least a second before OFFBOARD (the loop streams from the start)."""
        need = 1.2 if self.flavour == "px4" else 0.0
        while self._setpoints_flowing_s() < need and not self._stop.is_set():
            await asyncio.sleep(0.05)

    # ---- control loop --------------------------------------------------------------------------------------

    async def _control_loop(self) -> None:
        c = self.config.control
        period = c.period_s
        loop = asyncio.get_running_loop()
        next_fixed = loop.time() + period
        while not self._stop.is_set():
            if c.trigger == "attitude":
                fresh = await self._wait_for_attitude(period, c.deadline_periods)
            else:
                await asyncio.sleep(max(0.0, next_fixed - loop.time()))
                next_fixed = max(next_fixed + period, loop.time())
                fresh = True
            t0 = time.perf_counter()
            done = self._cycle(fresh)
            self._note_timing(time.perf_counter() - t0, period, fresh)
            # the systemd watchdog hears from the loop itself: a stalled loop stops the pings
            self.notifier.watchdog(loop.time())
            if done or self._signal_deadline_passed(loop.time()):
                self._stop.set()
            # let the log thread and the procedures run between cycles
            await asyncio.sleep(0)

    async def _wait_for_attitude(self, period_s: float, deadline_periods: float) -> bool:
        """The next ATTITUDE sample (True), or the deadline without one (False)."""
        try:
            # before the first sample (streams not yet requested) the loop idles at its nominal rate
            streaming = self.telemetry.latest(tm.ATTITUDE) is not None
            deadline = deadline_periods * period_s if streaming else period_s
            # asyncio.timeout, not asyncio.wait_for: Python 3.11's wait_for swallows a cancellation of this task
            # that lands in the loop iteration where its timeout fires (CPython gh-86296, fixed in 3.12), and on
            # the lockstep loop's period grid it always does: the rehearsal's wall-time limit (a cancel) was lost
            async with asyncio.timeout(deadline):
                await self._attitude_event.wait()
            fresh = True
        except TimeoutError:
            fresh = False
        self._attitude_event.clear()
        return fresh

    def _note_timing(self, cycle_s: float, period_s: float, fresh: bool) -> None:
        """cycle_s: the whole cycle including logging hand-over (the overrun test); the control computation
        alone (receive-to-send) is in stats.compute_s."""
        st = self.stats
        st.cycles += 1
        if not fresh:
            st.deadline_cycles += 1
        if cycle_s > period_s:
            st.overruns += 1

    def _snapshot(self, now: float, fresh: bool) -> Snapshot:
        """What this cycle sees: the telemetry's latest samples and ages, the autopilot's and the operator's state."""
        tel, c = self.telemetry, self.config
        status_s = tel.latest(tm.VEHICLE_STATUS)
        status = status_s.value if status_s is not None else None
        axial = None
        if c.load_cell.enabled:
            lc = tel.latest(tm.LOAD_CELL)
            age = tel.age_s(tm.LOAD_CELL, now)
            # wall age only: a load-cell board stamps its samples with its own clock, not the autopilot's
            if lc is not None and age is not None and age.wall_s <= c.load_cell.max_age_s:
                axial = float(lc.value.force_n)
        truth = tel.latest(tm.GROUND_TRUTH)
        target, target_age = tel.latest(tm.ATTITUDE_TARGET), tel.age_s(tm.ATTITUDE_TARGET, now)
        ap_throttle = None
        if target is not None and target_age is not None and target_age.wall_s <= AUTOPILOT_THROTTLE_MAX_AGE_S:
            ap_throttle = target.value.thrust
        if target is not None and target.t_mono_s != self._echo_heard_s:
            self._echo_heard_s = target.t_mono_s
            self._echo.echoed(target.t_mono_s, target.value.thrust)
        ap = self.autopilot
        return Snapshot(
            now_s=now,
            fresh=fresh,
            attitude=tel.latest(tm.ATTITUDE),
            position=tel.latest(tm.LOCAL_POSITION),
            status=status,
            attitude_age=tel.age_s(tm.ATTITUDE, now),
            position_age=tel.age_s(tm.LOCAL_POSITION, now),
            vehicle_time_s=tel.vehicle_time_s,
            load_cell_axial_n=axial,
            truth=None if truth is None else truth.value,
            rejected_non_finite=sum(tel.rejected_non_finite.values()),
            attitude_mode=bool(status is not None and ap is not None and ap.is_attitude_mode(status)),
            angle_boost=bool(ap and ap.angle_boost),
            autopilot_known=ap is not None,
            px4=self.flavour == "px4",
            preflight_ok=self.preflight_ok,
            failure=self.failure,
            operator_abort=self.operator_abort,
            landed_state=self._landed_state,
            link_silent_s=0.0 if self._last_fc_rx_s is None else max(0.0, now - self._last_fc_rx_s),
            setpoint_gap_s=0.0 if self._last_setpoint_s is None else now - self._last_setpoint_s,
            cycle_index=self.stats.cycles,
            telemetry_frozen_s=max(tel.frozen_s(k) for k in (tm.ATTITUDE, tm.ATTITUDE_QUATERNION, tm.LOCAL_POSITION)),
            position_step_m=tel.take_position_step_peak(),
            telemetry_late_s=tel.late_s,
            autopilot_throttle=ap_throttle,
            loop_delay_s=self._echo.current_s(now, LOOP_DELAY_MAX_AGE_S),
        )

    def _cycle(self, fresh: bool) -> bool:
        """One control cycle (`ControlCycle.step`, companion/control/cycle.py), wired: snapshot in; events, the
        phase change and the mission's action out; the setpoint sent; the servo written; the records logged. True
        when the flight is over."""
        t_compute0 = time.perf_counter()
        link, flog = self._link, self._flog
        assert link is not None and flog is not None
        loop = asyncio.get_running_loop()
        now = loop.time()
        snap = self._snapshot(now, fresh)
        r = self.control.step(snap)
        if r.safety_event is not None:
            flog.write(SAFETY_EVENT, r.safety_event)
        for level, message in r.events:
            self._event(level, message)
        if r.phase_change is not None:
            self._announce_phase(r.phase_change, r.t_s, link)
        if r.action is not None:
            self._actions.put_nowait(r.action)
        if r.failure is not None:
            self.failure = r.failure
        sp = r.setpoint
        if sp is not None:
            link.send(
                self.autopilot.attitude_target(
                    link, sp.time_boot_ms, sp.q_wxyz_frd, sp.throttle, sp.body_rates_frd_rad_s
                )
            )
            self._echo.sent(now, sp.throttle)
            if self._setpoints_since is None:
                self._setpoints_since = now
            self._last_setpoint_s = now
        else:
            if self._setpoints_since is not None:
                self._echo.reset()  # a new stream's echoes name its own setpoints only
            self._setpoints_since = self._last_setpoint_s = None
        t_sent = loop.time()
        compute_s = time.perf_counter() - t_compute0
        att = snap.attitude
        latency = (t_sent - att.t_mono_s) if (att is not None and fresh) else None
        self.stats.compute_s.append(compute_s)
        if latency is not None:
            self.stats.latency_s.append(latency)
        if r.servo is not None and r.servo.send:
            self._servo_backend.write(r.servo.pwm_us)
        for topic, payload in r.records:
            flog.write(topic, payload)
        if r.transform is not None:
            flog.frame_transform(r.transform[0], r.transform[1], t_vehicle_s=r.t_s)
        if r.scene is not None:
            flog.scene(r.t_s, **r.scene)
        self._force_feedback(r.t_s, r.force_ref_n, r.force_used_n)
        flog.write(
            TIMING_CYCLE,
            {
                "t_vehicle_s": r.t_s,
                "period_s": r.dt_s,
                "compute_s": compute_s,
                "latency_s": latency,
                "overruns": self.stats.overruns,
            },
        )
        return r.done

    def _announce_phase(self, change: PhaseChange, t_s: float, link: MavlinkLink) -> None:
        """A phase change to systemd's status, the log, the console and (STATUSTEXT) the ground station."""
        prev = change.previous
        why = change.message or (
            f"waiting for the flight controller's HEARTBEAT on {link.endpoint}"
            if prev is None
            else f"after {prev.value}"
        )
        phase = change.phase
        self.notifier.status(f"{phase.value}: {why}")
        assert self._flog is not None
        self._flog.write(
            MISSION_PHASE,
            {"t_vehicle_s": t_s, "phase": phase.value, "from": None if prev is None else prev.value, "why": why},
        )
        self._event(
            LogLevel.WARNING if phase in (Phase.ABORT, Phase.FAILED, Phase.PILOT, Phase.LINK_LOST) else LogLevel.INFO,
            f"phase {phase.value}: {why}",
        )
        self._statustext(PHASE_SEVERITY.get(phase, MAV_SEVERITY_INFO), f"uam {phase.value}: {why}")

    def _make_servo_backend(self) -> ServoBackend:
        """At start, before the link opens: a missing hardware library (smbus2) or PWM device is an error before
        anything is sent, not in the middle of the approach."""

        def send_command(servo: int, pwm: int) -> None:  # DO_SET_SERVO through the FC, without waiting for the ACK
            link = self._link
            if link is None:
                return
            link.send(msgs.do_set_servo(link.mav, self._fc, servo, pwm))

        return make_backend(self.config.servo, send_command)

    def _log_housekeeping(self) -> None:
        """At start: retention over log.dir (never this run's folder); the events name what was removed. Only for a
        log in a run folder of log.dir (as `uam fly` names it): a log put elsewhere by `--log` (the rehearsal, a
        test) leaves log.dir alone."""
        w, log_dir = self.config.log.writer, Path(self.config.log.dir)
        if self.log_path.parent.parent.resolve() != log_dir.resolve():
            return
        removed = retention.apply_retention(
            log_dir, self.wall_clock(), w.keep_max_gb, w.keep_days, self.log_path.parent
        )
        if removed:
            names = ", ".join(p.name for p in removed)
            self._event(
                LogLevel.INFO,
                f"log retention (log.writer.keep_max_gb {w.keep_max_gb:g}, keep_days {w.keep_days:g}): removed {names}",
            )

    def _system_time(self, msg: Any) -> None:
        """The Pi without a clock source (no network, no RTC: its clock is before 2020): once the autopilot's
        SYSTEM_TIME carries a real time (GPS, or a ground station set it), the run folder takes that time's name and
        the log says which clock it is."""
        t, source = retention.start_time(self.wall_clock(), msg.time_unix_usec / 1e6 or None)
        if source == "system clock":
            return
        self._clock_fixed = True
        # the start's time on the autopilot's clock: its time now less how long the companion has run
        t_start = t - (time.monotonic() - self._started_mono_s)
        moved = retention.rename_run(self.log_path, Path(self.config.log.dir), t_start)
        note = "" if moved is None else f"; run folder renamed to {moved.parent.name}"
        if moved is not None:
            self.log_path = moved
        self._event(
            LogLevel.INFO,
            f"clock: the Pi's clock is unset; started at {retention.run_stamp(t_start)} by {source}{note}",
        )

    def _statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT to the autopilot, which forwards it to the ground station; a long text in MAVLink 2 chunks
        (one id, chunk_seq 0, 1, ...), as ArduPilot sends its own."""
        link = self._link
        if link is None:
            return
        msg_id = 0
        if len(msgs.statustext_chunks(text)) > 1:
            self._statustext_id = self._statustext_id % 65535 + 1
            msg_id = self._statustext_id
        for m in msgs.statustexts(link.mav, severity, text, msg_id):
            link.send(m)

    def _force_feedback(self, t_s: float, force_cmd_n: float, force_n: float | None) -> None:
        """NAMED_VALUE_FLOAT FCMD (commanded) and FEST (estimated, when there is one), N, every FEEDBACK_PERIOD_S of
        vehicle time once the autopilot is known."""
        link, nxt = self._link, self._next_feedback_t
        if link is None or self.autopilot is None or (nxt is not None and nxt - FEEDBACK_PERIOD_S <= t_s < nxt):
            return
        self._next_feedback_t = t_s + FEEDBACK_PERIOD_S  # also after vehicle time jumped back (a reboot)
        boot_ms = int(t_s * 1000.0) & 0xFFFFFFFF
        for m in msgs.force_feedback(link.mav, boot_ms, force_cmd_n, force_n):
            link.send(m)

    def _event(self, level: LogLevel, message: str) -> None:
        log.log(
            {LogLevel.ERROR: logging.ERROR, LogLevel.WARNING: logging.WARNING}.get(level, logging.INFO), "%s", message
        )
        if self._flog is not None:
            self._flog.event(level, "companion", message)

"""`uam fly`: the onboard companion, wired together (CONVENTIONS.md: a thin shell around a pure core).

    link (asyncio transport + pymavlink codec) -> Telemetry (typed, stamped) -> control cycle:
        mission (pure state machine) -> flight controller (pure) -> thrust model -> SET_ATTITUDE_TARGET
        safety supervisor (pure) on every cycle; arm servo through its backend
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
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any

from companion import __version__
from companion.config import CompanionConfig
from companion.control import frames
from companion.control.flight import FlightController, FlightOutput, FlightReference
from companion.control.force_estimate import contact_force_from_thrust, thrust_vector
from companion.control.state import VehicleState
from companion.control.thrust_model import HoverCalibration, HoverCalibrationRefused, HoverCalibrator, ThrustModel
from companion.log import retention
from companion.log.topics import (
    CONTROL_CYCLE,
    ESTIMATOR_CONTACT_FORCE,
    MISSION_PHASE,
    PLANNER_SETPOINT,
    SAFETY_EVENT,
    SERVO_COMMAND,
    TELEMETRY_STATE,
    TIMING_CYCLE,
    TRUTH_CONTACT,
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
    CONTACT_PHASES,
    END_PHASES,
    FLYING_PHASES,
    Action,
    Geometry,
    Mission,
    MissionInputs,
    Phase,
)
from companion.safety import SafetyInputs, SafetySupervisor
from companion.sdnotify import Notifier
from companion.servo import ArmServo, ServoBackend, make_backend

log = logging.getLogger(__name__)

MSG_ATTITUDE, MSG_LOCAL_POSITION_NED, MSG_SYS_STATUS, MSG_SERVO_OUTPUT_RAW = 30, 32, 1, 36
MSG_EXTENDED_SYS_STATE = 245
MSG_SYSTEM_TIME = 2
MAV_LANDED_STATE_IN_AIR = 2
TRACKED_PHASES = frozenset(
    {Phase.TAKEOFF, Phase.APPROACH, Phase.CONTACT, Phase.RAMP, Phase.HOLD, Phase.RELEASE, Phase.RETRACT, Phase.HOVER}
)

EXIT_DONE = 0  # mission flown to the end (operator flow: the pilot took the vehicle back after the task)
EXIT_ABORTED = 3  # aborted (safety, operator, signal) or handed over to the autopilot / pilot: ended safely
EXIT_FAILED = 4  # refused before flying (preflight, arming) or ended without a safe state
EXIT_LINK_LOST = 5  # the autopilot fell silent: the companion gave up; the autopilot's failsafe has the vehicle
ARM_RETRY_FIRST_S, ARM_RETRY_MAX_S = 1.0, 8.0  # back-off between refused arming attempts (doubling)
# take-off on the ground: thrust / weight from 0.4 rising 0.25 a second (lift-off ~2.4 s in, just after ArduPilot's
# ~2 s spool-up; a vehicle off its thrust model lifts a little earlier or later) up to 1.25 (0.25 g to climb on)
LIFTOFF_THRUST_START, LIFTOFF_THRUST_RATE_1_S, LIFTOFF_THRUST_MAX = 0.4, 0.25, 1.25
FREE_BIAS_TIME_CONSTANT_S = 1.0  # the force estimate's free-flight bias, tracked until contact (app._unbias)
SCENE_EVERY_CYCLES = 5  # the Foxglove scene (/scene) at a fifth of the loop rate: 20 Hz keeps the log small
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
        self.normal = c.target.normal_m
        self.azimuth = c.target.azimuth_rad
        self.origin_ned = c.target.point_ned_m
        self.geometry = Geometry(self.normal, c.vehicle.arm_length_m, c.vehicle.arm_base_offset_m, c.vehicle.weight_n)
        self.mission = Mission(c.mission, self.geometry)
        self.controller = FlightController(c.flight_params(), c.control.method, c.control.position_gains, c.control.rbf)  # type: ignore[arg-type]
        self.thrust_model = ThrustModel.for_mass(c.thrust_model, c.vehicle.mass_kg)
        self.calibrator = HoverCalibrator(self.thrust_model, c.hover_calibration)
        self.calibration: HoverCalibration | None = None
        self.supervisor = SafetySupervisor(c.safety)
        self.servo = ArmServo(c.servo)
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
        self._last_cycle_t: float | None = None
        self._thrust_applied_n: float | None = None
        self._last_output: FlightOutput | None = None
        self._setpoints_since: float | None = None  # monotonic time the setpoint stream started
        self._last_setpoint_s: float | None = None  # monotonic time of the last setpoint sent
        self._last_fc_rx_s: float | None = None  # monotonic time of the last frame from the autopilot
        self._signal_deadline_s: float | None = None  # first signal in flight: stop by then
        self._rejected_seen = 0
        self._last_phase: Phase | None = None
        self._link: MavlinkLink | None = None
        self._flog: FlightLog | None = None
        self._free_bias_n = 0.0  # the force estimate's reading in free flight (see _unbias)
        self._contact_seen = False
        self._tare_samples: list[float] = []
        self._tare_n: float | None = None
        self._cell_ratio = 1.0
        self._landed_state: int | None = None  # EXTENDED_SYS_STATE.landed_state
        self._last_reference: FlightReference | None = None
        self.servo_angle_rad: float | None = None  # last joint angle commanded
        self._next_feedback_t: float | None = None  # vehicle time of the next FCMD / FEST
        self._started_mono_s = time.monotonic()
        self._clock_fixed = False  # the start time was taken from SYSTEM_TIME (the Pi's clock is unset)
        self._statustext_id = 0  # MAVLink 2 STATUSTEXT.id of the last multi-chunk text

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
            flog.event(LogLevel.INFO, "uam fly", f"uam {__version__} starting; log {self.log_path}")
            self._log_housekeeping()
            self._servo_backend = self._make_servo_backend()
            async with open_link(self.config.link, self._transport) as link:
                self._link = link
                link.add_listener(self._on_frame)
                link.add_restored_listener(self._on_link_restored)
                self._install_signals()
                try:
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
            await asyncio.wait_for(self._attitude_event.wait(), timeout=deadline)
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

    def _vehicle_state(self) -> tuple[VehicleState | None, float | None, Any, Any]:
        """Mission-frame state from the latest attitude and position, or None when either is missing."""
        att = self.telemetry.latest(tm.ATTITUDE)
        pos = self.telemetry.latest(tm.LOCAL_POSITION)
        if att is None or pos is None:
            return None, None if att is None else att.t_vehicle_s, att, pos
        a, p = att.value, pos.value
        euler = frames.frd_euler_to_mission((a.roll_rad, a.pitch_rad, a.yaw_rad), self.azimuth)
        rates = frames.euler_rates_from_body_rates(
            euler, frames.frd_rates_to_mission((a.rollspeed_rad_s, a.pitchspeed_rad_s, a.yawspeed_rad_s))
        )
        o = self.origin_ned
        rel = (p.pos_ned_m[0] - o[0], p.pos_ned_m[1] - o[1], p.pos_ned_m[2] - o[2])
        state = VehicleState(
            frames.ned_to_mission(rel, self.azimuth), frames.ned_to_mission(p.vel_ned_m_s, self.azimuth), euler, rates
        )
        return state, att.t_vehicle_s, att, pos

    def _cycle(self, fresh: bool) -> bool:
        """One control cycle; True when the flight is over."""
        t_compute0 = time.perf_counter()
        link, flog, c = self._link, self._flog, self.config
        assert link is not None and flog is not None
        now = asyncio.get_running_loop().time()
        state, t_vehicle, att, pos = self._vehicle_state()
        tel = self.telemetry
        t_s = t_vehicle if t_vehicle is not None else (tel.vehicle_time_s or 0.0)
        dt = c.control.period_s if self._last_cycle_t is None else t_s - self._last_cycle_t
        if not dt > 0.0:
            dt = c.control.period_s  # the same sample again (deadline cycle): hold the nominal period
        self._last_cycle_t = t_s
        status_s = tel.latest(tm.VEHICLE_STATUS)
        status = status_s.value if status_s is not None else None
        armed = bool(status is not None and status.armed)
        attitude_mode = bool(
            status is not None and self.autopilot is not None and self.autopilot.is_attitude_mode(status)
        )
        if state is not None and not state.is_finite():
            state = None

        # force estimate: quasi-static balance from the measured attitude and the thrust actually produced
        # (the command through the motors' first-order lag)
        est = None
        if state is not None and self._thrust_applied_n is not None:
            tv = thrust_vector(state.euler_rad, self._thrust_applied_n)
            est = contact_force_from_thrust(tv, self.normal, c.vehicle.mass_kg, c.vehicle.gravity_m_s2).normal_force_n
            est = self._unbias(est, dt, state)
        load_cell = None
        if c.load_cell.enabled:
            lc = tel.latest(tm.LOAD_CELL)
            age = tel.age_s(tm.LOAD_CELL, now)
            # wall age only: a load-cell board stamps its samples with its own clock, not the autopilot's
            if lc is not None and age is not None and age.wall_s <= c.load_cell.max_age_s:
                load_cell = float(lc.value.force_n)
        if load_cell is not None and state is not None:
            # the cell measures along the arm; the joint is held at the hold pose, so until the pitch reaches
            # the hold pitch the arm is off -n by alpha: normal force ~ axial / cos(alpha) (friction neglected)
            theta = state.euler_rad[1]
            delta = self.servo_angle_rad if self.servo_angle_rad is not None else 0.0
            arm = (math.cos(theta + delta), 0.0, -math.sin(theta + delta))
            cos_alpha = -(arm[0] * self.normal[0] + arm[1] * self.normal[1] + arm[2] * self.normal[2])
            load_cell = load_cell / cos_alpha if cos_alpha > 0.5 else None
        fused = self._fuse(t_s, dt, est, load_cell)

        # safety, on what the previous cycle commanded and what this one sees
        att_age = tel.age_s(tm.ATTITUDE, now)
        pos_age = tel.age_s(tm.LOCAL_POSITION, now)
        rejected = sum(tel.rejected_non_finite.values())
        non_finite = rejected > self._rejected_seen or (state is None and att is not None and pos is not None)
        self._rejected_seen = rejected
        phase = self.mission.phase
        tilt = (
            0.0
            if state is None
            else math.acos(max(-1.0, min(1.0, math.cos(state.euler_rad[0]) * math.cos(state.euler_rad[1]))))
        )
        pos_err = None
        lim = c.safety
        # older than the supervisor's limits: not a state to fly on (the mission sees no position; an abort without
        # one hands over to the autopilot's land after blind_handover_s)
        stale = any(
            _age(a, "vehicle") >= lim.telemetry_stale_s or _age(a, "wall") >= lim.telemetry_stale_wall_s
            for a in (att_age, pos_age)
        )
        streaming = self._last_setpoint_s is not None
        gap_s = now - self._last_setpoint_s if self._last_setpoint_s is not None else 0.0
        out_prev = self._last_output
        # tracking is judged where it matters: the take-off (from lift-off) and near the target (transits and the return
        # may lag)
        if out_prev is not None and phase in TRACKED_PHASES:
            pos_err = math.sqrt(sum(e * e for e in out_prev.position_error_m))
        verdict = self.supervisor.step(
            SafetyInputs(
                t_s=t_s,
                in_contact_phase=phase in (Phase.RAMP, Phase.HOLD, Phase.RELEASE),
                in_hold=phase == Phase.HOLD,
                airborne=phase in FLYING_PHASES,
                force_estimate_n=est,
                load_cell_force_n=load_cell,
                tilt_rad=tilt,
                position_error_m=pos_err,
                attitude_age_vehicle_s=_age(att_age, "vehicle"),
                attitude_age_wall_s=_age(att_age, "wall"),
                position_age_vehicle_s=_age(pos_age, "vehicle"),
                position_age_wall_s=_age(pos_age, "wall"),
                non_finite=non_finite,
                operator_abort=self.operator_abort,
                setpoint_gap_s=gap_s if streaming else 0.0,
                normal_travel_m=self._normal_travel(state, phase),
            )
        )
        if verdict is not None and self.supervisor.tripped_now:
            flog.write(
                SAFETY_EVENT,
                {"t_vehicle_s": t_s, "cause": verdict.cause.value, "message": verdict.message, "phase": phase.value},
            )
            self._event(LogLevel.ERROR, f"safety: {verdict.cause.value}: {verdict.message}")

        # mission
        calibrated = self.calibration is not None
        inp = MissionInputs(
            t_s=t_s,
            link_up=status is not None,
            preflight_ok=self.preflight_ok,
            armed=armed,
            attitude_mode=attitude_mode,
            pos_m=None if state is None or stale else state.pos_m,
            vel_m_s=None if state is None or stale else state.vel_m_s,
            force_n=fused,
            hover_calibrated=calibrated,
            abort=None if verdict is None else f"{verdict.cause.value}: {verdict.message}",
            failure=self.failure,
            force_scale=self._cell_ratio,
            # the operator flow engages only in the air: the autopilot's landed state says so (unknown = no)
            airborne=self._landed_state == MAV_LANDED_STATE_IN_AIR,
            wall_s=now,
            link_silent_s=0.0 if self._last_fc_rx_s is None else max(0.0, now - self._last_fc_rx_s),
        )
        if status is None and self._last_phase in (None, Phase.WAIT_LINK):
            # before the first HEARTBEAT: no wall clock, so the mission's wait does not time out; waiting for the
            # flight controller is no failure (the procedures log it once a minute, autopilot.link_timeout_s
            # bounds it when set)
            inp = dataclasses.replace(inp, wall_s=None)
        mo = self.mission.step(inp)
        if mo.message is not None and mo.phase == self._last_phase:  # a notice, no phase change
            level = LogLevel.INFO if mo.message.startswith("lift-off") else LogLevel.WARNING
            self._event(level, f"{mo.phase.value}: {mo.message}")
        if mo.phase != self._last_phase:
            why = mo.message or (
                f"waiting for the flight controller's HEARTBEAT on {link.endpoint}"
                if self._last_phase is None
                else f"after {self._last_phase.value}"
            )
            self.notifier.status(f"{mo.phase.value}: {why}")
            flog.write(
                MISSION_PHASE,
                {
                    "t_vehicle_s": t_s,
                    "phase": mo.phase.value,
                    "from": None if self._last_phase is None else self._last_phase.value,
                    "why": why,
                },
            )
            self._event(
                LogLevel.WARNING
                if mo.phase in (Phase.ABORT, Phase.FAILED, Phase.PILOT, Phase.LINK_LOST)
                else LogLevel.INFO,
                f"phase {mo.phase.value}: {why}",
            )
            self._statustext(PHASE_SEVERITY.get(mo.phase, MAV_SEVERITY_INFO), f"uam {mo.phase.value}: {why}")
            self._last_phase = mo.phase
        if mo.action is not None:
            self._actions.put_nowait(mo.action)

        # control
        out = None
        if mo.reference is not None and state is not None:
            out = self.controller.step(
                state,
                mo.reference,
                dt,
                fused if mo.reference.in_contact else None,
                self._cell_ratio,
            )
            self._last_output = out
            thrust_n = out.thrust_n
            q = frames.mission_attitude_to_frd_quat(out.euler_rad, self.azimuth)
            rates = frames.mission_rates_to_frd(out.body_rates_ff_rad_s) if c.control.attitude_feedforward else None
        elif mo.liftoff_s is not None:
            # take-off, still on the ground: an open-loop thrust ramp, level at the current yaw, until the vehicle
            # leaves the ground (the mission then starts the climb's reference); the autopilot holds the motors
            # at their minimum through its spool-up meanwhile, and no integrator runs
            thrust_n = c.vehicle.weight_n * min(
                LIFTOFF_THRUST_MAX, LIFTOFF_THRUST_START + LIFTOFF_THRUST_RATE_1_S * mo.liftoff_s
            )
            yaw = 0.0 if att is None or not math.isfinite(att.value.yaw_rad) else att.value.yaw_rad
            q = frames.quat_from_euler((0.0, 0.0, yaw))
            rates = None
        elif mo.phase in FLYING_PHASES and mo.phase != Phase.LAND:
            # no valid state in flight: level at the current yaw with the thrust that holds the weight; the
            # supervisor has (or is about to have) called the abort; the autopilot's own timeout is the last line
            thrust_n = c.vehicle.weight_n
            yaw = 0.0 if att is None or not math.isfinite(att.value.yaw_rad) else att.value.yaw_rad
            q = frames.quat_from_euler((0.0, 0.0, yaw))
            rates = None
        else:
            # Not flying it: level at the current yaw; zero thrust when this companion takes off itself, the
            # weight when an operator flies and may switch to the attitude mode at any moment.
            thrust_n = 0.0 if c.mission.takeoff else c.vehicle.weight_n
            yaw = 0.0 if att is None or not math.isfinite(att.value.yaw_rad) else att.value.yaw_rad
            q = frames.quat_from_euler((0.0, 0.0, yaw))
            rates = None
        tau = c.vehicle.motor_time_constant_s
        if self._thrust_applied_n is None or tau <= 0.0:
            self._thrust_applied_n = thrust_n if armed else 0.0
        else:
            target = thrust_n if armed else 0.0
            self._thrust_applied_n += (target - self._thrust_applied_n) * min(1.0, dt / tau)
        cos_tilt = math.cos(tilt)
        model = self.calibration.model if self.calibration is not None else self.thrust_model
        throttle_raw = model.throttle(thrust_n) if thrust_n > 0.0 else 0.0
        throttle = (
            model.throttle_for_autopilot(
                thrust_n, cos_tilt, angle_boost=bool(self.autopilot and self.autopilot.angle_boost)
            )
            if thrust_n > 0.0
            else 0.0
        )
        if mo.phase == Phase.CALIBRATE and out is not None and state is not None and self.calibration is None:
            res = self.calibrator.update(t_s, throttle_raw, thrust_n, state.vel_m_s[2], tilt)
            if isinstance(res, HoverCalibration):
                self.calibration = res
                self._event(
                    LogLevel.INFO,
                    f"hover calibration: hover throttle {res.hover_throttle:.4f}, "
                    f"thrust scale {res.scale:.4f} ({res.samples} samples)",
                )
            elif isinstance(res, HoverCalibrationRefused):
                self.failure = f"hover calibration refused: {res.reason}"

        # send: one setpoint per cycle while the companion owns the vehicle (the lockstep SITL advances one period
        # per setpoint); never otherwise: someone else flies it, or nobody has handed it over
        boot_ms = int(t_s * 1000.0)
        throttle = min(1.0, max(0.0, throttle))
        # PX4 enters OFFBOARD only with a setpoint stream already flowing, and applies it only in OFFBOARD: in the
        # operator flow the companion streams (level at the current yaw, the weight's thrust) while the pilot flies
        # the armed vehicle in another mode, so that the pilot can hand over; never once it is in OFFBOARD unseen
        px4_prestream = (
            self.flavour == "px4"
            and not c.mission.takeoff
            and mo.phase == Phase.ARM
            and armed
            and not attitude_mode
            and self._landed_state == MAV_LANDED_STATE_IN_AIR
        )
        if (mo.stream or px4_prestream) and self.autopilot is not None:
            link.send(self.autopilot.attitude_target(link, boot_ms, q, throttle, rates))
            if self._setpoints_since is None:
                self._setpoints_since = now
            self._last_setpoint_s = now
        else:
            self._setpoints_since = self._last_setpoint_s = None
        t_sent = asyncio.get_running_loop().time()
        compute_s = time.perf_counter() - t_compute0
        latency = (t_sent - att.t_mono_s) if (att is not None and fresh) else None
        self.stats.compute_s.append(compute_s)
        if latency is not None:
            self.stats.latency_s.append(latency)

        # servo: moved while the companion flies, or stowed on the ground; held where it is otherwise (handed over,
        # or found armed at start: the arm is not ours to move)
        sc = None
        on_ground = status is not None and not armed  # known to be disarmed (no status yet: unknown)
        if mo.stream or (on_ground and mo.phase != Phase.PILOT and mo.phase not in END_PHASES):
            sc = self.servo.command(t_s, mo.arm_joint_rad)  # vehicle time: rate limits repeat run after run
            self.servo_angle_rad = sc.angle_rad
        if sc is not None and sc.send:
            self._servo_backend.write(sc.pwm_us)
            flog.write(
                SERVO_COMMAND,
                {
                    "t_vehicle_s": t_s,
                    "angle_rad": sc.angle_rad,
                    "pwm_us": sc.pwm_us,
                    "clamped": sc.clamped,
                    "target_rad": mo.arm_joint_rad,
                },
            )

        # log the cycle
        truth = tel.latest(tm.GROUND_TRUTH)
        tv_truth = truth.value if truth is not None else None
        rec: dict[str, Any] = {
            "t_vehicle_s": t_s,
            "phase": mo.phase.value,
            "fresh_sample": fresh,
            "dt_s": dt,
            "force_ref_n": mo.force_ref_n,
            "force_estimate_n": est,
            "load_cell_n": load_cell,
            "force_used_n": fused,
            "truth_normal_force_n": None if tv_truth is None else tv_truth.normal_force_n,
            "truth_penetration_m": None if tv_truth is None else tv_truth.penetration_m,
            "truth_slipping": None if tv_truth is None else tv_truth.slipping,
            "tilt_rad": tilt,
            "thrust_n": thrust_n,
            "throttle": throttle,
            "armed": armed,
            "attitude_mode": attitude_mode,
            "arm_target_rad": mo.arm_joint_rad,
            "setpoint_sent": bool(mo.stream and self.autopilot is not None),
            "load_cell_tare_n": self._tare_n,
        }
        if state is not None:
            rec.update(pos_m=state.pos_m, vel_m_s=state.vel_m_s, euler_rad=state.euler_rad)
        if out is not None:
            rec.update(_output_record(out))
        flog.write(CONTROL_CYCLE, rec)
        self._force_feedback(t_s, mo.force_ref_n, fused)
        self._last_reference = mo.reference
        if mo.reference is not None:
            flog.write(PLANNER_SETPOINT, _reference_record(t_s, mo.reference))
        flog.write(
            ESTIMATOR_CONTACT_FORCE,
            {
                "t_vehicle_s": t_s,
                "estimate_n": est,
                "load_cell_n": load_cell,
                "used_n": fused,
                "thrust_applied_n": self._thrust_applied_n,
                "free_flight_bias_n": self._free_bias_n,
            },
        )
        if tv_truth is not None:
            flog.write(
                TRUTH_CONTACT,
                {
                    "t_vehicle_s": t_s,
                    "normal_force_n": tv_truth.normal_force_n,
                    "penetration_m": tv_truth.penetration_m,
                    "slipping": tv_truth.slipping,
                    "force_ned_n": tv_truth.force_ned_n,
                },
            )
        if pos is not None:
            flog.write(
                TELEMETRY_STATE,
                {
                    "t_vehicle_s": t_s,
                    "pos_ned_m": pos.value.pos_ned_m,
                    "vel_ned_m_s": pos.value.vel_ned_m_s,
                    "attitude_frd_rad": None
                    if att is None
                    else (att.value.roll_rad, att.value.pitch_rad, att.value.yaw_rad),
                    "armed": armed,
                    "attitude_mode": attitude_mode,
                },
            )
            if att is not None:
                flog.frame_transform(
                    pos.value.pos_ned_m,
                    frames.quat_from_euler((att.value.roll_rad, att.value.pitch_rad, att.value.yaw_rad)),
                    t_vehicle_s=t_s,
                )
            if state is not None and self.stats.cycles % SCENE_EVERY_CYCLES == 0:
                self._log_scene(t_s, state, pos.value.pos_ned_m, mo.force_ref_n, fused)
        flog.write(
            TIMING_CYCLE,
            {
                "t_vehicle_s": t_s,
                "period_s": dt,
                "compute_s": compute_s,
                "latency_s": latency,
                "overruns": self.stats.overruns,
            },
        )
        return mo.phase in END_PHASES

    def _unbias(self, est_n: float, dt_s: float, state: VehicleState) -> float:
        """The estimate less its free-flight bias. Off the target the estimate should read 0; what it reads there is
        a thrust error that drifts (ArduPilot scales the throttle for the battery's sag: the throttle that hovers
        fell ~3 % within 10 s of the hover calibration in the real flight, read as +0.7 N). So the bias is tracked
        (low-pass, FREE_BIAS_TIME_CONSTANT_S) on the way to the standoff and along the approach while the tip is
        farther from the configured surface than the contact window (surely free), and held from there on."""
        ph = self.mission.phase
        free = ph == Phase.GOTO_STANDOFF or (
            ph == Phase.APPROACH and self.mission.tip_gap_m(state.pos_m) > self.config.mission.contact_window_m
        )
        if free and not self._contact_seen:
            self._free_bias_n += (est_n - self._free_bias_n) * min(1.0, dt_s / FREE_BIAS_TIME_CONSTANT_S)
        elif self.mission.phase in CONTACT_PHASES:
            self._contact_seen = True
        return est_n - self._free_bias_n

    def _log_scene(
        self, t_s: float, state: VehicleState, pos_ned_m: Any, force_ref_n: float, force_n: float | None
    ) -> None:
        """The 3D view's scene (target plane, arm, commanded and measured force): the tip where the measured pitch
        and the joint put it (Geometry.tip_offset), in NED."""
        assert self._flog is not None
        c = self.config
        joint = self.servo_angle_rad if self.servo_angle_rad is not None else 0.0
        off = frames.mission_to_ned(self.geometry.tip_offset(joint, state.euler_rad[1]), self.azimuth)
        tip = (pos_ned_m[0] + off[0], pos_ned_m[1] + off[1], pos_ned_m[2] + off[2])
        self._flog.scene(
            t_s,
            target_point_ned_m=c.target.point_ned_m,
            normal_ned=c.target.normal_ned,
            tip_ned_m=tip,
            arm_root_ned_m=pos_ned_m,
            force_cmd_n=force_ref_n,
            force_measured_n=force_n,
        )

    def _normal_travel(self, state: VehicleState | None, phase: Phase) -> float | None:
        """In contact: how far the centre is past its contact reference along -n (m; > 0 = into the surface)."""
        ref = self._last_reference
        if state is None or ref is None or not ref.in_contact or phase not in CONTACT_PHASES:
            return None
        n = self.normal
        return -sum((state.pos_m[i] - ref.pos_m[i]) * n[i] for i in range(3))

    def _fuse(self, t_s: float, dt: float, est: float | None, load_cell: float | None) -> float | None:
        """Contact force to fly on. Without a load cell: the thrust-and-attitude estimate. With one: tared off
        contact (mean reading at standoff), then a complementary filter: the estimate for what is fast (it sees
        the thrust as it is commanded, without the attitude loop's lag a direct load-cell loop would carry),
        the cell for what is slow (the estimate's scale error from a mass error, SPEC section 5)."""
        if load_cell is None:
            return est
        lcc = self.config.load_cell
        phase = self.mission.phase
        if phase in (Phase.GOTO_STANDOFF, Phase.APPROACH) and self._tare_n is None:
            # off contact at standoff: the cell should read 0 (the arm's own weight is part of the tare)
            if self.mission.phase_since_s is not None and t_s - self.mission.phase_since_s >= 1.0:
                self._tare_samples.append(load_cell)
                if len(self._tare_samples) * dt >= lcc.tare_s > 0.0:
                    self._tare_n = sum(self._tare_samples) / len(self._tare_samples)
                    self._event(LogLevel.INFO, f"load cell tared: {self._tare_n:+.3f} N at standoff")
        cell = load_cell - (self._tare_n or 0.0)
        if est is None:
            return cell
        # A mass error (after the hover calibration has put it into the thrust scale) makes the estimate off by
        # a factor, real = est * m_true / m_configured (SPEC section 5): so the correction is a ratio, learned
        # while pushing hard enough for the ratio to mean something, and constant through the ramp.
        if phase in CONTACT_PHASES and est >= max(2.0, 0.2 * self.config.mission.force_n) and cell > 0.0:
            k = min(1.0, dt / lcc.fusion_time_constant_s)
            ratio = min(2.0, max(0.5, cell / est))
            self._cell_ratio += (ratio - self._cell_ratio) * k
        return est * self._cell_ratio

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


def _age(age: Any, which: str) -> float:
    if age is None:
        return math.inf
    v = age.wall_s if which == "wall" else age.vehicle_s
    return math.inf if v is None else float(v)


def _output_record(o: FlightOutput) -> dict[str, Any]:
    ch = {}
    for axis, c in zip("xyz", o.channels, strict=True):
        ch[axis] = {
            "s": c.s,
            "e": c.e,
            "e_dot": c.e_dot,
            "u": c.u,
            "u_eq": c.u_eq,
            "u_sw": c.u_sw,
            "saturated": c.saturated,
            "adapted": c.adapted,
            "weight_norm": c.weight_norm,
        }
    return {
        "thrust_vec_n": o.thrust_vec_n,
        "attitude_target_rad": o.euler_rad,
        "force_cmd_n": o.force_cmd_n,
        "force_trim_n": o.force_trim_n,
        "position_error_m": o.position_error_m,
        "virtual_force_n": o.virtual_force_n,
        "tilt_limited": o.tilt_limited,
        "thrust_limited": o.thrust_limited,
        "channels": ch,
    }


def _reference_record(t_s: float, r: FlightReference) -> dict[str, Any]:
    return {
        "t_vehicle_s": t_s,
        "pos_m": r.pos_m,
        "vel_m_s": r.vel_m_s,
        "acc_m_s2": r.acc_m_s2,
        "in_contact": r.in_contact,
        "force_n": r.force_n,
        "force_rate_n_s": r.force_rate_n_s,
    }

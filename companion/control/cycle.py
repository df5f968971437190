"""The law that flies: one control cycle of `uam fly`, pure (CONVENTIONS.md: a thin shell around a pure core).

`ControlCycle.step(snapshot)` takes what the companion sees at the cycle's start (the telemetry's latest samples and
their ages, the autopilot's state, the operator's requests: a `Snapshot`) and returns what to do (a `CycleResult`):
the setpoint to send (attitude, collective throttle, feed-forward rates), the arm servo's command, the mission's
phase change and action, the events to log and the cycle's log records. It owns the flight's state: the mission,
the flight controller, the safety supervisor, the hover calibration, the servo's command shaping and the force
fusion. It sends nothing, reads no clock and writes no file: `CompanionApp` (companion/app.py) builds the snapshot,
sends, writes the servo and the log, in that order. `uam bench control` times this step as flown.

One cycle, in order:
1. the vehicle's state in the mission frame (x along the target's normal azimuth, z down, SPEC section 2);
2. the contact-force estimate from the thrust actually produced (the commanded thrust through the motors'
   first-order lag, `vehicle.motor_time_constant_s`) and the measured attitude (SPEC section 5), less its
   free-flight bias; the load cell's axial reading turned into a normal force and fused with it (`_fuse`);
3. the safety supervisor on what the last cycle commanded and this one sees;
4. the mission's step (pure state machine, companion/mission.py): phase, reference, arm joint, stream or not;
5. the flight controller (NGFTSMC + RBF, companion/control/flight.py), or an open-loop lift-off ramp, or level
   at the current yaw with the weight's thrust (flying without a valid state) or the idle thrust (not flying);
6. the thrust model: thrust to the autopilot's throttle (its angle boost undone), the hover calibration fed;
7. the servo's command, the log records.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from companion.control import frames
from companion.control.flight import FlightController, FlightOutput, FlightReference
from companion.control.force_estimate import contact_force_from_thrust, thrust_vector
from companion.control.state import VehicleState
from companion.control.thrust_model import (
    GRAVITY_M_S2,
    HoverCalibration,
    HoverCalibrationRefused,
    HoverCalibrator,
    ThrustModel,
)
from companion.log.topics import (
    CONTROL_CYCLE,
    ESTIMATOR_CONTACT_FORCE,
    PLANNER_SETPOINT,
    SERVO_COMMAND,
    TELEMETRY_STATE,
    TRUTH_CONTACT,
    LogLevel,
)
from companion.mission import (
    CONTACT_PHASES,
    DELAY_CRITICAL_PHASES,
    END_PHASES,
    FLYING_PHASES,
    LIFTOFF_HEIGHT_M,
    TIME_EPS_S,
    Geometry,
    Mission,
    MissionInputs,
    MissionOutput,
    Phase,
)
from companion.safety import SafetyInputs, SafetySupervisor, SafetyVerdict
from companion.servo import ArmServo, ServoCommand

if TYPE_CHECKING:
    from companion.config import CompanionConfig

MAV_LANDED_STATE_IN_AIR = 2
TRACKED_PHASES = frozenset(
    {Phase.TAKEOFF, Phase.APPROACH, Phase.CONTACT, Phase.RAMP, Phase.HOLD, Phase.RELEASE, Phase.RETRACT, Phase.HOVER}
)
# take-off on the ground: thrust / weight from 0.4 rising 0.25 a second (lift-off ~2.4 s in, just after ArduPilot's
# ~2 s spool-up; a vehicle off its thrust model lifts a little earlier or later) up to 1.6: the operating range's
# heaviest, weakest vehicle (+18 % mass, -15 % thrust) needs 1.39 of the configured weight, and some to climb on (the
# cap was 1.25: it never lifted off). The lift-off then seeds the thrust scale (`ControlCycle._seed_thrust_scale`).
LIFTOFF_THRUST_START, LIFTOFF_THRUST_RATE_1_S, LIFTOFF_THRUST_MAX = 0.4, 0.25, 1.6
FREE_BIAS_TIME_CONSTANT_S = 1.0  # the force estimate's free-flight bias, tracked until contact (`_unbias`)
TARE_SETTLE_S = 1.0  # the load cell's tare starts this long after the standoff (or approach) is entered
SCENE_EVERY_CYCLES = 5  # the Foxglove scene (/scene) at a fifth of the loop rate: 20 Hz keeps the log small


@dataclasses.dataclass(frozen=True, slots=True)
class Snapshot:
    """What one cycle sees, taken at its start. Samples are the telemetry's `Stamped` (value, receive time,
    vehicle stamp), ages its `Age` (wall and vehicle seconds); None where nothing has been received."""

    now_s: float  # the event loop's monotonic time, s
    fresh: bool  # a new ATTITUDE sample triggered the cycle (False: run on the deadline)
    attitude: Any  # Stamped[Attitude] | None
    position: Any  # Stamped[LocalPosition] | None
    status: Any  # VehicleStatus | None (from the HEARTBEAT)
    attitude_age: Any  # Age | None
    position_age: Any  # Age | None
    vehicle_time_s: float | None  # newest autopilot time stamp seen
    load_cell_axial_n: float | None  # the cell's reading along the arm, fresh enough to use (None: none or stale)
    truth: Any  # GroundTruth | None (SITL only: logged beside the estimate, never flown on)
    rejected_non_finite: int  # telemetry messages dropped for a non-finite value so far
    attitude_mode: bool  # the autopilot is in the mode that applies attitude targets
    angle_boost: bool  # the autopilot divides the throttle by the lean (ArduPilot ATC_ANGLE_BOOST)
    autopilot_known: bool  # the flavour is known: setpoints can be built
    px4: bool
    preflight_ok: bool | None
    failure: str | None  # a procedure failed (arming, preflight, ...)
    operator_abort: str | None
    landed_state: int | None  # EXTENDED_SYS_STATE.landed_state
    link_silent_s: float  # wall time since the last frame from the autopilot
    setpoint_gap_s: float  # wall time since the last setpoint sent (0 while not streaming)
    cycle_index: int  # cycles run before this one (the scene's decimation)
    telemetry_frozen_s: float = 0.0  # how long attitude or position values have repeated bit for bit (vehicle s)
    telemetry_late_s: float = 0.0  # how much later than the on-time ones the newest ATTITUDE arrived (s)
    position_step_m: float = 0.0  # the largest position step off its velocity since the last cycle, m
    autopilot_throttle: float | None = None  # the autopilot's own collective throttle (ATTITUDE_TARGET), if fresh
    # the setpoints' round trip, sent to echoed (companion/mavlink/echo.py); None: unmeasured
    loop_delay_s: float | None = None


@dataclasses.dataclass(frozen=True, slots=True)
class Setpoint:
    """SET_ATTITUDE_TARGET's content: FRD body -> NED attitude, collective throttle 0..1, feed-forward rates."""

    time_boot_ms: int
    q_wxyz_frd: tuple[float, float, float, float]
    throttle: float
    body_rates_frd_rad_s: tuple[float, float, float] | None


@dataclasses.dataclass(frozen=True, slots=True)
class PhaseChange:
    phase: Phase
    previous: Phase | None  # None: the first cycle
    message: str | None  # the mission's reason, if it gave one


@dataclasses.dataclass(slots=True)
class CycleResult:
    """What a cycle decided. The app acts on it in this order: `safety_event` and `events`, `phase_change`, the
    `action`, `failure`; then sends `setpoint`; then writes `servo`; then the log `records` and `scene`."""

    t_s: float
    phase: Phase
    done: bool  # the flight is over
    dt_s: float
    setpoint: Setpoint | None  # None: send nothing (someone else flies the vehicle, or nobody handed it over)
    servo: ServoCommand | None
    servo_target_rad: float
    action: Any  # mission Action for the procedures, or None
    phase_change: PhaseChange | None
    safety_event: dict[str, Any] | None  # the supervisor tripped this cycle
    events: list[tuple[LogLevel, str]]
    failure: str | None  # the hover calibration was refused
    force_ref_n: float
    force_used_n: float | None
    records: list[tuple[str, dict[str, Any]]]  # (topic, payload), in order
    scene: dict[str, Any] | None  # FlightLog.scene's arguments, every SCENE_EVERY_CYCLES cycles
    transform: tuple[Any, tuple[float, float, float, float]] | None  # (pos NED, FRD attitude quaternion)


def _age(age: Any, which: str) -> float:
    if age is None:
        return math.inf
    v = age.wall_s if which == "wall" else age.gap_s if which == "gap" else age.vehicle_s
    return math.inf if v is None else float(v)


def _tilt_rad(state: VehicleState | None) -> float:
    """The tilt of the body z axis from vertical (rad; 0 without a state)."""
    if state is None:
        return 0.0
    roll, pitch = state.euler_rad[0], state.euler_rad[1]
    return math.acos(max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch))))


def _truth_fields(snap: Snapshot) -> dict[str, Any]:
    """The ground truth's contact in the cycle record (rehearsals; None on the vehicle)."""
    truth = snap.truth
    return {
        "truth_normal_force_n": None if truth is None else truth.normal_force_n,
        "truth_penetration_m": None if truth is None else truth.penetration_m,
        "truth_slipping": None if truth is None else truth.slipping,
    }


class ControlCycle:
    """One flight's control state and its cycle. Pure: time and telemetry come in the `Snapshot`."""

    def __init__(self, config: CompanionConfig) -> None:
        c = self.config = config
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
        self.servo_angle_rad: float | None = None  # last joint angle commanded
        self.thrust_applied_n: float | None = None  # the commanded thrust through the motors' lag
        # the operator flow: the autopilot's hover throttle the thrust scale follows until the hand-over, or why not
        self._engage_throttle: float | None = None
        self._engage_refused: str | None = None
        self._ramping = False  # the last cycle flew the open-loop lift-off ramp
        self.cell_ratio = 1.0  # true / estimated force, learned from the load cell (`_fuse`)
        self.free_bias_n = 0.0  # the force estimate's reading in free flight (see `_unbias`)
        self.tare_n: float | None = None
        self.last_phase: Phase | None = None
        self._last_cycle_t: float | None = None
        self._last_output: FlightOutput | None = None
        self._cut_since_s: float | None = None  # the ramp's or the hold's command cut by a limit since (vehicle s)
        self._last_reference: FlightReference | None = None
        self._tip_track: collections.deque[tuple[float, frames.Vec3]] = collections.deque()  # (t_s, tip on the plane)
        self._rejected_seen = 0
        self._contact_seen = False
        self._tare_samples: list[float] = []

    # ---- the cycle ---------------------------------------------------------------------------------------------

    def step(self, snap: Snapshot) -> CycleResult:
        """One control cycle: the cycle's time, the force inputs and their fusion, the safety supervisor, the mission,
        the command (flown or a fallback), the throttle and the hover calibration, the setpoint, the servo, the log
        records; in that order (each part may read what the earlier ones left on `self`)."""
        events: list[tuple[LogLevel, str]] = []
        t_s, dt = self._cycle_time(snap)
        state = self._vehicle_state(snap.attitude, snap.position)
        if state is not None and not state.is_finite():
            state = None
        status = snap.status
        armed = bool(status is not None and status.armed)
        attitude_mode = bool(status is not None and snap.attitude_mode)

        est, load_cell = self._force_inputs(state, snap.load_cell_axial_n, dt)
        fused = self._fuse(t_s, dt, est, load_cell, events)
        phase = self.mission.phase
        tilt = _tilt_rad(state)
        verdict, stale = self._safety(snap, t_s, state, phase, est, load_cell, tilt)
        safety_event = None
        if verdict is not None and self.supervisor.tripped_now:
            safety_event = {
                "t_vehicle_s": t_s,
                "cause": verdict.cause.value,
                "message": verdict.message,
                "phase": phase.value,
            }
            events.append((LogLevel.ERROR, f"safety: {verdict.cause.value}: {verdict.message}"))

        mo = self.mission.step(self._mission_inputs(snap, t_s, state, stale, armed, attitude_mode, fused, verdict))
        change = self._phase_change(mo, events)
        if mo.phase == Phase.ARM and not self.config.mission.takeoff and self.calibration is None:
            self._follow_autopilot_throttle(snap)  # the operator flow, before the hand-over
        if change is not None and change.previous == Phase.ARM and change.phase == Phase.CALIBRATE:
            self._tell_engage_seed(events)  # the operator flow's engage: the first setpoint follows
        out, thrust_n, q, rates = self._command(snap, state, mo, dt, fused)
        throttle, failure = self._throttle(snap, t_s, dt, state, mo, out, thrust_n, tilt, armed, events)
        setpoint = None
        if (mo.stream or self._px4_prestream(snap, mo, armed, attitude_mode)) and snap.autopilot_known:
            setpoint = Setpoint(int(t_s * 1000.0), tuple(q), throttle, None if rates is None else tuple(rates))  # type: ignore[arg-type]
        sc = self._servo(snap, t_s, mo, armed)

        records: list[tuple[str, dict[str, Any]]] = []
        if sc is not None and sc.send:
            records.append(
                (
                    SERVO_COMMAND,
                    {
                        "t_vehicle_s": t_s,
                        "angle_rad": sc.angle_rad,
                        "pwm_us": sc.pwm_us,
                        "clamped": sc.clamped,
                        "target_rad": mo.arm_joint_rad,
                    },
                )
            )
        cycle = {
            "t_vehicle_s": t_s,
            "phase": mo.phase.value,
            "fresh_sample": snap.fresh,
            "dt_s": dt,
            "force_ref_n": mo.force_ref_n,
            "force_estimate_n": est,
            "load_cell_n": load_cell,
            "force_used_n": fused,
            **_truth_fields(snap),
            "tilt_rad": tilt,
            "thrust_n": thrust_n,
            "throttle": throttle,
            "armed": armed,
            "attitude_mode": attitude_mode,
            "arm_target_rad": mo.arm_joint_rad,
            "setpoint_sent": bool(mo.stream and snap.autopilot_known),
            "load_cell_tare_n": self.tare_n,
            "loop_delay_s": snap.loop_delay_s,
        }
        if state is not None:
            cycle.update(pos_m=state.pos_m, vel_m_s=state.vel_m_s, euler_rad=state.euler_rad)
        if out is not None:
            cycle.update(output_record(out))
        records.append((CONTROL_CYCLE, cycle))
        self._last_reference = mo.reference
        transform, scene = self._state_records(
            snap, t_s, state, mo, est, load_cell, fused, armed, attitude_mode, records
        )
        return CycleResult(
            t_s=t_s,
            phase=mo.phase,
            done=mo.phase in END_PHASES,
            dt_s=dt,
            setpoint=setpoint,
            servo=sc,
            servo_target_rad=mo.arm_joint_rad,
            action=mo.action,
            phase_change=change,
            safety_event=safety_event,
            events=events,
            failure=failure,
            force_ref_n=mo.force_ref_n,
            force_used_n=fused,
            records=records,
            scene=scene,
            transform=transform,
        )

    # ---- the cycle's stages, in the order `step` runs them ---------------------------------------------------

    def _cycle_time(self, snap: Snapshot) -> tuple[float, float]:
        """(the cycle's vehicle time, the time since the last cycle) in s: the attitude sample's time, else the
        snapshot's vehicle time; the nominal period for the first cycle and for the same sample again (a deadline
        cycle)."""
        att = snap.attitude
        t_vehicle = None if att is None else att.t_vehicle_s
        t_s = t_vehicle if t_vehicle is not None else (snap.vehicle_time_s or 0.0)
        period = self.config.control.period_s
        dt = period if self._last_cycle_t is None else t_s - self._last_cycle_t
        if not dt > 0.0:
            dt = period  # the same sample again (deadline cycle): hold the nominal period
        self._last_cycle_t = t_s
        return t_s, dt

    def _mission_inputs(
        self,
        snap: Snapshot,
        t_s: float,
        state: VehicleState | None,
        stale: bool,
        armed: bool,
        attitude_mode: bool,
        fused: float | None,
        verdict: SafetyVerdict | None,
    ) -> MissionInputs:
        status = snap.status
        return MissionInputs(
            t_s=t_s,
            link_up=status is not None,
            preflight_ok=snap.preflight_ok,
            armed=armed,
            attitude_mode=attitude_mode,
            pos_m=None if state is None or stale else state.pos_m,
            vel_m_s=None if state is None or stale else state.vel_m_s,
            force_n=fused,
            hover_calibrated=self.calibration is not None,
            abort=None if verdict is None else f"{verdict.cause.value}: {verdict.message}",
            failure=snap.failure,
            force_scale=self.cell_ratio,
            # the operator flow engages only in the air: the autopilot's landed state says so (unknown = no)
            airborne=snap.landed_state == MAV_LANDED_STATE_IN_AIR,
            # before the first HEARTBEAT: no wall clock, so the mission's wait does not time out; waiting for the
            # flight controller is no failure (the app logs it once a minute, autopilot.link_timeout_s bounds it)
            wall_s=None if status is None and self.last_phase in (None, Phase.WAIT_LINK) else snap.now_s,
            link_silent_s=snap.link_silent_s,
        )

    def _phase_change(self, mo: MissionOutput, events: list[tuple[LogLevel, str]]) -> PhaseChange | None:
        """The mission's phase change of this cycle (None: the same phase; a notice then goes to `events`)."""
        if mo.message is not None and mo.phase == self.last_phase:  # a notice, no phase change
            level = LogLevel.INFO if mo.message.startswith("lift-off") else LogLevel.WARNING
            events.append((level, f"{mo.phase.value}: {mo.message}"))
        if mo.phase == self.last_phase:
            return None
        change = PhaseChange(mo.phase, self.last_phase, mo.message)
        self.last_phase = mo.phase
        return change

    def _command(
        self, snap: Snapshot, state: VehicleState | None, mo: MissionOutput, dt: float, fused: float | None
    ) -> tuple[FlightOutput | None, float, Any, Any]:
        """(the flight controller's output or None, thrust N, attitude quaternion FRD, body-rate feed-forward or
        None): the flown law on the mission's reference, or the fallback without one."""
        c = self.config
        if mo.reference is not None and state is not None:
            out = self.controller.step(
                state, mo.reference, dt, fused if mo.reference.in_contact else None, self.cell_ratio
            )
            self._last_output = out
            q = frames.mission_attitude_to_frd_quat(out.euler_rad, self.azimuth)
            rates = frames.mission_rates_to_frd(out.body_rates_ff_rad_s) if c.control.attitude_feedforward else None
            return out, out.thrust_n, q, rates
        if mo.liftoff_s is not None:
            # take-off, still on the ground: an open-loop thrust ramp, level at the current yaw, until the
            # vehicle leaves the ground (the mission then starts the climb's reference); the autopilot holds the
            # motors at their minimum through its spool-up meanwhile, and no integrator runs
            thrust_n = c.vehicle.weight_n * min(
                LIFTOFF_THRUST_MAX, LIFTOFF_THRUST_START + LIFTOFF_THRUST_RATE_1_S * mo.liftoff_s
            )
        elif mo.phase in FLYING_PHASES and mo.phase != Phase.LAND:
            # no valid state in flight: level with the thrust that holds the weight; the supervisor has (or is
            # about to have) called the abort; the autopilot's own timeout is the last line
            thrust_n = c.vehicle.weight_n
        else:
            # Not flying it: zero thrust when this companion takes off itself, the weight when an operator flies
            # and may switch to the attitude mode at any moment.
            thrust_n = 0.0 if c.mission.takeoff else c.vehicle.weight_n
        att = snap.attitude
        yaw = 0.0 if att is None or not math.isfinite(att.value.yaw_rad) else att.value.yaw_rad
        return None, thrust_n, frames.quat_from_euler((0.0, 0.0, yaw)), None

    def _throttle(
        self,
        snap: Snapshot,
        t_s: float,
        dt: float,
        state: VehicleState | None,
        mo: MissionOutput,
        out: FlightOutput | None,
        thrust_n: float,
        tilt: float,
        armed: bool,
        events: list[tuple[LogLevel, str]],
    ) -> tuple[float, str | None]:
        """(the throttle sent, in [0, 1], a failure or None): the motors' lag advanced, the thrust mapped through
        the calibrated model with the autopilot's angle boost, and the hover calibration driven in CALIBRATE."""
        if self._ramping and mo.liftoff_s is None and mo.phase == Phase.TAKEOFF and self.calibration is None:
            self._seed_thrust_scale(state, events)
        self._ramping = mo.liftoff_s is not None
        self._motor_lag(thrust_n if armed else 0.0, dt)
        model = self.calibration.model if self.calibration is not None else self.thrust_model
        throttle_raw = model.throttle(thrust_n) if thrust_n > 0.0 else 0.0
        throttle = (
            model.throttle_for_autopilot(thrust_n, math.cos(tilt), angle_boost=snap.angle_boost)
            if thrust_n > 0.0
            else 0.0
        )
        failure = None
        if mo.phase == Phase.CALIBRATE and out is not None and state is not None and self.calibration is None:
            res = self.calibrator.update(t_s, throttle_raw, thrust_n, state.vel_m_s[2], tilt)
            if isinstance(res, HoverCalibration):
                self.calibration = res
                events.append(
                    (
                        LogLevel.INFO,
                        f"hover calibration: hover throttle {res.hover_throttle:.4f}, "
                        f"thrust scale {res.scale:.4f} ({res.samples} samples)",
                    )
                )
            elif isinstance(res, HoverCalibrationRefused):
                failure = f"hover calibration refused: {res.reason}"
        return min(1.0, max(0.0, throttle)), failure

    def _px4_prestream(self, snap: Snapshot, mo: MissionOutput, armed: bool, attitude_mode: bool) -> bool:
        """The setpoint goes out one per cycle while the companion owns the vehicle (the lockstep SITL advances one
        period per setpoint), never otherwise: someone else flies it, or nobody has handed it over. But PX4 enters
        OFFBOARD only with a setpoint stream already flowing, and applies it only in OFFBOARD: in the operator flow
        the companion streams (level at the current yaw, the weight's thrust) while the pilot flies the armed
        vehicle in another mode, so that the pilot can hand over; never once it is in OFFBOARD unseen."""
        return (
            snap.px4
            and not self.config.mission.takeoff
            and mo.phase == Phase.ARM
            and armed
            and not attitude_mode
            and snap.landed_state == MAV_LANDED_STATE_IN_AIR
        )

    def _servo(self, snap: Snapshot, t_s: float, mo: MissionOutput, armed: bool) -> ServoCommand | None:
        """The servo's command: moved while the companion flies, or stowed on the ground; None (held where it is)
        otherwise: handed over, or found armed at start (the arm is not ours to move)."""
        on_ground = snap.status is not None and not armed  # known to be disarmed (no status yet: unknown)
        if not (mo.stream or (on_ground and mo.phase != Phase.PILOT and mo.phase not in END_PHASES)):
            return None
        sc = self.servo.command(t_s, mo.arm_joint_rad)  # vehicle time: rate limits repeat run after run
        self.servo_angle_rad = sc.angle_rad
        return sc

    def _state_records(
        self,
        snap: Snapshot,
        t_s: float,
        state: VehicleState | None,
        mo: MissionOutput,
        est: float | None,
        load_cell: float | None,
        fused: float | None,
        armed: bool,
        attitude_mode: bool,
        records: list[tuple[str, dict[str, Any]]],
    ) -> tuple[Any, dict[str, Any] | None]:
        """The planner's, the estimator's, the ground truth's and the telemetry's records of the cycle, appended to
        `records`; (the vehicle's transform or None, the 3D scene or None: every SCENE_EVERY_CYCLES cycles)."""
        if mo.reference is not None:
            records.append((PLANNER_SETPOINT, reference_record(t_s, mo.reference)))
        records.append(
            (
                ESTIMATOR_CONTACT_FORCE,
                {
                    "t_vehicle_s": t_s,
                    "estimate_n": est,
                    "load_cell_n": load_cell,
                    "used_n": fused,
                    "thrust_applied_n": self.thrust_applied_n,
                    "free_flight_bias_n": self.free_bias_n,
                },
            )
        )
        truth = snap.truth
        if truth is not None:
            records.append(
                (
                    TRUTH_CONTACT,
                    {
                        "t_vehicle_s": t_s,
                        "normal_force_n": truth.normal_force_n,
                        "penetration_m": truth.penetration_m,
                        "slipping": truth.slipping,
                        "force_ned_n": truth.force_ned_n,
                    },
                )
            )
        pos, att = snap.position, snap.attitude
        if pos is None:
            return None, None
        euler_frd = None if att is None else (att.value.roll_rad, att.value.pitch_rad, att.value.yaw_rad)
        records.append(
            (
                TELEMETRY_STATE,
                {
                    "t_vehicle_s": t_s,
                    "pos_ned_m": pos.value.pos_ned_m,
                    "vel_ned_m_s": pos.value.vel_ned_m_s,
                    "attitude_frd_rad": euler_frd,
                    "armed": armed,
                    "attitude_mode": attitude_mode,
                },
            )
        )
        transform = None if euler_frd is None else (pos.value.pos_ned_m, frames.quat_from_euler(euler_frd))
        scene = None
        if state is not None and snap.cycle_index % SCENE_EVERY_CYCLES == 0:
            scene = self._scene(state, pos.value.pos_ned_m, mo.force_ref_n, fused)
        return transform, scene

    # ---- its parts ---------------------------------------------------------------------------------------------

    def _vehicle_state(self, att: Any, pos: Any) -> VehicleState | None:
        """Mission-frame state from the latest attitude and position, or None when either is missing."""
        if att is None or pos is None:
            return None
        a, p = att.value, pos.value
        euler = frames.frd_euler_to_mission((a.roll_rad, a.pitch_rad, a.yaw_rad), self.azimuth)
        rates = frames.euler_rates_from_body_rates(
            euler, frames.frd_rates_to_mission((a.rollspeed_rad_s, a.pitchspeed_rad_s, a.yawspeed_rad_s))
        )
        o = self.origin_ned
        rel = (p.pos_ned_m[0] - o[0], p.pos_ned_m[1] - o[1], p.pos_ned_m[2] - o[2])
        return VehicleState(
            frames.ned_to_mission(rel, self.azimuth), frames.ned_to_mission(p.vel_ned_m_s, self.azimuth), euler, rates
        )

    def _force_inputs(
        self, state: VehicleState | None, axial_n: float | None, dt: float
    ) -> tuple[float | None, float | None]:
        """(estimate, load cell as a normal force): the quasi-static balance of the measured attitude and the thrust
        actually produced (SPEC section 5), less its free-flight bias; the cell's axial reading over the cosine of
        the arm's angle to -n."""
        c = self.config
        est = None
        if state is not None and self.thrust_applied_n is not None:
            tv = thrust_vector(state.euler_rad, self.thrust_applied_n)
            est = contact_force_from_thrust(tv, self.normal, c.vehicle.mass_kg, c.vehicle.gravity_m_s2).normal_force_n
            est = self._unbias(est, dt, state)
        load_cell = axial_n
        if load_cell is not None and state is not None:
            # the cell measures along the arm; the joint is held at the hold pose, so until the pitch reaches
            # the hold pitch the arm is off -n by alpha: normal force ~ axial / cos(alpha) (friction neglected)
            theta = state.euler_rad[1]
            delta = self.servo_angle_rad if self.servo_angle_rad is not None else 0.0
            arm = (math.cos(theta + delta), 0.0, -math.sin(theta + delta))
            cos_alpha = -(arm[0] * self.normal[0] + arm[1] * self.normal[1] + arm[2] * self.normal[2])
            load_cell = load_cell / cos_alpha if cos_alpha > 0.5 else None
        return est, load_cell

    def _safety(
        self,
        snap: Snapshot,
        t_s: float,
        state: VehicleState | None,
        phase: Phase,
        est: float | None,
        load_cell: float | None,
        tilt: float,
    ) -> tuple[SafetyVerdict | None, bool]:
        """The supervisor's verdict on what the last cycle commanded and this one sees, and whether the state is
        too old to fly on (the mission then sees no position; an abort without one hands over to the autopilot's
        land after blind_handover_s)."""
        att_age, pos_age = snap.attitude_age, snap.position_age
        rejected = snap.rejected_non_finite
        non_finite = rejected > self._rejected_seen or (
            state is None and snap.attitude is not None and snap.position is not None
        )
        self._rejected_seen = rejected
        lim = self.config.safety
        # a frozen stream is as old as its first repeated sample: not flown on either
        stale = snap.telemetry_frozen_s >= lim.telemetry_frozen_s or any(
            _age(a, "vehicle") >= lim.telemetry_stale_s or _age(a, "wall") >= lim.telemetry_stale_wall_s
            for a in (att_age, pos_age)
        )
        # tracking is judged where it matters: the take-off (from lift-off) and near the target (transits and the
        # return may lag)
        pos_err = None
        out_prev = self._last_output
        if out_prev is not None and phase in TRACKED_PHASES:
            pos_err = math.sqrt(sum(e * e for e in out_prev.position_error_m))
        # the ramp's and the hold's commands cut by the tilt or the thrust limit: since when, without a break
        cut = out_prev is not None and (out_prev.tilt_limited or out_prev.thrust_limited)
        if not (cut and phase in (Phase.RAMP, Phase.HOLD)):
            self._cut_since_s = None
        elif self._cut_since_s is None:
            self._cut_since_s = t_s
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
                # the gap a sample closed counts as its age for the supervisor: a stream back after an outage was
                # stale for that long, seen or not (in a lockstep simulation nothing ages while nothing arrives);
                # the sample itself is current, so the mission may fly on it (`stale` above)
                attitude_age_vehicle_s=max(_age(att_age, "vehicle"), _age(att_age, "gap")),
                attitude_age_wall_s=_age(att_age, "wall"),
                position_age_vehicle_s=max(_age(pos_age, "vehicle"), _age(pos_age, "gap")),
                position_age_wall_s=_age(pos_age, "wall"),
                non_finite=non_finite,
                operator_abort=snap.operator_abort,
                setpoint_gap_s=snap.setpoint_gap_s,
                normal_travel_m=self._normal_travel(state, phase),
                tip_slip_m=self._tip_slip(state, phase, t_s),
                command_cut_s=0.0 if self._cut_since_s is None else t_s - self._cut_since_s,
                telemetry_frozen_s=snap.telemetry_frozen_s,
                position_jump_m=snap.position_step_m,
                telemetry_late_s=snap.telemetry_late_s,
                loop_delay_s=snap.loop_delay_s,
                delay_critical=phase in DELAY_CRITICAL_PHASES,
                wall_s=snap.now_s,
            )
        )
        return verdict, stale

    def _seed_thrust_scale(self, state: VehicleState | None, events: list[tuple[LogLevel, str]]) -> None:
        """At lift-off, the thrust model's scale from the lift-off itself, until the hover calibration measures it.

        The vehicle leaves the ground when its real thrust exceeds its real weight: at the first sample
        LIFTOFF_HEIGHT_M up, climbing at v from rest, it accelerates at about a = v^2 / (2 h), so its real thrust is
        m_real (g + a) while the motors make the lagged command T (newtons of the configured model). The hover
        calibration's scale (weight_configured / nominal thrust at hover, SPEC section 5) is then m_configured (g + a)
        / T. Without it, a vehicle far off its model (heavier, weaker: +18 % mass and -15 % thrust need 1.39 times the
        configured thrust) climbed on the configured model and lagged its reference by 0.5 m (a position_error
        abort). Seen on rehearsals: this seed within 3 % of the hover calibration's scale from 0.71 to 1.46.
        Outside the calibration's plausible range it is not used (said), and the climb flies the configured model."""
        applied = self.thrust_applied_n
        if state is None or applied is None or applied <= 0.0:
            return
        v_up = max(0.0, state.vel_m_s[2])
        a_up = v_up * v_up / (2.0 * LIFTOFF_HEIGHT_M)
        seed = self.config.vehicle.mass_kg * (GRAVITY_M_S2 + a_up) / applied
        p = self.config.hover_calibration
        if not (math.isfinite(seed) and p.scale_min <= seed <= p.scale_max):
            events.append(
                (
                    LogLevel.WARNING,
                    f"lift-off: thrust scale {seed:.3f} implausible (outside {p.scale_min:g}..{p.scale_max:g}): "
                    "climbing on the configured thrust model",
                )
            )
            return
        self.thrust_model = self.thrust_model.with_scale(seed)
        events.append(
            (
                LogLevel.INFO,
                f"lift-off: thrust scale {seed:.4f} until the hover calibration (motors {applied:.2f} N, "
                f"climbing {v_up:.3f} m/s)",
            )
        )

    def _follow_autopilot_throttle(self, snap: Snapshot) -> None:
        """Waiting for the operator's hand-over: the thrust model's scale from the throttle the autopilot hovers on,
        so the hand-over is bumpless (the first setpoint asks for the thrust the vehicle already makes, and PX4's
        setpoint stream before OFFBOARD mirrors the autopilot's throttle); the take-off flow's lift-off seeds the
        scale instead (`_seed_thrust_scale`), the hover calibration measures it after either.

        The vehicle the pilot flies hovers: its real thrust is its real weight, made by the autopilot's throttle u
        (ATTITUDE_TARGET.thrust, before the angle boost, as the companion's own throttle). The calibration's scale
        (weight_configured / nominal thrust at hover, SPEC section 5) is then W / T_model(u). Without it, a vehicle
        far off its model got the configured model's hover thrust at the first setpoint: +16 % mass with -13 %
        thrust (PX4, a 16 deg slope) sank into the target within a second of the hand-over (a crash in a
        campaign). Only a fresh throttle, and a scale inside the calibration's plausible range, is followed: without
        one (none, stale, NaN, 0 on the ground) or with an implausible one the configured model is back at once, so
        an old or forged value is never what the hand-over flies on."""
        u = snap.autopilot_throttle
        self._engage_throttle, self._engage_refused = None, None
        scale = 1.0  # the configured model
        if u is not None and math.isfinite(u) and 0.0 < u <= 1.0:
            nominal_n = self.thrust_model.nominal_thrust_n(u)
            seed = self.config.vehicle.weight_n / nominal_n if nominal_n > 0.0 else math.inf
            p = self.config.hover_calibration
            if math.isfinite(seed) and p.scale_min <= seed <= p.scale_max:
                scale, self._engage_throttle = seed, u
            else:
                self._engage_refused = f"thrust scale {seed:.3f} from the autopilot's throttle {u:.4f}"
        if scale != self.thrust_model.scale:
            self.thrust_model = self.thrust_model.with_scale(scale)

    def _tell_engage_seed(self, events: list[tuple[LogLevel, str]]) -> None:
        """At the hand-over: what the thrust model flies on until the hover calibration."""
        p = self.config.hover_calibration
        if self._engage_throttle is not None:
            events.append(
                (
                    LogLevel.INFO,
                    f"engage: thrust scale {self.thrust_model.scale:.4f} until the hover calibration (the autopilot "
                    f"hovered on throttle {self._engage_throttle:.4f})",
                )
            )
        elif self._engage_refused is not None:
            events.append(
                (
                    LogLevel.WARNING,
                    f"engage: {self._engage_refused} implausible (outside {p.scale_min:g}..{p.scale_max:g}): flying "
                    "the configured thrust model until the hover calibration",
                )
            )
        else:
            events.append(
                (
                    LogLevel.WARNING,
                    "engage: the autopilot reported no throttle (ATTITUDE_TARGET): flying the configured thrust model "
                    "until the hover calibration",
                )
            )

    def _motor_lag(self, target_n: float, dt: float) -> None:
        """The thrust the motors produce: the command through their first-order lag (0 while disarmed)."""
        tau = self.config.vehicle.motor_time_constant_s
        if self.thrust_applied_n is None or tau <= 0.0:
            self.thrust_applied_n = target_n
        else:
            self.thrust_applied_n += (target_n - self.thrust_applied_n) * min(1.0, dt / tau)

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
            # in free flight T - m g e3 = m a, so the estimate reads -m (a . n) besides its bias: the reference's
            # acceleration (what the loop flies) is added back, or the approach's speed-up along -n is learnt as a
            # bias and pressed as a force error (seen: +0.16 N through the hold at 0.25 m/s, 0.03 N with this)
            sample = est_n
            ref = self._last_reference
            if ref is not None:
                n, a = self.normal, ref.acc_m_s2
                sample += self.config.vehicle.mass_kg * (a[0] * n[0] + a[1] * n[1] + a[2] * n[2])
            self.free_bias_n += (sample - self.free_bias_n) * min(1.0, dt_s / FREE_BIAS_TIME_CONSTANT_S)
        elif ph in CONTACT_PHASES:
            self._contact_seen = True
        return est_n - self.free_bias_n

    def _fuse(
        self, t_s: float, dt: float, est: float | None, load_cell: float | None, events: list[tuple[LogLevel, str]]
    ) -> float | None:
        """Contact force to fly on. Without a load cell: the thrust-and-attitude estimate. With one: tared off
        contact (mean reading at standoff), then a complementary filter: the estimate for what is fast (it sees
        the thrust as it is commanded, without the attitude loop's lag a direct load-cell loop would carry),
        the cell for what is slow (the estimate's scale error from a mass error, SPEC section 5)."""
        if load_cell is None:
            return est
        lcc = self.config.load_cell
        phase = self.mission.phase
        if phase in (Phase.GOTO_STANDOFF, Phase.APPROACH) and self.tare_n is None:
            # off contact at standoff: the cell should read 0 (the arm's own weight is part of the tare)
            since = self.mission.phase_since_s
            if since is not None and t_s - since >= TARE_SETTLE_S:
                self._tare_samples.append(load_cell)
                if len(self._tare_samples) * dt >= lcc.tare_s > 0.0:
                    self.tare_n = sum(self._tare_samples) / len(self._tare_samples)
                    events.append((LogLevel.INFO, f"load cell tared: {self.tare_n:+.3f} N at standoff"))
        cell = load_cell - (self.tare_n or 0.0)
        if est is None:
            return cell
        # A mass error (after the hover calibration has put it into the thrust scale) makes the estimate off by
        # a factor, real = est * m_true / m_configured (SPEC section 5): so the correction is a ratio, learned
        # while pushing hard enough for the ratio to mean something, and constant through the ramp.
        if phase in CONTACT_PHASES and est >= max(2.0, 0.2 * self.config.mission.force_n) and cell > 0.0:
            k = min(1.0, dt / lcc.fusion_time_constant_s)
            ratio = min(2.0, max(0.5, cell / est))
            self.cell_ratio += (ratio - self.cell_ratio) * k
        return est * self.cell_ratio

    def _normal_travel(self, state: VehicleState | None, phase: Phase) -> float | None:
        """In contact: how far the centre is past its contact reference along -n (m; > 0 = into the surface)."""
        ref = self._last_reference
        if state is None or ref is None or not ref.in_contact or phase not in CONTACT_PHASES:
            return None
        n = self.normal
        return -sum((state.pos_m[i] - ref.pos_m[i]) * n[i] for i in range(3))

    def _tip_slip(self, state: VehicleState | None, phase: Phase, t_s: float) -> float | None:
        """In the ramp and the hold: how far the tip moved along the surface (m) over the last
        `safety.tip_slip_window_s`, the tip where the measured attitude and the commanded joint put it."""
        track = self._tip_track
        if state is None or phase not in (Phase.RAMP, Phase.HOLD) or self.servo_angle_rad is None:
            track.clear()
            return None
        r = frames.rotation_from_euler(state.euler_rad)
        b = self.geometry.tip_body(self.servo_angle_rad)
        p, n = state.pos_m, self.normal
        tip = [p[i] + r[i][0] * b[0] + r[i][1] * b[1] + r[i][2] * b[2] for i in range(3)]
        along_n = tip[0] * n[0] + tip[1] * n[1] + tip[2] * n[2]
        here = (tip[0] - along_n * n[0], tip[1] - along_n * n[1], tip[2] - along_n * n[2])  # on the surface's plane
        track.append((t_s, here))
        window = self.config.safety.tip_slip_window_s
        while track[0][0] < t_s - window - TIME_EPS_S:
            track.popleft()
        first = track[0][1]
        return math.dist(first, here)

    def _scene(
        self, state: VehicleState, pos_ned_m: Sequence[float], force_ref_n: float, force_n: float | None
    ) -> dict[str, Any]:
        """The 3D view's scene (target plane, arm, commanded and measured force): the tip where the measured pitch
        and the joint put it (Geometry.tip_offset), in NED."""
        c = self.config
        joint = self.servo_angle_rad if self.servo_angle_rad is not None else 0.0
        off = frames.mission_to_ned(self.geometry.tip_offset(joint, state.euler_rad[1]), self.azimuth)
        tip = (pos_ned_m[0] + off[0], pos_ned_m[1] + off[1], pos_ned_m[2] + off[2])
        return {
            "target_point_ned_m": c.target.point_ned_m,
            "normal_ned": c.target.normal_ned,
            "tip_ned_m": tip,
            "arm_root_ned_m": pos_ned_m,
            "force_cmd_n": force_ref_n,
            "force_measured_n": force_n,
        }


def output_record(o: FlightOutput) -> dict[str, Any]:
    """The flight controller's output as CONTROL_CYCLE fields."""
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


def reference_record(t_s: float, r: FlightReference) -> dict[str, Any]:
    """The mission's reference as a PLANNER_SETPOINT record."""
    return {
        "t_vehicle_s": t_s,
        "pos_m": r.pos_m,
        "vel_m_s": r.vel_m_s,
        "acc_m_s2": r.acc_m_s2,
        "in_contact": r.in_contact,
        "force_n": r.force_n,
        "force_rate_n_s": r.force_rate_n_s,
    }

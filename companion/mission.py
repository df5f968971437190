"""The contact task as a pure state machine (CONVENTIONS.md: PX4's Takeoff state machine is the model).

    WAIT_LINK -> PREFLIGHT -> ARM (rehearsal: arm + attitude mode) -> TAKEOFF -> CALIBRATE -> GOTO_STANDOFF
    -> APPROACH -> CONTACT -> RAMP -> HOLD -> RELEASE -> RETRACT -> HOVER -> RETURN -> LAND -> DONE
    any airborne phase -> ABORT (release the force, stow the arm, back off along the normal, hover) -> RETURN
    -> LAND -> DONE (RETURN flies level, at the current height, back above the take-off point: the ground below
    a slope or beside a wall is no place to land)
    any phase before take-off -> FAILED (nothing flown)
    any flying phase, the autopilot out of the attitude mode or disarmed -> PILOT -> DONE (handed over)
    the link silent for `link_lost_exit_s` after it was up -> LINK_LOST (the autopilot's failsafe has it)

Without `takeoff` (an operator flies the vehicle up and engages), ARM waits for the vehicle to be armed, airborne
and in the attitude mode instead of asking for it. `Mission.step` is handed the time (vehicle time, s) and the
measurements, and returns the phase, the loop's reference, whether the companion owns the vehicle (`stream`:
send setpoints) and at most one action for the app to carry out (arm, land); it touches no clock, bus or file.

Who owns the vehicle (the rule every phase follows):
- The companion sends setpoints only while it owns the vehicle: from the moment it asks the autopilot for the
  attitude mode itself (take-off flow: ARM, on the ground), or from a hand-over it saw happen after it started
  (operator flow: the pilot switches an armed, airborne vehicle into GUIDED_NOGPS / OFFBOARD).
- A mode change is never a reason to cut thrust. When the autopilot leaves the attitude mode (a pilot, the
  autopilot's own failsafe, a ground station's command) or disarms while the companion flies, the autopilot or
  the pilot owns the vehicle: the mission enters PILOT: no reference, no setpoints, the arm held where it is,
  and it ends (DONE) once the vehicle is landed and disarmed, or after `pilot_wait_s`. It never re-takes the
  vehicle. After a completed task (operator flow, hovering at the end) that hand-back is the normal end.
- A companion that starts and finds the vehicle already armed (restarted after a crash in the air) takes
  nothing over: in the operator flow it waits for a fresh hand-over (the attitude mode left and entered again
  while it watches) or for landing; in the take-off flow it goes to PILOT and ends once the vehicle is down.

Every wait is bounded on wall time as well as on vehicle time (`MissionInputs.wall_s`): vehicle time stops with
the link, and a wait that runs on it alone would never end. A wall-time bound fires at `WALL_TIMEOUT_FACTOR`
times the vehicle-time one, so a simulation running slower than real time does not trip it.

Positions are in the mission frame (SPEC section 1): origin at the contact point, x towards the target, z up;
`normal` is the target's outward unit normal.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Callable

from companion.control.equilibrium import equilibrium
from companion.control.flight import FlightReference
from companion.control.frames import Vec3
from companion.control.params import param, validate
from companion.control.planner import smoothstep5

# abort causes (the supervisor's AbortCause values) after which the force is dropped at once, not released (see
# Mission._start_abort)
CONTACT_LOST_CAUSE, POSITION_JUMP_CAUSE = "contact_lost", "position_jump"
FORCE_LIMIT_CAUSE, TILT_LIMIT_CAUSE, TELEMETRY_STALE_CAUSE = "force_limit", "tilt_limit", "telemetry_stale"
TELEMETRY_LATE_CAUSE, LOOP_DELAY_CAUSE = "telemetry_late", "loop_delay"
DROP_FORCE_CAUSES = (
    CONTACT_LOST_CAUSE, POSITION_JUMP_CAUSE, FORCE_LIMIT_CAUSE, TILT_LIMIT_CAUSE, TELEMETRY_STALE_CAUSE,
    TELEMETRY_LATE_CAUSE, LOOP_DELAY_CAUSE,
)  # fmt: skip

ABORT_STOW_CLEAR_FRACTION = 0.5  # an abort stows the arm once the tip is this share of abort_backoff_m off the surface
# a wait's wall-time bound is this many times its vehicle-time bound (a lockstep simulation may run slower than
# real time; the wall bound exists for when vehicle time stops, not to race it)
WALL_TIMEOUT_FACTOR = 2.0
LIFTOFF_HEIGHT_M = 0.03  # above the take-off point: off the ground (well above the position noise)
TIME_EPS_S = 1e-9  # a phase's duration counts as elapsed this close to it (Mission._lasted)
NOTICE_PERIOD_S = 10.0  # a wait says what it waits for this often
HANDOVER_NOTICE_PERIOD_S = 60.0  # the operator flow's wait for the pilot's hand-over may last hours: less often


class Phase(enum.Enum):
    WAIT_LINK = "wait_link"
    PREFLIGHT = "preflight"
    ARM = "arm"
    TAKEOFF = "takeoff"
    CALIBRATE = "calibrate"
    GOTO_STANDOFF = "goto_standoff"
    APPROACH = "approach"
    CONTACT = "contact"
    RAMP = "ramp"
    HOLD = "hold"
    RELEASE = "release"
    RETRACT = "retract"
    HOVER = "hover"
    RETURN = "return"
    LAND = "land"
    DONE = "done"
    ABORT = "abort"
    FAILED = "failed"
    PILOT = "pilot"  # the autopilot / pilot owns the vehicle: the companion sends nothing, waits for the landing
    LINK_LOST = "link_lost"  # no frame from the autopilot for link_lost_exit_s: its own failsafe has the vehicle


# Phases in which the loop is force-controlled along the normal.
CONTACT_PHASES = frozenset({Phase.CONTACT, Phase.RAMP, Phase.HOLD, Phase.RELEASE})
# Phases that lead into or hold a contact: the loop's round trip must be measured there, and within its limit
# (safety.loop_delay_max_s): a loop too slow for the force loop pushes the tip off the target
DELAY_CRITICAL_PHASES = frozenset({Phase.APPROACH, Phase.CONTACT, Phase.RAMP, Phase.HOLD})
# Phases in which the companion flies the vehicle (sends attitude targets it means).
FLYING_PHASES = frozenset(
    {
        Phase.TAKEOFF,
        Phase.CALIBRATE,
        Phase.GOTO_STANDOFF,
        Phase.APPROACH,
        Phase.RETRACT,
        Phase.HOVER,
        Phase.RETURN,
        Phase.ABORT,
        *CONTACT_PHASES,
    }
)


# Phases in which the program is over.
END_PHASES = frozenset({Phase.DONE, Phase.FAILED, Phase.LINK_LOST})


class Action(enum.Enum):
    ARM = "arm"  # enter the autopilot's attitude mode and arm
    LAND = "land"  # hand the vehicle to the autopilot's land mode


@dataclasses.dataclass(frozen=True, slots=True)
class MissionParams:
    """The contact task (units in the names)."""

    force_n: float = param(10.0, unit="N", min=0.0, min_exclusive=True, max=60.0, doc="force to form and hold")
    ramp_s: float = param(5.0, unit="s", min=0.1, max=120.0, doc="ramp from the preload up to force_n")
    hold_s: float = param(5.0, unit="s", min=0.0, max=600.0, doc="hold at force_n")
    release_s: float = param(3.0, unit="s", min=0.1, max=120.0, doc="ramp back down to the preload")
    preload_n: float = param(1.0, unit="N", min=0.2, max=5.0, doc="force held between contact and ramp")
    contact_force_n: float = param(0.8, unit="N", min=0.1, max=5.0, doc="estimated force that means contact")
    contact_confirm_s: float = param(
        0.2, unit="s", min=0.0, max=1.0, doc="force read and the vehicle still along n this long = contact detected"
    )
    contact_still_m_s: float = param(
        0.025,
        unit="m/s",
        min=0.005,
        max=0.2,
        doc="speed along n below which the vehicle counts as still on the target (contact, and before the ramp)",
    )
    contact_settle_s: float = param(1.0, unit="s", min=0.0, max=10.0, doc="preload held before the ramp")
    contact_settle_timeout_s: float = param(
        4.0,
        unit="s",
        min=0.5,
        max=60.0,
        doc="the preload not still (bouncing on the target) this long past contact_settle_s: abort",
    )
    contact_window_m: float = param(
        0.1,
        unit="m",
        min=0.01,
        max=1.0,
        doc="a contact force counts only with the tip within this distance of the configured surface (along n)",
    )
    standoff_m: float = param(0.3, unit="m", min=0.05, max=3.0, doc="tip distance from the surface at standoff")
    # Faster touches bounce harder: into the rehearsal's 5 kN/m target a first touch at 0.1 m/s peaks at 4-7 N, at
    # 0.25 m/s at 12-15 N (still held: 0.13-0.18 N largest hold error at 50-250 Hz on both flavours), at 0.5 m/s
    # at 28 N, and the tip slipped and lost contact in the ramp
    approach_speed_m_s: float = param(0.1, unit="m/s", min=0.01, max=0.25, doc="peak speed along -n towards contact")
    approach_overshoot_m: float = param(
        0.1,
        unit="m",
        min=0.0,
        max=0.5,
        doc="the approach reference goes this far past the surface; no contact "
        "by then means the target is not where configured (abort)",
    )
    transit_speed_m_s: float = param(0.6, unit="m/s", min=0.05, max=3.0, doc="peak speed of take-off and transits")
    arrive_tolerance_m: float = param(0.08, unit="m", min=0.01, max=1.0, doc="position error that counts as there")
    arrive_speed_m_s: float = param(0.1, unit="m/s", min=0.01, max=1.0, doc="speed that counts as stopped")
    settle_s: float = param(1.0, unit="s", min=0.0, max=30.0, doc="held at a waypoint before moving on")
    arrive_timeout_s: float = param(15.0, unit="s", min=1.0, max=300.0, doc="past the reference's end: abort")
    calibrate_timeout_s: float = param(10.0, unit="s", min=1.0, max=120.0, doc="no hover calibration by then")
    hover_after_s: float = param(2.0, unit="s", min=0.0, max=600.0, doc="hover at standoff after retracting")
    takeoff: bool = True  # the companion arms and takes off (rehearsal); False: an operator does
    land_after: bool = True  # land at the end (else hover until stopped)
    liftoff_timeout_s: float = param(
        10.0, unit="s", min=2.0, max=60.0, doc="take-off: not off the ground by then: hand over to the autopilot's land"
    )
    takeoff_height_m: float = param(
        0.0, unit="m", min=-5.0, max=20.0, doc="climb to the standoff height plus this before the transit"
    )
    stow_joint_rad: float = param(
        0.0, unit="rad", min=-math.pi / 2.0, max=math.pi / 2.0, doc="joint angle for take-off, landing and aborts"
    )
    abort_backoff_m: float = param(0.5, unit="m", min=0.0, max=5.0, doc="abort: back off this far along n")
    abort_release_s: float = param(
        1.5,
        unit="s",
        min=0.05,
        max=5.0,
        doc="abort: force to 0 over this (10 N over 1.5 s is about the fastest release the attitude loop follows; "
        "see companion/feasibility.py)",
    )
    land_timeout_s: float = param(30.0, unit="s", min=5.0, max=600.0, doc="not disarmed after landing by then: fail")
    land_retry_s: float = param(
        3.0,
        unit="s",
        min=0.5,
        max=60.0,
        doc="in the land phase, the autopilot still in the attitude mode this long after the land request (vehicle "
        "or wall time): ask again (a request lost on the link, or refused, would leave the vehicle hovering)",
    )
    link_timeout_s: float = param(30.0, unit="s", min=1.0, max=600.0, doc="no autopilot heartbeat by then: fail")
    preflight_timeout_s: float = param(
        60.0, unit="s", min=5.0, max=600.0, doc="preflight checks and a position not there by then: fail"
    )
    arm_timeout_s: float = param(
        60.0, unit="s", min=5.0, max=600.0, doc="take-off flow: not armed in the attitude mode by then: fail"
    )
    abort_timeout_s: float = param(
        40.0, unit="s", min=5.0, max=600.0, doc="abort not on its way home by then: hand over to the autopilot's land"
    )
    blind_handover_s: float = param(
        1.0,
        unit="s",
        min=0.1,
        max=10.0,
        doc="aborting without a valid position this long: hand over to the autopilot's land (it has its own sensors)",
    )
    pilot_wait_s: float = param(
        120.0, unit="s", min=1.0, max=3600.0, doc="after a hand-over: end when landed and disarmed, or after this"
    )
    link_lost_exit_s: float = param(
        10.0,
        unit="s",
        min=1.0,
        max=600.0,
        doc="no frame from the autopilot for this long (wall time) once the link was up: end (its failsafe flies)",
    )

    def __post_init__(self) -> None:
        validate(self)
        for name in ("takeoff", "land_after"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"MissionParams.{name} = {getattr(self, name)!r} must be true or false")
        if self.preload_n >= self.force_n:
            raise ValueError(f"MissionParams.preload_n = {self.preload_n} N must be below force_n = {self.force_n} N")
        if self.contact_force_n > self.preload_n:
            raise ValueError(
                f"MissionParams.contact_force_n = {self.contact_force_n} N must not exceed preload_n = "
                f"{self.preload_n} N"
            )


@dataclasses.dataclass(frozen=True, slots=True)
class Geometry:
    """Where the target is and the arm that reaches it, mission frame."""

    normal: Vec3  # outward unit normal of the target
    arm_length_m: float
    arm_base_offset_m: float
    weight_n: float  # configured m g

    def thrust_axis(self, force_n: float) -> Vec3:
        """Unit direction of the equilibrium thrust m g e3 - f n (SPEC section 3)."""
        return equilibrium(force_n, self.normal, self.weight_n).axis

    def pitch(self, force_n: float) -> float:
        """Pitch of the equilibrium pushing `force_n` (positive tilts the thrust towards +x)."""
        return equilibrium(force_n, self.normal, self.weight_n).pitch_rad

    def arm_joint_rad(self, force_n: float) -> float:
        """Joint angle that puts the arm along -n at the equilibrium pitch for `force_n` (SPEC section 3)."""
        return equilibrium(force_n, self.normal, self.weight_n).arm_joint_rad

    def tip_body(self, joint_rad: float) -> Vec3:
        """Tip minus centre in body axes (FLU) for a joint angle: (l cos delta, 0, -d - l sin delta)."""
        arm_l, d = self.arm_length_m, self.arm_base_offset_m
        return (arm_l * math.cos(joint_rad), 0.0, -d - arm_l * math.sin(joint_rad))

    def tip_offset(self, joint_rad: float, pitch_rad: float) -> Vec3:
        """Tip minus centre, mission frame, for a joint angle and a pitch (roll and yaw 0): `tip_body` rotated by
        the pitch about y."""
        bx, _, bz = self.tip_body(joint_rad)
        c, s = math.cos(pitch_rad), math.sin(pitch_rad)
        # R_y(theta) with theta > 0 tilting +z_B towards +x: x' = c x + s z, z' = -s x + c z
        return (c * bx + s * bz, 0.0, -s * bx + c * bz)

    def centre_for_tip(self, tip_m: Vec3, joint_rad: float, force_n: float) -> Vec3:
        """Vehicle centre with the tip at `tip_m`, the joint at `joint_rad` and the pitch of `force_n`."""
        o = self.tip_offset(joint_rad, self.pitch(force_n))
        return (tip_m[0] - o[0], tip_m[1] - o[1], tip_m[2] - o[2])

    def tip_for_centre(self, centre_m: Vec3, joint_rad: float, force_n: float) -> Vec3:
        o = self.tip_offset(joint_rad, self.pitch(force_n))
        return (centre_m[0] + o[0], centre_m[1] + o[1], centre_m[2] + o[2])


@dataclasses.dataclass(frozen=True, slots=True)
class MissionInputs:
    t_s: float  # vehicle time
    link_up: bool
    preflight_ok: bool | None  # None = still checking
    armed: bool
    attitude_mode: bool
    pos_m: Vec3 | None  # None = no valid position
    vel_m_s: Vec3 | None
    force_n: float | None  # fused normal-force estimate (None = none)
    hover_calibrated: bool
    abort: str | None = None  # the supervisor's (or operator's) cause, if any
    failure: str | None = None  # a refused step (preflight, arming) the app ran into
    airborne: bool = True  # the autopilot's landed state (operator flow: wait for airborne)
    wall_s: float | None = None  # a monotonic wall clock (s): every wait is bounded on it too; None = vehicle only
    link_silent_s: float = 0.0  # wall time since the last frame from the autopilot (0 while it talks)
    # measured normal force per commanded newton (the load cell's ratio, FlightController.step's force_scale;
    # 1 = none): the contact centre takes the pitch of the force the loop will command (see _contact)
    force_scale: float = 1.0


@dataclasses.dataclass(frozen=True, slots=True)
class MissionOutput:
    phase: Phase
    reference: FlightReference | None  # None: no closed-loop control this cycle (idle setpoints)
    arm_joint_rad: float  # joint angle to command (stowed, or the contact pose)
    action: Action | None
    force_ref_n: float  # the profile's force (0 out of contact)
    message: str | None  # why the phase changed, on the cycle it changed (or a notice to log once)
    stream: bool = False  # the companion owns the vehicle: send this cycle's setpoint (see the module docstring)
    # take-off, still on the ground: seconds since the take-off began (the app ramps the thrust up open loop, no
    # closed-loop reference yet: the climb starts at lift-off, so nothing winds up while the motors spool up)
    liftoff_s: float | None = None


@dataclasses.dataclass(frozen=True, slots=True)
class Segment:
    """A straight line from `start_m` to `end_m` with a quintic time law peaking at `peak_speed_m_s`."""

    t0_s: float
    start_m: Vec3
    end_m: Vec3
    duration_s: float

    @staticmethod
    def between(t0_s: float, start_m: Vec3, end_m: Vec3, peak_speed_m_s: float) -> Segment:
        dist = math.dist(start_m, end_m)
        # the quintic's peak speed is 1.875 times the mean
        return Segment(t0_s, start_m, end_m, max(1.875 * dist / peak_speed_m_s, 0.2))

    @property
    def end_s(self) -> float:
        return self.t0_s + self.duration_s

    def sample(self, t_s: float) -> tuple[Vec3, Vec3, Vec3]:
        s, ds, dds = smoothstep5((t_s - self.t0_s) / self.duration_s)
        d = self.duration_s
        a, b = self.start_m, self.end_m
        delta = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
        pos = (a[0] + s * delta[0], a[1] + s * delta[1], a[2] + s * delta[2])
        vel = tuple(ds / d * c for c in delta)
        acc = tuple(dds / (d * d) * c for c in delta)
        return pos, vel, acc  # type: ignore[return-value]


_ZERO: Vec3 = (0.0, 0.0, 0.0)


class Mission:
    """The contact task. One `step()` per control cycle."""

    def __init__(self, params: MissionParams, geometry: Geometry) -> None:
        self.params, self.geometry = params, geometry
        # The joint is set once, before the approach, to the angle that puts the arm along -n at the target
        # force's pitch (SPEC section 3), and it does not move while the tip is on the target: with the tip
        # pinned by friction, every step of the servo (1 us of PWM is ~1.6 mm at the tip) would drag the tip
        # through the contact's stick spring and shake the force.
        self._pose = geometry.arm_joint_rad(params.force_n)
        self._stow = params.stow_joint_rad
        self.phase = Phase.WAIT_LINK
        self.phase_since_s: float | None = None
        self._phase_since_wall_s: float | None = None
        self._wall_s: float | None = None
        self._segment: Segment | None = None
        self._hold_m: Vec3 | None = None  # where the vehicle holds (operator flow: where it was engaged)
        self._tip_m: Vec3 | None = None  # where the tip touched the target
        self._home_m: Vec3 | None = None  # where the flight started (taken off or engaged): landing goes there
        self._contact_since_s: float | None = None
        self._still_since_s: float | None = None  # still along n since (contact, before the ramp)
        self._settled_since_s: float | None = None
        self._force_at_phase_n = 0.0
        self._force_ref_n = 0.0
        self._action_sent = False
        self._scale = 1.0  # measured force per commanded newton, from the inputs
        self.abort_cause: str | None = None
        self.failure: str | None = None
        self.completed = False  # the task (contact, hold, release, retract) was flown to its end
        self.handed_over: str | None = None  # why the companion stopped flying (PILOT): a mode change, disarm
        self._outside_seen = False  # saw the vehicle disarmed or out of the attitude mode since the start
        self._passive_noted = False
        self._blind_since_s: float | None = None
        self._link_was_up = False
        self._notices = 0
        self._land_requests = 0
        self._far_force_noted = False
        self._touched_s: float | None = None  # first force on the surface in the approach (still or not)
        self._lifted = False
        self._top_m: Vec3 | None = None
        self._t_s: float | None = None

    # ---- helpers -------------------------------------------------------------------------------------

    def _enter(self, phase: Phase, t_s: float) -> None:
        self.phase, self.phase_since_s = phase, t_s
        self._phase_since_wall_s = self._wall_s
        self._settled_since_s = None
        self._action_sent = False
        self._notices = 0
        self._land_requests = 0  # land requests re-sent in this phase (`_on_land`)

    def _elapsed(self, t_s: float) -> float:
        return 0.0 if self.phase_since_s is None else t_s - self.phase_since_s

    def _lasted(self, t_s: float, duration_s: float) -> bool:
        """The phase has lasted `duration_s` (within TIME_EPS_S: a cycle's time k * dt rounds either way, and a
        phase entered on another cycle of the same grid must not end one cycle later for it)."""
        return self._elapsed(t_s) >= duration_s - TIME_EPS_S

    def _waiting(self, t_s: float, what: str, period_s: float = NOTICE_PERIOD_S) -> str | None:
        """Once per `period_s` in the phase (vehicle or wall time, whichever ran further): the notice saying what it
        waits for."""
        w0, w = self._phase_since_wall_s, self._wall_s
        waited = max(self._elapsed(t_s), w - w0 if w0 is not None and w is not None else 0.0)
        k = int(waited // period_s)
        if k <= self._notices:
            return None
        self._notices = k
        return f"waiting {waited:.0f} s for {what}"

    def _waited(self, t_s: float, limit_s: float) -> bool:
        """The phase has lasted longer than `limit_s` of vehicle time, or WALL_TIMEOUT_FACTOR times that of wall
        time (vehicle time stops with the link: a wait on it alone could last for ever)."""
        if self._elapsed(t_s) > limit_s:
            return True
        w0, w = self._phase_since_wall_s, self._wall_s
        return w0 is not None and w is not None and w - w0 > WALL_TIMEOUT_FACTOR * limit_s

    def _free(self, pos: Vec3, vel: Vec3 = _ZERO, acc: Vec3 = _ZERO) -> FlightReference:
        return FlightReference(pos, vel, acc, self.geometry.normal)

    def _contact(self, force_n: float, force_rate_n_s: float = 0.0) -> FlightReference:
        # The tip stays where it touched and the joint stays at the contact pose; the centre swings about the
        # tip with the pitch the force needs, so the tangent loop does not fight that pitch (friction would
        # hold the tip and the loop wind up). With a measured force scale (the load cell's: a mass error) the
        # loop commands profile / scale, whose pitch differs: a heavier vehicle than configured (scale > 1)
        # leans less, and a centre on the profile's pitch would have the tangent loop hold the body against it
        # while friction carries the difference (seen: the force trim and that hold trading off, 0.5 N of slow
        # swing). A lighter one (scale < 1) would have to lean further, on a slope pushed from above to where
        # the collective is least and the autopilot's attitude authority with it (seen: the pitch runs away past
        # 40 deg and the tip slips), so it keeps the profile's pitch and friction carries the difference.
        # (For a target at 0-90 deg the pitch grows with the force, so the smaller lean is the smaller force.)
        assert self._tip_m is not None  # set on entering CONTACT; an internal invariant, not input validation
        pos = self.geometry.centre_for_tip(self._tip_m, self._pose, min(force_n, force_n / self._scale))
        return FlightReference(pos, _ZERO, _ZERO, self.geometry.normal, True, force_n, force_rate_n_s)

    def tip_gap_m(self, centre_m: Vec3, force_n: float = 0.0) -> float:
        """How far the tip is from the configured surface along its normal (m; <= 0 at or past it)."""
        tip, n = self.geometry.tip_for_centre(centre_m, self._pose, force_n), self.geometry.normal
        return tip[0] * n[0] + tip[1] * n[1] + tip[2] * n[2]

    def _still(self, inp: MissionInputs) -> bool:
        """The vehicle is still along the target's normal (|v . n| <= contact_still_m_s). The force estimate is a
        quasi-static balance of thrust and attitude: off the surface mid-bounce it reads the loop's push (seen:
        0.8 N for 50 ms with the tip in the air), so a contact needs the one independent sign of the surface as
        well: the vehicle has stopped while the approach reference moves on."""
        v = inp.vel_m_s
        if v is None:
            return False
        n = self.geometry.normal
        return abs(v[0] * n[0] + v[1] * n[1] + v[2] * n[2]) <= self.params.contact_still_m_s

    @property
    def standoff_m(self) -> Vec3:
        """The vehicle's centre at the standoff point (mission frame): the tip `standoff_m` off the surface."""
        return self._standoff()

    @property
    def waiting_for_pilot(self) -> bool:
        """Hovering for the pilot to take the vehicle back (the operator flow without `land_after`): at standoff
        after the task, or in an abort once the force is released and the back-off flown."""
        p = self.params
        if p.land_after or self._t_s is None:
            return False
        if self.phase == Phase.HOVER:
            return self.completed
        seg = self._segment
        if self.phase != Phase.ABORT or seg is None or self._force_ref_n != 0.0:
            return False
        return self._t_s >= max(seg.end_s, self.phase_since_s or 0.0) + p.abort_release_s

    def _standoff(self) -> Vec3:
        n, s = self.geometry.normal, self.params.standoff_m
        return self.geometry.centre_for_tip((s * n[0], s * n[1], s * n[2]), self._pose, 0.0)

    def _arrived(self, inp: MissionInputs, target: Vec3) -> bool:
        """True once the vehicle has been within tolerance and slow for `settle_s`."""
        p = self.params
        pos, vel = inp.pos_m, inp.vel_m_s
        if pos is None or vel is None:
            self._settled_since_s = None
            return False
        close = math.dist(pos, target) <= p.arrive_tolerance_m and math.hypot(*vel) <= p.arrive_speed_m_s
        if not close:
            self._settled_since_s = None
            return False
        if self._settled_since_s is None:
            self._settled_since_s = inp.t_s
        return inp.t_s - self._settled_since_s >= p.settle_s

    def _move(self, inp: MissionInputs, end_m: Vec3, speed_m_s: float) -> None:
        start = inp.pos_m if inp.pos_m is not None else end_m
        self._segment = Segment.between(inp.t_s, start, end_m, speed_m_s)

    def _follow(self, t_s: float) -> FlightReference:
        assert self._segment is not None  # every phase that follows a segment sets one on entry
        return self._free(*self._segment.sample(t_s))

    def _overdue(self, t_s: float) -> bool:
        return self._segment is not None and t_s > self._segment.end_s + self.params.arrive_timeout_s

    def _out(self, ref: FlightReference | None, arm: float, action: Action | None, msg: str | None) -> MissionOutput:
        ph = self.phase
        # owned: flying, or in the take-off flow from the moment the companion asked for the attitude mode itself
        # (PX4 needs the stream before OFFBOARD; on the ground, disarmed, it holds level with zero thrust)
        stream = ph in FLYING_PHASES or (ph == Phase.ARM and self.params.takeoff and self._action_sent)
        # vehicle time: the ramp is physics (the motors' spool-up runs on the autopilot's clock)
        liftoff = (
            self._elapsed(self._t_s) if ph == Phase.TAKEOFF and not self._lifted and self._t_s is not None else None
        )
        return MissionOutput(ph, ref, arm, action, self._force_ref_n, msg, stream, liftoff)

    def _hand_over(self, inp: MissionInputs, why: str) -> MissionOutput:
        """The autopilot or the pilot owns the vehicle now: stop flying it (PILOT)."""
        before = self.phase
        self.handed_over = f"{why} ({before.value})"
        if not self.completed and self.abort_cause is None:
            self.abort_cause = f"handed over: {self.handed_over}"
        self._enter(Phase.PILOT, inp.t_s)
        self._force_ref_n = 0.0
        return self._out(None, self._stow, None, f"{why} in {before.value}: the autopilot has the vehicle")

    def _handover_land(self, inp: MissionInputs, why: str) -> MissionOutput:
        """Give the vehicle to the autopilot's own land mode (it has its own sensors and timeouts)."""
        self._force_ref_n = 0.0
        self._enter(Phase.LAND, inp.t_s)
        return self._out(None, self._stow, Action.LAND, f"{why}: handing over to the autopilot's land mode")

    def _start_abort(self, inp: MissionInputs, cause: str) -> MissionOutput:
        self.abort_cause = cause
        before = self.phase
        if before in (Phase.WAIT_LINK, Phase.PREFLIGHT, Phase.ARM) or not inp.armed:
            self.failure = cause
            self._enter(Phase.FAILED, inp.t_s)
            return self._out(None, self._stow, None, f"failed in {before.value}: {cause}")
        # The force is released over abort_release_s, except after these causes, when it is dropped at once and the
        # back-off starts from the position as now reported: the contact lost (with nothing to push on, the force
        # drives the vehicle at the surface: friction 0, the tip slid off, 8 N pushed on into nothing, the body
        # struck the target); the position jumped (the contact's reference, where the tip touched in the old frame,
        # pulls the vehicle along the surface by the jump: 0.3 m, a rotor struck the target); the force or the tilt
        # limit (pushing on is what endangers: a 1.4 s ramp with the vehicle 20 % heavier reached the 11 N limit
        # pivoting about the tip, and the 1.5 s release kept it pivoting until a rotor struck the target); the loop
        # too slow (setpoints 50 ms late: the tip slid off while the loop still pushed).
        lost = cause.startswith(DROP_FORCE_CAUSES)
        self._force_at_phase_n = self._force_ref_n if before in CONTACT_PHASES and not lost else 0.0
        self._enter(Phase.ABORT, inp.t_s)
        n, b = self.geometry.normal, self.params.abort_backoff_m
        start = inp.pos_m if inp.pos_m is not None else self._standoff()
        self._move(inp, (start[0] + b * n[0], start[1] + b * n[1], start[2] + b * n[2]), self.params.approach_speed_m_s)
        return self._abort_output(inp, f"abort in {before.value}: {cause}")

    def _start_return(self, inp: MissionInputs, msg: str) -> MissionOutput:
        self._enter(Phase.RETURN, inp.t_s)
        here = inp.pos_m if inp.pos_m is not None else self._standoff()
        home = self._home_m if self._home_m is not None else here
        self._move(inp, (home[0], home[1], here[2]), self.params.transit_speed_m_s)
        return self._out(self._follow(inp.t_s), self._stow, None, msg)

    def _abort_output(self, inp: MissionInputs, msg: str | None) -> MissionOutput:
        # Force released over abort_release_s while already backing off: the reference leaves the surface and
        # the loop returns to position control along n (no force pushed once out of contact). Then hover for
        # hover_after_s and land (when land_after), or hover until stopped.
        p = self.params
        seg = self._segment
        if inp.pos_m is None:
            if self._blind_since_s is None:
                self._blind_since_s = inp.t_s if self._wall_s is None else self._wall_s
            now = inp.t_s if self._wall_s is None else self._wall_s
            if now - self._blind_since_s >= p.blind_handover_s:
                return self._handover_land(inp, f"no valid position for {p.blind_handover_s:g} s in the abort")
        else:
            self._blind_since_s = None
        # without land_after the abort ends hovering for the pilot to take over; bounded all the same
        limit = p.abort_timeout_s + (0.0 if p.land_after else p.pilot_wait_s)
        if self._waited(inp.t_s, limit):
            return self._handover_land(inp, f"abort not handed on within {limit:g} s")
        if (
            p.land_after
            and inp.armed
            and seg is not None
            and inp.t_s >= max(seg.end_s, self.phase_since_s or 0.0) + p.abort_release_s + p.hover_after_s
        ):
            self._force_ref_n = 0.0
            return self._start_return(inp, f"abort ({self.abort_cause}): returning to land")
        frac = 1.0 - smoothstep5(self._elapsed(inp.t_s) / p.abort_release_s)[0]
        self._force_ref_n = self._force_at_phase_n * frac
        if inp.pos_m is None:
            return self._out(None, self._pose if self._force_ref_n > 0.0 else self._stow, None, msg)
        if self._force_ref_n > 0.0 and self._tip_m is not None:
            return self._out(self._contact(self._force_ref_n), self._pose, None, msg)
        self._force_ref_n = 0.0
        # The arm is stowed once the tip is clear of the surface, not before: posed, it holds the body off the
        # target. Stowed at once after a dropped force, it let the body down onto a 30 deg target: the autopilot had
        # taken the vehicle to land (a ground station's LAND mid-hold), its levelling slid the tip, and the slide's
        # abort came before the mode change's HEARTBEAT; the body struck the target as the vehicle landed on it.
        clear = self.tip_gap_m(inp.pos_m) >= ABORT_STOW_CLEAR_FRACTION * p.abort_backoff_m
        return self._out(self._follow(inp.t_s), self._stow if clear else self._pose, None, msg)

    # ---- the transition function ---------------------------------------------------------------------

    def step(self, inp: MissionInputs) -> MissionOutput:
        p = self.params
        t = inp.t_s
        if not (math.isfinite(inp.force_scale) and inp.force_scale > 0.0):
            raise ValueError(f"MissionInputs.force_scale = {inp.force_scale!r} must be finite and > 0")
        self._scale = inp.force_scale
        if inp.wall_s is not None and not math.isfinite(inp.wall_s):
            raise ValueError(f"MissionInputs.wall_s = {inp.wall_s!r} must be finite or None")
        self._wall_s, self._t_s = inp.wall_s, t
        if self.phase_since_s is None:
            self.phase_since_s = t
        if self._phase_since_wall_s is None:
            self._phase_since_wall_s = inp.wall_s
        if self.phase in END_PHASES:
            return self._out(None, self._stow, None, None)
        if inp.link_up:
            self._link_was_up = True
        if self._link_was_up and inp.link_silent_s >= p.link_lost_exit_s:
            before = self.phase
            self.failure = (
                f"no frame from the autopilot for {inp.link_silent_s:.1f} s (limit {p.link_lost_exit_s:g} s) in "
                f"{before.value}: its own failsafe has the vehicle"
            )
            self._enter(Phase.LINK_LOST, t)
            return self._out(None, self._stow, None, self.failure)
        if self.phase == Phase.PILOT:
            if not inp.armed and not inp.airborne:
                self._enter(Phase.DONE, t)
                return self._out(None, self._stow, None, "landed and disarmed by the autopilot / pilot")
            if self._waited(t, p.pilot_wait_s):
                self._enter(Phase.DONE, t)
                return self._out(None, self._stow, None, f"the pilot has the vehicle (waited {p.pilot_wait_s:g} s)")
            return self._out(None, self._stow, None, None)
        if self.phase in FLYING_PHASES and (not inp.armed or not inp.attitude_mode):
            return self._hand_over(inp, "disarmed" if not inp.armed else "the autopilot left the attitude mode")
        if self.phase == Phase.ABORT:
            return self._abort_output(inp, None)
        if self.abort_cause is None:  # once aborted (now landing), later causes change nothing
            if inp.abort is not None:
                return self._start_abort(inp, inp.abort)
            if inp.failure is not None:
                return self._start_abort(inp, inp.failure)
        ph = self.phase

        if (
            ph in (Phase.WAIT_LINK, Phase.PREFLIGHT, Phase.ARM)
            and inp.link_up
            and not (inp.armed and inp.attitude_mode)
        ):
            self._outside_seen = True  # a later arming / attitude mode is one this companion saw happen

        if ph in BLIND_PHASES:
            return BLIND_PHASES[ph](self, inp)
        if inp.pos_m is None:
            if self.abort_cause is not None:  # already aborted, now blind on the way home: the autopilot lands it
                return self._handover_land(inp, f"no valid position in {ph.value} after the abort")
            return self._start_abort(inp, f"no valid position ({ph.value})")
        return POSITION_PHASES[ph](self, inp)

    # ---- one handler a phase (the tables below the class: BLIND_PHASES, POSITION_PHASES) ----

    def _on_wait_link(self, inp: MissionInputs) -> MissionOutput:
        p, t = self.params, inp.t_s
        if inp.link_up:
            self._enter(Phase.PREFLIGHT, t)
            return self._out(None, self._stow, None, "autopilot heartbeat received")
        if self._waited(t, p.link_timeout_s):
            return self._start_abort(inp, f"no autopilot heartbeat within {p.link_timeout_s:g} s")
        return self._out(None, self._stow, None, self._waiting(t, "the autopilot's HEARTBEAT"))

    def _on_preflight(self, inp: MissionInputs) -> MissionOutput:
        p, t = self.params, inp.t_s
        if inp.preflight_ok and inp.pos_m is not None:
            self._enter(Phase.ARM, t)
            return self._out(None, self._stow, None, "preflight checks passed")
        what = "the preflight checks" if not inp.preflight_ok else "a position (LOCAL_POSITION_NED)"
        if self._waited(t, p.preflight_timeout_s):
            return self._start_abort(inp, f"preflight not done within {p.preflight_timeout_s:g} s (waiting for {what})")
        return self._out(None, self._stow, None, self._waiting(t, what))

    def _on_arm(self, inp: MissionInputs) -> MissionOutput:
        p, t = self.params, inp.t_s
        ready = inp.armed and inp.attitude_mode and inp.pos_m is not None
        if p.takeoff and inp.armed and not self._action_sent:
            # armed before this companion asked for it (restarted in the air?): take nothing over
            self.abort_cause = "the vehicle was already armed when the companion started"
            return self._hand_over(inp, "found armed at start")
        if not p.takeoff and ready and inp.airborne and not self._outside_seen:
            if self._passive_noted:
                return self._out(None, self._stow, None, None)
            self._passive_noted = True
            return self._out(
                None,
                self._stow,
                None,
                "the vehicle is already armed in the attitude mode: staying passive until a fresh hand-over "
                "(the attitude mode left and entered again) or the landing",
            )
        if p.takeoff and ready:
            self._enter(Phase.TAKEOFF, t)
            assert inp.pos_m is not None
            self._home_m = inp.pos_m
            so = self._standoff()
            self._top_m = (inp.pos_m[0], inp.pos_m[1], so[2] + p.takeoff_height_m)
            self._lifted, self._segment = False, None
            return self._out(None, self._stow, None, "armed in attitude mode: taking off")
        if not p.takeoff and ready and inp.airborne:
            self._enter(Phase.CALIBRATE, t)
            assert inp.pos_m is not None
            self._hold_m = self._home_m = inp.pos_m
            self._segment = Segment(t, inp.pos_m, inp.pos_m, 0.2)
            return self._out(self._follow(t), self._stow, None, "engaged by the operator: calibrating")
        action = None
        if p.takeoff and not self._action_sent:
            action, self._action_sent = Action.ARM, True
        if p.takeoff:
            if self._waited(t, p.arm_timeout_s):
                return self._start_abort(inp, f"not armed in the attitude mode within {p.arm_timeout_s:g} s")
            return self._out(None, self._stow, action, self._waiting(t, "arming and the attitude mode"))
        what = "the pilot's hand-over (armed, airborne, in the attitude mode)"
        return self._out(None, self._stow, None, self._waiting(t, what, HANDOVER_NOTICE_PERIOD_S))

    def _on_land(self, inp: MissionInputs) -> MissionOutput:
        p, t = self.params, inp.t_s
        if not inp.armed:
            self._enter(Phase.DONE, t)
            return self._out(None, self._stow, None, "landed and disarmed")
        if self._waited(t, p.land_timeout_s):
            self.failure = f"not landed and disarmed within {p.land_timeout_s:g} s"
            self._enter(Phase.FAILED, t)
            return self._out(None, self._stow, None, self.failure)
        if inp.attitude_mode and self._waited(t, p.land_retry_s * (self._land_requests + 1)):
            # still in the attitude mode: the request was lost (a link outage) or refused; nobody flies the vehicle
            # meanwhile (no setpoints in this phase: the autopilot's setpoint timeout holds it level)
            self._land_requests += 1
            why = "the autopilot is still in the attitude mode: asking for its land mode again"
            return self._out(None, self._stow, Action.LAND, why)
        return self._out(None, self._stow, None, None)

    def _on_takeoff(self, inp: MissionInputs) -> MissionOutput:
        p, t = self.params, inp.t_s
        assert self._home_m is not None and self._top_m is not None
        if not self._lifted:
            # the autopilot holds the motors at their minimum for its spool-up (ArduPilot ~2 s after arming):
            # the climb's reference starts only once the vehicle has left the ground
            if inp.pos_m[2] - self._home_m[2] >= LIFTOFF_HEIGHT_M:
                self._lifted = True
                since = self._elapsed(t)
                self._move(inp, self._top_m, p.transit_speed_m_s)
                return self._out(self._follow(t), self._stow, None, f"lift-off {since:.1f} s after arming: climbing")
            if self._waited(t, p.liftoff_timeout_s):
                self.abort_cause = f"no lift-off within {p.liftoff_timeout_s:g} s"
                return self._handover_land(inp, self.abort_cause)
            return self._out(None, self._stow, None, None)
        assert self._segment is not None
        if self._arrived(inp, self._segment.end_m):
            self._enter(Phase.CALIBRATE, t)
            return self._out(self._follow(t), self._stow, None, "at take-off height: calibrating hover")
        if self._overdue(t):
            return self._start_abort(inp, "take-off height not reached")
        return self._out(self._follow(t), self._stow, None, None)

    def _on_calibrate(self, inp: MissionInputs) -> MissionOutput:
        p, t = self.params, inp.t_s
        if inp.hover_calibrated:
            self._enter(Phase.GOTO_STANDOFF, t)
            self._move(inp, self._standoff(), p.transit_speed_m_s)
            return self._out(self._follow(t), self._pose, None, "hover calibrated: to the standoff point")
        if self._waited(t, p.calibrate_timeout_s):
            return self._start_abort(inp, f"hover calibration not done within {p.calibrate_timeout_s:g} s")
        return self._out(self._follow(t), self._stow, None, None)

    def _on_goto_standoff(self, inp: MissionInputs) -> MissionOutput:
        p, t = self.params, inp.t_s
        if self._arrived(inp, self._standoff()):
            self._enter(Phase.APPROACH, t)
            n, o = self.geometry.normal, p.standoff_m + p.approach_overshoot_m
            so = self._standoff()
            self._move(inp, (so[0] - o * n[0], so[1] - o * n[1], so[2] - o * n[2]), p.approach_speed_m_s)
            return self._out(self._follow(t), self._pose, None, "at standoff: approaching along -n")
        if self._overdue(t):
            return self._start_abort(inp, "standoff point not reached")
        return self._out(self._follow(t), self._pose, None, None)

    def _on_approach(self, inp: MissionInputs) -> MissionOutput:
        p, t = self.params, inp.t_s
        f = inp.force_n
        # contact needs the force and the geometry to agree: a force reading with the tip still far from the
        # configured surface is a bias (a sagging battery the autopilot compensates, a gust), not the target
        gap = None if f is None else self.tip_gap_m(inp.pos_m, f)
        notice = None
        if f is not None and f >= p.contact_force_n and gap is not None and gap > p.contact_window_m:
            self._contact_since_s = None
            if not self._far_force_noted:
                self._far_force_noted = True
                notice = (
                    f"force {f:.2f} N read with the tip {gap:.3f} m from the configured surface (window "
                    f"{p.contact_window_m:g} m): not taken as contact"
                )
        elif f is not None and f >= p.contact_force_n and self._still(inp):
            self._touched_s = t if self._touched_s is None else self._touched_s
            if self._contact_since_s is None:
                self._contact_since_s = t
            if t - self._contact_since_s >= p.contact_confirm_s:
                self._still_since_s = self._contact_since_s
                self._enter(Phase.CONTACT, t)
                self._tip_m = self.geometry.tip_for_centre(inp.pos_m, self._pose, f)
                self._force_ref_n = p.preload_n
                return self._out(self._contact(p.preload_n), self._pose, None, f"contact detected at {f:.2f} N")
        else:
            if f is not None and f >= p.contact_force_n:  # a force on the surface, the vehicle moving: a bounce
                self._touched_s = t if self._touched_s is None else self._touched_s
            self._contact_since_s = None
        assert self._segment is not None
        if self._touched_s is None and t > self._segment.end_s + 1.0:
            return self._start_abort(inp, "no contact by the end of the approach: is the target where configured?")
        if self._touched_s is not None and t > max(
            self._segment.end_s + 1.0, self._touched_s + p.contact_settle_timeout_s
        ):
            return self._start_abort(
                inp,
                f"touched the target but not still on it {p.contact_settle_timeout_s:g} s later (moving faster than "
                f"{p.contact_still_m_s:g} m/s along the normal: bouncing? approach slower)",
            )
        return self._out(self._follow(t), self._pose, None, notice)

    def _steady(self, inp: MissionInputs, force_n: float, duration_s: float, then: Phase, why: str) -> MissionOutput:
        """Press a steady `force_n` for `duration_s` of the phase, then enter `then` saying `why`."""
        self._force_ref_n = force_n
        if self._lasted(inp.t_s, duration_s):
            self._enter(then, inp.t_s)
            return self._out(self._contact(force_n), self._pose, None, why)
        return self._out(self._contact(force_n), self._pose, None, None)

    def _on_contact(self, inp: MissionInputs) -> MissionOutput:
        # The ramp starts once the preload has been held for contact_settle_s AND the vehicle has been still along n
        # for the last contact_confirm_s: a first touch bounces (seen: 4-12 N spikes at 0.1-0.2 m/s into 5 kN/m), and
        # with the normal force-controlled nothing but the contact's own damping takes a bounce out, slowly at a
        # 1 N preload; a ramp started on a bounce lost contact in it.
        p, t = self.params, inp.t_s
        self._force_ref_n = p.preload_n
        if self._still(inp):
            if self._still_since_s is None:
                self._still_since_s = t
        else:
            self._still_since_s = None
        still = self._still_since_s is not None and t - self._still_since_s >= p.contact_confirm_s
        if self._lasted(t, p.contact_settle_s) and still:
            self._enter(Phase.RAMP, t)
            return self._out(self._contact(p.preload_n), self._pose, None, "preload settled: ramping")
        if self._waited(t, p.contact_settle_s + p.contact_settle_timeout_s):
            return self._start_abort(
                inp,
                f"contact not settling: moving faster than {p.contact_still_m_s:g} m/s along the normal "
                f"{p.contact_settle_timeout_s:g} s after the preload's settle time (bouncing on the target?)",
            )
        return self._out(self._contact(p.preload_n), self._pose, None, None)

    def _on_ramp(self, inp: MissionInputs) -> MissionOutput:
        p, t = self.params, inp.t_s
        s, ds, _ = smoothstep5(self._elapsed(t) / p.ramp_s)
        self._force_ref_n = p.preload_n + (p.force_n - p.preload_n) * s
        rate = (p.force_n - p.preload_n) * ds / p.ramp_s
        if self._lasted(t, p.ramp_s):
            self._enter(Phase.HOLD, t)
            self._force_ref_n = p.force_n
            return self._out(self._contact(p.force_n), self._pose, None, f"holding {p.force_n:g} N")
        return self._out(self._contact(self._force_ref_n, rate), self._pose, None, None)

    def _on_hold(self, inp: MissionInputs) -> MissionOutput:
        p = self.params
        return self._steady(inp, p.force_n, p.hold_s, Phase.RELEASE, "hold done: releasing")

    def _on_release(self, inp: MissionInputs) -> MissionOutput:
        p, t = self.params, inp.t_s
        s, ds, _ = smoothstep5(self._elapsed(t) / p.release_s)
        self._force_ref_n = p.force_n - (p.force_n - p.preload_n) * s
        rate = -(p.force_n - p.preload_n) * ds / p.release_s
        if self._lasted(t, p.release_s):
            self._enter(Phase.RETRACT, t)
            self._force_ref_n = 0.0
            self._move(inp, self._standoff(), p.approach_speed_m_s * 2.0)
            return self._out(self._follow(t), self._pose, None, "released: retracting to standoff")
        return self._out(self._contact(self._force_ref_n, rate), self._pose, None, None)

    def _on_retract(self, inp: MissionInputs) -> MissionOutput:
        t = inp.t_s
        if self._arrived(inp, self._standoff()):
            # the task is flown to its end here, not on the first cycle in HOVER: a take-back on the very next cycle
            # is the operator flow's normal end (exit 0), not a hand-over mid-task
            self.completed = True
            self._enter(Phase.HOVER, t)
            return self._out(self._follow(t), self._stow, None, "at standoff")
        if self._overdue(t):
            return self._start_abort(inp, "standoff point not reached after release")
        return self._out(self._follow(t), self._pose, None, None)

    def _on_hover(self, inp: MissionInputs) -> MissionOutput:
        p, t = self.params, inp.t_s
        if p.land_after and self._lasted(t, p.hover_after_s):
            return self._start_return(inp, "returning to land")
        return self._out(self._follow(t), self._stow, None, None)

    def _on_return(self, inp: MissionInputs) -> MissionOutput:
        t = inp.t_s
        assert self._segment is not None
        if self._arrived(inp, self._segment.end_m) or self._overdue(t):
            self._enter(Phase.LAND, t)
            return self._out(None, self._stow, Action.LAND, "above the take-off point: landing")
        return self._out(self._follow(t), self._stow, None, None)


# Phase -> its handler. A blind phase runs without a position; the others only once one is valid (Mission.step).
BLIND_PHASES: dict[Phase, Callable[[Mission, MissionInputs], MissionOutput]] = {
    Phase.WAIT_LINK: Mission._on_wait_link,
    Phase.PREFLIGHT: Mission._on_preflight,
    Phase.ARM: Mission._on_arm,
    Phase.LAND: Mission._on_land,
}
POSITION_PHASES: dict[Phase, Callable[[Mission, MissionInputs], MissionOutput]] = {
    Phase.TAKEOFF: Mission._on_takeoff,
    Phase.CALIBRATE: Mission._on_calibrate,
    Phase.GOTO_STANDOFF: Mission._on_goto_standoff,
    Phase.APPROACH: Mission._on_approach,
    Phase.CONTACT: Mission._on_contact,
    Phase.RAMP: Mission._on_ramp,
    Phase.HOLD: Mission._on_hold,
    Phase.RELEASE: Mission._on_release,
    Phase.RETRACT: Mission._on_retract,
    Phase.HOVER: Mission._on_hover,
    Phase.RETURN: Mission._on_return,
}

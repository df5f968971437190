"""The safety supervisor: one pure check per control cycle, latching the first abort cause.

Every limit fires when the value reaches it (>=), so a limit of 20 N aborts at 20.0 N. NaN in any
numeric input is a fault (NON_FINITE_TELEMETRY), never "fine". The debounced check (contact loss) uses the
times given; time is an input (`SafetyInputs.t_s`, the control cycle's timestamp).

Which checks apply when:
- always: operator abort, link lost, non-finite inputs, force limit on the load cell, tilt limit, position
  error (when tracked);
- contact phases only (`in_contact_phase`): force limit on the estimate. The estimate balances thrust,
  weight and contact force in quasi-static contact (SPEC section 3); in free flight (a climb, a gust) it
  reads the vehicle's acceleration as force and would abort for nothing;
- ramp and hold: the thrust command cut by the tilt or the thrust limit for `command_cut_max_s` without a break
  (`command_cut_s`): the force is out of the vehicle's reach;
- airborne only: telemetry stale (before take-off the companion waits for the link instead), telemetry frozen,
  telemetry late (each ATTITUDE later than the on-time ones by `telemetry_late_max_s` for `telemetry_late_for_s`:
  a link whose latency jumped, flown on a state that old), a position jump, setpoint gap, loop delay (the
  setpoints' round trip, each thrust as ATTITUDE_TARGET echoes it, at `loop_delay_max_s` or more for
  `loop_delay_for_s`; in the phases that lead into or hold a contact, a round trip unmeasured that long too);
- hold only: contact lost.
When several fire in one cycle the first in `_PRIORITY` is reported: causes that make other measurements
untrustworthy come first.

What is NOT an abort cause, on purpose:
- The autopilot leaving the attitude mode (GUIDED_NOGPS / OFFBOARD) or disarming. Whatever the cause (a pilot
  switching modes, the autopilot's own failsafe, a command from a ground station), the autopilot or the pilot
  now owns the vehicle: an abort would have the companion fly (or cut thrust) against them. The mission hands
  the vehicle over instead (`Phase.PILOT` in companion/mission.py): no more setpoints, the arm held still,
  the end once the vehicle is landed and disarmed. The companion never sends zero or reduced thrust to an
  armed vehicle in the air because of a mode change.
- A slow control cycle (an overrun). A late setpoint costs nothing until the autopilot's own setpoint timeout
  (ArduPilot `GUID_TIMEOUT`, PX4 `COM_OF_LOSS_T`) nears: the autopilot holds the last attitude target and
  thrust meanwhile, and the attitude loop runs on the autopilot. What endangers the flight is a *gap* in the
  setpoint stream that approaches that timeout, so the check is on the wall time since the last setpoint
  (`setpoint_gap_max_s`, well below the autopilot's timeout), not on a count of slow cycles: a busy host
  that makes cycles late but keeps the stream flowing ends no flight.
"""

from __future__ import annotations

import dataclasses
import enum
import math

from companion.control.params import param, validate

_TIME_EPS_S = 1e-9  # float round-off on sums of control periods


class AbortCause(enum.Enum):
    FORCE_LIMIT = "force_limit"
    TILT_LIMIT = "tilt_limit"
    POSITION_ERROR = "position_error"
    TELEMETRY_STALE = "telemetry_stale"
    TELEMETRY_FROZEN = "telemetry_frozen"  # values unchanged while the stamps go on: a hung estimator
    TELEMETRY_LATE = "telemetry_late"  # the samples arrive later than they used to: the link's latency jumped
    POSITION_JUMP = "position_jump"  # a position sample far off where its predecessor's velocity carried it
    NON_FINITE_TELEMETRY = "non_finite_telemetry"
    CONTACT_LOST = "contact_lost"
    SETPOINT_GAP = "setpoint_gap"  # the setpoint stream paused long enough to near the autopilot's timeout
    FORCE_OUT_OF_REACH = "force_out_of_reach"  # the ramp's or the hold's command cut by the tilt or thrust limit
    LOOP_DELAY = "loop_delay"  # the setpoints' round trip is too long for the force loop (or unmeasured near contact)
    OPERATOR = "operator"
    LINK_LOST = "link_lost"


@dataclasses.dataclass(frozen=True, slots=True)
class SafetyLimits:
    force_max_n: float = param(20.0, unit="N", min=0.0, max=500.0, doc="contact force (estimate or load cell) limit")
    tilt_max_deg: float = param(45.0, unit="deg", min=1.0, max=89.0, doc="tilt of the body z axis from vertical")
    position_error_max_m: float = param(0.5, unit="m", min=0.01, max=50.0, doc="controller position error norm")
    telemetry_stale_s: float = param(
        0.3, unit="s", min=0.01, max=10.0, doc="attitude / position age limit on vehicle time"
    )
    telemetry_stale_wall_s: float = param(
        0.3,
        unit="s",
        min=0.01,
        max=60.0,
        doc="attitude / position age limit on wall time (a lockstep simulation may pause: set it longer there)",
    )
    telemetry_frozen_s: float = param(
        0.25,
        unit="s",
        min=0.02,
        max=10.0,
        doc="attitude or position values repeated bit for bit this long (vehicle time) while flying: a hung "
        "estimator (a real one never repeats: the reference capture has no two equal consecutive samples)",
    )
    telemetry_late_max_s: float = param(
        0.15,
        unit="s",
        min=0.01,
        max=10.0,
        doc="an ATTITUDE this much later than the on-time ones of the last 10 s (receive time minus stamp) is late "
        "(a lockstep simulation over sockets pauses the vehicle's clock, not the wall's: set it longer there)",
    )
    telemetry_late_for_s: float = param(
        0.2,
        unit="s",
        min=0.0,
        max=10.0,
        doc="late samples this long (the control cycle's time) while flying: an abort (a host that paused the "
        "companion a moment hands it a backlog, late only at its start)",
    )
    position_jump_max_m: float = param(
        0.1,
        unit="m",
        min=0.01,
        max=10.0,
        doc="a position sample this far from its predecessor carried on by their velocities (an estimator reset, "
        "a motion-capture glitch; the reference capture's largest is 5 mm at 50 Hz)",
    )
    contact_loss_s: float = param(0.2, unit="s", min=0.0, max=10.0, doc="force below the threshold this long in hold")
    contact_loss_force_n: float = param(2.0, unit="N", min=0.0, max=100.0, doc="below this the contact counts lost")
    contact_loss_travel_m: float = param(
        0.05,
        unit="m",
        min=0.005,
        max=1.0,
        doc="in contact, the centre this far past its contact reference along -n = the surface is gone",
    )
    tip_slip_max_m: float = param(
        0.025,
        unit="m",
        min=0.002,
        max=1.0,
        doc="in the ramp and the hold, the tip this far along the surface within tip_slip_window_s = the tip is "
        "sliding off (rehearsals: 7 mm at most in 0.1 s while held, a wet patch's creep included; a slide off the "
        "target 3 cm in 0.05 s, 0.4 s before the centre's travel showed it)",
    )
    tip_slip_window_s: float = param(
        0.1, unit="s", min=0.02, max=2.0, doc="the window the tip's slide along the surface is measured over"
    )
    command_cut_max_s: float = param(
        1.0,
        unit="s",
        min=0.05,
        max=60.0,
        doc="the ramp's or the hold's thrust command cut by the tilt or the thrust limit this long without a break: "
        "the force is out of the vehicle's reach (lighter, or the target steeper, than configured), an abort that "
        "releases it (rehearsals: the runs that held never had a cut over 50 ms; out of reach, 5 s of it)",
    )
    setpoint_gap_max_s: float = param(
        0.25,
        unit="s",
        min=0.02,
        max=10.0,
        doc="wall time without a setpoint sent while flying (keep it well below the autopilot's setpoint "
        "timeout, GUID_TIMEOUT / COM_OF_LOSS_T; a lockstep simulation may pause: set it longer there)",
    )

    loop_delay_max_s: float = param(
        0.055,
        unit="s",
        min=0.005,
        max=10.0,
        doc="a setpoint echoed by the autopilot (ATTITUDE_TARGET.thrust) this long after it was sent (wall time: "
        "uplink, the autopilot's loop, downlink) is too late for the force loop (rehearsals: a 50 ms round trip "
        "held, 60 ms slid the tip off the target; the real ArduPilot's is 17 ms, 22 ms at p90; a lockstep "
        "simulation over sockets may pause: set it longer there)",
    )
    loop_delay_for_s: float = param(
        1.5,
        unit="s",
        min=0.0,
        max=10.0,
        doc="a round trip over the limit this long (wall time) while flying, or none measured this long while "
        "approaching or in contact: an abort",
    )

    def __post_init__(self) -> None:
        validate(self)
        if self.contact_loss_force_n >= self.force_max_n:
            raise ValueError(
                f"SafetyLimits.contact_loss_force_n = {self.contact_loss_force_n!r} must be below force_max_n = "
                f"{self.force_max_n!r}"
            )


@dataclasses.dataclass(frozen=True, slots=True)
class SafetyInputs:
    """One control cycle's view of the vehicle for the supervisor.

    Ages are how long ago the latest sample was produced (vehicle time: from its time_boot stamp against
    the vehicle clock; wall time: since it was received). `math.inf` = never received.
    """

    t_s: float  # this control cycle's time (s)
    in_contact_phase: bool  # ramp, hold (and release, if the app wants the estimate checked there)
    in_hold: bool
    airborne: bool
    force_estimate_n: float | None  # contact-force estimate (N, pushing on the surface > 0); None = not estimated
    load_cell_force_n: float | None  # tip load cell (N); None = no load cell / no sample
    tilt_rad: float  # angle of the body z axis from vertical (>= 0)
    position_error_m: float | None  # controller's position error norm; None where not tracked
    attitude_age_vehicle_s: float
    attitude_age_wall_s: float
    position_age_vehicle_s: float
    position_age_wall_s: float
    non_finite: bool  # a telemetry message was rejected as non-finite since the last cycle
    operator_abort: str | None  # reason given by the operator (signal, MAVLink command), None = none
    setpoint_gap_s: float = 0.0  # wall time since the previous setpoint was sent (0 = none sent yet)
    normal_travel_m: float | None = None  # in contact: how far the centre went past its reference along -n
    tip_slip_m: float | None = None  # ramp and hold: how far the tip moved along the surface in the slip window, m
    command_cut_s: float = 0.0  # ramp and hold: how long the thrust command has been cut by a limit without a break
    link_lost: bool = False  # the transport failed (serial port gone, socket error): added beyond the brief
    telemetry_frozen_s: float = 0.0  # how long (vehicle time) attitude or position values have repeated, s
    position_jump_m: float = 0.0  # the largest position step off its velocity since the last cycle, m
    telemetry_late_s: float = 0.0  # how much later than the on-time ones the newest ATTITUDE arrived, s
    loop_delay_s: float | None = None  # the setpoints' round trip (companion/mavlink/echo.py), s; None: unmeasured
    delay_critical: bool = False  # approaching or in contact: an unmeasured round trip counts against the limit
    # the companion's monotonic clock (s; None: t_s), which lateness is timed on: a backlog handed over at once spans
    # vehicle time, not the companion's
    wall_s: float | None = None


@dataclasses.dataclass(frozen=True, slots=True)
class SafetyVerdict:
    cause: AbortCause
    message: str  # names the value and the limit
    t_s: float


_PRIORITY: tuple[AbortCause, ...] = (
    AbortCause.OPERATOR,
    AbortCause.LINK_LOST,
    AbortCause.NON_FINITE_TELEMETRY,
    AbortCause.TELEMETRY_STALE,
    AbortCause.TELEMETRY_FROZEN,
    AbortCause.TELEMETRY_LATE,
    AbortCause.POSITION_JUMP,
    AbortCause.SETPOINT_GAP,
    AbortCause.LOOP_DELAY,
    AbortCause.FORCE_LIMIT,
    AbortCause.TILT_LIMIT,
    AbortCause.POSITION_ERROR,
    AbortCause.CONTACT_LOST,
    AbortCause.FORCE_OUT_OF_REACH,
)

_AGE_FIELDS = ("attitude_age_vehicle_s", "attitude_age_wall_s", "position_age_vehicle_s", "position_age_wall_s")


def _nan_fields(inputs: SafetyInputs) -> list[str]:
    names = []
    names_checked = (
        "t_s", "force_estimate_n", "load_cell_force_n", "tilt_rad", "position_error_m", "setpoint_gap_s",
        "telemetry_late_s", "loop_delay_s", "tip_slip_m", "command_cut_s",
    )  # fmt: skip
    for name in (*names_checked, *_AGE_FIELDS):
        v = getattr(inputs, name)
        if v is not None and math.isnan(v):
            names.append(name)
    return names


class SafetySupervisor:
    """`step()` once per control cycle; returns None while everything is within limits, else the verdict.

    The first verdict is latched: every later step returns the same `SafetyVerdict` object and
    `tripped_now` is True only on the step that produced it (the caller logs one event).
    """

    __slots__ = ("_below_since_s", "_delay_since_s", "_late_since_s", "_verdict", "limits", "tripped_now")

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self._verdict: SafetyVerdict | None = None
        self._below_since_s: float | None = None
        self._late_since_s: float | None = None
        self._delay_since_s: float | None = None
        self.tripped_now = False

    @property
    def verdict(self) -> SafetyVerdict | None:
        return self._verdict

    def reset(self) -> None:
        """Clear the latch and the debounce state (a new mission)."""
        self._verdict = None
        self._below_since_s = self._late_since_s = self._delay_since_s = None
        self.tripped_now = False

    def step(self, inputs: SafetyInputs) -> SafetyVerdict | None:
        self.tripped_now = False
        if self._verdict is not None:
            return self._verdict
        found = self._check(inputs)
        if not found:
            return None
        cause = min(found, key=_PRIORITY.index)
        t = inputs.t_s
        self._verdict = SafetyVerdict(cause, found[cause], t if math.isfinite(t) else math.nan)
        self.tripped_now = True
        return self._verdict

    def _check(self, i: SafetyInputs) -> dict[AbortCause, str]:
        lim = self.limits
        found: dict[AbortCause, str] = {}
        if i.operator_abort is not None:
            found[AbortCause.OPERATOR] = f"operator abort: {i.operator_abort}"
        if i.link_lost:
            found[AbortCause.LINK_LOST] = "link to the flight controller lost"
        nan_names = _nan_fields(i)
        if nan_names:
            found[AbortCause.NON_FINITE_TELEMETRY] = f"non-finite input: {', '.join(nan_names)} is NaN"
        elif i.non_finite:
            found[AbortCause.NON_FINITE_TELEMETRY] = "a telemetry message with non-finite values was rejected"

        estimate = i.force_estimate_n if i.in_contact_phase else None
        forces = [f for f in (estimate, i.load_cell_force_n) if f is not None and not math.isnan(f)]
        force = max(forces) if forces else None
        self._update_contact(i, force, found)
        if nan_names:
            return found  # the remaining checks would compare NaN: the fault is already reported

        if force is not None and force >= lim.force_max_n:
            src = "load cell" if i.load_cell_force_n is not None and force == i.load_cell_force_n else "estimate"
            found[AbortCause.FORCE_LIMIT] = (
                f"contact force {force:.2f} N ({src}) reached the limit {lim.force_max_n:g} N"
            )
        tilt_deg = math.degrees(abs(i.tilt_rad))
        if tilt_deg >= lim.tilt_max_deg:
            found[AbortCause.TILT_LIMIT] = f"tilt {tilt_deg:.1f} deg reached the limit {lim.tilt_max_deg:g} deg"
        if i.command_cut_s >= lim.command_cut_max_s - _TIME_EPS_S:
            found[AbortCause.FORCE_OUT_OF_REACH] = (
                f"force out of reach: the thrust command cut by the tilt or the thrust limit for "
                f"{i.command_cut_s:.3f} s in contact (limit {lim.command_cut_max_s:g} s): the vehicle cannot press "
                "that hard here (lighter, or the target steeper, than configured?)"
            )
        if i.position_error_m is not None and i.position_error_m >= lim.position_error_max_m:
            found[AbortCause.POSITION_ERROR] = (
                f"position error {i.position_error_m:.3f} m reached the limit {lim.position_error_max_m:g} m"
            )
        if i.airborne:
            stale = [
                (name, getattr(i, name))
                for name in _AGE_FIELDS
                if getattr(i, name) >= (lim.telemetry_stale_wall_s if "wall" in name else lim.telemetry_stale_s)
            ]
            if stale:
                what = ", ".join(f"{name} {age:.3f} s" for name, age in stale)
                found[AbortCause.TELEMETRY_STALE] = (
                    f"telemetry stale: {what} (limits: vehicle time {lim.telemetry_stale_s:g} s, "
                    f"wall time {lim.telemetry_stale_wall_s:g} s)"
                )
            if i.telemetry_frozen_s >= lim.telemetry_frozen_s:
                found[AbortCause.TELEMETRY_FROZEN] = (
                    f"telemetry frozen: attitude or position values repeated for {i.telemetry_frozen_s:.3f} s of "
                    f"vehicle time (limit {lim.telemetry_frozen_s:g} s)"
                )
            self._update_late(i, found)
            self._update_loop_delay(i, found)
            if i.position_jump_m >= lim.position_jump_max_m:
                found[AbortCause.POSITION_JUMP] = (
                    f"position jumped {i.position_jump_m:.3f} m off its velocity in one sample "
                    f"(limit {lim.position_jump_max_m:g} m)"
                )
            if i.setpoint_gap_s >= lim.setpoint_gap_max_s:
                found[AbortCause.SETPOINT_GAP] = (
                    f"no setpoint sent for {i.setpoint_gap_s:.3f} s of wall time (limit {lim.setpoint_gap_max_s:g} s, "
                    "below the autopilot's setpoint timeout)"
                )
        return found

    def _update_late(self, i: SafetyInputs, found: dict[AbortCause, str]) -> None:
        lim = self.limits
        now = i.t_s if i.wall_s is None else i.wall_s
        if i.telemetry_late_s < lim.telemetry_late_max_s:
            self._late_since_s = None
            return
        if self._late_since_s is None:
            self._late_since_s = now
        if now - self._late_since_s >= lim.telemetry_late_for_s - _TIME_EPS_S:
            found[AbortCause.TELEMETRY_LATE] = (
                f"telemetry late: ATTITUDE {i.telemetry_late_s:.3f} s later than the on-time samples for "
                f"{now - self._late_since_s:.3f} s (limits {lim.telemetry_late_max_s:g} s, "
                f"{lim.telemetry_late_for_s:g} s)"
            )

    def _update_loop_delay(self, i: SafetyInputs, found: dict[AbortCause, str]) -> None:
        lim = self.limits
        now = i.t_s if i.wall_s is None else i.wall_s
        delay = i.loop_delay_s
        over = delay is not None and delay >= lim.loop_delay_max_s
        if not over and not (delay is None and i.delay_critical):
            self._delay_since_s = None
            return
        if self._delay_since_s is None:
            self._delay_since_s = now
        held_s = now - self._delay_since_s
        if held_s < lim.loop_delay_for_s - _TIME_EPS_S:
            return
        if delay is None:
            found[AbortCause.LOOP_DELAY] = (
                f"loop delay unmeasured for {held_s:.3f} s near the contact: no setpoint's thrust echoed by the "
                f"autopilot (ATTITUDE_TARGET), so the setpoints' round trip cannot be checked against "
                f"{lim.loop_delay_max_s:g} s (limit {lim.loop_delay_for_s:g} s)"
            )
        else:
            found[AbortCause.LOOP_DELAY] = (
                f"loop delay: setpoints echoed by the autopilot {delay:.3f} s after they were sent, for "
                f"{held_s:.3f} s (limits {lim.loop_delay_max_s:g} s, {lim.loop_delay_for_s:g} s): too slow a loop "
                "to press on the target"
            )

    def _update_contact(self, i: SafetyInputs, force: float | None, found: dict[AbortCause, str]) -> None:
        lim = self.limits
        # A surface that gives way is invisible to a quasi-static force estimate (the thrust still says 10 N); the
        # vehicle then moves through where the surface was, which a stiff contact never allows.
        # A tip sliding off the target shows as its slide along the surface long before the centre's travel.
        slid = f"the tip slid {{:.3f}} m along the surface within {lim.tip_slip_window_s:g} s"
        moved = (
            (i.normal_travel_m, lim.contact_loss_travel_m, "the vehicle moved {:.3f} m past the surface along -n"),
            (i.tip_slip_m, lim.tip_slip_max_m, slid),
        )
        for value, limit, what in moved:
            if i.in_contact_phase and value is not None and value >= limit:
                found[AbortCause.CONTACT_LOST] = f"contact lost: {what.format(value)} (limit {limit:g} m)"
                return
        if not i.in_hold or math.isnan(i.t_s):
            self._below_since_s = None
            return
        if force is not None and force >= lim.contact_loss_force_n:
            self._below_since_s = None
            return
        if self._below_since_s is None:
            self._below_since_s = i.t_s
        below_s = i.t_s - self._below_since_s
        if below_s >= lim.contact_loss_s - _TIME_EPS_S:
            shown = "no force measurement" if force is None else f"force {force:.2f} N"
            found[AbortCause.CONTACT_LOST] = (
                f"contact lost in hold: {shown} below {lim.contact_loss_force_n:g} N for {below_s:.3f} s "
                f"(limit {lim.contact_loss_s:g} s)"
            )

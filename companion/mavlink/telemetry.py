"""Typed telemetry, decoded once at the edge from the frames the link receives.

Values stay in MAVLink's frames (NED world, FRD body, quaternions body -> NED, SI units); converting to the
mission frame is the controller's job (`companion.control.frames`). Every sample is held as
`Stamped(value, t_mono_s, t_vehicle_s)`: the receive time on the companion's monotonic clock and the
sender's own time stamp (time_boot_ms / time_usec, s; None when the message has none).

Two ages per sample (`age_s`): wall age (now - receive time) and vehicle-time age (the newest autopilot
time taken, see below, minus the sample's stamp). In a lockstep simulation only the second is
deterministic; on the vehicle both matter. A message with any non-finite value in the fields decoded here
is not stored: `rejected_non_finite[kind]` counts it and `last_rejected(kind)` says when and which field,
so the safety supervisor can act.

Each kind keeps its own clock (`SampleClock`): the newest stamp it took. A sample is news only if its stamp moves
that clock on, so a duplicated datagram, or one a newer sample overtook on the way, is not stored:
`out_of_order[kind]` counts it and `update` returns None for it (no control cycle runs on it), and a reordering link
never turns the state back. An autopilot stamp more than `CLOCK_JUMP_S` past the vehicle time (the newest stamp
taken of any autopilot kind) is taken only once the kind's next sample confirms it: the stream resuming after a gap
costs one sample, and one frame stamped ahead (corrupted, or forged on an unsigned link) moves neither the kind's
clock nor the vehicle time, so it can neither hold the genuine stream back nor make it look stale;
`clock_jumps[kind]` counts such samples. `CLOCK_RESET_SAMPLES` successive samples behind the clock, each newer than
the one before, are the autopilot's clock restarting (a reboot): the last is taken as the new time. An unsigned
link stays open to an attacker who sends a whole stream; signing (`uam keygen`) closes it.

Lateness (`late_s`): each ATTITUDE's offset, receive time minus its stamp, against the smallest offset of the last
`LATENESS_WINDOW_S` of stamps. A steady link latency and the two clocks' drift cancel out; a latency spike (a radio
that buffers, a router that queues) shows as its own size, though the link has no time reference of its own. A
restart of the autopilot's clock starts the window again.

Pure: no asyncio, no clock (times come from the frames and the caller).
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Callable
from typing import Any, Generic, TypeVar

from companion.mavlink.link import Frame, LinkConfig

Vec3 = tuple[float, float, float]
T = TypeVar("T")

ATTITUDE = "attitude"
ATTITUDE_QUATERNION = "attitude_quaternion"
LOCAL_POSITION = "local_position"
SERVO_OUTPUT = "servo_output"
VEHICLE_STATUS = "vehicle_status"
LOAD_CELL = "load_cell"
GROUND_TRUTH = "ground_truth"
STATUSTEXT = "statustext"
ATTITUDE_TARGET = "attitude_target"
KINDS = (
    ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION, SERVO_OUTPUT, VEHICLE_STATUS, LOAD_CELL, GROUND_TRUTH,
    ATTITUDE_TARGET,
)  # fmt: skip

MAV_MODE_FLAG_SAFETY_ARMED = 128
_SERVO_TIME_WRAP_S = 2.0**32 * 1e-6  # SERVO_OUTPUT_RAW.time_usec is uint32: wraps every 71.6 min
STATUSTEXT_HISTORY = 200
GROUND_TRUTH_COMPONENT = 25  # MAV_COMP_ID_USER1: the SITL's truth rig (sitl/autopilot/truth.py)


@dataclasses.dataclass(frozen=True, slots=True)
class Attitude:
    """ATTITUDE: Euler angles of FRD body in NED (rad; roll + right wing down, pitch + nose up, yaw + clockwise
    seen from above, from north) and body rates (rad/s, FRD)."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_rad_s: float
    pitchspeed_rad_s: float
    yawspeed_rad_s: float


@dataclasses.dataclass(frozen=True, slots=True)
class AttitudeQuaternion:
    """ATTITUDE_QUATERNION: q_wxyz rotates FRD body vectors into NED; rates_frd_rad_s body rates (rad/s)."""

    q_wxyz: tuple[float, float, float, float]
    rates_frd_rad_s: Vec3


@dataclasses.dataclass(frozen=True, slots=True)
class LocalPosition:
    """LOCAL_POSITION_NED: position (m) and velocity (m/s) in NED from the EKF origin (down positive)."""

    pos_ned_m: Vec3
    vel_ned_m_s: Vec3


@dataclasses.dataclass(frozen=True, slots=True)
class ServoOutput:
    """SERVO_OUTPUT_RAW: servo1..servo16 pulse widths (us; 0 = no pulse). port: the output bank."""

    pwm_us: tuple[int, ...]
    port: int = 0


@dataclasses.dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """ATTITUDE_TARGET: the autopilot's own attitude target; `thrust` the normalized collective throttle its
    attitude controller is given (before the angle boost: ArduPilot's get_throttle_in), in any mode: in a hover
    the pilot flies, the throttle that holds the real vehicle."""

    thrust: float


@dataclasses.dataclass(frozen=True, slots=True)
class VehicleStatus:
    """The autopilot's HEARTBEAT (component 1 of the vehicle system; other heartbeats are ignored)."""

    autopilot: int  # MAV_AUTOPILOT: 3 ArduPilot, 12 PX4
    vehicle_type: int  # MAV_TYPE
    base_mode: int
    custom_mode: int
    system_status: int  # MAV_STATE
    armed: bool  # base_mode & MAV_MODE_FLAG_SAFETY_ARMED


@dataclasses.dataclass(frozen=True, slots=True)
class LoadCell:
    """NAMED_VALUE_FLOAT "TIPF" from the load-cell board: axial force at the tip (N, positive = pushing)."""

    force_n: float


@dataclasses.dataclass(frozen=True, slots=True)
class GroundTruth:
    """The truth rig (component 25): DEBUG_FLOAT_ARRAY "CTRUTH", `data` = force the tip exerts on the target
    (NED, N, three floats), penetration (m), normal force (N), sliding (1 = sliding); see sitl/autopilot/truth.py.
    None before the first sample. For logging and scoring only: the companion must not fly on it."""

    force_ned_n: Vec3 | None
    penetration_m: float | None
    normal_force_n: float | None
    slipping: bool | None


@dataclasses.dataclass(frozen=True, slots=True)
class StatusText:
    severity: int  # MAV_SEVERITY: 0 emergency .. 7 debug
    text: str
    t_mono_s: float
    source: tuple[int, int]  # (system, component)


@dataclasses.dataclass(frozen=True, slots=True)
class Stamped(Generic[T]):
    value: T
    t_mono_s: float  # companion monotonic receive time, s
    t_vehicle_s: float | None  # sender's stamp (time since its boot), s; None when the message has none
    gap_s: float = 0.0  # vehicle time since the kind's previous sample taken (an outage's length, closed by this one)


@dataclasses.dataclass(frozen=True, slots=True)
class Age:
    wall_s: float  # now - receive time
    vehicle_s: float | None  # newest vehicle time - sample stamp; None when either is unknown
    gap_s: float = 0.0  # the vehicle time between the sample and its predecessor (the outage it closed)


@dataclasses.dataclass(frozen=True, slots=True)
class Rejection:
    """A message dropped for a non-finite value: when it came and which field."""

    t_mono_s: float
    t_vehicle_s: float | None
    field: str


@dataclasses.dataclass(frozen=True, slots=True)
class TelemetrySources:
    """Which MAVLink components the telemetry comes from."""

    vehicle_system: int = 1
    autopilot_component: int = 1
    load_cell_component: int = 158
    ground_truth_component: int = GROUND_TRUTH_COMPONENT

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 255:
                raise ValueError(f"TelemetrySources.{f.name} = {v!r} must be an integer in [1, 255]")

    @classmethod
    def for_link(
        cls, link: LinkConfig, load_cell_component: int = 158, ground_truth_component: int = GROUND_TRUTH_COMPONENT
    ) -> TelemetrySources:
        """The sources of the vehicle whose flight controller the link is configured for
        (`autopilot_system`/`autopilot_component`); the load cell and the truth rig are components of that
        same system."""
        system, component = int(link.autopilot_system), int(link.autopilot_component)
        return cls(system, component, load_cell_component, ground_truth_component)


# the truth rig's one frame a sample (the SITL sends it: sitl/autopilot/truth.py)
TRUTH_NAME = "CTRUTH"  # DEBUG_FLOAT_ARRAY.name
TRUTH_ARRAY_ID = 1
TRUTH_FIELDS = ("fx", "fy", "fz", "pen", "fn", "slip")  # the first len(TRUTH_FIELDS) of its 58 `data` floats


def _first_non_finite(names: tuple[str, ...], values: tuple[float, ...]) -> str | None:
    for name, v in zip(names, values, strict=True):
        if not math.isfinite(v):
            return name
    return None


CLOCK_JUMP_S = 0.25  # an autopilot stamp this far past the vehicle time waits for the next sample to confirm it
CLOCK_RESET_SAMPLES = 3  # successive samples this many, behind a kind's clock and each newer: the clock restarted


@dataclasses.dataclass
class SampleClock:
    """One kind's clock: the newest stamp taken (s), and what `admit` needs to tell a jump ahead and a restart."""

    newest_s: float | None = None
    pending_s: float | None = None  # a stamp more than CLOCK_JUMP_S ahead, waiting for the next to confirm it
    behind_s: float | None = None  # the newest of the run of samples behind newest_s
    behind_n: int = 0

    def admit(self, t_s: float, ceiling_s: float | None) -> bool | None:
        """True: `t_s` moves the clock on (news). False: a duplicate or an overtaken sample. None: a stamp past
        `ceiling_s` (s; None: no ceiling) not (yet) confirmed by the next sample."""
        n = self.newest_s
        if n is None or (t_s > n and (ceiling_s is None or t_s <= ceiling_s)):
            return self._take(t_s)
        if t_s > n:
            p = self.pending_s
            if p is not None and p < t_s <= p + CLOCK_JUMP_S:
                return self._take(t_s)
            self.pending_s = t_s
            return None
        if t_s == n:
            return False
        b = self.behind_s
        self.behind_n = self.behind_n + 1 if self.behind_n and b is not None and t_s > b else 1
        self.behind_s = t_s
        return self._take(t_s) if self.behind_n >= CLOCK_RESET_SAMPLES else False

    def _take(self, t_s: float) -> bool:
        self.newest_s = t_s
        self.pending_s = self.behind_s = None
        self.behind_n = 0
        return True


LATENESS_WINDOW_S = 10.0  # the smallest receive-minus-stamp offset of this much vehicle time is the on-time one


class Lateness:
    """How much later than the best of the last `window_s` (vehicle time) a stream's samples arrive (s)."""

    def __init__(self, window_s: float = LATENESS_WINDOW_S) -> None:
        self.window_s = window_s
        self._best: collections.deque[tuple[float, float]] = collections.deque()  # (stamp, offset), offsets rising
        self.late_s = 0.0

    def add(self, t_mono_s: float, t_vehicle_s: float) -> float:
        offset = t_mono_s - t_vehicle_s
        best = self._best
        while best and best[-1][1] >= offset:  # never the minimum again while this one is in the window
            best.pop()
        best.append((t_vehicle_s, offset))
        while best[0][0] < t_vehicle_s - self.window_s:
            best.popleft()
        self.late_s = offset - best[0][1]
        return self.late_s

    def reset(self) -> None:
        self._best.clear()
        self.late_s = 0.0


# stamped by the autopilot
_VEHICLE_CLOCK_KINDS = (ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION, SERVO_OUTPUT, ATTITUDE_TARGET)


class Telemetry:
    """The latest sample of each kind, with ages, non-finite rejection and the STATUSTEXT history."""

    def __init__(self, sources: TelemetrySources | None = None) -> None:
        self.sources = sources if sources is not None else TelemetrySources()
        self._latest: dict[str, Stamped[Any]] = {}
        self._rejected: dict[str, Rejection] = {}
        self.rejected_non_finite: collections.Counter[str] = collections.Counter()
        self.out_of_order: collections.Counter[str] = collections.Counter()  # duplicates and overtaken samples
        self.clock_jumps: collections.Counter[str] = collections.Counter()  # stamps far ahead, not confirmed
        self._clocks = {kind: SampleClock() for kind in KINDS}
        self._same_since: dict[str, float] = {}  # kind -> stamp of the first of the samples with the held values
        self._position_step_peak_m = 0.0  # see take_position_step_peak
        self._lateness = Lateness()  # of ATTITUDE, the stream the control loop runs on
        self.statustexts: collections.deque[StatusText] = collections.deque(maxlen=STATUSTEXT_HISTORY)
        self.vehicle_time_s: float | None = None  # newest autopilot time stamp seen, s
        s = self.sources
        self._autopilot: dict[str, Callable[[Any, float], str | None]] = {
            "ATTITUDE": self._attitude,
            "ATTITUDE_QUATERNION": self._attitude_quaternion,
            "LOCAL_POSITION_NED": self._local_position,
            "SERVO_OUTPUT_RAW": self._servo_output,
            "ATTITUDE_TARGET": self._attitude_target,
            "HEARTBEAT": self._heartbeat,
        }
        self._components = {s.load_cell_component: self._load_cell, s.ground_truth_component: self._ground_truth}

    # ---- queries ---------------------------------------------------------------------------------------------

    def latest(self, kind: str) -> Stamped[Any] | None:
        """The newest accepted sample of `kind` (one of KINDS), or None before the first."""
        self._check_kind(kind)
        return self._latest.get(kind)

    def last_rejected(self, kind: str) -> Rejection | None:
        self._check_kind(kind)
        return self._rejected.get(kind)

    def age_s(self, kind: str, now_mono_s: float) -> Age | None:
        """Ages of the newest sample of `kind` (None before the first)."""
        sample = self.latest(kind)
        if sample is None:
            return None
        vehicle = None
        if sample.t_vehicle_s is not None and self.vehicle_time_s is not None:
            vehicle = max(self.vehicle_time_s - sample.t_vehicle_s, 0.0)
        return Age(now_mono_s - sample.t_mono_s, vehicle, sample.gap_s)

    def frozen_s(self, kind: str) -> float:
        """How long (vehicle time, s) the samples of `kind` have carried the held sample's values bit for bit: 0
        while they change (a real estimator never repeats), growing while a hung one repeats itself."""
        sample = self.latest(kind)
        since = self._same_since.get(kind)
        if sample is None or since is None or sample.t_vehicle_s is None:
            return 0.0
        return sample.t_vehicle_s - since

    @property
    def late_s(self) -> float:
        """How much later (s) the newest ATTITUDE arrived than the on-time ones of the last LATENESS_WINDOW_S."""
        return self._lateness.late_s

    def take_position_step_peak(self) -> float:
        """The largest step (m) of a LOCAL_POSITION_NED sample off where its predecessor's position and the two
        samples' mean velocity put it, since the last call (which this one resets): ~mm for a real estimator, the
        jump itself for an estimator reset or a motion-capture glitch. Samples more than CLOCK_JUMP_S apart are
        not compared."""
        peak, self._position_step_peak_m = self._position_step_peak_m, 0.0
        return peak

    def is_fresh(self, kind: str, now_mono_s: float, max_age_s: float) -> bool:
        """A sample exists and both its ages (the vehicle-time one when known) are within `max_age_s` (s)."""
        age = self.age_s(kind, now_mono_s)
        if age is None:
            return False
        return age.wall_s <= max_age_s and (age.vehicle_s is None or age.vehicle_s <= max_age_s)

    @staticmethod
    def _check_kind(kind: str) -> None:
        if kind not in KINDS:
            raise ValueError(f"telemetry kind {kind!r} unknown; kinds: {', '.join(KINDS)}")

    # ---- update ----------------------------------------------------------------------------------------------

    def update(self, frame: Frame) -> str | None:
        """Decode one received frame; returns the kind it updated ("statustext" for a STATUSTEXT), or None
        (sent frames, other messages, other systems, rejected samples)."""
        if frame.direction != "rx":
            return None
        msg = frame.msg
        s = self.sources
        if msg.get_srcSystem() != s.vehicle_system:
            return None
        mtype = msg.get_type()
        component = msg.get_srcComponent()
        if mtype == "STATUSTEXT":
            self.statustexts.append(
                StatusText(int(msg.severity), str(msg.text), frame.t_mono_s, (s.vehicle_system, component))
            )
            return STATUSTEXT
        if component == s.autopilot_component:
            handler = self._autopilot.get(mtype)
            return None if handler is None else handler(msg, frame.t_mono_s)
        handler2 = self._components.get(component)
        return None if handler2 is None else handler2(msg, frame.t_mono_s)

    def _admit(self, kind: str, t_vehicle_s: float) -> bool:
        """Whether a sample stamped `t_vehicle_s` is news for `kind` (its clock moves on); counts what is not."""
        clock = self._clocks[kind]
        ceiling = None  # the rig's own clock is not the autopilot's: its stamps are not held to the vehicle time
        if kind in _VEHICLE_CLOCK_KINDS:
            known = [t for t in (clock.newest_s, self.vehicle_time_s) if t is not None]
            ceiling = max(known) + CLOCK_JUMP_S if known else None
        verdict = clock.admit(t_vehicle_s, ceiling)
        if verdict is None:
            self.clock_jumps[kind] += 1
            return False
        if not verdict:
            self.out_of_order[kind] += 1
            return False
        if kind in _VEHICLE_CLOCK_KINDS:
            times = [c.newest_s for k, c in self._clocks.items() if k in _VEHICLE_CLOCK_KINDS]
            self.vehicle_time_s = max(t for t in times if t is not None)
        return True

    def _store(self, kind: str, value: Any, t_mono_s: float, t_vehicle_s: float | None) -> str:
        held = self._latest.get(kind)
        if t_vehicle_s is not None and (held is None or held.value != value or kind not in self._same_since):
            self._same_since[kind] = t_vehicle_s
        gap = 0.0
        if held is not None and held.t_vehicle_s is not None and t_vehicle_s is not None:
            gap = max(0.0, t_vehicle_s - held.t_vehicle_s)
        self._latest[kind] = Stamped(value, t_mono_s, t_vehicle_s, gap)
        return kind

    def _reject(self, kind: str, field: str, t_mono_s: float, t_vehicle_s: float | None) -> None:
        self.rejected_non_finite[kind] += 1
        self._rejected[kind] = Rejection(t_mono_s, t_vehicle_s, field)

    def _attitude(self, m: Any, t: float) -> str | None:
        tv = m.time_boot_ms * 1e-3
        before = self._clocks[ATTITUDE].newest_s
        if not self._admit(ATTITUDE, tv):
            return None
        if before is not None and tv < before:  # the autopilot's clock restarted: the old offsets say nothing
            self._lateness.reset()
        self._lateness.add(t, tv)
        names = ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")
        values = (m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed)
        bad = _first_non_finite(names, values)
        if bad is not None:
            self._reject(ATTITUDE, bad, t, tv)
            return None
        return self._store(ATTITUDE, Attitude(*(float(v) for v in values)), t, tv)

    def _attitude_quaternion(self, m: Any, t: float) -> str | None:
        tv = m.time_boot_ms * 1e-3
        if not self._admit(ATTITUDE_QUATERNION, tv):
            return None
        names = ("q1", "q2", "q3", "q4", "rollspeed", "pitchspeed", "yawspeed")
        values = (m.q1, m.q2, m.q3, m.q4, m.rollspeed, m.pitchspeed, m.yawspeed)
        bad = _first_non_finite(names, values)
        if bad is not None:
            self._reject(ATTITUDE_QUATERNION, bad, t, tv)
            return None
        v = tuple(float(x) for x in values)
        return self._store(ATTITUDE_QUATERNION, AttitudeQuaternion((v[0], v[1], v[2], v[3]), (v[4], v[5], v[6])), t, tv)

    def _local_position(self, m: Any, t: float) -> str | None:
        tv = m.time_boot_ms * 1e-3
        if not self._admit(LOCAL_POSITION, tv):
            return None
        names = ("x", "y", "z", "vx", "vy", "vz")
        values = (m.x, m.y, m.z, m.vx, m.vy, m.vz)
        bad = _first_non_finite(names, values)
        if bad is not None:
            self._reject(LOCAL_POSITION, bad, t, tv)
            return None
        v = tuple(float(x) for x in values)
        held = self._latest.get(LOCAL_POSITION)
        if held is not None and held.t_vehicle_s is not None and 0.0 < tv - held.t_vehicle_s <= CLOCK_JUMP_S:
            dt, (p0, u0) = tv - held.t_vehicle_s, (held.value.pos_ned_m, held.value.vel_ned_m_s)
            step = math.sqrt(sum((v[i] - p0[i] - 0.5 * (u0[i] + v[3 + i]) * dt) ** 2 for i in range(3)))
            self._position_step_peak_m = max(self._position_step_peak_m, step)
        return self._store(LOCAL_POSITION, LocalPosition((v[0], v[1], v[2]), (v[3], v[4], v[5])), t, tv)

    def _attitude_target(self, m: Any, t: float) -> str | None:
        return self._scalar(ATTITUDE_TARGET, t, m.time_boot_ms * 1e-3, m.thrust, "thrust", AttitudeTarget)

    def _scalar(
        self, kind: str, t: float, tv: float, value: float, field: str, make: Callable[[float], Any]
    ) -> str | None:
        """A one-number sample: admitted on its clock, rejected (and counted) when not finite."""
        if not self._admit(kind, tv):
            return None
        if not math.isfinite(value):
            self._reject(kind, field, t, tv)
            return None
        return self._store(kind, make(float(value)), t, tv)

    def _servo_output(self, m: Any, t: float) -> str | None:
        tv = m.time_usec * 1e-6
        if self.vehicle_time_s is not None and self.vehicle_time_s - tv > 0.5 * _SERVO_TIME_WRAP_S:
            tv += round((self.vehicle_time_s - tv) / _SERVO_TIME_WRAP_S) * _SERVO_TIME_WRAP_S  # unwrap uint32 us
        if not self._admit(SERVO_OUTPUT, tv):
            return None
        pwm = tuple(int(getattr(m, f"servo{i}_raw")) for i in range(1, 17))
        return self._store(SERVO_OUTPUT, ServoOutput(pwm, int(m.port)), t, tv)

    def _heartbeat(self, m: Any, t: float) -> str:
        status = VehicleStatus(
            int(m.autopilot),
            int(m.type),
            int(m.base_mode),
            int(m.custom_mode),
            int(m.system_status),
            bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
        )
        return self._store(VEHICLE_STATUS, status, t, None)

    def _load_cell(self, m: Any, t: float) -> str | None:
        if m.get_type() != "NAMED_VALUE_FLOAT" or str(m.name) != "TIPF":
            return None
        return self._scalar(LOAD_CELL, t, m.time_boot_ms * 1e-3, m.value, "TIPF", LoadCell)

    def _ground_truth(self, m: Any, t: float) -> str | None:
        if m.get_type() != "DEBUG_FLOAT_ARRAY" or str(m.name) != TRUTH_NAME:
            return None  # e.g. the rig's HEARTBEAT
        tv = m.time_usec * 1e-6
        if not self._admit(GROUND_TRUTH, tv):
            return None
        fx, fy, fz, pen, fn, slip = m.data[:6]
        bad = _first_non_finite(TRUTH_FIELDS, (fx, fy, fz, pen, fn, slip))
        if bad is not None:
            self._reject(GROUND_TRUTH, bad, t, tv)
            return None
        truth = GroundTruth((float(fx), float(fy), float(fz)), float(pen), float(fn), slip >= 0.5)
        return self._store(GROUND_TRUTH, truth, t, tv)

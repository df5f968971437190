"""Scheduled faults of the telemetry, the vehicle and the target (issue 15's fault injection; the link's own faults
are sitl/linkfaults.py). The SITL config's `faults:` is a list, each entry timed on simulation time:

```yaml
faults:
  - {kind: telemetry_nan, start_s: 35.3, duration_s: 0.3}
  - {kind: motor_weak, start_s: 35.3, motor: 2, thrust_scale: 0.85}   # duration_s null (the default): to the end
```

Each kind, what it does from `start_s` for `duration_s`, and [its own keys]:
- telemetry_freeze: ATTITUDE, ATTITUDE_QUATERNION and LOCAL_POSITION_NED repeat the values they had at the start
  while their stamps go on (a hung estimator).
- telemetry_nan: the same messages' value fields are NaN.
- position_jump: LOCAL_POSITION_NED's position is shifted (an estimator reset, or a motion-capture glitch that
  stays): what the companion is told, not where the vehicle is. [offset_ned_m]
- motor_weak: one motor gives `thrust_scale` of its thrust (a damaged propeller). [motor, thrust_scale]
- battery_sag: every motor's thrust falls by `thrust_loss_per_s` of itself each second. [thrust_loss_per_s]
- servo_stuck: the arm servo stays where it was at the start, whatever it is commanded.
- servo_slow: the arm servo's rate limit is `rate_scale` of itself. [rate_scale]
- target_tilt: the target plane turns about its horizontal line through its point by `tilt_deg` at
  `tilt_rate_deg_s` (positive: steeper), and stays turned. [tilt_deg, tilt_rate_deg_s]
- friction_drop: the tip's friction coefficient against the target is `friction` (a wet patch). [friction]
- autopilot_land: at `start_s` a ground station commands LAND (MAV_CMD_NAV_LAND, as from system 255 on a link of
  its own): the autopilot takes the vehicle and lands it where it is; the companion hears of the mode change from
  the next HEARTBEAT (up to 1 s on). `duration_s` plays no part.

When a fault starts and when it ends, the truth rig (the ground-truth component, not part of the vehicle) sends a
STATUSTEXT "SIM fault <kind> on" / "... off", so the companion's log holds the fault beside its reaction; the SITL
logs the same line. The written outcome of each fault, shown by tests/test_faults.py, is in that module's
docstring. Faults act on the simulation itself, so `uam sitl` applies them over UDP as well as in-process.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.control.params import param, validate
from sitl.physics.presets import as_vec3

Vec3 = tuple[float, float, float]

# kind -> the keys of its own (every kind also takes kind, start_s, duration_s)
FAULT_KINDS: Mapping[str, tuple[str, ...]] = {
    "telemetry_freeze": (),
    "telemetry_nan": (),
    "position_jump": ("offset_ned_m",),
    "motor_weak": ("motor", "thrust_scale"),
    "battery_sag": ("thrust_loss_per_s",),
    "servo_stuck": (),
    "servo_slow": ("rate_scale",),
    "target_tilt": ("tilt_deg", "tilt_rate_deg_s"),
    "friction_drop": ("friction",),
    "autopilot_land": (),
}
_COMMON = ("kind", "start_s", "duration_s")
_TELEMETRY_KINDS = ("telemetry_freeze", "telemetry_nan", "position_jump")
_FAULTED_MESSAGES = ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")


@dataclasses.dataclass(frozen=True, slots=True)
class Fault:
    """One scheduled fault; the keys that are not its kind's keep their defaults (and are refused if given)."""

    kind: str
    start_s: float = param(0.0, unit="s", min=0.0, max=1e6, doc="simulation time the fault starts")
    duration_s: float | None = None  # how long it lasts (s); None: to the end of the run
    offset_ned_m: Vec3 = (0.5, 0.0, 0.0)  # position_jump: the shift of the reported position, NED (m)
    motor: int = param(1, unit="-", min=1, max=4, doc="motor_weak: which motor (1..4, ArduPilot's numbering)")
    thrust_scale: float = param(0.85, unit="-", min=0.0, max=1.0, doc="motor_weak: share of its thrust it keeps")
    thrust_loss_per_s: float = param(
        0.01, unit="1/s", min=0.0, max=0.5, doc="battery_sag: share of the thrust lost per second"
    )
    rate_scale: float = param(
        0.1, unit="-", min=0.0, min_exclusive=True, max=1.0, doc="servo_slow: share of the rate limit left"
    )
    tilt_deg: float = param(10.0, unit="deg", min=-45.0, max=45.0, doc="target_tilt: how far the plane turns")
    tilt_rate_deg_s: float = param(
        5.0, unit="deg/s", min=0.0, min_exclusive=True, max=180.0, doc="target_tilt: how fast it turns"
    )
    friction: float = param(0.05, unit="-", min=0.0, max=2.0, doc="friction_drop: the tip's friction coefficient")

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"Fault.kind = {self.kind!r}; allowed: {', '.join(FAULT_KINDS)}")
        if isinstance(self.motor, bool) or not isinstance(self.motor, int):
            raise ValueError(f"Fault.motor = {self.motor!r}: an integer 1..4")
        validate(self)
        d = self.duration_s
        if d is not None and (isinstance(d, bool) or not isinstance(d, int | float) or not 0.0 < d <= 1e6):
            raise ValueError(f"Fault.duration_s = {d!r}: a time > 0 s, or null for the rest of the run")
        object.__setattr__(self, "offset_ned_m", as_vec3("Fault", "offset_ned_m", self.offset_ned_m))

    @property
    def end_s(self) -> float:
        return math.inf if self.duration_s is None else self.start_s + self.duration_s

    def describe(self) -> str:
        own = ", ".join(f"{k} {getattr(self, k)}" for k in FAULT_KINDS[self.kind])
        span = "to the end" if self.duration_s is None else f"for {self.duration_s:g} s"
        return f"{self.kind} at {self.start_s:g} s {span}" + (f" ({own})" if own else "")


def faults_from_raw(raw: Any) -> tuple[Fault, ...]:
    """The `faults:` list of a SITL config (None: none); a bad entry raises ValueError naming it."""
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ValueError(f"faults = {raw!r}: expected a list of fault mappings (kind, start_s, ...)")
    out = []
    for i, entry in enumerate(raw):
        where = f"faults[{i}]"
        if not isinstance(entry, Mapping):
            raise ValueError(f"{where} = {entry!r}: expected a mapping with kind, start_s, ...")
        kind = entry.get("kind")
        if kind not in FAULT_KINDS:
            raise ValueError(f"{where}.kind = {kind!r}; allowed: {', '.join(FAULT_KINDS)}")
        allowed = _COMMON + FAULT_KINDS[kind]
        unknown = sorted(set(entry) - set(allowed))
        if unknown:
            names = ", ".join(map(str, unknown))
            raise ValueError(f"{where}: key(s) {names} not of {kind}; its keys: {', '.join(allowed)}")
        try:
            out.append(Fault(**entry))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None
    return tuple(out)


class FaultInjector:
    """Applies the faults to one SITL run: `world_step` before each physics step (vehicle and target faults),
    `servo_command` on the arm's command, `message` on each outgoing autopilot message (telemetry faults).
    `announcements` are the STATUSTEXT messages due (the server sends them from the rig's component)."""

    def __init__(self, faults: Sequence[Fault], world: Any) -> None:
        self.faults = tuple(faults)
        self.world = world
        self._on = [False] * len(self.faults)
        self._done = [False] * len(self.faults)
        self.announcements: list[mavlink.MAVLink_statustext_message] = []
        self.log_lines: list[str] = []
        self._frozen: dict[str, Any] = {}  # message type -> the message held by telemetry_freeze
        self._servo_held: float | None = None
        self._base_rate = None
        self._base_mu: float | None = None
        self._base_normal: Vec3 | None = None
        self._scales = [1.0, 1.0, 1.0, 1.0]
        self._next_s = min((f.start_s for f in self.faults), default=math.inf)
        self.telemetry_active = False
        self.servo_active = False
        self._continuous = False  # a fault that changes the world every step while on
        self.land_commands = 0  # autopilot_land faults started and not yet handed to the flight controller

    # ---- the schedule ------------------------------------------------------------------------------------------

    def world_step(self, t_s: float) -> None:
        """Before the physics step at simulation time `t_s`."""
        if t_s < self._next_s and not self._continuous:
            return
        for i, f in enumerate(self.faults):
            if self._done[i]:
                continue
            if not self._on[i] and t_s >= f.start_s:
                self._on[i] = True
                self._start(f, t_s)
            if self._on[i] and t_s >= f.end_s:
                self._on[i] = False
                self._done[i] = True
                self._stop(f, t_s)
        active = [f for i, f in enumerate(self.faults) if self._on[i]]
        self.telemetry_active = any(f.kind in _TELEMETRY_KINDS for f in active)
        self.servo_active = any(f.kind == "servo_stuck" for f in active)
        self._continuous = any(f.kind in ("battery_sag", "target_tilt") for f in active)
        for f in active:
            if f.kind == "battery_sag":
                self._apply_thrust(t_s)
            elif f.kind == "target_tilt":
                self._tilt(f, t_s)
        pending = [t for i, f in enumerate(self.faults) if not self._done[i] for t in (f.start_s, f.end_s) if t > t_s]
        self._next_s = min(pending, default=math.inf)

    def _announce(self, f: Fault, what: str, t_s: float) -> None:
        text = f"SIM fault {f.kind} {what}"
        self.announcements.append(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_WARNING, text.encode()))
        self.log_lines.append(f"{text} at {t_s:.3f} s: {f.describe()}")

    def _start(self, f: Fault, t_s: float) -> None:
        self._announce(f, "on", t_s)
        w = self.world
        if f.kind == "telemetry_freeze":
            self._frozen = {}
        elif f.kind in ("motor_weak", "battery_sag"):
            self._apply_thrust(t_s)
        elif f.kind == "servo_stuck":
            self._servo_held = w.servo.angle_rad
        elif f.kind == "servo_slow":
            self._base_rate = w.servo.rate_limit_rad_s
            w.servo.rate_limit_rad_s = self._base_rate * f.rate_scale
        elif f.kind == "target_tilt":
            self._base_normal = w.target_normal_ned
        elif f.kind == "friction_drop":
            self._base_mu = w.target_friction
            w.target_friction = f.friction
        elif f.kind == "autopilot_land":
            self.land_commands += 1  # the server hands it to the flavour (sitl/server.py `_step_faults`)

    def _stop(self, f: Fault, t_s: float) -> None:
        self._announce(f, "off", t_s)
        w = self.world
        if f.kind in ("motor_weak", "battery_sag"):
            self._apply_thrust(t_s, ended=f)
        elif f.kind == "servo_stuck":
            self._servo_held = None
        elif f.kind == "servo_slow" and self._base_rate is not None:
            w.servo.rate_limit_rad_s = self._base_rate
        elif f.kind == "friction_drop" and self._base_mu is not None:
            w.target_friction = self._base_mu
        # a tilted target stays where it turned to (the tilt is the fault's end state, like a retreat)

    # ---- vehicle and target ------------------------------------------------------------------------------------

    def _apply_thrust(self, t_s: float, ended: Fault | None = None) -> None:
        scales = [1.0, 1.0, 1.0, 1.0]
        for i, f in enumerate(self.faults):
            if not self._on[i] or f is ended:
                continue
            if f.kind == "motor_weak":
                scales[f.motor - 1] *= f.thrust_scale
            elif f.kind == "battery_sag":
                keep = max(0.0, 1.0 - f.thrust_loss_per_s * (min(t_s, f.end_s) - f.start_s))
                scales = [s * keep for s in scales]
        if scales != self._scales:
            self._scales = scales
            self.world.rotors.set_thrust_scales(scales)

    def _tilt(self, f: Fault, t_s: float) -> None:
        n0 = self._base_normal
        if n0 is None:
            return
        angle = math.radians(math.copysign(min(abs(f.tilt_deg), f.tilt_rate_deg_s * (t_s - f.start_s)), f.tilt_deg))
        # turn n0 about the plane's horizontal line: the axis h = z x n0 (normalised); a vertical normal (a floor)
        # turns about east
        hx, hy = -n0[1], n0[0]
        norm = math.hypot(hx, hy)
        hx, hy = (hx / norm, hy / norm) if norm > 1e-9 else (0.0, 1.0)
        c, s = math.cos(angle), math.sin(angle)
        # Rodrigues about h = (hx, hy, 0): n = n0 c + (h x n0) s + h (h . n0)(1 - c)
        cx, cy, cz = hy * n0[2], -hx * n0[2], hx * n0[1] - hy * n0[0]
        dot = hx * n0[0] + hy * n0[1]
        self.world.set_target_normal(
            (n0[0] * c + cx * s + hx * dot * (1 - c), n0[1] * c + cy * s + hy * dot * (1 - c), n0[2] * c + cz * s)
        )

    def servo_command(self, angle_cmd_rad: float) -> float:
        """The arm servo's command as the servo obeys it (the held angle while it is stuck)."""
        held = self._servo_held
        return angle_cmd_rad if held is None else held

    # ---- telemetry ---------------------------------------------------------------------------------------------

    def message(self, msg: Any) -> Any:
        """An outgoing autopilot message as the faults leave it (a new object where changed)."""
        mtype = msg.get_type()
        if mtype not in _FAULTED_MESSAGES:
            return msg
        for i, f in enumerate(self.faults):
            if not self._on[i]:
                continue
            if f.kind == "telemetry_freeze":
                held = self._frozen.setdefault(mtype, msg)
                msg = _with_fields(msg, {k: getattr(held, k) for k in _value_fields(mtype)})
            elif f.kind == "telemetry_nan":
                msg = _with_fields(msg, {k: math.nan for k in _value_fields(mtype)})
            elif f.kind == "position_jump" and mtype == "LOCAL_POSITION_NED":
                o = f.offset_ned_m
                msg = _with_fields(msg, {"x": msg.x + o[0], "y": msg.y + o[1], "z": msg.z + o[2]})
        return msg


def _value_fields(mtype: str) -> tuple[str, ...]:
    """The fields a telemetry fault changes: every one but the time stamp."""
    return {
        "ATTITUDE": ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"),
        "ATTITUDE_QUATERNION": ("q1", "q2", "q3", "q4", "rollspeed", "pitchspeed", "yawspeed"),
        "LOCAL_POSITION_NED": ("x", "y", "z", "vx", "vy", "vz"),
    }[mtype]


def _with_fields(msg: Any, changes: Mapping[str, Any]) -> Any:
    """A copy of pymavlink message `msg` with `changes` (the original may be sent as it is elsewhere)."""
    values = {name: getattr(msg, name) for name in msg.get_fieldnames()}
    values.update(changes)
    return type(msg)(**values)

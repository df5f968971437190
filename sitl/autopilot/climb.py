"""Vertical-speed loop and ArduPilot's level-and-hold fallback after the attitude target times out.

Signs: climb rate is positive up (= -vel_down); throttle is the normalized collective thrust 0..1.

ArduPilot (ModeGuided::angle_control_run) on a GUID_TIMEOUT: the attitude demand becomes level with
the current target's yaw and zero body rates, the climb rate zero, and the z controller is
re-initialised (init_z_controller: position target = current altitude, integrator set so that the
output starts at the current throttle, i.e. a bumpless switch). The z controller holds that altitude
through a sqrt-controlled climb-rate target and applies angle boost. The reference capture: target
roll < 1 deg within 0.25 s, altitude within 0.04 m, thrust 0.364-0.369 on a 0.369 hover.

The vertical loop here is a PID on climb rate with a hover-throttle feed-forward (ArduPilot's
velocity P -> acceleration PID -> throttle cascade collapsed into one loop, without an accelerometer
input); the gains are in throttle units per m/s, so on a vehicle with 4 T_max / m = 26.7 m/s^2 per
unit throttle (x680) kp = 0.25 is a 6.7 1/s velocity loop and ki = 0.5 a 13 1/s^2 altitude stiffness
(damping about 0.9), close to ArduPilot's defaults (PSC_VELZ_P 5, PSC_ACCZ_P 0.5, PSC_ACCZ_I 1).
"""

from __future__ import annotations

import dataclasses
import math

from companion.control.params import param, validate
from sitl.autopilot.attitude import (
    quat_from_rotation_vector,
    quat_normalize,
    sqrt_controller,
    yaw_of,
)
from sitl.autopilot.types import AttitudeDemand
from sitl.physics.types import Quat


@dataclasses.dataclass(frozen=True, slots=True)
class ClimbRateParams:
    """PID on climb rate -> throttle, plus the altitude-hold P of the fallback."""

    kp: float = param(0.25, unit="throttle/(m/s)", min=0.0, max=2.0, doc="climb-rate P")
    ki: float = param(0.5, unit="throttle/m", min=0.0, max=5.0, doc="climb-rate I (integral of rate error)")
    kd: float = param(0.01, unit="throttle/(m/s^2)", min=0.0, max=0.5, doc="D on the measured climb acceleration")
    imax: float = param(0.8, unit="throttle", min=0.0, max=1.0, doc="integrator limit (PSC_ACCZ_IMAX / 1000)")
    filt_d_hz: float = param(20.0, unit="Hz", min=0.0, max=200.0, doc="low-pass on the D term, 0 = off")
    throttle_min: float = param(0.0, unit="throttle", min=0.0, max=1.0, doc="lowest throttle output")
    throttle_max: float = param(1.0, unit="throttle", min=0.0, max=1.0, doc="highest throttle output")
    posz_p: float = param(1.0, unit="1/s", min=0.0, max=10.0, doc="PSC_POSZ_P: altitude error -> climb rate")
    accel_z_max: float = param(2.5, unit="m/s^2", min=0.0, max=20.0, doc="sqrt-controller limit, altitude hold")
    climb_rate_max: float = param(2.5, unit="m/s", min=0.0, max=20.0, doc="largest fallback climb/sink rate")
    angle_boost: bool = True  # ArduPilot's z controller divides the throttle by the tilt cosine

    def __post_init__(self) -> None:
        validate(self)
        if self.throttle_max <= self.throttle_min:
            raise ValueError(
                f"ClimbRateParams.throttle_max = {self.throttle_max!r} must exceed throttle_min = {self.throttle_min!r}"
            )
        if not isinstance(self.angle_boost, bool):
            raise ValueError(f"ClimbRateParams.angle_boost = {self.angle_boost!r} must be true or false")


def _check_finite(where: str, **values: float) -> None:
    for name, v in values.items():
        if not math.isfinite(v):
            raise ValueError(f"{where}: {name} = {v!r} is not finite")


class ClimbRateController:
    """Throttle = hover + kp e + I + D, e = climb target - climb (m/s); anti-windup at the output limits."""

    __slots__ = ("_d", "_last_climb", "integrator", "params")

    def __init__(self, params: ClimbRateParams) -> None:
        self.params = params
        self.integrator = 0.0
        self._d = 0.0
        self._last_climb: float | None = None

    def reset(self, integrator: float = 0.0) -> None:
        """Clear the state; `integrator` (throttle) preloads the I term for a bumpless start."""
        _check_finite("ClimbRateController.reset", integrator=integrator)
        lim = self.params.imax
        self.integrator = max(-lim, min(lim, integrator))
        self._d = 0.0
        self._last_climb = None

    def update(self, dt_s: float, climb_rate_target_m_s: float, vel_down_m_s: float, hover_throttle: float) -> float:
        """Throttle 0..1 for the climb-rate target (m/s, + up) given the measured NED down velocity."""
        isfinite = math.isfinite
        if not (
            isfinite(dt_s) and isfinite(climb_rate_target_m_s) and isfinite(vel_down_m_s) and isfinite(hover_throttle)
        ):  # only then build the keyword arguments for the message
            _check_finite(
                "ClimbRateController.update",
                dt_s=dt_s,
                climb_rate_target_m_s=climb_rate_target_m_s,
                vel_down_m_s=vel_down_m_s,
                hover_throttle=hover_throttle,
            )
        if dt_s <= 0.0:
            raise ValueError(f"ClimbRateController.update: dt_s = {dt_s!r} must be positive")
        if not 0.0 < hover_throttle < 1.0:
            raise ValueError(f"ClimbRateController.update: hover_throttle = {hover_throttle!r} must lie in (0, 1)")
        p = self.params
        dt = 0.1 if 0.1 < dt_s else dt_s  # min(dt_s, 0.1)
        climb = -vel_down_m_s
        err = climb_rate_target_m_s - climb
        d = self._d
        last_climb = self._last_climb
        if last_climb is not None:
            raw = -(climb - last_climb) / dt  # D on the measurement: no kick on a target step
            filt_d_hz = p.filt_d_hz
            a = 1.0 if filt_d_hz <= 0.0 else dt / (dt + 1.0 / (2.0 * math.pi * filt_d_hz))
            self._d = d = d + a * (raw - d)
        self._last_climb = climb
        kp_err = p.kp * err
        kd_d = p.kd * d
        throttle_min, throttle_max = p.throttle_min, p.throttle_max
        integrator = self.integrator
        unsat = hover_throttle + kp_err + integrator + kd_d
        # Integrate unless the output is pinned at a limit in the direction the error pushes.
        if not ((unsat >= throttle_max and err > 0.0) or (unsat <= throttle_min and err < 0.0)):
            imax = p.imax
            integrator = integrator + p.ki * err * dt
            integrator = integrator if integrator < imax else imax  # max(-imax, min(imax, .))
            self.integrator = integrator = integrator if integrator > -imax else -imax
        out = hover_throttle + kp_err + integrator + kd_d
        out = out if out < throttle_max else throttle_max  # max(throttle_min, min(throttle_max, out))
        return out if out > throttle_min else throttle_min


def level_attitude_demand(target_q_wxyz: Quat, throttle: float) -> AttitudeDemand:
    """Level attitude with the yaw of `target_q_wxyz`, zero body rates (ArduPilot's timeout demand)."""
    q = tuple(float(c) for c in target_q_wxyz)
    if len(q) != 4 or not all(math.isfinite(c) for c in q) or all(c == 0.0 for c in q):
        raise ValueError(f"level_attitude_demand: target_q_wxyz = {target_q_wxyz!r} is not a valid quaternion")
    yaw = yaw_of(quat_normalize((q[0], q[1], q[2], q[3])))
    return AttitudeDemand(quat_from_rotation_vector((0.0, 0.0, yaw)), (0.0, 0.0, 0.0), throttle)


def angle_boost(throttle: float, q_body_wxyz: Quat) -> float:
    """ArduPilot's get_throttle_boosted: throttle * clamp(10 cos_tilt, 0, 1) / clamp(cos_tilt, 0.1, 1).

    cos_tilt is the cosine of the BODY's lean (its thrust vector from vertical, = cos_roll cos_pitch): ArduPilot
    takes the inverted factor from the AHRS attitude and the boost factor from _thrust_angle_rad, which
    thrust_vector_rotation_angles sets to the current (body) lean, not the target's; so both are the body's."""
    # up = quat_rotate(q_body_wxyz, (0, 0, -1)), only its z component, inlined operation for operation
    w, x, y, z = q_body_wxyz
    tx = 2.0 * (y * -1.0 - z * 0.0)
    ty = 2.0 * (z * 0.0 - x * -1.0)
    tz = 2.0 * (x * 0.0 - y * 0.0)
    cos_tilt = -(-1.0 + w * tz + (x * ty - y * tx))  # cos of the thrust vector's angle from vertical
    f = 10.0 * cos_tilt
    f = f if f < 1.0 else 1.0  # max(0.0, min(1.0, f))
    inverted_factor = f if f > 0.0 else 0.0
    return throttle * inverted_factor / (0.1 if 0.1 > cos_tilt else cos_tilt)


class LevelHoldFallback:
    """What an ArduPilot flavour does after GUID_TIMEOUT: level (same yaw) and hold the altitude."""

    __slots__ = ("_climb", "_hold_down_m", "_level_q", "active")

    def __init__(self, climb: ClimbRateController) -> None:
        self._climb = climb
        self._hold_down_m = 0.0
        self._level_q: Quat = (1.0, 0.0, 0.0, 0.0)
        self.active = False

    def start(self, target_q_wxyz: Quat, pos_down_m: float, throttle_now: float, hover_throttle: float) -> None:
        """Enter the fallback: level at the target's yaw, hold pos_down_m, start from throttle_now."""
        _check_finite("LevelHoldFallback.start", pos_down_m=pos_down_m, throttle_now=throttle_now)
        self._level_q = level_attitude_demand(target_q_wxyz, throttle_now).q_wxyz
        self._hold_down_m = pos_down_m
        self._climb.reset(throttle_now - hover_throttle)  # init_z_controller: bumpless
        self.active = True

    def stop(self) -> None:
        self.active = False

    @property
    def hold_down_m(self) -> float:
        return self._hold_down_m

    def update(
        self,
        dt_s: float,
        pos_down_m: float,
        vel_down_m_s: float,
        hover_throttle: float,
        q_body_wxyz: Quat,
        boost: bool = True,
    ) -> AttitudeDemand:
        """The attitude demand for this step: level, zero rates, throttle from the altitude hold; `boost`
        False leaves the angle boost out whatever the params say (ArduPilot's ATC_ANGLE_BOOST = 0)."""
        if not self.active:
            raise RuntimeError("LevelHoldFallback.update called before start()")
        _check_finite("LevelHoldFallback.update", pos_down_m=pos_down_m)
        p = self._climb.params
        up_error = pos_down_m - self._hold_down_m  # positive = below the held altitude
        rate = sqrt_controller(up_error, p.posz_p, p.accel_z_max, dt_s)
        rate = max(-p.climb_rate_max, min(p.climb_rate_max, rate))
        throttle = self._climb.update(dt_s, rate, vel_down_m_s, hover_throttle)
        if p.angle_boost and boost:
            throttle = min(p.throttle_max, angle_boost(throttle, q_body_wxyz))
        return AttitudeDemand(self._level_q, (0.0, 0.0, 0.0), throttle)

"""Horizontal position hold: ArduPilot's NE position controller collapsed to what LOITER (sticks centred)
and GUIDED (position target, zero velocity) do while they hold a point. Pure: no clock, no MAVLink.

AC_PosControl::update_NE_controller: position error -> velocity target through the sqrt controller
(PSC_POSXY_P, limited by the acceleration), velocity error -> acceleration through a PI (PSC_VELXY_P,
PSC_VELXY_I), acceleration -> lean angles (accel_NE_to_lean_angles: pitch = atan(-a_forward / g),
roll = atan(a_right cos(pitch) / g)), both limited to the lean angle the mode allows.

Frames: NED positions and velocities (m, m/s), yaw rad (positive clockwise seen from above), angles rad
(roll positive right side down, pitch positive nose up).
"""

from __future__ import annotations

import dataclasses
import math

from companion.control.params import param, validate
from sitl.autopilot.attitude import sqrt_controller

GRAVITY_M_S2 = 9.80665


@dataclasses.dataclass(frozen=True, slots=True)
class PositionHoldGains:
    pos_p: float = param(1.0, unit="1/s", min=0.0, max=5.0, doc="PSC_POSXY_P")
    vel_p: float = param(2.0, unit="1/s", min=0.0, max=10.0, doc="PSC_VELXY_P (m/s^2 per m/s)")
    vel_i: float = param(1.0, unit="1/s^2", min=0.0, max=10.0, doc="PSC_VELXY_I")
    vel_imax_m_s2: float = param(10.0, unit="m/s^2", min=0.0, max=20.0, doc="PSC_VELXY_IMAX / 100")
    speed_max_m_s: float = param(10.0, unit="m/s", min=0.1, max=30.0, doc="WPNAV_SPEED / 100")
    accel_max_m_s2: float = param(2.5, unit="m/s^2", min=0.1, max=20.0, doc="WPNAV_ACCEL / 100")

    def __post_init__(self) -> None:
        validate(self)


class PositionHold:
    """Holds a NE point; `update` returns the (roll, pitch) lean angles in rad."""

    __slots__ = ("_integrator", "target_ne_m")

    def __init__(self) -> None:
        self.target_ne_m: tuple[float, float] = (0.0, 0.0)
        self._integrator: tuple[float, float] = (0.0, 0.0)

    def reset(self, target_ne_m: tuple[float, float]) -> None:
        """Hold `target_ne_m` from now on, integrator cleared (init_NE_controller)."""
        if not all(math.isfinite(v) for v in target_ne_m):
            raise ValueError(f"PositionHold.reset: target_ne_m = {target_ne_m!r} is not finite")
        self.target_ne_m = (float(target_ne_m[0]), float(target_ne_m[1]))
        self._integrator = (0.0, 0.0)

    def update(
        self,
        dt_s: float,
        gains: PositionHoldGains,
        pos_ne_m: tuple[float, float],
        vel_ne_m_s: tuple[float, float],
        yaw_rad: float,
        angle_max_rad: float,
    ) -> tuple[float, float]:
        dt = min(max(dt_s, 0.0), 0.1)
        en, ee = self.target_ne_m[0] - pos_ne_m[0], self.target_ne_m[1] - pos_ne_m[1]
        dist = math.hypot(en, ee)
        speed = min(sqrt_controller(dist, gains.pos_p, gains.accel_max_m_s2, dt), gains.speed_max_m_s)
        vn, ve = (en / dist * speed, ee / dist * speed) if dist > 1e-9 else (0.0, 0.0)
        dvn, dve = vn - vel_ne_m_s[0], ve - vel_ne_m_s[1]
        lim = gains.vel_imax_m_s2
        i_n = min(max(self._integrator[0] + gains.vel_i * dvn * dt, -lim), lim)
        i_e = min(max(self._integrator[1] + gains.vel_i * dve * dt, -lim), lim)
        self._integrator = (i_n, i_e)
        an, ae = gains.vel_p * dvn + i_n, gains.vel_p * dve + i_e
        return accel_to_lean_angles(an, ae, yaw_rad, angle_max_rad)


def accel_to_lean_angles(accel_n: float, accel_e: float, yaw_rad: float, angle_max_rad: float) -> tuple[float, float]:
    """ArduPilot's accel_NE_to_lean_angles: NE acceleration (m/s^2) -> (roll, pitch) rad, each limited."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    forward = accel_n * c + accel_e * s
    right = -accel_n * s + accel_e * c
    pitch = math.atan(-forward / GRAVITY_M_S2)
    roll = math.atan(right * math.cos(pitch) / GRAVITY_M_S2)
    lim = abs(angle_max_rad)
    return min(max(roll, -lim), lim), min(max(pitch, -lim), lim)

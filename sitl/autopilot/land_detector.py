"""The emulated autopilot's land detector (ArduPilot's land_detector.cpp, which the PX4 flavour shares here): the
vehicle state that decides when a flavour may disarm, when "landed" is reported (EXTENDED_SYS_STATE, the spool-down),
and when the vehicle is in the air."""

from __future__ import annotations

import functools
import math

from sitl.physics.types import Vec3


@functools.lru_cache(maxsize=64)  # the loops see only a few distinct steps (400 Hz on 1 kHz physics: two)
def _land_accel_alpha(dt_s: float, cutoff_hz: float) -> float:
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt_s) if dt_s > 0.0 else 0.0


class LandDetector:
    """Landed when the throttle is at its floor, the vehicle is not accelerating and not descending (ArduPilot's).

    ArduPilot (land_detector.cpp): motor at lower limit, |earth accel| (1 Hz low-pass) <= 1 m/s^2, descent
    rate < 1 m/s, all for LAND_DETECTOR_TRIGGER_SEC = 1 s. Takeoff: throttle above half the hover throttle
    with the motors spooled up.
    """

    __slots__ = ("_accel_filt", "_trigger_s", "landed", "timer_s")

    ACCEL_MAX_M_S2 = 1.0
    DESCENT_MAX_M_S = 1.0
    ACCEL_LPF_HZ = 1.0

    def __init__(self, trigger_s: float) -> None:
        self._trigger_s = trigger_s
        self._accel_filt: Vec3 = (0.0, 0.0, 0.0)
        self.landed = True
        self.timer_s = 0.0

    def update(
        self,
        dt_s: float,
        armed: bool,
        spooled_up: bool,
        throttle: float,
        throttle_floor: bool,
        takeoff_throttle: float,
        accel_ned: Vec3,
        vel_down_m_s: float,
    ) -> None:
        a = _land_accel_alpha(dt_s, self.ACCEL_LPF_HZ)
        fx, fy, fz = self._accel_filt
        vx, vy, vz = accel_ned
        fx, fy, fz = fx + a * (vx - fx), fy + a * (vy - fy), fz + a * (vz - fz)
        self._accel_filt = (fx, fy, fz)
        if not armed:
            self.landed, self.timer_s = True, 0.0
            return
        if self.landed:
            self.timer_s = 0.0
            if spooled_up and throttle > takeoff_throttle:
                self.landed = False
            return
        still = math.sqrt(fx * fx + fy * fy + fz * fz) <= self.ACCEL_MAX_M_S2
        if throttle_floor and still and abs(vel_down_m_s) < self.DESCENT_MAX_M_S:
            self.timer_s += dt_s
            if self.timer_s >= self._trigger_s:
                self.landed = True
        else:
            self.timer_s = 0.0

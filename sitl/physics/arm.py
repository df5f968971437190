"""The one-joint arm (SPEC section 3): kinematics in the body frame and the servo model.

Joint axis y_B. Angle `delta` from +x_B, positive = tip downwards, so in FRD the arm points along
(cos delta, 0, sin delta). The joint sits `arm_base_offset_m` below the centre of mass, at (0, 0, +d)
FRD; the tip is at base + length * direction. The arm's rotation about +y_B is -delta (tip down is
nose-down sense), so the joint's reaction on the body is +I_arm * delta'' about y_B: accelerating the
tip downwards pitches the body nose up.
"""

from __future__ import annotations

import math

from sitl.physics.presets import ArmParams
from sitl.physics.types import Vec3


def arm_direction_frd(delta_rad: float) -> Vec3:
    """Unit vector from the joint to the tip, body FRD."""
    return (math.cos(delta_rad), 0.0, math.sin(delta_rad))


def tip_position_frd(delta_rad: float, length_m: float, base_offset_m: float) -> Vec3:
    """Tip position relative to the centre of mass, body FRD (m)."""
    return (length_m * math.cos(delta_rad), 0.0, base_offset_m + length_m * math.sin(delta_rad))


def tip_velocity_frd(delta_rad: float, delta_rate_rad_s: float, length_m: float) -> Vec3:
    """Tip velocity relative to the body from the joint motion alone, body FRD (m/s)."""
    return (-length_m * math.sin(delta_rad) * delta_rate_rad_s, 0.0, length_m * math.cos(delta_rad) * delta_rate_rad_s)


def joint_reaction_torque_y(arm_inertia_kg_m2: float, delta_accel_rad_s2: float) -> float:
    """Reaction torque of the joint on the body about y_B (N m): minus the arm's inertia times its angular
    acceleration about y_B, which is -delta''."""
    return arm_inertia_kg_m2 * delta_accel_rad_s2


class ArmServo:
    """Commanded angle -> clamp to the joint limits -> first-order lag with a rate limit.

    The lag is discretised exactly; the step's rate is then capped at the rate limit. The joint
    acceleration of a step is the change of rate over the step (what the reaction torque uses).
    """

    __slots__ = ("_decay", "_dt", "_hi", "_lo", "_rate_max", "accel_rad_s2", "angle_rad", "rate_rad_s")

    def __init__(self, params: ArmParams, dt_s: float, initial_angle_rad: float) -> None:
        self._lo = params.joint_min_rad
        self._hi = params.joint_max_rad
        self._rate_max = params.servo_rate_limit_rad_s
        self._dt = dt_s
        self._decay = math.exp(-dt_s / params.servo_time_constant_s)
        self.angle_rad = min(max(initial_angle_rad, self._lo), self._hi)
        self.rate_rad_s = 0.0
        self.accel_rad_s2 = 0.0

    def update(self, angle_cmd_rad: float) -> None:
        """Advance one step towards `angle_cmd_rad` (a NaN command holds the angle)."""
        if angle_cmd_rad == self.angle_rad and self.rate_rad_s == 0.0:
            # at rest on its command (most of the time): the lag and the limits below leave it there exactly
            self.accel_rad_s2 = 0.0
            return
        lo, hi, dt, rate_max, angle = self._lo, self._hi, self._dt, self._rate_max, self.angle_rad
        cmd = angle if angle_cmd_rad != angle_cmd_rad else min(max(angle_cmd_rad, lo), hi)
        target = cmd + (angle - cmd) * self._decay
        rate = (target - angle) / dt
        if rate > rate_max:
            rate = rate_max
        elif rate < -rate_max:
            rate = -rate_max
        new = min(max(angle + rate * dt, lo), hi)
        rate = (new - angle) / dt
        self.accel_rad_s2 = (rate - self.rate_rad_s) / dt
        self.rate_rad_s = rate
        self.angle_rad = new

    @property
    def rate_limit_rad_s(self) -> float:
        """The servo's rate limit now (rad/s): the preset's, unless a fault slowed it (sitl/faults.py)."""
        return self._rate_max

    @rate_limit_rad_s.setter
    def rate_limit_rad_s(self, rate: float) -> None:
        if not (math.isfinite(rate) and rate > 0.0):
            raise ValueError(f"servo rate limit = {rate!r}: rad/s > 0")
        self._rate_max = float(rate)

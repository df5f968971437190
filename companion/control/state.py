"""The vehicle's state as the control code reads it (SPEC section 1): what the flown loop (`flight.py`), the app and
the paper study's loops all take in."""

from __future__ import annotations

import dataclasses
import math

from companion.control.frames import Vec3


@dataclasses.dataclass(frozen=True, slots=True)
class VehicleState:
    """Vehicle state in the mission frame (SPEC section 1)."""

    pos_m: Vec3
    vel_m_s: Vec3
    euler_rad: Vec3  # (phi, theta, psi), ZYX; positive theta tilts thrust towards +x
    euler_rate_rad_s: Vec3

    def is_finite(self) -> bool:
        return all(
            math.isfinite(v) for vec in (self.pos_m, self.vel_m_s, self.euler_rad, self.euler_rate_rad_s) for v in vec
        )

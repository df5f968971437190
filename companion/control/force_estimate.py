"""Contact force inferred from attitude and thrust: the inverse of the planner's equilibrium
(SPEC sections 3 and 5).

In quasi-static contact T + F_r - m g e3 = 0, so the reaction F_r = m g e3 - T. Its part along the
outward normal is the normal force f = m g (e3 . n) - T . n (>= 0 while pushing); the rest lies in
the surface and must be carried by friction. Without friction f_t = 0 and the mass drops out
(for a slope, f = T_x / sin varphi). With friction a mass error cannot be told apart from a
thrust-model error: only a force sensor at the tip resolves both.
"""

from __future__ import annotations

import dataclasses
import math

from companion.control.frames import Vec3, rotation_from_euler
from companion.control.planner import PlannerFormula


@dataclasses.dataclass(frozen=True, slots=True)
class ContactForceEstimate:
    normal_force_n: float  # along -n on the target (positive = pushing)
    tangential_force_n: Vec3  # reaction part in the surface plane (what friction must supply)

    @property
    def tangential_magnitude_n(self) -> float:
        x, y, z = self.tangential_force_n
        return math.sqrt(x * x + y * y + z * z)


def thrust_vector(euler_rad: Vec3, thrust_n: float) -> Vec3:
    """R e3 u1 in the mission frame."""
    rot = rotation_from_euler(euler_rad)
    return (rot[0][2] * thrust_n, rot[1][2] * thrust_n, rot[2][2] * thrust_n)


def contact_force_from_thrust(
    thrust_vec_n: Vec3, normal: Vec3, mass_kg: float, gravity_m_s2: float
) -> ContactForceEstimate:
    """Quasi-static reaction split into normal force and tangential remainder."""
    mg = mass_kg * gravity_m_s2
    rx, ry, rz = -thrust_vec_n[0], -thrust_vec_n[1], mg - thrust_vec_n[2]
    nx, ny, nz = normal
    f = rx * nx + ry * ny + rz * nz
    return ContactForceEstimate(f, (rx - f * nx, ry - f * ny, rz - f * nz))


def contact_force_from_pitch(
    pitch_rad: float,
    inclination_rad: float,
    mass_kg: float,
    gravity_m_s2: float,
    formula: PlannerFormula = "physical",
) -> float:
    """Frictionless slope, roll and yaw zero: the force that pitch alone implies.

    physical: f = m g tan(theta) / (sin varphi + cos varphi tan(theta))
    paper (Eq. 5): f = m g tan(theta) / (sin varphi - cos varphi tan(theta))
    Returns nan where the pitch does not determine the force (a floor: sin varphi = 0 and theta = 0,
    or a denominator at or below zero, where no push can hold that pitch).
    """
    t = math.tan(pitch_rad)
    s, c = math.sin(inclination_rad), math.cos(inclination_rad)
    den = s - c * t if formula == "paper" else s + c * t
    if den <= 1e-12:
        return math.nan
    return mass_kg * gravity_m_s2 * t / den

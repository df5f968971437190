"""The contact equilibrium (SPEC section 3): the one place the pitch, thrust and arm angle for a force are derived.

Pressing a force f on a surface of outward unit normal n (mission frame: x towards the target, z up), the surface
pushes back with f n, so hovering in equilibrium needs the thrust vector

    T(f) = m g e3 - f n,

pointing along b = T / |T|: pitch theta = atan2(b_x, b_z), the roll that tilts it sideways asin(-b_y) (0 for a
normal in the x-z plane), collective |T|. The arm lies along -n when the joint delta satisfies theta + delta =
atan2(n_z, -n_x). The force planner (`planner.py`), the mission's contact geometry (`mission.Geometry`) and the
flight loop's planned-equilibrium arm and feed-forward (`flight.py`) all take these values from `equilibrium`.

The paper's Eq. 6 is this equilibrium with the normal's vertical part flipped (SPEC section 3 says why that is
wrong); `paper_normal` gives that normal, for the paper study's literal planner.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from companion.control.frames import Vec3


class Equilibrium(NamedTuple):
    thrust_vec_n: Vec3  # T = m g e3 - f n, N (mission frame)
    thrust_n: float  # |T|, N
    axis: Vec3  # b = T / |T|
    pitch_rad: float  # atan2(T_x, T_z): positive tilts the thrust towards +x
    roll_rad: float  # asin(-b_y): 0 for a normal in the x-z plane
    arm_joint_rad: float  # delta = atan2(n_z, -n_x) - theta: the arm along -n


def equilibrium(force_n: float, normal: Vec3, weight_n: float) -> Equilibrium:
    """The equilibrium that presses `force_n` (N) on a surface of outward unit `normal` with weight `weight_n` (N).

    Total, for the flight loop's sake: where T = 0 (a floor pushed with the whole weight) the axis is level (0, 0, 1)
    and the pitch 0. Whether a force is flyable is `companion.feasibility`'s question, asked before arming.
    """
    nx, ny, nz = normal
    tx, ty, tz = -force_n * nx, -force_n * ny, weight_n - force_n * nz
    r = math.sqrt(tx * tx + ty * ty + tz * tz)
    bx, by, bz = (tx / r, ty / r, tz / r) if r > 0.0 else (0.0, 0.0, 1.0)
    pitch = math.atan2(tx, tz)
    return Equilibrium(
        thrust_vec_n=(tx, ty, tz),
        thrust_n=r,
        axis=(bx, by, bz),
        pitch_rad=pitch,
        roll_rad=math.asin(max(-1.0, min(1.0, -by))),
        arm_joint_rad=arm_direction_rad(normal) - pitch,
    )


def arm_direction_rad(normal: Vec3) -> float:
    """theta + delta that puts the arm along -n in the x-z plane: atan2(n_z, -n_x)."""
    return math.atan2(normal[2], -normal[0])


def pitch_rate_per_force_rad_n(force_n: float, normal: Vec3, weight_n: float) -> float:
    """d theta / d f of the equilibrium's pitch theta = atan2(-f n_x, W - f n_z): -n_x W / (T_x^2 + T_z^2), rad/N
    (0 where T_x = T_z = 0)."""
    tx, tz = -force_n * normal[0], weight_n - force_n * normal[2]
    den = tx * tx + tz * tz
    return -normal[0] * weight_n / den if den > 0.0 else 0.0


def paper_normal(normal: Vec3) -> Vec3:
    """The normal the paper's Eq. 6 uses: its vertical part flipped."""
    return (normal[0], normal[1], -normal[2])

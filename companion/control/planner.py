"""Contact-force formation planner (SPEC section 3, paper Eqs. 5-7).

Given the desired contact force f_d(t) along -n on a target plane with outward unit normal n, the
hover equilibrium in contact is

    R e3 u1 = m g e3 - f n        (T_d, the desired thrust vector, in the mission frame)

so the thrust direction b = T_d / |T_d| gives the desired pitch theta_d = atan2(b_x, b_z) (and a
roll feed-forward asin(-b_y), zero for a normal in the x-z plane), u1_d = |T_d|, the arm joint
angle that keeps the arm along -n, and the desired position (Eq. 7)

    p_d = p_t + l n + d b

with first and second time derivatives from the smooth force profile.

`formula="paper"` reproduces the paper's literal Eq. 6, theta_d = atan(f sin varphi / (f cos
varphi + m g)), which is this equilibrium with the normal's vertical part flipped (a push against
the underside of an overhang). On a real slope it yields about half the force (5 N instead of 10 N
at 30 deg); it is kept only to reproduce the paper. For a vertical wall both agree.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from companion.control.equilibrium import arm_direction_rad, equilibrium, paper_normal
from companion.control.frames import Vec3
from companion.control.model import VehicleParams
from companion.control.params import param, validate

PlannerFormula = Literal["physical", "paper"]


@dataclasses.dataclass(frozen=True, slots=True)
class ForceProfile:
    """Desired force over time: 0 until `start_s`, quintic ramp to `force_n` over `ramp_s`, hold
    for `hold_s`, quintic ramp down over `release_s` (0 = no release: hold forever after)."""

    force_n: float = param(10.0, unit="N", min=0.0, doc="force to form and hold")
    ramp_s: float = param(2.0, unit="s", min=0.0, min_exclusive=True, doc="ramp-up duration")
    hold_s: float = param(2.0, unit="s", min=0.0, doc="hold duration")
    release_s: float = param(0.0, unit="s", min=0.0, doc="ramp-down duration, 0 = none")
    start_s: float = param(0.0, unit="s", min=0.0, doc="when the ramp starts")

    def __post_init__(self) -> None:
        validate(self)

    def sample(self, t_s: float) -> tuple[float, float, float]:
        """(f, f', f'') at time t_s. The quintic smoothstep has zero slope and curvature at both
        ends, so theta_d' and theta_d'' stay bounded and continuous."""
        tau = t_s - self.start_s
        if tau <= 0.0:
            return (0.0, 0.0, 0.0)
        f = self.force_n
        if tau < self.ramp_s:
            return _quintic(tau / self.ramp_s, f, self.ramp_s)
        tau -= self.ramp_s + self.hold_s
        if tau <= 0.0 or self.release_s == 0.0:
            return (f, 0.0, 0.0)
        if tau < self.release_s:
            v, dv, ddv = _quintic(tau / self.release_s, f, self.release_s)
            return (f - v, -dv, -ddv)
        return (0.0, 0.0, 0.0)

    @property
    def end_of_ramp_s(self) -> float:
        return self.start_s + self.ramp_s

    @property
    def end_of_hold_s(self) -> float:
        return self.start_s + self.ramp_s + self.hold_s


def smoothstep5(x: float) -> tuple[float, float, float]:
    """The quintic smoothstep 10x^3 - 15x^4 + 6x^5 and its first two derivatives in x, clamped to [0, 1]: zero slope
    and curvature at both ends. The force profile's ramps and the mission's segments, releases and joint moves."""
    if x <= 0.0:
        return (0.0, 0.0, 0.0)
    if x >= 1.0:
        return (1.0, 0.0, 0.0)
    x2 = x * x
    return (x2 * x * (10.0 - 15.0 * x + 6.0 * x2), 30.0 * x2 * (1.0 - x) ** 2, 60.0 * x * (1.0 - 3.0 * x + 2.0 * x2))


def _quintic(x: float, scale: float, duration_s: float) -> tuple[float, float, float]:
    """`scale` times the smoothstep over `duration_s`, derivatives in time."""
    v, dv, ddv = smoothstep5(x)
    return (scale * v, scale * dv / duration_s, scale * ddv / (duration_s * duration_s))


@dataclasses.dataclass(frozen=True, slots=True)
class ContactSurface:
    """The target plane in the mission frame: through `point_m`, inclined `inclination_rad` from the
    horizontal and rising towards +x (0 = floor below, pi/2 = vertical wall ahead).
    Outward normal n = (-sin varphi, 0, cos varphi)."""

    inclination_rad: float = param(math.radians(30.0), unit="rad", min=0.0, max=math.pi / 2.0, doc="slope varphi")
    point_m: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        validate(self)
        if len(self.point_m) != 3 or not all(math.isfinite(c) for c in self.point_m):
            raise ValueError(f"ContactSurface.point_m = {self.point_m!r} must be three finite numbers (m)")

    @property
    def normal(self) -> Vec3:
        return (-math.sin(self.inclination_rad), 0.0, math.cos(self.inclination_rad))


@dataclasses.dataclass(frozen=True, slots=True)
class PlannerSetpoint:
    """The planner's output at one instant, mission frame."""

    force_n: float
    force_rate_n_s: float
    pitch_rad: float
    pitch_rate_rad_s: float
    pitch_acc_rad_s2: float
    roll_ff_rad: float
    thrust_n: float  # |T_d|
    thrust_vec_n: Vec3  # T_d
    arm_joint_rad: float  # delta_d, from +x_B downwards
    arm_joint_rate_rad_s: float
    pos_m: Vec3
    vel_m_s: Vec3
    acc_m_s2: Vec3
    reaction_n: Vec3  # expected reaction on the vehicle, f n (physical normal)


class ForcePlanner:
    """Desired pitch, thrust, arm angle and position that form the profile's force (Eqs. 5-7)."""

    __slots__ = ("_arm_dir", "_d", "_l", "_mg", "_n", "_n_eq", "_p_t", "formula", "profile", "surface")

    def __init__(
        self,
        vehicle: VehicleParams,
        surface: ContactSurface,
        profile: ForceProfile,
        formula: PlannerFormula = "physical",
    ) -> None:
        if formula not in ("physical", "paper"):
            raise ValueError(f"planner formula = {formula!r}; allowed: 'physical' or 'paper'")
        self.surface, self.profile, self.formula = surface, profile, formula
        self._n = surface.normal
        # The paper's Eq. 6 is the same equilibrium with the normal's vertical part flipped.
        self._n_eq = paper_normal(self._n) if formula == "paper" else self._n
        self._mg = vehicle.weight_n
        self._l, self._d = vehicle.arm_length_m, vehicle.arm_base_offset_m
        self._p_t = surface.point_m
        # Arm along -n in the x-z plane (the surface's own normal, whichever formula forms the force).
        self._arm_dir = arm_direction_rad(self._n)
        tz_min = self._mg - profile.force_n * self._n_eq[2]
        if tz_min <= 0.0:
            raise ValueError(
                f"ForceProfile.force_n = {profile.force_n} N cannot be formed on a surface inclined "
                f"{math.degrees(surface.inclination_rad):.1f} deg: the thrust's vertical part would be "
                f"{tz_min:.2f} N (must stay above 0; weight is {self._mg:.2f} N)"
            )

    def setpoint(self, t_s: float) -> PlannerSetpoint:
        f, df, ddf = self.profile.sample(t_s)
        nx, ny, nz = self._n_eq
        # T = m g e3 - f n_eq, T' = -f' n_eq, T'' = -f'' n_eq
        eq = equilibrium(f, self._n_eq, self._mg)
        (tx, ty, tz), r, (bx, by, bz) = eq.thrust_vec_n, eq.thrust_n, eq.axis
        dtx, dty, dtz = -df * nx, -df * ny, -df * nz
        ddtx, ddty, ddtz = -ddf * nx, -ddf * ny, -ddf * nz
        # derivatives of the unit vector b = T / |T|
        dr = bx * dtx + by * dty + bz * dtz
        dbx, dby, dbz = (dtx - bx * dr) / r, (dty - by * dr) / r, (dtz - bz * dr) / r
        ddr = dbx * dtx + dby * dty + dbz * dtz + bx * ddtx + by * ddty + bz * ddtz
        ddbx = (ddtx - 2.0 * dbx * dr - bx * ddr) / r
        ddby = (ddty - 2.0 * dby * dr - by * ddr) / r
        ddbz = (ddtz - 2.0 * dbz * dr - bz * ddr) / r
        # theta = atan2(T_x, T_z) and its derivatives
        den = tx * tx + tz * tz
        num = tz * dtx - tx * dtz
        theta = eq.pitch_rad
        dtheta = num / den
        dnum = tz * ddtx - tx * ddtz
        dden = 2.0 * (tx * dtx + tz * dtz)
        ddtheta = (dnum * den - num * dden) / (den * den)
        roll_ff = eq.roll_rad
        d, arm_l = self._d, self._l
        pnx, pny, pnz = self._n
        ptx, pty, ptz = self._p_t
        return PlannerSetpoint(
            force_n=f,
            force_rate_n_s=df,
            pitch_rad=theta,
            pitch_rate_rad_s=dtheta,
            pitch_acc_rad_s2=ddtheta,
            roll_ff_rad=roll_ff,
            thrust_n=r,
            thrust_vec_n=(tx, ty, tz),
            arm_joint_rad=self._arm_dir - theta,
            arm_joint_rate_rad_s=-dtheta,
            pos_m=(ptx + arm_l * pnx + d * bx, pty + arm_l * pny + d * by, ptz + arm_l * pnz + d * bz),
            vel_m_s=(d * dbx, d * dby, d * dbz),
            acc_m_s2=(d * ddbx, d * ddby, d * ddbz),
            reaction_n=(f * pnx, f * pny, f * pnz),
        )


def desired_pitch(
    force_n: float, inclination_rad: float, vehicle: VehicleParams, formula: PlannerFormula = "physical"
) -> float:
    """Closed form of the planner's pitch for a slope: physical atan2(f sin, m g - f cos), or the
    paper's Eq. 6 atan(f sin / (f cos + m g))."""
    normal: Vec3 = (-math.sin(inclination_rad), 0.0, math.cos(inclination_rad))  # ContactSurface.normal
    if formula == "paper":
        normal = paper_normal(normal)
    return equilibrium(force_n, normal, vehicle.weight_n).pitch_rad

"""Contact of points against planes: the arm tip against the target, the landing-gear feet against the ground.

Normal: spring-damper on the penetration p along the plane's outward normal n, f = k p + c p', never
pulling (f >= 0, zero when separated). Tangential: Coulomb friction with stick and slip, modelled as a
stiff tangential spring-damper to a sticking anchor on the plane; its force is capped at mu f, and when
the cap is reached the tip slips (force = mu f along the spring's direction, and the anchor follows so
the spring holds exactly mu f). The anchor is held fixed over an integration step and updated after it
(`commit`), so the RK4 stages see a smooth force law.

Target plane (SPEC section 3): a point, an inclination (0 deg = floor, 90 deg = vertical wall) and an
azimuth (clockwise from north, from the vehicle towards the surface = the mission x axis). Outward
normal in the mission frame n = (-sin incl, 0, cos incl), converted to NED with `mission_to_ned`.
"""

from __future__ import annotations

import dataclasses
import math

from companion.control.frames import mission_to_ned
from companion.control.params import param, validate
from sitl.physics.presets import as_vec3, check_bool
from sitl.physics.types import Vec3


@dataclasses.dataclass(frozen=True, slots=True)
class TargetParams:
    """The target surface and its contact law."""

    enabled: bool = True
    # 3 m north, 1 m up: a 30 deg slope through it meets the ground 1.27 m north of home, so home is outside
    point_ned_m: Vec3 = (3.0, 0.0, -1.0)
    inclination_deg: float = param(30.0, unit="deg", min=0.0, max=180.0, doc="0 = floor, 90 = wall (paper: 30)")
    azimuth_deg: float = param(0.0, unit="deg", min=-360.0, max=360.0, doc="mission x axis, clockwise from north")
    stiffness_n_m: float = param(5000.0, unit="N/m", min=0.0, min_exclusive=True, doc="normal stiffness k")
    damping_n_s_m: float = param(20.0, unit="N s/m", min=0.0, doc="normal damping c")
    mu: float = param(0.5, unit="-", min=0.0, doc="Coulomb friction coefficient (rubber tip 0.3-0.6)")
    tangential_stiffness_n_m: float = param(5000.0, unit="N/m", min=0.0, min_exclusive=True, doc="stick spring")
    tangential_damping_n_s_m: float = param(20.0, unit="N s/m", min=0.0, doc="stick damping")

    def __post_init__(self) -> None:
        check_bool("TargetParams", "enabled", self.enabled)
        object.__setattr__(self, "point_ned_m", as_vec3("TargetParams", "point_ned_m", self.point_ned_m))
        validate(self)

    @property
    def azimuth_rad(self) -> float:
        return math.radians(self.azimuth_deg)

    def normal_ned(self) -> Vec3:
        """Unit outward normal of the target (out of the surface, towards the vehicle), NED."""
        incl = math.radians(self.inclination_deg)
        return mission_to_ned((-math.sin(incl), 0.0, math.cos(incl)), self.azimuth_rad)


@dataclasses.dataclass(frozen=True, slots=True)
class PointContact:
    """Result of one committed contact evaluation. Forces act on the contacting point (the vehicle), NED."""

    in_contact: bool
    penetration_m: float
    normal_force_n: float  # >= 0
    friction_on_point_ned_n: Vec3
    slipping: bool


NO_CONTACT = PointContact(False, 0.0, 0.0, (0.0, 0.0, 0.0), False)


class FrictionPoint:
    """One point (tip or foot) against one plane, with its stick anchor."""

    __slots__ = ("anchor", "c", "ct", "k", "kt", "mu", "nx", "ny", "nz", "ox", "oy", "oz")

    def __init__(self, origin_ned_m: Vec3, normal_ned: Vec3, k: float, c: float, kt: float, ct: float, mu: float):
        norm = math.sqrt(normal_ned[0] ** 2 + normal_ned[1] ** 2 + normal_ned[2] ** 2)
        self.nx, self.ny, self.nz = normal_ned[0] / norm, normal_ned[1] / norm, normal_ned[2] / norm
        self.ox, self.oy, self.oz = origin_ned_m
        self.k, self.c, self.kt, self.ct, self.mu = k, c, kt, ct, mu
        self.anchor: Vec3 | None = None

    def move(self, origin_ned_m: Vec3) -> None:
        """Move the plane (the anchor is dropped: the tip must re-stick)."""
        self.ox, self.oy, self.oz = origin_ned_m
        self.anchor = None

    def signed_distance(self, px: float, py: float, pz: float) -> float:
        """Distance of a point from the plane along n (> 0 outside, < 0 penetrating), m."""
        return (px - self.ox) * self.nx + (py - self.oy) * self.ny + (pz - self.oz) * self.nz

    def _evaluate(
        self, px: float, py: float, pz: float, vx: float, vy: float, vz: float
    ) -> tuple[float, float, float, float, float, bool] | None:
        """(penetration, normal force, friction on the point x/y/z, slipping), or None when separated."""
        nx, ny, nz = self.nx, self.ny, self.nz
        pen = -((px - self.ox) * nx + (py - self.oy) * ny + (pz - self.oz) * nz)
        if pen <= 0.0:
            return None
        vn = vx * nx + vy * ny + vz * nz
        fn = self.k * pen - self.c * vn  # p' = -v.n
        if fn < 0.0:
            fn = 0.0  # never pulls
        # tangential velocity
        tvx, tvy, tvz = vx - vn * nx, vy - vn * ny, vz - vn * nz
        a = self.anchor
        if a is None:
            dx = dy = dz = 0.0
        else:
            dx, dy, dz = px - a[0], py - a[1], pz - a[2]
            dn = dx * nx + dy * ny + dz * nz
            dx, dy, dz = dx - dn * nx, dy - dn * ny, dz - dn * nz
        kt, ct = self.kt, self.ct
        fx, fy, fz = -kt * dx - ct * tvx, -kt * dy - ct * tvy, -kt * dz - ct * tvz
        trial = math.sqrt(fx * fx + fy * fy + fz * fz)
        cap = self.mu * fn
        slipping = trial > cap
        if slipping:
            s = cap / trial if trial > 0.0 else 0.0
            fx, fy, fz = fx * s, fy * s, fz * s
        return pen, fn, fx, fy, fz, slipping

    def force(self, px: float, py: float, pz: float, vx: float, vy: float, vz: float) -> Vec3:
        """Total contact force on the point (normal + friction), NED (N). Zero when separated."""
        r = self._evaluate(px, py, pz, vx, vy, vz)
        if r is None:
            return (0.0, 0.0, 0.0)
        _, fn, fx, fy, fz, _ = r
        return (fn * self.nx + fx, fn * self.ny + fy, fn * self.nz + fz)

    def commit(self, px: float, py: float, pz: float, vx: float, vy: float, vz: float) -> PointContact:
        """Evaluate at the end of a step and update the stick anchor (new contact sticks where it touched;
        a slipping point drags the anchor so the spring holds exactly mu f)."""
        r = self._evaluate(px, py, pz, vx, vy, vz)
        if r is None:
            self.anchor = None
            return NO_CONTACT
        pen, fn, fx, fy, fz, slipping = r
        # projection of the point on the plane
        qx, qy, qz = px + pen * self.nx, py + pen * self.ny, pz + pen * self.nz
        if self.anchor is None:
            self.anchor = (qx, qy, qz)
        elif slipping:
            kt = self.kt
            self.anchor = (qx + fx / kt, qy + fy / kt, qz + fz / kt)
        return PointContact(True, pen, fn, (fx, fy, fz), slipping)

"""The paper's plant (Eq. 3, Euler-angle form) for the reproduction, integrated by fixed-step RK4.

State (mission frame): x y z, x' y' z', phi theta psi, phi' theta' psi' as a 12-list of floats.
Inputs are held over a step (zero-order hold): u1 (N), u2, u3 (roll/pitch input, torque r u),
u4 (yaw torque, N m), the arm joint angle, and the lumped disturbances d_p (m/s^2) and d_att
(rad/s^2) with the paper's sign (they are subtracted). J Omega = 0.

Target: `None` gives no reaction (the paper's simulation). A `PlaneContact` is a stiff
frictionless plane: a spring-damper on the tip's penetration along n that never pulls; its force
acts at the tip, so it also exerts a torque about the centre (body axes, added like the paper adds
tau_contact / I).
"""

from __future__ import annotations

import dataclasses
import math

from companion.control.frames import Vec3
from companion.control.model import VehicleParams
from companion.control.params import param, validate


@dataclasses.dataclass(frozen=True, slots=True)
class PlaneContact:
    normal: Vec3
    point_m: Vec3 = (0.0, 0.0, 0.0)
    stiffness_n_m: float = param(1.0e4, unit="N/m", min=0.0, min_exclusive=True, doc="normal stiffness")
    damping_n_s_m: float = param(200.0, unit="N s/m", min=0.0, doc="normal damping")

    def __post_init__(self) -> None:
        validate(self)


@dataclasses.dataclass(slots=True)
class PlantInputs:
    u1: float = 0.0
    u2: float = 0.0
    u3: float = 0.0
    u4: float = 0.0
    arm_joint_rad: float = 0.0
    d_pos: Vec3 = (0.0, 0.0, 0.0)
    d_att: Vec3 = (0.0, 0.0, 0.0)


class PaperPlant:
    __slots__ = ("_contact", "_v", "contact_force_n", "penetration_m", "state")

    def __init__(self, vehicle: VehicleParams, contact: PlaneContact | None, state: list[float]) -> None:
        if len(state) != 12:
            raise ValueError(f"plant state must have 12 entries, got {len(state)}")
        self._v = vehicle
        self._contact = contact
        self.state = list(state)
        self.contact_force_n = 0.0
        self.penetration_m = 0.0

    def _reaction(self, s: list[float], arm_joint_rad: float) -> tuple[float, Vec3, float]:
        """(normal force, body torque, penetration) of the plane on the tip for state s."""
        c = self._contact
        if c is None:
            return 0.0, (0.0, 0.0, 0.0), 0.0
        v = self._v
        phi, theta, psi = s[6], s[7], s[8]
        cf, sf = math.cos(phi), math.sin(phi)
        ct, st = math.cos(theta), math.sin(theta)
        cp, sp = math.cos(psi), math.sin(psi)
        r00, r01, r02 = cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf
        r10, r11, r12 = sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf
        r20, r21, r22 = -st, ct * sf, ct * cf
        arm_l, d = v.arm_length_m, v.arm_base_offset_m
        tx, tz = arm_l * math.cos(arm_joint_rad), -d - arm_l * math.sin(arm_joint_rad)  # tip_B (ty = 0)
        # body rates from Euler rates
        dphi, dtheta, dpsi = s[9], s[10], s[11]
        p = dphi - dpsi * st
        q = dtheta * cf + dpsi * ct * sf
        r = -dtheta * sf + dpsi * ct * cf
        # omega x tip_B
        wx, wy, wz = q * tz, r * tx - p * tz, -q * tx
        nx, ny, nz = c.normal
        ox, oy, oz = c.point_m
        tip_x = s[0] + r00 * tx + r02 * tz - ox
        tip_y = s[1] + r10 * tx + r12 * tz - oy
        tip_z = s[2] + r20 * tx + r22 * tz - oz
        pen = -(tip_x * nx + tip_y * ny + tip_z * nz)
        if pen <= 0.0:
            return 0.0, (0.0, 0.0, 0.0), pen
        vtx = s[3] + r00 * wx + r01 * wy + r02 * wz
        vty = s[4] + r10 * wx + r11 * wy + r12 * wz
        vtz = s[5] + r20 * wx + r21 * wy + r22 * wz
        pen_rate = -(vtx * nx + vty * ny + vtz * nz)
        f = c.stiffness_n_m * pen + c.damping_n_s_m * pen_rate
        if f <= 0.0:  # a contact never pulls
            return 0.0, (0.0, 0.0, 0.0), pen
        # force in body axes, torque = tip_B x F_B
        fbx = (r00 * nx + r10 * ny + r20 * nz) * f
        fby = (r01 * nx + r11 * ny + r21 * nz) * f
        fbz = (r02 * nx + r12 * ny + r22 * nz) * f
        return f, (-tz * fby, tz * fbx - tx * fbz, tx * fby), pen

    def derivative(self, s: list[float], u: PlantInputs) -> list[float]:
        v = self._v
        m, g = v.mass_kg, v.gravity_m_s2
        ixx, iyy, izz = v.ixx_kg_m2, v.iyy_kg_m2, v.izz_kg_m2
        phi, theta, psi = s[6], s[7], s[8]
        dphi, dtheta, dpsi = s[9], s[10], s[11]
        cf, sf = math.cos(phi), math.sin(phi)
        ct, st = math.cos(theta), math.sin(theta)
        cp, sp = math.cos(psi), math.sin(psi)
        f, (tqx, tqy, tqz), _ = self._reaction(s, u.arm_joint_rad)
        if f > 0.0:
            nx, ny, nz = self._contact.normal  # type: ignore[union-attr]
            frx, fry, frz = f * nx, f * ny, f * nz
        else:
            frx = fry = frz = 0.0
        u1 = u.u1
        dx, dy, dz = u.d_pos
        d1, d2, d3 = u.d_att
        r = v.rotor_arm_m
        return [
            s[3],
            s[4],
            s[5],
            ((cf * st * cp + sf * sp) * u1 + frx) / m - dx,
            ((cf * st * sp - sf * cp) * u1 + fry) / m - dy,
            (cf * ct * u1 + frz) / m - g - dz,
            dphi,
            dtheta,
            dpsi,
            (iyy - izz) / ixx * dtheta * dpsi + (r * u.u2 + tqx) / ixx - d1,
            (izz - ixx) / iyy * dphi * dpsi + (r * u.u3 + tqy) / iyy - d2,
            (ixx - iyy) / izz * dphi * dtheta + (u.u4 + tqz) / izz - d3,
        ]

    def step(self, u: PlantInputs, h_s: float) -> None:
        """One classical RK4 step of length h_s with inputs held."""
        s = self.state
        k1 = self.derivative(s, u)
        s2 = [a + 0.5 * h_s * b for a, b in zip(s, k1, strict=True)]
        k2 = self.derivative(s2, u)
        s3 = [a + 0.5 * h_s * b for a, b in zip(s, k2, strict=True)]
        k3 = self.derivative(s3, u)
        s4 = [a + h_s * b for a, b in zip(s, k3, strict=True)]
        k4 = self.derivative(s4, u)
        h6 = h_s / 6.0
        self.state = [
            a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4, strict=True)
        ]
        self.contact_force_n, _, self.penetration_m = self._reaction(self.state, u.arm_joint_rad)

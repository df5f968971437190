"""Position loop (x, y, z -> u_x, u_y, u1, desired roll; Eqs. 13-15, 25-29) and attitude loop
(roll, pitch, yaw -> u2, u3, u4; Eqs. 30-34), each an NGFTSMC per coordinate with the model-based
equivalent control (plain NGFTSMC) or the RBF estimate (the paper's method).

Plant as the controller models it (paper Eq. 3, this project's sign of the reaction F_r, the
rotor gyroscopic term J Omega taken as 0):

    x'' = u_x / m + F_rx / m - d_x,   u_x = (c phi s theta c psi + s phi s psi) u1
    y'' = u_y / m + F_ry / m - d_y,   u_y = (c phi s theta s psi - s phi c psi) u1
    z'' = c phi c theta u1 / m - g + F_rz / m - d_z
    phi''   = (Iyy - Izz)/Ixx theta' psi' + r u2 / Ixx + tau_x / Ixx - d_phi
    theta'' = (Izz - Ixx)/Iyy phi' psi'   + r u3 / Iyy + tau_y / Iyy - d_theta
    psi''   = (Ixx - Iyy)/Izz phi' theta' + u4 / Izz   + tau_z / Izz - d_psi

tau is the contact torque about the body axes. The disturbances d are unknown to the controller
unless a caller passes a model of them (a reproduction option; no real vehicle knows them).
"""

from __future__ import annotations

import dataclasses
import math

from companion.control.frames import Vec3, wrap_pi
from companion.control.model import RbfParams, SlidingModeGains, VehicleParams
from companion.control.sliding_mode import ChannelOutput, SlidingModeChannel
from companion.control.state import VehicleState

_ZERO3: Vec3 = (0.0, 0.0, 0.0)


@dataclasses.dataclass(frozen=True, slots=True)
class PositionReference:
    pos_m: Vec3
    vel_m_s: Vec3
    acc_m_s2: Vec3
    yaw_rad: float = 0.0


@dataclasses.dataclass(frozen=True, slots=True)
class PositionOutput:
    thrust_n: float  # u1
    virtual_force_x_n: float  # u_x
    virtual_force_y_n: float  # u_y
    roll_d_rad: float  # Eq. 29, clamped to the tilt limit
    roll_d_clamped: bool
    x: ChannelOutput
    y: ChannelOutput
    z: ChannelOutput


@dataclasses.dataclass(frozen=True, slots=True)
class AttitudeReference:
    euler_rad: Vec3
    rate_rad_s: Vec3
    acc_rad_s2: Vec3


@dataclasses.dataclass(frozen=True, slots=True)
class AttitudeOutput:
    u2: float  # roll input; roll torque = r u2 (N with r in m)
    u3: float  # pitch input; pitch torque = r u3
    u4: float  # yaw torque (N m)
    roll: ChannelOutput
    pitch: ChannelOutput
    yaw: ChannelOutput


class PositionLoop:
    """Outer loop: NGFTSMC on x, y, z. Thrust u1 from z; desired roll from u_x, u_y by Eq. 29."""

    __slots__ = ("_g", "_m", "_max_sin_tilt", "x", "y", "z")

    def __init__(
        self,
        vehicle: VehicleParams,
        gains: SlidingModeGains,
        rbf: RbfParams | None = None,
        roll_limit_rad: float = math.radians(45.0),
    ) -> None:
        if not 0.0 < roll_limit_rad < math.pi / 2.0:
            raise ValueError(f"roll_limit_rad = {roll_limit_rad!r}; allowed: (0, pi/2) rad")
        self._m, self._g = vehicle.mass_kg, vehicle.gravity_m_s2
        self._max_sin_tilt = math.sin(roll_limit_rad)
        self.x = SlidingModeChannel(gains, rbf)
        self.y = SlidingModeChannel(gains, rbf)
        self.z = SlidingModeChannel(gains, rbf, u_min=0.0, u_max=vehicle.thrust_max_n)

    def step(
        self,
        state: VehicleState,
        ref: PositionReference,
        reaction_model_n: Vec3,
        dt_s: float,
        disturbance_model_m_s2: Vec3 = _ZERO3,
    ) -> PositionOutput:
        m, g = self._m, self._g
        px, py, pz = state.pos_m
        vx, vy, vz = state.vel_m_s
        rx, ry, rz = ref.pos_m
        rvx, rvy, rvz = ref.vel_m_s
        ax, ay, az = ref.acc_m_s2
        fx, fy, fz = reaction_model_n
        dx, dy, dz = disturbance_model_m_s2
        phi, theta, _ = state.euler_rad
        cc = math.cos(phi) * math.cos(theta)
        if cc < 0.1:  # beyond ~84 deg of tilt the altitude input gain is meaningless
            cc = 0.1
        out_x = self.x.step(px - rx, vx - rvx, ax, fx / m - dx, m, dt_s)
        out_y = self.y.step(py - ry, vy - rvy, ay, fy / m - dy, m, dt_s)
        out_z = self.z.step(pz - rz, vz - rvz, az, fz / m - g - dz, m / cc, dt_s)
        u1 = out_z.u
        yaw_d = ref.yaw_rad
        if u1 > 1e-6:
            arg = (math.sin(yaw_d) * out_x.u - math.cos(yaw_d) * out_y.u) / u1  # Eq. 29
        else:
            arg = 0.0
        lim = self._max_sin_tilt
        clamped = arg > lim or arg < -lim
        arg = lim if arg > lim else -lim if arg < -lim else arg
        return PositionOutput(u1, out_x.u, out_y.u, math.asin(arg), clamped, out_x, out_y, out_z)


class AttitudeLoop:
    """Inner loop: NGFTSMC on roll, pitch, yaw (Euler-angle form of Eq. 3)."""

    __slots__ = ("_gains_in", "_inertia", "_r", "pitch", "roll", "yaw")

    def __init__(self, vehicle: VehicleParams, gains: SlidingModeGains, rbf: RbfParams | None = None) -> None:
        self._inertia = (vehicle.ixx_kg_m2, vehicle.iyy_kg_m2, vehicle.izz_kg_m2)
        self._r = vehicle.rotor_arm_m
        ixx, iyy, izz = self._inertia
        r = self._r
        # input gains G: the input adds u / G to the angular acceleration
        self._gains_in = (ixx / r, iyy / r, izz)
        tmax = vehicle.torque_max_nm
        self.roll = SlidingModeChannel(gains, rbf, -tmax / r, tmax / r)
        self.pitch = SlidingModeChannel(gains, rbf, -tmax / r, tmax / r)
        self.yaw = SlidingModeChannel(gains, rbf, -tmax, tmax)

    def step(
        self,
        state: VehicleState,
        ref: AttitudeReference,
        contact_torque_model_nm: Vec3,
        dt_s: float,
        disturbance_model_rad_s2: Vec3 = _ZERO3,
    ) -> AttitudeOutput:
        ixx, iyy, izz = self._inertia
        gx, gy, gz = self._gains_in
        phi, theta, psi = state.euler_rad
        dphi, dtheta, dpsi = state.euler_rate_rad_s
        rphi, rtheta, rpsi = ref.euler_rad
        rdphi, rdtheta, rdpsi = ref.rate_rad_s
        aphi, atheta, apsi = ref.acc_rad_s2
        tx, ty, tz = contact_torque_model_nm
        d1, d2, d3 = disturbance_model_rad_s2
        drift_phi = (iyy - izz) / ixx * dtheta * dpsi + tx / ixx - d1
        drift_theta = (izz - ixx) / iyy * dphi * dpsi + ty / iyy - d2
        drift_psi = (ixx - iyy) / izz * dphi * dtheta + tz / izz - d3
        o_r = self.roll.step(wrap_pi(phi - rphi), dphi - rdphi, aphi, drift_phi, gx, dt_s)
        o_p = self.pitch.step(wrap_pi(theta - rtheta), dtheta - rdtheta, atheta, drift_theta, gy, dt_s)
        o_y = self.yaw.step(wrap_pi(psi - rpsi), dpsi - rdpsi, apsi, drift_psi, gz, dt_s)
        return AttitudeOutput(o_r.u, o_p.u, o_y.u, o_r, o_p, o_y)

"""The one place that converts between the mission frame and MAVLink's NED/FRD (SPEC section 1).

Mission frame M: origin at the target contact point, x horizontal from the vehicle towards the
target, y left, z up; body frame forward-left-up (FLU); Euler angles ZYX,
R = Rz(psi) Ry(theta) Rx(phi), thrust along +z_B. Positive mission pitch tilts the thrust towards
+x (nose down).

MAVLink: local NED for positions and velocities, FRD body axes for attitude. The mission x axis
lies at azimuth `chi` (radians clockwise from north). Then
    north = x cos chi + y sin chi,  east = x sin chi - y cos chi,  down = -z
    roll_frd = phi,  pitch_frd = -theta,  yaw_frd = chi - psi
so a mission pitch of +29 deg is a MAVLink pitch of -29 deg.

Everything is plain Python floats and tuples: this runs inside the control loop.
"""

from __future__ import annotations

import math

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

_TWO_PI = 2.0 * math.pi


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle_rad + math.pi) % _TWO_PI - math.pi


def mission_to_ned(v_m: Vec3, azimuth_rad: float) -> Vec3:
    """Mission-frame vector (x fwd-to-target, y left, z up) -> NED, mission x at `azimuth_rad`."""
    c, s = math.cos(azimuth_rad), math.sin(azimuth_rad)
    x, y, z = v_m
    return (x * c + y * s, x * s - y * c, -z)


def ned_to_mission(v_ned: Vec3, azimuth_rad: float) -> Vec3:
    """NED vector -> mission frame (the inverse of `mission_to_ned`)."""
    c, s = math.cos(azimuth_rad), math.sin(azimuth_rad)
    n, e, d = v_ned
    return (n * c + e * s, n * s - e * c, -d)


def mission_euler_to_frd(euler_m_rad: Vec3, azimuth_rad: float) -> Vec3:
    """Mission (phi, theta, psi) of the FLU body -> MAVLink (roll, pitch, yaw) of the FRD body."""
    phi, theta, psi = euler_m_rad
    return (phi, -theta, wrap_pi(azimuth_rad - psi))


def frd_euler_to_mission(euler_frd_rad: Vec3, azimuth_rad: float) -> Vec3:
    """MAVLink (roll, pitch, yaw) of the FRD body -> mission (phi, theta, psi) of the FLU body."""
    roll, pitch, yaw = euler_frd_rad
    return (roll, -pitch, wrap_pi(azimuth_rad - yaw))


def mission_rates_to_frd(rates_flu_rad_s: Vec3) -> Vec3:
    """Body angular rates FLU (p, q, r) -> FRD: (p, -q, -r)."""
    p, q, r = rates_flu_rad_s
    return (p, -q, -r)


def frd_rates_to_mission(rates_frd_rad_s: Vec3) -> Vec3:
    """Body angular rates FRD -> FLU (the map is its own inverse)."""
    p, q, r = rates_frd_rad_s
    return (p, -q, -r)


def rotation_from_euler(euler_rad: Vec3) -> Mat3:
    """R = Rz(psi) Ry(theta) Rx(phi): body -> world, rows of the matrix."""
    phi, theta, psi = euler_rad
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return (
        (cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf),
        (sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf),
        (-st, ct * sf, ct * cf),
    )


def quat_from_euler(euler_rad: Vec3) -> Quat:
    """ZYX Euler (roll, pitch, yaw) -> unit quaternion (w, x, y, z), same convention as MAVLink."""
    roll, pitch, yaw = euler_rad
    cr, sr = math.cos(roll / 2.0), math.sin(roll / 2.0)
    cp, sp = math.cos(pitch / 2.0), math.sin(pitch / 2.0)
    cy, sy = math.cos(yaw / 2.0), math.sin(yaw / 2.0)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_from_quat(q_wxyz: Quat) -> Vec3:
    """Unit quaternion (w, x, y, z) -> ZYX Euler (roll, pitch, yaw). Pitch is clamped at +-90 deg."""
    w, x, y, z = q_wxyz
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sp = 2.0 * (w * y - z * x)
    pitch = math.copysign(math.pi / 2.0, sp) if abs(sp) >= 1.0 else math.asin(sp)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (roll, pitch, yaw)


def rotation_from_quat(q_wxyz: Quat) -> Mat3:
    """Unit quaternion (w, x, y, z) -> rotation matrix (body -> world)."""
    w, x, y, z = q_wxyz
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def mission_attitude_to_frd_quat(euler_m_rad: Vec3, azimuth_rad: float) -> Quat:
    """Mission attitude (phi, theta, psi) -> the FRD-in-NED quaternion SET_ATTITUDE_TARGET carries."""
    return quat_from_euler(mission_euler_to_frd(euler_m_rad, azimuth_rad))


def frd_quat_to_mission_euler(q_wxyz: Quat, azimuth_rad: float) -> Vec3:
    """ATTITUDE_QUATERNION's FRD-in-NED quaternion -> mission attitude (phi, theta, psi)."""
    return frd_euler_to_mission(euler_from_quat(q_wxyz), azimuth_rad)


def euler_rates_from_body_rates(euler_rad: Vec3, body_rates_rad_s: Vec3) -> Vec3:
    """Body rates (p, q, r) -> ZYX Euler angle rates (phi', theta', psi'). Singular at theta = +-90 deg."""
    phi, theta, _ = euler_rad
    p, q, r = body_rates_rad_s
    cf, sf = math.cos(phi), math.sin(phi)
    ct, tt = math.cos(theta), math.tan(theta)
    return (p + (q * sf + r * cf) * tt, q * cf - r * sf, (q * sf + r * cf) / ct)


def body_rates_from_euler_rates(euler_rad: Vec3, euler_rates_rad_s: Vec3) -> Vec3:
    """ZYX Euler angle rates -> body rates (p, q, r)."""
    phi, theta, _ = euler_rad
    dphi, dtheta, dpsi = euler_rates_rad_s
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    return (dphi - dpsi * st, dtheta * cf + dpsi * ct * sf, -dtheta * sf + dpsi * ct * cf)

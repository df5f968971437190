"""6-DOF rigid body with a quaternion attitude, integrated by fixed-step RK4.

State (13 floats, a plain list so the 1 kHz step stays in Python floats):
    [n, e, d,  vn, ve, vd,  qw, qx, qy, qz,  p, q, r]
position and velocity in local NED (m, m/s), quaternion body FRD -> NED, body rates FRD (rad/s).
Equations: p' = v;  m v' = m g e_down + F_ned;  q' = q (x) (0, omega) / 2;
I omega' = tau - omega x I omega (diagonal inertia about the centre of mass).
"""

from __future__ import annotations

import math
from collections.abc import Callable

STATE_SIZE = 13
POS, VEL, QUAT, OMEGA = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13)


def rigid_body_derivative(
    s: list[float],
    force_ned_n: tuple[float, float, float],
    torque_frd_n_m: tuple[float, float, float],
    mass_kg: float,
    inertia_kg_m2: tuple[float, float, float],
    gravity_m_s2: float,
    lock_attitude: bool = False,
) -> list[float]:
    """Time derivative of the state for the given total non-gravity force (NED) and body torque (FRD).

    `lock_attitude` (test-only) holds the attitude and rates fixed: only translation evolves.
    """
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    wp, wq, wr = s[10], s[11], s[12]
    inv_m = 1.0 / mass_kg
    an = force_ned_n[0] * inv_m
    ae = force_ned_n[1] * inv_m
    ad = force_ned_n[2] * inv_m + gravity_m_s2
    if lock_attitude:
        return [s[3], s[4], s[5], an, ae, ad, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    ixx, iyy, izz = inertia_kg_m2
    tx, ty, tz = torque_frd_n_m
    # Euler's equations with the gyroscopic term -omega x I omega
    dp = (tx - (izz - iyy) * wq * wr) / ixx
    dq = (ty - (ixx - izz) * wr * wp) / iyy
    dr = (tz - (iyy - ixx) * wp * wq) / izz
    return [
        s[3],
        s[4],
        s[5],
        an,
        ae,
        ad,
        0.5 * (-qx * wp - qy * wq - qz * wr),
        0.5 * (qw * wp + qy * wr - qz * wq),
        0.5 * (qw * wq - qx * wr + qz * wp),
        0.5 * (qw * wr + qx * wq - qy * wp),
        dp,
        dq,
        dr,
    ]


def rk4_step(s: list[float], dt_s: float, deriv: Callable[[list[float]], list[float]]) -> list[float]:
    """One classical Runge-Kutta step of size `dt_s`; the quaternion is renormalised afterwards."""
    h2 = 0.5 * dt_s
    # the 13 state values as locals: the stage states are written out (much faster than zip comprehensions
    # at 1 kHz, same arithmetic)
    s0, s1, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11, s12 = s
    k1 = deriv(s)
    a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12 = k1
    k2 = deriv(
        [
            s0 + h2 * a0,
            s1 + h2 * a1,
            s2 + h2 * a2,
            s3 + h2 * a3,
            s4 + h2 * a4,
            s5 + h2 * a5,
            s6 + h2 * a6,
            s7 + h2 * a7,
            s8 + h2 * a8,
            s9 + h2 * a9,
            s10 + h2 * a10,
            s11 + h2 * a11,
            s12 + h2 * a12,
        ]
    )
    b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11, b12 = k2
    k3 = deriv(
        [
            s0 + h2 * b0,
            s1 + h2 * b1,
            s2 + h2 * b2,
            s3 + h2 * b3,
            s4 + h2 * b4,
            s5 + h2 * b5,
            s6 + h2 * b6,
            s7 + h2 * b7,
            s8 + h2 * b8,
            s9 + h2 * b9,
            s10 + h2 * b10,
            s11 + h2 * b11,
            s12 + h2 * b12,
        ]
    )
    c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11, c12 = k3
    k4 = deriv(
        [
            s0 + dt_s * c0,
            s1 + dt_s * c1,
            s2 + dt_s * c2,
            s3 + dt_s * c3,
            s4 + dt_s * c4,
            s5 + dt_s * c5,
            s6 + dt_s * c6,
            s7 + dt_s * c7,
            s8 + dt_s * c8,
            s9 + dt_s * c9,
            s10 + dt_s * c10,
            s11 + dt_s * c11,
            s12 + dt_s * c12,
        ]
    )
    d0, d1, d2, d3, d4, d5, d6, d7, d8, d9, d10, d11, d12 = k4
    h6 = dt_s / 6.0
    out = [
        s0 + h6 * (a0 + 2.0 * (b0 + c0) + d0),
        s1 + h6 * (a1 + 2.0 * (b1 + c1) + d1),
        s2 + h6 * (a2 + 2.0 * (b2 + c2) + d2),
        s3 + h6 * (a3 + 2.0 * (b3 + c3) + d3),
        s4 + h6 * (a4 + 2.0 * (b4 + c4) + d4),
        s5 + h6 * (a5 + 2.0 * (b5 + c5) + d5),
        s6 + h6 * (a6 + 2.0 * (b6 + c6) + d6),
        s7 + h6 * (a7 + 2.0 * (b7 + c7) + d7),
        s8 + h6 * (a8 + 2.0 * (b8 + c8) + d8),
        s9 + h6 * (a9 + 2.0 * (b9 + c9) + d9),
        s10 + h6 * (a10 + 2.0 * (b10 + c10) + d10),
        s11 + h6 * (a11 + 2.0 * (b11 + c11) + d11),
        s12 + h6 * (a12 + 2.0 * (b12 + c12) + d12),
    ]
    normalise_quaternion(out)
    return out


def normalise_quaternion(s: list[float]) -> None:
    """Renormalise the quaternion part of a state in place."""
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if n > 0.0:
        inv = 1.0 / n
        s[6], s[7], s[8], s[9] = qw * inv, qx * inv, qy * inv, qz * inv

"""6-DOF rigid body with a quaternion attitude, integrated by fixed-step RK4 (`rk4_step`). The readable model
(sitl/physics/readable.py) steps the world with these functions; the kernel that runs (`World._rk4`) writes
`rigid_body_derivative`, the contact laws and `rk4_step` out in one stage loop, tested equal to it
(tests/sitl/test_kernel.py).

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


def normalise_quaternion(s: list[float]) -> None:
    """Renormalise the quaternion part of a state in place."""
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if n > 0.0:
        inv = 1.0 / n
        s[6], s[7], s[8], s[9] = qw * inv, qx * inv, qy * inv, qz * inv


def rk4_step(s: list[float], dt_s: float, derivative: Callable[[list[float]], list[float]]) -> list[float]:
    """One classical RK4 step of `s' = derivative(s)`, the quaternion renormalised afterwards:
    k1 = f(s), k2 = f(s + dt/2 k1), k3 = f(s + dt/2 k2), k4 = f(s + dt k3), s + dt/6 (k1 + 2 k2 + 2 k3 + k4)."""
    h2 = 0.5 * dt_s
    k1 = derivative(s)
    k2 = derivative([x + h2 * k for x, k in zip(s, k1, strict=True)])
    k3 = derivative([x + h2 * k for x, k in zip(s, k2, strict=True)])
    k4 = derivative([x + dt_s * k for x, k in zip(s, k3, strict=True)])
    h6 = dt_s / 6.0
    out = [x + h6 * (a + 2.0 * (b + c) + d) for x, a, b, c, d in zip(s, k1, k2, k3, k4, strict=True)]
    normalise_quaternion(out)
    return out

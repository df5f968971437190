"""The readable model of one physics step: the world's equations one law per function, as SPEC and the module
docstrings state them, composed the plain way. It is the source of truth for `World._rk4` (the kernel that runs,
which writes the same laws out in one stage loop for speed): tests/sitl/test_kernel.py steps both side by side
over free flight, wind, ground contact and target contact with stick and slip, and `uam bench sitl` flies the
same flight through both. `World(..., readable=True)` runs this model instead of the kernel (slower).

The laws, over one step with the inputs held (`World._hold_inputs`):
- rotation R(q): FRD body -> NED (`companion.control.frames.rotation_from_quat`);
- drag: quadratic per body axis on the air-relative velocity, f_b = -k_d |u_b| u_b (`drag_body`);
- thrust: -T along z_B (FRD z is down);
- contact: the target at the arm tip and the ground at the four feet, each a `FrictionPoint.force` (spring-damper
  normal, Coulomb stick and slip), at the point's position p + R r and velocity v + R (omega x r + r');
- moments: r x R^T f for each contact, plus the held rotor, joint-reaction and disturbance torques;
- rigid body: `rigid_body_derivative` (Newton with gravity, quaternion kinematics, Euler's equations);
- integration: `rk4_step` (classical RK4, the quaternion renormalised).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from companion.control.frames import rotation_from_quat as rotation
from sitl.physics.rigid_body import rigid_body_derivative, rk4_step
from sitl.physics.types import Vec3

if TYPE_CHECKING:
    from sitl.physics.contact import FrictionPoint
    from sitl.physics.world import World

Rotation = tuple[Vec3, Vec3, Vec3]


def body_to_ned(r: Rotation, v: Vec3) -> Vec3:
    return (
        r[0][0] * v[0] + r[0][1] * v[1] + r[0][2] * v[2],
        r[1][0] * v[0] + r[1][1] * v[1] + r[1][2] * v[2],
        r[2][0] * v[0] + r[2][1] * v[1] + r[2][2] * v[2],
    )


def ned_to_body(r: Rotation, v: Vec3) -> Vec3:
    return (
        r[0][0] * v[0] + r[1][0] * v[1] + r[2][0] * v[2],
        r[0][1] * v[0] + r[1][1] * v[1] + r[2][1] * v[2],
        r[0][2] * v[0] + r[1][2] * v[1] + r[2][2] * v[2],
    )


def cross(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def drag_body(air_velocity_body_m_s: Vec3, k_drag: Vec3) -> Vec3:
    """Quadratic drag per body axis, N: -k |u| u (k = rho Cd A / 2)."""
    return tuple(-k * abs(u) * u for u, k in zip(air_velocity_body_m_s, k_drag, strict=True))  # type: ignore[return-value]


def point_contact(
    plane: FrictionPoint, r: Rotation, pos: Vec3, vel: Vec3, omega: Vec3, r_body: Vec3, r_rate_body: Vec3
) -> tuple[Vec3, Vec3]:
    """(force on the vehicle NED, its moment about the centre FRD) of a body point `r_body` (moving at
    `r_rate_body` in the body) against a plane, its stick anchor as held over the step."""
    p = body_to_ned(r, r_body)
    rel = cross(omega, r_body)
    u = body_to_ned(r, (rel[0] + r_rate_body[0], rel[1] + r_rate_body[1], rel[2] + r_rate_body[2]))
    f = plane.force(pos[0] + p[0], pos[1] + p[1], pos[2] + p[2], vel[0] + u[0], vel[1] + u[1], vel[2] + u[2])
    return f, cross(r_body, ned_to_body(r, f))


def derivative(world: World, s: list[float]) -> list[float]:
    """The state's time derivative under the world's held inputs: the sum of the laws above."""
    (wn, we, wd, kdx, kdy, kdz, thrust, efn, efe, efd, dfn, dfe, dfd, htx, hty, htz, tip_active, ground_active) = (
        world._held
    )
    pos, vel, omega = (s[0], s[1], s[2]), (s[3], s[4], s[5]), (s[10], s[11], s[12])
    r = rotation((s[6], s[7], s[8], s[9]))
    drag = drag_body(ned_to_body(r, (vel[0] - wn, vel[1] - we, vel[2] - wd)), (kdx, kdy, kdz))
    f = body_to_ned(r, (drag[0], drag[1], drag[2] - thrust))
    force = [f[0] + efn + dfn, f[1] + efe + dfe, f[2] + efd + dfd]
    torque = [htx, hty, htz]
    contacts = []
    if tip_active and world._target is not None:
        contacts.append((world._target, world._tip_b, world._tip_rate_b))
    if ground_active:
        contacts.extend((foot, (rx, ry, rz), (0.0, 0.0, 0.0)) for foot, rx, ry, rz in world._feet_geom)
    for plane, r_body, r_rate in contacts:
        fc, tc = point_contact(plane, r, pos, vel, omega, r_body, r_rate)
        for i in range(3):
            force[i] += fc[i]
            torque[i] += tc[i]
    return rigid_body_derivative(
        s,
        (force[0], force[1], force[2]),
        (torque[0], torque[1], torque[2]),
        world.mass_kg,
        world._inertia,
        world._g,
        world._lock,
    )


def step_state(world: World, s: list[float], dt_s: float) -> list[float]:
    """The state one step on: RK4 of `derivative` (what `World._rk4(s, dt_s)` computes)."""
    return rk4_step(s, dt_s, lambda x: derivative(world, x))

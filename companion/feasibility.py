"""Which missions can be flown: the bounds of SPEC section 3 ("Which missions can be flown"), checked before arming.

`violations(geometry, mission, envelope)` returns what a mission asks beyond what the vehicle, the loop and the
autopilot allow, one sentence per violated limit naming the config keys (empty: flyable). Every bound comes from
the contact equilibrium `T(f) = m g e3 - f n` (`Geometry.thrust_axis`, SPEC section 3) over the forces the profile
passes through (0 on the approach, the preload, the ramp up to `force_n`, the release back down):

1. Tilt. The equilibrium tilt `acos(T_z / |T|)` must fit under the loop's command clamp (`control.tilt_max_deg`:
   above it the loop cannot command the force at all) and, with a margin, under the supervisor's abort
   (`safety.tilt_max_deg`). The margin is the tilt the loop needs to reject a disturbance: to add a force `D`
   across the thrust it tilts the thrust by `atan(D / |T|)`, so the margin is largest where the collective is
   least (a slope pushed from above). `D = DISTURBANCE_RESERVE * m g` (10 % of the weight): the fan's and the
   wind's drag on a 680 mm frame (about 1-2 N at 4-6 m/s), friction's stick-slip and the contact's transients,
   the things the rehearsals throw at it.
2. Collective. `|T|` must stay inside what the loop can command with the reserve `D` on both sides: at most
   `THRUST_USE_MAX` of the top collective (ArduPilot's and PX4's mixers give attitude priority over collective
   and cut the collective near full throttle, so the top 20 % is the attitude loop's), and at least the least
   collective for attitude authority, `m g / contact_lateral_filter_full` (0.4 m g with the flight defaults): the
   weight-to-collective ratio at which `FlightController`'s low-collective handling is complete; below it the
   motors run near idle (ArduPilot's MOT_SPIN_MIN 0.15 is 0.4 m g on a vehicle hovering at 0.37 throttle) and the
   differential thrust of attitude control, yaw above all, is gone. The vertical part `T_z` must also stay above
   the loop's floor of `0.1 m g` (`FlightController.step` never commands less), or the force lifts the vehicle off.
3. Force rate. The loop sets the force through the thrust direction; the autopilot's attitude loop follows the
   pitch target as a first-order lag of time constant `tau` (`control.attitude_time_constant_s`, bandwidth
   `1 / tau`). Following a pitch ramp `theta'` a first-order loop trails by `tau theta'`, and while it trails the
   thrust is that angle off the equilibrium: a force of `|T| sin(tau theta')` across the thrust that the loop must
   reject like a disturbance. So the lag must stay within the same headroom as in 1, `tau theta' <= atan(D / |T|)`.
   From `theta(f) = atan2(-f n_x, m g - f n_z)` the pitch moves at `theta' = (d theta / d f) f'` with
   `d theta / d f = -n_x m g / |T|^2`, largest where `|T|` is least; the quintic's rate peaks at 1.875 times its
   mean, `f'_max = 1.875 (force_n - preload_n) / ramp_s` (and `/ release_s` for the release). The check takes the
   peak rate at every force of the ramp (an upper bound on the worst point). On a floor (`n_x = 0`) the pitch
   does not move and the bound is void.
4. Joint. The contact pose `Geometry.arm_joint_rad(force_n)` (the joint is set once, before the approach, for the
   target force) and the stow angle must lie inside the servo's `angle_min_rad..angle_max_rad`.

Pure: no clock, no I/O.
"""

from __future__ import annotations

import dataclasses
import math

from companion.control.params import param, validate
from companion.mission import Geometry, MissionParams

DISTURBANCE_RESERVE = 0.1  # of the weight: the force the loop keeps in hand for disturbances (1, 2, 3)
THRUST_USE_MAX = 0.8  # of the top collective: the rest is the mixer's for attitude control (2)
LIFT_OFF_FLOOR = 0.1  # of the weight: FlightController.step's floor on the vertical thrust (2)
QUINTIC_PEAK_RATE = 1.875  # the quintic's peak rate / its mean rate (3)
_FORCE_SAMPLES = 200  # forces examined between 0 and force_n
_ANGLE_EPS_RAD = 1e-9


@dataclasses.dataclass(frozen=True, slots=True)
class FlightEnvelope:
    """What the loop, the vehicle and the autopilot allow (the config's limits, gathered)."""

    tilt_command_max_deg: float = param(40.0, unit="deg", min=0.0, max=90.0, doc="the loop's tilt clamp")
    tilt_abort_deg: float = param(45.0, unit="deg", min=0.0, max=90.0, doc="the supervisor's tilt abort")
    thrust_low_n: float = param(0.0, unit="N", min=0.0, doc="least collective the loop can command")
    thrust_high_n: float = param(42.9, unit="N", min=0.0, doc="most collective the loop can command")
    collective_min_weight_fraction: float = param(
        0.4, unit="-", min=0.0, max=1.0, doc="least collective for attitude authority, of the weight"
    )
    attitude_time_constant_s: float = param(
        0.16, unit="s", min=0.0, max=2.0, doc="the autopilot's attitude loop as a first-order lag"
    )
    joint_min_rad: float = param(0.0, unit="rad", min=-math.pi, max=math.pi, doc="servo.angle_min_rad")
    joint_max_rad: float = param(math.pi / 2, unit="rad", min=-math.pi, max=math.pi, doc="servo.angle_max_rad")

    def __post_init__(self) -> None:
        validate(self)


def _thrust_n(geometry: Geometry, force_n: float) -> tuple[float, float]:
    """(|T|, T_z) of the equilibrium m g e3 - f n pushing `force_n` (SPEC section 3)."""
    n = geometry.normal
    tz = geometry.weight_n - force_n * n[2]
    return math.hypot(force_n * math.hypot(n[0], n[1]), tz), tz


def tilt_rad(geometry: Geometry, force_n: float) -> float:
    """Tilt of the equilibrium thrust from vertical (rad) for `force_n`."""
    return math.acos(max(-1.0, min(1.0, geometry.thrust_axis(force_n)[2])))


def pitch_per_newton(geometry: Geometry, force_n: float) -> float:
    """d theta / d f of the equilibrium pitch (rad/N), by a central difference of `Geometry.pitch`."""
    h = 1e-4
    lo = max(force_n - h, 0.0)
    return (geometry.pitch(force_n + h) - geometry.pitch(lo)) / (force_n + h - lo)


def disturbance_tilt_rad(geometry: Geometry, force_n: float) -> float:
    """The tilt the loop needs to add the reserve force across the equilibrium thrust: atan(D / |T|)."""
    return math.atan2(DISTURBANCE_RESERVE * geometry.weight_n, _thrust_n(geometry, force_n)[0])


def _inclination_deg(geometry: Geometry) -> float:
    """The target's inclination from the horizontal (deg), from its normal (SPEC section 3)."""
    n = geometry.normal
    return math.degrees(math.atan2(math.hypot(n[0], n[1]), n[2]))


def _forces(geometry: Geometry, force_n: float) -> list[float]:
    """Forces the profile passes through: 0..force_n, with the least |T| (at f = m g n_z) where it lies inside."""
    forces = [force_n * i / _FORCE_SAMPLES for i in range(_FORCE_SAMPLES + 1)]
    f_min_thrust = geometry.weight_n * geometry.normal[2]
    if 0.0 < f_min_thrust < force_n:
        forces.append(f_min_thrust)
    return forces


def _tilt_violations(geometry: Geometry, mission: MissionParams, env: FlightEnvelope) -> list[str]:
    f = mission.force_n
    out = []
    tilt = math.degrees(max(tilt_rad(geometry, x) for x in _forces(geometry, f)))
    if tilt > env.tilt_command_max_deg:
        out.append(
            f"mission.force_n = {f:g} N needs {tilt:.1f} deg of tilt, above control.tilt_max_deg = "
            f"{env.tilt_command_max_deg:g} deg (the loop's clamp)"
        )
    worst = max(_forces(geometry, f), key=lambda x: tilt_rad(geometry, x) + disturbance_tilt_rad(geometry, x))
    need = math.degrees(tilt_rad(geometry, worst))
    margin = math.degrees(disturbance_tilt_rad(geometry, worst))
    if need + margin > env.tilt_abort_deg:
        out.append(
            f"mission.force_n = {f:g} N needs {need:.1f} deg of tilt at {worst:.3g} N plus {margin:.1f} deg of "
            f"headroom for disturbances, above safety.tilt_max_deg = {env.tilt_abort_deg:g} deg"
        )
    return out


def _thrust_violations(geometry: Geometry, mission: MissionParams, env: FlightEnvelope) -> list[str]:
    f, w = mission.force_n, geometry.weight_n
    reserve = DISTURBANCE_RESERVE * w
    forces = _forces(geometry, f)
    tz_least = min(_thrust_n(geometry, x)[1] for x in forces)
    if tz_least <= LIFT_OFF_FLOOR * w:
        return [
            f"mission.force_n = {f:g} N cannot be formed on a surface inclined {_inclination_deg(geometry):.3g} deg "
            f"by a vehicle weighing {w:.2f} N: it leaves {tz_least:.2f} N of vertical thrust, under the loop's floor "
            f"of {LIFT_OFF_FLOOR * w:.2f} N (it would lift the vehicle off)"
        ]
    out = []
    most = max(_thrust_n(geometry, x)[0] for x in forces)
    high = THRUST_USE_MAX * env.thrust_high_n
    if most + reserve > high:
        out.append(
            f"mission.force_n = {f:g} N needs {most:.1f} N of collective plus {reserve:.1f} N in reserve, above "
            f"{high:.1f} N ({THRUST_USE_MAX:.0%} of the {env.thrust_high_n:.1f} N the thrust model and "
            f"vehicle.thrust_max_n allow)"
        )
    least = min(_thrust_n(geometry, x)[0] for x in forces)
    low = max(env.thrust_low_n + reserve, env.collective_min_weight_fraction * w)
    if least < low:
        out.append(
            f"mission.force_n = {f:g} N leaves {least:.1f} N of collective, below the {low:.1f} N the attitude "
            f"loop needs for its authority ({env.collective_min_weight_fraction:.0%} of the weight)"
        )
    return out


def pitch_lag_rad(geometry: Geometry, force_n: float, rate_n_s: float, time_constant_s: float) -> float:
    """How far a first-order attitude loop of `time_constant_s` trails the equilibrium pitch while the force
    moves at `rate_n_s` through `force_n`: tau * (d theta / d f) * f'."""
    return time_constant_s * abs(pitch_per_newton(geometry, force_n) * rate_n_s)


def _rate_violations(geometry: Geometry, mission: MissionParams, env: FlightEnvelope) -> list[str]:
    m = mission
    forces = [x for x in _forces(geometry, m.force_n) if x >= m.preload_n]
    tau = env.attitude_time_constant_s
    out = []
    for what, key, duration in (("ramp", "mission.ramp_s", m.ramp_s), ("release", "mission.release_s", m.release_s)):
        rate = QUINTIC_PEAK_RATE * (m.force_n - m.preload_n) / duration
        worst = max(forces, key=lambda x: pitch_lag_rad(geometry, x, rate, tau) - disturbance_tilt_rad(geometry, x))
        lag = pitch_lag_rad(geometry, worst, rate, tau)
        room = disturbance_tilt_rad(geometry, worst)
        if lag > room:
            shortest = duration * lag / room
            out.append(
                f"{key} = {duration:g} s is too fast: the {what}'s peak {rate:.1f} N/s moves the pitch at "
                f"{math.degrees(lag / tau):.1f} deg/s, which the attitude loop (control.attitude_time_constant_s = "
                f"{tau:g} s) trails by {math.degrees(lag):.1f} deg, over the {math.degrees(room):.1f} deg of "
                f"headroom (at least {shortest:.2f} s)"
            )
    return out


def _joint_violations(geometry: Geometry, mission: MissionParams, env: FlightEnvelope) -> list[str]:
    lo, hi = env.joint_min_rad, env.joint_max_rad
    inclination = _inclination_deg(geometry)
    out = []
    pose = geometry.arm_joint_rad(mission.force_n)
    for what, angle in (("the contact pose", pose), ("mission.stow_joint_rad", mission.stow_joint_rad)):
        if not lo - _ANGLE_EPS_RAD <= angle <= hi + _ANGLE_EPS_RAD:
            out.append(
                f"servo: {what} needs a joint angle of {math.degrees(angle):.1f} deg (target inclined "
                f"{inclination:.3g} deg, force {mission.force_n:g} N), outside servo.angle_min_rad..angle_max_rad = "
                f"{math.degrees(lo):.1f}..{math.degrees(hi):.1f} deg"
            )
    return out


def violations(geometry: Geometry, mission: MissionParams, envelope: FlightEnvelope) -> list[str]:
    """What `mission` on `geometry` asks beyond `envelope`, one sentence per limit (empty: it can be flown)."""
    return [
        *_joint_violations(geometry, mission, envelope),
        *_thrust_violations(geometry, mission, envelope),
        *_tilt_violations(geometry, mission, envelope),
        *_rate_violations(geometry, mission, envelope),
    ]

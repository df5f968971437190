"""Attitude controllers of the emulated flight controller: ArduPilot's cascade and the paper's NGFTSMC.

Both take an `AttitudeDemand` (SET_ATTITUDE_TARGET: quaternion body FRD -> NED, optional feed-forward
body rates, normalized thrust) and an `AttitudeSample`, and return normalized `AxisDemands` for the
mixer. Throttle passes through unchanged (GUIDED_NOGPS with GUID_OPTIONS bit 3: thrust, no angle boost).

ArduPilot's path (AC_AttitudeControl::input_quaternion -> attitude_controller_run_quat ->
AC_AttitudeControl_Multi::rate_controller_run), as reproduced here:
1. Input shaping: the attitude target moves towards the demand with, per body axis,
   rate = accel-limited sqrt_controller(error, 1 / ATC_INPUT_TC, ATC_ACCEL_x_MAX) + feed-forward rate,
   the rate itself slewed by ATC_ACCEL_x_MAX, then the target quaternion is integrated.
2. Angle P: the target-vs-body error is split into a thrust-vector tilt and a heading part
   (thrust_heading_rotation_angles), rate target = sqrt_controller(error, ATC_ANG_x_P, accel / 2),
   limited by ATC_RATE_x_MAX, plus the target's rates rotated into the body frame.
3. Rate PID (AC_PID::update_all): FLTT on the target, FLTE on the error, FLTD on the error's
   derivative, integrator clamped to IMAX and frozen in the direction of a motor limit.

NaN policy (the same for both controllers): a non-finite value in the attitude sample makes
`update` return zero roll/pitch/yaw demands with the demanded throttle (ArduPilot's AC_PID returns 0
for a non-finite input), leaves every integrator, filter and the shaped target untouched, and counts
it in `rejected_samples` (`last_sample_rejected` is True). A non-finite or non-unit demand, or a bad
`dt_s`, is the caller's error and raises ValueError.

Signs (FRD): positive roll = right side down, positive pitch = nose up, positive yaw = nose right; a
positive axis demand produces a positive torque about that axis (see `sitl.autopilot.mixer`).
"""

from __future__ import annotations

import dataclasses
import functools
import math

from companion.control.model import RbfParams, SlidingModeGains
from companion.control.params import param, validate
from companion.control.sliding_mode import SlidingModeChannel
from sitl.autopilot.types import AttitudeDemand, AxisDemands, MixerOutput, new_axis_demands
from sitl.physics.types import AttitudeSample, Quat, Vec3

try:  # the compiled attitude-loop geometry (`_kernel.c`), built with the physics kernel where a C compiler is there
    from sitl.physics import _kernel as _compiled
except ImportError:  # not built: the Python functions below, same results
    _compiled = None

DT_MIN_S = 1e-4
DT_MAX_S = 0.05  # a longer gap is clamped: the integrators and the shaper must not jump
UNIT_QUAT_TOLERANCE = 1e-3  # |q| may differ from 1 by this much (then it is normalised)
THRUST_ERROR_ANGLE_RAD = math.radians(30.0)  # AC_ATTITUDE_THRUST_ERROR_ANGLE
ACCEL_RP_CONTROLLER_MIN_RAD_S2 = math.radians(40.0)  # AC_ATTITUDE_ACCEL_RP_CONTROLLER_MIN_RADSS
ACCEL_RP_CONTROLLER_MAX_RAD_S2 = math.radians(720.0)
ACCEL_Y_CONTROLLER_MIN_RAD_S2 = math.radians(10.0)
ACCEL_Y_CONTROLLER_MAX_RAD_S2 = math.radians(120.0)
_ZERO3: Vec3 = (0.0, 0.0, 0.0)


# --- quaternion helpers (w, x, y, z); q maps body vectors into the world frame -----------------------


def quat_mul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conj(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def quat_rotate(q: Quat, v: Vec3) -> Vec3:
    """q v q* : a vector of q's body frame expressed in its parent frame."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 (q_vec x v); v' = v + w t + q_vec x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def quat_normalize(q: Quat) -> Quat:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_from_rotation_vector(v: Vec3) -> Quat:
    angle = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if angle < 1e-12:
        return (1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2])
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), v[0] * s, v[1] * s, v[2] * s)


def quat_to_rotation_vector(q: Quat) -> Vec3:
    """Axis * angle of the shortest rotation (angle in [0, pi])."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    sin_half = math.sqrt(x * x + y * y + z * z)
    if sin_half < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(sin_half, w) / sin_half
    return (x * k, y * k, z * k)


def yaw_of(q: Quat) -> float:
    """ZYX yaw of a body FRD -> NED quaternion, rad, positive clockwise seen from above."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def thrust_heading_rotation_angles(target: Quat, body: Quat) -> tuple[Vec3, float]:
    """ArduPilot's attitude error: rotation (body frame, rad) taking the body to the target.

    x, y tilt the thrust vector onto the target's; z is the heading rotation left after that.
    Returns (error, thrust_error_angle_rad).
    """
    # Runs on every main-loop step: quat_rotate / quat_conj / quat_mul / the rotation-vector helpers are
    # inlined with exactly their floating-point operations (so the result is bit-identical to them).
    sqrt = math.sqrt
    tw, tx, ty, tz = target
    bw, bx, by, bz = body
    # t_vec = quat_rotate(target, up), b_vec = quat_rotate(body, up), up = (0, 0, -1)
    ux = 2.0 * (ty * -1.0 - tz * 0.0)
    uy = 2.0 * (tz * 0.0 - tx * -1.0)
    uz = 2.0 * (tx * 0.0 - ty * 0.0)
    t0 = 0.0 + tw * ux + (ty * uz - tz * uy)
    t1 = 0.0 + tw * uy + (tz * ux - tx * uz)
    t2 = -1.0 + tw * uz + (tx * uy - ty * ux)
    ux = 2.0 * (by * -1.0 - bz * 0.0)
    uy = 2.0 * (bz * 0.0 - bx * -1.0)
    uz = 2.0 * (bx * 0.0 - by * 0.0)
    b0 = 0.0 + bw * ux + (by * uz - bz * uy)
    b1 = 0.0 + bw * uy + (bz * ux - bx * uz)
    b2 = -1.0 + bw * uz + (bx * uy - by * ux)
    c0 = b1 * t2 - b2 * t1
    c1 = b2 * t0 - b0 * t2
    c2 = b0 * t1 - b1 * t0
    dot = b0 * t0 + b1 * t1 + b2 * t2
    dot = dot if dot < 1.0 else 1.0  # min(1.0, dot)
    thrust_error = math.acos(dot if dot > -1.0 else -1.0)  # max(-1.0, .)
    length = sqrt(c0**2 + c1**2 + c2**2)
    if length < 1e-12 or thrust_error == 0.0:
        ax, ay, az = 0.0, 0.0, -1.0
    else:
        ax, ay, az = c0 / length, c1 / length, c2 / length
    # axis_b = quat_rotate(quat_conj(body), axis)
    nx, ny, nz = -bx, -by, -bz
    ux = 2.0 * (ny * az - nz * ay)
    uy = 2.0 * (nz * ax - nx * az)
    uz = 2.0 * (nx * ay - ny * ax)
    v0 = (ax + bw * ux + (ny * uz - nz * uy)) * thrust_error
    v1 = (ay + bw * uy + (nz * ux - nx * uz)) * thrust_error
    v2 = (az + bw * uz + (nx * uy - ny * ux)) * thrust_error
    # correction = quat_from_rotation_vector(axis_b * thrust_error)
    angle = sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if angle < 1e-12:
        cw, cx, cy, cz = 1.0, 0.5 * v0, 0.5 * v1, 0.5 * v2
    else:
        s = math.sin(0.5 * angle) / angle
        cw, cx, cy, cz = math.cos(0.5 * angle), v0 * s, v1 * s, v2 * s
    # rot = quat_to_rotation_vector(correction)
    w, x, y, z = (-cw, -cx, -cy, -cz) if cw < 0.0 else (cw, cx, cy, cz)
    sin_half = sqrt(x * x + y * y + z * z)
    if sin_half < 1e-12:
        r0, r1 = 2.0 * x, 2.0 * y
    else:
        k = 2.0 * math.atan2(sin_half, w) / sin_half
        r0, r1 = x * k, y * k
    # heading = quat_conj(correction) * quat_conj(body) * target
    aw, ax, ay, az = cw, -cx, -cy, -cz
    hw = aw * bw - ax * nx - ay * ny - az * nz
    hx = aw * nx + ax * bw + ay * nz - az * ny
    hy = aw * ny - ax * nz + ay * bw + az * nx
    hz = aw * nz + ax * ny - ay * nx + az * bw
    w = hw * tw - hx * tx - hy * ty - hz * tz
    x = hw * tx + hx * tw + hy * tz - hz * ty
    y = hw * ty - hx * tz + hy * tw + hz * tx
    z = hw * tz + hx * ty - hy * tx + hz * tw
    # its rotation vector's z (quat_to_rotation_vector)
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    sin_half = sqrt(x * x + y * y + z * z)
    if sin_half < 1e-12:
        r2 = 2.0 * z
    else:
        r2 = z * (2.0 * math.atan2(sin_half, w) / sin_half)
    return (r0, r1, r2), thrust_error


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt_s: float) -> float:
    """ArduPilot's sqrt_controller: linear near zero, sqrt (constant deceleration) far away."""
    if second_ord_lim <= 0.0:
        rate = error * p
    elif p == 0.0:
        rate = math.copysign(math.sqrt(2.0 * second_ord_lim * abs(error)), error)
    else:
        linear_dist = second_ord_lim / (p * p)
        if error > linear_dist:
            rate = math.sqrt(2.0 * second_ord_lim * (error - linear_dist / 2.0))
        elif error < -linear_dist:
            rate = -math.sqrt(2.0 * second_ord_lim * (-error - linear_dist / 2.0))
        else:
            rate = error * p
    # Do not overshoot the error in one step: max(-bound, min(bound, rate)), as comparisons.
    bound = abs(error) / dt_s
    rate = rate if rate < bound else bound
    return rate if rate > -bound else -bound


def input_shaping_angle(
    error: float,
    input_tc_s: float,
    accel_max: float,
    target_rate: float,
    desired_rate: float,
    rate_max: float,
    dt_s: float,
) -> float:
    """ArduPilot's input_shaping_angle: the shaped target's new rate about one axis (rad/s)."""
    return _shaped_rate(error, 1.0 / max(input_tc_s, 0.01), accel_max, target_rate, desired_rate, rate_max, dt_s)


def _shaped_rate(
    error: float, p: float, accel_max: float, target_rate: float, desired_rate: float, rate_max: float, dt_s: float
) -> float:
    """input_shaping_angle with p = 1 / max(ATC_INPUT_TC, 0.01) given; every max/min written as a comparison."""
    rate = desired_rate + sqrt_controller(error, p, accel_max, dt_s)
    if rate_max > 0.0:
        rate = rate if rate < rate_max else rate_max
        rate = rate if rate > -rate_max else -rate_max
    if accel_max > 0.0:
        delta = accel_max * dt_s
        hi = target_rate + delta
        lo = target_rate - delta
        rate = rate if rate < hi else hi
        rate = rate if rate > lo else lo
    return rate


@functools.lru_cache(maxsize=64)  # the loops see only a few distinct steps (400 Hz on 1 kHz physics: two)
def _lowpass_alpha(dt_s: float, cutoff_hz: float) -> float:
    if cutoff_hz <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt_s / (dt_s + rc)


@functools.lru_cache(maxsize=64)
def _pid_alphas(dt_s: float, fltt_hz: float, flte_hz: float, fltd_hz: float) -> tuple[float, float, float]:
    """A rate PID's target, error and derivative filter coefficients for one step (one cache lookup a step)."""
    return _lowpass_alpha(dt_s, fltt_hz), _lowpass_alpha(dt_s, flte_hz), _lowpass_alpha(dt_s, fltd_hz)


def _finite(values: tuple[float, ...]) -> bool:
    return all(math.isfinite(v) for v in values)


def _clamp1(v: float) -> float:
    return -1.0 if v < -1.0 else 1.0 if v > 1.0 else v


def _check_demand(demand: AttitudeDemand) -> tuple[Quat, Vec3 | None]:
    isfinite = math.isfinite
    q = demand.q_wxyz
    w, x, y, z = q
    if not (isfinite(w) and isfinite(x) and isfinite(y) and isfinite(z)):
        raise ValueError(f"AttitudeDemand.q_wxyz = {q!r} is not finite")
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(norm - 1.0) > UNIT_QUAT_TOLERANCE:
        raise ValueError(f"AttitudeDemand.q_wxyz = {q!r} has norm {norm:.6g}, not 1 (the flavour must ignore it)")
    rates = demand.body_rates_frd_rad_s
    if rates is not None and not (isfinite(rates[0]) and isfinite(rates[1]) and isfinite(rates[2])):
        raise ValueError(f"AttitudeDemand.body_rates_frd_rad_s = {rates!r} is not finite")
    if not isfinite(demand.throttle):
        raise ValueError(f"AttitudeDemand.throttle = {demand.throttle!r} is not finite")
    return (w / norm, x / norm, y / norm, z / norm), rates  # quat_normalize(q)


# --- parameters --------------------------------------------------------------------------------------


def _rate_p(default: float, axis: str) -> float:
    return param(default, unit="1/(rad/s)", min=0.0, max=2.0, doc=f"ATC_RAT_{axis}_P: rate P gain")


def _rate_i(default: float, axis: str) -> float:
    return param(default, unit="1/rad", min=0.0, max=2.0, doc=f"ATC_RAT_{axis}_I: rate I gain")


def _rate_d(default: float, axis: str) -> float:
    return param(default, unit="s/rad", min=0.0, max=0.1, doc=f"ATC_RAT_{axis}_D: rate D gain")


def _rate_imax(default: float, axis: str) -> float:
    return param(default, unit="-", min=0.0, max=1.0, doc=f"ATC_RAT_{axis}_IMAX: integrator limit")


def _filt(default: float, name: str) -> float:
    return param(default, unit="Hz", min=0.0, max=200.0, doc=f"ATC_RAT_{name}: low-pass cutoff, 0 = off")


def _ff(axis: str) -> float:
    return param(0.0, unit="1/(rad/s)", min=0.0, max=0.5, doc=f"ATC_RAT_{axis}_FF: rate feed-forward gain")


@dataclasses.dataclass(frozen=True, slots=True)
class ArduAttitudeParams:
    """ArduPilot ATC_* parameters (field = name without ATC_, lower case), tuned for the x680 preset.

    Angle loop, input shaping and acceleration limits are ArduPilot's defaults (ATC_ANG_*_P 4.5,
    ATC_INPUT_TC 0.15 s, ATC_ACCEL_R/P_MAX 110000 cdeg/s^2, ATC_ACCEL_Y_MAX 27000): they set the
    shaped target, which is what the reference capture's 10 deg step follows. The roll/pitch rate
    PIDs are tuned for the x680 (about 190 rad/s^2 per unit demand, 30 ms motors, 20 Hz gyro filter):
    P = I = 0.2, D = 0.01 (ArduPilot's defaults 0.135 / 0.135 / 0.0036 let the vehicle run ahead of
    the shaped target, t90 0.31 s; these give t10 0.063, t50 0.145, t90 0.34 s, 0.4 % overshoot,
    +-2 % in 0.48 s against the reference's 0.06 / 0.155 / 0.365 s, 0.3-0.5 %, 0.52 s, whose extra
    ~20 ms is the setpoint's transport delay). Yaw P/I are raised from 0.18/0.018 to 0.5/0.05
    because the x680's yaw authority is small (0.016 N m per N of thrust).
    """

    ang_rll_p: float = param(4.5, unit="1/s", min=0.0, max=20.0, doc="ATC_ANG_RLL_P: roll angle P")
    ang_pit_p: float = param(4.5, unit="1/s", min=0.0, max=20.0, doc="ATC_ANG_PIT_P: pitch angle P")
    ang_yaw_p: float = param(4.5, unit="1/s", min=0.0, max=20.0, doc="ATC_ANG_YAW_P: yaw angle P")
    rat_rll_p: float = _rate_p(0.2, "RLL")
    rat_rll_i: float = _rate_i(0.2, "RLL")
    rat_rll_d: float = _rate_d(0.01, "RLL")
    rat_rll_imax: float = _rate_imax(0.5, "RLL")
    rat_rll_fltt: float = _filt(20.0, "RLL_FLTT")
    rat_rll_flte: float = _filt(0.0, "RLL_FLTE")
    rat_rll_fltd: float = _filt(20.0, "RLL_FLTD")
    rat_rll_ff: float = _ff("RLL")
    rat_pit_p: float = _rate_p(0.2, "PIT")
    rat_pit_i: float = _rate_i(0.2, "PIT")
    rat_pit_d: float = _rate_d(0.01, "PIT")
    rat_pit_imax: float = _rate_imax(0.5, "PIT")
    rat_pit_fltt: float = _filt(20.0, "PIT_FLTT")
    rat_pit_flte: float = _filt(0.0, "PIT_FLTE")
    rat_pit_fltd: float = _filt(20.0, "PIT_FLTD")
    rat_pit_ff: float = _ff("PIT")
    rat_yaw_p: float = _rate_p(0.5, "YAW")
    rat_yaw_i: float = _rate_i(0.05, "YAW")
    rat_yaw_d: float = _rate_d(0.0, "YAW")
    rat_yaw_imax: float = _rate_imax(0.5, "YAW")
    rat_yaw_fltt: float = _filt(20.0, "YAW_FLTT")
    rat_yaw_flte: float = _filt(2.5, "YAW_FLTE")
    rat_yaw_fltd: float = _filt(0.0, "YAW_FLTD")
    rat_yaw_ff: float = _ff("YAW")
    input_tc: float = param(0.15, unit="s", min=0.0, max=1.0, doc="ATC_INPUT_TC: input shaping time constant")
    accel_r_max: float = param(110000.0, unit="cdeg/s^2", min=0.0, max=180000.0, doc="ATC_ACCEL_R_MAX, 0 = off")
    accel_p_max: float = param(110000.0, unit="cdeg/s^2", min=0.0, max=180000.0, doc="ATC_ACCEL_P_MAX, 0 = off")
    accel_y_max: float = param(27000.0, unit="cdeg/s^2", min=0.0, max=72000.0, doc="ATC_ACCEL_Y_MAX, 0 = off")
    rate_r_max: float = param(0.0, unit="deg/s", min=0.0, max=1080.0, doc="ATC_RATE_R_MAX, 0 = no limit")
    rate_p_max: float = param(0.0, unit="deg/s", min=0.0, max=1080.0, doc="ATC_RATE_P_MAX, 0 = no limit")
    rate_y_max: float = param(0.0, unit="deg/s", min=0.0, max=1080.0, doc="ATC_RATE_Y_MAX, 0 = no limit")
    rate_ff_enab: int = param(1, unit="-", min=0, max=1, doc="ATC_RATE_FF_ENAB: 1 = shape the input, 0 = step")
    ins_gyro_filter: float = param(20.0, unit="Hz", min=0.0, max=256.0, doc="INS_GYRO_FILTER: gyro low-pass")

    def __post_init__(self) -> None:
        validate(self)
        if self.rate_ff_enab not in (0, 1) or isinstance(self.rate_ff_enab, bool):
            raise ValueError(f"ArduAttitudeParams.rate_ff_enab = {self.rate_ff_enab!r} must be 0 or 1")

    def ardupilot_params(self) -> dict[str, float]:
        """The same values under their ArduPilot names (INS_GYRO_FILTER keeps its own prefix)."""
        out = {}
        for f in dataclasses.fields(self):
            name = f.name.upper() if f.name.startswith("ins_") else "ATC_" + f.name.upper()
            out[name] = float(getattr(self, f.name))
        return out

    @property
    def accel_max_rad_s2(self) -> Vec3:
        k = math.radians(0.01)
        return (self.accel_r_max * k, self.accel_p_max * k, self.accel_y_max * k)

    @property
    def rate_max_rad_s(self) -> Vec3:
        return (math.radians(self.rate_r_max), math.radians(self.rate_p_max), math.radians(self.rate_y_max))


# --- shared pieces -------------------------------------------------------------------------------------


def _shaped_rates(
    q: Quat,
    desired_q: Quat,
    rates_in: Vec3,
    rate_max: Vec3,
    rate_limited: bool,
    cur: Vec3,
    accel: Vec3,
    p: float,
    dt_s: float,
) -> Vec3:
    """InputShaper.shape's new target rates: the shaped target at `q` turning at `cur` moved towards `desired_q` and
    `rates_in` (its own body frame; `rate_max` per axis, applied when `rate_limited`; `accel` the acceleration
    limits, `p` the sqrt controller's gain)."""
    err_q = quat_mul(quat_conj(q), desired_q)
    err = quat_to_rotation_vector(err_q)
    vx, vy, vz = rates_in
    if rate_limited:
        vx, vy, vz = _ang_vel_limit(vx, rate_max[0]), _ang_vel_limit(vy, rate_max[1]), _ang_vel_limit(vz, rate_max[2])
    ff = quat_rotate(err_q, (vx, vy, vz))  # desired frame -> target frame
    return (
        _shaped_rate(err[0], p, accel[0], cur[0], ff[0], rate_max[0], dt_s),
        _shaped_rate(err[1], p, accel[1], cur[1], ff[1], rate_max[1], dt_s),
        _shaped_rate(err[2], p, accel[2], cur[2], ff[2], rate_max[2], dt_s),
    )


def _ang_vel_limit(v: float, m: float) -> float:
    """ang_vel_limit on one axis: max(-m, min(m, v)) as comparisons where m > 0, else v."""
    if m > 0.0:
        v = v if v < m else m
        v = v if v > -m else -m
    return v


def _advanced_attitude(q: Quat, rates: Vec3, dt_s: float) -> Quat:
    """InputShaper.advance's new target: `q` turned by the body `rates` over `dt_s`, normalised."""
    return quat_normalize(quat_mul(q, quat_from_rotation_vector((rates[0] * dt_s, rates[1] * dt_s, rates[2] * dt_s))))


class InputShaper:
    """ArduPilot's shaped attitude target (what ATTITUDE_TARGET reports), body FRD -> NED."""

    __slots__ = ("_accel", "_enabled", "_p", "_rate_limited", "_rate_max", "_tc", "q_wxyz", "rates_frd_rad_s")

    def __init__(self, input_tc_s: float, accel_max_rad_s2: Vec3, rate_max_rad_s: Vec3, enabled: bool) -> None:
        self._tc = input_tc_s
        self._p = 1.0 / max(input_tc_s, 0.01)  # input_shaping_angle's sqrt-controller gain
        self._accel = accel_max_rad_s2
        self._rate_max = rate_max_rad_s
        self._rate_limited = any(m > 0.0 for m in rate_max_rad_s)
        self._enabled = enabled
        self.q_wxyz: Quat = (1.0, 0.0, 0.0, 0.0)
        self.rates_frd_rad_s: Vec3 = _ZERO3  # in the target's own body frame

    def reset(self, q_wxyz: Quat) -> None:
        self.q_wxyz = quat_normalize(q_wxyz)
        self.rates_frd_rad_s = _ZERO3

    def shape(self, desired_q: Quat, desired_rates: Vec3 | None, dt_s: float) -> None:
        """Move the target's rates towards the demand (input_quaternion); `advance` integrates them."""
        rates_in = _ZERO3 if desired_rates is None else desired_rates
        if not self._enabled:
            self.q_wxyz = desired_q
            self.rates_frd_rad_s = rates_in
            return
        self.rates_frd_rad_s = _shaped_rates(
            self.q_wxyz,
            desired_q,
            rates_in,
            self._rate_max,
            self._rate_limited,
            self.rates_frd_rad_s,
            self._accel,
            self._p,
            dt_s,
        )

    def advance(self, dt_s: float) -> None:
        if not self._enabled:
            return
        self.q_wxyz = _advanced_attitude(self.q_wxyz, self.rates_frd_rad_s, dt_s)


class RatePid:
    """ArduPilot's AC_PID::update_all on one axis (output in normalized demand units)."""

    __slots__ = ("_d", "_ff", "_fltd", "_flte", "_fltt", "_i", "_imax", "_p", "_reset", "derivative",
                 "error", "integrator", "target")  # fmt: skip

    def __init__(self, p: float, i: float, d: float, imax: float, fltt: float, flte: float, fltd: float, ff: float):
        self._p, self._i, self._d, self._imax, self._ff = p, i, d, imax, ff
        self._fltt, self._flte, self._fltd = fltt, flte, fltd
        self.reset()

    def reset(self) -> None:
        self.target = 0.0
        self.error = 0.0
        self.derivative = 0.0
        self.integrator = 0.0
        self._reset = True

    def update(self, target: float, measurement: float, dt_s: float, limit: bool) -> float:
        if self._reset:
            self._reset = False
            self.target = filtered = target
            self.error = error = target - measurement
            self.derivative = derivative = 0.0
        else:
            alpha_t, alpha_e, alpha_d = _pid_alphas(dt_s, self._fltt, self._flte, self._fltd)
            last = self.error
            filtered = self.target
            self.target = filtered = filtered + alpha_t * (target - filtered)
            self.error = error = last + alpha_e * ((filtered - measurement) - last)
            derivative = self.derivative
            self.derivative = derivative = derivative + alpha_d * ((error - last) / dt_s - derivative)
        if self._i > 0.0:
            # Integrate unless a motor limit is hit, and then only in the direction that unwinds.
            integrator = self.integrator
            if not limit or (integrator > 0.0 > error) or (integrator < 0.0 < error):
                integrator += error * self._i * dt_s
                imax = self._imax
                integrator = integrator if integrator < imax else imax  # max(-imax, min(imax, .))
                self.integrator = integrator = integrator if integrator > -imax else -imax
        else:
            self.integrator = integrator = 0.0
        return error * self._p + integrator + derivative * self._d + filtered * self._ff


class _Base:
    """What both controllers share: demand checks, NaN policy, gyro filter and the shaped target."""

    def __init__(self, shaper: InputShaper, gyro_filter_hz: float) -> None:
        self._shaper = shaper
        self._gyro_hz = gyro_filter_hz
        self._gyro: Vec3 | None = None
        self._initialised = False
        self._limit_rp = False
        self._limit_yaw = False
        self.rejected_samples = 0
        self.last_sample_rejected = False

    @property
    def target_q_wxyz(self) -> Quat:
        """The shaped attitude target, body FRD -> NED (ArduPilot's ATTITUDE_TARGET.q)."""
        return self._shaper.q_wxyz

    @property
    def target_rates_frd_rad_s(self) -> Vec3:
        """The shaped target's body rates, rad/s (ArduPilot's ATTITUDE_TARGET body rates)."""
        return self._shaper.rates_frd_rad_s

    def note_mixer_limits(self, output: MixerOutput) -> None:
        """Feed the mixer's limit flags back (ArduPilot freezes the rate integrators on them)."""
        self._limit_rp = output.limit_roll_pitch
        self._limit_yaw = output.limit_yaw

    def _reset_base(self, q_wxyz: Quat) -> None:
        q = tuple(float(c) for c in q_wxyz)
        if len(q) != 4 or not _finite(q) or all(c == 0.0 for c in q):
            raise ValueError(f"reset: q_wxyz = {q_wxyz!r} is not a finite non-zero quaternion")
        self._shaper.reset((q[0], q[1], q[2], q[3]))
        self._gyro = None
        self._initialised = True
        self._limit_rp = self._limit_yaw = False

    def _prepare(self, dt_s: float, demand: AttitudeDemand, measured: AttitudeSample):
        """Checks; returns None on a rejected sample, else (dt, body q, gyro, desired q, desired rates)."""
        isfinite = math.isfinite
        # Inline (this runs every main-loop step): dt clamped to DT_MIN_S..DT_MAX_S; a sample is usable when
        # all seven values are finite and q is non-zero; the gyro is low-passed at INS_GYRO_FILTER.
        if not isfinite(dt_s) or dt_s <= 0.0:
            raise ValueError(f"dt_s = {dt_s!r} must be a positive finite number of seconds")
        dt = DT_MIN_S if DT_MIN_S > dt_s else dt_s
        dt = DT_MAX_S if DT_MAX_S < dt else dt
        q_des, rates = _check_demand(demand)
        q = measured.q_wxyz
        omega = measured.omega_frd_rad_s
        w, x, y, z = q
        if not (
            isfinite(w)
            and isfinite(x)
            and isfinite(y)
            and isfinite(z)
            and isfinite(omega[0])
            and isfinite(omega[1])
            and isfinite(omega[2])
            and (w != 0.0 or x != 0.0 or y != 0.0 or z != 0.0)
        ):
            self.rejected_samples += 1
            self.last_sample_rejected = True
            return None
        self.last_sample_rejected = False
        n = math.sqrt(w * w + x * x + y * y + z * z)
        body = (w / n, x / n, y / n, z / n)
        if not self._initialised:
            self.reset(body)
        g = self._gyro
        if g is None:
            self._gyro = g = omega
        else:
            a = _lowpass_alpha(dt, self._gyro_hz)
            self._gyro = g = (g[0] + a * (omega[0] - g[0]), g[1] + a * (omega[1] - g[1]), g[2] + a * (omega[2] - g[2]))
        return dt, body, g, q_des, rates

    def reset(self, q_wxyz: Quat) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


def _rate_targets(
    target_q: Quat,
    body: Quat,
    target_rates: Vec3,
    angle_p: Vec3,
    angle_accel: Vec3,
    rate_max: Vec3,
    gyro_z: float,
    dt: float,
) -> tuple[Vec3, Vec3]:
    """ArduAttitudeController's (attitude error, body rate targets): the angle P loop on the error from the body to
    the shaped target (sqrt controllers at `angle_accel`, limited to `rate_max` where > 0), plus the target's own
    `target_rates` in the body frame; yaw handed back to the gyro's `gyro_z` on large tilt errors."""
    err, thrust_err = thrust_heading_rotation_angles(target_q, body)
    # update_ang_vel_target_from_att_error
    t0 = sqrt_controller(err[0], angle_p[0], angle_accel[0], dt)
    t1 = sqrt_controller(err[1], angle_p[1], angle_accel[1], dt)
    t2 = sqrt_controller(err[2], angle_p[2], angle_accel[2], dt)
    t0, t1, t2 = _ang_vel_limit(t0, rate_max[0]), _ang_vel_limit(t1, rate_max[1]), _ang_vel_limit(t2, rate_max[2])
    ff = quat_rotate(quat_mul(quat_conj(body), target_q), target_rates)  # the target's rates in the body frame
    t0, t1, t2 = t0 + ff[0], t1 + ff[1], t2 + ff[2]
    # Large tilt errors: hand yaw back to the gyro so the thrust vector is corrected first.
    if thrust_err > 2.0 * THRUST_ERROR_ANGLE_RAD:
        t2 = gyro_z
    elif thrust_err > THRUST_ERROR_ANGLE_RAD:
        k = 1.0 - (thrust_err - THRUST_ERROR_ANGLE_RAD) / THRUST_ERROR_ANGLE_RAD
        t2 = gyro_z * (1.0 - k) + t2 * k
    return err, (t0, t1, t2)


# The compiled versions where the package built the kernel (sitl/physics/_kernel.c: the same arithmetic, bit for bit
# for finite inputs, tests/sitl/test_kernel.py); the Python ones stay as the fallback and under _python_*.
_python_thrust_heading_rotation_angles = thrust_heading_rotation_angles
_python_shaped_rates = _shaped_rates
_python_advanced_attitude = _advanced_attitude
_python_rate_targets = _rate_targets
if _compiled is not None:
    thrust_heading_rotation_angles = _compiled.thrust_heading_rotation_angles
    _shaped_rates = _compiled.shaped_rates
    _advanced_attitude = _compiled.advanced_attitude
    _rate_targets = _compiled.rate_targets


class ArduAttitudeController(_Base):
    """ArduPilot's quaternion attitude controller with shaped input and rate PIDs."""

    def __init__(self, params: ArduAttitudeParams) -> None:
        self.params = params
        shaper = InputShaper(params.input_tc, params.accel_max_rad_s2, params.rate_max_rad_s, params.rate_ff_enab == 1)
        super().__init__(shaper, params.ins_gyro_filter)
        p = params
        self._pids = (
            RatePid(p.rat_rll_p, p.rat_rll_i, p.rat_rll_d, p.rat_rll_imax, p.rat_rll_fltt, p.rat_rll_flte,
                    p.rat_rll_fltd, p.rat_rll_ff),
            RatePid(p.rat_pit_p, p.rat_pit_i, p.rat_pit_d, p.rat_pit_imax, p.rat_pit_fltt, p.rat_pit_flte,
                    p.rat_pit_fltd, p.rat_pit_ff),
            RatePid(p.rat_yaw_p, p.rat_yaw_i, p.rat_yaw_d, p.rat_yaw_imax, p.rat_yaw_fltt, p.rat_yaw_flte,
                    p.rat_yaw_fltd, p.rat_yaw_ff),
        )  # fmt: skip
        accel = p.accel_max_rad_s2
        # Angle-loop deceleration limits as update_ang_vel_target_from_att_error (half the input's).
        self._angle_accel = (
            min(max(accel[0] / 2.0, ACCEL_RP_CONTROLLER_MIN_RAD_S2), ACCEL_RP_CONTROLLER_MAX_RAD_S2),
            min(max(accel[1] / 2.0, ACCEL_RP_CONTROLLER_MIN_RAD_S2), ACCEL_RP_CONTROLLER_MAX_RAD_S2),
            min(max(accel[2] / 2.0, ACCEL_Y_CONTROLLER_MIN_RAD_S2), ACCEL_Y_CONTROLLER_MAX_RAD_S2),
        )
        self._angle_p = (p.ang_rll_p, p.ang_pit_p, p.ang_yaw_p)
        self._rate_max = p.rate_max_rad_s
        self.rate_targets_frd_rad_s: Vec3 = _ZERO3  # what the rate PIDs were asked for on the last step
        self.attitude_error_rad: Vec3 = _ZERO3  # body-frame rotation from the body to the target

    def reset(self, q_wxyz: Quat) -> None:
        """Start from attitude q_wxyz (body FRD -> NED): target = q, rates and integrators zero."""
        self._reset_base(q_wxyz)
        for pid in self._pids:
            pid.reset()
        self.rate_targets_frd_rad_s = _ZERO3
        self.attitude_error_rad = _ZERO3

    def update(self, dt_s: float, demand: AttitudeDemand, measured: AttitudeSample) -> AxisDemands:
        """One 400 Hz-style step: shaped target, angle P, rate PIDs -> normalized axis demands."""
        prep = self._prepare(dt_s, demand, measured)
        if prep is None:
            return AxisDemands(0.0, 0.0, 0.0, demand.throttle)
        dt, body, gyro, q_des, rates = prep
        shaper = self._shaper
        shaper.shape(q_des, rates, dt)
        target_q = shaper.q_wxyz
        err, targets = _rate_targets(
            target_q, body, shaper.rates_frd_rad_s, self._angle_p, self._angle_accel, self._rate_max, gyro[2], dt
        )
        t0, t1, t2 = targets
        shaper.advance(dt)
        self.attitude_error_rad = err
        self.rate_targets_frd_rad_s = targets
        pids = self._pids
        roll = pids[0].update(t0, gyro[0], dt, self._limit_rp)
        pitch = pids[1].update(t1, gyro[1], dt, self._limit_rp)
        yaw = pids[2].update(t2, gyro[2], dt, self._limit_yaw)
        # _clamp1 on each axis
        roll = -1.0 if roll < -1.0 else 1.0 if roll > 1.0 else roll
        pitch = -1.0 if pitch < -1.0 else 1.0 if pitch > 1.0 else pitch
        yaw = -1.0 if yaw < -1.0 else 1.0 if yaw > 1.0 else yaw
        return new_axis_demands(roll, pitch, yaw, demand.throttle)

    @property
    def integrators(self) -> Vec3:
        """Rate-PID integrators (roll, pitch, yaw), normalized demand units."""
        return (self._pids[0].integrator, self._pids[1].integrator, self._pids[2].integrator)


# --- the paper's NGFTSMC as an attitude controller ---------------------------------------------------------


def torque_per_unit_demand(motor_arm_m: float, motor_thrust_max_n: float, yaw_torque_per_thrust_m: float) -> Vec3:
    """Body torque (N m) that a unit roll / pitch / yaw demand makes through `QuadXMixer` (quad X, 45 deg).

    Each motor moves by +-0.5 of its maximum thrust per unit demand; roll and pitch act on the lever
    arm * sin(45 deg), yaw on the rotor drag torque per newton of thrust.
    """
    for name, v in (("motor_arm_m", motor_arm_m), ("motor_thrust_max_n", motor_thrust_max_n)):
        if not math.isfinite(v) or v <= 0.0:
            raise ValueError(f"torque_per_unit_demand: {name} = {v!r} must be positive and finite")
    if not math.isfinite(yaw_torque_per_thrust_m) or yaw_torque_per_thrust_m <= 0.0:
        raise ValueError(
            f"torque_per_unit_demand: yaw_torque_per_thrust_m = {yaw_torque_per_thrust_m!r} must be positive"
        )
    lever = motor_arm_m * math.sin(math.pi / 4.0)
    per_motor = 0.5 * motor_thrust_max_n
    return (4.0 * per_motor * lever, 4.0 * per_motor * lever, 4.0 * per_motor * yaw_torque_per_thrust_m)


# Gains for a 400 Hz loop on the x680 (Ixx = 0.03 kg m^2, ~190 rad/s^2 per unit demand, 30 ms motors).
# Linear part: e'' = -alpha2 (e' + alpha1 e), i.e. rate gain 30 1/s and angle gain 180 1/s^2
# (wn 13 rad/s, damping 1.1), about ArduPilot's cascade (0.135 * 190 = 26 1/s, x 4.5); alpha2 dt = 0.075
# keeps the discrete loop far from its limit, and the motor lag (33 rad/s) stays above the crossover.
# The terminal terms are kept small (beta1 0.5, beta2 1) so sig(.)^0.6 near zero does not chatter.
X680_ATTITUDE_GAINS = SlidingModeGains(alpha1=6.0, beta1=0.5, alpha2=30.0, beta2=1.0, singular_band=1e-3)
X680_YAW_GAINS = SlidingModeGains(alpha1=3.0, beta1=0.2, alpha2=15.0, beta2=0.5, singular_band=1e-3)
# Paper Table 2 network (5 centres, b = 10) with xi = 0.01: with b = 10 every h_j is ~1 near the
# origin, so the network acts as an integrator u_eq' ~ -5 xi s / I_ii; Table 2's xi = 0.1 puts that
# integral zero at ~18 rad/s on the x680 (I = 0.03), at the loop's crossover, and the step response
# oscillates; 0.01 puts it at ~2 rad/s. Weights bounded to 1 N m (about 1/6 of the x680's roll torque
# per unit demand) so a wrong estimate can never take the vehicle's authority.
X680_RBF = RbfParams(learning_rate_xi=0.01, weight_bound=1.0)


@dataclasses.dataclass(frozen=True, slots=True)
class NgftsmcAttitudeParams:
    """The paper's attitude NGFTSMC (SPEC section 4) run as the emulated autopilot's attitude loop."""

    roll_pitch: SlidingModeGains = X680_ATTITUDE_GAINS
    yaw: SlidingModeGains = X680_YAW_GAINS
    rbf: RbfParams = X680_RBF
    use_rbf: bool = True  # False = model-based equivalent control (Eq. 13) with the known inertia
    input_tc: float = param(0.15, unit="s", min=0.0, max=1.0, doc="input shaping time constant (as ATC_INPUT_TC)")
    accel_rp_max: float = param(110000.0, unit="cdeg/s^2", min=0.0, max=180000.0, doc="shaping accel, roll/pitch")
    accel_y_max: float = param(27000.0, unit="cdeg/s^2", min=0.0, max=72000.0, doc="shaping accel, yaw")
    gyro_filter: float = param(20.0, unit="Hz", min=0.0, max=256.0, doc="gyro low-pass, 0 = off")

    def __post_init__(self) -> None:
        validate(self)
        for name in ("roll_pitch", "yaw"):
            if not isinstance(getattr(self, name), SlidingModeGains):
                raise ValueError(f"NgftsmcAttitudeParams.{name} must be SlidingModeGains")
        if not isinstance(self.rbf, RbfParams):
            raise ValueError("NgftsmcAttitudeParams.rbf must be RbfParams")
        if not isinstance(self.use_rbf, bool):
            raise ValueError(f"NgftsmcAttitudeParams.use_rbf = {self.use_rbf!r} must be true or false")


class NgftsmcAttitudeController(_Base):
    """Per body axis e = -(attitude error), e' = omega - target rate; torque from SlidingModeChannel.

    The demand is shaped as ArduPilot does (so a step demand gives bounded e', e''), the channel's
    torque u (N m, G = I_ii, drift = -(omega x I omega)_i / I_ii) is divided by the vehicle's torque
    per unit demand and clamped to -1..1.
    """

    def __init__(self, params: NgftsmcAttitudeParams, inertia_kg_m2: Vec3, torque_per_demand_n_m: Vec3) -> None:
        for name, vec in (("inertia_kg_m2", inertia_kg_m2), ("torque_per_demand_n_m", torque_per_demand_n_m)):
            if len(vec) != 3 or not all(math.isfinite(v) and v > 0.0 for v in vec):
                raise ValueError(f"NgftsmcAttitudeController: {name} = {vec!r} must be three positive numbers")
        self.params = params
        k = math.radians(0.01)
        accel = (params.accel_rp_max * k, params.accel_rp_max * k, params.accel_y_max * k)
        super().__init__(InputShaper(params.input_tc, accel, _ZERO3, True), params.gyro_filter)
        self._inertia = tuple(float(v) for v in inertia_kg_m2)
        self._tpd = tuple(float(v) for v in torque_per_demand_n_m)
        rbf = params.rbf if params.use_rbf else None
        gains = (params.roll_pitch, params.roll_pitch, params.yaw)
        self._channels = tuple(SlidingModeChannel(gains[i], rbf, -self._tpd[i], self._tpd[i]) for i in range(3))
        self._last_target_rates: Vec3 = _ZERO3
        self.torque_n_m: Vec3 = _ZERO3  # last commanded torque per axis

    def reset(self, q_wxyz: Quat) -> None:
        """Start from attitude q_wxyz: target = q, RBF weights zero."""
        self._reset_base(q_wxyz)
        for ch in self._channels:
            if ch.rbf is not None:
                ch.rbf.reset()
        self._last_target_rates = _ZERO3
        self.torque_n_m = _ZERO3

    def update(self, dt_s: float, demand: AttitudeDemand, measured: AttitudeSample) -> AxisDemands:
        prep = self._prepare(dt_s, demand, measured)
        if prep is None:
            return AxisDemands(0.0, 0.0, 0.0, demand.throttle)
        dt, body, w, q_des, rates = prep
        shaper = self._shaper
        shaper.shape(q_des, rates, dt)
        r_t = shaper.rates_frd_rad_s
        last = self._last_target_rates
        accel_t = ((r_t[0] - last[0]) / dt, (r_t[1] - last[1]) / dt, (r_t[2] - last[2]) / dt)
        self._last_target_rates = r_t
        err, _ = thrust_heading_rotation_angles(shaper.q_wxyz, body)
        to_body = quat_mul(quat_conj(body), shaper.q_wxyz)
        w_t = quat_rotate(to_body, r_t)
        a_t = quat_rotate(to_body, accel_t)
        ix, iy, iz = self._inertia
        hw = (ix * w[0], iy * w[1], iz * w[2])
        gyro_torque = (w[1] * hw[2] - w[2] * hw[1], w[2] * hw[0] - w[0] * hw[2], w[0] * hw[1] - w[1] * hw[0])
        torque = []
        for i in range(3):
            out = self._channels[i].step(
                -err[i], w[i] - w_t[i], a_t[i], -gyro_torque[i] / self._inertia[i], self._inertia[i], dt
            )
            torque.append(out.u)
        shaper.advance(dt)
        self.torque_n_m = (torque[0], torque[1], torque[2])
        return AxisDemands(
            _clamp1(torque[0] / self._tpd[0]),
            _clamp1(torque[1] / self._tpd[1]),
            _clamp1(torque[2] / self._tpd[2]),
            demand.throttle,
        )

    @property
    def rbf_weight_norms(self) -> Vec3:
        """|W_hat| per axis (0 with the model-based equivalent control)."""
        n = [ch.rbf.weight_norm() if ch.rbf is not None else 0.0 for ch in self._channels]
        return (n[0], n[1], n[2])

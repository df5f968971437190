"""Attitude controllers and climb-rate loop of the emulated flight controller, on a rigid-body test double.

The test double is an independent minimal plant with the physics helper's rotor model (PWM ->
actuator -> MOT_SPIN_MIN/MAX -> MOT_THST_EXPO curve -> first-order lag) and the x680 numbers; when
`sitl.physics.world` is importable the same step response is also flown on the real `World`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.control.frames import euler_from_quat, quat_from_euler
from sitl.autopilot.attitude import (
    ArduAttitudeController,
    ArduAttitudeParams,
    NgftsmcAttitudeController,
    NgftsmcAttitudeParams,
    quat_from_rotation_vector,
    quat_mul,
    quat_rotate,
    quat_to_rotation_vector,
    sqrt_controller,
    thrust_heading_rotation_angles,
    torque_per_unit_demand,
)
from sitl.autopilot.climb import ClimbRateController, ClimbRateParams, LevelHoldFallback, level_attitude_demand
from sitl.autopilot.mixer import MixerParams, QuadXMixer
from sitl.autopilot.types import AttitudeDemand, MixerOutput
from sitl.physics.types import AttitudeSample

# x680 as the physics helper plans it.
MASS_KG = 1.8
GRAVITY = 9.80665
INERTIA = (0.03, 0.03, 0.05)
ARM_M = 0.34
THRUST_MAX_N = 12.0
EXPO = 0.65
SPIN_MIN, SPIN_MAX = 0.15, 0.95
MOTOR_TAU_S = 0.03
YAW_K_M = 0.016
HOVER_THROTTLE = MASS_KG * GRAVITY / (4 * THRUST_MAX_N)
_D = ARM_M * math.sqrt(0.5)
MOTOR_XY = ((_D, _D), (-_D, -_D), (_D, -_D), (-_D, _D))  # FRD x, y: FR, BL, FL, BR
MOTOR_SPIN = (1.0, 1.0, -1.0, -1.0)  # CCW props turn the body clockwise (+yaw FRD)


class RigidBodyDouble:
    """Quaternion rigid body (FRD, NED) with four lagged rotors; semi-implicit Euler at `dt_s`."""

    def __init__(self, q_wxyz=(1.0, 0.0, 0.0, 0.0), dt_s: float = 5e-4, rng: np.random.Generator | None = None):
        self.dt = dt_s
        self.q = q_wxyz
        self.w = [0.0, 0.0, 0.0]
        self.pos = [0.0, 0.0, -3.0]
        self.vel = [0.0, 0.0, 0.0]
        self.thrust = [MASS_KG * GRAVITY / 4.0] * 4
        self.t = 0.0
        self.rng = rng
        self.disturbance_torque = (0.0, 0.0, 0.0)

    @staticmethod
    def thrust_of_pwm(pwm: float) -> float:
        a = min(max((pwm - 1000.0) / 1000.0, 0.0), 1.0)
        x = min(max((a - SPIN_MIN) / (SPIN_MAX - SPIN_MIN), 0.0), 1.0)
        return THRUST_MAX_N * ((1.0 - EXPO) * x + EXPO * x * x)

    def step(self, pwm_us) -> None:
        dt = self.dt
        k = dt / (MOTOR_TAU_S + dt)
        for i in range(4):
            self.thrust[i] += k * (self.thrust_of_pwm(pwm_us[i]) - self.thrust[i])
        tx = ty = tz = 0.0
        for (x, y), s, f in zip(MOTOR_XY, MOTOR_SPIN, self.thrust, strict=True):
            tx += -y * f
            ty += x * f
            tz += s * YAW_K_M * f
        tx += self.disturbance_torque[0]
        ty += self.disturbance_torque[1]
        tz += self.disturbance_torque[2]
        w = self.w
        ix, iy, iz = INERTIA
        h = (ix * w[0], iy * w[1], iz * w[2])
        cx = w[1] * h[2] - w[2] * h[1]
        cy = w[2] * h[0] - w[0] * h[2]
        cz = w[0] * h[1] - w[1] * h[0]
        w[0] += dt * (tx - cx) / ix
        w[1] += dt * (ty - cy) / iy
        w[2] += dt * (tz - cz) / iz
        self.q = quat_mul(self.q, quat_from_rotation_vector((w[0] * dt, w[1] * dt, w[2] * dt)))
        n = math.sqrt(sum(c * c for c in self.q))
        self.q = tuple(c / n for c in self.q)
        f_ned = quat_rotate(self.q, (0.0, 0.0, -sum(self.thrust)))
        for i in range(3):
            self.vel[i] += dt * (f_ned[i] / MASS_KG + (GRAVITY if i == 2 else 0.0))
            self.pos[i] += dt * self.vel[i]
        self.t += dt

    def sample(self) -> AttitudeSample:
        q, w = self.q, tuple(self.w)
        if self.rng is not None:
            w = tuple(v + 0.002 * self.rng.standard_normal() for v in w)
        return AttitudeSample(self.t, q, w)


def _demand(roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0, rates=None, throttle=HOVER_THROTTLE) -> AttitudeDemand:
    q = quat_from_euler((math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg)))
    return AttitudeDemand(q, rates, throttle)


def _fly(controller, demand_at, t_end_s: float, ctrl_dt_s: float = 0.0025, plant=None, mixer=None):
    """Run controller (at ctrl_dt_s) + mixer + plant; returns arrays t, euler (deg), target euler (deg)."""
    plant = RigidBodyDouble() if plant is None else plant
    mixer = QuadXMixer(MixerParams()) if mixer is None else mixer
    sub = round(ctrl_dt_s / plant.dt)
    controller.reset(plant.q)
    ts, eul, tgt = [], [], []
    pwm = (1000.0,) * 4
    n = round(t_end_s / ctrl_dt_s)
    for k in range(n):
        t = k * ctrl_dt_s
        axes = controller.update(ctrl_dt_s, demand_at(t), plant.sample())
        out = mixer.mix(axes, armed=True, spool=1.0)
        controller.note_mixer_limits(out)
        pwm = out.pwm_us
        for _ in range(sub):
            plant.step(pwm)
        ts.append(t + ctrl_dt_s)
        eul.append(np.degrees(euler_from_quat(plant.q)))
        tgt.append(np.degrees(euler_from_quat(controller.target_q_wxyz)))
    return np.array(ts), np.array(eul), np.array(tgt), plant


def step_metrics(t: np.ndarray, y: np.ndarray, final: float) -> dict[str, float]:
    """t10/t50/t90 (s), overshoot (% of the step), settling time into +-2 % (s) of a step from 0."""
    frac = y / final

    def first(level):
        idx = np.nonzero(frac >= level)[0]
        return float(t[idx[0]]) if len(idx) else math.inf

    outside = np.nonzero(np.abs(frac - 1.0) > 0.02)[0]
    settle = float(t[outside[-1] + 1]) if len(outside) and outside[-1] + 1 < len(t) else math.inf
    return {
        "t10": first(0.1),
        "t50": first(0.5),
        "t90": first(0.9),
        "overshoot_pct": max(0.0, float(frac.max() - 1.0) * 100.0),
        "settle2": settle if len(outside) else float(t[0]),
    }


# --- pure math -------------------------------------------------------------------------------------------------


def test_thrust_heading_error_is_the_body_rotation_to_the_target():
    body = quat_from_euler((0.0, 0.0, 0.3))
    target = quat_from_euler((0.0, math.radians(10.0), 0.3))
    err, tilt = thrust_heading_rotation_angles(target, body)
    assert err[1] == pytest.approx(math.radians(10.0), rel=1e-9)
    assert err[0] == pytest.approx(0.0, abs=1e-12)
    assert err[2] == pytest.approx(0.0, abs=1e-12)
    assert tilt == pytest.approx(math.radians(10.0), rel=1e-9)
    err, _ = thrust_heading_rotation_angles(quat_from_euler((0.0, 0.0, 0.5)), quat_from_euler((0.0, 0.0, 0.2)))
    assert err == pytest.approx((0.0, 0.0, 0.3), abs=1e-12)


def test_rotation_vector_round_trip():
    v = (0.3, -0.2, 1.1)
    assert quat_to_rotation_vector(quat_from_rotation_vector(v)) == pytest.approx(v, abs=1e-12)


def test_sqrt_controller_linear_then_sqrt_and_never_overshoots_in_one_step():
    assert sqrt_controller(0.1, 4.5, 9.6, 0.0025) == pytest.approx(0.45)
    far = 2.0
    lin = 9.6 / 4.5**2
    assert sqrt_controller(far, 4.5, 9.6, 0.0025) == pytest.approx(math.sqrt(2 * 9.6 * (far - lin / 2)))
    assert sqrt_controller(-far, 4.5, 9.6, 0.0025) == pytest.approx(-math.sqrt(2 * 9.6 * (far - lin / 2)))
    assert sqrt_controller(1e-4, 4.5, 9.6, 0.01) == pytest.approx(1e-4 * 4.5)
    assert sqrt_controller(1e-4, 1000.0, 0.0, 0.0025) == pytest.approx(1e-4 / 0.0025)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_positive_error_gives_correcting_demand(axis, sign):
    """Target rotated +x about an axis from the body: the demand on that axis is +, the others 0."""
    ctrl = ArduAttitudeController(ArduAttitudeParams(rate_ff_enab=0))
    body = (1.0, 0.0, 0.0, 0.0)
    ctrl.reset(body)
    rv = [0.0, 0.0, 0.0]
    rv[axis] = sign * math.radians(5.0)
    out = ctrl.update(
        0.0025, AttitudeDemand(quat_from_rotation_vector(tuple(rv)), None, 0.4), AttitudeSample(0, body, (0, 0, 0))
    )
    got = (out.roll, out.pitch, out.yaw)
    assert math.copysign(1.0, got[axis]) == sign and abs(got[axis]) > 0.01
    for other in range(3):
        if other != axis:
            assert got[other] == pytest.approx(0.0, abs=1e-12)
    assert out.throttle == 0.4


def test_pitch_error_in_frd_sign():
    """Demand pitch -10 deg (nose down, the paper's +theta) on a level vehicle -> negative pitch demand."""
    ctrl = ArduAttitudeController(ArduAttitudeParams(rate_ff_enab=0))
    ctrl.reset((1.0, 0.0, 0.0, 0.0))
    out = ctrl.update(0.0025, _demand(pitch_deg=-10.0), AttitudeSample(0.0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    assert out.pitch < -0.05
    # And a nose-up rotation rate (measured) with zero error damps with a negative demand.
    ctrl.reset((1.0, 0.0, 0.0, 0.0))
    out = ctrl.update(0.0025, _demand(), AttitudeSample(0.0, (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0)))
    assert out.pitch < -0.05


def test_shaped_target_moves_towards_the_demand_with_limited_acceleration():
    p = ArduAttitudeParams()
    ctrl = ArduAttitudeController(p)
    level = (1.0, 0.0, 0.0, 0.0)
    ctrl.reset(level)
    ctrl.update(0.0025, _demand(pitch_deg=10.0), AttitudeSample(0.0, level, (0.0, 0.0, 0.0)))
    accel = p.accel_p_max * math.radians(0.01)
    assert ctrl.target_rates_frd_rad_s[1] == pytest.approx(accel * 0.0025)
    assert ctrl.target_rates_frd_rad_s[0] == 0.0
    # Without shaping the target is the demand itself.
    raw = ArduAttitudeController(ArduAttitudeParams(rate_ff_enab=0))
    raw.reset(level)
    raw.update(0.0025, _demand(pitch_deg=10.0), AttitudeSample(0.0, level, (0.0, 0.0, 0.0)))
    assert raw.target_q_wxyz == pytest.approx(_demand(pitch_deg=10.0).q_wxyz)


def test_rate_feed_forward_is_used():
    """Demanded body rates drive the shaped target's rates and the rate-loop targets with zero error."""
    ctrl = ArduAttitudeController(ArduAttitudeParams())
    level = (1.0, 0.0, 0.0, 0.0)
    ctrl.reset(level)
    for _ in range(200):
        ctrl.update(
            0.0025,
            AttitudeDemand(ctrl.target_q_wxyz, (0.0, 0.0, 0.5), 0.4),
            AttitudeSample(0.0, ctrl.target_q_wxyz, (0.0, 0.0, 0.5)),
        )
    assert ctrl.target_rates_frd_rad_s[2] == pytest.approx(0.5, rel=1e-3)
    assert ctrl.rate_targets_frd_rad_s[2] == pytest.approx(0.5, rel=1e-2)
    # Same error-free case without rates: the rate targets stay at zero.
    ctrl.reset(level)
    out = ctrl.update(0.0025, AttitudeDemand(level, None, 0.4), AttitudeSample(0.0, level, (0.0, 0.0, 0.0)))
    assert ctrl.rate_targets_frd_rad_s == (0.0, 0.0, 0.0)
    assert (out.roll, out.pitch, out.yaw) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("bad", [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0)])
def test_nan_sample_returns_zero_demands_and_keeps_the_state(bad):
    ctrl = ArduAttitudeController(ArduAttitudeParams())
    level = (1.0, 0.0, 0.0, 0.0)
    ctrl.reset(level)
    dem = _demand(pitch_deg=10.0)
    for _ in range(40):
        ctrl.update(0.0025, dem, AttitudeSample(0.0, level, (0.0, 0.0, 0.0)))
    before = (ctrl.integrators, ctrl.target_q_wxyz, ctrl.target_rates_frd_rad_s)
    out = ctrl.update(0.0025, dem, AttitudeSample(0.1, level, bad))
    assert (out.roll, out.pitch, out.yaw, out.throttle) == (0.0, 0.0, 0.0, dem.throttle)
    assert ctrl.last_sample_rejected and ctrl.rejected_samples == 1
    out = ctrl.update(0.0025, dem, AttitudeSample(0.1, (math.nan, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    assert ctrl.rejected_samples == 2
    assert (ctrl.integrators, ctrl.target_q_wxyz, ctrl.target_rates_frd_rad_s) == before
    assert all(math.isfinite(v) for v in ctrl.integrators)
    ctrl.update(0.0025, dem, AttitudeSample(0.1, level, (0.0, 0.0, 0.0)))
    assert not ctrl.last_sample_rejected


def test_bad_demand_and_dt_raise():
    ctrl = ArduAttitudeController(ArduAttitudeParams())
    s = AttitudeSample(0.0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="norm"):
        ctrl.update(0.0025, AttitudeDemand((2.0, 0.0, 0.0, 0.0), None, 0.4), s)
    with pytest.raises(ValueError, match="throttle"):
        ctrl.update(0.0025, AttitudeDemand((1.0, 0.0, 0.0, 0.0), None, math.nan), s)
    with pytest.raises(ValueError, match="dt_s"):
        ctrl.update(0.0, _demand(), s)
    with pytest.raises(ValueError, match="body_rates"):
        ctrl.update(0.0025, AttitudeDemand((1.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0), 0.4), s)


def test_integrator_limited_and_frozen_on_motor_limit():
    p = ArduAttitudeParams()
    ctrl = ArduAttitudeController(p)
    level = (1.0, 0.0, 0.0, 0.0)
    ctrl.reset(level)
    stuck = AttitudeSample(0.0, level, (0.0, 0.0, 0.0))
    for _ in range(4000):  # target keeps rotating away, the body never moves
        ctrl.update(0.0025, AttitudeDemand(level, (0.0, 2.0, 0.0), 0.4), stuck)
    assert abs(ctrl.integrators[1]) == pytest.approx(p.rat_pit_imax)
    ctrl.reset(level)
    ctrl.note_mixer_limits(MixerOutput((1500.0,) * 4, (0.4,) * 4, True, True, False, False))
    for _ in range(100):
        ctrl.update(0.0025, _demand(pitch_deg=10.0), stuck)
    assert ctrl.integrators == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("name", "value"),
    [("ang_pit_p", -1.0), ("rat_rll_p", math.nan), ("rat_yaw_imax", 2.0), ("input_tc", -0.1), ("rate_ff_enab", 2),
     ("accel_r_max", 1e9), ("rat_pit_fltd", -5.0), ("ins_gyro_filter", math.inf)],
)  # fmt: skip
def test_attitude_params_validated(name, value):
    with pytest.raises(ValueError, match=name):
        ArduAttitudeParams(**{name: value})


def test_ardupilot_names():
    names = ArduAttitudeParams().ardupilot_params()
    assert names["ATC_ANG_PIT_P"] == 4.5
    assert names["ATC_INPUT_TC"] == 0.15
    assert names["INS_GYRO_FILTER"] == 20.0


# --- closed loop on the test double -------------------------------------------------------------------------


def _step(axis: str, controller, amplitude_deg=10.0, t_end=1.2, ctrl_dt=0.0025):
    idx = {"roll": 0, "pitch": 1}[axis]
    kw = {f"{axis}_deg": amplitude_deg}
    t, eul, tgt, plant = _fly(controller, lambda _t: _demand(**kw), t_end, ctrl_dt)
    return t, eul, tgt, idx, plant


@pytest.mark.parametrize("axis", ["pitch", "roll"])
@pytest.mark.parametrize("amplitude", [10.0, -10.0])
def test_ardupilot_step_response_matches_the_reference(axis, amplitude):
    """Reference (real ArduPilot, 10 deg): t10 0.06, t50 0.155, t90 0.365 s, overshoot < 0.5 %, settle 0.52 s."""
    t, eul, tgt, i, plant = _step(axis, ArduAttitudeController(ArduAttitudeParams()), amplitude)
    m = step_metrics(t, eul[:, i], amplitude)
    mt = step_metrics(t, tgt[:, i], amplitude)
    assert 0.04 <= m["t10"] <= 0.09, m
    assert 0.13 <= m["t50"] <= 0.19, m
    assert 0.30 <= m["t90"] <= 0.42, m
    assert m["overshoot_pct"] < 3.0, m
    assert m["settle2"] < 0.65, m
    assert 0.33 <= mt["t90"] <= 0.42 and mt["overshoot_pct"] < 0.1, mt
    other = 1 - i
    assert np.max(np.abs(eul[:, other])) < 0.03
    assert np.max(np.abs(eul[:, 2])) < 0.03
    # Fixed throttle: the 10 deg tilt loses 1.5 % of the lift, so the vehicle sinks a little (no climb loop here).
    assert 0.0 < plant.pos[2] + 3.0 < 0.1


def test_ngftsmc_rbf_step_response_is_stable_and_bounded():
    ctrl = NgftsmcAttitudeController(
        NgftsmcAttitudeParams(), INERTIA, torque_per_unit_demand(ARM_M, THRUST_MAX_N, YAW_K_M)
    )
    t, eul, _, i, _ = _step("pitch", ctrl, 10.0, t_end=2.0)
    m = step_metrics(t, eul[:, i], 10.0)
    assert m["t90"] < 0.6, m
    assert m["overshoot_pct"] < 10.0, m
    assert abs(eul[-1, i] - 10.0) < 0.3
    assert np.max(np.abs(eul[:, 0])) < 0.1
    assert max(ctrl.rbf_weight_norms) <= NgftsmcAttitudeParams().rbf.weight_bound + 1e-12


def test_ngftsmc_model_based_tracks_the_shaped_target_closely():
    params = dataclasses.replace(NgftsmcAttitudeParams(), use_rbf=False)
    ctrl = NgftsmcAttitudeController(params, INERTIA, torque_per_unit_demand(ARM_M, THRUST_MAX_N, YAW_K_M))
    t, eul, tgt, i, _ = _step("roll", ctrl, 10.0, t_end=1.5)
    m = step_metrics(t, eul[:, i], 10.0)
    assert 0.3 <= m["t90"] <= 0.5, m
    assert m["overshoot_pct"] < 3.0, m
    assert np.max(np.abs(eul[:, i] - tgt[:, i])) < 1.5
    assert ctrl.rbf_weight_norms == (0.0, 0.0, 0.0)


def test_ngftsmc_nan_sample_and_torque_scale():
    tpd = torque_per_unit_demand(ARM_M, THRUST_MAX_N, YAW_K_M)
    assert tpd[0] == pytest.approx(4 * 0.5 * 12.0 * 0.34 * math.sqrt(0.5))
    assert tpd[2] == pytest.approx(4 * 0.5 * 12.0 * 0.016)
    ctrl = NgftsmcAttitudeController(NgftsmcAttitudeParams(), INERTIA, tpd)
    level = (1.0, 0.0, 0.0, 0.0)
    ctrl.reset(level)
    out = ctrl.update(0.0025, _demand(pitch_deg=10.0), AttitudeSample(0.0, level, (math.nan, 0.0, 0.0)))
    assert (out.roll, out.pitch, out.yaw) == (0.0, 0.0, 0.0) and ctrl.rejected_samples == 1
    # A positive pitch error (target nose-up from the body) gives a positive pitch demand.
    ctrl.reset(level)
    out = ctrl.update(
        0.0025, AttitudeDemand(level, None, 0.4), AttitudeSample(0.0, quat_from_euler((0, -0.1, 0)), (0, 0, 0))
    )
    assert out.pitch > 0.0
    with pytest.raises(ValueError, match="inertia"):
        NgftsmcAttitudeController(NgftsmcAttitudeParams(), (0.03, -1.0, 0.05), tpd)
    with pytest.raises(ValueError, match="motor_arm_m"):
        torque_per_unit_demand(0.0, 12.0, 0.016)
    with pytest.raises(ValueError, match="gyro_filter"):
        NgftsmcAttitudeParams(gyro_filter=-1.0)


# --- climb rate and the timeout fallback -------------------------------------------------------------------------


def test_climb_controller_signs_and_feed_forward():
    c = ClimbRateController(ClimbRateParams())
    assert c.update(0.0025, 0.0, 0.0, 0.37) == pytest.approx(0.37)
    c.reset()
    up = c.update(0.0025, 1.0, 0.0, 0.37)  # asked to climb, not moving: more throttle
    c.reset()
    down = c.update(0.0025, 0.0, -1.0, 0.37)  # climbing (vel_down < 0) but asked to hold: less
    assert up > 0.37 > down


def test_climb_controller_integrator_limited():
    p = ClimbRateParams()
    c = ClimbRateController(p)
    for _ in range(20000):  # output stays below 1 until the integrator passes imax
        c.update(0.0025, 0.1, 0.0, 0.1)
    assert c.integrator == pytest.approx(p.imax)
    c.reset()
    for _ in range(20000):  # pinned at throttle 1: the integrator must not wind up at all
        assert c.update(0.0025, 5.0, 0.0, 0.37) == 1.0
    assert c.integrator == 0.0


@pytest.mark.parametrize(("name", "value"), [("kp", -0.1), ("ki", math.nan), ("imax", 2.0), ("filt_d_hz", -1.0)])
def test_climb_params_validated(name, value):
    with pytest.raises(ValueError, match=name):
        ClimbRateParams(**{name: value})


def test_climb_controller_holds_altitude_in_hover_on_the_plant():
    """Wrong hover guess (0.39 vs 0.368) and a 0.3 m/s initial sink: altitude held within a few cm."""
    plant = RigidBodyDouble(rng=np.random.default_rng(7))
    plant.vel[2] = 0.3
    att = ArduAttitudeController(ArduAttitudeParams())
    att.reset(plant.q)
    mixer = QuadXMixer(MixerParams())
    climb = ClimbRateController(ClimbRateParams())
    fallback = LevelHoldFallback(climb)
    fallback.start(plant.q, plant.pos[2], HOVER_THROTTLE, 0.39)
    alts = []
    for _ in range(round(6.0 / 0.0025)):
        dem = fallback.update(0.0025, plant.pos[2], plant.vel[2], 0.39, plant.q)
        out = mixer.mix(att.update(0.0025, dem, plant.sample()), True, 1.0)
        for _ in range(5):
            plant.step(out.pwm_us)
        alts.append(-plant.pos[2])
    alts = np.array(alts)
    assert np.max(np.abs(alts - 3.0)) < 0.06
    assert np.max(np.abs(alts[-800:] - 3.0)) < 0.01
    assert dem.throttle == pytest.approx(HOVER_THROTTLE, abs=0.01)


def test_timeout_fallback_levels_keeping_yaw_and_holds_altitude():
    """As the reference: last target roll +5 deg at thrust 0.3689; after the timeout roll < 1 deg in 0.25 s."""
    plant = RigidBodyDouble(q_wxyz=quat_from_euler((math.radians(5.0), 0.0, math.radians(40.0))))
    plant.w = [0.0, 0.0, 0.0]
    att = ArduAttitudeController(ArduAttitudeParams())
    att.reset(plant.q)
    mixer = QuadXMixer(MixerParams())
    level = level_attitude_demand(att.target_q_wxyz, 0.3689)
    r, p, y = euler_from_quat(level.q_wxyz)
    assert (r, p) == pytest.approx((0.0, 0.0), abs=1e-12) and y == pytest.approx(math.radians(40.0))
    assert level.body_rates_frd_rad_s == (0.0, 0.0, 0.0)
    fallback = LevelHoldFallback(ClimbRateController(ClimbRateParams()))
    fallback.start(att.target_q_wxyz, plant.pos[2], 0.3689, 0.39)
    z0 = plant.pos[2]
    roll_at, thr = [], []
    for k in range(round(3.0 / 0.0025)):
        dem = fallback.update(0.0025, plant.pos[2], plant.vel[2], 0.39, plant.q)
        out = mixer.mix(att.update(0.0025, dem, plant.sample()), True, 1.0)
        for _ in range(5):
            plant.step(out.pwm_us)
        roll_at.append(
            (k * 0.0025, math.degrees(euler_from_quat(plant.q)[0]), math.degrees(euler_from_quat(att.target_q_wxyz)[0]))
        )
        thr.append(dem.throttle)
        assert abs(plant.pos[2] - z0) < 0.05
    arr = np.array(roll_at)
    assert arr[np.argmax(arr[:, 2] < 1.0), 0] < 0.3  # the target is level within ~0.25 s
    assert arr[np.argmax(arr[:, 1] < 0.5), 0] < 0.45  # the vehicle follows
    assert math.degrees(euler_from_quat(plant.q)[2]) == pytest.approx(40.0, abs=0.2)
    assert np.ptp(thr[400:]) < 0.02


# --- on the real physics (sitl.physics.world, x680 preset) --------------------------------------------------------


def _fly_world(controller, axis: str, amplitude_deg: float = 10.0, t_step_s: float = 0.5, t_end_s: float = 1.7):
    """Hover on the real World at 3 m, step at t_step_s; controller at ~400 Hz (alternating 3 and 2 ms)."""
    from sitl.physics.presets import load_preset
    from sitl.physics.world import World, WorldScenario

    mixer = QuadXMixer(MixerParams())
    scenario = WorldScenario(
        initial_on_ground=False,
        initial_pos_ned_m=(0.0, 0.0, -3.0),
        initial_motor_pwm_us=mixer.thrust_to_pwm(HOVER_THROTTLE),
    )
    world = World(load_preset("x680"), scenario, seed=1)
    controller.reset(world.state().q_wxyz)
    level, step = _demand(), _demand(**{f"{axis}_deg": amplitude_deg})
    ts, eul = [], []
    k = 0
    while world.time_s < t_end_s:
        n = 3 if k % 2 == 0 else 2
        axes = controller.update(n * 1e-3, step if world.time_s >= t_step_s else level, world.attitude_sample())
        out = mixer.mix(axes, True, 1.0)
        controller.note_mixer_limits(out)
        for _ in range(n):
            world.step(out.pwm_us, 0.0)
        ts.append(world.time_s)
        eul.append(np.degrees(euler_from_quat(world.state().q_wxyz)))
        k += 1
    ts, eul = np.array(ts), np.array(eul)
    after = ts >= t_step_s
    return ts[after] - t_step_s, eul[after], eul[~after], world.state()


@pytest.mark.parametrize("axis", ["pitch", "roll"])
def test_ardupilot_step_response_on_the_real_world(axis):
    """Same figures as the reference on the x680 physics (1 ms RK4, sensor delay and noise, drag)."""
    t, eul, before, state = _fly_world(ArduAttitudeController(ArduAttitudeParams()), axis)
    i = {"roll": 0, "pitch": 1}[axis]
    m = step_metrics(t, eul[:, i], 10.0)
    assert 0.04 <= m["t10"] <= 0.09, m
    assert 0.13 <= m["t50"] <= 0.19, m
    assert 0.30 <= m["t90"] <= 0.42, m
    assert m["overshoot_pct"] < 3.0, m
    assert m["settle2"] < 0.65, m
    # Cross-axis: the sensor noise alone moves the hovering vehicle by ~0.025 deg (see `before`).
    noise_floor = np.max(np.abs(before[:, :2]))
    assert noise_floor < 0.05
    assert np.max(np.abs(eul[:, 1 - i])) < noise_floor + 0.03
    assert np.max(np.abs(eul[:, 2])) < 0.1
    assert not state.crashed


def test_ngftsmc_step_response_on_the_real_world():
    ctrl = NgftsmcAttitudeController(
        NgftsmcAttitudeParams(), INERTIA, torque_per_unit_demand(ARM_M, THRUST_MAX_N, YAW_K_M)
    )
    t, eul, _, state = _fly_world(ctrl, "pitch")
    m = step_metrics(t, eul[:, 1], 10.0)
    assert m["t90"] < 0.5 and m["overshoot_pct"] < 5.0, m
    assert abs(eul[-1, 1] - 10.0) < 0.3
    assert not state.crashed

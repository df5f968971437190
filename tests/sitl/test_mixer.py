"""Quad-X mixer: factors and signs, saturation priorities, limit flags, spool and the exact thrust-curve inverse."""

from __future__ import annotations

import itertools
import math
import random

import numpy as np
import pytest

from sitl.autopilot import mixer as mixer_module
from sitl.autopilot.mixer import (
    QUAD_X_FACTORS,
    MixerParams,
    QuadXMixer,
    inverse_thrust_curve,
    thrust_curve,
)
from sitl.autopilot.types import AxisDemands

MIXER = QuadXMixer(MixerParams())
_D = 0.34 * math.sqrt(0.5)
MOTOR_XY = ((_D, _D), (-_D, -_D), (_D, -_D), (-_D, _D))  # FRD: FR, BL, FL, BR
MOTOR_SPIN = (1.0, 1.0, -1.0, -1.0)  # CCW (motors 1, 2) turn the body clockwise: +yaw


def physics_thrust_fraction(pwm: float, spin_min=0.15, spin_max=0.95, expo=0.65) -> float:
    """The physics helper's rotor model, static part: PWM -> thrust / thrust_max."""
    a = min(max((pwm - 1000.0) / 1000.0, 0.0), 1.0)
    x = min(max((a - spin_min) / (spin_max - spin_min), 0.0), 1.0)
    return (1.0 - expo) * x + expo * x * x


def body_torque(fractions) -> tuple[float, float, float]:
    """Torque direction (FRD) of a set of thrust fractions (unit max thrust, unit yaw coefficient)."""
    tx = sum(-y * f for (x, y), f in zip(MOTOR_XY, fractions, strict=True))
    ty = sum(x * f for (x, y), f in zip(MOTOR_XY, fractions, strict=True))
    tz = sum(s * f for s, f in zip(MOTOR_SPIN, fractions, strict=True))
    return tx, ty, tz


@pytest.mark.parametrize("t", np.linspace(0.0, 1.0, 41))
@pytest.mark.parametrize("expo", [0.0, 0.3, 0.65, 1.0])
def test_inverse_thrust_curve_is_exact(t, expo):
    assert thrust_curve(inverse_thrust_curve(t, expo), expo) == pytest.approx(t, abs=1e-12)


@pytest.mark.parametrize("t", np.linspace(0.0, 1.0, 101))
def test_thrust_fraction_to_pwm_to_physics_round_trip(t):
    pwm = MIXER.thrust_to_pwm(t)
    assert physics_thrust_fraction(pwm) == pytest.approx(t, abs=1e-12)


def test_pwm_end_points():
    assert MIXER.thrust_to_pwm(0.0) == pytest.approx(1150.0)
    assert MIXER.thrust_to_pwm(1.0) == pytest.approx(1950.0)
    assert MIXER.thrust_to_pwm(-0.5) == pytest.approx(1150.0)
    assert MIXER.thrust_to_pwm(2.0) == pytest.approx(1950.0)


def test_factors_match_ardupilot_quad_x():
    for (r, p, y), (x_m, y_m), spin in zip(QUAD_X_FACTORS, MOTOR_XY, MOTOR_SPIN, strict=True):
        assert math.copysign(0.5, -y_m) == r  # right-side motors lower for a positive roll
        assert math.copysign(0.5, x_m) == p  # front motors higher for nose up
        assert 0.5 * spin == y


@pytest.mark.parametrize(
    ("axis", "sign"), [(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0), (2, 1.0), (2, -1.0)]
)  # fmt: skip
def test_each_axis_demand_makes_torque_of_that_sign_only(axis, sign):
    d = [0.0, 0.0, 0.0]
    d[axis] = 0.2 * sign
    out = MIXER.mix(AxisDemands(d[0], d[1], d[2], 0.4), armed=True, spool=1.0)
    tau = body_torque(out.thrust_fraction)
    assert math.copysign(1.0, tau[axis]) == sign and abs(tau[axis]) > 1e-3
    for other in range(3):
        if other != axis:
            assert tau[other] == pytest.approx(0.0, abs=1e-12)
    assert sum(out.thrust_fraction) == pytest.approx(1.6)
    assert not (out.limit_roll_pitch or out.limit_yaw or out.limit_throttle_lower or out.limit_throttle_upper)


def test_linear_mix_in_the_unsaturated_range():
    out = MIXER.mix(AxisDemands(0.1, -0.2, 0.05, 0.5), True, 1.0)
    expect = [0.5 + 0.1 * r - 0.2 * p + 0.05 * y for r, p, y in QUAD_X_FACTORS]
    assert out.thrust_fraction == pytest.approx(tuple(expect), abs=1e-12)
    assert out.pwm_us == pytest.approx(tuple(MIXER.thrust_to_pwm(t) for t in expect))


def test_yaw_is_cut_first_and_roll_pitch_kept():
    """Roll + pitch use most of the range: yaw gets what is left (or the headroom), roll/pitch are intact."""
    full = MIXER.mix(AxisDemands(0.8, 0.0, 0.0, 0.5), True, 1.0)
    both = MIXER.mix(AxisDemands(0.8, 0.0, 1.0, 0.5), True, 1.0)
    assert both.limit_yaw and not both.limit_roll_pitch
    tau_full, tau_both = body_torque(full.thrust_fraction), body_torque(both.thrust_fraction)
    assert tau_both[0] == pytest.approx(tau_full[0], rel=1e-12)  # roll torque unchanged
    assert 0.0 < tau_both[2] < body_torque(MIXER.mix(AxisDemands(0.0, 0.0, 1.0, 0.5), True, 1.0).thrust_fraction)[2]
    # At 0.8 roll and 0.5 collective, the motors have 0.1 of room each side -> yaw = max(0.1/0.5, 0.2).
    assert tau_both[2] == pytest.approx(4 * 0.5 * 0.2, rel=1e-9)
    assert all(0.0 <= t <= 1.0 for t in both.thrust_fraction)


def test_yaw_headroom_is_always_kept():
    out = MIXER.mix(AxisDemands(1.0, 0.0, 1.0, 0.5), True, 1.0)
    assert body_torque(out.thrust_fraction)[2] > 0.0
    none = QuadXMixer(MixerParams(yaw_headroom=0.0)).mix(AxisDemands(1.0, 0.0, 1.0, 0.5), True, 1.0)
    assert body_torque(none.thrust_fraction)[2] == pytest.approx(0.0, abs=1e-12)


def test_collective_raised_to_keep_roll_pitch_at_low_throttle():
    out = MIXER.mix(AxisDemands(0.0, 0.6, 0.0, 0.05), True, 1.0)
    assert out.limit_throttle_lower and not out.limit_roll_pitch
    assert min(out.thrust_fraction) == pytest.approx(0.0, abs=1e-12)
    assert body_torque(out.thrust_fraction)[1] == pytest.approx(4 * _D * 0.5 * 0.6, rel=1e-9)
    # throttle_avg_max = the demand: ArduPilot then scales the attitude down instead.
    capped = MIXER.mix(AxisDemands(0.0, 0.6, 0.0, 0.05), True, 1.0, throttle_avg_max=0.05)
    assert capped.limit_roll_pitch
    assert sum(capped.thrust_fraction) / 4 == pytest.approx(0.05, abs=1e-12)
    assert 0.0 < body_torque(capped.thrust_fraction)[1] < body_torque(out.thrust_fraction)[1]


def test_collective_lowered_at_high_throttle():
    out = MIXER.mix(AxisDemands(0.4, 0.0, 0.0, 0.95), True, 1.0)
    assert out.limit_throttle_upper and not out.limit_roll_pitch
    assert max(out.thrust_fraction) == pytest.approx(1.0, abs=1e-12)
    assert body_torque(out.thrust_fraction)[0] == pytest.approx(4 * _D * 0.5 * 0.4, rel=1e-9)


def test_overfull_roll_pitch_scaled_down_and_flagged():
    out = MIXER.mix(AxisDemands(1.0, 1.0, 0.0, 0.5), True, 1.0)
    assert out.limit_roll_pitch and out.limit_yaw
    assert min(out.thrust_fraction) == pytest.approx(0.0, abs=1e-12)
    assert max(out.thrust_fraction) == pytest.approx(1.0, abs=1e-12)
    tau = body_torque(out.thrust_fraction)
    assert tau[0] == pytest.approx(tau[1])  # the demanded direction kept


@pytest.mark.parametrize("seed", range(5))
def test_random_demands_never_leave_the_range(seed):
    rng = np.random.default_rng(seed)
    for _ in range(300):
        r, p, y = rng.uniform(-1.5, 1.5, 3)
        thr = rng.uniform(-0.2, 1.2)
        out = MIXER.mix(AxisDemands(r, p, y, thr), True, float(rng.uniform(0.01, 1.0)))
        assert all(0.0 <= t <= 1.0 for t in out.thrust_fraction)
        assert all(1150.0 - 1e-9 <= v <= 1950.0 + 1e-9 for v in out.pwm_us)


def test_throttle_limits_flagged():
    assert MIXER.mix(AxisDemands(0.0, 0.0, 0.0, -0.1), True, 1.0).limit_throttle_lower
    hi = MIXER.mix(AxisDemands(0.0, 0.0, 0.0, 1.3), True, 1.0)
    assert hi.limit_throttle_upper and hi.thrust_fraction == pytest.approx((1.0,) * 4)


def test_disarmed_gives_pwm_min():
    out = MIXER.mix(AxisDemands(0.5, 0.5, 0.5, 0.8), armed=False, spool=1.0)
    assert out.pwm_us == (1000.0,) * 4 and out.thrust_fraction == (0.0,) * 4


def test_spool_ground_idle_and_ramp():
    idle = MIXER.mix(AxisDemands(0.3, 0.0, 0.0, 0.6), armed=True, spool=0.0)
    assert idle.pwm_us == pytest.approx((1100.0,) * 4)  # MOT_SPIN_ARM
    assert idle.thrust_fraction == (0.0,) * 4
    assert physics_thrust_fraction(idle.pwm_us[0]) == 0.0
    assert MIXER.idle(0.0).pwm_us == (1000.0,) * 4
    assert MIXER.idle(0.5).pwm_us == pytest.approx((1050.0,) * 4)
    half = MIXER.mix(AxisDemands(0.0, 0.0, 0.0, 0.6), armed=True, spool=0.5)
    assert half.thrust_fraction == pytest.approx((0.5,) * 4)  # throttle ceiling ramps with the spool
    assert half.limit_roll_pitch and half.limit_yaw and half.limit_throttle_upper
    full = MIXER.mix(AxisDemands(0.0, 0.0, 0.0, 0.6), armed=True, spool=1.0)
    assert full.thrust_fraction == pytest.approx((0.6,) * 4) and not full.limit_throttle_upper
    ramp = [MIXER.mix(AxisDemands(0.0, 0.0, 0.0, 0.6), True, s).pwm_us[0] for s in np.linspace(0.05, 1.0, 20)]
    assert all(b >= a for a, b in itertools.pairwise(ramp))


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_demands_raise(bad):
    with pytest.raises(ValueError, match="pitch"):
        MIXER.mix(AxisDemands(0.0, bad, 0.0, 0.5), True, 1.0)
    with pytest.raises(ValueError, match="spool"):
        MIXER.mix(AxisDemands(0.0, 0.0, 0.0, 0.5), True, bad)
    with pytest.raises(ValueError, match="spin_up_ratio"):
        MIXER.idle(bad)


@pytest.mark.parametrize(
    ("name", "value"),
    [("spin_min", -0.1), ("spin_max", 1.2), ("spin_arm", math.nan), ("thst_expo", 1.5), ("pwm_min", 0.0),
     ("pwm_max", 5000.0), ("yaw_headroom", -1.0)],
)  # fmt: skip
def test_params_validated(name, value):
    with pytest.raises(ValueError, match=name):
        MixerParams(**{name: value})


def test_cross_field_checks():
    with pytest.raises(ValueError, match="spin_arm"):
        MixerParams(spin_arm=0.2, spin_min=0.15)
    with pytest.raises(ValueError, match="spin_max"):
        MixerParams(spin_min=0.5, spin_max=0.5)


def test_ardupilot_names():
    names = MixerParams().ardupilot_params()
    assert names["MOT_SPIN_MIN"] == 0.15 and names["MOT_THST_EXPO"] == 0.65 and names["MOT_YAW_HEADROOM"] == 200.0


def test_the_voltage_compensated_output_is_the_thrust_curve_composition_bit_for_bit() -> None:
    """`_compensated_pwm` (written out for speed) is actuator_to_pwm(spin_min + span * min(inverse_thrust_curve(
    lift_max * f) / v_filt, 1)) per motor, exactly, the thrust clamped into 0..1 first; expo 0 too."""
    rng = random.Random(11)
    for expo in (0.65, 0.0, 1.0):
        mixer = QuadXMixer(MixerParams(thst_expo=expo))
        p = mixer.params
        for _ in range(2000):
            mixed = tuple(rng.uniform(-0.1, 1.1) for _ in range(4))
            lift_max, v_filt = rng.uniform(0.5, 1.2), rng.uniform(0.5, 1.2)
            pwm, thrust = mixer_module._compensated_pwm(mixed, lift_max, v_filt, mixer_module._mix_constants(p))
            assert thrust == tuple(lift_max * f for f in mixed)
            span = p.spin_max - p.spin_min
            assert pwm == tuple(
                mixer.actuator_to_pwm(p.spin_min + span * min(inverse_thrust_curve(t, p.thst_expo) / v_filt, 1.0))
                for t in thrust
            )

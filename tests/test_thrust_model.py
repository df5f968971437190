"""Thrust model (N <-> normalized throttle), angle-boost pre-compensation and hover calibration."""

import itertools
import math
import subprocess
import sys

import numpy as np
import pytest

from companion.control.params import from_mapping
from companion.control.thrust_model import (
    GRAVITY_M_S2,
    HoverCalibration,
    HoverCalibrationParams,
    HoverCalibrationRefused,
    HoverCalibrator,
    ThrustModel,
    ThrustModelParams,
)
from sitl.autopilot.climb import angle_boost
from sitl.autopilot.mixer import thrust_curve
from sitl.physics.presets import load_preset

MASS_KG = 1.8
WEIGHT_N = MASS_KG * GRAVITY_M_S2


def linear(**kw) -> ThrustModel:
    return ThrustModel(ThrustModelParams(**kw), WEIGHT_N)


def expo(**kw) -> ThrustModel:
    return ThrustModel(ThrustModelParams(kind="expo", **kw), WEIGHT_N)


def test_default_hover_matches_the_x680_sitl():
    preset = load_preset("x680")
    thrust_max = 4 * preset.rotors.motor_thrust_max_n
    sitl_hover = preset.body.mass_kg * preset.body.gravity_m_s2 / thrust_max
    assert ThrustModelParams().hover_throttle == pytest.approx(sitl_hover, abs=0.005)
    # The SITL's ArduPilot mixer makes thrust_fraction * thrust_max: the linear model's weight / hover.
    m = ThrustModel(ThrustModelParams(hover_throttle=sitl_hover), preset.body.mass_kg * preset.body.gravity_m_s2)
    assert m.thrust_n(0.5) == pytest.approx(0.5 * thrust_max, rel=1e-12)
    assert ThrustModelParams().thrust_max_n == pytest.approx(thrust_max)


@pytest.mark.parametrize("model", [linear(), expo(), linear(hover_throttle=0.5), expo(expo=0.0), expo(expo=1.0)])
def test_round_trip_and_monotonic(model):
    xs = np.linspace(0.0, 0.9, 91)
    thrusts = [model.thrust_n(float(x)) for x in xs]
    assert all(b > a for a, b in itertools.pairwise(thrusts))
    for x, t in zip(xs, thrusts, strict=True):
        assert model.throttle(t) == pytest.approx(float(x), abs=1e-12)
    scaled = model.with_scale(0.85)
    for x in xs:
        assert scaled.throttle(scaled.thrust_n(float(x))) == pytest.approx(float(x), abs=1e-12)


def test_linear_closed_form_and_scale():
    m = linear(hover_throttle=0.37)
    assert m.throttle(WEIGHT_N) == pytest.approx(0.37)
    assert m.throttle(2 * WEIGHT_N) == pytest.approx(0.74)
    weak = m.with_scale(0.8)  # motors make 80 % of the configured thrust: more throttle for the same thrust
    assert weak.throttle(WEIGHT_N) == pytest.approx(0.37 / 0.8)
    assert weak.thrust_n(0.37) == pytest.approx(0.8 * WEIGHT_N)


def test_expo_matches_ardupilot_curve():
    m = expo(expo=0.65, thrust_max_n=48.0)
    for x in (0.1, 0.4, 0.8):
        assert m.thrust_n(x) == pytest.approx(48.0 * thrust_curve(x, 0.65), rel=1e-12)
    # closed form at x = 0.5: (0.35 * 0.5 + 0.65 * 0.25) * 48 = 16.2 N
    assert m.thrust_n(0.5) == pytest.approx(16.2)
    assert m.throttle(16.2) == pytest.approx(0.5)


def test_clamps():
    m = linear(throttle_min=0.05, throttle_max=0.9)
    assert m.throttle(-5.0) == 0.05
    assert m.throttle(0.0) == 0.05
    assert m.throttle(10 * WEIGHT_N) == 0.9
    assert m.throttle_unclamped(10 * WEIGHT_N) == pytest.approx(3.7)
    assert expo().throttle(-1.0) == 0.0
    assert expo().throttle(1e6) == 0.9
    with pytest.raises(ValueError, match="thrust_n"):
        m.throttle(math.nan)


def test_params_validated():
    with pytest.raises(ValueError, match="kind"):
        ThrustModelParams(kind="cubic")
    with pytest.raises(ValueError, match="hover_throttle"):
        ThrustModelParams(hover_throttle=1.2)
    with pytest.raises(ValueError, match="throttle_max"):
        ThrustModelParams(throttle_min=0.5, throttle_max=0.4)
    with pytest.raises(ValueError, match="unknown key"):
        from_mapping(ThrustModelParams, {"kind": "linear", "hover": 0.4})
    assert from_mapping(ThrustModelParams, {"kind": "expo", "expo": 0.5}).expo == 0.5
    with pytest.raises(ValueError, match="weight_n"):
        ThrustModel(ThrustModelParams(), 0.0)


@pytest.mark.parametrize("tilt_deg", [0.0, 10.0, 30.0, 60.0])
def test_angle_boost_precompensation_cancels_ardupilot_boost(tilt_deg):
    m = linear()
    tilt = math.radians(tilt_deg)
    q = (math.cos(tilt / 2), math.sin(tilt / 2), 0.0, 0.0)  # rolled by tilt
    thrust = 15.0
    sent = m.throttle_for_autopilot(thrust, math.cos(tilt), angle_boost=True)
    assert sent == pytest.approx(m.throttle(thrust) * math.cos(tilt))
    # What the SITL's ArduPilot applies after receiving it: the body-axis thrust is the one asked for.
    assert m.thrust_n(angle_boost(sent, q)) == pytest.approx(thrust, rel=1e-9)
    assert m.throttle_for_autopilot(thrust, math.cos(tilt), angle_boost=False) == pytest.approx(m.throttle(thrust))


def test_angle_boost_clamping_near_inverted():
    m = linear()
    # cos 0.05: ArduPilot boosts by 1 / 0.1 and fades by 10 * 0.05 = 0.5 -> pre-multiply by 0.1 / 0.5
    assert m.throttle_for_autopilot(WEIGHT_N, 0.05, True) == pytest.approx(0.37 * 0.2)
    assert m.throttle_for_autopilot(WEIGHT_N, 0.0, True) == 0.0  # no thrust possible: throttle_min
    assert m.throttle_for_autopilot(WEIGHT_N, -0.5, True) == 0.0
    assert m.throttle_for_autopilot(100.0, 1.0, True) == 0.9
    with pytest.raises(ValueError, match="tilt_cos"):
        m.throttle_for_autopilot(WEIGHT_N, 1.5, True)
    with pytest.raises(ValueError, match="tilt_cos"):
        m.throttle_for_autopilot(WEIGHT_N, math.nan, True)


def fly_hover(model: ThrustModel, true_scale: float, seconds: float, seed: int, tilt_deg: float = 2.0):
    """A closed-form vertical plant under a PI climb-rate loop in the configured model's newtons.

    m dvz/dt = T_true cos(tilt) - m g, T_true = true_scale * nominal_thrust(throttle). Yields the samples
    the app would feed the calibrator. The integrator absorbs the thrust error, so throttle -> the true need.
    """
    rng = np.random.default_rng(seed)
    dt, vz, integ = 0.01, 0.0, 0.0
    tilt = math.radians(tilt_deg)
    for k in range(round(seconds / dt)):
        vz_meas = vz + float(rng.normal(0.0, 0.005))
        integ += -vz_meas * dt
        thrust_cmd = (model.weight_n + MASS_KG * (-3.0 * vz_meas + 4.0 * integ)) / math.cos(tilt)
        throttle = model.throttle(thrust_cmd)
        actual = true_scale * model.nominal_thrust_n(throttle)
        vz += (actual * math.cos(tilt) - model.weight_n) / MASS_KG * dt
        yield k * dt, throttle, thrust_cmd, vz_meas, tilt + float(rng.normal(0.0, 0.002))


@pytest.mark.parametrize("kind", ["linear", "expo"])
@pytest.mark.parametrize("true_scale", [0.85, 1.0, 1.15])
def test_calibration_recovers_thrust_error(kind, true_scale):
    model = ThrustModel(ThrustModelParams(kind=kind), WEIGHT_N)
    cal = HoverCalibrator(model, HoverCalibrationParams())
    result = None
    for sample in fly_hover(model, true_scale, 12.0, seed=7):
        result = cal.update(*sample)
        if result is not None:
            break
    assert isinstance(result, HoverCalibration), result
    assert result.scale == pytest.approx(true_scale, rel=0.01)
    assert result.samples >= 200
    assert result.duration_s == pytest.approx(2.0, abs=0.011)
    # The corrected model needs the measured hover throttle to hold the weight, and it is the truth's.
    truth = model.with_scale(true_scale)
    assert result.model.throttle(WEIGHT_N) == pytest.approx(result.hover_throttle)
    assert result.hover_throttle == pytest.approx(truth.throttle(WEIGHT_N), rel=0.01)
    # The commanded thrust told the same story: the controller asked for weight / scale.
    assert result.thrust_cmd_mean_n * math.cos(math.radians(2.0)) == pytest.approx(WEIGHT_N / true_scale, rel=0.02)
    assert cal.update(100.0, 0.5, 10.0, 3.0, 0.0) is result  # latched


def test_calibration_level_constant_samples_closed_form():
    model = linear(hover_throttle=0.37)
    cal = HoverCalibrator(model, HoverCalibrationParams(window_s=1.0))
    out = None
    for k in range(101):
        out = cal.update(k * 0.01, 0.4, 0.0, 0.0, 0.0)
    assert isinstance(out, HoverCalibration)
    assert out.scale == pytest.approx(0.37 / 0.4)
    assert out.hover_throttle == pytest.approx(0.4)
    assert out.samples == 101


def test_calibration_window_restarts_on_unsteady_sample():
    model = linear()
    cal = HoverCalibrator(model, HoverCalibrationParams(window_s=1.0))
    for k in range(90):
        assert cal.update(k * 0.01, 0.37, WEIGHT_N, 0.0, 0.0) is None
    assert cal.steady_s == pytest.approx(0.89)
    assert cal.update(0.90, 0.37, WEIGHT_N, 0.5, 0.0) is None  # a climb: restart
    assert "vz" in cal.last_reason and cal.steady_s == 0.0
    outs = [cal.update(0.90 + k * 0.01, 0.37, WEIGHT_N, 0.0, 0.0) for k in range(1, 102)]
    assert outs[-2] is None  # 0.99 s of steady hover since the restart is not enough
    assert cal.steady_s == pytest.approx(1.0)
    assert isinstance(outs[-1], HoverCalibration)


def test_calibration_refuses_unsteady_data():
    model = linear()
    params = HoverCalibrationParams(window_s=2.0, timeout_s=5.0)
    cal = HoverCalibrator(model, params)
    out = None
    t = 0.0
    while out is None:
        vz = 0.3 * math.sin(2 * math.pi * 0.5 * t)  # bobbing up and down: |vz| above 0.1 too often
        out = cal.update(t, 0.37, WEIGHT_N, vz, 0.0)
        t += 0.01
    assert isinstance(out, HoverCalibrationRefused)
    assert out.t_s == pytest.approx(5.0, abs=0.011)
    assert "no steady hover" in out.reason and "vz" in out.reason


@pytest.mark.parametrize(
    ("sample", "word"),
    [
        ((0.37, WEIGHT_N, 0.0, math.radians(8.0)), "tilt"),
        ((math.nan, WEIGHT_N, 0.0, 0.0), "throttle_cmd"),
        ((0.37, WEIGHT_N, math.nan, 0.0), "vz_m_s"),
        ((0.9, WEIGHT_N, 0.0, 0.0), "saturated"),
    ],
)
def test_calibration_rejects_bad_samples(sample, word):
    cal = HoverCalibrator(linear(), HoverCalibrationParams(window_s=0.5, timeout_s=1.0))
    outs = [cal.update(k * 0.01, *sample) for k in range(101)]
    assert isinstance(outs[-1], HoverCalibrationRefused)
    assert word in outs[-1].reason
    assert all(o is None for o in outs[:-1])


def test_calibration_refuses_implausible_scale():
    model = linear(hover_throttle=0.37)
    cal = HoverCalibrator(model, HoverCalibrationParams(window_s=1.0))
    out = None
    for k in range(101):
        out = cal.update(k * 0.01, 0.8, 0.0, 0.0, 0.0)  # needs 0.8 for the weight: scale 0.46
    assert isinstance(out, HoverCalibrationRefused)
    assert "implausible thrust correction 0.46" in out.reason


def test_calibration_time_gap_restarts():
    cal = HoverCalibrator(linear(), HoverCalibrationParams(window_s=1.0))
    for k in range(60):
        cal.update(k * 0.01, 0.37, WEIGHT_N, 0.0, 0.0)
    assert cal.update(1.5, 0.37, WEIGHT_N, 0.0, 0.0) is None  # 0.91 s gap > 0.2 s
    assert "time step" in cal.last_reason
    assert cal.update(1.51, 0.37, WEIGHT_N, 0.0, 0.0) is None


def test_pure_modules_import_no_io():
    code = (
        "import sys, companion.control.thrust_model, companion.safety;"
        "bad = [m for m in ('asyncio', 'pymavlink', 'mcap', 'socket', 'yaml', 'numpy', 'sitl') if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""

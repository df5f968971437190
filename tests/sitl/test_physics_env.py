"""SITL physics: presets (loading and validation), sensors (rate, delay, noise, load cell) and the
environment (wind, gusts, fan, the paper's disturbance)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.control.frames import mission_to_ned
from sitl.physics.contact import TargetParams
from sitl.physics.environment import (
    Environment,
    FanParams,
    PaperDisturbanceParams,
    WindParams,
    fan_wind_ned,
    paper_disturbance,
)
from sitl.physics.presets import PRESET_DIR, load_preset
from sitl.physics.rotors import pwm_for_thrust
from sitl.physics.world import World, WorldScenario

X680 = load_preset("x680")


# ---------------------------------------------------------------- presets


def test_builtin_presets_load_with_table_1_and_x680_values():
    paper = load_preset("paper")
    assert paper.name == "paper"
    assert (paper.body.mass_kg, paper.body.ixx_kg_m2, paper.body.iyy_kg_m2, paper.body.izz_kg_m2) == (
        1.8,
        1.24,
        1.24,
        2.48,
    )
    assert (paper.arm.arm_length_m, paper.arm.arm_base_offset_m, paper.body.gravity_m_s2) == (0.4, 0.1, 9.8)
    x = load_preset("x680")
    assert x.rotors.motor_arm_m == 0.34 and x.rotors.motor_thrust_expo == 0.65
    assert 4 * x.rotors.motor_thrust_max_n / (x.body.mass_kg * x.body.gravity_m_s2) == pytest.approx(2.7, abs=0.05)
    assert 0.02 <= x.rotors.motor_time_constant_s <= 0.05
    assert x.physics_step_s == 0.001
    assert load_preset(PRESET_DIR / "x680.yaml") == x  # by path too


def test_every_preset_number_has_a_comment():
    for name in ("paper", "x680"):
        for line in (PRESET_DIR / f"{name}.yaml").read_text().splitlines():
            if ":" in line and not line.strip().startswith("#") and line.split(":", 1)[1].split("#")[0].strip():
                assert "#" in line, f"{name}.yaml: no comment on {line!r}"


def _write(tmp_path: Path, data) -> Path:
    p = tmp_path / "v.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def _x680_data():
    return yaml.safe_load((PRESET_DIR / "x680.yaml").read_text())


def test_bad_value_names_the_key_value_and_range(tmp_path):
    data = _x680_data()
    data["body"]["mass_kg"] = -1.0
    with pytest.raises(ValueError, match=r"mass_kg = -1\.0 is out of range; allowed: \(0, inf\)"):
        load_preset(_write(tmp_path, data))
    data = _x680_data()
    data["rotors"]["motor_spin_min"] = 0.9
    with pytest.raises(ValueError, match="motor_spin_min"):
        load_preset(_write(tmp_path, data))


def test_unknown_and_missing_keys_rejected(tmp_path):
    data = _x680_data()
    data["rotors"]["motor_thrust_maxx_n"] = 12.0
    with pytest.raises(ValueError, match=r"unknown key.*motor_thrust_maxx_n"):
        load_preset(_write(tmp_path, data))
    data = _x680_data()
    del data["gear"]["ground_mu"]
    with pytest.raises(ValueError, match=r"missing key gear\.ground_mu"):
        load_preset(_write(tmp_path, data))


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no such file.*built-in presets: paper, x680"):
        load_preset(tmp_path / "nope.yaml")
    with pytest.raises(FileNotFoundError):
        load_preset("x681")


def test_scenario_validation():
    with pytest.raises(ValueError, match="mu"):
        TargetParams(mu=-0.1)
    with pytest.raises(ValueError, match="point_ned_m"):
        TargetParams(point_ned_m=(1.0, 2.0))
    with pytest.raises(ValueError, match="lock_attitude"):
        WorldScenario(lock_attitude=1)
    with pytest.raises(ValueError, match="roll and pitch must be 0"):
        WorldScenario(initial_euler_frd_rad=(0.1, 0.0, 0.0))
    with pytest.raises(ValueError, match="thrust_error_fraction"):
        WorldScenario(thrust_error_fraction=5.0)
    # YAML lists become tuples
    assert WindParams(mean_ned_m_s=[1, 2, 3]).mean_ned_m_s == (1.0, 2.0, 3.0)


# ---------------------------------------------------------------- sensors


def _hover_world(**kw):
    pwm = pwm_for_thrust(1.8 * 9.80665 / 4.0, 12.0, 0.15, 0.95, 0.65)
    scn = WorldScenario(initial_on_ground=False, initial_pos_ned_m=(-3.0, 0.0, -3.0), initial_motor_pwm_us=pwm, **kw)
    return World(X680, scn, seed=11), pwm


def test_sensor_rates_and_delays():
    w, pwm = _hover_world(target=TargetParams(enabled=False))
    sp = X680.sensors
    att_stamps, pos_stamps = set(), set()
    for _ in range(1000):
        w.step((pwm, pwm, pwm * 0.99, pwm * 0.99), 0.0)  # yawing so the true state changes
        now = w.time_s
        a, p = w.attitude_sample(), w.position_sample()
        # (the initial state, stamped 0, is available at once so a query is never empty)
        assert a.stamp_s == 0.0 or a.stamp_s + sp.attitude_delay_s <= now + 1e-9
        assert p.stamp_s == 0.0 or p.stamp_s + sp.position_delay_s <= now + 1e-9
        # the newest sample that can have arrived, not an older one
        assert now - a.stamp_s < sp.attitude_delay_s + 1.0 / sp.attitude_rate_hz + 1e-3
        assert now - p.stamp_s < sp.position_delay_s + 1.0 / sp.position_rate_hz + 1e-3
        att_stamps.add(a.stamp_s)
        pos_stamps.add(p.stamp_s)
    assert len(att_stamps) == pytest.approx(400, abs=2)  # 400 Hz
    assert len(pos_stamps) == pytest.approx(100, abs=2)  # 100 Hz
    assert w.load_cell_sample() is None  # not fitted


def test_sensor_noise_statistics():
    w, pwm = _hover_world(target=TargetParams(enabled=False))
    errs, gyro = [], []
    last = None
    for _ in range(4000):
        w.step((pwm,) * 4, 0.0)
        a = w.attitude_sample()
        if a.stamp_s != last:
            last = a.stamp_s
            qw, qx, qy, qz = a.q_wxyz  # truth is level: the error rotation is the sample itself
            assert math.isclose(qw * qw + qx * qx + qy * qy + qz * qz, 1.0, rel_tol=1e-12)
            errs.append(2.0 * qx)
            gyro.append(a.omega_frd_rad_s[1])
    sp = X680.sensors
    assert np.std(errs) == pytest.approx(sp.attitude_noise_rad, rel=0.1)
    assert np.std(gyro) == pytest.approx(sp.gyro_noise_rad_s, rel=0.1)
    assert abs(np.mean(errs)) < 3 * sp.attitude_noise_rad / math.sqrt(len(errs))


def test_load_cell_reads_the_axial_tip_force():
    # press the tip on a floor below (inclination 0) with the arm straight down, attitude held
    from sitl.physics.arm import tip_position_frd

    tip = tip_position_frd(math.pi / 2, 0.4, 0.1)
    scn = WorldScenario(
        target=TargetParams(point_ned_m=(0.0, 0.0, -2.0), inclination_deg=0.0, azimuth_deg=0.0),
        load_cell_fitted=True,
        initial_on_ground=False,
        initial_pos_ned_m=(0.0, 0.0, -2.0 - tip[2]),
        initial_arm_rad=math.pi / 2,
        initial_motor_pwm_us=pwm_for_thrust(2.0, 12.0, 0.15, 0.95, 0.65),
        lock_attitude=True,
    )
    w = World(X680, scn, seed=5)
    pwm = pwm_for_thrust(2.0, 12.0, 0.15, 0.95, 0.65)
    vals = []
    for k in range(3000):
        w.step((pwm,) * 4, math.pi / 2)
        if k > 2000:
            vals.append(w.load_cell_sample().force_n)
    f = 1.8 * 9.80665 - 8.0  # weight minus thrust rests on the tip
    assert w.state().contact.normal_force_n == pytest.approx(f, rel=1e-3)
    sp = X680.sensors
    assert np.mean(vals) == pytest.approx(f + sp.load_cell_bias_n, abs=0.03)
    assert 0.5 * sp.load_cell_noise_n < np.std(vals) < 1.5 * sp.load_cell_noise_n


# ---------------------------------------------------------------- environment


def test_fan_jet_decays_downstream_and_pulses():
    fan = FanParams(enabled=True, position_ned_m=(0.0, 0.0, 0.0), direction_ned=(0.0, 2.0, 0.0))
    assert fan.direction_ned == (0.0, 1.0, 0.0)  # normalised
    u0 = fan_wind_ned(fan, 0.0, 0.0, 1e-9, 0.0)[1]
    assert u0 == pytest.approx(fan.speed_m_s)
    assert fan_wind_ned(fan, 0.0, 0.0, fan.decay_length_m, 0.0)[1] == pytest.approx(fan.speed_m_s / 2.0)
    assert fan_wind_ned(fan, 0.0, 0.0, -1.0, 0.0) == (0.0, 0.0, 0.0)  # nothing behind the fan
    off_axis = fan_wind_ned(fan, 0.0, 1.0, 1.0, 0.0)[1]
    assert 0.0 < off_axis < fan.speed_m_s / 2.0
    trough = fan_wind_ned(fan, fan.pulse_period_s / 2.0, 0.0, 1e-9, 0.0)[1]
    assert trough == pytest.approx(fan.speed_m_s * (1.0 - fan.pulse_depth))


def test_paper_disturbance_sign_and_frame():
    az = math.radians(40.0)
    dp, da = paper_disturbance(0.0, (0.0, 0.5, 1.0, 0.0, 0.2, 0.4), 1.0, az)
    # mission: 10 rand + 10 cos(0) -> (10, 15, 20); attitude 5 rand + 5 sin(0) -> (0, 1, 2) FLU
    assert dp == pytest.approx(mission_to_ned((10.0, 15.0, 20.0), az))
    assert da == pytest.approx((0.0, -1.0, -2.0))  # FLU -> FRD
    # in the world it is subtracted: no thrust, no drag, attitude held -> a = g e_down - d_p
    scn = WorldScenario(
        target=TargetParams(enabled=False, azimuth_deg=40.0),
        paper_disturbance=PaperDisturbanceParams(scale=0.5),
        initial_on_ground=False,
        initial_pos_ned_m=(0.0, 0.0, -50.0),
        lock_attitude=True,
    )
    w = World(X680, scn, seed=2)
    w.step((1000.0,) * 4, 0.0)
    d = w.env.paper_accel_ned_m_s2
    sf = w.state().specific_force_frd_m_s2
    assert sf == pytest.approx((-d[0], -d[1], -d[2]), rel=1e-5)  # (1 ms of speed: a little drag)
    assert 0.5 * 10.0 <= math.dist(d, (0, 0, 0)) <= 0.5 * 20.0 * math.sqrt(3.0)


def test_turbulence_statistics_and_gust_bounds():
    dt = 0.01
    ss = np.random.SeedSequence(4).spawn(3)
    rngs = [np.random.Generator(np.random.PCG64(s)) for s in ss]
    wind = WindParams(turbulence_std_m_s=1.5, turbulence_time_constant_s=0.5)
    env = Environment(wind, FanParams(), PaperDisturbanceParams(), 0.0, dt, *rngs)
    xs = []
    for k in range(40000):
        env.update(k * dt, (0.0, 0.0, 0.0))
        xs.append(env.wind_ned_m_s[0])
    x = np.array(xs)
    assert np.std(x) == pytest.approx(1.5, rel=0.1)
    lag = round(0.5 / dt)  # correlation exp(-1) at one time constant
    assert np.corrcoef(x[:-lag], x[lag:])[0, 1] == pytest.approx(math.exp(-1.0), abs=0.08)
    # gusts only: 1-cos pulses, never above the maximum, horizontal
    gust = WindParams(gust_max_m_s=4.0, gust_interval_mean_s=1.0, gust_duration_s=0.5)
    env = Environment(gust, FanParams(), PaperDisturbanceParams(), 0.0, dt, *rngs)
    speeds = []
    for k in range(3000):
        env.update(k * dt, (0.0, 0.0, 0.0))
        wn, we, wd = env.wind_ned_m_s
        assert wd == 0.0
        speeds.append(math.hypot(wn, we))
    assert max(speeds) <= 4.0
    assert max(speeds) > 1.0
    assert sum(s == 0.0 for s in speeds) > 1000  # calm between gusts

"""SITL physics against closed forms: hover, free fall, thrust curve, motor and servo lag, held contact
against a slope (SPEC section 5), stick-to-slip, no pulling, arm kinematics and reaction, ground, crashes,
determinism."""

from __future__ import annotations

import dataclasses
import math

import pytest

from companion.control.frames import (
    euler_from_quat,
    mission_attitude_to_frd_quat,
    mission_to_ned,
    rotation_from_quat,
)
from sitl.physics.arm import ArmServo, tip_position_frd
from sitl.physics.contact import FrictionPoint, TargetParams
from sitl.physics.environment import FanParams, PaperDisturbanceParams, WindParams
from sitl.physics.presets import AeroParams, load_preset
from sitl.physics.rotors import Rotors, pwm_for_thrust, thrust_for_pwm
from sitl.physics.world import World, WorldScenario

X680 = load_preset("x680")
PAPER = load_preset("paper")
NO_TARGET = TargetParams(enabled=False)


def _no_drag(preset):
    zero = AeroParams(
        air_density_kg_m3=1.225,
        drag_area_x_m2=0.0,
        drag_area_y_m2=0.0,
        drag_area_z_m2=0.0,
        drag_cd_x=1.0,
        drag_cd_y=1.0,
        drag_cd_z=1.0,
    )
    return dataclasses.replace(preset, aero=zero)


def _pwm(preset, thrust_n, thrust_max_n=None):
    r = preset.rotors
    tmax = r.motor_thrust_max_n if thrust_max_n is None else thrust_max_n
    return pwm_for_thrust(thrust_n, tmax, r.motor_spin_min, r.motor_spin_max, r.motor_thrust_expo)


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


# ---------------------------------------------------------------- rotors


@pytest.mark.parametrize("expo", [0.0, 0.3, 0.65, 1.0])
def test_thrust_curve_round_trip(expo):
    for k in range(0, 101):
        t = 12.0 * k / 100.0
        pwm = pwm_for_thrust(t, 12.0, 0.15, 0.95, expo)
        assert 1150.0 <= pwm <= 1950.0
        assert thrust_for_pwm(pwm, 12.0, 0.15, 0.95, expo) == pytest.approx(t, abs=1e-9)


def test_thrust_curve_shape_and_limits():
    # the MOT_THST_EXPO curve at mid actuator: (1 - e) x + e x^2 with x = 0.5
    pwm_mid = 1000.0 + 1000.0 * (0.15 + 0.8 * 0.5)
    assert thrust_for_pwm(pwm_mid, 12.0, 0.15, 0.95, 0.65) == pytest.approx(12.0 * (0.35 * 0.5 + 0.65 * 0.25))
    for pwm in (0.0, 900.0, 1000.0, 1100.0, 1150.0):
        assert thrust_for_pwm(pwm, 12.0, 0.15, 0.95, 0.65) == 0.0  # below spin_min: no thrust, never negative
    for pwm in (1950.0, 2000.0, 2500.0):
        assert thrust_for_pwm(pwm, 12.0, 0.15, 0.95, 0.65) == 12.0  # never above the maximum
    assert pwm_for_thrust(-3.0, 12.0, 0.15, 0.95, 0.65) == pytest.approx(1150.0)
    assert pwm_for_thrust(99.0, 12.0, 0.15, 0.95, 0.65) == pytest.approx(1950.0)


def test_x680_hover_matches_reference_capture_throttle():
    b, r = X680.body, X680.rotors
    per_rotor = b.mass_kg * b.gravity_m_s2 / 4.0
    assert per_rotor / r.motor_thrust_max_n == pytest.approx(0.3688, abs=0.002)  # capture: hover thrust 0.3688
    assert 1560.0 < _pwm(X680, per_rotor) < 1600.0  # capture: motors ~1590 us


def test_motor_lag_reaches_63_percent_after_one_time_constant():
    r = X680.rotors
    dt = 0.001
    rotors = Rotors(r, r.motor_thrust_max_n, dt, 1000.0)
    target = 6.0
    pwm = _pwm(X680, target)
    n = round(r.motor_time_constant_s / dt)
    for _ in range(n):
        th = rotors.update((pwm,) * 4)
    assert th[0] == pytest.approx(target * (1.0 - math.exp(-1.0)), rel=1e-9)
    for _ in range(20 * n):
        th = rotors.update((pwm,) * 4)
    assert th[0] == pytest.approx(target, rel=1e-6)


def test_rotor_torques_follow_quad_x_order_and_spin():
    from sitl.physics.rotors import rotor_body_torque

    L, k = 0.34, 0.016
    c = L * math.sqrt(0.5)
    # motor 1 (front right, CCW) alone: right side up -> negative roll; front up -> positive pitch; +yaw
    assert rotor_body_torque((1.0, 0, 0, 0), L, k) == pytest.approx((-c, c, k))
    # motor 3 (front left, CW): positive roll, positive pitch, -yaw
    assert rotor_body_torque((0, 0, 1.0, 0), L, k) == pytest.approx((c, c, -k))
    # motor 2 (back left, CCW), motor 4 (back right, CW)
    assert rotor_body_torque((0, 1.0, 0, 0), L, k) == pytest.approx((c, -c, k))
    assert rotor_body_torque((0, 0, 0, 1.0), L, k) == pytest.approx((-c, -c, -k))


# ---------------------------------------------------------------- rigid body


def _hover_world(preset=X680, **kw):
    b = preset.body
    pwm = _pwm(preset, b.mass_kg * b.gravity_m_s2 / 4.0)
    scn = WorldScenario(
        target=NO_TARGET, initial_on_ground=False, initial_pos_ned_m=(1.0, 2.0, -5.0), initial_motor_pwm_us=pwm, **kw
    )
    return World(preset, scn, seed=1), pwm


@pytest.mark.parametrize("preset", [X680, PAPER], ids=["x680", "paper"])
def test_hover_thrust_equals_weight(preset):
    w, pwm = _hover_world(preset)
    st = w.state()
    # specific force of a hovering body is exactly -g along z_B (the thrust), zero acceleration
    assert st.specific_force_frd_m_s2 == pytest.approx((0.0, 0.0, -preset.body.gravity_m_s2), abs=1e-9)
    assert sum(st.motor_thrust_n) == pytest.approx(preset.body.mass_kg * preset.body.gravity_m_s2, rel=1e-12)
    for _ in range(1000):
        w.step((pwm,) * 4, 0.0)
    st = w.state()
    assert st.time_s == pytest.approx(1.0)
    assert st.pos_ned_m == pytest.approx((1.0, 2.0, -5.0), abs=1e-9)
    assert st.vel_ned_m_s == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert st.omega_frd_rad_s == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert st.q_wxyz == pytest.approx((1.0, 0.0, 0.0, 0.0), abs=1e-12)


def test_free_fall_closed_form():
    preset = _no_drag(X680)
    scn = WorldScenario(target=NO_TARGET, initial_on_ground=False, initial_pos_ned_m=(0.0, 0.0, -100.0))
    w = World(preset, scn, seed=3)
    g = preset.body.gravity_m_s2
    for k in range(1, 2001):
        w.step((1000.0,) * 4, 0.0)
        if k % 500 == 0:
            t = k * w.physics_step_s
            st = w.state()
            assert st.pos_ned_m[2] + 100.0 == pytest.approx(0.5 * g * t * t, rel=1e-6)
            assert st.vel_ned_m_s[2] == pytest.approx(g * t, rel=1e-6)
            assert st.specific_force_frd_m_s2 == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)  # free fall reads 0


def test_quadratic_drag_in_steady_wind():
    wind = (4.0, -3.0, 0.0)
    w, pwm = _hover_world(wind=WindParams(mean_ned_m_s=wind))
    w.step((pwm,) * 4, 0.0)
    a = X680.aero
    st = w.state()
    # at rest in a 5 m/s wind: F_i = rho/2 Cd_i A_i |w_i| w_i along each body axis (level, yaw 0)
    expect_n = 0.5 * a.air_density_kg_m3 * a.drag_cd_x * a.drag_area_x_m2 * 4.0 * 4.0 / X680.body.mass_kg
    expect_e = -0.5 * a.air_density_kg_m3 * a.drag_cd_y * a.drag_area_y_m2 * 3.0 * 3.0 / X680.body.mass_kg
    sf = st.specific_force_frd_m_s2
    assert sf[0] == pytest.approx(expect_n, rel=1e-3)
    assert sf[1] == pytest.approx(expect_e, rel=1e-3)


def test_thrust_and_mass_error_factors():
    b = X680.body
    # the autopilot's hover PWM (nominal model) on a rotor 15 % stronger: thrust 1.15 x weight
    w, pwm = _hover_world(thrust_error_fraction=0.15)
    assert sum(w.state().motor_thrust_n) == pytest.approx(1.15 * b.mass_kg * b.gravity_m_s2, rel=1e-12)
    w.step((pwm,) * 4, 0.0)
    assert w.state().specific_force_frd_m_s2[2] == pytest.approx(-1.15 * b.gravity_m_s2, rel=1e-6)
    # a vehicle 10 % heavier than its preset sinks at g (1 - 1 / 1.1) on the nominal hover thrust
    w, pwm = _hover_world(mass_error_fraction=0.1)
    assert w.mass_kg == pytest.approx(1.1 * b.mass_kg)
    for _ in range(100):
        w.step((pwm,) * 4, 0.0)
    st = w.state()
    a = b.gravity_m_s2 * (1.0 - 1.0 / 1.1)
    assert st.vel_ned_m_s[2] == pytest.approx(a * 0.1, rel=1e-3)


def test_inertia_error_slows_the_rotation_and_sensor_noise_scales_every_channel():
    # the same yaw torque on a body with twice the inertia turns it half as fast (the rate is still linear here)
    hi, lo = _pwm(X680, 4.6), _pwm(X680, 4.2)
    rates = []
    for err in (0.0, 1.0):
        w, _ = _hover_world(inertia_error_fraction=err)
        for _ in range(100):
            w.step((hi, hi, lo, lo), 0.0)
        rates.append(w.state().omega_frd_rad_s[2])
    assert rates[1] == pytest.approx(rates[0] / 2.0, rel=1e-3)
    # position samples: the truth exactly without noise; three times as far from it with noise x3 (same draws)
    errors = []
    for scale in (0.0, 1.0, 3.0):
        w, pwm = _hover_world(sensor_noise_scale=scale)
        for _ in range(50):
            w.step((pwm,) * 4, 0.0)
        sample = w.sensors.position()
        errors.append(sample.pos_ned_m[0] - w.state().pos_ned_m[0])
    assert errors[0] == 0.0 and errors[1] != 0.0 and errors[2] == pytest.approx(3.0 * errors[1], rel=1e-9, abs=1e-12)


def test_yaw_torque_from_ccw_rotors():
    # speeding up the CCW pair (motors 1, 2) yaws the body clockwise seen from above: +yaw rate in FRD
    w, _ = _hover_world()
    hi, lo = _pwm(X680, 4.6), _pwm(X680, 4.2)
    for _ in range(200):
        w.step((hi, hi, lo, lo), 0.0)
    st = w.state()
    assert st.omega_frd_rad_s[2] > 0.03
    assert abs(st.omega_frd_rad_s[0]) < 1e-9 and abs(st.omega_frd_rad_s[1]) < 1e-9


# ---------------------------------------------------------------- arm


def test_servo_rate_limit_and_lag():
    arm = X680.arm
    dt = 0.001
    sv = ArmServo(arm, dt, 0.0)
    rates = []
    for _ in range(1000):
        sv.update(1.5)
        rates.append(sv.rate_rad_s)
    assert max(rates) == pytest.approx(arm.servo_rate_limit_rad_s, rel=1e-9)  # a big step is rate limited
    assert sv.angle_rad == pytest.approx(1.5, abs=1e-6)
    # a small step (never rate limited) is the first-order lag: 63 % after one time constant
    sv = ArmServo(arm, dt, 0.0)
    for _ in range(round(arm.servo_time_constant_s / dt)):
        sv.update(0.05)
    assert sv.angle_rad == pytest.approx(0.05 * (1.0 - math.exp(-1.0)), rel=1e-9)
    # commands beyond the joint limits are clamped
    sv = ArmServo(arm, dt, 0.0)
    for _ in range(3000):
        sv.update(10.0)
    assert sv.angle_rad == pytest.approx(arm.joint_max_rad)


@pytest.mark.parametrize(("theta_deg", "delta_deg", "az_deg"), [(0, 0, 0), (29.1, 30.9, 0), (-10, 60, 135)])
def test_tip_position_follows_spec_kinematics(theta_deg, delta_deg, az_deg):
    th, de, az = math.radians(theta_deg), math.radians(delta_deg), math.radians(az_deg)
    q = mission_attitude_to_frd_quat((0.0, th, 0.0), az)
    scn = WorldScenario(
        target=NO_TARGET,
        initial_on_ground=False,
        initial_pos_ned_m=(1.0, -2.0, -4.0),
        initial_euler_frd_rad=euler_from_quat(q),
        initial_arm_rad=de,
    )
    st = World(X680, scn, seed=0).state()
    length, d = X680.arm.arm_length_m, X680.arm.arm_base_offset_m
    # SPEC section 3, mission frame: base d below the centre along -z_B, arm along (cos(th+de), 0, -sin(th+de))
    base_m = (-d * math.sin(th), 0.0, -d * math.cos(th))
    tip_m = (base_m[0] + length * math.cos(th + de), 0.0, base_m[2] - length * math.sin(th + de))
    rel = mission_to_ned(tip_m, az)
    expect = (1.0 + rel[0], -2.0 + rel[1], -4.0 + rel[2])
    assert st.tip_pos_ned_m == pytest.approx(expect, abs=1e-12)


def test_joint_reaction_torque_pitches_body_the_other_way():
    w, pwm = _hover_world()
    iyy, i_arm = X680.body.iyy_kg_m2, X680.arm.arm_inertia_about_joint_kg_m2
    for _ in range(60):
        w.step((pwm,) * 4, 1.0)  # swing the tip downwards
    st = w.state()
    assert st.arm_joint_rate_rad_s > 1.0
    # angular momentum about y_B: Iyy omega_y = I_arm delta' (tip down = arm turning negatively about y_B)
    assert st.omega_frd_rad_s[1] == pytest.approx(i_arm * st.arm_joint_rate_rad_s / iyy, rel=1e-6)
    assert st.omega_frd_rad_s[1] > 0.0  # nose up


# ---------------------------------------------------------------- contact against the slope


def _slope_world(theta_deg, u1_n, *, phi_deg=30.0, az_deg=30.0, mu=0.5, preset=X680, pen_m=0.0):
    th, ph, az = math.radians(theta_deg), math.radians(phi_deg), math.radians(az_deg)
    q = mission_attitude_to_frd_quat((0.0, th, 0.0), az)
    delta = math.pi / 2.0 - ph - th  # arm along -n (SPEC section 3)
    point = (1.0, 2.0, -3.0)
    tip_b = tip_position_frd(delta, preset.arm.arm_length_m, preset.arm.arm_base_offset_m)
    rot = rotation_from_quat(q)
    n_ned = mission_to_ned((-math.sin(ph), 0.0, math.cos(ph)), az)
    pos = tuple(point[i] - _dot(rot[i], tip_b) - pen_m * n_ned[i] for i in range(3))
    scn = WorldScenario(
        target=TargetParams(point_ned_m=point, inclination_deg=phi_deg, azimuth_deg=az_deg, mu=mu),
        initial_on_ground=False,
        initial_pos_ned_m=pos,
        initial_euler_frd_rad=euler_from_quat(q),
        initial_arm_rad=delta,
        initial_motor_pwm_us=_pwm(preset, u1_n / 4.0),
        lock_attitude=True,
    )
    return World(preset, scn, seed=0), delta


def _closed_form(world, theta_deg, u1_n, phi_deg=30.0):
    m, g = world.mass_kg, world.preset.body.gravity_m_s2
    th, ph = math.radians(theta_deg), math.radians(phi_deg)
    f = m * g * math.cos(ph) - u1_n * math.cos(th + ph)
    ft = m * g * math.sin(ph) - u1_n * math.sin(th + ph)
    return f, ft


def _measured(world, phi_deg=30.0, az_deg=30.0):
    c = world.state().contact
    ph = math.radians(phi_deg)
    t_ned = mission_to_ned((math.cos(ph), 0.0, math.sin(ph)), math.radians(az_deg))  # up-slope tangent
    # f_t of SPEC section 5 is the friction reaction on the vehicle along the up-slope tangent
    ft = -_dot(c.tangential_force_n, t_ned)
    return c.normal_force_n, ft


@pytest.mark.parametrize(
    ("theta_deg", "f_desired", "preset"),
    [(20.0, 10.0, X680), (29.1, 10.0, X680), (32.0, 10.0, X680), (15.0, 12.0, X680), (29.1, 10.0, PAPER)],
    ids=["f_t>0", "paper-case", "f_t<0", "near-limit", "paper-preset"],
)
def test_held_pitch_and_thrust_give_spec_contact_forces(theta_deg, f_desired, preset):
    th, ph = math.radians(theta_deg), math.radians(30.0)
    m, g = preset.body.mass_kg, preset.body.gravity_m_s2
    u1 = (m * g * math.cos(ph) - f_desired) / math.cos(th + ph)
    w, delta = _slope_world(theta_deg, u1, preset=preset)
    f, ft = _closed_form(w, theta_deg, u1)
    assert abs(ft) < 0.5 * f  # the stick regime (mu = 0.5)
    for _ in range(3000):
        w.step((_pwm(preset, u1 / 4.0),) * 4, delta)
    st = w.state()
    assert st.contact.in_contact and not st.contact.slipping and not st.crashed
    fm, ftm = _measured(w)
    assert fm == pytest.approx(f, rel=0.01)
    assert ftm == pytest.approx(ft, rel=0.01, abs=0.01 * f)
    # the force on the target is -f n plus the friction, and the vehicle is at rest
    assert math.dist(st.vel_ned_m_s, (0.0, 0.0, 0.0)) < 1e-4
    assert st.contact.penetration_m == pytest.approx(f / w.scenario.target.stiffness_n_m, rel=0.01)


def test_stick_to_slip_where_friction_reaches_mu_f():
    theta = 20.0
    mu = 0.5
    w, delta = _slope_world(theta, 4.0, mu=mu)
    # slowly lower the thrust: the tangential load grows faster than mu f, the tip slips at |f_t| = mu f
    ratio_at_slip = None
    for k in range(6000):
        u1 = 4.0 - 2.0 * k / 6000.0
        w.step((_pwm(X680, u1 / 4.0),) * 4, delta)
        st = w.state()
        if k > 500 and st.contact.slipping:
            f, ft = _closed_form(w, theta, sum(st.motor_thrust_n))
            ratio_at_slip = abs(ft) / (mu * f)
            break
        if k > 500:
            f, ft = _closed_form(w, theta, sum(st.motor_thrust_n))
            assert abs(ft) < mu * f * 1.01  # still sticking, so below the limit
    assert ratio_at_slip is not None
    assert ratio_at_slip == pytest.approx(1.0, abs=0.01)
    # once slipping it slides down the slope (f_t > 0 held it up)
    p0 = w.state().tip_pos_ned_m
    for _ in range(300):
        w.step((_pwm(X680, 1.0 / 4.0),) * 4, delta)
    p1 = w.state().tip_pos_ned_m
    assert p1[2] - p0[2] > 1e-3  # downwards in NED


def test_contact_never_pulls():
    # unit level: 1 mm in, separating at 2 m/s: k p + c p' < 0, clamped to zero
    fp = FrictionPoint((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), 5000.0, 20.0, 5000.0, 20.0, 0.5)
    assert fp.force(0.0, 0.0, 0.001, 0.0, 0.0, -2.0) == (0.0, 0.0, 0.0)
    assert fp.force(0.0, 0.0, 0.001, 0.0, 0.0, 0.0)[2] == pytest.approx(-5.0)  # pushes out (up)
    assert fp.force(0.0, 0.0, -0.001, 0.0, 0.0, 1.0) == (0.0, 0.0, 0.0)  # separated
    # world level: pressed in and pulled away fast, the normal force never goes negative
    w, delta = _slope_world(20.0, 3.0, pen_m=0.004)
    w.set_disturbance((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    n_ned = w.scenario.target.normal_ned()
    forces = []
    for k in range(200):
        if k == 5:
            w.set_disturbance(tuple(200.0 * c for c in n_ned), (0.0, 0.0, 0.0))  # yank it off
        w.step((_pwm(X680, 3.0 / 4.0),) * 4, delta)
        c = w.state().contact
        forces.append(c.normal_force_n)
        assert _dot(c.force_on_target_ned_n, n_ned) <= 1e-12  # the target is only ever pushed
    assert min(forces) >= 0.0
    assert forces[0] > 10.0 and forces[-1] == 0.0


def test_target_offset_loses_contact():
    w, delta = _slope_world(20.0, 8.2)
    pwm = _pwm(X680, 8.2 / 4.0)
    for _ in range(500):
        w.step((pwm,) * 4, delta)
    assert w.state().contact.in_contact
    n = w.scenario.target.normal_ned()
    w.set_target_offset(tuple(-0.05 * c for c in n))  # 5 cm away from the vehicle
    w.step((pwm,) * 4, delta)
    assert not w.state().contact.in_contact


def test_scenario_target_retreat_moves_the_plane_along_minus_n_and_stops():
    w, delta = _slope_world(20.0, 8.2)
    pwm = _pwm(X680, 8.2 / 4.0)
    scn = dataclasses.replace(
        w.scenario, target_retreat_start_s=0.3, target_retreat_m=0.2, target_retreat_speed_m_s=0.5
    )
    w = World(X680, scn, seed=0)
    n = scn.target.normal_ned()
    p0 = scn.target.point_ned_m
    for _ in range(300):
        w.step((pwm,) * 4, delta)
    assert w.state().contact.in_contact  # before the retreat
    for _ in range(300):  # 0.3 s at 0.5 m/s: 0.15 m of the 0.2 m
        w.step((pwm,) * 4, delta)
    assert not w.state().contact.in_contact
    moved = [w._target_point[i] - p0[i] for i in range(3)]
    assert moved == [0.0, 0.0, 0.0]  # the scenario point itself is not rewritten
    for _ in range(1000):
        w.step((pwm,) * 4, delta)
    # the plane ended 0.2 m away along -n: a point on it is the original point - 0.2 n
    assert w._target.signed_distance(*(p0[i] - 0.2 * n[i] for i in range(3))) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="target_retreat_start_s"):
        WorldScenario(target_retreat_start_s=-1.0)


# ---------------------------------------------------------------- ground and crashes


def test_rests_on_the_ground_and_takes_off():
    w = World(X680, WorldScenario(target=NO_TARGET), seed=0)
    z0 = w.state().pos_ned_m[2]
    assert z0 == pytest.approx(-0.2 + 1.8 * 9.80665 / (4 * 3000.0))
    zs = []
    for _ in range(1000):
        w.step((1000.0,) * 4, 0.0)
        zs.append(w.state().pos_ned_m[2])
    st = w.state()
    assert st.on_ground and not st.crashed
    assert max(abs(z - z0) for z in zs) < 1e-9  # neither sinks nor bounces
    up = _pwm(X680, 6.0)
    for _ in range(1000):
        w.step((up,) * 4, 0.0)
    st = w.state()
    assert not st.on_ground and not st.crashed and st.pos_ned_m[2] < -0.5


def test_gentle_landing_settles():
    scn = WorldScenario(
        target=NO_TARGET, initial_on_ground=False, initial_pos_ned_m=(0, 0, -0.3), initial_vel_ned_m_s=(0, 0, 1.0)
    )
    w = World(X680, scn, seed=0)
    for _ in range(3000):
        w.step((1000.0,) * 4, 0.0)
    st = w.state()
    assert st.on_ground and not st.crashed
    assert abs(st.vel_ned_m_s[2]) < 1e-3
    assert st.pos_ned_m[2] == pytest.approx(-0.2 + 1.8 * 9.80665 / (4 * 3000.0), abs=1e-4)


def test_fall_from_height_is_a_crash_and_freezes():
    scn = WorldScenario(target=NO_TARGET, initial_on_ground=False, initial_pos_ned_m=(0.0, 0.0, -5.0))
    w = World(X680, scn, seed=0)
    for _ in range(2000):
        w.step((1000.0,) * 4, 0.0)
        if w.state().crashed:
            break
    st = w.state()
    assert st.crashed and "touchdown" in st.crash_reason
    frozen = st.pos_ned_m
    for _ in range(100):
        w.step((2000.0,) * 4, 0.0)
    st2 = w.state()
    assert st2.crashed and st2.pos_ned_m == frozen and st2.time_s > st.time_s


def test_tilted_ground_contact_is_a_crash():
    scn = WorldScenario(
        target=NO_TARGET,
        initial_on_ground=False,
        initial_pos_ned_m=(0.0, 0.0, -0.25),
        initial_euler_frd_rad=(math.radians(45.0), 0.0, 0.0),
    )
    w = World(X680, scn, seed=0)
    for _ in range(1000):
        w.step((1000.0,) * 4, 0.0)
    st = w.state()
    assert st.crashed and "tilt" in st.crash_reason


def test_body_hitting_the_target_is_a_crash():
    # level flight towards a wall 2 m north, arm stowed up: the body (not the tip) reaches it
    scn = WorldScenario(
        target=TargetParams(point_ned_m=(2.0, 0.0, -3.0), inclination_deg=90.0, azimuth_deg=0.0),
        initial_on_ground=False,
        initial_pos_ned_m=(0.0, 0.0, -3.0),
        initial_vel_ned_m_s=(3.0, 0.0, 0.0),
        initial_arm_rad=-1.5,
        lock_attitude=True,
    )
    w = World(_no_drag(X680), scn, seed=0)
    for _ in range(1000):
        w.step((1000.0,) * 4, -1.5)
        if w.state().crashed:
            break
    st = w.state()
    assert st.crashed and "target" in st.crash_reason
    assert st.pos_ned_m[0] < 2.0


# ---------------------------------------------------------------- determinism


def _windy(seed):
    scn = WorldScenario(
        target=NO_TARGET,
        wind=WindParams(
            mean_ned_m_s=(1.0, 0.5, 0.0), turbulence_std_m_s=1.0, gust_max_m_s=3.0, gust_interval_mean_s=0.3
        ),
        fan=FanParams(enabled=True, position_ned_m=(0.0, 2.0, -5.0)),
        paper_disturbance=PaperDisturbanceParams(scale=0.01),
        load_cell_fitted=True,
        initial_on_ground=False,
        initial_pos_ned_m=(0.0, 0.0, -5.0),
        initial_motor_pwm_us=_pwm(X680, 4.41),
    )
    w = World(X680, scn, seed=seed)
    pwm = _pwm(X680, 4.41)
    for _ in range(800):
        w.step((pwm,) * 4, 0.3)
    return w.state(), w.attitude_sample(), w.position_sample()


def test_same_seed_identical_different_seed_differs():
    a, b, c = _windy(7), _windy(7), _windy(8)
    assert a == b  # bit-identical, sensors included
    assert a[0].pos_ned_m != c[0].pos_ned_m
    assert a[1].q_wxyz != c[1].q_wxyz


def test_ground_friction_sticks_then_slides_or_tips():
    # low-friction feet (mu 0.3 < foot_x / height = 0.5): beyond mu N it slides before it tips
    slippery = dataclasses.replace(X680, gear=dataclasses.replace(X680.gear, ground_mu=0.3))
    w = World(slippery, WorldScenario(target=NO_TARGET), seed=0)
    weight = w.mass_kg * X680.body.gravity_m_s2
    w.set_disturbance((0.5 * 0.3 * weight, 0.0, 0.0), (0.0, 0.0, 0.0))  # half the Coulomb limit
    for _ in range(1000):
        w.step((1000.0,) * 4, 0.0)
    st = w.state()
    assert st.on_ground and abs(st.pos_ned_m[0]) < 0.005 and abs(st.vel_ned_m_s[0]) < 1e-4  # held by the stick spring
    w.set_disturbance((1.2 * 0.3 * weight, 0.0, 0.0), (0.0, 0.0, 0.0))
    for _ in range(500):
        w.step((1000.0,) * 4, 0.0)
    st = w.state()
    assert not st.crashed and st.vel_ned_m_s[0] > 0.3
    # grippy feet (mu 0.8): the same push at the centre of mass, 0.2 m up, tips it over first
    w = World(X680, WorldScenario(target=NO_TARGET), seed=0)
    w.set_disturbance((1.2 * 0.8 * weight, 0.0, 0.0), (0.0, 0.0, 0.0))
    for _ in range(1000):
        w.step((1000.0,) * 4, 0.0)
    st = w.state()
    assert st.crashed and "tilt" in st.crash_reason


def test_scenario_from_yaml_mapping():
    from companion.control.params import from_mapping

    scn = from_mapping(
        WorldScenario,
        {
            "target": {"point_ned_m": [2.0, 0.0, -1.5], "inclination_deg": 90.0, "mu": 0.4},
            "wind": {"mean_ned_m_s": [1.0, 0.0, 0.0], "turbulence_std_m_s": 0.5},
            "fan": {"enabled": True},
            "load_cell_fitted": True,
        },
    )
    assert scn.target.point_ned_m == (2.0, 0.0, -1.5) and scn.target.normal_ned() == pytest.approx((-1.0, 0.0, 0.0))
    assert scn.wind.mean_ned_m_s == (1.0, 0.0, 0.0) and scn.fan.enabled and scn.load_cell_fitted
    with pytest.raises(ValueError, match=r"target: TargetParams\.mu = -1\.0"):
        from_mapping(WorldScenario, {"target": {"mu": -1.0}})

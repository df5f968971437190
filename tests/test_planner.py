"""Force-formation planner (SPEC section 3) and the contact-force estimate (its inverse)."""

import math

import numpy as np
import pytest

from companion.control.force_estimate import contact_force_from_pitch, contact_force_from_thrust, thrust_vector
from companion.control.model import VehicleParams
from companion.control.planner import ContactSurface, ForcePlanner, ForceProfile, desired_pitch

DEG = math.pi / 180.0
V = VehicleParams()


def planner(incl_deg=30.0, force=10.0, formula="physical", ramp=2.0, hold=2.0, release=0.0):
    return ForcePlanner(V, ContactSurface(incl_deg * DEG), ForceProfile(force, ramp, hold, release), formula)


@pytest.mark.parametrize("incl_deg", [0.0, 5.0, 15.0, 30.0, 45.0, 60.0, 75.0, 89.0, 90.0])
@pytest.mark.parametrize("force", [0.5, 5.0, 10.0, 15.0])
def test_equilibrium_and_inverse_agree(incl_deg, force):
    sp = planner(incl_deg, force).setpoint(3.0)
    assert sp.force_n == force
    t = thrust_vector((sp.roll_ff_rad, sp.pitch_rad, 0.0), sp.thrust_n)
    est = contact_force_from_thrust(t, ContactSurface(incl_deg * DEG).normal, V.mass_kg, V.gravity_m_s2)
    assert est.normal_force_n == pytest.approx(force, abs=1e-9)
    assert est.tangential_magnitude_n == pytest.approx(0.0, abs=1e-9)
    # the planner's thrust vector is the equilibrium's
    np.testing.assert_allclose(t, sp.thrust_vec_n, atol=1e-9)
    if incl_deg > 0.0:
        f = contact_force_from_pitch(sp.pitch_rad, incl_deg * DEG, V.mass_kg, V.gravity_m_s2)
        assert f == pytest.approx(force, abs=1e-9)


@pytest.mark.parametrize("force", [1.0, 10.0, 20.0])
def test_vertical_wall_is_atan_f_over_mg_for_both_formulas(force):
    expected = math.atan(force / V.weight_n)
    for formula in ("physical", "paper"):
        assert planner(90.0, force, formula).setpoint(3.0).pitch_rad == pytest.approx(expected, abs=1e-12)


def test_slope_30_values_and_paper_formula_halves_the_force():
    assert math.degrees(planner().setpoint(3.0).pitch_rad) == pytest.approx(29.1, abs=0.05)
    theta_paper = planner(formula="paper").setpoint(3.0).pitch_rad
    assert math.degrees(theta_paper) == pytest.approx(10.8, abs=0.05)
    assert theta_paper == pytest.approx(desired_pitch(10.0, 30 * DEG, V, "paper"))
    # the paper's Eq. 5 inverts Eq. 6 ...
    assert contact_force_from_pitch(theta_paper, 30 * DEG, 1.8, 9.8, "paper") == pytest.approx(10.0, abs=1e-9)
    # ... but on a real slope that pitch forms about 5 N
    assert contact_force_from_pitch(theta_paper, 30 * DEG, 1.8, 9.8) == pytest.approx(5.05, abs=0.02)


def test_floor_pitch_is_zero_and_force_beyond_weight_is_rejected():
    sp = planner(0.0, 10.0).setpoint(3.0)
    assert sp.pitch_rad == 0.0 and sp.thrust_n == pytest.approx(V.weight_n - 10.0)
    with pytest.raises(ValueError, match="force_n"):
        planner(0.0, 20.0)


@pytest.mark.parametrize("incl_deg", [0.0, 30.0, 60.0, 90.0])
def test_arm_along_minus_n_and_tip_on_target(incl_deg):
    pl = planner(incl_deg)
    n = np.array(pl.surface.normal)
    for t in (0.0, 0.7, 1.5, 3.0):
        sp = pl.setpoint(t)
        a = sp.pitch_rad + sp.arm_joint_rad
        arm_dir = np.array([math.cos(a), 0.0, -math.sin(a)])
        np.testing.assert_allclose(arm_dir, -n, atol=1e-12)
        b = np.array(sp.thrust_vec_n) / sp.thrust_n
        tip = np.array(sp.pos_m) - V.arm_base_offset_m * b + V.arm_length_m * arm_dir
        np.testing.assert_allclose(tip, pl.surface.point_m, atol=1e-12)
        assert sp.arm_joint_rad == pytest.approx(math.pi / 2 - incl_deg * DEG - sp.pitch_rad)


def test_eq7_slope_closed_form():
    sp = planner().setpoint(3.0)
    th, phi = sp.pitch_rad, 30 * DEG
    assert sp.pos_m[0] == pytest.approx(-0.4 * math.sin(phi) + 0.1 * math.sin(th))
    assert sp.pos_m[2] == pytest.approx(0.4 * math.cos(phi) + 0.1 * math.cos(th))


@pytest.mark.parametrize("formula", ["physical", "paper"])
@pytest.mark.parametrize("incl_deg", [10.0, 30.0, 90.0])
def test_derivatives_match_finite_differences(formula, incl_deg):
    pl = planner(incl_deg, formula=formula, release=1.0)
    h = 1e-5
    for t in (0.3, 1.0, 1.7, 4.5):
        a, b, c = pl.setpoint(t - h), pl.setpoint(t), pl.setpoint(t + h)
        assert b.pitch_rate_rad_s == pytest.approx((c.pitch_rad - a.pitch_rad) / (2 * h), rel=1e-5, abs=1e-8)
        assert b.pitch_acc_rad_s2 == pytest.approx(
            (c.pitch_rate_rad_s - a.pitch_rate_rad_s) / (2 * h), rel=1e-4, abs=1e-6
        )
        for i in range(3):
            assert b.vel_m_s[i] == pytest.approx((c.pos_m[i] - a.pos_m[i]) / (2 * h), rel=1e-5, abs=1e-9)
            assert b.acc_m_s2[i] == pytest.approx((c.vel_m_s[i] - a.vel_m_s[i]) / (2 * h), rel=1e-4, abs=1e-7)
        assert b.force_rate_n_s == pytest.approx((c.force_n - a.force_n) / (2 * h), rel=1e-5, abs=1e-7)


def test_profile_is_smooth_ramp_hold_release():
    prof = ForceProfile(10.0, 2.0, 2.0, 1.0)
    assert prof.sample(-1.0) == (0.0, 0.0, 0.0)
    assert prof.sample(0.0) == (0.0, 0.0, 0.0)
    assert prof.sample(1.0)[0] == pytest.approx(5.0)
    f, df, ddf = prof.sample(2.0)
    assert (f, df, ddf) == (10.0, 0.0, 0.0)
    # continuity of value, slope and curvature at the ends of the ramp
    for t_edge in (0.0, 2.0, 4.0, 5.0):
        lo, hi = prof.sample(t_edge - 1e-7), prof.sample(t_edge + 1e-7)
        for a, b in zip(lo, hi, strict=True):
            assert a == pytest.approx(b, abs=1e-4)
    assert prof.sample(4.5)[0] == pytest.approx(5.0)
    assert prof.sample(6.0) == (0.0, 0.0, 0.0)
    peak_rate = max(abs(prof.sample(t)[1]) for t in np.linspace(0, 2, 201))
    assert peak_rate == pytest.approx(10.0 * 15.0 / 8.0 / 2.0, rel=1e-3)  # quintic peak slope 15/8


def test_pitch_inverse_undefined_on_floor_is_nan():
    assert math.isnan(contact_force_from_pitch(0.0, 0.0, 1.8, 9.8))

"""The one contact equilibrium (SPEC section 3) and its three users: the force planner, the mission's geometry and
the flight loop's planned-equilibrium arm and pitch feed-forward agree with it and with the closed forms."""

from __future__ import annotations

import math

import pytest

from companion.control.equilibrium import (
    arm_direction_rad,
    equilibrium,
    paper_normal,
    pitch_rate_per_force_rad_n,
)
from companion.control.model import VehicleParams
from companion.control.planner import ContactSurface, ForcePlanner, ForceProfile, desired_pitch
from companion.mission import Geometry

V = VehicleParams()
W = V.weight_n


def normal(slope_deg: float) -> tuple[float, float, float]:
    return ContactSurface(inclination_rad=math.radians(slope_deg)).normal


@pytest.mark.parametrize("slope_deg", [0.0, 15.0, 30.0, 60.0, 90.0])
@pytest.mark.parametrize("force_n", [0.0, 2.0, 10.0, 15.0])
def test_closed_form_on_a_slope(slope_deg: float, force_n: float) -> None:
    s, c = math.sin(math.radians(slope_deg)), math.cos(math.radians(slope_deg))
    eq = equilibrium(force_n, normal(slope_deg), W)
    # T = m g e3 - f n with n = (-sin, 0, cos): (f sin, 0, m g - f cos)
    assert eq.thrust_vec_n == pytest.approx((force_n * s, 0.0, W - force_n * c), abs=1e-12)
    assert eq.thrust_n == pytest.approx(math.hypot(force_n * s, W - force_n * c), rel=1e-12)
    assert eq.pitch_rad == pytest.approx(math.atan2(force_n * s, W - force_n * c), abs=1e-12)
    assert eq.roll_rad == 0.0
    assert math.hypot(*eq.axis) == pytest.approx(1.0, abs=1e-12)
    # the arm along -n: theta + delta is the direction of -n in the x-z plane
    assert eq.pitch_rad + eq.arm_joint_rad == pytest.approx(math.atan2(c, s), abs=1e-12)
    assert arm_direction_rad(normal(slope_deg)) == pytest.approx(math.atan2(c, s), abs=1e-12)


def test_a_wall_pushed_with_the_weight_tilts_45_degrees_and_a_floor_stays_level() -> None:
    assert equilibrium(W, normal(90.0), W).pitch_rad == pytest.approx(math.pi / 4)
    floor = equilibrium(5.0, normal(0.0), W)
    assert floor.pitch_rad == 0.0 and floor.thrust_n == pytest.approx(W - 5.0)


def test_no_thrust_left_is_level_not_an_error() -> None:
    """The flight loop calls it every cycle: a floor pushed with the whole weight (T = 0) gives the level axis."""
    eq = equilibrium(W, normal(0.0), W)
    assert eq.thrust_n == 0.0 and eq.axis == (0.0, 0.0, 1.0) and eq.pitch_rad == 0.0


def test_a_sideways_normal_rolls() -> None:
    eq = equilibrium(10.0, (0.0, -1.0, 0.0), W)  # a wall to the right (+y), pushed along +y
    assert eq.roll_rad == pytest.approx(-math.atan2(10.0, W), abs=1e-12) and eq.pitch_rad == 0.0


@pytest.mark.parametrize("slope_deg", [0.0, 30.0, 90.0])
def test_pitch_rate_per_force_is_the_derivative(slope_deg: float) -> None:
    n, h = normal(slope_deg), 1e-5
    for f in (0.0, 5.0, 10.0):
        numeric = (equilibrium(f + h, n, W).pitch_rad - equilibrium(f - h, n, W).pitch_rad) / (2 * h)
        assert pitch_rate_per_force_rad_n(f, n, W) == pytest.approx(numeric, rel=1e-6, abs=1e-9)


def test_paper_normal_gives_eq_6() -> None:
    s, c = math.sin(math.radians(30.0)), math.cos(math.radians(30.0))
    paper = equilibrium(10.0, paper_normal(normal(30.0)), W).pitch_rad
    assert paper == pytest.approx(math.atan(10.0 * s / (10.0 * c + W)), abs=1e-12)  # the paper's Eq. 6
    assert desired_pitch(10.0, math.radians(30.0), V, "paper") == pytest.approx(paper, abs=1e-15)


@pytest.mark.parametrize("slope_deg", [0.0, 30.0, 60.0, 90.0])
def test_planner_mission_and_closed_form_agree(slope_deg: float) -> None:
    n = normal(slope_deg)
    surface = ContactSurface(inclination_rad=math.radians(slope_deg))
    planner = ForcePlanner(V, surface, ForceProfile(force_n=10.0, start_s=0.0, ramp_s=5.0, hold_s=5.0))
    geo = Geometry(normal=n, arm_length_m=V.arm_length_m, arm_base_offset_m=V.arm_base_offset_m, weight_n=W)
    for t_s in (0.0, 2.5, 6.0):
        sp = planner.setpoint(t_s)
        eq = equilibrium(sp.force_n, n, W)
        assert sp.pitch_rad == pytest.approx(eq.pitch_rad, abs=1e-15)
        assert sp.thrust_n == pytest.approx(eq.thrust_n, abs=1e-12)
        assert sp.arm_joint_rad == pytest.approx(eq.arm_joint_rad, abs=1e-15)
        assert geo.pitch(sp.force_n) == pytest.approx(eq.pitch_rad, abs=1e-15)
        assert geo.arm_joint_rad(sp.force_n) == pytest.approx(eq.arm_joint_rad, abs=1e-15)
        assert geo.thrust_axis(sp.force_n) == pytest.approx(eq.axis, abs=1e-15)
        assert desired_pitch(sp.force_n, math.radians(slope_deg), V) == pytest.approx(eq.pitch_rad, abs=1e-15)

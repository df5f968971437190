"""Signs of the one mission <-> MAVLink NED/FRD conversion (SPEC section 1)."""

import math

import numpy as np
import pytest

from companion.control import frames as fr

DEG = math.pi / 180.0
RNG = np.random.default_rng(7)


def test_mission_pitch_is_negative_mavlink_pitch():
    roll, pitch, yaw = fr.mission_euler_to_frd((0.0, 29.0 * DEG, 0.0), 0.0)
    assert pitch == pytest.approx(-29.0 * DEG)
    assert roll == 0.0 and yaw == pytest.approx(0.0)


def test_roll_same_sign_and_yaw_is_azimuth_minus_psi():
    chi = 40.0 * DEG
    roll, _, yaw = fr.mission_euler_to_frd((5.0 * DEG, 0.0, 10.0 * DEG), chi)
    assert roll == pytest.approx(5.0 * DEG)
    assert yaw == pytest.approx(30.0 * DEG)


@pytest.mark.parametrize(
    ("chi_deg", "v_m", "ned"),
    [
        (0.0, (1, 0, 0), (1, 0, 0)),  # x towards the target = north
        (0.0, (0, 1, 0), (0, -1, 0)),  # y left = west
        (0.0, (0, 0, 1), (0, 0, -1)),  # z up = -down
        (90.0, (1, 0, 0), (0, 1, 0)),  # target to the east
        (90.0, (0, 1, 0), (1, 0, 0)),  # then left is north
    ],
)
def test_vector_axes(chi_deg, v_m, ned):
    assert fr.mission_to_ned(v_m, chi_deg * DEG) == pytest.approx(ned, abs=1e-12)


def test_vector_round_trip():
    for _ in range(200):
        v = tuple(RNG.normal(size=3))
        chi = RNG.uniform(-math.pi, math.pi)
        assert fr.ned_to_mission(fr.mission_to_ned(v, chi), chi) == pytest.approx(v, abs=1e-12)


def _mat(fn_of_unit):
    return np.array([fn_of_unit(e) for e in np.eye(3)]).T


def test_attitude_conversion_matches_frame_change():
    """R_ned<-frd from the converted Euler angles equals C R_m<-flu D, with C the mission->NED map
    and D = diag(1, -1, -1) (FRD <- FLU). This pins roll, pitch and yaw signs at once."""
    d = np.diag([1.0, -1.0, -1.0])
    for _ in range(200):
        euler_m = (RNG.uniform(-1, 1), RNG.uniform(-1.2, 1.2), RNG.uniform(-3, 3))
        chi = RNG.uniform(-math.pi, math.pi)
        c = _mat(lambda e, chi=chi: fr.mission_to_ned(tuple(e), chi))
        r_m = np.array(fr.rotation_from_euler(euler_m))
        q = fr.mission_attitude_to_frd_quat(euler_m, chi)
        r_ned = np.array(fr.rotation_from_quat(q))
        np.testing.assert_allclose(r_ned, c @ r_m @ d, atol=1e-12)
        back = fr.frd_quat_to_mission_euler(q, chi)
        assert back[0] == pytest.approx(euler_m[0], abs=1e-9)
        assert back[1] == pytest.approx(euler_m[1], abs=1e-9)
        assert fr.wrap_pi(back[2] - euler_m[2]) == pytest.approx(0.0, abs=1e-9)


def test_positive_mission_pitch_tilts_thrust_towards_target():
    euler_m = (0.0, 20.0 * DEG, 0.0)
    r_m = fr.rotation_from_euler(euler_m)
    assert r_m[0][2] > 0.3  # thrust (+z_B) has a +x component
    # on the wire: thrust is -z of FRD; with the target due north it points north
    chi = 0.0
    r_ned = fr.rotation_from_quat(fr.mission_attitude_to_frd_quat(euler_m, chi))
    thrust_ned = (-r_ned[0][2], -r_ned[1][2], -r_ned[2][2])
    assert thrust_ned[0] > 0.3 and thrust_ned[2] < 0.0


def test_quaternion_euler_round_trip_and_unit_norm():
    for _ in range(200):
        e = (RNG.uniform(-3, 3), RNG.uniform(-1.5, 1.5), RNG.uniform(-3, 3))
        q = fr.quat_from_euler(e)
        assert sum(x * x for x in q) == pytest.approx(1.0)
        np.testing.assert_allclose(np.array(fr.rotation_from_quat(q)), np.array(fr.rotation_from_euler(e)), atol=1e-12)
        back = fr.euler_from_quat(q)
        assert back[1] == pytest.approx(e[1], abs=1e-9)
        assert fr.wrap_pi(back[0] - e[0]) == pytest.approx(0.0, abs=1e-9)


def test_rates_round_trip_and_flu_frd():
    for _ in range(100):
        e = (RNG.uniform(-1, 1), RNG.uniform(-1.2, 1.2), RNG.uniform(-3, 3))
        w = tuple(RNG.normal(size=3))
        assert fr.body_rates_from_euler_rates(e, fr.euler_rates_from_body_rates(e, w)) == pytest.approx(w, abs=1e-9)
    assert fr.mission_rates_to_frd((1.0, 2.0, 3.0)) == (1.0, -2.0, -3.0)
    assert fr.frd_rates_to_mission(fr.mission_rates_to_frd((1.0, 2.0, 3.0))) == (1.0, 2.0, 3.0)


def test_wrap_pi():
    assert fr.wrap_pi(3 * math.pi) == pytest.approx(-math.pi)
    assert fr.wrap_pi(-0.5) == pytest.approx(-0.5)

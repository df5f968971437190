"""Invalid parameters are rejected with their name and allowed range."""

import math

import pytest

from companion.control.model import RbfParams, SlidingModeGains, VehicleParams
from companion.control.params import from_mapping
from companion.control.planner import ContactSurface, ForceProfile
from companion.paper.controller import ControllerConfig


@pytest.mark.parametrize("name", ["alpha1", "beta1", "alpha2", "beta2", "singular_band"])
@pytest.mark.parametrize("value", [-1.0, 0.0, math.nan, math.inf])
def test_gain_must_be_positive_finite(name, value):
    with pytest.raises(ValueError, match=name):
        SlidingModeGains(**{name: value})


@pytest.mark.parametrize("name", ["mu1", "nu1", "mu2", "nu2"])
@pytest.mark.parametrize("value", [2, 4, 3.5, -3, 0, "3"])
def test_exponents_must_be_positive_odd_integers(name, value):
    with pytest.raises(ValueError, match=name):
        SlidingModeGains(**{name: value, "nu1": 7, "nu2": 7} if name.startswith("mu") else {name: value})


@pytest.mark.parametrize(("mu", "nu"), [("mu1", "nu1"), ("mu2", "nu2")])
def test_mu_must_be_below_nu(mu, nu):
    with pytest.raises(ValueError, match=f"{mu}.*{nu}"):
        SlidingModeGains(**{mu: 5, nu: 3})
    with pytest.raises(ValueError, match=mu):
        SlidingModeGains(**{mu: 5, nu: 5})


@pytest.mark.parametrize("name", ["mass_kg", "gravity_m_s2", "ixx_kg_m2", "iyy_kg_m2", "izz_kg_m2", "arm_length_m"])
@pytest.mark.parametrize("value", [0.0, -1.8, math.nan])
def test_vehicle_values_must_be_positive(name, value):
    with pytest.raises(ValueError, match=name) as err:
        VehicleParams(**{name: value})
    assert "allowed" in str(err.value)


def test_message_names_value_and_range():
    with pytest.raises(ValueError) as err:
        VehicleParams(mass_kg=-2.0)
    msg = str(err.value)
    assert "VehicleParams.mass_kg" in msg and "-2.0" in msg and "(0, inf)" in msg and "kg" in msg


def test_rbf_params():
    with pytest.raises(ValueError, match="width_b"):
        RbfParams(width_b=0.0)
    with pytest.raises(ValueError, match="learning_rate_xi"):
        RbfParams(learning_rate_xi=-0.1)
    with pytest.raises(ValueError, match="centers"):
        RbfParams(centers=())
    with pytest.raises(ValueError, match="centers"):
        RbfParams(centers=(0.0, math.nan))
    with pytest.raises(ValueError, match="paper_exact"):
        RbfParams(paper_exact="yes")  # type: ignore[arg-type]


def test_planner_inputs():
    with pytest.raises(ValueError, match="force_n"):
        ForceProfile(force_n=-1.0)
    with pytest.raises(ValueError, match="ramp_s"):
        ForceProfile(ramp_s=0.0)
    with pytest.raises(ValueError, match="inclination_rad"):
        ContactSurface(inclination_rad=2.0)
    with pytest.raises(ValueError, match="method"):
        ControllerConfig(method="pid")  # type: ignore[arg-type]


def test_from_mapping_rejects_unknown_keys_and_bad_values():
    assert from_mapping(VehicleParams, {"mass_kg": 2.0}).mass_kg == 2.0
    with pytest.raises(ValueError, match=r"unknown key.*mass"):
        from_mapping(VehicleParams, {"mass": 2.0})
    with pytest.raises(ValueError, match="mass_kg"):
        from_mapping(VehicleParams, {"mass_kg": "heavy"})
    with pytest.raises(ValueError, match="mapping"):
        from_mapping(VehicleParams, [1, 2])  # type: ignore[arg-type]

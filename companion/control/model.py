"""Typed parameters of the vehicle model and of the controller (SPEC sections 2 and 4)."""

from __future__ import annotations

import dataclasses
import math

from companion.control.params import param, validate


@dataclasses.dataclass(frozen=True, slots=True)
class VehicleParams:
    """Rigid-body model of the UAM as the controller sees it (paper Eq. 3, Table 1 defaults)."""

    mass_kg: float = param(1.8, unit="kg", min=0.0, min_exclusive=True, doc="total mass, arm included")
    gravity_m_s2: float = param(9.8, unit="m/s^2", min=0.0, min_exclusive=True, doc="gravity")
    ixx_kg_m2: float = param(1.24, unit="kg m^2", min=0.0, min_exclusive=True, doc="inertia about x_B")
    iyy_kg_m2: float = param(1.24, unit="kg m^2", min=0.0, min_exclusive=True, doc="inertia about y_B")
    izz_kg_m2: float = param(2.48, unit="kg m^2", min=0.0, min_exclusive=True, doc="inertia about z_B")
    arm_length_m: float = param(0.4, unit="m", min=0.0, min_exclusive=True, doc="joint to tip, l")
    arm_base_offset_m: float = param(0.1, unit="m", min=0.0, doc="joint below the centre along -z_B, d")
    rotor_arm_m: float = param(
        1.0,
        unit="m",
        min=0.0,
        min_exclusive=True,
        doc="r in Eq. 3: roll/pitch torque = r * u2, r * u3 (the paper gives no value; 1 reproduces it)",
    )
    thrust_max_n: float = param(
        math.inf,
        unit="N",
        min=0.0,
        min_exclusive=True,
        allow_inf=True,
        doc="largest total thrust u1; inf = no limit (the paper's simulation)",
    )
    torque_max_nm: float = param(
        math.inf,
        unit="N m",
        min=0.0,
        min_exclusive=True,
        allow_inf=True,
        doc="largest |torque| per body axis; inf = no limit",
    )

    def __post_init__(self) -> None:
        validate(self)

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2


@dataclasses.dataclass(frozen=True, slots=True)
class SlidingModeGains:
    """Gains of one NGFTSMC channel (Eqs. 9 and 14), named as in the paper.

    Sliding surface s = e' + alpha1 e + beta1 |e|^(mu1/nu1) sgn(e); reaching law
    alpha2 s + beta2 |s|^(mu2/nu2) sgn(s). `singular_band` bounds the singular term of s'
    (see `companion.control.sliding_mode`), in the unit of the error (m or rad).
    """

    alpha1: float = param(200.0, unit="1/s", min=0.0, min_exclusive=True, doc="linear surface gain")
    beta1: float = param(10.0, unit="-", min=0.0, min_exclusive=True, doc="terminal surface gain")
    mu1: int = param(3, unit="-", odd_integer=True, doc="surface exponent numerator")
    nu1: int = param(5, unit="-", odd_integer=True, doc="surface exponent denominator")
    alpha2: float = param(800.0, unit="1/s", min=0.0, min_exclusive=True, doc="linear reaching gain")
    beta2: float = param(100.0, unit="-", min=0.0, min_exclusive=True, doc="terminal reaching gain")
    mu2: int = param(3, unit="-", odd_integer=True, doc="reaching exponent numerator")
    nu2: int = param(5, unit="-", odd_integer=True, doc="reaching exponent denominator")
    singular_band: float = param(
        1e-3,
        unit="m or rad",
        min=0.0,
        min_exclusive=True,
        doc="|e| is floored at this value inside |e|^(mu1/nu1 - 1) e' so the term stays finite",
    )

    def __post_init__(self) -> None:
        validate(self)
        for mu_name, nu_name in (("mu1", "nu1"), ("mu2", "nu2")):
            mu, nu = getattr(self, mu_name), getattr(self, nu_name)
            if mu >= nu:
                raise ValueError(
                    f"SlidingModeGains.{mu_name} = {mu} must be less than {nu_name} = {nu} "
                    f"(the exponent {mu_name}/{nu_name} must lie in (0, 1))"
                )


# Table 2 of the paper.
PAPER_POSITION_GAINS = SlidingModeGains()
PAPER_ATTITUDE_GAINS = SlidingModeGains(alpha1=1000.0, beta1=60.0, alpha2=400.0, beta2=100.0)


@dataclasses.dataclass(frozen=True, slots=True)
class RbfParams:
    """Adaptive RBF network estimating a channel's equivalent control (Eqs. 18-24, Table 2).

    Inputs X = (e, e'); centre j is (c_j, c_j); h_j = exp(-|X - c_j|^2 / (2 b^2)).
    With `paper_exact` the two safeguards the paper lacks (weight projection onto a ball of
    radius `weight_bound` and frozen adaptation while the actuator saturates) are off.
    """

    centers: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)
    width_b: float = param(10.0, unit="same as e", min=0.0, min_exclusive=True, doc="Gaussian width b")
    learning_rate_xi: float = param(0.1, unit="-", min=0.0, min_exclusive=True, doc="adaptation gain xi")
    weight_bound: float = param(
        1000.0,
        unit="unit of u",
        min=0.0,
        min_exclusive=True,
        allow_inf=True,
        doc="radius of the ball the weight vector is projected onto",
    )
    paper_exact: bool = False

    def __post_init__(self) -> None:
        validate(self)
        if len(self.centers) == 0:
            raise ValueError("RbfParams.centers must hold at least one centre")
        for c in self.centers:
            if isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c):
                raise ValueError(f"RbfParams.centers holds {c!r}; every centre must be a finite number")
        if not isinstance(self.paper_exact, bool):
            raise ValueError(f"RbfParams.paper_exact = {self.paper_exact!r} must be true or false")

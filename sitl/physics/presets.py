"""Vehicle presets: every physical constant of the simulated UAM, loaded from YAML and validated.

A preset file has one section per dataclass below (`body`, `rotors`, `arm`, `aero`, `gear`,
`sensors`) plus `name` and `physics_step_s`. Keys carry their unit in the name. A preset file must
list every key (a vehicle's constants are never silently defaulted); unknown keys, bad values and
missing keys raise `ValueError` naming the key. Built-in presets live in `sitl/presets/`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from companion.control.params import from_mapping, param, validate
from sitl.physics.types import Vec3

PRESET_DIR = Path(__file__).resolve().parents[1] / "presets"
BUILTIN_PRESETS = ("paper", "x680")


def as_vec3(owner: str, name: str, value: Any) -> Vec3:
    """A 3-vector of finite floats from a tuple or a YAML list; ValueError naming the field otherwise."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 3:
        raise ValueError(f"{owner}.{name} = {value!r} is not a 3-vector")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise ValueError(f"{owner}.{name} = {value!r} has a non-finite or non-numeric element")
        out.append(float(v))
    return (out[0], out[1], out[2])


def check_bool(owner: str, name: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"{owner}.{name} = {value!r} is not a boolean (true/false)")


_POS = {"min": 0.0, "min_exclusive": True}


@dataclasses.dataclass(frozen=True, slots=True)
class BodyParams:
    """Rigid body: total mass (arm included) and the principal inertias about the centre of mass (FRD)."""

    mass_kg: float = param(1.8, unit="kg", doc="total mass, arm included", **_POS)
    ixx_kg_m2: float = param(0.03, unit="kg m^2", doc="inertia about x_B", **_POS)
    iyy_kg_m2: float = param(0.03, unit="kg m^2", doc="inertia about y_B", **_POS)
    izz_kg_m2: float = param(0.05, unit="kg m^2", doc="inertia about z_B", **_POS)
    gravity_m_s2: float = param(9.80665, unit="m/s^2", min=0.0, doc="gravity, +down")

    def __post_init__(self) -> None:
        validate(self)


@dataclasses.dataclass(frozen=True, slots=True)
class RotorParams:
    """Four rotors, quad X, ArduPilot order; static thrust curve as ArduPilot's MOT_THST_EXPO model."""

    motor_arm_m: float = param(0.34, unit="m", doc="centre of mass to rotor axis", **_POS)
    motor_thrust_max_n: float = param(12.0, unit="N", doc="static thrust of one rotor at full PWM", **_POS)
    motor_time_constant_s: float = param(0.03, unit="s", doc="first-order lag of the thrust", **_POS)
    motor_spin_min: float = param(0.15, unit="-", min=0.0, max=0.5, doc="MOT_SPIN_MIN: actuator fraction, 0 thrust")
    motor_spin_max: float = param(0.95, unit="-", min=0.5, max=1.0, doc="MOT_SPIN_MAX: actuator fraction, full")
    motor_thrust_expo: float = param(0.65, unit="-", min=0.0, max=1.0, doc="MOT_THST_EXPO: curvature of thrust")
    motor_yaw_torque_per_thrust_m: float = param(
        0.016, unit="N m / N", min=0.0, doc="rotor drag torque per newton of thrust (yaw reaction)"
    )

    def __post_init__(self) -> None:
        validate(self)
        if self.motor_spin_max <= self.motor_spin_min:
            raise ValueError(
                f"RotorParams.motor_spin_max = {self.motor_spin_max!r} must exceed "
                f"motor_spin_min = {self.motor_spin_min!r}"
            )


@dataclasses.dataclass(frozen=True, slots=True)
class ArmParams:
    """One-joint arm about y_B (SPEC section 3) and its servo."""

    arm_length_m: float = param(0.4, unit="m", doc="joint to tip, l", **_POS)
    arm_base_offset_m: float = param(0.1, unit="m", min=0.0, doc="joint below the centre (along +z_B FRD), d")
    arm_mass_kg: float = param(0.1, unit="kg", min=0.0, doc="arm mass (only its inertia is used)")
    arm_inertia_about_joint_kg_m2: float = param(
        0.0053, unit="kg m^2", min=0.0, doc="arm inertia about the joint axis, for the reaction torque"
    )
    servo_rate_limit_rad_s: float = param(6.0, unit="rad/s", doc="largest joint rate", **_POS)
    servo_time_constant_s: float = param(0.03, unit="s", doc="first-order lag of the joint angle", **_POS)
    joint_min_rad: float = param(-1.5708, unit="rad", min=-math.pi, max=math.pi, doc="lower joint limit")
    joint_max_rad: float = param(2.3562, unit="rad", min=-math.pi, max=math.pi, doc="upper joint limit")

    def __post_init__(self) -> None:
        validate(self)
        if self.joint_max_rad <= self.joint_min_rad:
            raise ValueError(
                f"ArmParams.joint_max_rad = {self.joint_max_rad!r} must exceed joint_min_rad = {self.joint_min_rad!r}"
            )


@dataclasses.dataclass(frozen=True, slots=True)
class AeroParams:
    """Quadratic drag on the air-relative velocity, per body axis: F_i = -rho/2 Cd_i A_i |v_i| v_i."""

    air_density_kg_m3: float = param(1.225, unit="kg/m^3", min=0.0, doc="air density")
    drag_area_x_m2: float = param(0.04, unit="m^2", min=0.0, doc="area seen along x_B")
    drag_area_y_m2: float = param(0.04, unit="m^2", min=0.0, doc="area seen along y_B")
    drag_area_z_m2: float = param(0.12, unit="m^2", min=0.0, doc="area seen along z_B")
    drag_cd_x: float = param(1.0, unit="-", min=0.0, doc="drag coefficient along x_B")
    drag_cd_y: float = param(1.0, unit="-", min=0.0, doc="drag coefficient along y_B")
    drag_cd_z: float = param(1.2, unit="-", min=0.0, doc="drag coefficient along z_B")

    def __post_init__(self) -> None:
        validate(self)


@dataclasses.dataclass(frozen=True, slots=True)
class GearParams:
    """Landing gear (four feet at (+-x, +-y, +h) FRD), ground contact and crash limits."""

    gear_foot_x_m: float = param(0.10, unit="m", doc="feet at +-this along x_B", **_POS)
    gear_foot_y_m: float = param(0.12, unit="m", doc="feet at +-this along y_B", **_POS)
    gear_height_m: float = param(0.20, unit="m", doc="feet this far below the centre of mass", **_POS)
    ground_stiffness_n_m: float = param(3000.0, unit="N/m", doc="normal stiffness per foot", **_POS)
    ground_damping_n_s_m: float = param(60.0, unit="N s/m", min=0.0, doc="normal damping per foot")
    ground_tangential_stiffness_n_m: float = param(3000.0, unit="N/m", doc="stick spring per foot", **_POS)
    ground_tangential_damping_n_s_m: float = param(60.0, unit="N s/m", min=0.0, doc="stick damping per foot")
    ground_mu: float = param(0.8, unit="-", min=0.0, doc="Coulomb friction coefficient, feet on ground")
    crash_touchdown_speed_m_s: float = param(3.0, unit="m/s", doc="touchdown faster than this is a crash", **_POS)
    crash_tilt_deg: float = param(30.0, unit="deg", min=0.0, max=180.0, doc="tilt on the ground beyond this")
    body_crash_radius_m: float = param(
        0.15, unit="m", doc="centre of mass closer than this to the target plane is a crash", **_POS
    )

    def __post_init__(self) -> None:
        validate(self)


@dataclasses.dataclass(frozen=True, slots=True)
class SensorParams:
    """What the flight controller sees: rates, delays and noise (1-sigma)."""

    attitude_rate_hz: float = param(400.0, unit="Hz", doc="attitude/gyro sample rate", **_POS)
    attitude_delay_s: float = param(0.002, unit="s", min=0.0, doc="attitude sample latency")
    attitude_noise_rad: float = param(0.002, unit="rad", min=0.0, doc="attitude error per axis, 1 sigma")
    gyro_noise_rad_s: float = param(0.005, unit="rad/s", min=0.0, doc="rate noise per axis, 1 sigma")
    position_rate_hz: float = param(100.0, unit="Hz", doc="motion-capture sample rate", **_POS)
    position_delay_s: float = param(0.01, unit="s", min=0.0, doc="motion-capture latency")
    position_noise_m: float = param(0.001, unit="m", min=0.0, doc="position noise per axis, 1 sigma")
    velocity_noise_m_s: float = param(0.005, unit="m/s", min=0.0, doc="velocity noise per axis, 1 sigma")
    load_cell_rate_hz: float = param(80.0, unit="Hz", doc="load-cell sample rate", **_POS)
    load_cell_delay_s: float = param(0.0125, unit="s", min=0.0, doc="load-cell latency (conversion time)")
    load_cell_noise_n: float = param(0.05, unit="N", min=0.0, doc="load-cell noise, 1 sigma")
    load_cell_bias_n: float = param(0.1, unit="N", doc="load-cell constant bias")

    def __post_init__(self) -> None:
        validate(self)


@dataclasses.dataclass(frozen=True, slots=True)
class Preset:
    """A whole simulated vehicle."""

    name: str = "x680"
    physics_step_s: float = param(0.001, unit="s", min=1e-5, max=0.01, doc="fixed RK4 step")
    body: BodyParams = dataclasses.field(default_factory=BodyParams)
    rotors: RotorParams = dataclasses.field(default_factory=RotorParams)
    arm: ArmParams = dataclasses.field(default_factory=ArmParams)
    aero: AeroParams = dataclasses.field(default_factory=AeroParams)
    gear: GearParams = dataclasses.field(default_factory=GearParams)
    sensors: SensorParams = dataclasses.field(default_factory=SensorParams)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Preset.name = {self.name!r} is not a non-empty string")
        validate(self)


def _require_complete(cls: type, mapping: Mapping[str, Any], where: str) -> None:
    """Every field of `cls` (recursively) must be present: a preset states all its constants."""
    for f in dataclasses.fields(cls):
        path = f"{where}.{f.name}" if where else f.name
        if f.name not in mapping:
            raise ValueError(f"preset: missing key {path}")
        value = mapping[f.name]
        if isinstance(f.default_factory, type) and dataclasses.is_dataclass(f.default_factory):
            if not isinstance(value, Mapping):
                raise ValueError(f"preset: {path} must be a mapping, got {type(value).__name__}")
            _require_complete(f.default_factory, value, path)


def preset_from_mapping(mapping: Mapping[str, Any]) -> Preset:
    """Build a Preset from parsed YAML; every key must be present, unknown keys and bad values rejected."""
    if not isinstance(mapping, Mapping):
        raise ValueError(f"preset: expected a mapping at the top level, got {type(mapping).__name__}")
    # from_mapping first so an unknown key is reported as such rather than as a missing one
    preset = from_mapping(Preset, mapping)
    _require_complete(Preset, mapping, "")
    return preset


def load_preset(name_or_path: str | Path) -> Preset:
    """Load a built-in preset ("paper", "x680") or a YAML file by path.

    Raises FileNotFoundError for a missing file and ValueError for a bad or incomplete one.
    """
    if isinstance(name_or_path, str) and name_or_path in BUILTIN_PRESETS:
        path = PRESET_DIR / f"{name_or_path}.yaml"
    else:
        path = Path(name_or_path)
    if not path.is_file():
        raise FileNotFoundError(
            f"vehicle preset {str(name_or_path)!r}: no such file {path}; built-in presets: {', '.join(BUILTIN_PRESETS)}"
        )
    with path.open("r", encoding="utf-8") as fh:
        data = yaml.safe_load(fh)
    try:
        return preset_from_mapping(data)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None

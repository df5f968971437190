"""`uam fly` configuration: one YAML file, validated at start (before anything is sent to the vehicle).

Every section maps onto a parameter dataclass declared once, with units and ranges, next to the code that uses
it; an unknown key or a bad value raises `ConfigError` naming the key path, the value and the allowed range.
`deploy/companion.yaml` is the annotated example.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from companion.control.flight import FLIGHT_POSITION_GAINS, FLIGHT_RBF, FlightControlParams
from companion.control.frames import Vec3, mission_to_ned
from companion.control.model import RbfParams, SlidingModeGains
from companion.control.params import from_mapping, param, validate
from companion.control.thrust_model import HoverCalibrationParams, ThrustModel, ThrustModelParams
from companion.feasibility import FlightEnvelope, violations
from companion.log.writer import LogParams
from companion.mavlink.link import LinkConfig
from companion.mission import Geometry, MissionParams
from companion.safety import SafetyLimits
from companion.servo import ServoConfig
from companion.yamlfile import load_yaml_config

FLAVORS = ("auto", "ardupilot", "px4")
CONTROL_METHODS = ("rbfnn", "ngftsmc")
TRIGGERS = ("attitude", "fixed")


class ConfigError(ValueError):
    """A configuration file that cannot be flown; the message names the key."""


def _vec3(owner: str, name: str, value: Any) -> Vec3:
    if (
        not isinstance(value, (list, tuple))
        or len(value) != 3
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    ):
        raise ValueError(f"{owner}.{name} = {value!r} must be three finite numbers")
    return (float(value[0]), float(value[1]), float(value[2]))


@dataclasses.dataclass(frozen=True, slots=True)
class TargetConfig:
    """The target surface in the autopilot's local NED frame: a plane through `point_ned_m`, inclined from the
    horizontal (0 = floor, 90 = wall) and rising towards `azimuth_deg` (clockwise from north). The mission frame
    (SPEC section 1) has its origin at the point and its x axis along the azimuth."""

    point_ned_m: Vec3 = (3.0, 0.0, -1.0)
    inclination_deg: float = param(30.0, unit="deg", min=0.0, max=90.0, doc="0 = floor below, 90 = wall ahead")
    azimuth_deg: float = param(0.0, unit="deg", min=-360.0, max=360.0, doc="mission x axis, clockwise from north")

    def __post_init__(self) -> None:
        object.__setattr__(self, "point_ned_m", _vec3("target", "point_ned_m", self.point_ned_m))
        validate(self, "target")

    @property
    def azimuth_rad(self) -> float:
        return math.radians(self.azimuth_deg)

    @property
    def normal_m(self) -> Vec3:
        """Outward unit normal in the mission frame (SPEC section 3)."""
        phi = math.radians(self.inclination_deg)
        return (-math.sin(phi), 0.0, math.cos(phi))

    @property
    def normal_ned(self) -> Vec3:
        return mission_to_ned(self.normal_m, self.azimuth_rad)


@dataclasses.dataclass(frozen=True, slots=True)
class VehicleConfig:
    """What the companion knows of the vehicle (weighed and measured, not estimated)."""

    mass_kg: float = param(1.8, unit="kg", min=0.05, max=50.0, doc="all-up mass, arm included (weigh it)")
    gravity_m_s2: float = param(9.80665, unit="m/s^2", min=9.7, max=9.9, doc="local gravity")
    arm_length_m: float = param(0.4, unit="m", min=0.01, max=3.0, doc="joint to tip, l")
    arm_base_offset_m: float = param(0.1, unit="m", min=0.0, max=1.0, doc="joint below the centre along -z_B, d")
    thrust_max_n: float = param(48.0, unit="N", min=0.1, max=2000.0, doc="total thrust at full throttle")
    motor_time_constant_s: float = param(
        0.03, unit="s", min=0.0, max=0.5, doc="first-order lag of thrust behind the command (force estimate)"
    )

    def __post_init__(self) -> None:
        validate(self, "vehicle")

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2


@dataclasses.dataclass(frozen=True, slots=True)
class AutopilotConfig:
    flavor: str = "auto"  # auto (from HEARTBEAT) | ardupilot | px4
    attitude_rate_hz: float = param(
        100.0, unit="Hz", min=10.0, max=400.0, doc="ATTITUDE stream rate asked for (the loop runs on each sample)"
    )
    position_rate_hz: float = param(50.0, unit="Hz", min=5.0, max=200.0, doc="LOCAL_POSITION_NED stream rate")
    status_rate_hz: float = param(2.0, unit="Hz", min=0.5, max=50.0, doc="SYS_STATUS, SERVO_OUTPUT_RAW rate")
    attitude_target_rate_hz: float = param(
        10.0,
        unit="Hz",
        min=4.0,
        max=100.0,
        doc="ATTITUDE_TARGET rate: the autopilot's throttle, and each setpoint's thrust echoed (the loop's round "
        "trip, safety.loop_delay_max_s; at least 4 Hz, so that a round trip is measured within 1 s)",
    )
    link_timeout_s: float = param(
        0.0,
        unit="s",
        min=0.0,
        max=86400.0,
        doc="give up (exit 5) without a first HEARTBEAT by then; 0 = wait for ever (a flight controller powered "
        "after the Pi is no failure)",
    )

    def __post_init__(self) -> None:
        if self.flavor not in FLAVORS:
            raise ValueError(f"autopilot.flavor = {self.flavor!r}; allowed: {', '.join(FLAVORS)}")
        validate(self, "autopilot")


@dataclasses.dataclass(frozen=True, slots=True)
class ControlConfig:
    method: str = "rbfnn"  # rbfnn (NGFTSMC + adaptive RBF equivalent control) | ngftsmc (model-based)
    rate_hz: float = param(100.0, unit="Hz", min=50.0, max=250.0, doc="control rate (= ATTITUDE rate, or fixed)")
    trigger: str = "attitude"  # attitude: one cycle per ATTITUDE sample (or at the deadline) | fixed: a timer
    deadline_periods: float = param(
        2.0,
        unit="periods",
        min=1.2,
        max=100.0,
        doc="trigger attitude: no sample this long (wall time) -> run the cycle anyway, on stale data",
    )
    tilt_max_deg: float = param(40.0, unit="deg", min=5.0, max=70.0, doc="largest commanded tilt of the thrust")
    attitude_time_constant_s: float = param(
        0.16,
        unit="s",
        min=0.02,
        max=1.0,
        doc="the autopilot's attitude loop as a first-order lag (ArduPilot ATC_INPUT_TC 0.15 s, PX4 1 / MC_PITCH_P "
        "= 0.15 s): bounds the force rate a mission may ask (companion/feasibility.py)",
    )
    force_trim_gain_1_s: float = param(
        4.0, unit="1/s", min=0.0, max=20.0, doc="integral gain of the force trim on the measured force error"
    )
    force_trim_max_n: float = param(4.0, unit="N", min=0.0, max=50.0, doc="largest |force trim|")
    contact_error_gain: float = param(
        1.3, unit="-", min=0.1, max=5.0, doc="in contact, the tangent position error and rate are scaled by this"
    )
    contact_lateral_gain: float = param(
        1.3, unit="-", min=0.1, max=5.0, doc="in contact, the sideways (mission y) error gets this much more still"
    )
    position_gains: SlidingModeGains = FLIGHT_POSITION_GAINS
    rbf: RbfParams = FLIGHT_RBF
    attitude_feedforward: bool = False  # send the planned pitch rate as SET_ATTITUDE_TARGET body-rate feed-forward
    overruns_warn: bool = True

    def __post_init__(self) -> None:
        if self.method not in CONTROL_METHODS:
            raise ValueError(f"control.method = {self.method!r}; allowed: {', '.join(CONTROL_METHODS)}")
        if self.trigger not in TRIGGERS:
            raise ValueError(f"control.trigger = {self.trigger!r}; allowed: {', '.join(TRIGGERS)}")
        for name in ("attitude_feedforward", "overruns_warn"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"control.{name} = {getattr(self, name)!r} must be true or false")
        validate(self, "control")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclasses.dataclass(frozen=True, slots=True)
class LoadCellConfig:
    """A tip load cell reported over MAVLink (NAMED_VALUE_FLOAT from its own component)."""

    enabled: bool = False
    component: int = param(158, unit="-", min=1, max=255, doc="component id of the load-cell board")
    name: str = "TIPF"  # NAMED_VALUE_FLOAT name of the axial tip force (N, positive = pushing)
    max_age_s: float = param(0.1, unit="s", min=0.005, max=5.0, doc="older readings are not used")
    fusion_time_constant_s: float = param(
        1.5,
        unit="s",
        min=0.05,
        max=60.0,
        doc="the load cell corrects the thrust-and-attitude estimate's bias over this time (complementary filter)",
    )
    tare_s: float = param(
        1.0, unit="s", min=0.0, max=30.0, doc="readings averaged off contact (at standoff) to tare the cell; 0 = off"
    )

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"load_cell.enabled = {self.enabled!r} must be true or false")
        if not isinstance(self.name, str) or not 0 < len(self.name) <= 10:
            raise ValueError(f"load_cell.name = {self.name!r} must be a NAMED_VALUE_FLOAT name (1-10 characters)")
        validate(self, "load_cell")


@dataclasses.dataclass(frozen=True, slots=True)
class LogConfig:
    dir: str = "runs"  # flight logs go to DIR/<UTC timestamp>/flight.mcap unless --log names a file
    writer: LogParams = dataclasses.field(default_factory=LogParams)

    def __post_init__(self) -> None:
        if not isinstance(self.dir, str) or not self.dir:
            raise ValueError(f"log.dir = {self.dir!r} must be a directory path")


@dataclasses.dataclass(frozen=True, slots=True)
class CompanionConfig:
    link: LinkConfig
    autopilot: AutopilotConfig = dataclasses.field(default_factory=AutopilotConfig)
    vehicle: VehicleConfig = dataclasses.field(default_factory=VehicleConfig)
    target: TargetConfig = dataclasses.field(default_factory=TargetConfig)
    control: ControlConfig = dataclasses.field(default_factory=ControlConfig)
    thrust_model: ThrustModelParams = dataclasses.field(default_factory=ThrustModelParams)
    hover_calibration: HoverCalibrationParams = dataclasses.field(default_factory=HoverCalibrationParams)
    mission: MissionParams = dataclasses.field(default_factory=MissionParams)
    servo: ServoConfig = dataclasses.field(default_factory=ServoConfig)
    load_cell: LoadCellConfig = dataclasses.field(default_factory=LoadCellConfig)
    safety: SafetyLimits = dataclasses.field(default_factory=SafetyLimits)
    log: LogConfig = dataclasses.field(default_factory=LogConfig)

    def flight_params(self) -> FlightControlParams:
        """The loop's parameters with the vehicle section's mass, arm and thrust limit (one source of truth)."""
        v, c = self.vehicle, self.control
        return FlightControlParams(
            mass_kg=v.mass_kg,
            gravity_m_s2=v.gravity_m_s2,
            arm_length_m=v.arm_length_m,
            arm_base_offset_m=v.arm_base_offset_m,
            thrust_max_n=v.thrust_max_n,
            tilt_max_deg=c.tilt_max_deg,
            force_trim_gain_1_s=c.force_trim_gain_1_s,
            force_trim_max_n=c.force_trim_max_n,
            contact_error_gain=c.contact_error_gain,
            contact_lateral_gain=c.contact_lateral_gain,
        )


_SECTIONS: dict[str, type] = {f.name: f.type for f in dataclasses.fields(CompanionConfig)}  # type: ignore[misc]


def config_from_mapping(raw: Any) -> CompanionConfig:
    """Build and validate the whole configuration; raises ConfigError naming the offending key."""
    if not isinstance(raw, Mapping):
        raise ConfigError("the companion config must be a YAML mapping at its top level")
    import typing

    hints = typing.get_type_hints(CompanionConfig)
    unknown = sorted(set(raw) - set(hints))
    if unknown:
        raise ConfigError(f"unknown key(s) {', '.join(map(str, unknown))}; known keys: {', '.join(sorted(hints))}")
    if "link" not in raw:
        raise ConfigError("link: missing (at least link.endpoint, e.g. '/dev/serial0,921600' or 'udpout:HOST:PORT')")
    kwargs: dict[str, Any] = {}
    for key, value in raw.items():
        if value is None:
            continue
        try:
            kwargs[key] = from_mapping(hints[key], value, key)
        except TypeError as exc:  # a required field missing (e.g. link.endpoint)
            raise ConfigError(f"{key}: {exc}") from None
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    try:
        config = CompanionConfig(**kwargs)
        config.flight_params()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    _cross_check(config)
    return config


def flight_envelope(c: CompanionConfig) -> FlightEnvelope:
    """The limits a mission must fit in (companion/feasibility.py), from the config's sections."""
    model = ThrustModel.for_mass(c.thrust_model, c.vehicle.mass_kg)
    s = c.servo
    return FlightEnvelope(
        tilt_command_max_deg=c.control.tilt_max_deg,
        tilt_abort_deg=c.safety.tilt_max_deg,
        thrust_low_n=model.thrust_n(c.thrust_model.throttle_min),
        thrust_high_n=min(c.vehicle.thrust_max_n, model.thrust_n(c.thrust_model.throttle_max)),
        collective_min_weight_fraction=1.0 / c.flight_params().contact_lateral_filter_full,
        attitude_time_constant_s=c.control.attitude_time_constant_s,
        joint_min_rad=min(s.angle_min_rad, s.angle_max_rad),
        joint_max_rad=max(s.angle_min_rad, s.angle_max_rad),
    )


def _cross_check(c: CompanionConfig) -> None:
    """Checks that involve two sections; the mission must be one the loop can fly (companion/feasibility.py)."""
    geometry = Geometry(c.target.normal_m, c.vehicle.arm_length_m, c.vehicle.arm_base_offset_m, c.vehicle.weight_n)
    problems = violations(geometry, c.mission, flight_envelope(c))
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise ConfigError(problems[0] + more)
    if c.mission.calibrate_timeout_s < c.hover_calibration.window_s:
        raise ConfigError(
            f"mission.calibrate_timeout_s = {c.mission.calibrate_timeout_s:g} s is shorter than the steady hover "
            f"hover_calibration.window_s = {c.hover_calibration.window_s:g} s it waits for: it could never calibrate"
        )
    if c.mission.force_n >= c.safety.force_max_n:
        raise ConfigError(
            f"mission.force_n = {c.mission.force_n:g} N must be below safety.force_max_n = {c.safety.force_max_n:g} N"
        )
    if c.autopilot.attitude_rate_hz < c.control.rate_hz and c.control.trigger == "attitude":
        raise ConfigError(
            f"autopilot.attitude_rate_hz = {c.autopilot.attitude_rate_hz:g} is below control.rate_hz = "
            f"{c.control.rate_hz:g}: with trigger 'attitude' the loop runs on each ATTITUDE sample"
        )


def load_config(path: Path) -> tuple[CompanionConfig, str]:
    """(config, YAML text) from a file; raises ConfigError with the file name."""
    return load_yaml_config(path, config_from_mapping, ConfigError)

"""Boundary types between the SITL's physics and its flight-controller emulation.

World frame: local NED, origin at home on the ground (down = 0 is the ground plane).
Body frame: FRD. Quaternions are (w, x, y, z), body FRD -> NED, as MAVLink's ATTITUDE_QUATERNION.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, TypeVar

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

_C = TypeVar("_C")


def slot_constructor(cls: type[_C]) -> Callable[..., _C]:
    """A function building `cls` (a frozen, slotted dataclass without defaults or __post_init__) from its fields
    in order: the same object as `cls(*args)`, made by setting its slots directly, which costs about half of
    the generated __init__ (an object.__setattr__ call per field). For the objects the 1 kHz step builds."""
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen or "__slots__" not in cls.__dict__ or hasattr(cls, "__post_init__"):
        raise TypeError(f"slot_constructor({cls.__name__}): needs a frozen, slotted dataclass without __post_init__")
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    ns: dict[str, Any] = {f"_set_{n}": getattr(cls, n).__set__ for n in names}
    ns.update(_new=object.__new__, _cls=cls)
    sets = "".join(f"    _set_{n}(o, {n})\n" for n in names)
    exec(f"def make({', '.join(names)}):\n    o = _new(_cls)\n{sets}    return o\n", ns)
    return ns["make"]  # type: ignore[no-any-return]


@dataclasses.dataclass(frozen=True, slots=True)
class ContactState:
    """Ground truth of the arm tip against the target (what the paper's pressure rig measures)."""

    in_contact: bool
    penetration_m: float  # >= 0 while touching
    normal_force_n: float  # >= 0, magnitude along -n on the target
    tangential_force_n: Vec3  # friction force on the target, NED
    force_on_target_ned_n: Vec3  # total force the tip exerts on the target, NED
    slipping: bool  # tangential force at the Coulomb limit and the tip sliding


@dataclasses.dataclass(frozen=True, slots=True)
class WorldState:
    """True state of the simulated vehicle at `time_s` (simulation time)."""

    time_s: float
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    q_wxyz: Quat  # body FRD -> NED
    omega_frd_rad_s: Vec3  # body rates
    specific_force_frd_m_s2: Vec3  # what an accelerometer reads (gravity excluded), body FRD
    motor_thrust_n: tuple[float, float, float, float]  # ArduPilot quad-X order: FR, BL, FL, BR
    arm_joint_rad: float  # from +x_B, positive = tip downwards
    arm_joint_rate_rad_s: float
    tip_pos_ned_m: Vec3
    contact: ContactState
    on_ground: bool
    crashed: bool  # hit the ground (or target) too hard: the run is over, as for a real vehicle
    crash_reason: str | None


@dataclasses.dataclass(frozen=True, slots=True)
class AttitudeSample:
    """Attitude and rates as the flight controller's estimator sees them (delayed, noisy)."""

    stamp_s: float  # when the sample was taken (simulation time)
    q_wxyz: Quat
    omega_frd_rad_s: Vec3


@dataclasses.dataclass(frozen=True, slots=True)
class PositionSample:
    """External position (motion capture) as it reaches the flight controller."""

    stamp_s: float
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3


@dataclasses.dataclass(frozen=True, slots=True)
class LoadCellSample:
    """Axial force along the arm measured at the tip (positive = pushing), with noise and bias."""

    stamp_s: float
    force_n: float


# the 1 kHz step's constructors (see `slot_constructor`)
new_world_state = slot_constructor(WorldState)
new_attitude_sample = slot_constructor(AttitudeSample)
new_position_sample = slot_constructor(PositionSample)

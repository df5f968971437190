"""Boundary types inside the flight-controller emulation.

The attitude controller turns an attitude demand (from SET_ATTITUDE_TARGET, or the autopilot's own
level-and-hold fallback) and the estimator's attitude sample into normalized axis demands; the mixer
turns those into four motor PWMs (quad X, ArduPilot motor order: 1 front-right, 2 back-left,
3 front-left, 4 back-right).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from sitl.physics.types import Quat, Vec3, slot_constructor


@dataclasses.dataclass(frozen=True, slots=True)
class Outgoing:
    """A message the emulation sends: from which component, to which link."""

    msg: Any  # a pymavlink ardupilotmega (MAVLink 2) message object, unpacked
    component: int  # source component id (1 = autopilot; others for truth / load cell)
    link: int | None = None  # None = every link; else only the link the request came on


@dataclasses.dataclass(frozen=True, slots=True)
class AttitudeDemand:
    q_wxyz: Quat  # desired attitude, body FRD -> NED
    body_rates_frd_rad_s: Vec3 | None  # feed-forward body rates, None = not given (type_mask bits set)
    throttle: float  # collective thrust as a fraction of the maximum, 0..1 (ArduPilot's normalized thrust)


@dataclasses.dataclass(frozen=True, slots=True)
class AxisDemands:
    """Normalized demands as ArduPilot's AP_Motors takes them."""

    roll: float  # -1..1
    pitch: float  # -1..1
    yaw: float  # -1..1
    throttle: float  # 0..1, fraction of maximum thrust


@dataclasses.dataclass(frozen=True, slots=True)
class MixerOutput:
    pwm_us: tuple[float, float, float, float]  # motor 1..4
    thrust_fraction: tuple[float, float, float, float]  # what each motor was asked for, 0..1
    limit_roll_pitch: bool  # roll/pitch demand could not be met in full
    limit_yaw: bool
    limit_throttle_lower: bool
    limit_throttle_upper: bool


# the main loop's constructors (see `slot_constructor`)
new_attitude_demand = slot_constructor(AttitudeDemand)
new_axis_demands = slot_constructor(AxisDemands)
new_mixer_output = slot_constructor(MixerOutput)

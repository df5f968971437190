"""The full contact-force controller: planner -> position loop -> attitude loop (paper Fig. 4).

Pitch comes from the force planner (Eq. 6 or the physical equilibrium), roll from the position
loop's virtual inputs (Eq. 29), yaw is held at the reference. One `step()` is one control period;
it touches no clock, bus or file.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from companion.control.frames import Vec3, rotation_from_euler
from companion.control.model import (
    PAPER_ATTITUDE_GAINS,
    PAPER_POSITION_GAINS,
    RbfParams,
    SlidingModeGains,
    VehicleParams,
)
from companion.control.planner import ForcePlanner, PlannerSetpoint
from companion.control.state import VehicleState
from companion.paper.loops import (
    AttitudeLoop,
    AttitudeOutput,
    AttitudeReference,
    PositionLoop,
    PositionOutput,
    PositionReference,
)

ControllerMethod = Literal["rbfnn", "ngftsmc"]
CONTROLLER_METHODS: tuple[ControllerMethod, ...] = ("rbfnn", "ngftsmc")
LateralMode = Literal["eq29", "level"]
LATERAL_MODES: tuple[LateralMode, ...] = ("eq29", "level")

MAX_DT_S = 0.1  # a longer gap is clamped: the loop must not integrate across an outage


class InvalidStateError(ValueError):
    """Raised before any internal state changes when an input is non-finite or out of range."""


@dataclasses.dataclass(frozen=True, slots=True)
class ControllerConfig:
    method: ControllerMethod = "rbfnn"
    position_gains: SlidingModeGains = PAPER_POSITION_GAINS
    attitude_gains: SlidingModeGains = PAPER_ATTITUDE_GAINS
    rbf: RbfParams = dataclasses.field(default_factory=RbfParams)
    # Whether the model-based equivalent control expects the planned reaction f_d n (and its
    # torque). True for a real target; False reproduces the paper's target that gives none.
    reaction_in_model: bool = True
    roll_limit_rad: float = math.radians(45.0)
    # "eq29": desired roll from the y loop by Eq. 29 (the paper); "level": desired roll held at the
    # planner's feed-forward (zero for a normal in the x-z plane), y left open loop.
    lateral: LateralMode = "eq29"

    def __post_init__(self) -> None:
        if self.lateral not in LATERAL_MODES:
            modes = ", ".join(LATERAL_MODES)
            raise ValueError(f"ControllerConfig.lateral = {self.lateral!r}; allowed: {modes}")
        if self.method not in CONTROLLER_METHODS:
            allowed = ", ".join(CONTROLLER_METHODS)
            raise ValueError(f"ControllerConfig.method = {self.method!r}; allowed: {allowed}")


@dataclasses.dataclass(frozen=True, slots=True)
class ControlOutput:
    setpoint: PlannerSetpoint
    position: PositionOutput
    attitude: AttitudeOutput
    thrust_n: float  # u1
    u2: float
    u3: float
    u4: float
    arm_joint_rad: float
    attitude_target_rad: Vec3  # (phi_d, theta_d, psi_d)


def contact_torque_body(euler_rad: Vec3, arm_joint_rad: float, reaction_n: Vec3, vehicle: VehicleParams) -> Vec3:
    """Torque about the centre, in body axes, of the reaction acting at the arm tip.

    Tip in body axes: (l cos delta, 0, -d - l sin delta) (joint d below the centre, delta from
    +x_B downwards); reaction given in the mission frame."""
    rot = rotation_from_euler(euler_rad)
    fx, fy, fz = reaction_n
    # F_B = R^T F_M
    bx = rot[0][0] * fx + rot[1][0] * fy + rot[2][0] * fz
    by = rot[0][1] * fx + rot[1][1] * fy + rot[2][1] * fz
    bz = rot[0][2] * fx + rot[1][2] * fy + rot[2][2] * fz
    arm_l, d = vehicle.arm_length_m, vehicle.arm_base_offset_m
    rx, ry, rz = arm_l * math.cos(arm_joint_rad), 0.0, -d - arm_l * math.sin(arm_joint_rad)
    return (ry * bz - rz * by, rz * bx - rx * bz, rx * by - ry * bx)


class ContactForceController:
    """Planner, position loop and attitude loop with one method (plain NGFTSMC or RBF estimate)."""

    __slots__ = ("attitude_loop", "config", "planner", "position_loop", "vehicle")

    def __init__(self, vehicle: VehicleParams, planner: ForcePlanner, config: ControllerConfig) -> None:
        self.vehicle, self.planner, self.config = vehicle, planner, config
        rbf = config.rbf if config.method == "rbfnn" else None
        self.position_loop = PositionLoop(vehicle, config.position_gains, rbf, config.roll_limit_rad)
        self.attitude_loop = AttitudeLoop(vehicle, config.attitude_gains, rbf)

    def step(
        self,
        t_s: float,
        state: VehicleState,
        dt_s: float,
        position_disturbance_model_m_s2: Vec3 = (0.0, 0.0, 0.0),
        attitude_disturbance_model_rad_s2: Vec3 = (0.0, 0.0, 0.0),
    ) -> ControlOutput:
        """One control period. Raises InvalidStateError (and changes nothing) on bad input."""
        if not state.is_finite():
            raise InvalidStateError(f"vehicle state is not finite: {state}")
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise InvalidStateError(f"dt_s = {dt_s!r} must be a finite positive number of seconds")
        if not math.isfinite(t_s):
            raise InvalidStateError(f"t_s = {t_s!r} must be finite")
        dt_s = min(dt_s, MAX_DT_S)
        sp = self.planner.setpoint(t_s)
        reaction = sp.reaction_n if self.config.reaction_in_model else (0.0, 0.0, 0.0)
        pos = self.position_loop.step(
            state,
            PositionReference(sp.pos_m, sp.vel_m_s, sp.acc_m_s2, 0.0),
            reaction,
            dt_s,
            position_disturbance_model_m_s2,
        )
        roll_d = sp.roll_ff_rad + (pos.roll_d_rad if self.config.lateral == "eq29" else 0.0)
        target = (roll_d, sp.pitch_rad, 0.0)
        # Roll's reference derivatives are taken as zero: Eq. 29's roll moves with the position
        # loop's output, whose derivative the paper does not give.
        att_ref = AttitudeReference(target, (0.0, sp.pitch_rate_rad_s, 0.0), (0.0, sp.pitch_acc_rad_s2, 0.0))
        if self.config.reaction_in_model:
            torque = contact_torque_body(state.euler_rad, sp.arm_joint_rad, reaction, self.vehicle)
        else:
            torque = (0.0, 0.0, 0.0)
        att = self.attitude_loop.step(state, att_ref, torque, dt_s, attitude_disturbance_model_rad_s2)
        return ControlOutput(sp, pos, att, pos.thrust_n, att.u2, att.u3, att.u4, sp.arm_joint_rad, target)

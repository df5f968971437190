"""One simulated run of the paper's study (Sec. 5.1): controller at period dt with its output held,
plant by fixed-step RK4 (step <= 1e-4 s), the paper's disturbances from a seeded generator.

Scenario "paper": the planner uses Eq. 6, the target gives no reaction, the force is read from the
actual pitch by Eq. 5, as in the paper. Scenario "physical": a stiff frictionless plane pushes back
and the force is the plane's true reaction; the planner uses the formula asked for.
"""

from __future__ import annotations

import array
import dataclasses
import math
from collections.abc import Callable
from typing import Literal

import numpy as np

from companion.control.force_estimate import contact_force_from_pitch
from companion.control.model import RbfParams, VehicleParams
from companion.control.planner import ContactSurface, ForcePlanner, ForceProfile, PlannerFormula
from companion.control.state import VehicleState
from companion.paper.controller import (
    ContactForceController,
    ControllerConfig,
    ControllerMethod,
    LateralMode,
)
from companion.paper.plant import PaperPlant, PlaneContact, PlantInputs

ScenarioName = Literal["paper", "physical"]
MAX_PLANT_STEP_S = 1e-4
DISTURBANCE_SAMPLE_S = 1e-4  # rand is redrawn every 0.1 ms of simulated time, whatever the loop period
Z_REACH_TOLERANCE_M = 1e-3

# Beyond these errors a channel counts as unbounded. The run stops when z, pitch or yaw (or x, where
# the target pushes back) passes its limit. x is exempt in the "paper" scenario, whose target gives
# no reaction so x drifts by design (the paper's Fig. 6). y and roll are reported but never stop a
# run: the lateral loop closed through Eq. 29 with Table 2 gains does not stay bounded under the
# paper's disturbance, and z, pitch and the force barely couple to it (see the report).
BOUND_LIMITS = {"x": 5.0, "y": 5.0, "z": 5.0, "roll": 1.2, "pitch": 1.2, "yaw": 1.2}
STOP_CHANNELS = ("x", "z", "pitch", "yaw")

COLUMNS = (
    "t_s",
    "x_m",
    "y_m",
    "z_m",
    "roll_rad",
    "pitch_rad",
    "yaw_rad",
    "x_d_m",
    "y_d_m",
    "z_d_m",
    "roll_d_rad",
    "pitch_d_rad",
    "yaw_d_rad",
    "u1_n",
    "u2",
    "u3",
    "u4_nm",
    "force_d_n",
    "force_n",
    "ux_n",
    "uy_n",
    "arm_joint_rad",
    "s_z",
    "s_pitch",
    "weights_z_norm",
    "weights_pitch_norm",
)


@dataclasses.dataclass(frozen=True, slots=True)
class Scenario:
    name: ScenarioName = "paper"
    formula: PlannerFormula = "paper"
    dt_s: float = 1e-4
    duration_s: float = 4.0
    ramp_s: float = 2.0
    force_n: float = 10.0
    inclination_deg: float = 30.0
    seed: int = 1
    disturbance: bool = True
    ngftsmc_knows_disturbance: bool = False
    lateral: LateralMode = "eq29"
    z0_offset_m: float = 0.0  # start this far above (+) or below (-) the reference altitude

    def __post_init__(self) -> None:
        if not (math.isfinite(self.z0_offset_m) and abs(self.z0_offset_m) <= 2.0):
            raise ValueError(f"z0_offset_m = {self.z0_offset_m!r}; allowed: [-2, 2] m")
        if self.name not in ("paper", "physical"):
            raise ValueError(f"scenario name = {self.name!r}; allowed: 'paper', 'physical'")
        if not (math.isfinite(self.dt_s) and 1e-6 <= self.dt_s <= 0.05):
            raise ValueError(f"dt_s = {self.dt_s!r}; allowed: [1e-6, 0.05] s")
        if not (math.isfinite(self.duration_s) and self.ramp_s < self.duration_s <= 60.0):
            raise ValueError(f"duration_s = {self.duration_s!r}; allowed: (ramp_s, 60] s")
        if not (math.isfinite(self.ramp_s) and self.ramp_s > 0.0):
            raise ValueError(f"ramp_s = {self.ramp_s!r}; allowed: (0, duration_s) s")

    @property
    def has_reaction(self) -> bool:
        return self.name == "physical"


@dataclasses.dataclass(frozen=True)
class RunResult:
    scenario: Scenario
    method: ControllerMethod
    series: dict[str, np.ndarray]
    diverged: str | None  # None, or "<channel> at t=<s>"

    def phase_mask(self, phase: Literal["ramp", "hold"]) -> np.ndarray:
        t = self.series["t_s"]
        if phase == "ramp":
            return t <= self.scenario.ramp_s
        return t > self.scenario.ramp_s


def paper_vehicle() -> VehicleParams:
    """Table 1 (no actuator limits, as in the paper's simulation)."""
    return VehicleParams()


def disturbance_table(scenario: Scenario) -> np.ndarray:
    """rand(1) draws for the whole run: rows of (d_x, d_y, d_z, d_phi, d_theta, d_psi) uniforms."""
    n = math.ceil(scenario.duration_s / DISTURBANCE_SAMPLE_S) + 2
    return np.random.default_rng(scenario.seed).random((n, 6))


def run(scenario: Scenario, method: ControllerMethod, progress: Callable[[float], None] | None = None) -> RunResult:
    vehicle = paper_vehicle()
    surface = ContactSurface(math.radians(scenario.inclination_deg))
    profile = ForceProfile(
        force_n=scenario.force_n, ramp_s=scenario.ramp_s, hold_s=scenario.duration_s - scenario.ramp_s
    )
    planner = ForcePlanner(vehicle, surface, profile, scenario.formula)
    config = ControllerConfig(
        method=method,
        rbf=RbfParams(paper_exact=True),
        reaction_in_model=scenario.has_reaction,
        lateral=scenario.lateral,
    )
    ctrl = ContactForceController(vehicle, planner, config)
    contact = PlaneContact(surface.normal) if scenario.has_reaction else None

    sp0 = planner.setpoint(0.0)
    # Start: hovering, level, the tip touching the target with no force (Sec. 5.1).
    x0, y0, z0 = sp0.pos_m
    plant = PaperPlant(vehicle, contact, [x0, y0, z0 + scenario.z0_offset_m] + [0.0] * 9)
    rand = disturbance_table(scenario) if scenario.disturbance else None

    dt = scenario.dt_s
    n_sub = max(1, math.ceil(dt / MAX_PLANT_STEP_S - 1e-9))
    h = dt / n_sub
    n_steps = round(scenario.duration_s / dt)
    cols = {c: array.array("d") for c in COLUMNS}
    appends = [cols[c].append for c in COLUMNS]
    inputs = PlantInputs()
    incl = surface.inclination_rad
    m, g = vehicle.mass_kg, vehicle.gravity_m_s2
    know_d = scenario.ngftsmc_knows_disturbance and method == "ngftsmc"
    diverged: str | None = None
    report_every = max(1, n_steps // 200)

    def disturbances(t: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        if rand is None:
            return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        row = rand[int(t / DISTURBANCE_SAMPLE_S + 1e-9)]
        cp, sa = 10.0 * math.cos(0.1 * t), 5.0 * math.sin(0.1 * t)
        return (
            (10.0 * row[0] + cp, 10.0 * row[1] + cp, 10.0 * row[2] + cp),
            (5.0 * row[3] + sa, 5.0 * row[4] + sa, 5.0 * row[5] + sa),
        )

    for k in range(n_steps):
        t = k * dt
        s = plant.state
        state = VehicleState((s[0], s[1], s[2]), (s[3], s[4], s[5]), (s[6], s[7], s[8]), (s[9], s[10], s[11]))
        if know_d:
            dp, da = disturbances(t)
            out = ctrl.step(t, state, dt, dp, da)
        else:
            out = ctrl.step(t, state, dt)
        sp = out.setpoint
        if scenario.has_reaction:
            force = plant.contact_force_n
        else:  # the paper's Eq. 5 on the actual pitch
            force = contact_force_from_pitch(s[7], incl, m, g, "paper")
        pos, att = out.position, out.attitude
        row = (
            t,
            s[0],
            s[1],
            s[2],
            s[6],
            s[7],
            s[8],
            *sp.pos_m,
            *out.attitude_target_rad,
            out.thrust_n,
            out.u2,
            out.u3,
            out.u4,
            sp.force_n,
            force,
            pos.virtual_force_x_n,
            pos.virtual_force_y_n,
            out.arm_joint_rad,
            pos.z.s,
            att.pitch.s,
            pos.z.weight_norm,
            att.pitch.weight_norm,
        )
        for ap, v in zip(appends, row, strict=True):
            ap(v)
        diverged = _divergence(scenario, state, sp.pos_m, out.attitude_target_rad, t)
        if diverged is not None:
            break
        inputs.u1, inputs.u2, inputs.u3, inputs.u4 = out.thrust_n, out.u2, out.u3, out.u4
        inputs.arm_joint_rad = out.arm_joint_rad
        for j in range(n_sub):
            inputs.d_pos, inputs.d_att = disturbances(t + j * h)
            plant.step(inputs, h)
        if progress is not None and k % report_every == 0:
            progress(k / n_steps)
    if progress is not None:
        progress(1.0)
    series = {c: np.frombuffer(cols[c], dtype=np.float64).copy() for c in COLUMNS}
    return RunResult(scenario, method, series, diverged)


def _divergence(
    scenario: Scenario,
    state: VehicleState,
    pos_d: tuple[float, float, float],
    att_d: tuple[float, float, float],
    t: float,
) -> str | None:
    if not state.is_finite():
        return f"non-finite state at t={t:.4f} s"
    errs = {
        "x": state.pos_m[0] - pos_d[0],
        "y": state.pos_m[1] - pos_d[1],
        "z": state.pos_m[2] - pos_d[2],
        "roll": state.euler_rad[0] - att_d[0],
        "pitch": state.euler_rad[1] - att_d[1],
        "yaw": state.euler_rad[2] - att_d[2],
    }
    for name in STOP_CHANNELS:
        if name == "x" and not scenario.has_reaction:
            continue
        if abs(errs[name]) > BOUND_LIMITS[name]:
            return f"{name} at t={t:.4f} s"
    return None

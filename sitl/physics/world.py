"""The simulated world: vehicle, arm, target, ground, air and sensors, advanced one fixed physics step at a time.

Frames: local NED (origin at home on the ground, down = 0 is the ground plane), body FRD, quaternion
(w, x, y, z) body -> NED. Per step: the motor lag and the servo advance with their inputs held, the
environment is evaluated at the vehicle, the rigid body takes one RK4 step (contact forces are evaluated
inside every stage, stick anchors held), then the contacts are committed, crashes checked and the
sensors sample. After a crash the state is frozen (time still advances) so callers see it. A step that
leaves the state exactly as it was (standing on the ground, motors stopped) puts the world at rest: the
following steps with the same held inputs are not integrated (they would give that state again, bit for bit)
until an input changes; time, the sensors and the contacts carry on as before.

Forces: gravity, rotor thrusts along -z_B, quadratic drag on the air-relative velocity, the target's
reaction at the arm tip, the ground at the four feet, the paper's disturbance (optional) and an
external disturbance force. Torques: rotor moments (X geometry) and yaw reactions, the tip's and feet's
contact moments about the centre of mass, the arm joint's reaction (+I_arm delta'' about y_B, see
`arm.py`), the external disturbance torque, and the gyroscopic -omega x I omega. The arm's mass is
lumped into the body (its shift of the centre of mass and its weight moment are neglected).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from companion.control.frames import quat_from_euler
from companion.control.params import param, validate
from sitl.physics import readable
from sitl.physics.arm import ArmServo, tip_position_frd, tip_velocity_frd
from sitl.physics.contact import NO_CONTACT, FrictionPoint, PointContact, TargetParams
from sitl.physics.environment import Environment, FanParams, PaperDisturbanceParams, WindParams
from sitl.physics.presets import Preset, as_vec3, check_bool
from sitl.physics.rotors import MOTOR_DIRECTIONS_FRD, MOTOR_SPIN_CCW, Rotors
from sitl.physics.sensors import Sensors
from sitl.physics.types import (
    AttitudeSample,
    ContactState,
    LoadCellSample,
    PositionSample,
    Quat,
    Vec3,
    WorldState,
    new_world_state,
)

try:  # the compiled kernel: `_rk4` in C (sitl/physics/_kernel.c), built by the package where a C compiler is there
    from sitl.physics import _kernel as _compiled
except ImportError:  # not built (no compiler at install): the Python kernel `_rk4`, same results, slower
    _compiled = None

_NO_CONTACT_STATE = ContactState(False, 0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), False)
_GROUND_NORMAL_NED = (0.0, 0.0, -1.0)  # out of the ground = up
_CONTACT_MARGIN_M = 0.1  # contacts are evaluated only when their point could be this close to the plane


@dataclasses.dataclass(frozen=True, slots=True)
class WorldScenario:
    """Everything about a run that is not the vehicle: target, air, disturbances, initial state, model errors."""

    target: TargetParams = dataclasses.field(default_factory=TargetParams)
    wind: WindParams = dataclasses.field(default_factory=WindParams)
    fan: FanParams = dataclasses.field(default_factory=FanParams)
    paper_disturbance: PaperDisturbanceParams = dataclasses.field(default_factory=PaperDisturbanceParams)
    load_cell_fitted: bool = False
    # True: resting on the ground (on its feet, spring settled) at the north/east of initial_pos_ned_m,
    # with the yaw of initial_euler_frd_rad (its roll and pitch must then be 0)
    initial_on_ground: bool = True
    initial_pos_ned_m: Vec3 = (0.0, 0.0, 0.0)
    initial_vel_ned_m_s: Vec3 = (0.0, 0.0, 0.0)
    initial_euler_frd_rad: Vec3 = (0.0, 0.0, 0.0)  # roll, pitch, yaw (FRD, ZYX)
    initial_arm_rad: float = param(0.0, unit="rad", min=-math.pi, max=math.pi, doc="joint angle at t = 0 (rest)")
    initial_motor_pwm_us: float = param(
        1000.0, unit="us", min=0.0, max=2500.0, doc="motors already spinning at this PWM at t = 0 (1000 = stopped)"
    )
    thrust_error_fraction: float = param(
        0.0, unit="-", min=-0.5, max=1.0, doc="real rotor thrust_max = preset * (1 + this): thrust-model error"
    )
    mass_error_fraction: float = param(
        0.0, unit="-", min=-0.5, max=1.0, doc="real mass = preset * (1 + this) (inertia unchanged)"
    )
    inertia_error_fraction: float = param(
        0.0, unit="-", min=-0.5, max=1.0, doc="real body inertia = preset * (1 + this), each axis (mass unchanged)"
    )
    sensor_noise_scale: float = param(
        1.0, unit="-", min=0.0, max=10.0, doc="each sensor's noise (attitude, gyro, position, velocity, load) * this"
    )
    # The target retreats along its normal from this sim time on (a panel that gives way, a rehearsal of contact
    # loss); None = it stays put
    target_retreat_start_s: float | None = None
    target_retreat_m: float = param(0.3, unit="m", min=0.0, max=10.0, doc="how far the target retreats")
    target_retreat_speed_m_s: float = param(
        0.5, unit="m/s", min=0.0, min_exclusive=True, max=20.0, doc="how fast the target retreats"
    )
    # TEST ONLY: hold the attitude fixed (rates zero) so closed forms of held pitch and thrust can be checked
    lock_attitude: bool = False

    def __post_init__(self) -> None:
        for name in ("load_cell_fitted", "initial_on_ground", "lock_attitude"):
            check_bool("WorldScenario", name, getattr(self, name))
        for name in ("initial_pos_ned_m", "initial_vel_ned_m_s", "initial_euler_frd_rad"):
            object.__setattr__(self, name, as_vec3("WorldScenario", name, getattr(self, name)))
        validate(self)
        rs = self.target_retreat_start_s
        if rs is not None and (isinstance(rs, bool) or not isinstance(rs, (int, float)) or not 0.0 <= rs < 1e6):
            raise ValueError(f"WorldScenario.target_retreat_start_s = {rs!r}: a time >= 0 s, or null for never")
        if self.initial_on_ground and (self.initial_euler_frd_rad[0] != 0.0 or self.initial_euler_frd_rad[1] != 0.0):
            raise ValueError(
                f"WorldScenario.initial_euler_frd_rad = {self.initial_euler_frd_rad!r}: roll and pitch must be 0 "
                "when initial_on_ground is true"
            )


def hover_thrust_fraction(preset: Preset, scenario: WorldScenario) -> float:
    """Each rotor's static thrust, as a fraction of its real maximum, that holds the real vehicle (the scenario's
    mass and thrust-model errors in) level in still air: the truth a hover start is trimmed to."""
    weight_n = preset.body.mass_kg * (1.0 + scenario.mass_error_fraction) * preset.body.gravity_m_s2
    return weight_n / (4.0 * preset.rotors.motor_thrust_max_n * (1.0 + scenario.thrust_error_fraction))


class World:
    """One simulated UAM in its world. Deterministic for a given preset, scenario, seed and input sequence."""

    def __init__(
        self, preset: Preset, scenario: WorldScenario, seed: int, readable: bool = False, compiled: bool = True
    ) -> None:
        """`readable`: step the readable model (sitl/physics/readable.py: one function per law) instead of the
        kernel `_rk4` that writes them out; the same results within float rounding, several times slower.
        `compiled`: the kernel in C (`_kernel.c`, bit for bit the Python `_rk4`) where it was built; False, or not
        built: the Python `_rk4`. `kernel` says which steps: "c", "python" or "readable"."""
        self.preset = preset
        self.readable = readable
        self.kernel = "readable" if readable else "c" if compiled and _compiled is not None else "python"
        # one step of the kernel this world runs, or with first_only the derivative at the state (RK4's k1)
        self._kernel_step = {"c": self._c_rk4, "python": self._rk4, "readable": self._readable_rk4}[self.kernel]
        self.scenario = scenario
        self.physics_step_s: float = preset.physics_step_s
        dt = self.physics_step_s
        seqs = np.random.SeedSequence(seed).spawn(6)
        rngs = [np.random.Generator(np.random.PCG64(sq)) for sq in seqs]

        self._init_vehicle(preset, scenario, dt)
        self._init_contacts(preset, scenario)
        self._init_state(preset, scenario)

        # per-step held inputs
        self._thrust_total = 0.0
        self._rotor_torque = (0.0, 0.0, 0.0)
        self._wind = (0.0, 0.0, 0.0)
        self._ext_force = (0.0, 0.0, 0.0)
        self._ext_torque = (0.0, 0.0, 0.0)
        self._dist_force = (0.0, 0.0, 0.0)
        self._dist_torque = (0.0, 0.0, 0.0)
        self._tip_b: Vec3 = (0.0, 0.0, 0.0)
        self._tip_rate_b: Vec3 = (0.0, 0.0, 0.0)
        self._joint_torque = 0.0
        self._tip_active = False
        self._ground_active = False
        self._paper_on = scenario.paper_disturbance.scale > 0.0
        # servo angle and rate the held arm geometry was computed for (NaN: not yet)
        self._tip_for = (math.nan, math.nan)
        self._tip_held: tuple[float, ...] = ()  # the target's constants for `_rk4` while the tip is active
        self._hold_inputs()

        self.env = Environment(
            scenario.wind,
            scenario.fan,
            scenario.paper_disturbance,
            scenario.target.azimuth_rad,
            dt,
            rngs[0],
            rngs[1],
            rngs[2],
        )
        self._tip_contact: PointContact = NO_CONTACT
        self._contact_state = _NO_CONTACT_STATE
        self._feet_contact = [NO_CONTACT] * 4
        self._on_ground = False
        self._commit_contacts()
        self.crashed = False
        self.crash_reason: str | None = None
        self._state: WorldState | None = None  # state() of the current step, built on first request
        s = self._s
        n, sp = scenario.sensor_noise_scale, preset.sensors
        self.sensors = Sensors(
            sp
            if n == 1.0
            else dataclasses.replace(
                sp,
                attitude_noise_rad=sp.attitude_noise_rad * n,
                gyro_noise_rad_s=sp.gyro_noise_rad_s * n,
                position_noise_m=sp.position_noise_m * n,
                velocity_noise_m_s=sp.velocity_noise_m_s * n,
                load_cell_noise_n=sp.load_cell_noise_n * n,
            ),
            scenario.load_cell_fitted,
            rngs[3],
            rngs[4],
            rngs[5],
            (s[6], s[7], s[8], s[9]),
            (s[10], s[11], s[12]),
            (s[0], s[1], s[2]),
            (s[3], s[4], s[5]),
            self._axial_force(),
        )

    def _init_vehicle(self, preset: Preset, scenario: WorldScenario, dt: float) -> None:
        """The vehicle: mass (with the scenario's mass error), inertia, drag, rotors (with its thrust-model error),
        the arm and its servo."""
        body, arm, aero = preset.body, preset.arm, preset.aero
        self.mass_kg = body.mass_kg * (1.0 + scenario.mass_error_fraction)
        k = 1.0 + scenario.inertia_error_fraction
        self._inertia = (body.ixx_kg_m2 * k, body.iyy_kg_m2 * k, body.izz_kg_m2 * k)
        self._g = body.gravity_m_s2
        self._lock = scenario.lock_attitude
        ixx, iyy, izz = self._inertia
        # the rigid body's constants for `_rk4` (which writes out `rigid_body_derivative`)
        self._body_consts = (1.0 / self.mass_kg, self._g, ixx, iyy, izz, izz - iyy, ixx - izz, iyy - ixx, self._lock)
        half_rho = 0.5 * aero.air_density_kg_m3
        self._kd = (
            half_rho * aero.drag_cd_x * aero.drag_area_x_m2,
            half_rho * aero.drag_cd_y * aero.drag_area_y_m2,
            half_rho * aero.drag_cd_z * aero.drag_area_z_m2,
        )
        self._motor_arm = preset.rotors.motor_arm_m
        self._k_yaw = preset.rotors.motor_yaw_torque_per_thrust_m
        # rotor_body_torque's per-motor factors: L dx (pitch), L dy (roll), spin * k_yaw (yaw)
        la = self._motor_arm
        self._rotor_torque_factors = (
            tuple(la * dx for dx, _ in MOTOR_DIRECTIONS_FRD),
            tuple(la * dy for _, dy in MOTOR_DIRECTIONS_FRD),
            tuple(c * self._k_yaw for c in MOTOR_SPIN_CCW),
        )
        self.rotors = Rotors(
            preset.rotors,
            preset.rotors.motor_thrust_max_n * (1.0 + scenario.thrust_error_fraction),
            dt,
            scenario.initial_motor_pwm_us,
        )
        self.servo = ArmServo(arm, dt, scenario.initial_arm_rad)
        self._arm_len = arm.arm_length_m
        self._arm_off = arm.arm_base_offset_m
        self._arm_inertia = arm.arm_inertia_about_joint_kg_m2

    def _init_contacts(self, preset: Preset, scenario: WorldScenario) -> None:
        """The target at the arm tip and the ground at the four feet (friction points with stick anchors), the
        distances within which each is evaluated, and the crash limits."""
        gear, arm = preset.gear, preset.arm
        tg = scenario.target
        self._target_point = tg.point_ned_m
        self._target_normal_ned = tg.normal_ned()
        self._retreat_start_s = scenario.target_retreat_start_s
        self._target: FrictionPoint | None = None
        if tg.enabled:
            self._target = FrictionPoint(
                tg.point_ned_m,
                tg.normal_ned(),
                tg.stiffness_n_m,
                tg.damping_n_s_m,
                tg.tangential_stiffness_n_m,
                tg.tangential_damping_n_s_m,
                tg.mu,
            )
        self._feet_frd: tuple[Vec3, ...] = tuple(
            (sx * gear.gear_foot_x_m, sy * gear.gear_foot_y_m, gear.gear_height_m)
            for sx, sy in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))
        )
        self._feet = [
            FrictionPoint(
                (0.0, 0.0, 0.0),
                _GROUND_NORMAL_NED,
                gear.ground_stiffness_n_m,
                gear.ground_damping_n_s_m,
                gear.ground_tangential_stiffness_n_m,
                gear.ground_tangential_damping_n_s_m,
                gear.ground_mu,
            )
            for _ in range(4)
        ]
        # (foot, x, y, z FRD) per foot, so the 1 kHz derivative loops over one tuple
        self._feet_geom = tuple((foot, *rb) for foot, rb in zip(self._feet, self._feet_frd, strict=True))
        self._feet_xyz = tuple(c for rb in self._feet_frd for c in rb)  # the compiled kernel's copy: 12 floats
        self._ground_law = (
            gear.ground_stiffness_n_m,
            gear.ground_damping_n_s_m,
            gear.ground_tangential_stiffness_n_m,
            gear.ground_tangential_damping_n_s_m,
            gear.ground_mu,
        )
        self._foot_reach = math.sqrt(gear.gear_foot_x_m**2 + gear.gear_foot_y_m**2 + gear.gear_height_m**2)
        self._tip_reach = arm.arm_length_m + arm.arm_base_offset_m
        # the contacts are evaluated when the centre is this close to their plane (see _CONTACT_MARGIN_M)
        self._tip_active_within = self._tip_reach + _CONTACT_MARGIN_M
        self._ground_active_below = -(self._foot_reach + _CONTACT_MARGIN_M)
        self._crash_speed = gear.crash_touchdown_speed_m_s
        self._cos_tilt_limit = math.cos(math.radians(gear.crash_tilt_deg))
        self._body_radius = gear.body_crash_radius_m

    def _init_state(self, preset: Preset, scenario: WorldScenario) -> None:
        """The initial state (on its feet with the spring settled, or in the air as the scenario says) and the step
        bookkeeping."""
        gear = preset.gear
        pos = scenario.initial_pos_ned_m
        if scenario.initial_on_ground:
            # feet compressed by the static load so the vehicle starts at rest
            sink = self.mass_kg * self._g / (4.0 * gear.ground_stiffness_n_m)
            pos = (pos[0], pos[1], -gear.gear_height_m + sink)
        q0 = quat_from_euler(scenario.initial_euler_frd_rad)
        v0 = scenario.initial_vel_ned_m_s
        self._s: list[float] = [*pos, *v0, *q0, 0.0, 0.0, 0.0]
        self._step_count = 0
        self._step_from: list[float] | None = None  # the state the last step started from (None: no step yet)
        # the held inputs (`_held`) of a step that left the state unchanged (see `step`); None while moving
        self._rest_held: tuple[object, ...] | None = None
        self._time_s = 0.0

    @staticmethod
    def compiled_kernel_built() -> bool:
        """Whether the package built the compiled kernel (`_kernel.c`) here."""
        return _compiled is not None

    # ------------------------------------------------------------------ per-step inputs
    def _hold_inputs(self) -> None:
        """Inputs held over the coming step: thrust, rotor torque, arm geometry and reaction, active contacts."""
        t1, t2, t3, t4 = self.rotors.thrusts_n
        self._thrust_total = t1 + t2 + t3 + t4
        # rotor_body_torque(thrusts, motor_arm, k_yaw) with its per-motor factors taken once (same arithmetic)
        (ax1, ax2, ax3, ax4), (ay1, ay2, ay3, ay4), (az1, az2, az3, az4) = self._rotor_torque_factors
        self._rotor_torque = (
            0.0 - ay1 * t1 - ay2 * t2 - ay3 * t3 - ay4 * t4,
            0.0 + ax1 * t1 + ax2 * t2 + ax3 * t3 + ax4 * t4,
            0.0 + az1 * t1 + az2 * t2 + az3 * t3 + az4 * t4,
        )
        sv = self.servo
        angle, rate = sv.angle_rad, sv.rate_rad_s
        # the arm geometry changes only while the servo moves (it rests at its command most of the time)
        if (angle, rate) != self._tip_for:
            self._tip_b = tip_position_frd(angle, self._arm_len, self._arm_off)
            self._tip_rate_b = tip_velocity_frd(angle, rate, self._arm_len)
            self._tip_for = (angle, rate)
        self._joint_torque = self._arm_inertia * sv.accel_rad_s2  # joint_reaction_torque_y, inlined
        s = self._s
        tgt = self._target
        self._tip_active = tgt is not None and tgt.signed_distance(s[0], s[1], s[2]) < self._tip_active_within
        self._ground_active = s[2] > self._ground_active_below
        self._pack_held()

    def _pack_held(self) -> None:
        """Everything `_rk4` reads that is held over the step, as one tuple it unpacks once per step
        (the constant part of the torque summed here, in the order the derivative used to sum it)."""
        w, kd, ef, df = self._wind, self._kd, self._ext_force, self._dist_force
        rt, et, dt_ = self._rotor_torque, self._ext_torque, self._dist_torque
        self._held = (
            w[0],
            w[1],
            w[2],
            kd[0],
            kd[1],
            kd[2],
            self._thrust_total,
            ef[0],
            ef[1],
            ef[2],
            df[0],
            df[1],
            df[2],
            rt[0] + et[0] + dt_[0],
            rt[1] + et[1] + dt_[1] + self._joint_torque,
            rt[2] + et[2] + dt_[2],
            self._tip_active,
            self._ground_active,
        )
        fp = self._target
        if self._tip_active and fp is not None:
            tb, tr = self._tip_b, self._tip_rate_b
            # the plane, its law and the tip's held geometry (the stick anchor is read live)
            self._tip_held = (
                fp.ox,
                fp.oy,
                fp.oz,
                fp.nx,
                fp.ny,
                fp.nz,
                fp.k,
                fp.c,
                fp.kt,
                fp.ct,
                fp.mu,
                tb[0],
                tb[1],
                tb[2],
                tr[0],
                tr[1],
                tr[2],
            )

    # ------------------------------------------------------------------ dynamics
    def _rk4(self, s: list[float], dt_s: float, first_only: bool = False) -> list[float]:
        """THE KERNEL: the readable model's `step_state` (sitl/physics/readable.py) written out, tested equal to it
        step by step (tests/sitl/test_kernel.py). One classical RK4 step of the rigid body under the held inputs,
        the quaternion renormalised afterwards
        (`rk4_step(s, dt_s, deriv)` with the derivative written into its stage loop, the same arithmetic stage by
        stage: at 1 kHz the four derivative calls, their state lists and the unpacking of the held inputs in each
        were a large share of the step). `first_only`: the derivative at `s` instead (RK4's k1)."""
        wn, we, wd, kdx, kdy, kdz, thrust, efn, efe, efd, dfn, dfe, dfd, htx, hty, htz, tip_active, ground_active = (
            self._held
        )
        inv_m, g, ixx, iyy, izz, cp, cq, cr, lock = self._body_consts
        if tip_active:
            ox, oy, oz, nx, ny, nz, k, c, kt, ct, mu, trx, try_, trz, rdx, rdy, rdz = self._tip_held
            anchor = self._target.anchor  # type: ignore[union-attr]  # held over the step, moved by the commit
        if ground_active:
            gk, gc, gkt, gct, gmu = self._ground_law
            feet = self._feet_geom
        nkdx, nkdy, nkdz = -kdx, -kdy, -kdz
        h2 = 0.5 * dt_s
        s0, s1, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11, s12 = s
        # the stage's state (first: the step's start)
        sn, se, sd, vn, ve, vd, qw, qx, qy, qz, wp, wq, wr = s
        for stage in range(4):
            # ---- the derivative at the stage's state
            # body FRD -> NED rotation (each product once)
            xx, yy, zz = qx * qx, qy * qy, qz * qz
            xy, xz, yz = qx * qy, qx * qz, qy * qz
            wx, wy, wz = qw * qx, qw * qy, qw * qz
            r00 = 1.0 - 2.0 * (yy + zz)
            r01 = 2.0 * (xy - wz)
            r02 = 2.0 * (xz + wy)
            r10 = 2.0 * (xy + wz)
            r11 = 1.0 - 2.0 * (xx + zz)
            r12 = 2.0 * (yz - wx)
            r20 = 2.0 * (xz - wy)
            r21 = 2.0 * (yz + wx)
            r22 = 1.0 - 2.0 * (xx + yy)
            # air-relative velocity in the body frame, quadratic drag per axis: -kd |u| u, with the sign of
            # |u| taken into the constant ((-kd) (-u) = kd u exactly)
            an, ae, ad = vn - wn, ve - we, vd - wd
            ub = r00 * an + r10 * ae + r20 * ad
            vb = r01 * an + r11 * ae + r21 * ad
            wb = r02 * an + r12 * ae + r22 * ad
            fbx = (nkdx * ub if ub >= 0.0 else kdx * ub) * ub
            fby = (nkdy * vb if vb >= 0.0 else kdy * vb) * vb
            fbz = (nkdz * wb if wb >= 0.0 else kdz * wb) * wb - thrust
            fn_ = r00 * fbx + r01 * fby + r02 * fbz + efn + dfn
            fe_ = r10 * fbx + r11 * fby + r12 * fbz + efe + dfe
            fd_ = r20 * fbx + r21 * fby + r22 * fbz + efd + dfd
            # rotor, external and disturbance torques and the joint reaction (held, see _pack_held)
            tx, ty, tz = htx, hty, htz
            if tip_active:
                # the target's law (FrictionPoint.force, same arithmetic), written out for speed
                pn = sn + r00 * trx + r01 * try_ + r02 * trz
                pe = se + r10 * trx + r11 * try_ + r12 * trz
                pd = sd + r20 * trx + r21 * try_ + r22 * trz
                dist = (pn - ox) * nx + (pe - oy) * ny + (pd - oz) * nz
                if dist < 0.0:
                    # tip velocity: v + R (omega x r + r'), r' from the joint's motion
                    cx = wq * trz - wr * try_ + rdx
                    cy = wr * trx - wp * trz + rdy
                    cz = wp * try_ - wq * trx + rdz
                    un = vn + r00 * cx + r01 * cy + r02 * cz
                    ue = ve + r10 * cx + r11 * cy + r12 * cz
                    ud = vd + r20 * cx + r21 * cy + r22 * cz
                    u_n = un * nx + ue * ny + ud * nz
                    f_n = k * -dist - c * u_n  # penetration -dist, its rate -u.n
                    if f_n < 0.0:
                        f_n = 0.0  # never pulls
                    if anchor is None:
                        dx = dy = dz = 0.0
                    else:
                        dx, dy, dz = pn - anchor[0], pe - anchor[1], pd - anchor[2]
                        dn = dx * nx + dy * ny + dz * nz
                        dx, dy, dz = dx - dn * nx, dy - dn * ny, dz - dn * nz
                    # stick spring to the anchor and damping of the tangential velocity, capped at mu f
                    fx = -kt * dx - ct * (un - u_n * nx)
                    fy = -kt * dy - ct * (ue - u_n * ny)
                    fz = -kt * dz - ct * (ud - u_n * nz)
                    trial = math.sqrt(fx * fx + fy * fy + fz * fz)
                    cap = mu * f_n
                    if trial > cap:
                        sc = cap / trial if trial > 0.0 else 0.0
                        fx, fy, fz = fx * sc, fy * sc, fz * sc
                    fx, fy, fz = f_n * nx + fx, f_n * ny + fy, f_n * nz + fz
                    fn_ += fx
                    fe_ += fy
                    fd_ += fz
                    # moment about the centre of mass, in the body frame
                    bx = r00 * fx + r10 * fy + r20 * fz
                    by = r01 * fx + r11 * fy + r21 * fz
                    bz = r02 * fx + r12 * fy + r22 * fz
                    tx += try_ * bz - trz * by
                    ty += trz * bx - trx * bz
                    tz += trx * by - try_ * bx
            if ground_active:
                # the ground plane is down = 0 with normal up: the same law as FrictionPoint, written out for speed
                for foot, rx, ry, rz in feet:
                    pd = sd + r20 * rx + r21 * ry + r22 * rz
                    if pd <= 0.0:
                        continue
                    pn = sn + r00 * rx + r01 * ry + r02 * rz
                    pe = se + r10 * rx + r11 * ry + r12 * rz
                    cx = wq * rz - wr * ry
                    cy = wr * rx - wp * rz
                    cz = wp * ry - wq * rx
                    un = vn + r00 * cx + r01 * cy + r02 * cz
                    ue = ve + r10 * cx + r11 * cy + r12 * cz
                    ud = vd + r20 * cx + r21 * cy + r22 * cz
                    fz = gk * pd + gc * ud
                    if fz < 0.0:
                        fz = 0.0
                    a = foot.anchor
                    if a is None:  # not stuck yet: damping only
                        fx = -gct * un
                        fy = -gct * ue
                    else:
                        fx = -gkt * (pn - a[0]) - gct * un
                        fy = -gkt * (pe - a[1]) - gct * ue
                    trial = math.sqrt(fx * fx + fy * fy)
                    cap = gmu * fz
                    if trial > cap:
                        sc = cap / trial
                        fx *= sc
                        fy *= sc
                    fz = -fz  # the normal force points up (-down)
                    fn_ += fx
                    fe_ += fy
                    fd_ += fz
                    bx = r00 * fx + r10 * fy + r20 * fz
                    by = r01 * fx + r11 * fy + r21 * fz
                    bz = r02 * fx + r12 * fy + r22 * fz
                    tx += ry * bz - rz * by
                    ty += rz * bx - rx * bz
                    tz += rx * by - ry * bx
            # rigid_body_derivative(state, (fn_, fe_, fd_), (tx, ty, tz), mass, inertia, g, lock), written out
            # (same arithmetic): d0..d2 = vn, ve, vd
            d3, d4, d5 = fn_ * inv_m, fe_ * inv_m, fd_ * inv_m + g
            if lock:
                d6 = d7 = d8 = d9 = d10 = d11 = d12 = 0.0
            else:
                # Euler's equations with the gyroscopic term -omega x I omega
                d6 = 0.5 * (-qx * wp - qy * wq - qz * wr)
                d7 = 0.5 * (qw * wp + qy * wr - qz * wq)
                d8 = 0.5 * (qw * wq - qx * wr + qz * wp)
                d9 = 0.5 * (qw * wr + qx * wq - qy * wp)
                d10 = (tx - cp * wq * wr) / ixx
                d11 = (ty - cq * wr * wp) / iyy
                d12 = (tz - cr * wp * wq) / izz
            # ---- the RK4 stages: k1 = a, k2 = b, k3 = c, k4 = d (this one's derivative, used as it is)
            if stage == 3:
                break
            dk = (vn, ve, vd, d3, d4, d5, d6, d7, d8, d9, d10, d11, d12)
            if stage == 0:
                if first_only:
                    return list(dk)
                ka, h = dk, h2
            elif stage == 1:
                kb, h = dk, h2
            else:
                kc, h = dk, dt_s
            # the next stage's state: s + h dk
            sn = s0 + h * vn
            se = s1 + h * ve
            sd = s2 + h * vd
            vn = s3 + h * d3
            ve = s4 + h * d4
            vd = s5 + h * d5
            qw = s6 + h * d6
            qx = s7 + h * d7
            qy = s8 + h * d8
            qz = s9 + h * d9
            wp = s10 + h * d10
            wq = s11 + h * d11
            wr = s12 + h * d12
        a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12 = ka
        b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11, b12 = kb
        c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11, c12 = kc
        h6 = dt_s / 6.0
        qw = s6 + h6 * (a6 + 2.0 * (b6 + c6) + d6)
        qx = s7 + h6 * (a7 + 2.0 * (b7 + c7) + d7)
        qy = s8 + h6 * (a8 + 2.0 * (b8 + c8) + d8)
        qz = s9 + h6 * (a9 + 2.0 * (b9 + c9) + d9)
        out = [
            s0 + h6 * (a0 + 2.0 * (b0 + c0) + vn),
            s1 + h6 * (a1 + 2.0 * (b1 + c1) + ve),
            s2 + h6 * (a2 + 2.0 * (b2 + c2) + vd),
            s3 + h6 * (a3 + 2.0 * (b3 + c3) + d3),
            s4 + h6 * (a4 + 2.0 * (b4 + c4) + d4),
            s5 + h6 * (a5 + 2.0 * (b5 + c5) + d5),
            qw,
            qx,
            qy,
            qz,
            s10 + h6 * (a10 + 2.0 * (b10 + c10) + d10),
            s11 + h6 * (a11 + 2.0 * (b11 + c11) + d11),
            s12 + h6 * (a12 + 2.0 * (b12 + c12) + d12),
        ]
        # normalise_quaternion(out), inlined
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if n > 0.0:
            inv = 1.0 / n
            out[6], out[7], out[8], out[9] = qw * inv, qx * inv, qy * inv, qz * inv
        return out

    def _c_rk4(self, s: list[float], dt_s: float, first_only: bool = False) -> list[float]:
        """`_rk4` in C (`_kernel.rk4`): the held inputs and the stick anchors as they are now."""
        held = self._held
        tip, ground = held[16], held[17]
        feet = self._feet
        return _compiled.rk4(  # type: ignore[union-attr]
            s,
            dt_s,
            first_only,
            held,
            self._body_consts,
            self._tip_held if tip else None,
            self._target.anchor if tip else None,  # type: ignore[union-attr]
            self._ground_law if ground else None,
            self._feet_xyz,
            (feet[0].anchor, feet[1].anchor, feet[2].anchor, feet[3].anchor) if ground else None,
        )

    def _readable_rk4(self, s: list[float], dt_s: float, first_only: bool = False) -> list[float]:
        """The readable model's step (`readable.step_state`), or its derivative at `s` (`first_only`)."""
        return readable.derivative(self, s) if first_only else readable.step_state(self, s, dt_s)

    def _commit_contacts(self) -> None:
        """Evaluate the contacts at the current state, update the stick anchors and record the contact state."""
        tgt = self._target
        tip = self._tip_engaged()
        ground = self._ground_active or self._on_ground
        if not (tip or ground):
            return
        # position and velocity (NED) of the contact points: p + R r and v + R (omega x r + r')
        s = self._s
        sn, se, sd, vn, ve, vd = s[0], s[1], s[2], s[3], s[4], s[5]
        wp, wq, wr = s[10], s[11], s[12]
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = _rotation(s)
        if tip:
            rx, ry, rz = self._tip_b
            rdx, rdy, rdz = self._tip_rate_b
            cx = wq * rz - wr * ry + rdx
            cy = wr * rx - wp * rz + rdy
            cz = wp * ry - wq * rx + rdz
            c = tgt.commit(  # type: ignore[union-attr]
                sn + r00 * rx + r01 * ry + r02 * rz,
                se + r10 * rx + r11 * ry + r12 * rz,
                sd + r20 * rx + r21 * ry + r22 * rz,
                vn + r00 * cx + r01 * cy + r02 * cz,
                ve + r10 * cx + r11 * cy + r12 * cz,
                vd + r20 * cx + r21 * cy + r22 * cz,
            )
            self._tip_contact = c
            if c.in_contact:
                fr = c.friction_on_point_ned_n
                ft = (-fr[0], -fr[1], -fr[2])
                fn = c.normal_force_n
                tot = (ft[0] - fn * tgt.nx, ft[1] - fn * tgt.ny, ft[2] - fn * tgt.nz)  # type: ignore[union-attr]
                self._contact_state = ContactState(True, c.penetration_m, fn, ft, tot, c.slipping)
            else:
                self._contact_state = _NO_CONTACT_STATE
        if ground:
            fc = self._feet_contact
            for i, (foot, rx, ry, rz) in enumerate(self._feet_geom):
                # the feet are fixed on the body: r' = 0
                cx = wq * rz - wr * ry + 0.0
                cy = wr * rx - wp * rz + 0.0
                cz = wp * ry - wq * rx + 0.0
                fc[i] = foot.commit(
                    sn + r00 * rx + r01 * ry + r02 * rz,
                    se + r10 * rx + r11 * ry + r12 * rz,
                    sd + r20 * rx + r21 * ry + r22 * rz,
                    vn + r00 * cx + r01 * cy + r02 * cz,
                    ve + r10 * cx + r11 * cy + r12 * cz,
                    vd + r20 * cx + r21 * cy + r22 * cz,
                )
            self._on_ground = fc[0].in_contact or fc[1].in_contact or fc[2].in_contact or fc[3].in_contact

    def _axial_force(self) -> float:
        """Force the tip exerts on the target along the arm (N, positive = pushing)."""
        c = self._contact_state
        if not c.in_contact:
            return 0.0
        rot = _rotation(self._s)
        d = self.servo.angle_rad
        ax, az = math.cos(d), math.sin(d)
        f = c.force_on_target_ned_n
        return sum(f[i] * (rot[i][0] * ax + rot[i][2] * az) for i in range(3))

    def _check_crash(self) -> None:
        s = self._s
        if not math.isfinite(sum(s)):
            self._crash("numerical divergence (non-finite state)")
            return
        if self._on_ground:
            if s[5] > self._crash_speed:
                self._crash(f"touchdown at {s[5]:.2f} m/s (limit {self._crash_speed:g} m/s)")
                return
            cos_tilt = 1.0 - 2.0 * (s[7] * s[7] + s[8] * s[8])
            if cos_tilt < self._cos_tilt_limit:
                tilt = math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt))))
                self._crash(f"ground contact at {tilt:.1f} deg tilt (limit {self.preset.gear.crash_tilt_deg:g} deg)")
                return
        tgt = self._target
        if tgt is not None and self._tip_active:
            dist = tgt.signed_distance(s[0], s[1], s[2])
            if dist < self._body_radius:
                self._crash(f"body hit the target ({dist:.3f} m from the plane, limit {self._body_radius:g} m)")
                return
            if dist > 1.001 * self._motor_arm:
                return  # a hub is at most motor_arm_m from the centre: none can be through the plane
            # rotor hubs: distance = centre's + (R h) . n = centre's + h . (R^T n)
            rot = _rotation(s)
            nbx = rot[0][0] * tgt.nx + rot[1][0] * tgt.ny + rot[2][0] * tgt.nz
            nby = rot[0][1] * tgt.nx + rot[1][1] * tgt.ny + rot[2][1] * tgt.nz
            for i, (dx, dy) in enumerate(MOTOR_DIRECTIONS_FRD):
                if dist + self._motor_arm * (dx * nbx + dy * nby) < 0.0:
                    self._crash(f"rotor {i + 1} hit the target")
                    return

    def _crash(self, reason: str) -> None:
        self.crashed = True
        self.crash_reason = reason
        # frozen: nothing moves any more
        self._s[3:6] = [0.0, 0.0, 0.0]
        self._s[10:13] = [0.0, 0.0, 0.0]

    # ------------------------------------------------------------------ public API
    def step(self, motor_pwm_us: Sequence[float], servo_angle_cmd_rad: float) -> None:
        """Advance one physics step (`physics_step_s`) with the motor PWMs (us, motors 1..4) and the servo's
        commanded joint angle (rad, positive = tip down) held over it."""
        if self.crashed:
            self._advance_time()
            return
        dt = self.physics_step_s
        if self._retreat_start_s is not None and self._time_s >= self._retreat_start_s:
            self._retreat()
        self.rotors.update(motor_pwm_us)
        self.servo.update(float(servo_angle_cmd_rad))
        s = self._s
        env = self.env
        if not env.steady:  # (a steady environment's wind is its mean, and there is nothing to draw)
            env.update(self._time_s, (s[0], s[1], s[2]))
        self._wind = env.wind_ned_m_s
        if self._paper_on:
            dp, da = env.paper_accel_ned_m_s2, env.paper_ang_accel_frd_rad_s2
            m, (ixx, iyy, izz) = self.mass_kg, self._inertia
            self._dist_force = (-m * dp[0], -m * dp[1], -m * dp[2])
            self._dist_torque = (-ixx * da[0], -iyy * da[1], -izz * da[2])
        self._hold_inputs()
        if self._rest_held is not None:
            if self._held == self._rest_held:
                # at rest (see below): this step would reproduce its start bit for bit, so it is not computed
                self._advance_time()
                return
            self._rest_held = None  # an input changed: integrate again
        new = self._kernel_step(s, dt)
        self._s = new
        # the mean acceleration over the step (what an accelerometer integrates) is taken from the two states
        # when state() is built, so it needs no extra derivative evaluation
        self._step_from = s
        fixed = new == s  # a fixed point of the step (e.g. standing on the ground, motors still)
        if fixed:
            feet = self._feet
            anchors = (feet[0].anchor, feet[1].anchor, feet[2].anchor, feet[3].anchor)
            tip_free = not self._tip_engaged()
        self._commit_contacts()
        self._check_crash()
        # The step is a function of the state, the held inputs and the stick anchors only: with the state unchanged,
        # the feet's anchors the same objects and the tip out of play, the next step with the same held inputs gives
        # exactly this state again (and the same contacts), so the world rests until an input changes. Any change
        # (motors, servo, wind, a disturbance, the target) wakes it.
        if (
            fixed
            and tip_free
            and not self.crashed
            and anchors[0] is feet[0].anchor
            and anchors[1] is feet[1].anchor
            and anchors[2] is feet[2].anchor
            and anchors[3] is feet[3].anchor
        ):
            self._rest_held = self._held
        self._advance_time()

    def _tip_engaged(self) -> bool:
        """Whether the tip's contact is evaluated this step (`_commit_contacts`'s test)."""
        tgt = self._target
        return tgt is not None and (self._tip_active or tgt.anchor is not None or self._contact_state.in_contact)

    @property
    def resting(self) -> bool:
        """True while the world rests: the last step was a fixed point and no held input has changed since."""
        return self._rest_held is not None

    def _advance_time(self) -> None:
        self._step_count += 1
        self._time_s = t = self._step_count * self.physics_step_s
        self._state = None  # the state has moved on
        sensors = self.sensors
        sensors.update_from_state(t, self._s, self._axial_force() if sensors.load_cell_due(t) else None)

    @property
    def time_s(self) -> float:
        return self._time_s

    def state(self) -> WorldState:
        """The true state now (ground truth)."""
        st = self._state
        if st is not None:  # already built for this step
            return st
        q, sf, ((r00, r01, r02), (r10, r11, r12), (r20, r21, r22)) = self._attitude_and_specific_force()
        sn, se, sd, vn, ve, vd, _, _, _, _, wp, wq, wr = self._s
        rx, ry, rz = self._tip_b
        tip = (
            sn + r00 * rx + r01 * ry + r02 * rz,
            se + r10 * rx + r11 * ry + r12 * rz,
            sd + r20 * rx + r21 * ry + r22 * rz,
        )
        th = self.rotors.thrusts_n
        sv = self.servo
        # positional (in field order): noticeably cheaper than keywords at one state per physics step
        st = new_world_state(
            self._time_s,  # time_s
            (sn, se, sd),  # pos_ned_m
            (vn, ve, vd),  # vel_ned_m_s
            q,  # q_wxyz
            (wp, wq, wr),  # omega_frd_rad_s
            sf,  # specific_force_frd_m_s2
            (th[0], th[1], th[2], th[3]),  # motor_thrust_n
            sv.angle_rad,  # arm_joint_rad
            sv.rate_rad_s,  # arm_joint_rate_rad_s
            tip,  # tip_pos_ned_m
            self._contact_state,  # contact
            self._on_ground,  # on_ground
            self.crashed,  # crashed
            self.crash_reason,  # crash_reason
        )
        self._state = st
        return st

    def imu_truth(self) -> tuple[Quat, Vec3]:
        """The true attitude and specific force now: `state()`'s `q_wxyz` and `specific_force_frd_m_s2`, without
        building the rest of the state (what the emulated autopilot's 400 Hz land detector reads)."""
        st = self._state
        if st is not None:
            return st.q_wxyz, st.specific_force_frd_m_s2
        q, sf, _ = self._attitude_and_specific_force()
        return q, sf

    def _attitude_and_specific_force(self) -> tuple[Quat, Vec3, tuple[Vec3, Vec3, Vec3]]:
        """(q_wxyz, specific force FRD, the body -> NED rotation's rows) of the current state."""
        s = self._s
        rot = _rotation(s)
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rot
        if self.crashed:
            sf = (0.0, 0.0, -self._g)
        else:
            p = self._step_from
            if p is None:  # before the first step
                d = self._kernel_step(s, self.physics_step_s, True)
                an, ae, ad = d[3], d[4], d[5]
            else:  # the mean acceleration over the last step
                dt = self.physics_step_s
                an, ae, ad = (s[3] - p[3]) / dt, (s[4] - p[4]) / dt, (s[5] - p[5]) / dt
            ad -= self._g  # specific force = acceleration minus gravity
            sf = (r00 * an + r10 * ae + r20 * ad, r01 * an + r11 * ae + r21 * ad, r02 * an + r12 * ae + r22 * ad)
        return (s[6], s[7], s[8], s[9]), sf, rot

    def attitude_sample(self) -> AttitudeSample:
        return self.sensors.attitude()

    def sensor_samples(self) -> tuple[AttitudeSample, PositionSample, LoadCellSample | None]:
        """(attitude, position, load cell) samples at once, as the flight controller reads them every step."""
        return self.sensors.latest()

    def position_sample(self) -> PositionSample:
        return self.sensors.position()

    def load_cell_sample(self) -> LoadCellSample | None:
        return self.sensors.load_cell()

    def _retreat(self) -> None:
        sc = self.scenario
        d = min(sc.target_retreat_m, sc.target_retreat_speed_m_s * (self._time_s - sc.target_retreat_start_s))
        if self._target is not None:
            nx, ny, nz = self._target_normal_ned
            self.set_target_offset((-d * nx, -d * ny, -d * nz))  # away from the vehicle: along -n
        if d >= sc.target_retreat_m:
            self._retreat_start_s = None  # done: no more moves

    def set_target_offset(self, offset_ned_m: Vec3) -> None:
        """Move the target plane by `offset_ned_m` from its scenario point (the tip has to re-stick)."""
        if self._target is not None:
            o = as_vec3("set_target_offset", "offset_ned_m", offset_ned_m)
            p = self._target_point
            self._target.move((p[0] + o[0], p[1] + o[1], p[2] + o[2]))
            self._pack_held()  # for a state() before the first step (each step packs its inputs anew)

    @property
    def target_normal_ned(self) -> Vec3:
        """The target plane's unit outward normal now, NED (the scenario's unless turned by `set_target_normal`)."""
        fp = self._target
        return self._target_normal_ned if fp is None else (fp.nx, fp.ny, fp.nz)

    def set_target_normal(self, normal_ned: Vec3) -> None:
        """Turn the target plane about its scenario point to the outward normal `normal_ned` (NED, normalised
        here); the tip's stick anchor is kept (friction acts in the new plane)."""
        if self._target is not None:
            n = as_vec3("set_target_normal", "normal_ned", normal_ned)
            norm = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
            if not norm > 0.0:
                raise ValueError(f"set_target_normal: normal_ned = {normal_ned!r} has no direction")
            fp = self._target
            fp.nx, fp.ny, fp.nz = n[0] / norm, n[1] / norm, n[2] / norm
            self._target_normal_ned = (fp.nx, fp.ny, fp.nz)
            self._pack_held()

    @property
    def target_friction(self) -> float:
        """The tip's Coulomb friction coefficient against the target now (0 without a target)."""
        return 0.0 if self._target is None else self._target.mu

    @target_friction.setter
    def target_friction(self, mu: float) -> None:
        if not (math.isfinite(mu) and mu >= 0.0):
            raise ValueError(f"target_friction = {mu!r}: a coefficient >= 0")
        if self._target is not None:
            self._target.mu = float(mu)
            self._pack_held()

    def set_disturbance(self, force_ned_n: Vec3, torque_frd_n_m: Vec3) -> None:
        """An external disturbance force (NED, N, at the centre of mass) and torque (body FRD, N m), held
        until changed."""
        self._ext_force = as_vec3("set_disturbance", "force_ned_n", force_ned_n)
        self._ext_torque = as_vec3("set_disturbance", "torque_frd_n_m", torque_frd_n_m)
        self._pack_held()  # for a state() before the first step (each step packs its inputs anew)


def _rotation(s: list[float]) -> tuple[Vec3, Vec3, Vec3]:
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    return (
        (1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qz + qw * qy)),
        (2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qw * qx)),
        (2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)),
    )

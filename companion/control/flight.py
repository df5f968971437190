"""The flying contact-force controller: the outer loop the companion runs at 50-250 Hz (SPEC sections 3-4).

On a real UAM the flight controller closes the attitude loop; the companion commands a desired thrust vector
(attitude + collective thrust). This is SPEC section 3's general split, valid for floors, slopes and walls:

    T_d = m g e3 - f_cmd n + m a_ref + u          (mission frame, N)

- `u` = one NGFTSMC channel per mission axis (Eqs. 9-15, input gain G = m), with its equivalent part model-based
  (plain NGFTSMC) or estimated by the adaptive RBF network (the paper's method). With the known model part moved
  into the feed-forward above, the RBF network estimates what the model misses (wind, thrust-model error), and
  the model-based equivalent part reduces to the surface-rate terms of Eq. 11.
- In contact the direction along the surface normal n is force-controlled: the position error, the reference and
  the channel output lose their normal components (the surface fixes the position along n), and
  `f_cmd = f_d / scale + trim`, where the trim integrates the force error seen by the estimator (thrust-and-attitude
  estimate or the load cell), so a thrust-model error absorbed by the hover calibration does not become a force
  error, and `scale` is the measured force per commanded newton when a load cell shows it (a mass error, SPEC
  section 5). Pressed on the target, the channels' output is low-passed against the contact's stiffness mode.
- Attitude from the direction of T_d with the yaw held (ZYX, yaw 0 in the mission frame), tilt limited;
  collective thrust |T_d| limited to the vehicle's range; arm joint delta = atan2(n_z, -n_x) - theta_plan so the
  arm stays along -n (SPEC section 3, "Arm angle"), with theta_plan the pitch of the planned equilibrium
  m g e3 - f_d n (smooth, free of the loop's noise).

Time is an input; nothing here touches a clock, bus or file.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from companion.control.equilibrium import Equilibrium, equilibrium, pitch_rate_per_force_rad_n
from companion.control.frames import Vec3
from companion.control.model import RbfParams, SlidingModeGains
from companion.control.params import param, validate
from companion.control.sliding_mode import ChannelOutput, SlidingModeChannel
from companion.control.state import VehicleState

FlightMethod = Literal["rbfnn", "ngftsmc"]
FLIGHT_METHODS: tuple[FlightMethod, ...] = ("rbfnn", "ngftsmc")
MAX_DT_S = 0.1  # a longer gap is clamped: the loop must not integrate across an outage

# Gains for a 100 Hz loop behind a flight controller whose attitude loop reaches 90 % in ~0.36 s (ArduPilot on
# a 680 mm quad): the linear part e'' = -(a1 + a2) e' - a1 a2 e has natural frequency sqrt(2.4) = 1.55 rad/s and
# damping 1.1, well below the attitude loop's bandwidth (~6 rad/s), and a1 dt, a2 dt << 1 at 50-250 Hz
# (tests/test_flight_control.py checks the discrete loop's stability margin). beta1 is small and the singular
# band is 1 cm so the bounded terminal term's gain on e' stays under 0.6 b1 band^-0.4 = 0.76 1/s.
FLIGHT_POSITION_GAINS = SlidingModeGains(
    alpha1=1.2, beta1=0.2, mu1=3, nu1=5, alpha2=2.0, beta2=0.5, mu2=3, nu2=5, singular_band=0.01
)
# RBF network for the position channels: Table 2's centres and width; a learning rate for flight (Table 2's 0.1
# learns nothing within a flight: with G = m the estimate moves at xi |h|^2 s / m, about 5.6 N/s per m of s here)
# and a bound on the estimate (|W| <= 3 N keeps |u_eq| <= 3 sqrt(5) = 6.7 N, a third of the weight).
FLIGHT_RBF = RbfParams(learning_rate_xi=2.0, weight_bound=3.0)


@dataclasses.dataclass(frozen=True, slots=True)
class FlightControlParams:
    """Outer-loop settings of the flying controller (units in the names)."""

    mass_kg: float = param(1.8, unit="kg", min=0.0, min_exclusive=True, doc="configured all-up mass, arm included")
    gravity_m_s2: float = param(9.80665, unit="m/s^2", min=9.7, max=9.9, doc="local gravity")
    arm_length_m: float = param(0.4, unit="m", min=0.0, min_exclusive=True, doc="joint to tip, l")
    arm_base_offset_m: float = param(0.1, unit="m", min=0.0, doc="joint below the centre along -z_B, d")
    thrust_min_n: float = param(0.0, unit="N", min=0.0, doc="smallest collective thrust commanded")
    thrust_max_n: float = param(40.0, unit="N", min=0.0, min_exclusive=True, doc="largest collective thrust")
    tilt_max_deg: float = param(40.0, unit="deg", min=5.0, max=70.0, doc="largest commanded tilt of the thrust")
    force_trim_gain_1_s: float = param(
        4.0, unit="1/s", min=0.0, max=20.0, doc="integral gain of the force trim on the force error (0 = off)"
    )
    force_trim_max_n: float = param(4.0, unit="N", min=0.0, doc="largest |force trim|")
    contact_error_gain: float = param(
        1.3, unit="-", min=0.1, max=5.0, doc="in contact, the tangent error and its rate are scaled by this"
    )
    contact_lateral_gain: float = param(
        1.3, unit="-", min=0.1, max=5.0, doc="in contact, the sideways (mission y) error gets this much more still"
    )
    contact_filter_s: float = param(
        0.05,
        unit="s",
        min=0.0,
        max=0.5,
        doc="in contact, time constant of the low-pass on the channels' output (0 = off)",
    )
    contact_lateral_filter_from: float = param(
        2.0, unit="-", min=1.0, max=10.0, doc="in contact, weight / collective where mission y starts to be filtered"
    )
    contact_lateral_filter_full: float = param(
        2.5, unit="-", min=1.0, max=10.0, doc="in contact, weight / collective where mission y is filtered fully"
    )

    def __post_init__(self) -> None:
        validate(self)
        if self.contact_lateral_filter_full <= self.contact_lateral_filter_from:
            raise ValueError(
                f"FlightControlParams.contact_lateral_filter_full = {self.contact_lateral_filter_full} must exceed "
                f"contact_lateral_filter_from = {self.contact_lateral_filter_from}"
            )
        if self.thrust_max_n <= self.thrust_min_n:
            raise ValueError(
                f"FlightControlParams.thrust_max_n = {self.thrust_max_n} must exceed thrust_min_n = {self.thrust_min_n}"
            )

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2


@dataclasses.dataclass(frozen=True, slots=True)
class FlightReference:
    """What the mission asks of the loop on one cycle, mission frame.

    `normal` is the target's outward unit normal; with `in_contact` the loop is force-controlled along it and
    `force_n` is the normal force to push with (>= 0); otherwise `force_n` must be 0 and all three axes track
    the position reference. Yaw is held at 0 in the mission frame (facing the target)."""

    pos_m: Vec3
    vel_m_s: Vec3
    acc_m_s2: Vec3
    normal: Vec3
    in_contact: bool = False
    force_n: float = 0.0
    force_rate_n_s: float = 0.0  # d(force_n)/dt, for the attitude feed-forward


@dataclasses.dataclass(frozen=True, slots=True)
class FlightOutput:
    """One cycle's command and the internals worth logging."""

    thrust_vec_n: Vec3  # T_d, mission frame
    thrust_n: float  # |T_d| after limits
    euler_rad: Vec3  # desired (roll, pitch, yaw), mission frame, ZYX
    body_rates_ff_rad_s: Vec3  # feed-forward body rates (FLU) of the planned equilibrium's pitch
    arm_joint_rad: float  # desired joint angle, from +x_B downwards (from the planned pitch)
    force_cmd_n: float  # f_d + trim (0 out of contact)
    force_trim_n: float
    position_error_m: Vec3  # the error the channels saw (tangent part only in contact)
    channels: tuple[ChannelOutput, ChannelOutput, ChannelOutput]  # x, y, z
    virtual_force_n: Vec3  # u (after removing the normal part in contact)
    tilt_limited: bool
    thrust_limited: bool


def _dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _tangent(v: Vec3, n: Vec3, in_contact: bool) -> Vec3:
    """v without its component along n when in contact; v unchanged otherwise."""
    if not in_contact:
        return v
    k = _dot(v, n)
    return (v[0] - k * n[0], v[1] - k * n[1], v[2] - k * n[2])


class FlightController:
    """Thrust-vector outer loop with force control along the normal in contact (see the module docstring)."""

    __slots__ = ("_limited_prev", "_thrust_prev_n", "_trim_n", "_u_filt", "channels", "method", "params")

    def __init__(
        self,
        params: FlightControlParams,
        method: FlightMethod = "rbfnn",
        gains: SlidingModeGains = FLIGHT_POSITION_GAINS,
        rbf: RbfParams = FLIGHT_RBF,
    ) -> None:
        if method not in FLIGHT_METHODS:
            raise ValueError(f"controller method = {method!r}; allowed: {', '.join(FLIGHT_METHODS)}")
        self.params, self.method = params, method
        net = rbf if method == "rbfnn" else None
        self.channels = (SlidingModeChannel(gains, net), SlidingModeChannel(gains, net), SlidingModeChannel(gains, net))
        self._trim_n = 0.0
        self._u_filt: Vec3 | None = None  # the contact low-pass's state (None = out of contact)
        self._thrust_prev_n = params.weight_n
        self._limited_prev = False  # the last command was cut by the tilt or the thrust limit

    @property
    def force_trim_n(self) -> float:
        return self._trim_n

    def reset_force_trim(self) -> None:
        self._trim_n = 0.0

    def step(
        self,
        state: VehicleState,
        ref: FlightReference,
        dt_s: float,
        measured_force_n: float | None = None,
        force_scale: float = 1.0,
    ) -> FlightOutput:
        """One control period. `measured_force_n` is the estimator's normal force (None = not available: the
        trim holds); `force_scale` is the measured normal force per commanded newton, when a sensor shows it (the
        load cell's ratio to the thrust-and-attitude estimate, m_true / m_configured; 1 = none). Raises
        ValueError, changing nothing, on a non-finite state, a bad dt or a bad scale."""
        _check_inputs(state, ref, dt_s, force_scale)
        dt_s = min(dt_s, MAX_DT_S)
        p = self.params
        m = p.mass_kg
        n = ref.normal
        contact = ref.in_contact
        err, err_rate, acc, err_seen = self._errors(state, ref)
        outs = tuple(ch.step(err[i], err_rate[i], 0.0, 0.0, m, dt_s) for i, ch in enumerate(self.channels))
        u = self._contact_filter(_tangent((outs[0].u, outs[1].u, outs[2].u), n, contact), contact, dt_s)
        plan = equilibrium(ref.force_n, n, p.weight_n)  # the planned equilibrium: one evaluation a cycle
        f_cmd = self._force_command(ref, plan, measured_force_n, force_scale, dt_s)
        w = p.weight_n
        tx = m * acc[0] + u[0] - f_cmd * n[0]
        ty = m * acc[1] + u[1] - f_cmd * n[1]
        tz = w + m * acc[2] + u[2] - f_cmd * n[2]
        (tx, ty, tz), tilt_limited = self._tilt_limited((tx, ty, tz))
        mag = math.sqrt(tx * tx + ty * ty + tz * tz)
        thrust = min(max(mag, p.thrust_min_n), p.thrust_max_n)
        thrust_limited = thrust != mag
        self._thrust_prev_n = thrust
        self._limited_prev = tilt_limited or thrust_limited
        bx, by, bz = tx / mag, ty / mag, tz / mag
        # R e3 = (c phi s theta, -s phi, c phi c theta) at yaw 0 (mission frame, ZYX)
        roll = math.asin(max(-1.0, min(1.0, -by)))
        pitch = math.atan2(bx, bz)
        # The arm follows the pitch of the PLANNED equilibrium (m g e3 - f n), not the commanded pitch: with the
        # tip pinned on the target, every twitch of the joint drags the tip through the stick spring (1 us of
        # servo PWM is ~1.6 mm at the tip), and the commanded pitch carries the loop's sensor noise.
        arm = plan.arm_joint_rad
        # d theta_plan / dt = (d theta_plan / d f) f': lets the autopilot's attitude loop move with the force ramp
        # instead of lagging it (ArduPilot's input shaping takes SET_ATTITUDE_TARGET's body rates as feed-forward).
        # Body y (FLU) is the pitch axis at yaw 0, roll 0.
        pitch_rate_ff = pitch_rate_per_force_rad_n(ref.force_n, n, w) * ref.force_rate_n_s
        return FlightOutput(
            thrust_vec_n=(tx, ty, tz),
            thrust_n=thrust,
            euler_rad=(roll, pitch, 0.0),
            body_rates_ff_rad_s=(0.0, pitch_rate_ff, 0.0),
            arm_joint_rad=arm,
            force_cmd_n=f_cmd,
            force_trim_n=self._trim_n,
            position_error_m=err_seen,
            channels=outs,  # type: ignore[arg-type]
            virtual_force_n=u,
            tilt_limited=tilt_limited,
            thrust_limited=thrust_limited,
        )

    def _tilt_limited(self, t: tuple[float, float, float]) -> tuple[tuple[float, float, float], bool]:
        """(the thrust vector within the tilt limit, whether it was limited): the vertical part kept (weight support
        first, never below a tenth of the weight: never down or sideways only), the horizontal part shortened."""
        p = self.params
        tx, ty, tz = t
        tan_max = math.tan(math.radians(p.tilt_max_deg))
        horiz = math.hypot(tx, ty)
        tz = max(tz, 0.1 * p.weight_n)
        if horiz > tz * tan_max:
            k = tz * tan_max / horiz
            return (tx * k, ty * k, tz), True
        return (tx, ty, tz), False

    def _errors(
        self, state: VehicleState, ref: FlightReference
    ) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float], tuple[float, ...]]:
        """(position error, its rate, the reference acceleration, the position error as seen): in contact the
        normal parts dropped (force control along n) and the tangent errors scaled up."""
        p = self.params
        n = ref.normal
        contact = ref.in_contact
        err = _tangent(
            (state.pos_m[0] - ref.pos_m[0], state.pos_m[1] - ref.pos_m[1], state.pos_m[2] - ref.pos_m[2]), n, contact
        )
        err_rate = _tangent(
            (state.vel_m_s[0] - ref.vel_m_s[0], state.vel_m_s[1] - ref.vel_m_s[1], state.vel_m_s[2] - ref.vel_m_s[2]),
            n,
            contact,
        )
        acc = _tangent(ref.acc_m_s2, n, contact)
        err_seen = err
        if contact:
            # Pinned by friction, the centre can move only by swinging about the tip with the attitude: the
            # tangent loop then acts on a stiffer, kinematic plant, and a little more gain holds it better.
            # Sideways (mission y, always in the surface) the centre of a vehicle pinned at the tip moves by yawing
            # about the tip, and yaw is the autopilot's weakest axis at low collective: a soft lateral loop lets
            # the vehicle walk round the tip until the tip slips, so it gets more gain still.
            k = p.contact_error_gain
            ky = k * p.contact_lateral_gain
            err = (err[0] * k, err[1] * ky, err[2] * k)
            err_rate = (err_rate[0] * k, err_rate[1] * ky, err_rate[2] * k)
        return err, err_rate, acc, err_seen

    def _contact_filter(self, u: tuple[float, float, float], contact: bool, dt_s: float) -> tuple[float, float, float]:
        """The channels' output, low-passed while pressed on the target (see below); as it is otherwise."""
        p = self.params
        if contact and p.contact_filter_s > 0.0:
            # Pressed on the target, the vehicle sits on the contact's stiffness: a lightly damped mode near
            # sqrt(k / m) (about 10 Hz for a 1.4-1.8 kg vehicle on 5 kN/m) that the channels' share of the
            # position and velocity noise (the cycle-to-cycle chatter of the attitude target, larger the
            # smaller the collective) keeps ringing. A first-order low-pass well above the loop's bandwidth
            # (1.55 rad/s) and below that mode takes the chatter out; it starts from the output it takes over.
            uf = u if self._u_filt is None else self._u_filt
            k = min(1.0, dt_s / p.contact_filter_s)
            # Sideways the low-pass's lag costs the lateral loop the margin that keeps a pinned vehicle from
            # walking round the tip (seen: -15 % thrust error, +20 % mass without the load cell), so it filters
            # mission y only as the collective falls (W / |T| from contact_lateral_filter_from to _full, the
            # previous cycle's |T|): there the same u makes the most roll chatter (seen: -20 % mass with the
            # load cell, W / |T| ~ 2.9, the mode ringing at +-0.9 N without it).
            lo, hi = p.contact_lateral_filter_from, p.contact_lateral_filter_full
            r = p.weight_n / max(self._thrust_prev_n, 1e-6)
            ky = 1.0 - max(0.0, min(1.0, (r - lo) / (hi - lo))) * (1.0 - k)
            u = (uf[0] + (u[0] - uf[0]) * k, uf[1] + (u[1] - uf[1]) * ky, uf[2] + (u[2] - uf[2]) * k)
            self._u_filt = u
        else:
            self._u_filt = None
        return u

    def _force_command(
        self, ref: FlightReference, plan: Equilibrium, measured_force_n: float | None, force_scale: float, dt_s: float
    ) -> float:
        """The normal force to command (N): in contact the profile over the measured scale plus the trim, which
        integrates the measured force error; 0 out of contact."""
        p = self.params
        contact = ref.in_contact
        if contact:
            if measured_force_n is not None and math.isfinite(measured_force_n):
                # The trim acts through the whole thrust vector; how fast the realized force follows depends on the
                # collective the equilibrium needs: little thrust (a slope pushed from above carries part of the
                # weight) leaves the motors near their low end, where the autopilot's attitude authority is least,
                # so the gain is raised by W / |T_plan| (capped at 2).
                t_plan = plan.thrust_n if ref.force_n > 0.0 else p.weight_n  # |T| at f = 0 is the weight
                # The loop's gain from commanded to measured force is force_scale: divided out, it stays the one
                # the trim was tuned for.
                gain = p.force_trim_gain_1_s * min(2.0, p.weight_n / max(t_plan, 1e-6)) / force_scale
                error = ref.force_n - measured_force_n
                # Anti-windup: while the command is cut by the tilt or the thrust limit, more trim cannot press
                # harder, so a shortfall is not integrated (a surplus still is). Wound up to its bound on the tilt
                # limit (a vehicle 18 % lighter than configured, 13 N on a wall), the trim kept the command there
                # through the release, the vehicle pivoted about the tip past 45 deg and a rotor struck the target.
                if not (self._limited_prev and error > 0.0):
                    trim = self._trim_n + gain * error * dt_s
                    self._trim_n = max(-p.force_trim_max_n, min(p.force_trim_max_n, trim))
            # A measured scale (the load cell's: a mass error) is a feed-forward: the profile divided by it is the
            # force to command, so the trim is left with what the scale does not explain, and a release ramps the
            # whole command down with the profile instead of leaving a fixed trim to cross zero before it ends.
            f_cmd = max(0.0, ref.force_n / force_scale + self._trim_n)
        else:
            f_cmd = 0.0
        return f_cmd


def _check_inputs(state: VehicleState, ref: FlightReference, dt_s: float, force_scale: float) -> None:
    """ValueError, changing nothing, on a non-finite state, a bad dt, a bad reference force or a bad scale."""
    if not state.is_finite():
        raise ValueError(f"vehicle state is not finite: {state}")
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s = {dt_s!r} must be a finite positive number of seconds")
    if ref.force_n < 0.0 or not math.isfinite(ref.force_n) or (ref.force_n > 0.0 and not ref.in_contact):
        raise ValueError(f"reference force_n = {ref.force_n!r} N: must be >= 0, and 0 out of contact")
    if not (math.isfinite(force_scale) and 0.25 <= force_scale <= 4.0):
        raise ValueError(f"force_scale = {force_scale!r} must be finite, in [0.25, 4]")
    if not math.isfinite(ref.force_rate_n_s):
        raise ValueError(f"reference force_rate_n_s = {ref.force_rate_n_s!r} N/s must be finite")

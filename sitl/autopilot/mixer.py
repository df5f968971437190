"""Quad-X motor mixer as ArduPilot's AP_MotorsMatrix (output_armed_stabilizing) does it.

Motor order and factors (ArduPilot quad X, factors normalised to +-0.5 as `normalise_rp_factors`):

    motor  position     spin   roll   pitch  yaw
    1      front-right  CCW    -0.5   +0.5   +0.5
    2      back-left    CCW    +0.5   -0.5   +0.5
    3      front-left   CW     +0.5   +0.5   -0.5
    4      back-right   CW     -0.5   -0.5   -0.5

Signs (body FRD): positive roll demand = right side down, positive pitch = nose up, positive yaw =
nose right (clockwise seen from above: the CCW props' drag turns the body clockwise).

Saturation order, as ArduPilot: roll and pitch are kept first; yaw is cut to what the motors can
still take (never below MOT_YAW_HEADROOM) and flags `limit_yaw`; then the collective is moved to fit
(raised above the demand when roll/pitch need it, lowered when the top motor would pass 1) and flags
the throttle limits; if roll + pitch + yaw alone span more than the 0..1 range, all three are scaled
down together and every limit flag is set. Every motor's thrust fraction stays in 0..1.

Thrust fraction t (of one motor's maximum thrust) -> PWM through the inverse of the physics' curve
t = (1 - e) x + e x^2 (MOT_THST_EXPO = e), x = (-(1 - e) + sqrt((1 - e)^2 + 4 e t)) / (2 e), then
actuator a = spin_min + (spin_max - spin_min) x and PWM = pwm_min + (pwm_max - pwm_min) a.

Spool (the caller runs ArduPilot's spool state machine and hands its progress in):
- `idle(spin_up_ratio)`: SHUT_DOWN -> GROUND_IDLE, actuator = ratio * spin_arm (0 = MOT_PWM_MIN, e.g.
  during Copter's 2 s arming delay; 1 = motors turning at MOT_SPIN_ARM).
- `mix(..., spool)`: spool 0 = GROUND_IDLE (all motors at spin_arm whatever the demand); 0 < spool < 1 =
  SPOOLING_UP, where ArduPilot ramps the throttle ceiling `_throttle_thrust_max` from 0 to 1 over
  MOT_SPOOL_TIME and raises every limit flag (so integrators do not wind up); spool 1 =
  THROTTLE_UNLIMITED.
"""

from __future__ import annotations

import dataclasses
import math

from companion.control.params import param, validate
from sitl.autopilot.types import AxisDemands, MixerOutput

# (roll, pitch, yaw) factor per motor, ArduPilot order.
QUAD_X_FACTORS: tuple[tuple[float, float, float], ...] = (
    (-0.5, 0.5, 0.5),
    (0.5, -0.5, 0.5),
    (0.5, 0.5, -0.5),
    (-0.5, -0.5, -0.5),
)


@dataclasses.dataclass(frozen=True, slots=True)
class MixerParams:
    """ArduPilot MOT_* parameters (field = name without the MOT_ prefix, lower case)."""

    spin_min: float = param(0.15, unit="-", min=0.0, max=0.5, doc="MOT_SPIN_MIN: actuator at zero thrust")
    spin_max: float = param(0.95, unit="-", min=0.5, max=1.0, doc="MOT_SPIN_MAX: actuator at full thrust")
    spin_arm: float = param(0.10, unit="-", min=0.0, max=0.5, doc="MOT_SPIN_ARM: actuator while armed, idle")
    thst_expo: float = param(0.65, unit="-", min=0.0, max=1.0, doc="MOT_THST_EXPO: thrust curve curvature")
    pwm_min: float = param(1000.0, unit="us", min=800.0, max=1500.0, doc="MOT_PWM_MIN")
    pwm_max: float = param(2000.0, unit="us", min=1500.0, max=2200.0, doc="MOT_PWM_MAX")
    yaw_headroom: float = param(
        200.0, unit="1/1000 of thrust", min=0.0, max=500.0, doc="MOT_YAW_HEADROOM: yaw always kept this much"
    )

    def __post_init__(self) -> None:
        validate(self)
        if self.spin_max <= self.spin_min:
            raise ValueError(f"MixerParams.spin_max = {self.spin_max!r} must exceed spin_min = {self.spin_min!r}")
        if self.spin_arm > self.spin_min:
            raise ValueError(f"MixerParams.spin_arm = {self.spin_arm!r} must not exceed spin_min = {self.spin_min!r}")
        if self.pwm_max <= self.pwm_min:
            raise ValueError(f"MixerParams.pwm_max = {self.pwm_max!r} must exceed pwm_min = {self.pwm_min!r}")

    def ardupilot_params(self) -> dict[str, float]:
        """The same values under their ArduPilot names (for the emulated parameter table)."""
        return {"MOT_" + f.name.upper(): float(getattr(self, f.name)) for f in dataclasses.fields(self)}


def thrust_curve(x: float, expo: float) -> float:
    """Thrust fraction for a linearised rotor command x in 0..1: (1 - e) x + e x^2."""
    return (1.0 - expo) * x + expo * x * x


def inverse_thrust_curve(thrust_fraction: float, expo: float) -> float:
    """x in 0..1 such that thrust_curve(x, expo) = thrust_fraction (clamped to 0..1), ArduPilot's formula."""
    t = 0.0 if thrust_fraction < 0.0 else 1.0 if thrust_fraction > 1.0 else thrust_fraction
    if expo == 0.0:
        return t
    a = 1.0 - expo
    return (-a + math.sqrt(a * a + 4.0 * expo * t)) / (2.0 * expo)


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


class QuadXMixer:
    """Axis demands -> four motor PWMs (pure: no state besides the parameters)."""

    __slots__ = ("params",)

    def __init__(self, params: MixerParams) -> None:
        self.params = params

    def thrust_to_pwm(self, thrust_fraction: float) -> float:
        """One motor's thrust fraction (0..1 of its maximum) -> PWM in microseconds."""
        p = self.params
        x = inverse_thrust_curve(thrust_fraction, p.thst_expo)
        return self.actuator_to_pwm(p.spin_min + (p.spin_max - p.spin_min) * x)

    def actuator_to_pwm(self, actuator: float) -> float:
        p = self.params
        return p.pwm_min + (p.pwm_max - p.pwm_min) * actuator

    def idle(self, spin_up_ratio: float) -> MixerOutput:
        """Armed but not spooled: every motor at spin_up_ratio * MOT_SPIN_ARM (0 gives MOT_PWM_MIN)."""
        if not math.isfinite(spin_up_ratio) or not 0.0 <= spin_up_ratio <= 1.0:
            raise ValueError(f"QuadXMixer.idle: spin_up_ratio = {spin_up_ratio!r} must lie in [0, 1]")
        pwm = self.actuator_to_pwm(spin_up_ratio * self.params.spin_arm)
        # Below MOT_SPIN_MIN a rotor makes no (modelled) thrust.
        return MixerOutput((pwm, pwm, pwm, pwm), (0.0, 0.0, 0.0, 0.0), True, True, True, True)

    def mix(
        self, demands: AxisDemands, armed: bool, spool: float, throttle_avg_max: float | None = None
    ) -> MixerOutput:
        """Mix normalized demands into PWMs.

        demands: roll/pitch/yaw in -1..1 (clamped), throttle 0..1 (fraction of maximum thrust); armed:
        False gives MOT_PWM_MIN on every motor; spool: 0..1, see the module docstring;
        throttle_avg_max: how far ArduPilot may raise the collective above the demand to keep
        attitude control (its `_throttle_avg_max`, 0..1); None = 1, attitude always wins.
        Non-finite demands raise ValueError (the caller must never send them to motors).
        """
        for name in ("roll", "pitch", "yaw", "throttle"):
            v = getattr(demands, name)
            if not math.isfinite(v):
                raise ValueError(f"QuadXMixer.mix: demands.{name} = {v!r} is not finite")
        if not math.isfinite(spool) or not 0.0 <= spool <= 1.0:
            raise ValueError(f"QuadXMixer.mix: spool = {spool!r} must lie in [0, 1]")
        p = self.params
        if not armed:
            pwm = p.pwm_min
            return MixerOutput((pwm, pwm, pwm, pwm), (0.0, 0.0, 0.0, 0.0), False, False, False, False)
        if spool == 0.0:
            return self.idle(1.0)

        roll = _clamp(demands.roll, -1.0, 1.0)
        pitch = _clamp(demands.pitch, -1.0, 1.0)
        yaw = _clamp(demands.yaw, -1.0, 1.0)
        throttle = demands.throttle
        throttle_max = spool  # ArduPilot's _throttle_thrust_max, ramped while spooling up
        lim_rp = lim_yaw = lim_lo = lim_hi = False
        if throttle <= 0.0:
            throttle, lim_lo = 0.0, True
        if throttle >= throttle_max:
            throttle, lim_hi = throttle_max, True
        avg_max = 1.0 if throttle_avg_max is None else throttle_avg_max
        if not math.isfinite(avg_max):
            raise ValueError(f"QuadXMixer.mix: throttle_avg_max = {avg_max!r} is not finite")
        avg_max = _clamp(avg_max, throttle, throttle_max)
        best_rpy = min(0.5, avg_max)

        # Roll and pitch first; the yaw each motor can still take around the best collective.
        rp = [roll * f[0] + pitch * f[1] for f in QUAD_X_FACTORS]
        yaw_allowed = 1.0
        for out, f in zip(rp, QUAD_X_FACTORS, strict=True):
            yf = f[2]
            if yaw * yf > 0.0:
                room = max(1.0 - (best_rpy + out), 0.0) / abs(yf)
            else:
                room = max(best_rpy + out, 0.0) / abs(yf)
            yaw_allowed = min(yaw_allowed, room)
        yaw_allowed = max(yaw_allowed, p.yaw_headroom * 0.001)
        if abs(yaw) > yaw_allowed:
            yaw = _clamp(yaw, -yaw_allowed, yaw_allowed)
            lim_yaw = True

        rpy = [out + yaw * f[2] for out, f in zip(rp, QUAD_X_FACTORS, strict=True)]
        rpy_low, rpy_high = min(rpy), max(rpy)
        scale = 1.0
        if rpy_high - rpy_low > 1.0:
            scale = 1.0 / (rpy_high - rpy_low)
        if avg_max + rpy_low < 0.0:
            scale = min(scale, -avg_max / rpy_low)
        rpy_low *= scale
        rpy_high *= scale
        best_rpy = -rpy_low
        thr_adj = throttle - best_rpy
        if scale < 1.0:
            lim_rp = lim_yaw = True
            if thr_adj > 0.0:
                lim_hi = True
            thr_adj = 0.0
        elif thr_adj < 0.0:
            # The collective cannot go as low as asked without losing roll/pitch/yaw.
            thr_adj = 0.0
            lim_lo = True
        elif thr_adj > 1.0 - (best_rpy + rpy_high):
            thr_adj = 1.0 - (best_rpy + rpy_high)
            lim_hi = True
        collective = best_rpy + thr_adj
        # Float round-off only: by construction every value already lies in 0..1.
        fractions = tuple(_clamp(collective + scale * v, 0.0, 1.0) for v in rpy)
        if spool < 1.0:
            lim_rp = lim_yaw = lim_lo = lim_hi = True
        pwm = tuple(self.thrust_to_pwm(t) for t in fractions)
        return MixerOutput(
            (pwm[0], pwm[1], pwm[2], pwm[3]),
            (fractions[0], fractions[1], fractions[2], fractions[3]),
            lim_rp,
            lim_yaw,
            lim_lo,
            lim_hi,
        )

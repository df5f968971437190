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
from sitl.autopilot.types import AxisDemands, MixerOutput, new_mixer_output

try:  # the compiled mixer (`_kernel.c`), built with the physics kernel where a C compiler is there
    from sitl.physics import _kernel as _compiled
except ImportError:  # not built: the Python `_mix_core`, same results
    _compiled = None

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

    __slots__ = ("_consts", "_consts_for", "params")

    def __init__(self, params: MixerParams) -> None:
        self.params = params
        self._consts_for: MixerParams | None = None  # the params `_consts` (`_mix_constants`) were taken from
        self._consts: tuple[float, ...] = ()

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
        self,
        demands: AxisDemands,
        armed: bool,
        spool: float,
        throttle_avg_max: float | None = None,
        lift_max: float = 1.0,
        v_filt: float = 1.0,
    ) -> MixerOutput:
        """Mix normalized demands into PWMs.

        demands: roll/pitch/yaw in -1..1 (clamped), throttle 0..1 (fraction of maximum thrust); armed:
        False gives MOT_PWM_MIN on every motor; spool: 0..1, see the module docstring;
        throttle_avg_max: how far ArduPilot may raise the collective above the demand to keep
        attitude control (its `_throttle_avg_max`, 0..1); None = 1, attitude always wins.
        lift_max, v_filt: ArduPilot's battery voltage compensation (`sitl.autopilot.voltage`): the demands
        are mixed scaled by 1 / lift_max (get_compensation_gain), each motor's thrust is lift_max times its
        mixed value and its linearised command is divided by v_filt; 1 and 1 = no compensation.
        Non-finite demands raise ValueError (the caller must never send them to motors).
        """
        _check_inputs(demands, spool)
        p = self.params
        if not armed:
            pwm = p.pwm_min
            return MixerOutput((pwm, pwm, pwm, pwm), (0.0, 0.0, 0.0, 0.0), False, False, False, False)
        if spool == 0.0:
            return self.idle(1.0)
        compensated = lift_max != 1.0 or v_filt != 1.0
        avg_max = 1.0 if throttle_avg_max is None else throttle_avg_max
        if compensated:
            if not (math.isfinite(lift_max) and math.isfinite(v_filt) and lift_max > 0.0 and v_filt > 0.0):
                raise ValueError(f"QuadXMixer.mix: lift_max = {lift_max!r}, v_filt = {v_filt!r} must be positive")
            if throttle_avg_max is not None:
                avg_max = throttle_avg_max * (1.0 / lift_max)
        if not math.isfinite(avg_max):
            raise ValueError(f"QuadXMixer.mix: throttle_avg_max = {avg_max!r} is not finite")
        if self._consts_for is not p:
            self._consts_for, self._consts = p, _mix_constants(p)
        return new_mixer_output(
            *_mix_core(
                demands.roll, demands.pitch, demands.yaw, demands.throttle, spool, avg_max, lift_max, v_filt,
                compensated, self._consts,
            )
        )  # fmt: skip


def _mix_constants(p: MixerParams) -> tuple[float, float, float, float, float, float]:
    """What `_mix_core` reads of the parameters: (yaw headroom as a fraction, MOT_THST_EXPO, MOT_SPIN_MIN, the spin
    span MOT_SPIN_MAX - MOT_SPIN_MIN, MOT_PWM_MIN, the PWM span MOT_PWM_MAX - MOT_PWM_MIN)."""
    return (p.yaw_headroom * 0.001, p.thst_expo, p.spin_min, p.spin_max - p.spin_min, p.pwm_min, p.pwm_max - p.pwm_min)


def _mix_core(
    roll: float,
    pitch: float,
    yaw: float,
    throttle: float,
    spool: float,
    avg_max: float,
    lift_max: float,
    v_filt: float,
    compensated: bool,
    consts: tuple[float, ...],
) -> tuple[tuple[float, ...], tuple[float, ...], bool, bool, bool, bool]:
    """QuadXMixer.mix once armed and spooling (spool > 0), the inputs checked: (PWMs, thrust fractions, limit_rp,
    limit_yaw, limit_lower, limit_upper). `avg_max`: throttle_avg_max (1 for None), already scaled by 1 / lift_max
    when `compensated` (lift_max or v_filt not 1); `consts`: `_mix_constants`."""
    # _clamp(v, -1, 1) on each axis; every max/min below is written as the comparison it makes.
    roll = -1.0 if roll < -1.0 else 1.0 if roll > 1.0 else roll
    pitch = -1.0 if pitch < -1.0 else 1.0 if pitch > 1.0 else pitch
    yaw = -1.0 if yaw < -1.0 else 1.0 if yaw > 1.0 else yaw
    throttle_max = spool  # ArduPilot's _throttle_thrust_max, ramped while spooling up
    if compensated:
        gain = 1.0 / lift_max
        roll, pitch, yaw = roll * gain, pitch * gain, yaw * gain
        throttle, throttle_max = throttle * gain, spool * gain
    lim_rp = lim_yaw = lim_lo = lim_hi = False
    if throttle <= 0.0:
        throttle, lim_lo = 0.0, True
    if throttle >= throttle_max:
        throttle, lim_hi = throttle_max, True
    avg_max = throttle if avg_max < throttle else throttle_max if avg_max > throttle_max else avg_max
    best_rpy = avg_max if avg_max < 0.5 else 0.5

    # Roll and pitch first; the yaw each motor can still take around the best collective.
    (r1, p1, y1), (r2, p2, y2), (r3, p3, y3), (r4, p4, y4) = QUAD_X_FACTORS
    rp = (roll * r1 + pitch * p1, roll * r2 + pitch * p2, roll * r3 + pitch * p3, roll * r4 + pitch * p4)
    yaw_allowed = _yaw_allowed(yaw, best_rpy, rp, consts[0])
    if abs(yaw) > yaw_allowed:
        yaw = -yaw_allowed if yaw < -yaw_allowed else yaw_allowed if yaw > yaw_allowed else yaw
        lim_yaw = True
    v = (rp[0] + yaw * y1, rp[1] + yaw * y2, rp[2] + yaw * y3, rp[3] + yaw * y4)
    scale, collective, lims = _desaturate(v, throttle, avg_max)
    if lims is not None:
        lim_rp, lim_yaw, lim_lo, lim_hi = lim_rp or lims[0], lim_yaw or lims[1], lim_lo or lims[2], lim_hi or lims[3]
    # Float round-off only: by construction every value already lies in 0..1.
    f1 = collective + scale * v[0]
    f2 = collective + scale * v[1]
    f3 = collective + scale * v[2]
    f4 = collective + scale * v[3]
    fractions = (
        0.0 if f1 < 0.0 else 1.0 if f1 > 1.0 else f1,
        0.0 if f2 < 0.0 else 1.0 if f2 > 1.0 else f2,
        0.0 if f3 < 0.0 else 1.0 if f3 > 1.0 else f3,
        0.0 if f4 < 0.0 else 1.0 if f4 > 1.0 else f4,
    )
    if spool < 1.0:
        lim_rp = lim_yaw = lim_lo = lim_hi = True
    if compensated:
        pwm, thrust = _compensated_pwm(fractions, lift_max, v_filt, consts)
        return pwm, thrust, lim_rp, lim_yaw, lim_lo, lim_hi
    return _pwm(fractions, consts), fractions, lim_rp, lim_yaw, lim_lo, lim_hi


def _pwm(fractions: tuple[float, float, float, float], consts: tuple[float, ...]) -> tuple[float, float, float, float]:
    """thrust_to_pwm (inverse_thrust_curve -> actuator_to_pwm) on each motor, written out (`consts`:
    `_mix_constants`)."""
    _, expo, spin_min, spin_span, pwm_min, pwm_span = consts
    t1, t2, t3, t4 = fractions
    if expo != 0.0:
        a = 1.0 - expo
        aa, e4, e2 = a * a, 4.0 * expo, 2.0 * expo
        sqrt = math.sqrt
        t1 = (-a + sqrt(aa + e4 * t1)) / e2
        t2 = (-a + sqrt(aa + e4 * t2)) / e2
        t3 = (-a + sqrt(aa + e4 * t3)) / e2
        t4 = (-a + sqrt(aa + e4 * t4)) / e2
    return (
        pwm_min + pwm_span * (spin_min + spin_span * t1),
        pwm_min + pwm_span * (spin_min + spin_span * t2),
        pwm_min + pwm_span * (spin_min + spin_span * t3),
        pwm_min + pwm_span * (spin_min + spin_span * t4),
    )


def _compensated_pwm(
    mixed: tuple[float, float, float, float], lift_max: float, v_filt: float, consts: tuple[float, ...]
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(PWMs, thrusts): thrust_to_actuator with the voltage scaling, thrust = lift_max * mixed,
    x = curve^-1(thrust) / v_filt (inverse_thrust_curve and actuator_to_pwm written out, the same arithmetic)."""
    _, expo, spin_min, span, pwm_min, pwm_span = consts
    a = 1.0 - expo
    aa, e4, e2 = a * a, 4.0 * expo, 2.0 * expo
    thrust = (lift_max * mixed[0], lift_max * mixed[1], lift_max * mixed[2], lift_max * mixed[3])
    pwm = []
    for t in thrust:
        t = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
        if expo != 0.0:
            t = (-a + math.sqrt(aa + e4 * t)) / e2
        x = t / v_filt
        pwm.append(pwm_min + pwm_span * (spin_min + span * (1.0 if 1.0 < x else x)))  # min(x, 1.0)
    return (pwm[0], pwm[1], pwm[2], pwm[3]), thrust


# The compiled `_mix_core` where the package built the kernel (sitl/physics/_kernel.c: the same arithmetic, bit for
# bit for finite inputs, tests/sitl/test_kernel.py); the Python one stays as the fallback and as _python_mix_core.
_python_mix_core = _mix_core
if _compiled is not None:
    _mix_core = _compiled.mix_core


def _check_inputs(demands: AxisDemands, spool: float) -> None:
    """ValueError for a non-finite demand or a spool outside [0, 1] (never sent to motors)."""
    isfinite = math.isfinite
    if not (
        isfinite(demands.roll) and isfinite(demands.pitch) and isfinite(demands.yaw) and isfinite(demands.throttle)
    ):
        for name in ("roll", "pitch", "yaw", "throttle"):
            v = getattr(demands, name)
            if not isfinite(v):
                raise ValueError(f"QuadXMixer.mix: demands.{name} = {v!r} is not finite")
    if not isfinite(spool) or not 0.0 <= spool <= 1.0:
        raise ValueError(f"QuadXMixer.mix: spool = {spool!r} must lie in [0, 1]")


def _yaw_allowed(yaw: float, best_rpy: float, rp: tuple[float, float, float, float], headroom: float) -> float:
    """The yaw the motors can still take around the best collective: per motor the room its roll-and-pitch output
    leaves in the yaw demand's direction over |its yaw factor|, the least of the four, at least the headroom."""
    allowed = 1.0
    for rpi, (_, _, yi) in zip(rp, QUAD_X_FACTORS, strict=True):
        room = 1.0 - (best_rpy + rpi) if yaw * yi > 0.0 else best_rpy + rpi
        room = (0.0 if 0.0 > room else room) / abs(yi)
        allowed = room if room < allowed else allowed
    return headroom if headroom > allowed else allowed


def _desaturate(
    v: tuple[float, float, float, float], throttle: float, avg_max: float
) -> tuple[float, float, tuple[bool, bool, bool, bool] | None]:
    """(the roll-pitch-yaw scale, the collective, the limits it sets or None): ArduPilot's output_armed_stabilizing
    after the yaw: the attitude outputs scaled into 0..1 around the best collective, the throttle adjusted."""
    # min() / max() of the four, keeping the first of equal values as they do
    rpy_low = v[0]
    rpy_high = v[0]
    for x in v[1:]:
        if x < rpy_low:
            rpy_low = x
        if x > rpy_high:
            rpy_high = x
    scale = 1.0
    if rpy_high - rpy_low > 1.0:
        scale = 1.0 / (rpy_high - rpy_low)
    if avg_max + rpy_low < 0.0:
        s = -avg_max / rpy_low
        scale = s if s < scale else scale
    rpy_low *= scale
    rpy_high *= scale
    best_rpy = -rpy_low
    thr_adj = throttle - best_rpy
    lims = None
    if scale < 1.0:
        lims = (True, True, False, thr_adj > 0.0)
        thr_adj = 0.0
    elif thr_adj < 0.0:
        # The collective cannot go as low as asked without losing roll/pitch/yaw.
        thr_adj = 0.0
        lims = (False, False, True, False)
    elif thr_adj > 1.0 - (best_rpy + rpy_high):
        thr_adj = 1.0 - (best_rpy + rpy_high)
        lims = (False, False, False, True)
    return scale, best_rpy + thr_adj, lims

"""Collective thrust in newtons <-> the autopilot's normalized throttle, and its calibration in hover.

Two models (`ThrustModelParams.kind`):

- "linear": thrust = scale * weight * throttle / hover_throttle. ArduPilot linearises thrust in its mixer
  (the MOT_THST_EXPO inverse is applied per motor), so the normalized thrust of SET_ATTITUDE_TARGET is
  proportional to thrust; PX4 likewise with its THR_MDL_FAC set. The SITL's x680 preset: 4 x 12 N at
  throttle 1, 1.8 kg -> hover at 17.65 / 48 = 0.368.
- "expo": thrust = scale * thrust_max * ((1 - e) x + e x^2) for actuator x (ArduPilot's MOT_THST_EXPO curve),
  for an autopilot that passes the throttle to the motors without linearising.

`scale` is the thrust-model correction (1.0 = as configured): the real vehicle makes `scale` times the
configured thrust at a given throttle. `HoverCalibrator` measures it in a steady hover.

Throttle here is what makes the thrust along the body axis. An autopilot that applies angle boost
(ArduPilot's z controller divides by the tilt cosine) needs it pre-multiplied by that cosine:
`ThrustModel.throttle_for_autopilot`.

Pure: no clock, no I/O; time is an input.
"""

from __future__ import annotations

import collections
import dataclasses
import math

from companion.control.params import param, validate

THRUST_MODEL_KINDS: tuple[str, ...] = ("linear", "expo")
GRAVITY_M_S2 = 9.80665
# ArduPilot's get_throttle_boosted: the boost factor is 1 / max(cos_tilt, 0.1) and fades to zero below
# cos_tilt = 0.1 (nearly inverted) through constrain(10 cos_tilt, 0, 1).
ANGLE_BOOST_COS_MIN = 0.1
ANGLE_BOOST_FADE_GAIN = 10.0
_TIME_EPS_S = 1e-9  # float round-off on sums of control periods


@dataclasses.dataclass(frozen=True, slots=True)
class ThrustModelParams:
    """How the autopilot's normalized throttle (0..1) maps to collective thrust."""

    kind: str = "linear"  # "linear" (ArduPilot / PX4 linearise) or "expo" (MOT_THST_EXPO curve, no linearising)
    hover_throttle: float = param(
        0.37,
        unit="-",
        min=0.05,
        max=0.9,
        doc="linear: normalized throttle at hover with the configured weight (x680 SITL: 0.368)",
    )
    expo: float = param(
        0.65, unit="-", min=0.0, max=1.0, doc="expo: MOT_THST_EXPO-like curvature of thrust in actuator"
    )
    thrust_max_n: float = param(
        48.0, unit="N", min=0.1, max=10000.0, doc="expo: total thrust at throttle 1 (x680: 4 x 12 N)"
    )
    throttle_min: float = param(0.0, unit="-", min=0.0, max=1.0, doc="lowest throttle ever sent")
    throttle_max: float = param(0.9, unit="-", min=0.0, max=1.0, doc="highest throttle ever sent")

    def __post_init__(self) -> None:
        if self.kind not in THRUST_MODEL_KINDS:
            raise ValueError(f"ThrustModelParams.kind = {self.kind!r}; allowed: {', '.join(THRUST_MODEL_KINDS)}")
        validate(self)
        if self.throttle_max <= self.throttle_min:
            raise ValueError(
                f"ThrustModelParams.throttle_max = {self.throttle_max!r} must exceed throttle_min = "
                f"{self.throttle_min!r}"
            )


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def _require_finite(where: str, name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{where}: {name} = {value!r} is not finite")


@dataclasses.dataclass(frozen=True, slots=True)
class ThrustModel:
    """Thrust (N, along the body axis, >= 0 up the thrust direction) <-> normalized throttle.

    weight_n: the configured vehicle weight m g (N); the linear model's hover point.
    scale: real thrust / configured thrust at the same throttle (hover calibration sets it).
    """

    params: ThrustModelParams
    weight_n: float
    scale: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.params, ThrustModelParams):
            raise ValueError("ThrustModel.params must be a ThrustModelParams")
        if not math.isfinite(self.weight_n) or self.weight_n <= 0.0:
            raise ValueError(f"ThrustModel.weight_n = {self.weight_n!r} must be a positive number of newtons")
        if not math.isfinite(self.scale) or self.scale <= 0.0:
            raise ValueError(f"ThrustModel.scale = {self.scale!r} must be positive")

    @classmethod
    def for_mass(cls, params: ThrustModelParams, mass_kg: float, scale: float = 1.0) -> ThrustModel:
        return cls(params, mass_kg * GRAVITY_M_S2, scale)

    def with_scale(self, scale: float) -> ThrustModel:
        return dataclasses.replace(self, scale=scale)

    def nominal_thrust_n(self, throttle: float) -> float:
        """Thrust (N) of the configured model (scale 1) at `throttle` (taken in 0..1)."""
        _require_finite("ThrustModel.nominal_thrust_n", "throttle", throttle)
        x = _clamp(throttle, 0.0, 1.0)
        p = self.params
        if p.kind == "linear":
            return self.weight_n * x / p.hover_throttle
        e = p.expo
        return p.thrust_max_n * ((1.0 - e) * x + e * x * x)

    def thrust_n(self, throttle: float) -> float:
        """Thrust (N) the vehicle makes at `throttle` (0..1), correction included."""
        return self.scale * self.nominal_thrust_n(throttle)

    def throttle_unclamped(self, thrust_n: float) -> float:
        """Throttle for `thrust_n` before the throttle_min/max clamps (linear: may exceed 0..1; expo: >= 0)."""
        _require_finite("ThrustModel.throttle", "thrust_n", thrust_n)
        p = self.params
        if p.kind == "linear":
            return thrust_n * p.hover_throttle / (self.scale * self.weight_n)
        frac = thrust_n / (self.scale * p.thrust_max_n)
        if frac <= 0.0:
            return 0.0
        e = p.expo
        if e == 0.0:
            return frac
        a = 1.0 - e
        # root in x >= 0 of e x^2 + (1 - e) x - frac = 0 (ArduPilot's form of the inverse)
        return (-a + math.sqrt(a * a + 4.0 * e * frac)) / (2.0 * e)

    def throttle(self, thrust_n: float) -> float:
        """Throttle (throttle_min..throttle_max) for `thrust_n` (N) along the body axis."""
        p = self.params
        return _clamp(self.throttle_unclamped(thrust_n), p.throttle_min, p.throttle_max)

    def throttle_for_autopilot(self, thrust_n: float, tilt_cos: float, angle_boost: bool) -> float:
        """The throttle to send so that the vehicle makes `thrust_n` along its body axis.

        tilt_cos: cosine of the body z axis' angle from vertical, as the autopilot computes its boost (-1..1).
        angle_boost: True for ArduPilot GUIDED_NOGPS with thrust (it divides the throttle by max(tilt_cos, 0.1)
        and fades the output to 0 below tilt_cos 0.1); False for PX4 (thrust passed through).
        With boost the throttle is pre-multiplied by the cosine so the two cancel. Clamped to
        throttle_min..throttle_max; where the autopilot makes no thrust at all (tilt_cos <= 0) the result is
        throttle_min.
        """
        _require_finite("ThrustModel.throttle_for_autopilot", "tilt_cos", tilt_cos)
        if abs(tilt_cos) > 1.0 + 1e-9:
            raise ValueError(f"ThrustModel.throttle_for_autopilot: tilt_cos = {tilt_cos!r} must lie in [-1, 1]")
        p = self.params
        if not angle_boost:
            return self.throttle(thrust_n)
        fade = _clamp(ANGLE_BOOST_FADE_GAIN * tilt_cos, 0.0, 1.0)
        if fade == 0.0:
            return p.throttle_min
        boost_cos = _clamp(tilt_cos, ANGLE_BOOST_COS_MIN, 1.0)
        return _clamp(self.throttle_unclamped(thrust_n) * boost_cos / fade, p.throttle_min, p.throttle_max)


@dataclasses.dataclass(frozen=True, slots=True)
class HoverCalibrationParams:
    """When a hover counts as steady enough to calibrate the thrust model."""

    window_s: float = param(2.0, unit="s", min=0.2, max=60.0, doc="steady hover needed for one calibration")
    vz_max_m_s: float = param(
        0.1, unit="m/s", min=0.0, max=1.0, doc="|vertical speed| limit while steady (window mean accel <= 2 vz/T)"
    )
    tilt_max_deg: float = param(5.0, unit="deg", min=0.0, max=30.0, doc="tilt limit while steady")
    throttle_band: float = param(
        0.1, unit="-", min=0.0, max=1.0, doc="(max - min) / mean of the throttle over the window, at most"
    )
    max_gap_s: float = param(0.2, unit="s", min=0.0, max=5.0, doc="a longer gap between samples restarts")
    timeout_s: float = param(15.0, unit="s", min=0.5, max=600.0, doc="give up without a steady window after")
    scale_min: float = param(0.5, unit="-", min=0.01, max=1.0, doc="smallest plausible thrust correction")
    scale_max: float = param(1.5, unit="-", min=1.0, max=100.0, doc="largest plausible thrust correction")

    def __post_init__(self) -> None:
        validate(self)
        if self.timeout_s < self.window_s:
            raise ValueError(
                f"HoverCalibrationParams.timeout_s = {self.timeout_s!r} must be at least window_s = {self.window_s!r}"
            )


@dataclasses.dataclass(frozen=True, slots=True)
class HoverCalibration:
    """A successful calibration: `model` is the corrected thrust model, model.throttle(weight) = hover_throttle."""

    hover_throttle: float  # throttle that holds the weight along the body axis, level (corrected model)
    scale: float  # real / configured thrust at the same throttle
    samples: int
    duration_s: float
    thrust_cmd_mean_n: float  # what the controller commanded on average (the configured model's belief)
    model: ThrustModel


@dataclasses.dataclass(frozen=True, slots=True)
class HoverCalibrationRefused:
    reason: str
    t_s: float


@dataclasses.dataclass(frozen=True, slots=True)
class _Sample:
    t_s: float
    throttle: float
    thrust_cmd_n: float
    scale: float  # this sample's thrust correction estimate


class HoverCalibrator:
    """Measures the thrust-model correction while the vehicle hovers steadily.

    Feed `update()` once per control cycle. In a steady hover (|vz| and tilt small, no vertical acceleration
    beyond what |vz| < vz_max over the window allows) the body-axis thrust is weight / cos(tilt), so each
    sample gives scale = weight / (cos(tilt) * nominal_thrust(throttle)); their mean over a steady window of
    `window_s` is the result. Any unsteady sample restarts the window; a window whose throttle wanders more
    than `throttle_band` slides on. The outcome (calibration or refusal) is latched until `reset()`.
    """

    __slots__ = ("_first_t_s", "_last_t_s", "_outcome", "_samples", "last_reason", "model", "params")

    def __init__(self, model: ThrustModel, params: HoverCalibrationParams) -> None:
        self.model = model
        self.params = params
        self._samples: collections.deque[_Sample] = collections.deque()
        self._first_t_s: float | None = None
        self._last_t_s: float | None = None
        self._outcome: HoverCalibration | HoverCalibrationRefused | None = None
        self.last_reason = "no samples yet"  # why the current window (re)started, for progress messages

    def reset(self) -> None:
        self._samples.clear()
        self._first_t_s = self._last_t_s = None
        self._outcome = None
        self.last_reason = "no samples yet"

    @property
    def steady_s(self) -> float:
        """How long the current window has been steady (s), for progress messages."""
        s = self._samples
        return s[-1].t_s - s[0].t_s if s else 0.0

    @property
    def outcome(self) -> HoverCalibration | HoverCalibrationRefused | None:
        return self._outcome

    def _restart(self, reason: str) -> None:
        self._samples.clear()
        self.last_reason = reason

    def _unsteady_reason(self, throttle_cmd: float, thrust_cmd_n: float, vz_m_s: float, tilt_rad: float) -> str:
        p = self.params
        for name, v in (("throttle_cmd", throttle_cmd), ("thrust_cmd_n", thrust_cmd_n), ("vz_m_s", vz_m_s)):
            if not math.isfinite(v):
                return f"{name} = {v!r} is not finite"
        if not math.isfinite(tilt_rad):
            return f"tilt_rad = {tilt_rad!r} is not finite"
        if abs(vz_m_s) > p.vz_max_m_s:
            return f"|vz| = {abs(vz_m_s):.3f} m/s above {p.vz_max_m_s:g} m/s"
        tilt_deg = math.degrees(abs(tilt_rad))
        if tilt_deg > p.tilt_max_deg:
            return f"tilt = {tilt_deg:.2f} deg above {p.tilt_max_deg:g} deg"
        mp = self.model.params
        if throttle_cmd <= mp.throttle_min or throttle_cmd >= mp.throttle_max:
            return f"throttle_cmd = {throttle_cmd:.3f} saturated at {mp.throttle_min:g}..{mp.throttle_max:g}"
        return ""

    def update(
        self, t_s: float, throttle_cmd: float, thrust_cmd_n: float, vz_m_s: float, tilt_rad: float
    ) -> HoverCalibration | HoverCalibrationRefused | None:
        """One control cycle's sample; None while still collecting, else the (latched) outcome.

        t_s: time of the sample (s, any monotonic clock); throttle_cmd: throttle (0..1) for the body-axis
        thrust, before any angle-boost pre-multiplication; thrust_cmd_n: the thrust (N) the controller
        asked for; vz_m_s: vertical speed (either sign convention, only |vz| is used); tilt_rad: angle of
        the body z axis from vertical.
        """
        if self._outcome is not None:
            return self._outcome
        p = self.params
        if not math.isfinite(t_s):
            self._restart(f"t_s = {t_s!r} is not finite")
            return None
        if self._first_t_s is None:
            self._first_t_s = t_s
        last = self._last_t_s
        if last is not None and t_s <= last:
            # no news (a cycle on the same sample: a deadline cycle, a duplicated frame): the window is kept
            return None
        self._last_t_s = t_s
        reason = self._unsteady_reason(throttle_cmd, thrust_cmd_n, vz_m_s, tilt_rad)
        if not reason and last is not None and t_s - last > p.max_gap_s + _TIME_EPS_S:
            reason = f"time step {t_s - last:.3f} s outside (0, {p.max_gap_s:g}] s"
        if reason:
            self._restart(reason)
        else:
            cos_tilt = math.cos(tilt_rad)
            nominal = self.model.nominal_thrust_n(throttle_cmd)
            scale = self.model.weight_n / (cos_tilt * nominal) if nominal > 0.0 else math.inf
            self._samples.append(_Sample(t_s, throttle_cmd, thrust_cmd_n, scale))
            self._slide()
            outcome = self._try_finish()
            if outcome is not None:
                self._outcome = outcome
                return outcome
        if t_s - self._first_t_s >= p.timeout_s - _TIME_EPS_S:
            self._outcome = HoverCalibrationRefused(
                f"no steady hover of {p.window_s:g} s within {p.timeout_s:g} s (last: {self.last_reason})", t_s
            )
            return self._outcome
        return None

    def _slide(self) -> None:
        """Drop the oldest samples while the window's throttle spread exceeds the band."""
        p = self.params
        s = self._samples
        while len(s) > 1:
            lo = min(x.throttle for x in s)
            hi = max(x.throttle for x in s)
            mean = sum(x.throttle for x in s) / len(s)
            if hi - lo <= p.throttle_band * mean:
                return
            s.popleft()
            self.last_reason = f"throttle spread {hi - lo:.3f} above {p.throttle_band:g} of the mean {mean:.3f}"

    def _try_finish(self) -> HoverCalibration | HoverCalibrationRefused | None:
        p = self.params
        s = self._samples
        duration = s[-1].t_s - s[0].t_s
        if duration < p.window_s - _TIME_EPS_S:
            return None
        n = len(s)
        scale = sum(x.scale for x in s) / n
        t_s = s[-1].t_s
        if not math.isfinite(scale) or not p.scale_min <= scale <= p.scale_max:
            return HoverCalibrationRefused(
                f"implausible thrust correction {scale:.3f} (outside {p.scale_min:g}..{p.scale_max:g}): "
                f"check the configured mass, hover_throttle / thrust_max_n and the thrust model kind",
                t_s,
            )
        corrected = self.model.with_scale(scale)
        mp = corrected.params
        hover = corrected.throttle_unclamped(corrected.weight_n)
        if not mp.throttle_min < hover < mp.throttle_max:
            return HoverCalibrationRefused(
                f"corrected hover throttle {hover:.3f} outside {mp.throttle_min:g}..{mp.throttle_max:g}", t_s
            )
        thrust_mean = sum(x.thrust_cmd_n for x in s) / n
        return HoverCalibration(hover, scale, n, duration, thrust_mean, corrected)

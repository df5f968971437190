"""Wind (mean + Gauss-Markov turbulence + 1-cos gusts), the fan beside the target, the paper's disturbance.

All randomness comes from seeded numpy Generators handed in by the world, drawn in blocks (a Python
float list) so the 1 kHz step does not pay one numpy call per number.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from companion.control.frames import mission_to_ned
from companion.control.params import param, validate
from sitl.physics.presets import as_vec3, check_bool
from sitl.physics.types import Vec3

_BLOCK = 4096
# Paper Sec. 5.1 disturbance: position 10 rand + 10 cos(0.1 t) (m/s^2), attitude 5 rand + 5 sin(0.1 t) (rad/s^2)
PAPER_POS_AMPLITUDE_M_S2 = 10.0
PAPER_ATT_AMPLITUDE_RAD_S2 = 5.0
PAPER_FREQUENCY_RAD_S = 0.1
# A free jet widens by about 0.2 m in radius per metre downstream (half-angle ~11 deg)
FAN_JET_SPREAD = 0.2


class _BlockStream:
    """Numbers from a Generator, drawn in blocks of `_BLOCK` (the same sequence as drawing one at a time)."""

    __slots__ = ("_buf", "_i", "_rng")

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._buf: list[float] = []
        self._i = 0

    def _draw(self) -> list[float]:
        raise NotImplementedError

    def next(self) -> float:
        if self._i >= len(self._buf):
            self._buf = self._draw()
            self._i = 0
        v = self._buf[self._i]
        self._i += 1
        return v

    def take6(self) -> list[float]:
        """The next six numbers (as six `next` calls give them)."""
        i = self._i
        if i + 6 <= len(self._buf):
            self._i = i + 6
            return self._buf[i : i + 6]
        return [self.next() for _ in range(6)]


class NormalStream(_BlockStream):
    """Standard normal numbers."""

    __slots__ = ()

    def _draw(self) -> list[float]:
        return self._rng.standard_normal(_BLOCK).tolist()


class UniformStream(_BlockStream):
    """Uniform numbers in [0, 1)."""

    __slots__ = ()

    def _draw(self) -> list[float]:
        return self._rng.random(_BLOCK).tolist()


@dataclasses.dataclass(frozen=True, slots=True)
class WindParams:
    """Ambient wind: mean + first-order Gauss-Markov turbulence per axis + discrete 1-cos gusts."""

    mean_ned_m_s: Vec3 = (0.0, 0.0, 0.0)
    turbulence_std_m_s: float = param(0.0, unit="m/s", min=0.0, doc="turbulence 1-sigma per axis (0 = off)")
    turbulence_time_constant_s: float = param(
        2.0, unit="s", min=0.0, min_exclusive=True, doc="turbulence correlation time"
    )
    gust_max_m_s: float = param(0.0, unit="m/s", min=0.0, doc="largest gust peak (0 = no gusts)")
    gust_interval_mean_s: float = param(
        10.0, unit="s", min=0.0, min_exclusive=True, doc="mean time between gusts (exponential)"
    )
    gust_duration_s: float = param(2.0, unit="s", min=0.0, min_exclusive=True, doc="length of one 1-cos gust")

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean_ned_m_s", as_vec3("WindParams", "mean_ned_m_s", self.mean_ned_m_s))
        validate(self)


@dataclasses.dataclass(frozen=True, slots=True)
class FanParams:
    """A fan beside the target (the paper's experiment): a pulsing jet decaying downstream."""

    enabled: bool = False
    position_ned_m: Vec3 = (3.0, 1.5, -1.0)  # 1.5 m east of the default target
    direction_ned: Vec3 = (0.0, -1.0, 0.0)  # blowing west, across the approach
    speed_m_s: float = param(5.0, unit="m/s", min=0.0, doc="jet speed at the outlet (a floor fan: 3-6 m/s)")
    decay_length_m: float = param(
        1.0, unit="m", min=0.0, min_exclusive=True, doc="speed halves this far downstream: U0 / (1 + s / L)"
    )
    radius_m: float = param(0.25, unit="m", min=0.0, min_exclusive=True, doc="jet radius at the outlet")
    pulse_period_s: float = param(2.0, unit="s", min=0.0, min_exclusive=True, doc="period of the pulsing")
    pulse_depth: float = param(0.5, unit="-", min=0.0, max=1.0, doc="speed dips to (1 - depth) of full")

    def __post_init__(self) -> None:
        check_bool("FanParams", "enabled", self.enabled)
        object.__setattr__(self, "position_ned_m", as_vec3("FanParams", "position_ned_m", self.position_ned_m))
        d = as_vec3("FanParams", "direction_ned", self.direction_ned)
        n = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        if n < 1e-9:
            raise ValueError(f"FanParams.direction_ned = {self.direction_ned!r} must be a non-zero vector")
        object.__setattr__(self, "direction_ned", (d[0] / n, d[1] / n, d[2] / n))
        validate(self)


@dataclasses.dataclass(frozen=True, slots=True)
class PaperDisturbanceParams:
    """The paper's Sec. 5.1 disturbance, scaled (0 = off, 1 = the paper's magnitude)."""

    scale: float = param(0.0, unit="-", min=0.0, max=100.0, doc="multiplies the paper's disturbance; 0 = off")

    def __post_init__(self) -> None:
        validate(self)


def fan_wind_ned(fan: FanParams, t_s: float, px: float, py: float, pz: float) -> Vec3:
    """Fan jet velocity at a point (NED, m/s): U0 / (1 + s/L) * exp(-(rho/w)^2) * pulse(t), zero behind it."""
    rx, ry, rz = px - fan.position_ned_m[0], py - fan.position_ned_m[1], pz - fan.position_ned_m[2]
    dx, dy, dz = fan.direction_ned
    s = rx * dx + ry * dy + rz * dz
    if s <= 0.0:
        return (0.0, 0.0, 0.0)
    rho2 = max(rx * rx + ry * ry + rz * rz - s * s, 0.0)
    w = fan.radius_m + FAN_JET_SPREAD * s
    pulse = 1.0 - fan.pulse_depth * 0.5 * (1.0 - math.cos(2.0 * math.pi * t_s / fan.pulse_period_s))
    u = fan.speed_m_s / (1.0 + s / fan.decay_length_m) * math.exp(-rho2 / (w * w)) * pulse
    return (u * dx, u * dy, u * dz)


def paper_disturbance(
    t_s: float, rand6: tuple[float, float, float, float, float, float], scale: float, azimuth_rad: float
) -> tuple[Vec3, Vec3]:
    """The paper's disturbances as (d_p in NED m/s^2, d_att in body FRD rad/s^2), with the paper's sign
    (the plant subtracts them: m p'' = ... - m d_p, I w' = ... - I d_att).

    Position: d = 10 rand + 10 cos(0.1 t) per mission axis, converted to NED. Attitude: d = 5 rand +
    5 sin(0.1 t) per mission (FLU) body axis, converted to FRD (p, -q, -r).
    """
    cp = PAPER_POS_AMPLITUDE_M_S2 * math.cos(PAPER_FREQUENCY_RAD_S * t_s)
    sa = PAPER_ATT_AMPLITUDE_RAD_S2 * math.sin(PAPER_FREQUENCY_RAD_S * t_s)
    dm = tuple(scale * (PAPER_POS_AMPLITUDE_M_S2 * rand6[i] + cp) for i in range(3))
    da = tuple(scale * (PAPER_ATT_AMPLITUDE_RAD_S2 * rand6[3 + i] + sa) for i in range(3))
    dp_ned = mission_to_ned((dm[0], dm[1], dm[2]), azimuth_rad)
    return dp_ned, (da[0], -da[1], -da[2])


class Environment:
    """The air and the disturbances, advanced once per physics step."""

    def __init__(
        self,
        wind: WindParams,
        fan: FanParams,
        paper: PaperDisturbanceParams,
        azimuth_rad: float,
        dt_s: float,
        rng_turbulence: np.random.Generator,
        rng_gust: np.random.Generator,
        rng_paper: np.random.Generator,
    ) -> None:
        self._wind = wind
        self._fan = fan
        self._paper_scale = paper.scale
        self._azimuth = azimuth_rad
        self._normal = NormalStream(rng_turbulence)
        self._uniform = UniformStream(rng_paper)
        self._rng_gust = rng_gust
        self._gm_a = math.exp(-dt_s / wind.turbulence_time_constant_s)
        self._gm_b = wind.turbulence_std_m_s * math.sqrt(1.0 - self._gm_a * self._gm_a)
        # start the turbulence in its stationary distribution so it has no warm-up transient
        s = wind.turbulence_std_m_s
        self._turb = [s * self._normal.next(), s * self._normal.next(), s * self._normal.next()] if s > 0.0 else None
        self._gust_start = self._draw_gust_interval(0.0) if wind.gust_max_m_s > 0.0 else math.inf
        self._gust_active = False
        self._gust_amp = 0.0
        self._gust_dir = (1.0, 0.0, 0.0)
        self.wind_ned_m_s: Vec3 = wind.mean_ned_m_s
        self.paper_accel_ned_m_s2: Vec3 = (0.0, 0.0, 0.0)
        self.paper_ang_accel_frd_rad_s2: Vec3 = (0.0, 0.0, 0.0)
        # nothing random, nothing moving: `update` would leave everything as it is (the caller may skip it)
        self.steady = (
            self._turb is None and self._gust_start == math.inf and not fan.enabled and self._paper_scale <= 0.0
        )

    def _draw_gust_interval(self, after_s: float) -> float:
        return after_s + float(self._rng_gust.exponential(self._wind.gust_interval_mean_s))

    def update(self, t_s: float, pos_ned_m: Vec3) -> None:
        """Advance the random processes by one step and evaluate the wind at the vehicle for time `t_s`."""
        w = self._wind
        wx, wy, wz = w.mean_ned_m_s
        if self._turb is not None:
            a, b, n, tb = self._gm_a, self._gm_b, self._normal, self._turb
            tb[0] = a * tb[0] + b * n.next()
            tb[1] = a * tb[1] + b * n.next()
            tb[2] = a * tb[2] + b * n.next()
            wx, wy, wz = wx + tb[0], wy + tb[1], wz + tb[2]
        if t_s >= self._gust_start:
            if not self._gust_active:
                # a new gust: random peak up to the maximum, random horizontal direction
                heading = float(self._rng_gust.uniform(0.0, 2.0 * math.pi))
                self._gust_amp = float(self._rng_gust.uniform(0.0, w.gust_max_m_s))
                self._gust_dir = (math.cos(heading), math.sin(heading), 0.0)
                self._gust_active = True
            tau = (t_s - self._gust_start) / w.gust_duration_s
            if tau >= 1.0:
                self._gust_active = False
                self._gust_start = self._draw_gust_interval(t_s)
            else:
                g = 0.5 * self._gust_amp * (1.0 - math.cos(2.0 * math.pi * tau))
                wx, wy, wz = wx + g * self._gust_dir[0], wy + g * self._gust_dir[1], wz + g * self._gust_dir[2]
        if self._fan.enabled:
            fx, fy, fz = fan_wind_ned(self._fan, t_s, pos_ned_m[0], pos_ned_m[1], pos_ned_m[2])
            wx, wy, wz = wx + fx, wy + fy, wz + fz
        self.wind_ned_m_s = (wx, wy, wz)
        if self._paper_scale > 0.0:
            u = self._uniform
            rand6 = (u.next(), u.next(), u.next(), u.next(), u.next(), u.next())
            self.paper_accel_ned_m_s2, self.paper_ang_accel_frd_rad_s2 = paper_disturbance(
                t_s, rand6, self._paper_scale, self._azimuth
            )

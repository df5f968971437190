"""What the flight controller sees: sampled, delayed, noisy copies of the true state.

Each sensor samples the true state at its own rate (on the first physics step at or after each
sample time), adds noise from its own seeded Generator, and makes the sample visible once
`stamp + delay <= now`. Queries return the latest sample that has arrived. The initial state is
sampled at construction and is available at once, so a query never comes back empty.

Attitude noise is a small random rotation (rotation vector ~ N(0, sigma^2) per body axis) applied
on the body side of the true quaternion; gyro and motion-capture noise are additive and white.
The load cell measures the axial force along the arm at the tip, positive = pushing.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence

import numpy as np

from sitl.physics.environment import NormalStream
from sitl.physics.presets import SensorParams
from sitl.physics.types import (
    AttitudeSample,
    LoadCellSample,
    PositionSample,
    Quat,
    Vec3,
    new_attitude_sample,
    new_position_sample,
)

_EPS_S = 1e-9  # scheduling tolerance against float round-off of k * period


class _Channel:
    """One sampled, delayed stream."""

    __slots__ = ("_count", "_delay", "_pending", "_period", "deliver_s", "latest", "next_s")

    def __init__(self, rate_hz: float, delay_s: float, first: object) -> None:
        self._period = 1.0 / rate_hz
        self._delay = delay_s
        self._count = 1
        self.next_s = self._period
        self._pending: collections.deque[tuple[float, object]] = collections.deque()
        self.deliver_s = math.inf  # when the oldest pending sample arrives (stamp + delay; inf: none pending)
        self.latest = first

    def due(self, now_s: float) -> bool:
        return now_s + _EPS_S >= self.next_s

    def push(self, stamp_s: float, sample: object) -> None:
        p = self._pending
        if not p:
            self.deliver_s = stamp_s + self._delay
        p.append((stamp_s, sample))
        # the next sample time after `stamp_s` on the k * period grid
        while self.next_s <= stamp_s + _EPS_S:
            self._count += 1
            self.next_s = self._count * self._period

    def deliver(self, now_s: float) -> None:
        """Make the samples that have arrived by `now_s` visible (the caller may skip it while
        `now_s + _EPS_S < deliver_s`: nothing arrives before then)."""
        p = self._pending
        while p and p[0][0] + self._delay <= now_s + _EPS_S:
            self.latest = p.popleft()[1]
        self.deliver_s = p[0][0] + self._delay if p else math.inf


class Sensors:
    """Attitude + gyro, motion-capture position + velocity, and an optional tip load cell."""

    def __init__(
        self,
        params: SensorParams,
        load_cell_fitted: bool,
        rng_attitude: np.random.Generator,
        rng_position: np.random.Generator,
        rng_load_cell: np.random.Generator,
        q_wxyz: Quat,
        omega_frd_rad_s: Vec3,
        pos_ned_m: Vec3,
        vel_ned_m_s: Vec3,
        axial_force_n: float,
    ) -> None:
        self._p = params
        self._n_att = NormalStream(rng_attitude)
        self._n_pos = NormalStream(rng_position)
        self._n_load = NormalStream(rng_load_cell)
        self._att = _Channel(
            params.attitude_rate_hz, params.attitude_delay_s, AttitudeSample(0.0, q_wxyz, omega_frd_rad_s)
        )
        self._pos = _Channel(
            params.position_rate_hz, params.position_delay_s, PositionSample(0.0, pos_ned_m, vel_ned_m_s)
        )
        self._load = (
            _Channel(params.load_cell_rate_hz, params.load_cell_delay_s, self._load_sample(0.0, axial_force_n))
            if load_cell_fitted
            else None
        )

    def _load_sample(self, t_s: float, axial_force_n: float) -> LoadCellSample:
        p = self._p
        return LoadCellSample(t_s, axial_force_n + p.load_cell_bias_n + p.load_cell_noise_n * self._n_load.next())

    def update(
        self, t_s: float, q: Quat, omega: Vec3, pos: Vec3, vel: Vec3, axial_force_n: float | None = None
    ) -> None:
        """Sample whatever is due at `t_s` from the true state, then deliver what has arrived.

        `axial_force_n` is only read when the load cell is due (pass None when it is not fitted)."""
        self.update_from_state(t_s, [*pos, *vel, *q, *omega], axial_force_n)

    def update_from_state(self, t_s: float, s: Sequence[float], axial_force_n: float | None = None) -> None:
        """`update` from the rigid body's state vector `s` (NED position, NED velocity, q_wxyz, FRD rates): its
        parts are read only when a channel samples (attitude at 400 Hz, position at 100 Hz by default), so the
        1 kHz physics step builds no tuples in between."""
        p = self._p
        att = self._att
        due_t = t_s + _EPS_S  # `_Channel.due`, inlined: compared with each channel's next sample time
        if due_t >= att.next_s:
            sa = p.attitude_noise_rad
            n0, n1, n2, n3, n4, n5 = self._n_att.take6()
            ex, ey, ez = sa * n0, sa * n1, sa * n2
            # q * dq, dq = small rotation by (ex, ey, ez) in the body frame
            dw, dx, dy, dz = 1.0, 0.5 * ex, 0.5 * ey, 0.5 * ez
            inv = 1.0 / math.sqrt(dw * dw + dx * dx + dy * dy + dz * dz)
            dw, dx, dy, dz = dw * inv, dx * inv, dy * inv, dz * inv
            w, x, y, z = s[6], s[7], s[8], s[9]
            qm = (
                w * dw - x * dx - y * dy - z * dz,
                w * dx + x * dw + y * dz - z * dy,
                w * dy - x * dz + y * dw + z * dx,
                w * dz + x * dy - y * dx + z * dw,
            )
            sg = p.gyro_noise_rad_s
            om = (s[10] + sg * n3, s[11] + sg * n4, s[12] + sg * n5)
            att.push(t_s, new_attitude_sample(t_s, qm, om))
        if due_t >= att.deliver_s:  # `deliver` when something arrives (its own test, same arithmetic)
            att.deliver(t_s)
        ps = self._pos
        if due_t >= ps.next_s:
            n0, n1, n2, n3, n4, n5 = self._n_pos.take6()
            sp, sv = p.position_noise_m, p.velocity_noise_m_s
            pm = (s[0] + sp * n0, s[1] + sp * n1, s[2] + sp * n2)
            vm = (s[3] + sv * n3, s[4] + sv * n4, s[5] + sv * n5)
            ps.push(t_s, new_position_sample(t_s, pm, vm))
        if due_t >= ps.deliver_s:
            ps.deliver(t_s)
        lc = self._load
        if lc is not None:
            if lc.due(t_s):
                lc.push(t_s, self._load_sample(t_s, 0.0 if axial_force_n is None else axial_force_n))
            if due_t >= lc.deliver_s:
                lc.deliver(t_s)

    def load_cell_due(self, t_s: float) -> bool:
        """Whether the load cell takes a sample at `t_s` (so the caller computes the axial force only then)."""
        return self._load is not None and self._load.due(t_s)

    def attitude(self) -> AttitudeSample:
        return self._att.latest  # type: ignore[return-value]

    def position(self) -> PositionSample:
        return self._pos.latest  # type: ignore[return-value]

    def load_cell(self) -> LoadCellSample | None:
        return None if self._load is None else self._load.latest  # type: ignore[return-value]

    def latest(self) -> tuple[AttitudeSample, PositionSample, LoadCellSample | None]:
        """(attitude(), position(), load_cell()) in one call."""
        lc = self._load
        return self._att.latest, self._pos.latest, None if lc is None else lc.latest  # type: ignore[return-value]

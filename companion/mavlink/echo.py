"""The control loop's round trip, measured on the wire: each setpoint's thrust as the autopilot echoes it.

Both autopilots report the collective thrust they were last given in ATTITUDE_TARGET: ArduPilot's is the
SET_ATTITUDE_TARGET thrust itself under GUID_OPTIONS bit 3 (the reference capture: every echo equal, as float32, to a
thrust sent 1-30 ms before), PX4's the norm of the attitude setpoint's thrust vector, which offboard sets to
(0, 0, -thrust). An echo therefore names the setpoint it came from, and the time from sending that setpoint to
hearing it back is the loop's round trip as the vehicle lives it: the uplink's delay, the autopilot's wait for its
next loop and stream slot, and the downlink's delay (plus up to one control period the setpoint stayed current).
That sum is what a force loop pressing on a structure has to tolerate: setpoints 50 ms late slid the tip off the
target in a rehearsal where 40 ms held (issue 15's notes), and no sample stamp shows an uplink's delay.

An echo is only taken when it names one setpoint: its float32 value must be found among the recent ones, and the
setpoint sent just before the match must differ from it (a constant thrust, a climb at 0.6 say, would match
every one of a run and say nothing of which). Echoes of the autopilot's own throttle (LOITER, before the
hand-over) match nothing and are not taken either.
"""

from __future__ import annotations

import collections
import math
import struct

HISTORY = 256  # setpoints remembered: 2.5 s at 100 Hz, far beyond any round trip the loop may fly on
_F32 = struct.Struct("<f")


def as_float32(value: float) -> float:
    """`value` rounded to float32, as it travels in a MAVLink float field."""
    return _F32.unpack(_F32.pack(value))[0]


class SetpointEcho:
    """Round trips of the setpoints' thrust: `sent` for each setpoint, `echoed` for each ATTITUDE_TARGET (both on
    the companion's monotonic clock, s). `round_trip_s` is the newest measurement, `measured_at_s` when it was
    taken (None before the first)."""

    __slots__ = ("_sent", "measured_at_s", "round_trip_s", "samples")

    def __init__(self) -> None:
        self._sent: collections.deque[tuple[float, float]] = collections.deque(maxlen=HISTORY)  # (t_s, float32)
        self.round_trip_s: float | None = None
        self.measured_at_s: float | None = None
        self.samples = 0

    def sent(self, t_s: float, thrust: float) -> None:
        """A setpoint with this thrust left at `t_s`."""
        if math.isfinite(thrust):
            self._sent.append((t_s, as_float32(thrust)))

    def echoed(self, t_s: float, thrust: float) -> float | None:
        """An ATTITUDE_TARGET with this thrust arrived at `t_s`: the round trip it measures (s), or None when it names
        no single setpoint."""
        sent = self._sent
        for i in range(len(sent) - 1, -1, -1):
            t_sent, value = sent[i]
            if value != thrust:
                continue
            if i > 0 and sent[i - 1][1] == value:
                return None  # one of a run of equal thrusts: which one is unknown
            if t_s < t_sent:
                return None  # heard before it was sent: a clock step, not a measurement
            self.round_trip_s, self.measured_at_s = t_s - t_sent, t_s
            self.samples += 1
            return self.round_trip_s
        return None

    def current_s(self, now_s: float, max_age_s: float) -> float | None:
        """The newest round trip if it was measured within `max_age_s` of `now_s`, else None (unmeasured)."""
        at = self.measured_at_s
        if at is None or now_s - at > max_age_s:
            return None
        return self.round_trip_s

    def reset(self) -> None:
        """Forget the setpoints sent (a new stream: after a hand-back, a link outage)."""
        self._sent.clear()

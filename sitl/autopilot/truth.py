"""Ground truth and the optional tip load cell, each published from its own MAVLink component.

Ground truth plays the paper's pressure-sensor rig on the target side: it is not part of the vehicle,
so the companion may log it but must not fly on it. Component 25 (MAV_COMP_ID_USER1) by default sends one
DEBUG_FLOAT_ARRAY "CTRUTH" (array_id 1) per sample, `data` = TRUTH_FIELDS:
  fx, fy, fz   force the tip exerts on the target, NED, N (x = north, y = east, z = down)
  pen          penetration depth, m (>= 0)
  fn           normal force magnitude, N (>= 0)
  slip         1 while the tip slides (Coulomb limit), else 0
at 100 Hz sim time, plus its own HEARTBEAT at 1 Hz. One frame a sample, not four: at the control rate the rig's
frames were most of what the companion received and logged in a rehearsal.

The load cell is a vehicle sensor board (component 158, MAV_COMP_ID_PERIPHERAL by default): HEARTBEAT
at 1 Hz and NAMED_VALUE_FLOAT "TIPF" (axial force at the tip, N, positive = pushing) once per new
sample, i.e. at the load cell's own sample rate, stamped with the sample time.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.telemetry import TRUTH_ARRAY_ID, TRUTH_FIELDS, TRUTH_NAME
from sitl.physics.types import LoadCellSample, WorldState

HEARTBEAT_INTERVAL_US = 1_000_000
_TRUTH_NAME = TRUTH_NAME.encode()
_TRUTH_PAD = (0.0,) * (58 - len(TRUTH_FIELDS))  # MAVLink 2 trims the zeros off the end of the payload


def _heartbeat() -> mavlink.MAVLink_message:
    # Not an autopilot: MAV_AUTOPILOT_INVALID keeps clients (MAVSDK, MAVProxy) from treating it as one.
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )


class GroundTruthPublisher:
    """CTRUTH at a fixed sim-time rate from `component`."""

    __slots__ = ("_interval_us", "_next_hb_us", "_next_us", "component", "next_due_us")

    def __init__(self, component: int, rate_hz: float) -> None:
        if not 1.0 <= rate_hz <= 1000.0:
            raise ValueError(f"GroundTruthPublisher: rate_hz = {rate_hz!r} must lie in [1, 1000]")
        self.component = component
        self._interval_us = round(1e6 / rate_hz)
        self._next_us = self._interval_us
        self._next_hb_us = HEARTBEAT_INTERVAL_US
        # sim time (us) of the next message: `tick` sends nothing before it, so a caller may skip the call
        # (and building the state it needs) until then
        self.next_due_us = min(self._next_us, self._next_hb_us)

    def tick(self, now_us: int, world: WorldState) -> list[mavlink.MAVLink_message]:
        """Messages due at `now_us` (the caller sends them from `component` to every link)."""
        out: list[mavlink.MAVLink_message] = []
        if now_us < self._next_us and now_us < self._next_hb_us:
            return out  # the common case: nothing due this tick
        if now_us >= self._next_hb_us:
            out.append(_heartbeat())
            self._next_hb_us = max(self._next_hb_us + HEARTBEAT_INTERVAL_US, now_us + 1)
        if now_us >= self._next_us:
            c = world.contact
            fx, fy, fz = c.force_on_target_ned_n
            data = [fx, fy, fz, c.penetration_m, c.normal_force_n, 1.0 if c.slipping else 0.0, *_TRUTH_PAD]
            out.append(mavlink.MAVLink_debug_float_array_message(now_us, _TRUTH_NAME, TRUTH_ARRAY_ID, data))
            self._next_us += self._interval_us
            if self._next_us <= now_us:
                self._next_us = now_us + self._interval_us
        self.next_due_us = min(self._next_us, self._next_hb_us)
        return out


class LoadCellPublisher:
    """TIPF once per new load-cell sample, and a HEARTBEAT while a load cell is fitted."""

    __slots__ = ("_last_stamp_s", "_next_hb_us", "component")

    def __init__(self, component: int) -> None:
        self.component = component
        self._last_stamp_s: float | None = None
        self._next_hb_us = HEARTBEAT_INTERVAL_US

    def tick(self, now_us: int, sample: LoadCellSample | None) -> list[mavlink.MAVLink_message]:
        """Messages due at `now_us` (the caller sends them from `component` to every link)."""
        if sample is None:
            return []  # not fitted: the board does not exist on the bus
        out: list[mavlink.MAVLink_message] = []
        if now_us >= self._next_hb_us:
            out.append(_heartbeat())
            self._next_hb_us = max(self._next_hb_us + HEARTBEAT_INTERVAL_US, now_us + 1)
        if self._last_stamp_s is None or sample.stamp_s > self._last_stamp_s:
            self._last_stamp_s = sample.stamp_s
            ms = round(sample.stamp_s * 1000.0)
            out.append(mavlink.MAVLink_named_value_float_message(ms, b"TIPF", sample.force_n))
        return out

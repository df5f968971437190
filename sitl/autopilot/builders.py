"""The flight-controller emulation's message builders: one method per streamed message, built from the flavour's
state when the stream scheduler says it is due (`Flavour._build`), in MAVLink's own units (cm, cdeg, mm, mV, cA).

A mixin of `sitl.autopilot.flavour.Flavour`: the builders read the flavour's state (`_att`, `_pos`, `_battery`,
`_motor_pwm`, `_servo_pwm`, `_home_ned_m`, `_origin_set`, `_now_us`, `config`, `attitude`) and its hooks
(`_sys_status_sensors`, `_landed_state`, the battery's figures); the flavours override the ones that differ
(HEARTBEAT, AUTOPILOT_VERSION and the like live in `ardupilot.py` and `px4.py`).
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.control.frames import euler_from_quat

MAVLinkMessage = mavlink.MAVLink_message
EARTH_RADIUS_M = 6378137.0


def ned_to_lat_lon(lat0_deg: float, lon0_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
    """Flat-earth offset from the origin (good to centimetres over a flight's few hundred metres)."""
    lat = lat0_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))))
    return lat, lon


class MessageBuilders:
    """The streamed messages of the base flavour (see the module docstring)."""

    STREAMABLE: Any
    _now_us: int
    config: Any
    attitude: Any

    def _build(self, msg_id: int) -> MAVLinkMessage | None:
        name = self.STREAMABLE.get(msg_id)
        return None if name is None else getattr(self, name)()

    @property
    def _time_boot_ms(self) -> int:
        return self._now_us // 1000

    def _msg_sys_status(self) -> MAVLinkMessage:
        present, enabled, health = self._sys_status_sensors()
        current_ca = round(self._battery_current_a() * 100.0)
        voltage_mv = round(self._battery.voltage_v * 1000.0)
        remaining = self._battery.remaining_pct(self._battery_capacity_mah())
        return mavlink.MAVLink_sys_status_message(
            present, enabled, health, 0, voltage_mv, current_ca, remaining, 0, 0, 0, 0, 0, 0, 0, 0, 0
        )

    def _msg_battery_status(self) -> MAVLinkMessage:
        """BATTERY_STATUS of battery 0: the pack voltage in the first cell slot (one cell field per pack, as
        ArduPilot's analog monitor reports it), current in cA, consumed charge in mAh."""
        voltage_mv = min(round(self._battery.voltage_v * 1000.0), 65534)
        cells = [voltage_mv] + [65535] * 9
        return mavlink.MAVLink_battery_status_message(
            0,
            mavlink.MAV_BATTERY_FUNCTION_UNKNOWN,
            mavlink.MAV_BATTERY_TYPE_LIPO,
            32767,
            cells,
            round(self._battery_current_a() * 100.0),
            round(self._battery.charge_used_mah),
            -1,
            self._battery.remaining_pct(self._battery_capacity_mah()),
        )

    def _msg_system_time(self) -> MAVLinkMessage:
        unix_us = round((self.config.unix_time_at_boot_s * 1e6) + self._now_us) if self._origin_set else 0
        return mavlink.MAVLink_system_time_message(unix_us, self._time_boot_ms)

    def _msg_attitude(self) -> MAVLinkMessage:
        roll, pitch, yaw = euler_from_quat(self._att.q_wxyz)
        p, q, r = self._att.omega_frd_rad_s
        return mavlink.MAVLink_attitude_message(self._time_boot_ms, roll, pitch, yaw, p, q, r)

    def _msg_attitude_quaternion(self) -> MAVLinkMessage:
        w, x, y, z = self._att.q_wxyz
        p, q, r = self._att.omega_frd_rad_s
        return mavlink.MAVLink_attitude_quaternion_message(self._time_boot_ms, w, x, y, z, p, q, r, [0.0] * 4)

    def _msg_local_position_ned(self) -> MAVLinkMessage | None:
        if not self._origin_set:
            return None  # no position estimate yet: nothing to send (ArduPilot sends none)
        n, e, d = self._pos.pos_ned_m
        vn, ve, vd = self._pos.vel_ned_m_s
        return mavlink.MAVLink_local_position_ned_message(self._time_boot_ms, n, e, d, vn, ve, vd)

    def _msg_global_position_int(self) -> MAVLinkMessage | None:
        if not self._origin_set:
            return None
        n, e, d = self._pos.pos_ned_m
        vn, ve, vd = self._pos.vel_ned_m_s
        lat, lon = ned_to_lat_lon(self.config.home_lat_deg, self.config.home_lon_deg, n, e)
        yaw = euler_from_quat(self._att.q_wxyz)[2]
        hdg = round(math.degrees(yaw) * 100.0) % 36000
        return mavlink.MAVLink_global_position_int_message(
            self._time_boot_ms,
            round(lat * 1e7),
            round(lon * 1e7),
            round((self.config.home_alt_m - d) * 1000.0),
            round((self._home_ned_m[2] - d) * 1000.0),
            round(vn * 100.0),
            round(ve * 100.0),
            round(vd * 100.0),
            hdg,
        )

    def _msg_servo_output_raw(self) -> MAVLinkMessage:
        motors = [round(v) for v in self._motor_pwm]
        extra = [self._servo_pwm[n] for n in range(5, 17)]
        # time_usec is a uint32 here (AP_HAL::micros() as ArduPilot sends it): it wraps after 71.6 min, as there
        return mavlink.MAVLink_servo_output_raw_message(self._now_us & 0xFFFFFFFF, 0, *motors, *extra)

    def _msg_vfr_hud(self) -> MAVLinkMessage:
        vn, ve, vd = self._pos.vel_ned_m_s
        speed = math.hypot(vn, ve)
        heading = round(math.degrees(euler_from_quat(self._att.q_wxyz)[2])) % 360
        alt = self.config.home_alt_m - self._pos.pos_ned_m[2]
        return mavlink.MAVLink_vfr_hud_message(speed, speed, heading, round(self._throttle_applied * 100.0), alt, -vd)

    def _msg_attitude_target(self) -> MAVLinkMessage:
        q = self.attitude.target_q_wxyz
        r = self.attitude.target_rates_frd_rad_s
        return mavlink.MAVLink_attitude_target_message(
            self._time_boot_ms, 0, list(q), r[0], r[1], r[2], self._throttle_applied
        )

    def _msg_extended_sys_state(self) -> MAVLinkMessage:
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, self._landed_state())

    def _msg_altitude(self) -> MAVLinkMessage:
        d = self._pos.pos_ned_m[2]
        amsl = self.config.home_alt_m - d
        nan = float("nan")
        return mavlink.MAVLink_altitude_message(self._now_us, amsl, amsl, -d, self._home_ned_m[2] - d, nan, nan)

    def _msg_home_position(self) -> MAVLinkMessage | None:
        if not self._origin_set:
            return None
        n, e, d = self._home_ned_m
        lat, lon = ned_to_lat_lon(self.config.home_lat_deg, self.config.home_lon_deg, n, e)
        nan = float("nan")
        return mavlink.MAVLink_home_position_message(
            round(lat * 1e7),
            round(lon * 1e7),
            round((self.config.home_alt_m - d) * 1000.0),
            n,
            e,
            d,
            [nan, nan, nan, nan],
            0.0,
            0.0,
            0.0,
            self._now_us,
        )

    def _msg_gps_global_origin(self) -> MAVLinkMessage | None:
        if not self._origin_set:
            return None
        c = self.config
        return mavlink.MAVLink_gps_global_origin_message(
            round(c.home_lat_deg * 1e7), round(c.home_lon_deg * 1e7), round(c.home_alt_m * 1000.0), self._now_us
        )

"""ArduCopter 4.7 as the reference capture shows it on the wire (`tests/data/reference/ardupilot-guided-nogps.md`).

HEARTBEAT: type 2 (quadrotor), autopilot 3 (ArduPilotMega), custom_mode = the mode number. base_mode =
CUSTOM_MODE_ENABLED | STABILIZE_ENABLED | MANUAL_INPUT_ENABLED (81), + GUIDED_ENABLED (8) while the
horizontal position controller runs (LAND, GUIDED without attitude targets, GUIDED_NOGPS on the ground),
+ SAFETY_ARMED (128). So: 81 disarmed STABILIZE, 89 disarmed GUIDED_NOGPS/LAND, 217 armed before the
setpoints take over and in LAND, 209 armed under SET_ATTITUDE_TARGET control. During boot (before
"ArduPilot Ready") base 89, custom 0, system_status 1 (BOOT); then 3 (STANDBY) on the ground, 4
(ACTIVE) airborne.

Motors after arming: 2.0 s at MOT_PWM_MIN (Copter's arming delay), then the spool-up ramp of the
actuator from 0 at MOT_SPIN_MIN / MOT_SPOOL_TIME per second, to MOT_SPIN_ARM while the mode keeps the
vehicle on the ground ("ground idle") or to MOT_SPIN_MIN and THROTTLE_UNLIMITED when the mode demands
thrust; only then does the mixer run and ATTITUDE_TARGET.thrust leave 0.

SET_ATTITUDE_TARGET (GUIDED / GUIDED_NOGPS), as GCS_MAVLink_Copter::handle_message: ignored when the
throttle-ignore bit (64) is set, when |1 - |q|| > 1e-3 (and then the GUID_TIMEOUT clock is not
refreshed), or when only some of the body-rate ignore bits (1, 2, 4) are set; body rates are used when
none is set. `thrust` is normalized thrust (clamped -1..1, angle boost applied as set_throttle_out
does) when GUID_OPTIONS bit 3 is set, else a climb-rate demand: 0.5 = hold, 1 = +WPNAV_SPEED_UP,
0 = -WPNAV_SPEED_DN (ArduPilot uses the WPNAV speeds here, not PILOT_SPEED_UP/DN). GUID_TIMEOUT after
the last valid setpoint: level at the current target yaw and hold the altitude (`LevelHoldFallback`);
the next valid setpoint takes over at once.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from typing import ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.control.frames import quat_from_euler
from sitl.autopilot.attitude import sqrt_controller, yaw_of
from sitl.autopilot.climb import LevelHoldFallback, angle_boost
from sitl.autopilot.flavour import (
    ACCEPTED,
    FAILED,
    FORCE_MAGIC,
    UNSUPPORTED,
    AttitudeController,
    ClimbController,
    Flavour,
    FlavourConfig,
    MAVLinkMessage,
    Mixer,
    Outgoing,
    _Setpoint,
    quat_norm,
    statustext,
)
from sitl.autopilot.params import ARDUPILOT_PARAMS, ParamTable
from sitl.autopilot.position import PositionHold, PositionHoldGains
from sitl.autopilot.types import AttitudeDemand, new_attitude_demand
from sitl.autopilot.voltage import RestingVoltageEstimator, VoltageCompensation
from sitl.physics.types import Vec3

RC_RELEASE = 0  # RC_CHANNELS_OVERRIDE: hand the channel back to the receiver
RC_IGNORE = 65535  # RC_CHANNELS_OVERRIDE: leave the channel as it is
BATT_READ_PERIOD_S = 0.1  # Copter's scheduler runs the battery monitor at 10 Hz
TAKEOFF_DONE_M = 0.1  # NAV_TAKEOFF complete within this of the target altitude
LAND_DETECTOR_TRIGGER_S = 1.0
BOOT_READY_S = 2.45  # "ArduPilot Ready" (capture 2.35 s after connect + 0.1 s boot offset)
TIMESYNC_INTERVAL_US = 10_000_000
STATS_INTERVAL_US = 30_000_000
USE_THRUST_BIT = 8  # GUID_OPTIONS bit 3: SetAttitudeTarget_ThrustAsThrust
QUAT_UNIT_TOLERANCE = 1e-3

# SYS_STATUS bitmasks from the capture (onboard_control_sensors_*)
SENSORS_PRESENT = 0x5371FC2F
SENSORS_ENABLED_BASE = 0x5341FC2F
SENSOR_AHRS = mavlink.MAV_SYS_STATUS_AHRS  # 0x00200000, once the EKF origin is set
SENSOR_Z_CONTROL = mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL  # 0x2000
SENSOR_XY_CONTROL = mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL  # 0x4000
SENSOR_PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK  # 0x10000000
HEALTH_EXTRA = 0x04100000  # battery and terrain report healthy though not "enabled"

EKF_FLAGS_NO_POSITION = 0x00A7  # attitude, velocities, vertical position, constant-position mode
EKF_FLAGS_POSITION = 0x033F

# (sim time s, severity, text): the boot STATUSTEXTs of the capture (connect time + 0.1 s)
BOOT_BANNER: tuple[tuple[float, int, str], ...] = (
    (0.21, 7, "RCInput: decoding UDP (Pulses)"),
    (0.32, 6, "Calibrating barometer"),
    (1.92, 6, "Barometer 1 calibration complete"),
    (1.92, 6, "Barometer 2 calibration complete"),
    (2.45, 6, "ArduPilot Ready"),
    (2.45, 6, "AHRS: DCM active"),
    (2.75, 6, "RC7: SaveWaypoint LOW"),
    (4.45, 6, "EKF3 IMU0 initialised"),
    (4.45, 6, "EKF3 IMU1 initialised"),
    (4.45, 6, "AHRS: EKF3 active"),
    (5.80, 6, "EKF3 IMU0 tilt alignment complete"),
    (5.80, 6, "EKF3 IMU1 tilt alignment complete"),
    (5.90, 6, "EKF3 IMU0 MAG0 initial yaw alignment complete"),
    (5.90, 6, "EKF3 IMU1 MAG0 initial yaw alignment complete"),
    (9.81, 6, "GPS 1: probing for u-blox at 230400 baud"),
    (9.83, 6, "GPS 1: detected u-blox"),
)
ORIGIN_TEXTS = ("EKF3 IMU0 origin set", "EKF3 IMU1 origin set", "EKF3 IMU0 is using GPS", "EKF3 IMU1 is using GPS")
VERSION_TEXTS = ("ArduCopter V4.7.0-dev (90700977)", "0123456789abcdef0123456789abcdef", "Frame: QUAD/X")

FLIGHT_SW_VERSION = 0x04070000  # 4.7.0, FIRMWARE_VERSION_TYPE_DEV (0)
CAPABILITIES = 64495
FLIGHT_CUSTOM_VERSION = list(b"90700977")
UID2 = [*b"0123456789abcdef0", 0]


class CopterMode(enum.IntEnum):
    """The modes this emulation flies (ArduCopter numbers); others are refused with MAV_RESULT_FAILED."""

    STABILIZE = 0
    ALT_HOLD = 2
    GUIDED = 4
    LOITER = 5
    LAND = 9
    GUIDED_NOGPS = 20


class Spool(enum.Enum):
    SHUT_DOWN = 0
    GROUND_IDLE = 1
    THROTTLE_UNLIMITED = 2


# module-level aliases for the main loop (an enum class attribute lookup per comparison adds up at 400 Hz)
_STABILIZE, _ALT_HOLD, _GUIDED, _LOITER, _LAND, _GUIDED_NOGPS = (
    CopterMode.STABILIZE,
    CopterMode.ALT_HOLD,
    CopterMode.GUIDED,
    CopterMode.LOITER,
    CopterMode.LAND,
    CopterMode.GUIDED_NOGPS,
)
POSITION_MODES = (CopterMode.GUIDED, CopterMode.LOITER)  # need a position estimate (requires_GPS)
_SHUT_DOWN, _GROUND_IDLE, _THROTTLE_UNLIMITED = Spool.SHUT_DOWN, Spool.GROUND_IDLE, Spool.THROTTLE_UNLIMITED


class ArduPilotFlavour(Flavour):
    """ArduCopter (4.7.0-dev) in the modes of `CopterMode`."""

    autopilot_type = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    STREAMABLE: ClassVar[Mapping[int, str]] = {
        **Flavour.STREAMABLE,
        mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: "_msg_ekf_status_report",
    }

    def __init__(
        self,
        config: FlavourConfig,
        attitude: AttitudeController,
        mixer: Mixer,
        climb: ClimbController,
        param_values: Mapping[str, float] | None = None,
    ) -> None:
        """param_values: initial values that the injected controllers use (e.g. their ardupilot_params());
        config.param_values override them."""
        initial = dict(param_values or {})
        initial.update(dict(config.param_values))
        table = ParamTable(ARDUPILOT_PARAMS, initial, set_default_quirk=True)
        super().__init__(
            config,
            attitude,
            mixer,
            climb,
            table,
            {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1_000_000},
            LAND_DETECTOR_TRIGGER_S,
        )
        self.mode = CopterMode.STABILIZE
        self._fallback = LevelHoldFallback(climb)  # type: ignore[arg-type]
        self._spool = Spool.SHUT_DOWN
        self._spin_up_ratio = 0.0  # actuator / MOT_SPIN_MIN while spooling
        self._auto_armed = False
        self._use_thrust = False
        self._guided_update_s = 0.0  # last valid setpoint (or mode entry): the GUID_TIMEOUT clock
        self._guided_bit = False
        self._angle_control = False  # SET_ATTITUDE_TARGET (or its fallback) is flying the vehicle
        self._disarm_timer_s = 0.0
        self._banner_next = 0
        self._ready = False
        self._booted = False  # banner sent, ready and origin set: `_periodic` only has its timers left
        self._next_timesync_us = TIMESYNC_INTERVAL_US
        self._next_stats_us = STATS_INTERVAL_US
        self._flight_time_s = 0.0
        self._saved_flight_time = 0
        # position modes: the NE hold, the altitude target (NED down, m), the held yaw, a NAV_TAKEOFF's target
        self._hold = PositionHold()
        self._hold_gains: tuple[Mapping[str, float], PositionHoldGains] | None = None  # see _position_hold_gains
        self._alt_target_down_m = 0.0
        self._hold_yaw_rad = 0.0
        self._takeoff_down_m: float | None = None
        self._takeoff_speed_m_s = 0.0
        # RC_CHANNELS_OVERRIDE of the throttle channel: (PWM, sim time received); None = no RC (centred stick)
        self._rc_throttle: tuple[int, float] | None = None
        # battery monitor and the motors' voltage compensation
        self._resting = RestingVoltageEstimator(self._battery.voltage_v)
        self._volt_comp = VoltageCompensation()
        self._batt_read_s = 0.0  # since the last battery-monitor read

    # ---- parameters used by the emulation --------------------------------------------------------------

    def _p(self, name: str) -> float:
        return self.params.value(name)

    def _hover_throttle(self) -> float:
        return self._p("MOT_THST_HOVER")

    def _battery_capacity_mah(self) -> float:
        return self._p("BATT_CAPACITY")

    def _guided(self) -> bool:
        mode = self.mode
        return mode == _GUIDED or mode == _GUIDED_NOGPS

    def climb_rate_from_thrust(self, thrust: float) -> float:
        """ArduPilot's SET_ATTITUDE_TARGET thrust -> climb rate (m/s, + up) without GUID_OPTIONS bit 3."""
        t = min(max(thrust, 0.0), 1.0)
        if t == 0.5:
            return 0.0
        if t > 0.5:
            return (t - 0.5) * 2.0 * self.param_protocol.values()["WPNAV_SPEED_UP"] / 100.0
        return (0.5 - t) * 2.0 * -self.param_protocol.values()["WPNAV_SPEED_DN"] / 100.0

    def _positive_demand(self) -> bool:
        sp = self._setpoint
        if sp is None or self._fallback.active:
            return False
        if self._use_thrust:
            return sp.thrust > 0.0
        return self.climb_rate_from_thrust(sp.thrust) > 0.0

    # ---- messages ----------------------------------------------------------------------------------------

    def _msg_heartbeat(self) -> MAVLinkMessage:
        if not self._ready:
            return mavlink.MAVLink_heartbeat_message(2, 3, 89, 0, mavlink.MAV_STATE_BOOT, 3)
        base = 81 | (8 if self._guided_bit else 0) | (128 if self.armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if self.armed and not self.land_complete else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(2, 3, base, int(self.mode), status, 3)

    def _sys_status_sensors(self) -> tuple[int, int, int]:
        enabled = SENSORS_ENABLED_BASE | (SENSOR_AHRS if self._origin_set else 0)
        if self._angle_control:
            enabled &= ~SENSOR_XY_CONTROL
            if not self._fallback.active:
                enabled &= ~SENSOR_Z_CONTROL
        health = (enabled | HEALTH_EXTRA) & ~SENSOR_PREARM
        if self._now_us >= round(self.config.arming_settle_s * 1e6):
            health |= SENSOR_PREARM
        return SENSORS_PRESENT, enabled, health

    def _landed_state(self) -> int:
        if self.land_complete:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode == CopterMode.LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _msg_ekf_status_report(self) -> MAVLinkMessage:
        flags = EKF_FLAGS_POSITION if self._origin_set else EKF_FLAGS_NO_POSITION
        return mavlink.MAVLink_ekf_status_report_message(flags, 0.001, 0.0002, 0.0025, 0.03, 0.0, 0.0)

    def _msg_autopilot_version(self) -> MAVLinkMessage:
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, FLIGHT_CUSTOM_VERSION, [0] * 8, [0] * 8, 0, 0, 0, UID2
        )

    # ---- commands ------------------------------------------------------------------------------------------

    def _command(self, cmd: int, p: tuple[float, ...], src: MAVLinkMessage, link: int) -> tuple[int, list[Outgoing]]:
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            forced = round(p[1]) == FORCE_MAGIC
            if p[0] == 1.0:
                return self._arm(forced)
            if p[0] == 0.0:
                return self._disarm_command(forced)
            return FAILED, []
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return FAILED, []
            return self._set_mode(int(p[1]))
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            return self._set_mode(int(CopterMode.LAND))
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6]), []
        if cmd == mavlink.MAV_CMD_DO_SEND_BANNER:
            return ACCEPTED, [Outgoing(statustext(6, t), 1, None) for t in VERSION_TEXTS]
        return UNSUPPORTED, []

    def _set_mode_message(self, msg: MAVLinkMessage, link: int) -> list[Outgoing]:
        # ArduPilot acknowledges SET_MODE with a COMMAND_ACK whose command is the message id (11).
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result, extras = FAILED, []
        else:
            result, extras = self._set_mode(msg.custom_mode)
        return [self._ack(msg, mavlink.MAVLINK_MSG_ID_SET_MODE, result, link), *extras]

    def _set_mode(self, number: int) -> tuple[int, list[Outgoing]]:
        try:
            mode = CopterMode(number)
        except ValueError:
            return FAILED, []
        if mode == self.mode:
            return ACCEPTED, []
        if mode in POSITION_MODES and self.armed and not self._origin_set:
            text = f"Mode change to {mode.name} failed: requires position"
            return FAILED, [Outgoing(statustext(4, text), 1, None)]
        self.mode = mode
        self._setpoint = None
        self._fallback.stop()
        self._guided_update_s = self._now_us / 1e6
        self._angle_control = False
        if mode in POSITION_MODES:
            self._start_position_hold()
        if mode == CopterMode.LAND:
            self._guided_bit = True  # the land controller starts the position controller at once
            if self._spool == Spool.THROTTLE_UNLIMITED:
                self.climb.reset(self._throttle_applied - self._hover_throttle())
        # the extra HEARTBEAT goes out with the ACK, before the mode's first loop has run
        return ACCEPTED, [Outgoing(self._msg_heartbeat(), 1, None)]

    def _arm(self, forced: bool) -> tuple[int, list[Outgoing]]:
        if self.armed:
            return ACCEPTED, []
        if self.mode == CopterMode.LAND:
            return FAILED, [Outgoing(statustext(2, "Arm: Mode not armable"), 1, None)]
        if not forced and self._now_us < round(self.config.arming_settle_s * 1e6):
            return FAILED, [Outgoing(statustext(2, "Arm: Accels inconsistent"), 1, None)]
        if not forced and self.mode in POSITION_MODES and not self._origin_set:
            return FAILED, [Outgoing(statustext(2, "Arm: Need Position Estimate"), 1, None)]
        self.armed = True
        self._arm_time_s = self._now_us / 1e6
        self._auto_armed = False
        self._disarm_timer_s = 0.0
        self._spool, self._spin_up_ratio = Spool.SHUT_DOWN, 0.0
        if self.mode in POSITION_MODES:
            self._start_position_hold()
        out: list[Outgoing] = []
        self._set_home_here(out)
        out.append(Outgoing(statustext(6, "Arming motors"), 1, None))
        return ACCEPTED, out

    def _takeoff(self, alt_m: float) -> int:
        """MAV_CMD_NAV_TAKEOFF (param 7: metres above home) as Mode::do_user_takeoff: armed, landed, in a mode
        with a user takeoff (GUIDED, LOITER), above the current altitude; then climb and hold there."""
        if self.mode not in POSITION_MODES or not self.armed or not self._land.landed:
            return FAILED
        if not math.isfinite(alt_m) or alt_m <= self._home_ned_m[2] - self._pos.pos_ned_m[2]:
            return FAILED
        pv = self.param_protocol.values()
        if self.mode == _GUIDED:
            speed = pv["WPNAV_SPEED_UP"]
        else:  # Mode::_TakeOff::start: the pilot's takeoff speed
            up = pv["PILOT_SPEED_UP"]
            speed = min(pv["WPNAV_SPEED_UP"], max(up * 2.0 / 3.0, up - 50.0))
        self._start_position_hold()
        self._takeoff_down_m = self._home_ned_m[2] - alt_m
        self._takeoff_speed_m_s = speed / 100.0
        self._auto_armed = True
        return ACCEPTED

    def _disarm_command(self, forced: bool) -> tuple[int, list[Outgoing]]:
        if not self.armed:
            return ACCEPTED, []
        if not forced and not self.land_complete:
            return FAILED, []  # Copter refuses a MAVLink disarm in flight unless forced
        out: list[Outgoing] = []
        self._disarm(out)
        return ACCEPTED, out

    def _disarm(self, out: list[Outgoing]) -> None:
        self.armed = False
        self._auto_armed = False
        self._spool, self._spin_up_ratio = Spool.SHUT_DOWN, 0.0
        self._fallback.stop()
        out.append(Outgoing(statustext(6, "Disarming motors"), 1, None))
        out.append(self.param_protocol.announce("MOT_THST_HOVER"))

    # ---- setpoints -------------------------------------------------------------------------------------------

    def _attitude_target_message(self, now_s: float, msg: MAVLinkMessage) -> bool:
        if not self._guided():
            return False
        mask = msg.type_mask
        if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            return False
        rate_bits = mask & 0b111
        if rate_bits not in (0, 0b111):
            return False  # body rates ill-defined
        if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            q = self.attitude.target_q_wxyz  # rates only: the current target carries on
        else:
            q = tuple(float(c) for c in msg.q)
            n = quat_norm(q)
            if not all(map(math.isfinite, q)) or abs(1.0 - n) > QUAT_UNIT_TOLERANCE:
                return False  # silently ignored; the timeout clock keeps running
            q = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
        rates = None if rate_bits else (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
        if rates is not None and not all(map(math.isfinite, rates)):
            return False
        if not math.isfinite(msg.thrust):
            return False
        self._use_thrust = bool(int(self.param_protocol.values()["GUID_OPTIONS"]) & USE_THRUST_BIT)
        thrust = min(max(msg.thrust, -1.0), 1.0) if self._use_thrust else min(max(msg.thrust, 0.0), 1.0)
        self._setpoint = _Setpoint(q, rates, thrust, now_s)
        self._guided_update_s = now_s
        if self._fallback.active:
            self._fallback.stop()
            if not self._use_thrust and self._spool == _THROTTLE_UNLIMITED:
                self.climb.reset(self._throttle_applied - self._hover_throttle())
        if self.armed and self._positive_demand():
            self._auto_armed = True
        return True

    # ---- the loop ------------------------------------------------------------------------------------------------

    def _ground_handling(self) -> bool:
        """The mode keeps the motors at ground idle (no thrust demand while landed)."""
        if self._position_control():
            return self._land.landed and not self._position_climb_demand()
        if self._guided():
            return not self._auto_armed or (self._land.landed and not self._positive_demand())
        return self._land.landed  # STABILIZE (no RC throttle), ALT_HOLD, LAND: nothing lifts off by itself

    def _position_control(self) -> bool:
        """LOITER, or GUIDED without attitude targets: the position controller flies (takeoff, hold)."""
        mode = self.mode
        return mode == _LOITER or (mode == _GUIDED and self._setpoint is None)

    def _position_climb_demand(self) -> bool:
        """A NAV_TAKEOFF under way, or the pilot's throttle above the deadzone in LOITER."""
        if self._takeoff_down_m is not None:
            return True
        return self.mode == _LOITER and self._pilot_climb_rate_m_s() > 0.0

    def _update(self, dt_s: float, now_s: float, accel_ned_m_s2: Vec3, out: list[Outgoing]) -> None:
        pv = self.param_protocol.values()
        mode, armed, land = self.mode, self.armed, self._land
        ground = self._ground_handling()
        in_delay = armed and now_s - self._arm_time_s < self.config.arming_delay_s
        self._guided_bit = (
            mode == _LAND
            or mode == _LOITER
            or (mode == _GUIDED_NOGPS and (not armed or ground))
            or (mode == _GUIDED and (self._setpoint is None or not armed or ground))
        )
        self._angle_control = armed and self._guided() and not ground and self._setpoint is not None
        spin_min = pv["MOT_SPIN_MIN"]
        step = dt_s / pv["MOT_SPOOL_TIME"]
        if not armed or in_delay:
            self._spool, self._spin_up_ratio = _SHUT_DOWN, 0.0
        elif ground:
            if self._spool == _THROTTLE_UNLIMITED:
                self._spool, self._spin_up_ratio = _GROUND_IDLE, 1.0
                self._fallback.stop()
            self._spool = _GROUND_IDLE
            target = pv["MOT_SPIN_ARM"] / spin_min if spin_min > 0.0 else 0.0
            self._spin_up_ratio += min(max(target - self._spin_up_ratio, -step), step)
        elif self._spool != _THROTTLE_UNLIMITED:
            self._spin_up_ratio = min(1.0, self._spin_up_ratio + step)
            if self._spin_up_ratio >= 1.0:
                self._spool = _THROTTLE_UNLIMITED
                self.climb.reset(0.0)

        self._update_voltage_compensation(dt_s, pv)
        spooled_up = self._spool == _THROTTLE_UNLIMITED
        if spooled_up:
            demand, reported = self._demand(dt_s, now_s, pv)
            comp = self._volt_comp
            self._fly(dt_s, demand, 1.0, comp.lift_max, comp.v_filt)
            self._throttle_applied = reported
        else:
            pwm_min, pwm_max = pv["MOT_PWM_MIN"], pv["MOT_PWM_MAX"]
            actuator = self._spin_up_ratio * spin_min if armed else 0.0
            self._idle(pwm_min + (pwm_max - pwm_min) * actuator)

        floor = self._mixer_output is not None and self._mixer_output.limit_throttle_lower
        was_landed = land.landed
        self._update_land_detector(dt_s, accel_ned_m_s2, spooled_up, floor)
        if armed and not land.landed:
            self._flight_time_s += dt_s
        if armed and mode == _LAND and land.landed and not was_landed:
            self._disarm(out)
        self._auto_disarm(dt_s, out, pv["DISARM_DELAY"])

    def _demand(self, dt_s: float, now_s: float, pv: Mapping[str, float]) -> tuple[AttitudeDemand, float]:
        """(attitude demand for the controller, throttle reported in ATTITUDE_TARGET) while spooled up."""
        hover = pv["MOT_THST_HOVER"]
        pos = self._pos
        down, vd = pos.pos_ned_m[2], pos.vel_ned_m_s[2]
        q_body = self._att.q_wxyz
        mode = self.mode
        if mode == _LAND:
            speed = pv["LAND_SPEED"] / 100.0
            if -(down - self._home_ned_m[2]) * 100.0 > pv["LAND_ALT_LOW"]:
                # ArduCopter's land_run_vertical_control: LAND_SPEED_HIGH above LAND_ALT_LOW, or
                # WPNAV_SPEED_DN when that is 0
                high = pv["LAND_SPEED_HIGH"]
                speed = (high if high > 0.0 else pv["WPNAV_SPEED_DN"]) / 100.0
            throttle = self.climb.update(dt_s, -speed, vd, hover)
            return self._attitude_demand_level(self._boost(throttle, pv)), throttle
        if mode == _STABILIZE:
            return self._attitude_demand_level(0.0), 0.0
        if self._position_control():
            return self._position_demand(dt_s, pv)
        sp = self._setpoint
        timed_out = now_s - self._guided_update_s > pv["GUID_TIMEOUT"]
        if mode == _ALT_HOLD or sp is None or timed_out:
            if not self._fallback.active:
                self._fallback.start(self.attitude.target_q_wxyz, down, self._throttle_applied, hover)
                self._use_thrust = False
            demand = self._fallback.update(dt_s, down, vd, hover, q_body, boost=pv["ATC_ANGLE_BOOST"] != 0.0)
            return demand, demand.throttle
        if self._use_thrust:
            throttle = max(sp.thrust, 0.0)
        else:
            throttle = self.climb.update(dt_s, self.climb_rate_from_thrust(sp.thrust), vd, hover)
        return new_attitude_demand(sp.q_wxyz, sp.body_rates_frd_rad_s, self._boost(throttle, pv)), throttle

    def _boost(self, throttle: float, pv: Mapping[str, float]) -> float:
        """set_throttle_out(throttle, apply_angle_boost=true): get_throttle_boosted when ATC_ANGLE_BOOST is 1.

        ArduPilot 4.7 applies it the same way on both paths, GUIDED's attitude-with-thrust
        (ModeGuided::angle_control_run -> set_throttle_out(thrust, true, PILOT_THR_FILT)) and the z controller
        (AC_PosControl::update_U_controller -> set_throttle_out(thr, true, 2 Hz)): boost factor
        1 / clamp(cos(_thrust_angle_rad), 0.1, 1) and inverted factor clamp(10 cos_roll cos_pitch, 0, 1), both
        from the vehicle's CURRENT attitude (thrust_vector_rotation_angles sets _thrust_angle_rad to the body
        thrust vector's lean, "the current lean angle"), not the target's. The paths differ only in the motors'
        throttle filter (PILOT_THR_FILT 0 = none, against 2 Hz), which is not emulated."""
        if pv["ATC_ANGLE_BOOST"] == 0.0:
            return throttle
        return angle_boost(throttle, self._att.q_wxyz)

    def _position_demand(self, dt_s: float, pv: Mapping[str, float]) -> tuple[AttitudeDemand, float]:
        """LOITER / GUIDED position hold and NAV_TAKEOFF: NE hold, altitude target, pilot climb (LOITER)."""
        pos = self._pos
        (n, e, down), (vn, ve, vd) = pos.pos_ned_m, pos.vel_ned_m_s
        hover = pv["MOT_THST_HOVER"]
        accel_z = pv["WPNAV_ACCEL_Z"] / 100.0
        up_max, dn_max = pv["WPNAV_SPEED_UP"] / 100.0, pv["WPNAV_SPEED_DN"] / 100.0
        landed = self._land.landed
        if self._takeoff_down_m is not None:
            target = self._takeoff_down_m
            up_max = self._takeoff_speed_m_s
            if abs(down - target) < TAKEOFF_DONE_M:
                self._takeoff_down_m = None  # complete: hold the takeoff altitude
            self._alt_target_down_m = target
            feed = 0.0
        else:
            feed = self._pilot_climb_rate_m_s() if self.mode == _LOITER else 0.0
            if landed:
                self._alt_target_down_m = down  # the target follows the vehicle until it lifts off
            self._alt_target_down_m -= feed * dt_s
        rate = feed + sqrt_controller(down - self._alt_target_down_m, pv["PSC_POSZ_P"], accel_z, dt_s)
        rate = min(max(rate, -dn_max), up_max)
        throttle = self.climb.update(dt_s, rate, vd, hover)
        if landed:
            self._hold.reset((n, e))  # no lean on the ground
            roll = pitch = 0.0
        else:
            gains = self._position_hold_gains(pv)
            lean_max = math.radians(pv["ANGLE_MAX"] / 100.0) * 2.0 / 3.0  # LOIT_ANG_MAX 0: 2/3 of ANGLE_MAX
            roll, pitch = self._hold.update(dt_s, gains, (n, e), (vn, ve), self._hold_yaw_rad, lean_max)
        q = quat_from_euler((roll, pitch, self._hold_yaw_rad))
        return new_attitude_demand(q, None, self._boost(throttle, pv)), throttle

    def _position_hold_gains(self, pv: Mapping[str, float]) -> PositionHoldGains:
        """The position hold's gains from PSC_POSXY_P, PSC_VELXY_P/I, WPNAV_SPEED and WPNAV_ACCEL in `pv`: built
        (and validated) once per parameter snapshot (`ParamProtocol.values` returns the same dict until the table
        changes), not on every 400 Hz run."""
        cached = self._hold_gains
        if cached is not None and cached[0] is pv:
            return cached[1]
        gains = PositionHoldGains(
            pv["PSC_POSXY_P"],
            pv["PSC_VELXY_P"],
            pv["PSC_VELXY_I"],
            10.0,
            pv["WPNAV_SPEED"] / 100.0,
            pv["WPNAV_ACCEL"] / 100.0,
        )
        self._hold_gains = (pv, gains)  # only once validated: a bad value raises again on every run
        return gains

    def _start_in_air(self, out: list[Outgoing]) -> None:
        """The hover start: booted long ago (no banner), armed, spooled up and holding in LOITER where it is."""
        self._banner_next, self._ready = len(BOOT_BANNER), True
        self._start_flying(out)
        self._booted = True
        self.mode = CopterMode.LOITER
        self._spool, self._spin_up_ratio = _THROTTLE_UNLIMITED, 1.0
        self._auto_armed = True
        self._start_position_hold()

    def _pilot_mode_switch(self, to_attitude: bool) -> tuple[int, list[Outgoing]]:
        """The transmitter's flight-mode switch: GUIDED_NOGPS, or back to LOITER (as a DO_SET_MODE would)."""
        return self._set_mode(int(CopterMode.GUIDED_NOGPS if to_attitude else CopterMode.LOITER))

    def _start_position_hold(self) -> None:
        """Entering LOITER or GUIDED: hold where the vehicle is, at the current target yaw."""
        n, e, down = self._pos.pos_ned_m
        self._hold.reset((n, e))
        self._alt_target_down_m = down
        self._hold_yaw_rad = yaw_of(self.attitude.target_q_wxyz)
        self._takeoff_down_m = None
        if self._spool == _THROTTLE_UNLIMITED:
            self.climb.reset(self._throttle_applied - self._hover_throttle())

    def _pilot_climb_rate_m_s(self) -> float:
        """Copter::get_pilot_desired_climb_rate from the RC_CHANNELS_OVERRIDE throttle (0 without RC)."""
        rc = self._rc_throttle
        pv = self.param_protocol.values()
        timeout = pv["RC_OVERRIDE_TIME"]
        if rc is None or (timeout >= 0.0 and self._now_us / 1e6 - rc[1] > timeout):
            return 0.0
        lo, hi = pv["RC3_MIN"], pv["RC3_MAX"]
        control = min(max((rc[0] - lo) / (hi - lo) * 1000.0, 0.0), 1000.0) if hi > lo else 500.0
        mid, dz = 500.0, min(max(pv["THR_DZ"], 0.0), 400.0)
        top, bottom = mid + dz, mid - dz
        speed_up = pv["PILOT_SPEED_UP"] / 100.0
        speed_dn = (pv["PILOT_SPEED_DN"] or pv["PILOT_SPEED_UP"]) / 100.0
        if control < bottom:
            return speed_dn * (control - bottom) / bottom
        if control > top:
            return speed_up * (control - top) / (1000.0 - top)
        return 0.0

    def _rc_override(self, msg: MAVLinkMessage) -> None:
        """The throttle channel (3) of RC_CHANNELS_OVERRIDE: a pilot's stick. 0 releases it, 65535 leaves it."""
        pwm = int(msg.chan3_raw)
        if pwm == RC_IGNORE:
            return
        self._rc_throttle = None if pwm == RC_RELEASE else (pwm, self._now_us / 1e6)
        if self.armed and self.mode == _LOITER and self._pilot_climb_rate_m_s() > 0.0:
            self._auto_armed = True  # a pilot raising the throttle sets auto_armed (Copter's auto_armed logic)

    def _update_voltage_compensation(self, dt_s: float, pv: Mapping[str, float]) -> None:
        """The battery monitor's resting voltage and the motors' lift_max (update_lift_max_from_batt_voltage)."""
        self._batt_read_s += dt_s
        if self._batt_read_s >= BATT_READ_PERIOD_S - 1e-9:  # AP_BattMonitor::read runs at 10 Hz
            self._resting.update(self._battery.voltage_v, self._battery_current_a(), self._batt_read_s)
            self._batt_read_s = 0.0
        resting = self._resting.resting_v
        self._volt_comp.update(resting, pv["MOT_BAT_VOLT_MAX"], pv["MOT_BAT_VOLT_MIN"], pv["MOT_THST_EXPO"], dt_s)

    def _auto_disarm(self, dt_s: float, out: list[Outgoing], delay: float) -> None:
        """DISARM_DELAY (`delay`, s) after landing with the motors armed."""
        if not self.armed or delay <= 0.0 or not self._land.landed:
            self._disarm_timer_s = 0.0
            return
        self._disarm_timer_s += dt_s
        if self._disarm_timer_s >= delay - 1e-9:
            self._disarm(out)

    # ---- unrequested messages --------------------------------------------------------------------------------------

    def _periodic(self, now_s: float, out: list[Outgoing]) -> None:
        if not self._booted:
            self._boot_messages(now_s, out)
        now_us = self._now_us
        if now_us < self._next_timesync_us and now_us < self._next_stats_us:
            return
        self._timers(now_s, out)

    def _boot_messages(self, now_s: float, out: list[Outgoing]) -> None:
        """The boot banner, "ready" and the EKF origin, each at its sim time."""
        while self._banner_next < len(BOOT_BANNER) and now_s + 1e-9 >= BOOT_BANNER[self._banner_next][0]:
            _, severity, text = BOOT_BANNER[self._banner_next]
            out.append(Outgoing(statustext(severity, text), 1, None))
            self._banner_next += 1
        if not self._ready and now_s + 1e-9 >= BOOT_READY_S:
            self._ready = True
        if not self._origin_set and self.config.position_source and now_s + 1e-9 >= self.config.position_source_delay_s:
            self._set_origin(out)
            out.append(Outgoing(statustext(6, ORIGIN_TEXTS[0]), 1, None))
            out.append(Outgoing(statustext(6, f"Field Elevation Set: {round(self.config.home_alt_m)}m"), 1, None))
            out.extend(Outgoing(statustext(6, t), 1, None) for t in ORIGIN_TEXTS[1:])
        origin_done = self._origin_set or not self.config.position_source
        self._booted = self._banner_next >= len(BOOT_BANNER) and self._ready and origin_done

    def _timers(self, now_s: float, out: list[Outgoing]) -> None:
        """The TIMESYNC every 10 s and the statistics parameters every 30 s."""
        if self._now_us >= self._next_timesync_us:
            out.append(Outgoing(mavlink.MAVLink_timesync_message(0, self._now_us * 1000), 1, None))
            self._next_timesync_us += TIMESYNC_INTERVAL_US
        if self._now_us >= self._next_stats_us:
            self._next_stats_us += STATS_INTERVAL_US
            flight = int(self._flight_time_s)
            if flight != self._saved_flight_time:
                self._saved_flight_time = flight
                self.params.set_internal("STAT_FLTTIME", flight)
                out.append(self.param_protocol.announce("STAT_FLTTIME"))
            self.params.set_internal("STAT_RUNTIME", int(now_s))
            out.append(self.param_protocol.announce("STAT_RUNTIME"))

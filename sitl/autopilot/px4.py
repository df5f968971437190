"""PX4 (v1.14) multicopter as it presents itself over MAVLink.

HEARTBEAT: type 2, autopilot 12 (PX4), custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h),
base_mode = CUSTOM_MODE_ENABLED plus the flags PX4's get_mavlink_navigation_mode sets per mode (manual
modes MANUAL_INPUT [+ STABILIZE] [+ GUIDED for Position]; AUTO and OFFBOARD AUTO | STABILIZE | GUIDED)
and SAFETY_ARMED. system_status: STANDBY disarmed, ACTIVE armed, CRITICAL armed in a failsafe.

Default streams as PX4's "onboard" MAVLink mode (the companion's link), so no request is needed.
Commands answer as Commander does: a refused mode switch or arming is TEMPORARILY_REJECTED (1) with a
critical STATUSTEXT ("Switching to Offboard is currently not available", "Arming denied: ...").

OFFBOARD: the switch is accepted only while an offboard setpoint stream is alive (here: accepted
SET_ATTITUDE_TARGETs at >= 2 Hz, i.e. no gap over 0.5 s, for at least the last 1 s). In OFFBOARD, no
setpoint for COM_OF_LOSS_T -> the COM_OBL_RC_ACT action. `thrust` is normalized collective thrust 0..1.
No RC exists in the simulation, so the manual modes are refused, as PX4 refuses them without manual
control.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.control.frames import quat_from_euler
from sitl.autopilot.attitude import yaw_of
from sitl.autopilot.climb import LevelHoldFallback, angle_boost
from sitl.autopilot.flavour import (
    ACCEPTED,
    FORCE_MAGIC,
    TEMPORARILY_REJECTED,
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
from sitl.autopilot.params import PX4_PARAMS, ParamTable
from sitl.autopilot.position import PositionHold, PositionHoldGains
from sitl.autopilot.types import AttitudeDemand, AxisDemands
from sitl.physics.types import Vec3

# px4_custom_mode.h
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6

Mode = tuple[int, int]  # (main, sub); sub is 0 outside AUTO
MANUAL: Mode = (MAIN_MANUAL, 0)
ALTCTL: Mode = (MAIN_ALTCTL, 0)
POSCTL: Mode = (MAIN_POSCTL, 0)
ACRO: Mode = (MAIN_ACRO, 0)
OFFBOARD: Mode = (MAIN_OFFBOARD, 0)
STABILIZED: Mode = (MAIN_STABILIZED, 0)
TAKEOFF: Mode = (MAIN_AUTO, SUB_TAKEOFF)
LOITER: Mode = (MAIN_AUTO, SUB_LOITER)
MISSION: Mode = (MAIN_AUTO, SUB_MISSION)
RTL: Mode = (MAIN_AUTO, SUB_RTL)
LAND: Mode = (MAIN_AUTO, SUB_LAND)

MODE_NAMES: Mapping[Mode, str] = {
    MANUAL: "Manual",
    ALTCTL: "Altitude",
    POSCTL: "Position",
    ACRO: "Acro",
    OFFBOARD: "Offboard",
    STABILIZED: "Stabilized",
    TAKEOFF: "Takeoff",
    LOITER: "Hold",
    MISSION: "Mission",
    RTL: "Return",
    LAND: "Land",
}
MANUAL_MODES = (MANUAL, ALTCTL, POSCTL, ACRO, STABILIZED)  # need manual control (RC), which never exists here

F_CUSTOM, F_AUTO, F_GUIDED, F_STABILIZE, F_MANUAL, F_ARMED = 1, 4, 8, 16, 64, 128
AUTO_FLAGS = F_AUTO | F_STABILIZE | F_GUIDED

# COM_OBL_RC_ACT -> (mode shown, what flies): 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold,
# 6 Terminate, 7 Disarm. Without RC, Manual falls back to Land; Return lands in place (no navigator here).
OFFBOARD_LOSS_MODE: Mapping[int, Mode | None] = {
    0: POSCTL,
    1: ALTCTL,
    2: LAND,
    3: RTL,
    4: LAND,
    5: LOITER,
    6: None,
    7: None,
}
OFFBOARD_LOSS_NAME: Mapping[int, str] = {
    0: "Position",
    1: "Altitude",
    2: "Land",
    3: "Return",
    4: "Land",
    5: "Hold",
    6: "Terminate",
    7: "Disarm",
}

STREAM_GAP_MAX_S = 0.5  # >= 2 Hz
STREAM_MIN_DURATION_S = 1.0
LAND_DETECTOR_TRIGGER_S = 1.0
# Hold's position loop: PX4 v1.14's defaults (MPC_XY_P, MPC_XY_VEL_P_ACC, MPC_XY_VEL_I_ACC, MPC_XY_VEL_MAX, MPC_ACC_HOR)
# on the same cascade as ArduPilot's (sitl/autopilot/position.py)
HOLD_GAINS = PositionHoldGains(pos_p=0.95, vel_p=1.8, vel_i=0.4, speed_max_m_s=12.0, accel_max_m_s2=3.0)

HZ = {  # PX4 "onboard" mode defaults (mavlink_main.cpp), Hz
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 10.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
DEFAULT_INTERVALS_US = {k: round(1e6 / v) for k, v in HZ.items()}

FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (3 << 8) | 255  # v1.14.3, FIRMWARE_VERSION_TYPE_OFFICIAL
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_FTP
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)

SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
)


def custom_mode_of(mode: Mode) -> int:
    return (mode[0] << 16) | (mode[1] << 24)


class Px4Flavour(Flavour):
    """PX4 multicopter: AUTO (Hold, Takeoff, Land, Return), OFFBOARD, with its failsafes."""

    autopilot_type = mavlink.MAV_AUTOPILOT_PX4
    param_bytewise = True
    param_index_always = True  # PX4 always reports the parameter's index

    def __init__(
        self,
        config: FlavourConfig,
        attitude: AttitudeController,
        mixer: Mixer,
        climb: ClimbController,
        param_values: Mapping[str, float] | None = None,
    ) -> None:
        initial = dict(param_values or {})
        initial.update(dict(config.param_values))
        table = ParamTable(PX4_PARAMS, initial)
        super().__init__(config, attitude, mixer, climb, table, DEFAULT_INTERVALS_US, LAND_DETECTOR_TRIGGER_S)
        self.mode: Mode = LOITER
        self.failsafe = False
        self._fallback = LevelHoldFallback(climb)  # type: ignore[arg-type]
        self._hold = PositionHold()  # Hold's horizontal point
        self._stream_start_s: float | None = None
        self._stream_last_s: float | None = None
        self._taken_off = False
        self._landed_timer_s = 0.0
        self._flying = False  # the loops ran last tick (motors under control, not idling on the ground)

    def _p(self, name: str) -> float:
        return self.params.value(name)

    def _hover_throttle(self) -> float:
        return self._p("MPC_THR_HOVER")

    def _battery_capacity_mah(self) -> float:
        return self._p("BAT1_CAPACITY")

    def offboard_available(self, now_s: float) -> bool:
        """An offboard setpoint stream is alive: no gap over 0.5 s, for at least the last 1 s."""
        if self._stream_last_s is None or self._stream_start_s is None:
            return False
        return now_s - self._stream_last_s <= STREAM_GAP_MAX_S and now_s - self._stream_start_s >= STREAM_MIN_DURATION_S

    # ---- messages --------------------------------------------------------------------------------------------

    def _msg_heartbeat(self) -> MAVLinkMessage:
        main, _ = self.mode
        if main in (MAIN_AUTO, MAIN_OFFBOARD):
            flags = AUTO_FLAGS
        elif main == MAIN_ACRO:
            flags = F_MANUAL
        elif main == MAIN_POSCTL:
            flags = F_MANUAL | F_STABILIZE | F_GUIDED
        else:
            flags = F_MANUAL | F_STABILIZE
        base = F_CUSTOM | flags | (F_ARMED if self.armed else 0)
        if not self.armed:
            status = mavlink.MAV_STATE_STANDBY
        else:
            status = mavlink.MAV_STATE_CRITICAL if self.failsafe else mavlink.MAV_STATE_ACTIVE
        return mavlink.MAVLink_heartbeat_message(2, 12, base, custom_mode_of(self.mode), status, 3)

    def _sys_status_sensors(self) -> tuple[int, int, int]:
        health = SENSORS | (mavlink.MAV_SYS_STATUS_PREARM_CHECK if self._ready_to_arm() else 0)
        return SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK, SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK, health

    def _landed_state(self) -> int:
        if self.land_complete:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode == TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.mode in (LAND, RTL):
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _msg_autopilot_version(self) -> MAVLinkMessage:
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, list(b"uamsitl1"), [0] * 8, [0] * 8, 0x26AC, 0x0011, 1, [0] * 18
        )

    # ---- commands ----------------------------------------------------------------------------------------------

    def _ready_to_arm(self) -> bool:
        return self._now_us >= round(self.config.arming_settle_s * 1e6)

    def _command(self, cmd: int, p: tuple[float, ...], src: MAVLinkMessage, link: int) -> tuple[int, list[Outgoing]]:
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            action = round(p[0])
            forced = round(p[1]) == FORCE_MAGIC
            if action == 1:
                return self._arm(forced)
            if action == 0:
                return self._disarm_command(forced)
            return UNSUPPORTED, [Outgoing(statustext(2, f"Unsupported ARM_DISARM param: {p[0]:.3f}"), 1, None)]
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            return self._set_mode_command(int(p[0]), int(p[1]), int(p[2]))
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            return self._switch(LAND, [Outgoing(statustext(6, "Landing at current position"), 1, None)])
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self._switch(TAKEOFF, [])
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._switch(RTL, [Outgoing(statustext(6, "Returning to launch"), 1, None)])
        return UNSUPPORTED, []

    def _set_mode_message(self, msg: MAVLinkMessage, link: int) -> list[Outgoing]:
        # PX4 turns SET_MODE into VEHICLE_CMD_DO_SET_MODE; Commander's answer is a COMMAND_ACK for 176.
        main = (msg.custom_mode >> 16) & 0xFF
        sub = (msg.custom_mode >> 24) & 0xFF
        result, extras = self._set_mode_command(msg.base_mode, main, sub)
        return [self._ack(msg, mavlink.MAV_CMD_DO_SET_MODE, result, link), *extras]

    def _set_mode_command(self, base: int, main: int, sub: int) -> tuple[int, list[Outgoing]]:
        if not base & F_CUSTOM:
            return TEMPORARILY_REJECTED, []
        if main == MAIN_AUTO:
            if sub == 0:
                sub = SUB_MISSION
            if sub not in (SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND):
                return TEMPORARILY_REJECTED, [Outgoing(statustext(2, "Unsupported auto mode"), 1, None)]
            return self._switch((MAIN_AUTO, sub), [])
        if main in (MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED):
            return self._switch((main, 0), [])
        return TEMPORARILY_REJECTED, []

    def _switch(self, mode: Mode, extras: list[Outgoing]) -> tuple[int, list[Outgoing]]:
        now_s = self._now_us / 1e6
        if mode in MANUAL_MODES or mode == MISSION or (mode == OFFBOARD and not self.offboard_available(now_s)):
            return TEMPORARILY_REJECTED, [
                Outgoing(statustext(2, f"Switching to {MODE_NAMES[mode]} is currently not available"), 1, None)
            ]
        self._enter(mode)
        return ACCEPTED, extras

    def _enter(self, mode: Mode) -> None:
        if mode != self.mode:
            self._fallback.stop()
            if self._flying:
                self.climb.reset(self._throttle_applied - self._hover_throttle())
        self.mode = mode
        self.failsafe = False

    def _start_in_air(self, out: list[Outgoing]) -> None:
        """The hover start: armed, taken off and holding in Hold (AUTO LOITER) where it is."""
        self._start_flying(out)
        self._enter(LOITER)
        self._taken_off = self._flying = True

    def _pilot_mode_switch(self, to_attitude: bool) -> tuple[int, list[Outgoing]]:
        """The operator's switch: OFFBOARD (refused until the setpoint stream is up, as PX4 refuses it), or back
        to Hold."""
        return self._switch(OFFBOARD if to_attitude else LOITER, [])

    def _arm(self, forced: bool) -> tuple[int, list[Outgoing]]:
        if self.armed:
            return ACCEPTED, []
        if not forced and not self._ready_to_arm():
            return TEMPORARILY_REJECTED, [
                Outgoing(statustext(2, "Arming denied: Resolve system health failures first"), 1, None)
            ]
        self.armed = True
        self._arm_time_s = self._now_us / 1e6
        self._taken_off = False
        self._landed_timer_s = 0.0
        out: list[Outgoing] = [Outgoing(statustext(6, "Armed by external command"), 1, None)]
        self._set_home_here(out)
        return ACCEPTED, out

    def _disarm_command(self, forced: bool) -> tuple[int, list[Outgoing]]:
        if not self.armed:
            return ACCEPTED, []
        if not forced and not self.land_complete:
            return TEMPORARILY_REJECTED, [Outgoing(statustext(2, "Disarming denied: not landed"), 1, None)]
        out: list[Outgoing] = []
        self._disarm("external command", out)
        return ACCEPTED, out

    def _disarm(self, reason: str, out: list[Outgoing]) -> None:
        self.armed = False
        self.failsafe = False
        self._fallback.stop()
        out.append(Outgoing(statustext(6, f"Disarmed by {reason}"), 1, None))

    # ---- setpoints ---------------------------------------------------------------------------------------------

    def _attitude_target_message(self, now_s: float, msg: MAVLinkMessage) -> bool:
        mask = msg.type_mask
        if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            q = self.attitude.target_q_wxyz
        else:
            q = tuple(float(c) for c in msg.q)
            n = quat_norm(q)
            if not all(math.isfinite(c) for c in q) or n < 1e-6:
                return False
            q = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
        rates = None if mask & 0b111 == 0b111 else (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
        if rates is not None:
            rates = tuple(0.0 if mask & (1 << i) else r for i, r in enumerate(rates))  # per-axis ignore bits
        if (rates is not None and not all(math.isfinite(r) for r in rates)) or not math.isfinite(msg.thrust):
            return False
        thrust = 0.0 if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE else min(max(msg.thrust, 0.0), 1.0)
        self._setpoint = _Setpoint(q, rates, thrust, now_s)  # type: ignore[arg-type]
        if self._stream_last_s is None or now_s - self._stream_last_s > STREAM_GAP_MAX_S:
            self._stream_start_s = now_s
        self._stream_last_s = now_s
        return True

    # ---- the loop ------------------------------------------------------------------------------------------------

    def _update(self, dt_s: float, now_s: float, accel_ned_m_s2: Vec3, out: list[Outgoing]) -> None:
        pv = self.param_protocol.values()
        if self.mode == OFFBOARD and self.armed and not self.failsafe:
            last = self._stream_last_s
            if last is None or now_s - last > pv["COM_OF_LOSS_T"]:
                self._offboard_lost(out)
        if not self.armed:
            self._flying = False
            self._idle(pv["PWM_MAIN_MIN"])
        else:
            spool_t = pv["COM_SPOOLUP_TIME"]
            spool = 1.0 if spool_t <= 0.0 else min(1.0, (now_s - self._arm_time_s) / spool_t)
            demand = self._demand(dt_s, now_s, pv)
            if demand is None or spool <= 0.0:
                self._flying = False
                self.attitude.reset(self._att.q_wxyz)
                output = self.mixer.mix(AxisDemands(0.0, 0.0, 0.0, 0.0), True, 0.0)
                self._motor_pwm, self._motor_fraction = output.pwm_us, output.thrust_fraction
                self._throttle_applied, self._mixer_output = 0.0, output
            else:
                if not self._flying:
                    self.climb.reset(0.0)
                self._flying = True
                self._fly(dt_s, demand, spool)
        floor = self._mixer_output is not None and self._mixer_output.limit_throttle_lower
        was_landed = self._land.landed
        self._update_land_detector(dt_s, accel_ned_m_s2, self._flying, floor)
        if not self._land.landed:
            self._taken_off = True
        self._auto_disarm(dt_s, now_s, was_landed, out, pv)

    def _demand(self, dt_s: float, now_s: float, pv: Mapping[str, float]) -> AttitudeDemand | None:
        """Attitude demand while armed, None = motors idle on the ground."""
        hover = pv["MPC_THR_HOVER"]
        down, vd = self._pos.pos_ned_m[2], self._pos.vel_ned_m_s[2]
        q_body = self._att.q_wxyz
        if self.mode == OFFBOARD and not self.failsafe:
            sp = self._setpoint
            if sp is None:
                return None
            return AttitudeDemand(sp.q_wxyz, sp.body_rates_frd_rad_s, sp.thrust)
        if self.mode == TAKEOFF:
            height = self._home_ned_m[2] - down
            if height >= pv["MIS_TAKEOFF_ALT"]:
                self._enter(LOITER)
            else:
                throttle = self.climb.update(dt_s, pv["MPC_TKO_SPEED"], vd, hover)
                return self._attitude_demand_level(angle_boost(throttle, q_body))
        if self.land_complete:
            return None
        if self.mode in (LAND, RTL):
            throttle = self.climb.update(dt_s, -pv["MPC_LAND_SPEED"], vd, hover)
            return self._attitude_demand_level(angle_boost(throttle, q_body))
        # Hold, Position, Altitude (after a failsafe): hold the altitude; Hold with a position estimate also holds
        # the point where it was entered (PX4's auto loiter), the others fly level
        if not self._fallback.active:
            self._fallback.start(self.attitude.target_q_wxyz, down, self._throttle_applied, hover)
            self._hold.reset((self._pos.pos_ned_m[0], self._pos.pos_ned_m[1]))
        demand = self._fallback.update(dt_s, down, vd, hover, q_body)
        if self.mode != LOITER or not self._origin_set:
            return demand
        (n, e, _), (vn, ve, _) = self._pos.pos_ned_m, self._pos.vel_ned_m_s
        yaw = yaw_of(demand.q_wxyz)
        lean_max = math.radians(pv["MPC_TILTMAX_AIR"])
        roll, pitch = self._hold.update(dt_s, HOLD_GAINS, (n, e), (vn, ve), yaw, lean_max)
        return AttitudeDemand(quat_from_euler((roll, pitch, yaw)), (0.0, 0.0, 0.0), demand.throttle)

    def _offboard_lost(self, out: list[Outgoing]) -> None:
        action = int(self._p("COM_OBL_RC_ACT"))
        out.append(Outgoing(statustext(2, f"Offboard control lost, failsafe: {OFFBOARD_LOSS_NAME[action]}"), 1, None))
        mode = OFFBOARD_LOSS_MODE[action]
        if mode is None:
            self._disarm("failsafe", out)
            return
        self._enter(mode)
        self.failsafe = True

    def _auto_disarm(
        self, dt_s: float, now_s: float, was_landed: bool, out: list[Outgoing], pv: Mapping[str, float]
    ) -> None:
        if not self.armed:
            return
        prflt = pv["COM_DISARM_PRFLT"]
        if not self._taken_off and prflt > 0.0 and now_s - self._arm_time_s >= prflt - 1e-9:
            self._disarm("auto preflight disarming", out)
            return
        land_t = pv["COM_DISARM_LAND"]
        if self._taken_off and self.land_complete and land_t > 0.0:
            self._landed_timer_s = 0.0 if not was_landed else self._landed_timer_s + dt_s
            if self._landed_timer_s >= land_t - 1e-9:
                self._disarm("landing", out)
        else:
            self._landed_timer_s = 0.0

    def _periodic(self, now_s: float, out: list[Outgoing]) -> None:
        if not self._origin_set and self.config.position_source and now_s + 1e-9 >= self.config.position_source_delay_s:
            self._set_origin(out)

"""The flight-controller emulation's MAVLink behaviour: the shared base of the ArduPilot and PX4 flavours.

Pure objects: no sockets, no clock. The server hands every received message (already filtered to this
system) to `handle_message`, and calls `tick` once per physics step with the simulation time; both
return `Outgoing` messages (pymavlink ardupilotmega MAVLink 2 objects, unpacked) for the server to
send from the given component id, to one link or to all of them. Every time field carries simulation
time since boot (`now_s`).

Frames and units follow `sitl/physics/types.py`: NED world, FRD body, quaternions (w, x, y, z) body ->
NED, SI units; MAVLink's own units (cm, cdeg, mm, mV, cA) appear only when a message is built.

What the base does for both flavours: links and per-link streams (SET_MESSAGE_INTERVAL, REQUEST_MESSAGE,
GET_MESSAGE_INTERVAL), the PARAM protocol (`ParamProtocol`, param_protocol.py), TIMESYNC replies, DO_SET_SERVO and the
arm-servo PWM -> angle map, the land detector (`land_detector.py`), the battery monitor (`battery_monitor.py`), the
ground-truth / load-cell components (`truth.py`), through `MessageBuilders` (`builders.py`) the streamed messages,
and the hover start with its emulated pilot (`FlavourConfig.start_airborne`, `pilot_handover_s`). The flavours
decide modes, arming, the spool-up and what a setpoint means.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import operator
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import ClassVar, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.control.params import param, validate
from sitl.autopilot.battery_monitor import BatteryMonitor
from sitl.autopilot.builders import MessageBuilders
from sitl.autopilot.climb import level_attitude_demand
from sitl.autopilot.land_detector import LandDetector
from sitl.autopilot.param_protocol import ParamProtocol
from sitl.autopilot.params import MavParamType, ParamTable
from sitl.autopilot.streams import StreamScheduler
from sitl.autopilot.truth import GroundTruthPublisher, LoadCellPublisher
from sitl.autopilot.types import AttitudeDemand, AxisDemands, MixerOutput, Outgoing
from sitl.physics.battery import BatteryParams
from sitl.physics.types import AttitudeSample, LoadCellSample, PositionSample, Quat, Vec3, WorldState

MAVLinkMessage = mavlink.MAVLink_message
log = logging.getLogger(__name__)

GRAVITY_M_S2 = 9.80665
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: skip checks
_TICK_DT_MAX_S = 0.05  # a longer gap between ticks is clamped (the loops see at most this step)
MAIN_LOOP_PERIOD_US = 2500  # 400 Hz, ArduCopter's SCHED_LOOP_RATE default (PX4's rate loop runs faster, 250 Hz+)
PILOT_RETRY_S = 0.5  # the emulated pilot tries a refused mode switch again after this (sim time)
PILOT_HANDOVER_MAX_S = 3600.0
ARMED_BEFORE_START_S = -3600.0  # a hover start's arming time (sim time): long before t = 0

# MAV_RESULT
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED  # 0
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # 1
DENIED = mavlink.MAV_RESULT_DENIED  # 2
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED  # 3
FAILED = mavlink.MAV_RESULT_FAILED  # 4


@dataclasses.dataclass(frozen=True, slots=True)
class TickOutput:
    outgoing: list[Outgoing]
    motor_pwm_us: tuple[float, float, float, float]
    servo_angle_cmd_rad: float  # arm servo angle command for the physics (from the servo PWM by the map)
    aux_servo_pwm_us: Mapping[int, int]  # servos 5-16 -> PWM (9 = arm by default), as they were at this tick

    @property
    def servo_pwm_us(self) -> dict[int, int]:
        """Servo number -> PWM as SERVO_OUTPUT_RAW reports it: 1-4 the motors (rounded), then 5-16."""
        m = self.motor_pwm_us
        return {1: round(m[0]), 2: round(m[1]), 3: round(m[2]), 4: round(m[3]), **self.aux_servo_pwm_us}


class AttitudeController(Protocol):
    """What `sitl.autopilot.attitude` provides (ArduAttitudeController, NgftsmcAttitudeController)."""

    def reset(self, q_wxyz: Quat) -> None: ...

    def update(self, dt_s: float, demand: AttitudeDemand, measured: AttitudeSample) -> AxisDemands: ...

    def note_mixer_limits(self, output: MixerOutput) -> None: ...

    @property
    def target_q_wxyz(self) -> Quat: ...

    @property
    def target_rates_frd_rad_s(self) -> Vec3: ...


class Mixer(Protocol):
    def mix(
        self,
        demands: AxisDemands,
        armed: bool,
        spool: float,
        throttle_avg_max: float | None = None,
        lift_max: float = 1.0,
        v_filt: float = 1.0,
    ) -> MixerOutput: ...


class ClimbController(Protocol):
    def reset(self, integrator: float = 0.0) -> None: ...

    def update(
        self, dt_s: float, climb_rate_target_m_s: float, vel_down_m_s: float, hover_throttle: float
    ) -> float: ...


@dataclasses.dataclass(frozen=True, slots=True)
class ArmServoMap:
    """The arm servo: which servo output drives it and the linear PWM -> joint angle map."""

    servo: int = param(9, unit="-", min=1, max=16, doc="servo output number driving the arm joint")
    pwm_min_us: float = param(1100.0, unit="us", min=500.0, max=2500.0, doc="PWM at one end of travel")
    pwm_max_us: float = param(1900.0, unit="us", min=500.0, max=2500.0, doc="PWM at the other end")
    angle_at_min_rad: float = param(0.0, unit="rad", min=-math.pi, max=math.pi, doc="joint angle at pwm_min")
    angle_at_max_rad: float = param(math.pi / 2, unit="rad", min=-math.pi, max=math.pi, doc="joint angle at pwm_max")
    initial_angle_rad: float = param(0.0, unit="rad", min=-math.pi, max=math.pi, doc="command before any PWM")

    def __post_init__(self) -> None:
        validate(self)
        if isinstance(self.servo, bool) or not float(self.servo).is_integer():
            raise ValueError(f"ArmServoMap.servo = {self.servo!r} must be an integer")
        if self.pwm_max_us <= self.pwm_min_us:
            raise ValueError(f"ArmServoMap.pwm_max_us = {self.pwm_max_us!r} must exceed pwm_min_us")

    def angle_rad(self, pwm_us: float) -> float:
        """Joint angle for a PWM (clamped to the travel; 0 = no pulse keeps `initial_angle_rad`)."""
        if pwm_us <= 0.0:
            return self.initial_angle_rad
        pwm = min(max(pwm_us, self.pwm_min_us), self.pwm_max_us)
        f = (pwm - self.pwm_min_us) / (self.pwm_max_us - self.pwm_min_us)
        return self.angle_at_min_rad + f * (self.angle_at_max_rad - self.angle_at_min_rad)


@dataclasses.dataclass(frozen=True, slots=True)
class FlavourConfig:
    """Flight-controller emulation settings (both flavours)."""

    attitude_controller: str = "ardupilot"  # "ardupilot" (cascaded P / PID) or "ngftsmc" (the paper's)
    arm_servo: ArmServoMap = dataclasses.field(default_factory=ArmServoMap)
    arming_settle_s: float = param(
        15.0, unit="s", min=0.0, max=600.0, doc="arming refused before this sim time after boot (sensors settling)"
    )
    arming_delay_s: float = param(
        2.0, unit="s", min=0.0, max=10.0, doc="motors held at MOT_PWM_MIN after arming (Copter's ARMING_DELAY_SEC)"
    )
    position_source_delay_s: float = param(
        5.0, unit="s", min=0.0, max=600.0, doc="sim time after boot when the position source (EKF origin) is up"
    )
    # False: no position source ever (no GPS, no external navigation): the EKF origin is never set, a
    # LOCAL_POSITION_NED / GLOBAL_POSITION_INT interval is ACCEPTED but the message is never sent, and the
    # position modes (GUIDED, LOITER) cannot be armed in or entered while armed; as real ArduPilot without one
    position_source: bool = True
    home_lat_deg: float = param(-35.3632610, unit="deg", min=-90.0, max=90.0, doc="EKF origin latitude")
    home_lon_deg: float = param(149.1652299, unit="deg", min=-180.0, max=180.0, doc="EKF origin longitude")
    home_alt_m: float = param(584.09, unit="m", min=-500.0, max=9000.0, doc="EKF origin altitude AMSL")
    unix_time_at_boot_s: float = param(
        1.7e9, unit="s", min=0.0, max=4.0e9, doc="SYSTEM_TIME once time is known (position source up)"
    )
    battery_current_at_full_a: float = param(
        76.2, unit="A", min=0.0, max=500.0, doc="battery current at all motors' full thrust (linear in thrust)"
    )
    battery: BatteryParams = dataclasses.field(default_factory=BatteryParams)  # sag off by default
    ground_truth_component: int = param(25, unit="-", min=2, max=255, doc="component id of the truth rig")
    ground_truth_rate_hz: float = param(100.0, unit="Hz", min=1.0, max=1000.0, doc="ground-truth (CTRUTH) rate")
    load_cell_component: int = param(158, unit="-", min=2, max=255, doc="component id of the load-cell board")
    param_values: tuple[tuple[str, float], ...] = ()  # initial parameter values (name, value); a mapping is accepted
    # A hover start (short rehearsals and campaign runs): the vehicle is already flying at t = 0, as a pilot would
    # have flown it up near the target: booted, position source up, armed and hovering at the hover throttle in
    # the flavour's hold mode (ArduPilot LOITER, PX4 Hold). The world must start in the air with it
    # (scenario.initial_on_ground false; sitl/config.py checks the pair).
    start_airborne: bool = False
    # The emulated pilot's hand-over (with start_airborne): from this sim time on, the transmitter's flight-mode
    # switch goes to the attitude mode (GUIDED_NOGPS, OFFBOARD), tried again every PILOT_RETRY_S while the
    # autopilot refuses it (PX4 refuses OFFBOARD until a setpoint stream is up). None: no emulated pilot.
    # `Flavour.pilot_take_back()` is the same pilot switching back to the hold mode.
    pilot_handover_s: float | None = None

    def __post_init__(self) -> None:
        if self.attitude_controller not in ("ardupilot", "ngftsmc"):
            raise ValueError(
                f"FlavourConfig.attitude_controller = {self.attitude_controller!r}; allowed: 'ardupilot', 'ngftsmc'"
            )
        if not isinstance(self.arm_servo, ArmServoMap):
            raise ValueError("FlavourConfig.arm_servo must be an ArmServoMap")
        if not isinstance(self.battery, BatteryParams):
            raise ValueError("FlavourConfig.battery must be a BatteryParams")
        for name in ("position_source", "start_airborne"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"FlavourConfig.{name} = {getattr(self, name)!r} must be true or false")
        h = self.pilot_handover_s
        if h is not None:
            if isinstance(h, bool) or not isinstance(h, int | float) or not 0.0 <= h <= PILOT_HANDOVER_MAX_S:
                raise ValueError(
                    f"FlavourConfig.pilot_handover_s = {h!r} must be a sim time in [0, {PILOT_HANDOVER_MAX_S:g}] s "
                    "or null"
                )
            if not self.start_airborne:
                raise ValueError(
                    "FlavourConfig.pilot_handover_s needs start_airborne: the emulated pilot hands over a vehicle "
                    "that is flying"
                )
        if self.start_airborne and not self.position_source:
            raise ValueError("FlavourConfig.start_airborne needs position_source: the hold mode holds a position")
        values = self.param_values
        if isinstance(values, Mapping):
            values = tuple(sorted(values.items()))
        else:
            values = tuple(tuple(pair) for pair in values)
        for pair in values:
            if len(pair) != 2 or not isinstance(pair[0], str):
                raise ValueError(f"FlavourConfig.param_values: {pair!r} is not a (name, value) pair")
        object.__setattr__(self, "param_values", values)
        validate(self)
        for name in ("ground_truth_component", "load_cell_component"):
            v = getattr(self, name)
            if isinstance(v, bool) or not float(v).is_integer() or v == 1:
                raise ValueError(f"FlavourConfig.{name} = {v!r} must be an integer component id other than 1")
        if self.ground_truth_component == self.load_cell_component:
            raise ValueError("FlavourConfig: ground_truth_component and load_cell_component must differ")


def statustext(severity: int, text: str) -> MAVLinkMessage:
    return mavlink.MAVLink_statustext_message(severity, text.encode("ascii")[:50], 0, 0)


def quat_norm(q: tuple[float, ...]) -> float:
    return math.sqrt(sum(map(operator.mul, q, q)))


def earth_accel_ned(q_wxyz: Quat, specific_force_frd: Vec3) -> Vec3:
    """Acceleration in NED from an accelerometer reading: R f + g e_down."""
    # rotation_from_quat's matrix written out (the same arithmetic, without building the matrix): this runs
    # in every main loop
    w, x, y, z = q_wxyz
    f0, f1, f2 = specific_force_frd
    return (
        (1 - 2 * (y * y + z * z)) * f0 + 2 * (x * y - w * z) * f1 + 2 * (x * z + w * y) * f2,
        2 * (x * y + w * z) * f0 + (1 - 2 * (x * x + z * z)) * f1 + 2 * (y * z - w * x) * f2,
        2 * (x * z - w * y) * f0 + 2 * (y * z + w * x) * f1 + (1 - 2 * (x * x + y * y)) * f2 + GRAVITY_M_S2,
    )


@dataclasses.dataclass(slots=True)
class _Setpoint:
    """The last accepted SET_ATTITUDE_TARGET, decoded."""

    q_wxyz: Quat
    body_rates_frd_rad_s: Vec3 | None
    thrust: float  # raw field (0..1; ArduPilot may read it as a climb-rate demand)
    received_s: float


class Flavour(MessageBuilders):
    """Shared MAVLink behaviour. Subclasses: `ArduPilotFlavour`, `Px4Flavour`."""

    system_id: int = 1
    component_id: int = 1
    autopilot_type: int = mavlink.MAV_AUTOPILOT_GENERIC
    param_bytewise: bool = False  # PX4 encodes integer parameters bytewise
    param_index_always: bool = False  # PX4 reports the index in a by-name PARAM_VALUE too (ArduPilot: -1)
    # message id -> builder name; what SET_MESSAGE_INTERVAL / REQUEST_MESSAGE accept
    STREAMABLE: ClassVar[Mapping[int, str]] = {
        mavlink.MAVLINK_MSG_ID_HEARTBEAT: "_msg_heartbeat",
        mavlink.MAVLINK_MSG_ID_SYS_STATUS: "_msg_sys_status",
        mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: "_msg_system_time",
        mavlink.MAVLINK_MSG_ID_ATTITUDE: "_msg_attitude",
        mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "_msg_attitude_quaternion",
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "_msg_local_position_ned",
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "_msg_global_position_int",
        mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: "_msg_servo_output_raw",
        mavlink.MAVLINK_MSG_ID_VFR_HUD: "_msg_vfr_hud",
        mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: "_msg_attitude_target",
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "_msg_extended_sys_state",
        mavlink.MAVLINK_MSG_ID_HOME_POSITION: "_msg_home_position",
        mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: "_msg_gps_global_origin",
        mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: "_msg_autopilot_version",
        mavlink.MAVLINK_MSG_ID_ALTITUDE: "_msg_altitude",
        mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: "_msg_battery_status",
    }
    PARAM_SEND_PER_TICK = 1  # PARAM_REQUEST_LIST answers paced at one PARAM_VALUE per tick (1 kHz)

    def __init__(
        self,
        config: FlavourConfig,
        attitude: AttitudeController,
        mixer: Mixer,
        climb: ClimbController,
        table: ParamTable,
        default_intervals_us: Mapping[int, int],
        land_trigger_s: float,
    ) -> None:
        self.config = config
        self.attitude = attitude
        self.mixer = mixer
        self.climb = climb
        self.params = table
        self.param_protocol = ParamProtocol(
            table, bytewise=self.param_bytewise, index_always=self.param_index_always, per_tick=self.PARAM_SEND_PER_TICK
        )
        self._streams = StreamScheduler(default_intervals_us)
        self._links: list[int] = []
        self._now_us = 0
        self._last_tick_s: float | None = None  # last main-loop run
        self._next_loop_us: int | None = None
        self._setpoint_flag = False
        self._setpoint: _Setpoint | None = None
        self.armed = False
        self._arm_time_s = 0.0
        self._land = LandDetector(land_trigger_s)
        self._motor_pwm: tuple[float, float, float, float] = (1000.0, 1000.0, 1000.0, 1000.0)
        self._motor_fraction: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self._throttle_applied = 0.0  # what ATTITUDE_TARGET.thrust reports (0 until spooled up)
        self._mixer_output: MixerOutput | None = None
        self._servo_pwm: dict[int, int] = {n: 0 for n in range(5, 17)}
        self._battery = BatteryMonitor(config.battery, config.battery_current_at_full_a)
        self._origin_set = False
        self._home_ned_m: Vec3 = (0.0, 0.0, 0.0)
        self._att: AttitudeSample = AttitudeSample(0.0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self._pos: PositionSample = PositionSample(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self._truth = GroundTruthPublisher(config.ground_truth_component, config.ground_truth_rate_hz)
        self._load_cell = LoadCellPublisher(config.load_cell_component)
        # caches for the per-step work (see `tick`)
        self._servo_dirty = True  # _servo_pwm changed since the servo outputs were last built
        self._out_motor_pwm: tuple[float, float, float, float] | None = None
        self._out_servo: Mapping[int, int] = MappingProxyType({})
        self._out_angle_rad = 0.0
        self._idle_output: TickOutput | None = None  # the last tick's output when it sent nothing
        # the hover start (done on the first tick, which has the first samples) and the emulated pilot's switches
        self._start_pending = config.start_airborne
        self._pilot_next_s: float | None = config.pilot_handover_s  # sim time of the next try, None = none due
        self._pilot_to_attitude = True  # what the next switch asks for: the attitude mode, else the hold mode
        self._start_throttle: float | None = None  # trim_hover_start
        self.pilot_log: list[tuple[float, str]] = []  # (sim time, what the emulated pilot did), for logs and tests

    # ---- the hover start and the emulated pilot ------------------------------------------------------

    def pilot_take_back(self) -> None:
        """The emulated pilot takes the vehicle back: on the next tick the transmitter's mode switch goes to the
        hold mode (ArduPilot LOITER, PX4 Hold), and the companion sees the attitude mode left, as it would see a
        real pilot's take-back (the operator flow's end: `uam rehearse --start hover` once the task is flown)."""
        self._pilot_to_attitude = False
        self._pilot_next_s = self._now_us / 1e6

    def _pilot_switch(self, now_s: float, out: list[Outgoing]) -> None:
        to_attitude = self._pilot_to_attitude
        result, extras = self._pilot_mode_switch(to_attitude)
        out.extend(extras)
        what = "the attitude mode" if to_attitude else "the hold mode"
        if result == ACCEPTED:
            self.pilot_log.append((now_s, f"the pilot switched to {what}"))
            log.info("emulated pilot: switched to %s at sim time %.3f s", what, now_s)
            self._pilot_next_s = None
        else:
            told = f"the pilot's switch to {what} refused (MAV_RESULT {result}); trying every {PILOT_RETRY_S:g} s"
            if not self.pilot_log or self.pilot_log[-1][1] != told:  # said once, not at every retry
                self.pilot_log.append((now_s, told))
                log.info("emulated pilot at sim time %.3f s: %s", now_s, told)
            self._pilot_next_s = now_s + PILOT_RETRY_S

    def _start_flying(self, out: list[Outgoing]) -> None:
        """What both flavours' hover starts share: armed long ago on the ground below, airborne, the position
        source up, the loops at the hover throttle and the vehicle's attitude."""
        n, e, _ = self._pos.pos_ned_m
        self.armed = True
        self._arm_time_s = ARMED_BEFORE_START_S
        self._land.landed, self._land.timer_s = False, 0.0
        self._set_origin(out)
        self._home_ned_m = (n, e, 0.0)  # armed on the ground below the start point
        hover = self._hover_throttle()
        self._throttle_applied = self._start_throttle if self._start_throttle is not None else hover
        self.attitude.reset(self._att.q_wxyz)
        self.climb.reset(self._throttle_applied - hover)  # the altitude loop's integrator where the hover left it
        self._last_tick_s = self._now_us / 1e6 - MAIN_LOOP_PERIOD_US / 1e6  # the loops ran a period ago

    def trim_hover_start(self, throttle: float) -> None:
        """The throttle the hover start flies at (the real vehicle's hover, which the altitude loop's integrator has
        found by then), instead of the hover parameter; before the first tick."""
        if not (math.isfinite(throttle) and 0.0 < throttle <= 1.0):
            raise ValueError(f"trim_hover_start: throttle = {throttle!r} must lie in (0, 1]")
        self._start_throttle = throttle

    def hover_throttle(self) -> float:
        """The hover throttle parameter (ArduPilot MOT_THST_HOVER, PX4 MPC_THR_HOVER)."""
        return self._hover_throttle()

    def _start_in_air(self, out: list[Outgoing]) -> None:
        raise NotImplementedError

    def _pilot_mode_switch(self, to_attitude: bool) -> tuple[int, list[Outgoing]]:
        """The pilot's mode switch: to the attitude mode (True) or the hold mode; (MAV_RESULT, messages)."""
        raise NotImplementedError

    # ---- public interface ----------------------------------------------------------------------------

    def add_link(self, link: int) -> None:
        """A new client endpoint exists (streams are per link)."""
        if link not in self._links:
            self._links.append(link)
            self._streams.add_link(link, self._now_us)
            self.param_protocol.add_link(link)

    def setpoint_received(self) -> bool:
        """True once per SET_ATTITUDE_TARGET received since the last call, accepted or not (lockstep pacing)."""
        flag, self._setpoint_flag = self._setpoint_flag, False
        return flag

    @property
    def land_complete(self) -> bool:
        return self._land.landed

    def handle_message(self, now_s: float, msg: MAVLinkMessage, link: int) -> list[Outgoing]:
        """React to one message addressed to this system; returns the immediate answers."""
        self._now_us = max(self._now_us, round(now_s * 1e6))
        if link not in self._links:
            self.add_link(link)
        t = msg.get_type()
        if t == "SET_ATTITUDE_TARGET":  # first: by far the most frequent
            # Lockstep pays one period for every setpoint received, taken or not: a companion streams them
            # before the autopilot is in a mode that takes them (and while it lands), and time must move then.
            self._attitude_target_message(now_s, msg)
            self._setpoint_flag = True
            return []
        if t == "COMMAND_LONG":
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            return self._command_message(msg, msg.command, p, link)
        if t == "COMMAND_INT":
            p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            return self._command_message(msg, msg.command, p, link)
        if t == "SET_MODE":
            return self._set_mode_message(msg, link)
        if t == "PARAM_REQUEST_LIST":
            self.param_protocol.request_list(link)
            return []
        if t == "PARAM_REQUEST_READ":
            return self.param_protocol.request_read(msg, link)
        if t == "PARAM_SET":
            return self.param_protocol.set(msg)[1]
        if t == "RC_CHANNELS_OVERRIDE":
            self._rc_override(msg)
            return []
        if t == "TIMESYNC":
            if msg.tc1 == 0:
                return [Outgoing(mavlink.MAVLink_timesync_message(self._now_us * 1000, msg.ts1), 1, link)]
            return []
        return []

    def tick(
        self,
        now_s: float,
        world: WorldState | Callable[[], WorldState],
        attitude: AttitudeSample,
        position: PositionSample,
        load_cell: LoadCellSample | None,
        imu: Callable[[], tuple[Quat, Vec3]] | None = None,
    ) -> TickOutput:
        """Advance the emulation to `now_s` (called every physics step) and return what it sends and outputs.

        `world` is the true state, or a function returning it (e.g. `World.state`): it is then called only on
        the steps that read the state (main-loop runs, ground-truth messages), which the server's hot path
        uses so that the 1 kHz step does not build a WorldState the 400 Hz loop and the 100 Hz rig never see.
        `imu`, when given, returns the true (q_wxyz, specific force FRD) that the main loop's land detector reads
        (e.g. `World.imu_truth`), so the 400 Hz loop does not build the whole state either."""
        now_us = round(now_s * 1e6)
        if now_us > self._now_us:
            self._now_us = now_us
        self._att, self._pos = attitude, position
        out: list[Outgoing] = []
        if self._start_pending:  # the hover start, from the first samples
            self._start_pending = False
            self._start_in_air(out)
        if self._pilot_next_s is not None and now_s + 1e-9 >= self._pilot_next_s:
            self._pilot_switch(now_s, out)
        # the main loop (modes, attitude controller, mixer) runs at MAIN_LOOP_HZ like the real scheduler;
        # between its runs the motor outputs hold, while streams and the truth rig run every physics step
        next_loop_us = self._next_loop_us
        if next_loop_us is None or now_us >= next_loop_us:
            dt = 0.0 if self._last_tick_s is None else min(max(now_s - self._last_tick_s, 0.0), _TICK_DT_MAX_S)
            self._last_tick_s = now_s
            if imu is not None:
                q_true, specific_force = imu()
            else:
                st = world() if callable(world) else world
                q_true, specific_force = st.q_wxyz, st.specific_force_frd_m_s2
            self._update(dt, now_s, earth_accel_ned(q_true, specific_force), out)
            self._battery.step(self.armed, self._motor_fraction, dt)
            nxt = now_us if next_loop_us is None else next_loop_us
            while nxt <= now_us:
                nxt += MAIN_LOOP_PERIOD_US
            self._next_loop_us = nxt
        self._periodic(now_s, out)
        t_us = self._now_us
        # Between main-loop runs most steps send nothing: each source is checked against its next due time
        # inline, so a quiet step costs a few comparisons and returns the previous (unchanged) output.
        streams = self._streams
        due = streams.next_due_us
        if due is not None and t_us >= due:
            for link, msg_id in streams.due(t_us):
                msg = self._build(msg_id)
                if msg is not None:
                    out.append(Outgoing(msg, self.component_id, link))
        params = self.param_protocol
        if params.pending:
            params.send_queued(out)
        rig = self._truth
        if t_us >= rig.next_due_us:
            component = rig.component
            out.extend(Outgoing(m, component) for m in rig.tick(t_us, world() if callable(world) else world))
        if load_cell is not None:  # a fitted load cell (None: the board does not exist on the bus)
            cell = self._load_cell.tick(t_us, load_cell)
            if cell:
                component = self._load_cell.component
                out.extend(Outgoing(m, component) for m in cell)
        if not out and not self._servo_dirty and self._motor_pwm is self._out_motor_pwm:
            idle = self._idle_output
            if idle is not None:
                return idle  # nothing sent, outputs held: the previous idle output (never mutated)
        return self._tick_output(out)

    def _tick_output(self, out: list[Outgoing]) -> TickOutput:
        """The tick's TickOutput; the servo map and (when nothing is sent) the object itself are reused while the
        outputs hold, which they do between main-loop runs (the objects are never mutated once returned)."""
        motor = self._motor_pwm
        if self._servo_dirty:
            arm = self.config.arm_servo
            self._out_angle_rad = arm.angle_rad(self._servo_pwm.get(arm.servo, 0))
            self._out_servo = MappingProxyType(dict(self._servo_pwm))  # a snapshot: DO_SET_SERVO changes the table
            self._servo_dirty = False
            self._idle_output = None
        if motor != self._out_motor_pwm:
            self._idle_output = None
        self._out_motor_pwm = motor  # (equal values: the new tuple is adopted so `tick`'s identity check holds)
        if out:
            return TickOutput(out, motor, self._out_angle_rad, self._out_servo)
        if self._idle_output is None:
            self._idle_output = TickOutput([], motor, self._out_angle_rad, self._out_servo)
        return self._idle_output

    # ---- subclass hooks ------------------------------------------------------------------------------

    def _update(self, dt_s: float, now_s: float, accel_ned_m_s2: Vec3, out: list[Outgoing]) -> None:
        """Run modes, arming logic, loops and the spool; set _motor_pwm, _motor_fraction, _throttle_applied.
        `accel_ned_m_s2`: the true acceleration (NED), what the land detector reads from the estimator."""
        raise NotImplementedError

    def _periodic(self, now_s: float, out: list[Outgoing]) -> None:
        """Unrequested messages (banner, TIMESYNC, statistics)."""
        raise NotImplementedError

    def _command(self, cmd: int, p: tuple[float, ...], src: MAVLinkMessage, link: int) -> tuple[int, list[Outgoing]]:
        """Flavour commands: (MAV_RESULT, messages to send after the ACK). UNSUPPORTED for unknown ones."""
        raise NotImplementedError

    def _attitude_target_message(self, now_s: float, msg: MAVLinkMessage) -> bool:
        """Decode a SET_ATTITUDE_TARGET; True when it was accepted as a setpoint."""
        raise NotImplementedError

    def _set_mode_message(self, msg: MAVLinkMessage, link: int) -> list[Outgoing]:
        raise NotImplementedError

    def _msg_heartbeat(self) -> MAVLinkMessage:
        raise NotImplementedError

    def _sys_status_sensors(self) -> tuple[int, int, int]:
        """(present, enabled, health) bitmasks of SYS_STATUS."""
        raise NotImplementedError

    def _landed_state(self) -> int:
        raise NotImplementedError

    def _msg_autopilot_version(self) -> MAVLinkMessage:
        raise NotImplementedError

    def _stream_allowed(self, msg_id: int) -> bool:
        return msg_id in self.STREAMABLE

    # ---- commands ------------------------------------------------------------------------------------

    def _ack(self, src: MAVLinkMessage, command: int, result: int, link: int) -> Outgoing:
        msg = mavlink.MAVLink_command_ack_message(command, result, 0, 0, src.get_srcSystem(), src.get_srcComponent())
        return Outgoing(msg, self.component_id, link)

    def _command_message(self, src: MAVLinkMessage, cmd: int, p: tuple[float, ...], link: int) -> list[Outgoing]:
        if not all(math.isfinite(v) for v in p[:4]):
            # NaN in the first four params is "unused" for some commands; treat as 0 there (MAVLink spec)
            p = tuple(0.0 if not math.isfinite(v) else v for v in p[:4]) + tuple(p[4:])
        result, extras = self._common_command(cmd, p, link)
        if result is None:
            result, extras = self._command(cmd, p, src, link)
        return [self._ack(src, cmd, result, link), *extras]

    def _common_command(self, cmd: int, p: tuple[float, ...], link: int) -> tuple[int | None, list[Outgoing]]:
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval = int(p[0]), int(p[1])
            if not self._stream_allowed(msg_id):
                return self._unknown_stream(msg_id)
            self._streams.set_interval(link, msg_id, interval, self._now_us)
            return ACCEPTED, []
        if cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p[0])
            interval = self._streams.interval_us(link, msg_id) if self._stream_allowed(msg_id) else 0
            return ACCEPTED, [Outgoing(mavlink.MAVLink_message_interval_message(msg_id, interval), 1, link)]
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0])
            msg = self._build(msg_id) if self._stream_allowed(msg_id) else None
            if msg is None:
                return FAILED, []
            return ACCEPTED, [Outgoing(msg, self.component_id, link)]
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return ACCEPTED, [Outgoing(self._msg_autopilot_version(), self.component_id, link)]
        if cmd == mavlink.MAV_CMD_DO_SET_SERVO:
            servo, pwm = int(p[0]), round(p[1])
            if not 5 <= servo <= 16 or not 0 <= pwm <= 65535:
                return FAILED, []  # 1-4 are the motors
            self._servo_pwm[servo] = pwm
            self._servo_dirty = True
            return ACCEPTED, []
        return None, []

    def _unknown_stream(self, msg_id: int) -> tuple[int, list[Outgoing]]:
        return DENIED, []

    # ---- hooks ----------------------------------------------------------------------------------------

    def _rc_override(self, msg: MAVLinkMessage) -> None:
        """Hook: an RC_CHANNELS_OVERRIDE addressed to this system (ignored unless the flavour reads RC)."""

    # ---- state shared by the flavours ----------------------------------------------------------------

    def _update_land_detector(self, dt_s: float, accel_ned_m_s2: Vec3, spooled_up: bool, throttle_floor: bool) -> None:
        hover = self._hover_throttle()
        self._land.update(
            dt_s,
            self.armed,
            spooled_up,
            self._throttle_applied,
            throttle_floor,
            0.5 * hover,
            accel_ned_m_s2,
            self._pos.vel_ned_m_s[2],
        )

    def _hover_throttle(self) -> float:
        raise NotImplementedError

    def _battery_current_a(self) -> float:
        return self._battery.current_a(self.armed, self._motor_fraction)

    def _battery_capacity_mah(self) -> float:
        raise NotImplementedError

    def _set_origin(self, out: list[Outgoing]) -> None:
        self._origin_set = True
        out.append(Outgoing(self._msg_gps_global_origin(), 1, None))
        out.append(Outgoing(self._msg_home_position(), 1, None))

    def _set_home_here(self, out: list[Outgoing]) -> None:
        if self._origin_set:
            self._home_ned_m = self._pos.pos_ned_m
            out.append(Outgoing(self._msg_gps_global_origin(), 1, None))
            out.append(Outgoing(self._msg_home_position(), 1, None))

    def _attitude_demand_level(self, throttle: float) -> AttitudeDemand:
        """Level at the current target yaw, zero rates."""
        return level_attitude_demand(self.attitude.target_q_wxyz, throttle)

    def _fly(
        self, dt_s: float, demand: AttitudeDemand, spool: float, lift_max: float = 1.0, v_filt: float = 1.0
    ) -> None:
        """Run the attitude controller and the mixer (motors spooled up or spooling); lift_max and v_filt: the
        battery voltage compensation (`sitl.autopilot.voltage`, 1 = none)."""
        axes = self.attitude.update(max(dt_s, 1e-6), demand, self._att)
        if lift_max == 1.0 and v_filt == 1.0:
            output = self.mixer.mix(axes, True, spool)
        else:
            output = self.mixer.mix(axes, True, spool, lift_max=lift_max, v_filt=v_filt)
        self.attitude.note_mixer_limits(output)
        self._motor_pwm = output.pwm_us
        self._motor_fraction = output.thrust_fraction
        self._throttle_applied = min(max(axes.throttle, 0.0), 1.0)
        self._mixer_output = output

    def _idle(self, pwm_us: float) -> None:
        """Motors not under control: all at one PWM, the attitude target follows the vehicle."""
        self.attitude.reset(self._att.q_wxyz)
        self._motor_pwm = (pwm_us, pwm_us, pwm_us, pwm_us)
        self._motor_fraction = (0.0, 0.0, 0.0, 0.0)
        self._throttle_applied = 0.0
        self._mixer_output = None


def param_type_name(mav_type: int) -> str:
    """For logs and reports: MAV_PARAM_TYPE number -> name."""
    return MavParamType(mav_type).name

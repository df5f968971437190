"""Autopilot flavours: what differs between ArduPilot Copter and PX4 when a companion flies attitude targets.

Both flavours have one interface (`Autopilot`): preflight checks, stream requests, entering the attitude
mode, arming, disarming, landing, recognising the attitude mode in a HEARTBEAT and encoding
SET_ATTITUDE_TARGET. Every number comes from the reference capture of ArduCopter 4.7
(`tests/data/reference/ardupilot-guided-nogps.md`) and from PX4's own definitions (px4_custom_mode.h,
Commander), as the SITL's flavour emulation (`sitl/autopilot/ardupilot.py`, `px4.py`) uses them.

ArduPilot: GUIDED_NOGPS is custom mode 20, entered with MAV_CMD_DO_SET_MODE (176) p1 = 1
(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), p2 = 20; it answers with an ACK and an immediate HEARTBEAT. Unless
GUID_OPTIONS bit 3 (8, SetAttitudeTarget_ThrustAsThrust) is set, the `thrust` field is a climb-rate demand
(0.5 = hold), which a force controller cannot use: `preflight` refuses then. LAND is custom mode 9.

PX4: custom_mode = main_mode << 16 | sub_mode << 24; OFFBOARD is main mode 6. Commander accepts OFFBOARD
only while a setpoint stream is alive (here: after `offboard_min_stream_s` of continuous setpoints),
so the caller streams first. Landing is MAV_CMD_NAV_LAND (21) -> AUTO.LAND (main 4, sub 6).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.control.params import param, validate
from companion.mavlink.link import CommandResult, MavlinkLink, Message
from companion.mavlink.telemetry import VEHICLE_STATUS, Telemetry, VehicleStatus

log = logging.getLogger(__name__)

ARDUPILOT = "ardupilot"
PX4 = "px4"
FLAVOURS = (ARDUPILOT, PX4)

MAV_CMD_DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE  # 176
MAV_CMD_COMPONENT_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM  # 400
MAV_CMD_SET_MESSAGE_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL  # 511
MAV_CMD_NAV_LAND = mavlink.MAV_CMD_NAV_LAND  # 21
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # 1
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: skip the checks (disarm in flight)

COPTER_MODE_GUIDED_NOGPS = 20
COPTER_MODE_LAND = 9
GUID_OPTIONS_THRUST_AS_THRUST = 8  # bit 3: SetAttitudeTarget_ThrustAsThrust
MAV_PARAM_TYPE_INT32 = mavlink.MAV_PARAM_TYPE_INT32  # 6, as ArduPilot reports GUID_OPTIONS

PX4_MAIN_MODE_OFFBOARD = 6
PX4_MAIN_MODE_AUTO = 4
PX4_SUB_MODE_AUTO_LAND = 6

# SET_ATTITUDE_TARGET type_mask bits
TYPEMASK_BODY_RATES_IGNORE = (
    mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)  # 7
QUAT_UNIT_TOLERANCE = 1e-3  # ArduPilot silently ignores a setpoint with |1 - |q|| above this


class AutopilotError(RuntimeError):
    """The autopilot did not do what the companion needs."""


class PreflightError(AutopilotError):
    """A preflight check failed: the message names the parameter, its value and what to set."""


class NotReady(AutopilotError):
    """A precondition on the companion's side is not met (e.g. PX4 OFFBOARD before setpoints stream)."""


class CommandRefused(AutopilotError):
    """A command was refused or not acknowledged; `result` has the ACK result and the STATUSTEXT reasons."""

    def __init__(self, what: str, result: CommandResult) -> None:
        super().__init__(f"{what} refused: {result.describe()}")
        self.result = result


@dataclasses.dataclass(frozen=True)
class FlavourSettings:
    """How the companion addresses and waits for the autopilot."""

    target_system: int = param(1, unit="-", min=1, max=255, doc="the autopilot's system id")
    target_component: int = param(1, unit="-", min=1, max=255, doc="the autopilot's component id")
    command_timeout_s: float = param(1.0, unit="s", min=0.05, max=30.0, doc="wait per COMMAND_LONG attempt")
    command_retries: int = param(3, unit="-", min=0, max=10, doc="COMMAND_LONG re-sends without an ACK")
    mode_timeout_s: float = param(3.0, unit="s", min=0.1, max=60.0, doc="wait for the HEARTBEAT to show a mode")
    offboard_min_stream_s: float = param(
        1.0, unit="s", min=0.0, max=10.0, doc="PX4: seconds of continuous setpoints before requesting OFFBOARD"
    )

    def __post_init__(self) -> None:
        validate(self)
        for name in ("target_system", "target_component", "command_retries"):
            v = getattr(self, name)
            if isinstance(v, bool) or not float(v).is_integer():
                raise ValueError(f"FlavourSettings.{name} = {v!r} must be an integer")


def detect_flavour(status: VehicleStatus) -> str:
    """ "ardupilot" or "px4" from the autopilot HEARTBEAT's `autopilot` field; ValueError for any other."""
    if status.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ARDUPILOT
    if status.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return PX4
    raise ValueError(
        f"autopilot type {status.autopilot} in HEARTBEAT is not supported: expected "
        f"{mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA} (ArduPilot) or {mavlink.MAV_AUTOPILOT_PX4} (PX4); "
        "set the flavour in the config to override"
    )


class Autopilot(Protocol):
    name: str
    settings: FlavourSettings

    async def preflight(self, link: MavlinkLink, telemetry: Telemetry) -> None: ...

    async def request_streams(self, link: MavlinkLink, rates_hz: Mapping[int, float]) -> dict[int, CommandResult]: ...

    async def enter_attitude_mode(
        self, link: MavlinkLink, telemetry: Telemetry, setpoints_flowing: Callable[[], float]
    ) -> None: ...

    async def arm(self, link: MavlinkLink, telemetry: Telemetry) -> CommandResult: ...

    async def disarm(self, link: MavlinkLink, telemetry: Telemetry, force: bool = False) -> CommandResult: ...

    async def land(self, link: MavlinkLink) -> CommandResult: ...

    def is_attitude_mode(self, status: VehicleStatus) -> bool: ...

    def attitude_target(
        self,
        link: MavlinkLink,
        time_boot_ms: int,
        q_wxyz_frd: Sequence[float],
        thrust_normalized: float,
        body_rates_frd_rad_s: Sequence[float] | None = None,
    ) -> Message: ...


class _Common:
    """What both flavours share: commands with ACK checks, stream requests, arming, SET_ATTITUDE_TARGET."""

    name = ""

    # the autopilot multiplies SET_ATTITUDE_TARGET's thrust by its own angle boost (ArduPilot ATC_ANGLE_BOOST);
    # set by preflight, read by the app's throttle mapping (ThrustModel.throttle_for_autopilot)
    angle_boost = False

    def __init__(self, settings: FlavourSettings | None = None) -> None:
        self.settings = settings if settings is not None else FlavourSettings()

    async def _command(self, link: MavlinkLink, command: int, params: Sequence[float]) -> CommandResult:
        s = self.settings
        return await link.command_long(
            int(s.target_system),
            int(s.target_component),
            command,
            params,
            timeout_s=s.command_timeout_s,
            retries=int(s.command_retries),
        )

    async def request_streams(self, link: MavlinkLink, rates_hz: Mapping[int, float]) -> dict[int, CommandResult]:
        """SET_MESSAGE_INTERVAL (511) for each message id at its rate (Hz; <= 0 stops the stream). Returns the
        refused or unacknowledged ones: message id -> result (empty when all were accepted)."""
        refused: dict[int, CommandResult] = {}
        for msg_id, hz in rates_hz.items():
            if not math.isfinite(hz):
                raise ValueError(f"stream rate for message {msg_id} = {hz!r} Hz is not finite")
            interval_us = float(round(1e6 / hz)) if hz > 0.0 else -1.0  # -1: disable (MAVLink)
            result = await self._command(link, MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval_us))
            if not result.accepted:
                log.warning("stream %d at %.3g Hz refused: %s", msg_id, hz, result.describe())
                refused[msg_id] = result
        return refused

    async def arm(self, link: MavlinkLink, telemetry: Telemetry) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM p1 = 1; CommandRefused (with the reasons) unless accepted."""
        result = await self._command(link, MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
        if not result.accepted:
            raise CommandRefused("arming", result)
        return result

    async def disarm(self, link: MavlinkLink, telemetry: Telemetry, force: bool = False) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM p1 = 0 (p2 = 21196 with `force`: disarm even in flight)."""
        result = await self._command(link, MAV_CMD_COMPONENT_ARM_DISARM, (0.0, float(FORCE_MAGIC) if force else 0.0))
        if not result.accepted:
            raise CommandRefused("disarming", result)
        return result

    async def _set_mode_and_wait(
        self, link: MavlinkLink, telemetry: Telemetry, params: Sequence[float], what: str
    ) -> None:
        # registered before the command: ArduPilot sends the confirming HEARTBEAT together with the ACK
        s = self.settings
        system, component = int(s.target_system), int(s.target_component)
        total_s = s.mode_timeout_s + s.command_timeout_s * (int(s.command_retries) + 1)
        shown = link.wait_for(
            lambda m: (
                m.get_type() == "HEARTBEAT"
                and m.get_srcSystem() == system
                and m.get_srcComponent() == component
                and self.is_attitude_mode(_status_of(m))
            ),
            total_s,
        )
        result = await self._command(link, MAV_CMD_DO_SET_MODE, params)
        if not result.accepted:
            shown.cancel()
            raise CommandRefused(what, result)
        if await shown is None:
            raise AutopilotError(f"{what}: accepted, but the HEARTBEAT did not show the mode within {total_s:.1f} s")

    def attitude_target(
        self,
        link: MavlinkLink,
        time_boot_ms: int,
        q_wxyz_frd: Sequence[float],
        thrust_normalized: float,
        body_rates_frd_rad_s: Sequence[float] | None = None,
    ) -> Message:
        """SET_ATTITUDE_TARGET to the autopilot (not sent: pass it to `link.send`). q_wxyz_frd: FRD body ->
        NED, unit within 1e-3; thrust_normalized: collective thrust 0..1; body_rates_frd_rad_s: feed-forward
        rates (rad/s, FRD) or None to ignore them (type_mask 7). ValueError for non-finite or out-of-range
        input: the autopilot would ignore it silently."""
        q = tuple(float(c) for c in q_wxyz_frd)
        if len(q) != 4 or not all(map(math.isfinite, q)):
            raise ValueError(f"attitude target q = {q_wxyz_frd!r} must be 4 finite numbers")
        if abs(1.0 - math.sqrt(sum(c * c for c in q))) > QUAT_UNIT_TOLERANCE:
            raise ValueError(f"attitude target q = {q!r} is not a unit quaternion (tolerance {QUAT_UNIT_TOLERANCE})")
        if not (math.isfinite(thrust_normalized) and 0.0 <= thrust_normalized <= 1.0):
            raise ValueError(f"attitude target thrust = {thrust_normalized!r} must lie in [0, 1]")
        if body_rates_frd_rad_s is None:
            mask, rates = TYPEMASK_BODY_RATES_IGNORE, (0.0, 0.0, 0.0)
        else:
            rates = tuple(float(r) for r in body_rates_frd_rad_s)
            if len(rates) != 3 or not all(map(math.isfinite, rates)):
                raise ValueError(f"attitude target body rates = {body_rates_frd_rad_s!r} must be 3 finite numbers")
            mask = 0
        s = self.settings
        return link.mav.set_attitude_target_encode(
            int(time_boot_ms) & 0xFFFFFFFF,
            int(s.target_system),
            int(s.target_component),
            mask,
            list(q),
            rates[0],
            rates[1],
            rates[2],
            float(thrust_normalized),
        )

    def is_attitude_mode(self, status: VehicleStatus) -> bool:
        raise NotImplementedError


def _status_of(m: Message) -> VehicleStatus:
    return VehicleStatus(
        int(m.autopilot),
        int(m.type),
        int(m.base_mode),
        int(m.custom_mode),
        int(m.system_status),
        bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
    )


class ArduPilotCopter(_Common):
    """ArduCopter 4.x in GUIDED_NOGPS with GUID_OPTIONS bit 3 (thrust is thrust)."""

    name = ARDUPILOT

    async def preflight(self, link: MavlinkLink, telemetry: Telemetry) -> None:
        """Read GUID_OPTIONS (PreflightError unless bit 3, 8, is set) and ATC_ANGLE_BOOST.

        ATC_ANGLE_BOOST = 1 (ArduPilot's default): in GUIDED_NOGPS with thrust ArduPilot calls set_throttle_out
        with the angle boost, get_throttle_boosted: throttle * clamp(10 cos, 0, 1) / clamp(cos, 0.1, 1) with cos
        the body's lean (AC_AttitudeControl_Multi); the companion then sends the thrust divided back by that
        factor, so what reaches the rotors is the thrust vector's magnitude. 0: ArduPilot applies none, and
        neither does the companion."""
        s = self.settings
        target = (int(s.target_system), int(s.target_component))
        value = await link.param_read("GUID_OPTIONS", target, timeout_s=s.command_timeout_s)
        if value is None:
            raise PreflightError("GUID_OPTIONS could not be read (no PARAM_VALUE): cannot check the thrust option")
        options = int(value)
        if not options & GUID_OPTIONS_THRUST_AS_THRUST:
            raise PreflightError(
                f"GUID_OPTIONS = {options}: bit 3 (8, SetAttitudeTarget_ThrustAsThrust) is not set, so ArduPilot "
                f"reads SET_ATTITUDE_TARGET thrust as a climb rate; set GUID_OPTIONS = {options | 8}"
            )
        boost = await link.param_read("ATC_ANGLE_BOOST", target, timeout_s=s.command_timeout_s)
        if boost is None:
            raise PreflightError("ATC_ANGLE_BOOST could not be read (no PARAM_VALUE): the thrust it boosts is unknown")
        self.angle_boost = int(boost) != 0

    async def enter_attitude_mode(
        self, link: MavlinkLink, telemetry: Telemetry, setpoints_flowing: Callable[[], float]
    ) -> None:
        """DO_SET_MODE custom mode 20 (GUIDED_NOGPS); returns once the HEARTBEAT shows it."""
        await self._set_mode_and_wait(
            link, telemetry, (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(COPTER_MODE_GUIDED_NOGPS)), "GUIDED_NOGPS"
        )

    async def land(self, link: MavlinkLink) -> CommandResult:
        """Mode LAND (9)."""
        result = await self._command(
            link, MAV_CMD_DO_SET_MODE, (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(COPTER_MODE_LAND))
        )
        if not result.accepted:
            raise CommandRefused("LAND", result)
        return result

    def is_attitude_mode(self, status: VehicleStatus) -> bool:
        # custom_mode, not base_mode: ArduPilot's GUIDED flag follows its position controller (capture)
        return status.custom_mode == COPTER_MODE_GUIDED_NOGPS


class Px4(_Common):
    """PX4 multicopter in OFFBOARD with attitude setpoints."""

    name = PX4

    async def preflight(self, link: MavlinkLink, telemetry: Telemetry) -> None:
        """Nothing to read: PX4 takes SET_ATTITUDE_TARGET thrust as normalized thrust."""

    async def enter_attitude_mode(
        self, link: MavlinkLink, telemetry: Telemetry, setpoints_flowing: Callable[[], float]
    ) -> None:
        """OFFBOARD (main mode 6), only after `setpoints_flowing()` (s of continuous setpoint streaming) reaches
        `offboard_min_stream_s` (NotReady before: nothing is sent); returns once the HEARTBEAT shows it."""
        flowing = setpoints_flowing()
        need = self.settings.offboard_min_stream_s
        if not flowing >= need:
            raise NotReady(
                f"OFFBOARD needs {need:.1f} s of continuous setpoints before the switch; they flowed {flowing:.2f} s"
            )
        await self._set_mode_and_wait(
            link, telemetry, (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(PX4_MAIN_MODE_OFFBOARD), 0.0), "OFFBOARD"
        )

    async def land(self, link: MavlinkLink) -> CommandResult:
        """MAV_CMD_NAV_LAND: AUTO.LAND at the current position."""
        result = await self._command(link, MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan))
        if not result.accepted:
            raise CommandRefused("LAND", result)
        return result

    def is_attitude_mode(self, status: VehicleStatus) -> bool:
        return (status.custom_mode >> 16) & 0xFF == PX4_MAIN_MODE_OFFBOARD


def make_autopilot(name: str, settings: FlavourSettings | None = None) -> ArduPilotCopter | Px4:
    """The flavour object for "ardupilot" or "px4" (e.g. from `detect_flavour` or a config override)."""
    if name == ARDUPILOT:
        return ArduPilotCopter(settings)
    if name == PX4:
        return Px4(settings)
    raise ValueError(f"autopilot flavour {name!r} unknown; allowed: {', '.join(FLAVOURS)}")


async def wait_for_autopilot(
    link: MavlinkLink, telemetry: Telemetry, timeout_s: float, target: tuple[int, int] = (1, 1)
) -> VehicleStatus | None:
    """The autopilot's HEARTBEAT status: the one telemetry holds, else the next from `target` (system,
    component); None after `timeout_s` (s)."""
    seen = telemetry.latest(VEHICLE_STATUS)
    if seen is not None:
        return seen.value
    msg = await link.wait_for(
        lambda m: (
            m.get_type() == "HEARTBEAT"
            and (m.get_srcSystem(), m.get_srcComponent()) == target
            and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID
        ),
        timeout_s,
    )
    return None if msg is None else _status_of(msg)


__all__ = [
    "ARDUPILOT",
    "PX4",
    "ArduPilotCopter",
    "Autopilot",
    "AutopilotError",
    "CommandRefused",
    "FlavourSettings",
    "NotReady",
    "PreflightError",
    "Px4",
    "detect_flavour",
    "make_autopilot",
    "wait_for_autopilot",
]

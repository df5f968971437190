"""The emulated autopilots' parameter tables and the PARAM protocol's value semantics.

Each entry carries the firmware's default, its MAVLink type (MAV_PARAM_TYPE), the range the emulation
clamps a PARAM_SET to, and for ArduPilot whether the parameter lives inside a parameter group. That last
flag matters on the wire: ArduPilot's AP_Param::save() answers a set that leaves a grouped parameter at
its default with the group entry's type, which MAVLink maps to REAL32 (9). The reference capture shows
it for SERVO9_FUNCTION (type 4 on a read, type 9 after a set to its unchanged default of 0).

Value encoding: ArduPilot casts integer values to float in PARAM_VALUE.param_value (C cast); PX4 copies
the int32's bytes into the float (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE). `ParamTable` stores the
true value; the flavour encodes.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import struct
from collections.abc import Iterable, Mapping

NO_INDEX = 65535  # param_index in a PARAM_VALUE that answers a by-name read or a set (ArduPilot)


class MavParamType(enum.IntEnum):
    UINT8 = 1
    INT8 = 2
    UINT16 = 3
    INT16 = 4
    UINT32 = 5
    INT32 = 6
    REAL32 = 9


_INT_LIMITS = {
    MavParamType.UINT8: (0, 255),
    MavParamType.INT8: (-128, 127),
    MavParamType.UINT16: (0, 65535),
    MavParamType.INT16: (-32768, 32767),
    MavParamType.UINT32: (0, 4294967295),
    MavParamType.INT32: (-2147483648, 2147483647),
}


def float32(value: float) -> float:
    """Round to the nearest IEEE single, as the value travels in PARAM_VALUE."""
    return struct.unpack("<f", struct.pack("<f", value))[0]


def encode_bytewise(value: float, mav_type: MavParamType) -> float:
    """PX4's encoding: an integer parameter's int32 bytes reinterpreted as the float param_value."""
    if mav_type is MavParamType.REAL32:
        return float32(value)
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def decode_bytewise(param_value: float, mav_type: MavParamType) -> float:
    """Inverse of `encode_bytewise` (NaN payloads of integers decode fine: only the bytes matter)."""
    if mav_type is MavParamType.REAL32:
        return param_value
    return float(struct.unpack("<i", struct.pack("<f", param_value))[0])


@dataclasses.dataclass(frozen=True, slots=True)
class ParamDef:
    """One parameter: name (<= 16 chars), firmware default, MAVLink type, clamp range, group membership."""

    name: str
    default: float
    mav_type: MavParamType
    min: float
    max: float
    grouped: bool = True  # ArduPilot: inside an AP_Param group (AP_GROUPINFO), not a top-level GSCALAR
    initial: float | None = None  # value at boot when it differs from the default (e.g. SITL's defaults file)
    doc: str = ""

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= 16 or not self.name.isascii():
            raise ValueError(f"ParamDef.name = {self.name!r} must be 1-16 ASCII characters")
        if not self.min <= self.max:
            raise ValueError(f"ParamDef {self.name}: min {self.min!r} > max {self.max!r}")
        for label, v in (("default", self.default), ("initial", self.initial)):
            if v is not None and not (math.isfinite(v) and self.min <= v <= self.max):
                raise ValueError(f"ParamDef {self.name}: {label} {v!r} outside [{self.min:g}, {self.max:g}]")


@dataclasses.dataclass(frozen=True, slots=True)
class ParamValue:
    """What a PARAM_VALUE carries (value not yet encoded)."""

    name: str
    value: float
    mav_type: MavParamType
    index: int  # 0..count-1, or NO_INDEX
    count: int


class ParamTable:
    """Ordered parameter store with the PARAM protocol's semantics (lookup by name or index, clamped sets)."""

    __slots__ = ("_defs", "_index", "_set_default_quirk", "_values", "_version")

    def __init__(
        self,
        defs: Iterable[ParamDef],
        initial_values: Mapping[str, float] | None = None,
        set_default_quirk: bool = False,
    ) -> None:
        self._defs = tuple(defs)
        self._index = {d.name: i for i, d in enumerate(self._defs)}
        if len(self._index) != len(self._defs):
            raise ValueError("ParamTable: duplicate parameter names")
        self._values = [self._coerce(d, d.default if d.initial is None else d.initial) for d in self._defs]
        self._set_default_quirk = set_default_quirk
        self._version = 0  # bumped on every change, so users may cache values between changes
        for name, value in (initial_values or {}).items():
            i = self._index.get(name)
            if i is None:
                raise ValueError(f"ParamTable: unknown parameter {name!r} in the initial values")
            d = self._defs[i]
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)):
                raise ValueError(f"ParamTable: {name} = {value!r} is not a finite number")
            if not d.min <= value <= d.max:
                raise ValueError(f"ParamTable: {name} = {value!r} is out of range; allowed [{d.min:g}, {d.max:g}]")
            self._values[i] = self._coerce(d, float(value))

    @staticmethod
    def _coerce(d: ParamDef, value: float) -> float:
        v = min(max(value, d.min), d.max)
        if d.mav_type is MavParamType.REAL32:
            return float32(v)
        lo, hi = _INT_LIMITS[d.mav_type]
        return float(min(max(math.trunc(v), lo), hi))  # C++ float -> int conversion truncates

    @property
    def version(self) -> int:
        """Changes whenever a value may have changed (`set`, `set_internal`): a cache key for `snapshot`."""
        return self._version

    def snapshot(self) -> dict[str, float]:
        """Every current value by name (a new dict; valid until `version` changes)."""
        return {d.name: v for d, v in zip(self._defs, self._values, strict=True)}

    @property
    def count(self) -> int:
        return len(self._defs)

    def names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self._defs)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def index_of(self, name: str) -> int:
        return self._index[name]

    def definition(self, name: str) -> ParamDef:
        return self._defs[self._index[name]]

    def value(self, name: str) -> float:
        """Current value (KeyError for an unknown name: a programming error inside the emulation)."""
        return self._values[self._index[name]]

    def by_name(self, name: str) -> ParamValue | None:
        i = self._index.get(name)
        if i is None:
            return None
        d = self._defs[i]
        return ParamValue(d.name, self._values[i], d.mav_type, NO_INDEX, self.count)

    def by_index(self, index: int) -> ParamValue | None:
        if not 0 <= index < self.count:
            return None
        d = self._defs[index]
        return ParamValue(d.name, self._values[index], d.mav_type, index, self.count)

    def set(self, name: str, value: float) -> ParamValue | None:
        """Set from a PARAM_SET; None (ignored, no reply) for an unknown name or a non-finite value."""
        i = self._index.get(name)
        if i is None or not math.isfinite(value):
            return None
        d = self._defs[i]
        old = self._values[i]
        new = self._coerce(d, value)
        self._values[i] = new
        self._version += 1
        reply_type = d.mav_type
        if self._set_default_quirk and d.grouped and new == old and new == self._coerce(d, d.default):
            reply_type = MavParamType.REAL32
        return ParamValue(d.name, new, reply_type, NO_INDEX, self.count)

    def set_internal(self, name: str, value: float) -> None:
        """Set by the emulation itself (statistics, learned values): clamped, no reply."""
        i = self._index[name]
        self._values[i] = self._coerce(self._defs[i], value)
        self._version += 1


_R = MavParamType.REAL32
_I8 = MavParamType.INT8
_I16 = MavParamType.INT16
_I32 = MavParamType.INT32


def _rate_pid(axis: str, p: float, i: float, d: float, flte: float, fltd: float) -> list[ParamDef]:
    pre = f"ATC_RAT_{axis}_"
    return [
        ParamDef(pre + "P", p, _R, 0.0, 2.0, doc="rate P"),
        ParamDef(pre + "I", i, _R, 0.0, 2.0, doc="rate I"),
        ParamDef(pre + "D", d, _R, 0.0, 0.2, doc="rate D"),
        ParamDef(pre + "IMAX", 0.5, _R, 0.0, 1.0, doc="rate integrator limit"),
        ParamDef(pre + "FLTT", 20.0, _R, 0.0, 500.0, doc="target filter, Hz"),
        ParamDef(pre + "FLTE", flte, _R, 0.0, 500.0, doc="error filter, Hz"),
        ParamDef(pre + "FLTD", fltd, _R, 0.0, 500.0, doc="derivative filter, Hz"),
        ParamDef(pre + "FF", 0.0, _R, 0.0, 0.5, doc="feed-forward"),
    ]


# ArduCopter 4.7 defaults; `initial` holds the SITL value where the reference capture read a different one.
ARDUPILOT_PARAMS: tuple[ParamDef, ...] = (
    ParamDef("SYSID_THISMAV", 1, _I16, 1, 255, grouped=False, doc="MAVLink system id"),
    ParamDef("FRAME_CLASS", 1, _I8, 0, 30, grouped=False, doc="1 = quad"),
    ParamDef("FRAME_TYPE", 1, _I8, 0, 19, grouped=False, doc="1 = X"),
    ParamDef("ARMING_CHECK", 1, _I32, 0, 2147483647, doc="1 = all checks"),
    ParamDef("ANGLE_MAX", 3000, _I16, 1000, 8000, grouped=False, doc="max lean angle, cdeg"),
    ParamDef("DISARM_DELAY", 10, _I8, 0, 127, grouped=False, doc="auto-disarm delay on the ground, s"),
    ParamDef("PILOT_SPEED_UP", 250, _I16, 50, 500, grouped=False, doc="pilot max climb rate, cm/s"),
    ParamDef("PILOT_SPEED_DN", 0, _I16, 0, 500, doc="pilot max descent rate, cm/s (0 = PILOT_SPEED_UP)"),
    ParamDef("PILOT_ACCEL_Z", 250, _I16, 50, 500, grouped=False, doc="pilot vertical acceleration, cm/s/s"),
    ParamDef("WPNAV_SPEED_UP", 250.0, _R, 10.0, 1000.0, doc="climb rate at thrust 1 (GUIDED), cm/s"),
    ParamDef("WPNAV_SPEED_DN", 150.0, _R, 10.0, 500.0, doc="descent rate at thrust 0 (GUIDED), cm/s"),
    ParamDef("LAND_SPEED", 50, _I16, 30, 200, grouped=False, doc="final descent rate in LAND, cm/s"),
    ParamDef("LAND_SPEED_HIGH", 0, _I16, 0, 2500, grouped=False, doc="descent above LAND_ALT_LOW, cm/s"),
    ParamDef("LAND_ALT_LOW", 1000, _I16, 100, 10000, grouped=False, doc="switch to LAND_SPEED below, cm"),
    ParamDef("GUID_OPTIONS", 0, _I32, 0, 2147483647, doc="bit 3 (8): SET_ATTITUDE_TARGET thrust is thrust"),
    ParamDef("GUID_TIMEOUT", 3.0, _R, 0.1, 5.0, doc="attitude-target timeout, s"),
    ParamDef("MOT_THST_HOVER", 0.35, _R, 0.125, 0.6875, initial=0.39, doc="hover throttle"),
    ParamDef("MOT_HOVER_LEARN", 2, _I8, 0, 2, doc="learn hover throttle (not emulated)"),
    ParamDef("MOT_THST_EXPO", 0.65, _R, -1.0, 1.0, doc="thrust curve expo"),
    ParamDef("MOT_SPIN_MIN", 0.15, _R, 0.0, 0.3, doc="actuator at zero thrust"),
    ParamDef("MOT_SPIN_MAX", 0.95, _R, 0.9, 1.0, doc="actuator at full thrust"),
    ParamDef("MOT_SPIN_ARM", 0.10, _R, 0.0, 0.2, doc="actuator while armed on the ground"),
    ParamDef("MOT_PWM_MIN", 0, _I16, 0, 2000, initial=1000, doc="PWM at actuator 0, us"),
    ParamDef("MOT_PWM_MAX", 0, _I16, 0, 2000, initial=2000, doc="PWM at actuator 1, us"),
    ParamDef("MOT_SPOOL_TIME", 0.5, _R, 0.05, 2.0, doc="spool-up time, s"),
    ParamDef("MOT_YAW_HEADROOM", 200, _I16, 0, 500, doc="yaw headroom, 1/1000"),
    # 0 = compensation off (the firmware default); the emulation boots with the 3S values SITL runs with
    ParamDef("MOT_BAT_VOLT_MAX", 0.0, _R, 0.0, 53.0, initial=12.6, doc="voltage compensation maximum, V"),
    ParamDef("MOT_BAT_VOLT_MIN", 0.0, _R, 0.0, 42.0, initial=9.9, doc="voltage compensation minimum, V"),
    ParamDef("ATC_ANG_RLL_P", 4.5, _R, 0.0, 12.0, doc="roll angle P"),
    ParamDef("ATC_ANG_PIT_P", 4.5, _R, 0.0, 12.0, doc="pitch angle P"),
    ParamDef("ATC_ANG_YAW_P", 4.5, _R, 0.0, 12.0, doc="yaw angle P"),
    *_rate_pid("RLL", 0.135, 0.135, 0.0036, 0.0, 20.0),
    *_rate_pid("PIT", 0.135, 0.135, 0.0036, 0.0, 20.0),
    *_rate_pid("YAW", 0.18, 0.018, 0.0, 2.5, 0.0),
    ParamDef("ATC_INPUT_TC", 0.15, _R, 0.0, 1.0, doc="input shaping time constant, s"),
    ParamDef("ATC_ACCEL_R_MAX", 110000.0, _R, 0.0, 180000.0, doc="cdeg/s/s"),
    ParamDef("ATC_ACCEL_P_MAX", 110000.0, _R, 0.0, 180000.0, doc="cdeg/s/s"),
    ParamDef("ATC_ACCEL_Y_MAX", 27000.0, _R, 0.0, 72000.0, doc="cdeg/s/s"),
    ParamDef("ATC_RATE_R_MAX", 0.0, _R, 0.0, 1080.0, doc="deg/s, 0 = none"),
    ParamDef("ATC_RATE_P_MAX", 0.0, _R, 0.0, 1080.0, doc="deg/s, 0 = none"),
    ParamDef("ATC_RATE_Y_MAX", 0.0, _R, 0.0, 1080.0, doc="deg/s, 0 = none"),
    ParamDef("ATC_RATE_FF_ENAB", 1, _I8, 0, 1, doc="input shaping on"),
    ParamDef("ATC_THR_MIX_MIN", 0.1, _R, 0.1, 0.25, doc="throttle mix on the ground"),
    ParamDef("ATC_THR_MIX_MAX", 0.5, _R, 0.5, 0.9, doc="throttle mix in flight"),
    ParamDef("ATC_ANGLE_BOOST", 1, _I8, 0, 1, doc="1 = throttle divided by the lean angle's cosine"),
    ParamDef("INS_GYRO_FILTER", 20, _I16, 0, 256, doc="gyro low-pass, Hz"),
    ParamDef("PSC_POSZ_P", 1.0, _R, 0.0, 3.0, doc="altitude P"),
    ParamDef("PSC_VELZ_P", 5.0, _R, 0.0, 10.0, doc="climb-rate P"),
    ParamDef("PSC_ACCZ_P", 0.5, _R, 0.0, 3.0, doc="vertical accel P"),
    ParamDef("PSC_ACCZ_I", 1.0, _R, 0.0, 3.0, doc="vertical accel I"),
    ParamDef("PSC_POSXY_P", 1.0, _R, 0.0, 5.0, doc="horizontal position P"),
    ParamDef("PSC_VELXY_P", 2.0, _R, 0.0, 6.0, doc="horizontal velocity P"),
    ParamDef("PSC_VELXY_I", 1.0, _R, 0.0, 6.0, doc="horizontal velocity I"),
    ParamDef("WPNAV_SPEED", 1000.0, _R, 20.0, 2000.0, doc="horizontal speed limit, cm/s"),
    ParamDef("WPNAV_ACCEL", 250.0, _R, 50.0, 500.0, doc="horizontal acceleration limit, cm/s/s"),
    ParamDef("WPNAV_ACCEL_Z", 100.0, _R, 50.0, 500.0, doc="vertical acceleration limit, cm/s/s"),
    ParamDef("RC3_MIN", 1100, _I16, 800, 2200, doc="throttle channel minimum, us"),
    ParamDef("RC3_MAX", 1900, _I16, 800, 2200, doc="throttle channel maximum, us"),
    ParamDef("THR_DZ", 100, _I16, 0, 300, grouped=False, doc="throttle deadzone around mid stick, 1/1000"),
    ParamDef("RC_OVERRIDE_TIME", 3.0, _R, -1.0, 120.0, doc="RC_CHANNELS_OVERRIDE timeout, s"),
    ParamDef("SERVO1_FUNCTION", 33, _I16, -1, 191, doc="motor 1"),
    ParamDef("SERVO2_FUNCTION", 34, _I16, -1, 191, doc="motor 2"),
    ParamDef("SERVO3_FUNCTION", 35, _I16, -1, 191, doc="motor 3"),
    ParamDef("SERVO4_FUNCTION", 36, _I16, -1, 191, doc="motor 4"),
    ParamDef("SERVO9_FUNCTION", 0, _I16, -1, 191, doc="0 = disabled (DO_SET_SERVO drives it)"),
    ParamDef("SERVO9_MIN", 1100, _I16, 500, 2200, doc="us"),
    ParamDef("SERVO9_MAX", 1900, _I16, 800, 2200, doc="us"),
    ParamDef("SERVO9_TRIM", 1500, _I16, 800, 2200, doc="us"),
    ParamDef("SERVO9_REVERSED", 0, _I8, 0, 1, doc="reverse"),
    ParamDef("BATT_MONITOR", 4, _I8, 0, 30, doc="4 = analog voltage and current"),
    ParamDef("BATT_CAPACITY", 3300, _I32, 0, 1000000, doc="mAh"),
    ParamDef("EK3_SRC1_POSXY", 3, _I8, 0, 6, doc="3 = GPS"),
    ParamDef("STAT_BOOTCNT", 0, _I16, 0, 32767, initial=1, doc="boot count"),
    ParamDef("STAT_FLTTIME", 0, _I32, 0, 2147483647, doc="total flight time, s"),
    ParamDef("STAT_RUNTIME", 0, _I32, 0, 2147483647, doc="total run time, s"),
)


def _px4(name: str, default: float, mav_type: MavParamType, lo: float, hi: float, doc: str) -> ParamDef:
    return ParamDef(name, default, mav_type, lo, hi, grouped=False, doc=doc)


# PX4 v1.14 names and defaults (PX4 has only INT32 and REAL32 parameters).
PX4_PARAMS: tuple[ParamDef, ...] = (
    _px4("MAV_SYS_ID", 1, _I32, 1, 250, "MAVLink system id"),
    _px4("MAV_COMP_ID", 1, _I32, 1, 250, "MAVLink component id"),
    _px4("MAV_TYPE", 2, _I32, 0, 30, "2 = quadrotor"),
    _px4("SYS_AUTOSTART", 4001, _I32, 0, 9999999, "airframe"),
    _px4("COM_OF_LOSS_T", 1.0, _R, 0.0, 60.0, "offboard loss timeout, s"),
    # the firmware default is 0 (Position mode); this emulation defaults to 4 (Land), see px4.py
    _px4(
        "COM_OBL_RC_ACT",
        4,
        _I32,
        0,
        7,
        "offboard loss action: 0 Pos, 1 Alt, 2 Man, 3 RTL, 4 Land, 5 Hold, 6 Term, 7 Disarm",
    ),
    _px4("COM_DISARM_PRFLT", 10.0, _R, -1.0, 20.0, "auto-disarm if no takeoff after arming, s (<= 0 off)"),
    _px4("COM_DISARM_LAND", 2.0, _R, -1.0, 20.0, "auto-disarm after landing, s (<= 0 off)"),
    _px4("COM_SPOOLUP_TIME", 1.0, _R, 0.0, 5.0, "throttle ramp after arming, s"),
    _px4("COM_ARM_WO_GPS", 1, _I32, 0, 2, "allow arming without GPS"),
    _px4("COM_RCL_EXCEPT", 4, _I32, 0, 31, "RC loss exceptions (bit 2: offboard)"),
    _px4("NAV_RCL_ACT", 2, _I32, 0, 6, "RC loss action"),
    _px4("NAV_DLL_ACT", 0, _I32, 0, 6, "datalink loss action"),
    _px4("MPC_THR_HOVER", 0.5, _R, 0.1, 0.8, "hover thrust"),
    _px4("MPC_THR_MIN", 0.12, _R, 0.05, 1.0, "minimum collective thrust in auto modes"),
    _px4("MPC_TILTMAX_AIR", 45.0, _R, 20.0, 89.0, "maximum tilt in the position-controlled modes, deg"),
    _px4("MPC_LAND_SPEED", 0.7, _R, 0.6, 10.0, "landing descent rate, m/s"),
    _px4("MPC_TKO_SPEED", 1.5, _R, 1.0, 5.0, "takeoff climb rate, m/s"),
    _px4("MPC_Z_VEL_MAX_UP", 3.0, _R, 0.5, 8.0, "max climb rate, m/s"),
    _px4("MPC_Z_VEL_MAX_DN", 1.5, _R, 0.5, 4.0, "max descent rate, m/s"),
    _px4("MIS_TAKEOFF_ALT", 2.5, _R, 0.0, 80.0, "takeoff altitude, m"),
    _px4("MC_ROLL_P", 6.5, _R, 0.0, 12.0, "roll angle P"),
    _px4("MC_PITCH_P", 6.5, _R, 0.0, 12.0, "pitch angle P"),
    _px4("MC_YAW_P", 2.8, _R, 0.0, 5.0, "yaw angle P"),
    _px4("MC_ROLLRATE_P", 0.15, _R, 0.01, 0.5, "roll rate P"),
    _px4("MC_ROLLRATE_I", 0.2, _R, 0.0, 1.0, "roll rate I"),
    _px4("MC_ROLLRATE_D", 0.003, _R, 0.0, 0.01, "roll rate D"),
    _px4("MC_PITCHRATE_P", 0.15, _R, 0.01, 0.6, "pitch rate P"),
    _px4("MC_PITCHRATE_I", 0.2, _R, 0.0, 1.0, "pitch rate I"),
    _px4("MC_PITCHRATE_D", 0.003, _R, 0.0, 0.01, "pitch rate D"),
    _px4("MC_YAWRATE_P", 0.2, _R, 0.0, 0.6, "yaw rate P"),
    _px4("MC_YAWRATE_I", 0.1, _R, 0.0, 1.0, "yaw rate I"),
    _px4("PWM_MAIN_MIN", 1000, _I32, 800, 1400, "PWM at zero, us"),
    _px4("PWM_MAIN_MAX", 2000, _I32, 1600, 2200, "PWM at full, us"),
    _px4("BAT1_CAPACITY", 3300.0, _R, -1.0, 100000.0, "mAh"),
)

"""MCAP topics of the flight log and their JSON schemas, defined once for the writer and the reader.

Every channel is JSON (`message_encoding="json"`) with a JSON Schema (`schema encoding "jsonschema"`), so the file
opens in Foxglove. `/events`, `/tf` and `/scene` use Foxglove's well-known `foxglove.Log`, `foxglove.FrameTransform` and
`foxglove.SceneUpdate` schemas (as in foxglove/schemas `schemas/jsonschema/`), the other topics our own `uam.*`
schemas. The
application topics are open objects (`additionalProperties: true`): the engineer who fills a topic adds keys freely;
only the keys the tools rely on are required.

`schema_errors()` checks a payload against the subset of JSON Schema used here (type, properties, required,
additionalProperties, items, oneOf/const, minimum/maximum); tests and review tools use it, the writer does not.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import types
from collections.abc import Mapping
from typing import Any

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

MAVLINK_RX = "/mavlink/rx"
MAVLINK_TX = "/mavlink/tx"
CONTROL_CYCLE = "/control/cycle"
PLANNER_SETPOINT = "/planner/setpoint"
ESTIMATOR_CONTACT_FORCE = "/estimator/contact_force"
SERVO_COMMAND = "/servo/command"
MISSION_PHASE = "/mission/phase"
SAFETY_EVENT = "/safety/event"
TIMING_CYCLE = "/timing/cycle"
TRUTH_CONTACT = "/truth/contact"
TELEMETRY_STATE = "/telemetry/state"
EVENTS = "/events"
TF = "/tf"
SCENE = "/scene"


class LogLevel(enum.IntEnum):
    """foxglove.LogLevel values of the `/events` topic."""

    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


@dataclasses.dataclass(frozen=True, slots=True)
class Topic:
    """One MCAP channel: its topic name, schema name and JSON Schema (a plain JSON-compatible mapping)."""

    name: str
    schema_name: str
    schema: Mapping[str, Any]
    schema_json: bytes
    """The schema as the UTF-8 JSON text stored in the MCAP Schema record."""

    @property
    def required(self) -> tuple[str, ...]:
        return tuple(self.schema.get("required", ()))  # absent means "no required key" in JSON Schema


_T_VEHICLE_S = {
    "type": ["number", "null"],
    "description": "Vehicle time in s (autopilot boot time from the telemetry), null before the first sample",
}

_FOXGLOVE_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}


def _open_schema(title: str, description: str, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    properties: dict[str, Any] = {"t_vehicle_s": _T_VEHICLE_S}
    required = ["t_vehicle_s"]
    if extra is not None:
        properties.update(extra)
        required.extend(extra)
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": required,
        "additionalProperties": True,
    }


_MAVLINK_SCHEMA: dict[str, Any] = {
    "title": "uam.MavlinkMessage",
    "description": "One MAVLink message as received or sent, decoded and raw",
    "type": "object",
    "properties": {
        "type": {"type": "string", "description": "MAVLink message name, e.g. ATTITUDE (BAD_DATA for a bad frame)"},
        "msg_id": {"type": "integer", "description": "MAVLink message id (-1 for BAD_DATA)"},
        "seq": {"type": "integer", "description": "MAVLink packet sequence number"},
        "src_system": {"type": "integer"},
        "src_component": {"type": "integer"},
        "fields": {
            "type": "object",
            "description": "Decoded fields (pymavlink to_dict); bytes as lists of ints, non-finite floats as null",
            "additionalProperties": True,
        },
        "non_finite_fields": {
            "type": "array",
            "items": {"type": "string"},
            "description": "Fields whose value (or an element of it) was NaN or infinite on the wire",
        },
        "raw_b64": {"type": "string", "description": "The exact frame bytes, base64"},
        "t_mono_s": {"type": "number", "description": "Companion monotonic clock at receive or send, s"},
    },
    "required": ["type", "msg_id", "src_system", "src_component", "fields", "non_finite_fields", "raw_b64", "t_mono_s"],
    "additionalProperties": False,
}

_FOXGLOVE_LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {**_FOXGLOVE_TIME, "description": "Timestamp of log message"},
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [{"title": level.name, "const": int(level)} for level in LogLevel],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
}


def _vector_schema(title: str, description: str, keys: str) -> dict[str, Any]:
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": {k: {"type": "number", "description": f"{k} value"} for k in keys},
    }


_FOXGLOVE_FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {**_FOXGLOVE_TIME, "description": "Timestamp of transform"},
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": _vector_schema("foxglove.Vector3", "Translation component of the transform", "xyz"),
        "rotation": _vector_schema("foxglove.Quaternion", "Rotation component of the transform", "xyzw"),
    },
}


_POSE = {
    "title": "foxglove.Pose",
    "type": "object",
    "properties": {
        "position": _vector_schema("foxglove.Vector3", "Point denoting position in 3D space", "xyz"),
        "orientation": _vector_schema("foxglove.Quaternion", "Quaternion denoting orientation in 3D space", "xyzw"),
    },
}
_COLOR = _vector_schema("foxglove.Color", "Color, each value between 0 and 1", "rgba")

# foxglove.SceneUpdate with the primitives this log uses (arrows and cubes) and the entity keys Foxglove reads; the
# names and shapes as in foxglove/schemas `schemas/jsonschema/SceneUpdate.json` (the other primitives left out)
_FOXGLOVE_SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"title": "foxglove.SceneEntityDeletion", "type": "object"}},
        "entities": {
            "type": "array",
            "items": {
                "title": "foxglove.SceneEntity",
                "type": "object",
                "properties": {
                    "timestamp": {**_FOXGLOVE_TIME, "description": "Timestamp of the entity"},
                    "frame_id": {"type": "string", "description": "Frame of reference"},
                    "id": {"type": "string", "description": "Replaces any prior entity on the topic with this id"},
                    "lifetime": {
                        "type": "object",
                        "title": "duration",
                        "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0}},
                    },
                    "frame_locked": {"type": "boolean"},
                    "arrows": {
                        "type": "array",
                        "items": {
                            "title": "foxglove.ArrowPrimitive",
                            "type": "object",
                            "properties": {
                                "pose": _POSE,
                                "shaft_length": {"type": "number"},
                                "shaft_diameter": {"type": "number"},
                                "head_length": {"type": "number"},
                                "head_diameter": {"type": "number"},
                                "color": _COLOR,
                            },
                        },
                    },
                    "cubes": {
                        "type": "array",
                        "items": {
                            "title": "foxglove.CubePrimitive",
                            "type": "object",
                            "properties": {
                                "pose": _POSE,
                                "size": _vector_schema("foxglove.Vector3", "Size of the cube along each axis", "xyz"),
                                "color": _COLOR,
                            },
                        },
                    },
                },
            },
        },
    },
}


def _freeze(value: Any) -> Any:
    # Read-only views so that a shared schema cannot be mutated by one user for all.
    if isinstance(value, Mapping):
        return types.MappingProxyType({k: _freeze(v) for k, v in value.items()})
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def _topic(name: str, schema: dict[str, Any]) -> Topic:
    return Topic(
        name=name,
        schema_name=schema["title"],
        schema=_freeze(schema),
        schema_json=json.dumps(schema, indent=2).encode(),
    )


_ALL = (
    _topic(MAVLINK_RX, _MAVLINK_SCHEMA),
    _topic(MAVLINK_TX, _MAVLINK_SCHEMA),
    _topic(
        CONTROL_CYCLE,
        _open_schema(
            "uam.ControlCycle",
            "One control cycle: errors, sliding variables, RBF weights, equivalent and switching parts, outputs, "
            "saturation flags",
            {"phase": {"type": "string", "description": "Mission phase during the cycle"}},
        ),
    ),
    _topic(PLANNER_SETPOINT, _open_schema("uam.PlannerSetpoint", "Planner reference (position, velocity, force)")),
    _topic(
        ESTIMATOR_CONTACT_FORCE,
        _open_schema("uam.ContactForceEstimate", "Contact-force estimate (SPEC section 3), optionally fused"),
    ),
    _topic(SERVO_COMMAND, _open_schema("uam.ServoCommand", "Arm servo command (angle, PWM, backend)")),
    _topic(MISSION_PHASE, _open_schema("uam.MissionPhase", "Mission phase change")),
    _topic(SAFETY_EVENT, _open_schema("uam.SafetyEvent", "Safety supervisor trigger or abort, with its cause")),
    _topic(
        TIMING_CYCLE,
        _open_schema(
            "uam.CycleTiming",
            "Loop timing: loop period, compute time and receive-to-send latency, all in s",
        ),
    ),
    _topic(TRUTH_CONTACT, _open_schema("uam.TruthContact", "SITL ground truth of the contact (component 25), s")),
    _topic(TELEMETRY_STATE, _open_schema("uam.TelemetryState", "Decoded vehicle state with ages and flags")),
    _topic(EVENTS, _FOXGLOVE_LOG_SCHEMA),
    _topic(TF, _FOXGLOVE_FRAME_TRANSFORM_SCHEMA),
    _topic(SCENE, _FOXGLOVE_SCENE_UPDATE_SCHEMA),
)

TOPICS: Mapping[str, Topic] = types.MappingProxyType({t.name: t for t in _ALL})
"""Every topic of the flight log, by name, in registration order."""


_JSON_TYPES: Mapping[str, tuple[type, ...]] = {
    "object": (Mapping,),
    "array": (list, tuple),
    "string": (str,),
    "integer": (int,),
    "number": (int, float),
    "boolean": (bool,),
    "null": (type(None),),
}


def _is_type(value: Any, json_type: str) -> bool:
    if isinstance(value, bool) and json_type in ("integer", "number"):
        return False  # bool is an int subclass in Python, not a number in JSON
    if json_type == "integer" and isinstance(value, float):
        return value.is_integer()
    if json_type == "number" and isinstance(value, float) and not math.isfinite(value):
        return False  # JSON has no NaN or infinity
    return isinstance(value, _JSON_TYPES[json_type])


def schema_errors(schema: Mapping[str, Any], value: Any, where: str = "$") -> list[str]:
    """Differences between `value` and `schema` (the JSON Schema subset used in this module); empty when valid."""
    errors: list[str] = []
    if "type" in schema:
        allowed = schema["type"]
        allowed = (allowed,) if isinstance(allowed, str) else tuple(allowed)
        if not any(_is_type(value, t) for t in allowed):
            return [f"{where}: {value!r} is not of type {'/'.join(allowed)}"]
    if "const" in schema and (isinstance(value, bool) or value != schema["const"]):
        errors.append(f"{where}: {value!r} is not {schema['const']!r}")
    if "oneOf" in schema:
        matches = sum(1 for s in schema["oneOf"] if not schema_errors(s, value, where))
        if matches != 1:
            errors.append(f"{where}: {value!r} matches {matches} of the allowed alternatives, not exactly one")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "minimum" in schema and value < schema["minimum"]:
            errors.append(f"{where}: {value!r} is below the minimum {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            errors.append(f"{where}: {value!r} is above the maximum {schema['maximum']}")
    if isinstance(value, Mapping):
        properties = schema.get("properties", {})  # absent means no declared property
        for key in schema.get("required", ()):
            if key not in value:
                errors.append(f"{where}: required key {key!r} is missing")
        for key, item in value.items():
            if key in properties:
                errors.extend(schema_errors(properties[key], item, f"{where}.{key}"))
            elif schema.get("additionalProperties", True) is False:
                errors.append(f"{where}: unexpected key {key!r}")
    if isinstance(value, (list, tuple)) and "items" in schema:
        for i, item in enumerate(value):
            errors.extend(schema_errors(schema["items"], item, f"{where}[{i}]"))
    return errors


__all__ = [
    "CONTROL_CYCLE",
    "ESTIMATOR_CONTACT_FORCE",
    "EVENTS",
    "MAVLINK_RX",
    "MAVLINK_TX",
    "MESSAGE_ENCODING",
    "MISSION_PHASE",
    "PLANNER_SETPOINT",
    "SAFETY_EVENT",
    "SCENE",
    "SCHEMA_ENCODING",
    "SERVO_COMMAND",
    "TELEMETRY_STATE",
    "TF",
    "TIMING_CYCLE",
    "TOPICS",
    "TRUTH_CONTACT",
    "LogLevel",
    "Topic",
    "schema_errors",
]

"""The MCAP flight log: every topic round-trips through a real file, killed logs stay readable, the writer never
blocks its caller."""

from __future__ import annotations

import asyncio
import base64
import dataclasses
import enum
import errno
import io
import json
import logging
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.log import (
    TOPICS,
    FlightLog,
    FlightLogError,
    FlightLogHandler,
    LogLevel,
    LogParams,
    config_metadata,
    read_log,
    read_log_report,
    read_metadata,
)
from companion.log import topics as T
from companion.log.reader import read_raw
from companion.log.topics import schema_errors
from companion.log.writer import (
    FORCE_ARROW_M_PER_N,
    NED_IN_WORLD_Q_XYZW,
    VehicleClock,
    _end_chunk_and_flush,
    encode_payload,
    foxglove_level,
    foxglove_time,
    mavlink_payload,
    scene_update_payload,
    to_jsonable,
)

APP_TOPICS = [
    T.CONTROL_CYCLE,
    T.PLANNER_SETPOINT,
    T.ESTIMATOR_CONTACT_FORCE,
    T.SERVO_COMMAND,
    T.MISSION_PHASE,
    T.SAFETY_EVENT,
    T.TIMING_CYCLE,
    T.TRUTH_CONTACT,
    T.TELEMETRY_STATE,
]
T0_NS = 1_700_000_000_000_000_000  # a fixed epoch time so that the tests do not depend on the clock


def _thaw(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _thaw(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_thaw(v) for v in value]
    return value


def _mav_sender() -> mavlink2.MAVLink:
    return mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)


def _decoded(msg: Any) -> tuple[Any, bytes]:
    """`msg` packed by a sender and decoded by a receiver, as the link would hand it over, with its frame bytes."""
    raw = msg.pack(_mav_sender())
    decoded = mavlink2.MAVLink(None).parse_buffer(raw)
    assert decoded is not None and len(decoded) == 1
    return decoded[0], bytes(raw)


def _app_payload(topic: str, i: int) -> dict[str, Any]:
    payload: dict[str, Any] = {"t_vehicle_s": 10.0 + 0.01 * i, "value": i, "vec": [0.5 * i, -1.0, 2.0]}
    if topic == T.CONTROL_CYCLE:
        payload["phase"] = "HOLD"
    return payload


def _write_every_topic(log: FlightLog) -> dict[str, dict[str, Any]]:
    """One message per topic at T0_NS + k ms; returns the payload each topic should read back."""
    expected: dict[str, dict[str, Any]] = {}
    att, raw_att = _decoded(mavlink2.MAVLink_attitude_message(1234, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03))
    log.mavlink("rx", att, raw_att, 12.5, log_time_ns=T0_NS)
    expected[T.MAVLINK_RX] = mavlink_payload(att, raw_att, 12.5)
    sat, raw_sat = _decoded(mavlink2.MAVLink_set_attitude_target_message(50, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.55))
    log.mavlink("tx", sat, raw_sat, 12.6, log_time_ns=T0_NS + 1_000_000)
    expected[T.MAVLINK_TX] = mavlink_payload(sat, raw_sat, 12.6)
    for k, topic in enumerate(APP_TOPICS):
        expected[topic] = _app_payload(topic, k)
        log.write(topic, expected[topic], log_time_ns=T0_NS + (2 + k) * 1_000_000)
    log.event(LogLevel.WARNING, "safety", "tilt limit", log_time_ns=T0_NS + 20_000_000, file="safety.py", line=42)
    expected[T.EVENTS] = {
        "timestamp": {"sec": 1_700_000_000, "nsec": 20_000_000},
        "level": 3,
        "message": "tilt limit",
        "name": "safety",
        "file": "safety.py",
        "line": 42,
    }
    log.frame_transform([1.0, -2.0, -3.5], [0.9, 0.1, 0.2, 0.3], log_time_ns=T0_NS + 21_000_000)
    expected[T.TF] = {
        "timestamp": {"sec": 1_700_000_000, "nsec": 21_000_000},
        "parent_frame_id": "ned",
        "child_frame_id": "base_link",
        "translation": {"x": 1.0, "y": -2.0, "z": -3.5},
        "rotation": {"x": 0.1, "y": 0.2, "z": 0.3, "w": 0.9},
    }
    return expected


# --- topics and schemas ---------------------------------------------------------------------------------------


def test_topic_set_and_schema_names():
    assert set(TOPICS) == {T.MAVLINK_RX, T.MAVLINK_TX, T.EVENTS, T.TF, T.SCENE, *APP_TOPICS}
    # Foxglove's well-known schema names, exactly (foxglove/schemas)
    assert TOPICS[T.EVENTS].schema_name == "foxglove.Log"
    assert TOPICS[T.TF].schema_name == "foxglove.FrameTransform"
    assert TOPICS[T.SCENE].schema_name == "foxglove.SceneUpdate"
    assert TOPICS[T.MAVLINK_RX].schema_name == TOPICS[T.MAVLINK_TX].schema_name == "uam.MavlinkMessage"
    for topic in TOPICS.values():
        assert json.loads(topic.schema_json) == _thaw(topic.schema)
        assert topic.schema["title"] == topic.schema_name
    for name in APP_TOPICS:
        schema = TOPICS[name].schema
        assert schema["additionalProperties"] is True
        assert "t_vehicle_s" in schema["required"]
        assert set(schema["properties"]["t_vehicle_s"]["type"]) == {"number", "null"}
    assert TOPICS[T.CONTROL_CYCLE].required == ("t_vehicle_s", "phase")
    levels = {alt["title"]: alt["const"] for alt in TOPICS[T.EVENTS].schema["properties"]["level"]["oneOf"]}
    assert levels == {"UNKNOWN": 0, "DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}
    assert set(TOPICS[T.TF].schema["properties"]["rotation"]["properties"]) == {"x", "y", "z", "w"}


def test_schemas_cannot_be_mutated():
    with pytest.raises(TypeError):
        TOPICS[T.EVENTS].schema["title"] = "other"  # type: ignore[index]


@pytest.mark.parametrize(
    ("payload", "fragment"),
    [
        ({"phase": "HOLD"}, "required key 't_vehicle_s'"),
        ({"t_vehicle_s": "1.0", "phase": "HOLD"}, "not of type number/null"),
        ({"t_vehicle_s": math.nan, "phase": "HOLD"}, "not of type number/null"),
        ({"t_vehicle_s": True, "phase": "HOLD"}, "not of type number/null"),
        ({"t_vehicle_s": 1.0, "phase": 3}, "$.phase"),
    ],
)
def test_schema_errors_finds_violations(payload, fragment):
    errors = schema_errors(TOPICS[T.CONTROL_CYCLE].schema, payload)
    assert errors and any(fragment in e for e in errors), errors


def test_schema_errors_on_foxglove_log_levels_and_closed_objects():
    log_schema = TOPICS[T.EVENTS].schema
    good = {"timestamp": {"sec": 1, "nsec": 2}, "level": 4, "message": "m", "name": "n", "file": "", "line": 0}
    assert schema_errors(log_schema, good) == []
    assert schema_errors(log_schema, {**good, "level": 6})
    assert schema_errors(log_schema, {**good, "level": True})
    assert schema_errors(log_schema, {**good, "timestamp": {"sec": 1, "nsec": 1_000_000_000}})
    mav = TOPICS[T.MAVLINK_RX].schema
    assert any("unexpected key 'extra'" in e for e in schema_errors(mav, {"extra": 1}))


# --- JSON conversion --------------------------------------------------------------------------------------------


class _Phase(enum.Enum):
    HOLD = 7


@dataclasses.dataclass(frozen=True)
class _Sample:
    force_n: float
    q_wxyz: tuple[float, ...]


def test_to_jsonable_converts_what_the_app_logs():
    value = {
        "nan": math.nan,
        "inf": -math.inf,
        "np_vec": np.array([1.0, np.nan, 3.0]),
        "np_f32": np.float32(0.5),
        "np_int": np.int64(7),
        "np_bool": np.bool_(True),
        "bytes": b"\x00\xff",
        "phase": _Phase.HOLD,
        "level": LogLevel.ERROR,
        "sample": _Sample(force_n=math.inf, q_wxyz=(1.0, 0.0, 0.0, 0.0)),
        3: "int key",
    }
    assert to_jsonable(value) == {
        "nan": None,
        "inf": None,
        "np_vec": [1.0, None, 3.0],
        "np_f32": 0.5,
        "np_int": 7,
        "np_bool": True,
        "bytes": [0, 255],
        "phase": 7,
        "level": 4,
        "sample": {"force_n": None, "q_wxyz": [1.0, 0.0, 0.0, 0.0]},
        "3": "int key",
    }
    with pytest.raises(TypeError, match="object"):
        to_jsonable({"x": object()})


def test_encode_payload_writes_null_for_non_finite_and_never_nan():
    data = encode_payload({"a": [1.0, math.nan], "b": {"c": math.inf}, "d": np.float64(-math.inf)})
    assert b"NaN" not in data and b"Infinity" not in data
    assert json.loads(data) == {"a": [1.0, None], "b": {"c": None}, "d": None}
    assert json.loads(encode_payload({"x": 1.5, "y": "s"})) == {"x": 1.5, "y": "s"}


def test_encode_payload_gives_what_to_jsonable_gives_for_anything_the_app_logs():
    """orjson's fast path and the `to_jsonable` path write the same data: numpy values, bytes, enums (their value),
    dataclasses, non-string keys, integers beyond 64 bits (which orjson refuses: `json` writes them)."""
    value = {
        "np_vec": np.array([1.0, np.nan, 3.0]),
        "np_f64": np.float64(0.25),
        "bytes": b"\x00\xff",
        "phase": _Phase.HOLD,
        "level": LogLevel.ERROR,
        "sample": _Sample(force_n=math.inf, q_wxyz=(1.0, 0.0, 0.0, 0.0)),
        3: "int key",
        "big": 2**70,
        "floats": [0.1, 1e-7, 1e22, -0.0, 5e-324, 1.7976931348623157e308],
    }
    data = encode_payload(value)
    assert b"NaN" not in data and b"Infinity" not in data and b", " not in data and b": " not in data
    assert json.loads(data) == to_jsonable(value)
    plain = {"t": 12.5, "q": [1.0, 0.0, -0.5, 0.123456789012345], "n": 3, "s": "hold", "ok": True, "none": None}
    assert encode_payload(plain) == json.dumps(plain, separators=(",", ":")).encode()


def test_mavlink_payload_fields_raw_bytes_and_non_finite():
    att, raw = _decoded(
        mavlink2.MAVLink_attitude_quaternion_message(99, 1, 0, 0, 0, math.nan, 0, 0, [math.inf, 0, 0, 0])
    )
    p = mavlink_payload(att, raw, 3.25)
    assert p["type"] == "ATTITUDE_QUATERNION" and p["msg_id"] == 31
    assert (p["src_system"], p["src_component"], p["seq"]) == (1, 1, 0)
    assert p["fields"]["rollspeed"] is None and p["fields"]["repr_offset_q"] == [None, 0.0, 0.0, 0.0]
    assert sorted(p["non_finite_fields"]) == ["repr_offset_q", "rollspeed"]
    assert "mavpackettype" not in p["fields"] and p["fields"]["time_boot_ms"] == 99
    assert base64.b64decode(p["raw_b64"]) == raw
    reparsed = mavlink2.MAVLink(None).parse_buffer(base64.b64decode(p["raw_b64"]))
    assert reparsed[0].time_boot_ms == 99
    assert p["t_mono_s"] == 3.25
    assert schema_errors(TOPICS[T.MAVLINK_RX].schema, json.loads(encode_payload(p))) == []


def test_mavlink_payload_of_a_bad_frame_keeps_bytes_as_ints():
    bad = mavlink2.MAVLink(None)
    bad.robust_parsing = True
    frames = bad.parse_buffer(b"\xfd\x09\x00\x00\x00\x01\x01\x00\x00\x00garbagegarbage")
    p = mavlink_payload(frames[0], bytes(frames[0].get_msgbuf()), 1.0)
    assert p["type"] == "BAD_DATA" and p["msg_id"] == -1
    assert p["fields"]["data"][:2] == [0xFD, 0x09] and all(isinstance(b, int) for b in p["fields"]["data"])


def test_foxglove_helpers():
    assert foxglove_time(1_700_000_000_123_456_789) == {"sec": 1_700_000_000, "nsec": 123_456_789}
    assert foxglove_level(logging.DEBUG) is LogLevel.DEBUG
    assert foxglove_level(logging.INFO) is LogLevel.INFO
    assert foxglove_level(logging.WARNING) is LogLevel.WARNING
    assert foxglove_level(logging.ERROR) is LogLevel.ERROR
    assert foxglove_level(logging.CRITICAL) is LogLevel.FATAL


# --- round trip -------------------------------------------------------------------------------------------------


def test_a_keep_test_skips_records_undecoded_and_keeps_the_rest_in_order(tmp_path):
    path = tmp_path / "flight.mcap"
    with FlightLog(path, {"config": config_metadata("", "companion.yaml")}) as log:
        _write_every_topic(log)
    full, _ = read_log_report(path)
    seen: list[str] = []

    def keep(topic: str, data: bytes) -> bool:
        seen.append(topic)
        json.loads(data)  # handed the record's own JSON bytes
        return topic != T.MAVLINK_RX

    records, truncated = read_log_report(path, keep=keep)
    assert not truncated and seen == [r.topic for r in full] and T.MAVLINK_RX in seen
    assert records == [r for r in full if r.topic != T.MAVLINK_RX]


def test_every_topic_round_trips_through_a_finished_file(tmp_path):
    path = tmp_path / "flight.mcap"
    config = config_metadata("controller: rbfnn\n", "companion.yaml")
    with FlightLog(path, {"config": config}) as log:
        expected = _write_every_topic(log)
    stats = log.stats
    assert stats.messages_written == stats.messages_queued == len(TOPICS)
    assert (stats.encode_errors, stats.write_errors, stats.messages_lost, stats.schema_violations) == (0, 0, 0, 0)
    assert stats.compression == "zstd" and stats.file_bytes == path.stat().st_size

    records, truncated = read_log_report(path)
    assert not truncated
    assert {r.topic: r.payload for r in records} == json.loads(json.dumps(expected))
    assert [r.log_time_ns for r in records] == sorted(r.log_time_ns for r in records)
    for r in records:
        assert r.schema_name == TOPICS[r.topic].schema_name
        assert schema_errors(TOPICS[r.topic].schema, r.payload) == [], r.topic

    # The mcap library's own seeking reader, through the summary: every schema and channel is declared.
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(TOPICS)
        assert len(summary.chunk_indexes) >= 1 and summary.chunk_indexes[0].compression == "zstd"
        assert {c.topic for c in summary.channels.values()} == set(TOPICS)
        seen = {}
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json"
            assert schema is not None and schema.encoding == "jsonschema"
            assert schema.name == TOPICS[channel.topic].schema_name
            assert json.loads(schema.data) == _thaw(TOPICS[channel.topic].schema)
            seen[channel.topic] = json.loads(message.data)
        assert seen == {r.topic: r.payload for r in records}
        assert {m.name for m in reader.iter_metadata()} == {"config", "version"}

    metadata = read_metadata(path)
    assert metadata["config"] == {"file_name": "companion.yaml", "yaml": "controller: rbfnn\n"}
    assert set(metadata["version"]) >= {"uam_contact", "python", "pymavlink", "mcap", "compression"}
    assert metadata["version"]["pymavlink"] == "2.4.50"


def test_topic_filter_and_per_topic_sequence(tmp_path):
    path = tmp_path / "seq.mcap"
    with FlightLog(path, {}) as log:
        for i in range(5):
            log.write(T.TIMING_CYCLE, {"t_vehicle_s": i * 0.01, "compute_s": 1e-4}, log_time_ns=T0_NS + i)
            log.event(LogLevel.INFO, "app", f"cycle {i}", log_time_ns=T0_NS + i)
    timing = list(read_log(path, topics=[T.TIMING_CYCLE]))
    assert [r.sequence for r in timing] == [0, 1, 2, 3, 4]
    assert [r.payload["t_vehicle_s"] for r in timing] == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04])
    events = list(read_log(path, topics={T.EVENTS}))
    assert [r.payload["message"] for r in events] == [f"cycle {i}" for i in range(5)]
    assert [r.sequence for r in events] == [0, 1, 2, 3, 4]


def test_non_finite_floats_become_null_in_the_file(tmp_path):
    path = tmp_path / "nan.mcap"
    with FlightLog(path, {}, chunk_size_kib=1.0) as log:
        log.write(T.TELEMETRY_STATE, {"t_vehicle_s": None, "roll_rad": math.nan, "v": np.array([np.inf, 1.0])})
        log.frame_transform([math.nan, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    records = list(read_log(path))
    assert records[0].payload == {"t_vehicle_s": None, "roll_rad": None, "v": [None, 1.0]}
    assert records[-1].payload["translation"] == {"x": None, "y": 0.0, "z": 0.0}  # after the world -> ned one
    with open(path, "rb") as f:
        raw = [message.data for _schema, _channel, message in make_reader(f).iter_messages()]
    assert len(raw) == 3 and all(b"NaN" not in d and b"Infinity" not in d for d in raw)
    assert all(json.loads(d, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}")) for d in raw)


def test_close_drains_a_full_queue(tmp_path):
    path = tmp_path / "drain.mcap"
    log = FlightLog(path, {})
    n = 5000
    for i in range(n):
        log.write(T.CONTROL_CYCLE, {"t_vehicle_s": i * 0.01, "phase": "RAMP", "i": i}, log_time_ns=T0_NS + i)
    log.close()
    assert log.closed and log.stats.messages_written == n and log.stats.queue_depth == 0
    records, truncated = read_log_report(path)
    assert not truncated
    assert [r.payload["i"] for r in records] == list(range(n))
    log.close()  # idempotent
    log.write(T.CONTROL_CYCLE, {"t_vehicle_s": 0.0, "phase": "RAMP"})  # late writes are counted, not raised
    assert log.stats.rejected_after_close == 1


def test_async_context_manager_closes_the_file(tmp_path):
    path = tmp_path / "async.mcap"

    async def fly() -> None:
        async with FlightLog(path, {}) as log:
            log.write(T.MISSION_PHASE, {"t_vehicle_s": 1.0, "phase": "APPROACH"})
            await asyncio.sleep(0)

    asyncio.run(fly())
    records, truncated = read_log_report(path)
    assert not truncated and records[0].payload["phase"] == "APPROACH"


def test_logging_handler_copies_records_to_events(tmp_path):
    path = tmp_path / "handler.mcap"
    logger = logging.getLogger("uam.test.handler")
    logger.propagate = False
    logger.setLevel(logging.DEBUG)  # the handler's own level (INFO) must filter DEBUG out
    with FlightLog(path, {}) as log:
        handler = FlightLogHandler(log)
        logger.addHandler(handler)
        try:
            logger.info("armed")
            logger.error("force %.1f N above limit", 14.2)
            logger.debug("below the handler level")
        finally:
            logger.removeHandler(handler)
    events = [r.payload for r in read_log(path, topics=[T.EVENTS])]
    assert [(e["level"], e["message"], e["name"]) for e in events] == [
        (2, "armed", "uam.test.handler"),
        (4, "force 14.2 N above limit", "uam.test.handler"),
    ]
    assert events[0]["file"].endswith("test_log.py") and events[0]["line"] > 0


# --- the vehicle clock and the 3D scene ------------------------------------------------------------------------


def test_vehicle_clock_anchors_at_the_first_sample_and_never_goes_back():
    clock = VehicleClock()
    assert clock.log_time_ns(None, T0_NS) == T0_NS  # before any vehicle time: wall time
    assert clock.log_time_ns(5.0, T0_NS + 10) == T0_NS + 10  # the anchor
    # lockstep: 54 s of vehicle time in 23 s of wall time span 54 s
    assert clock.log_time_ns(59.0, T0_NS + 23_000_000_000) == T0_NS + 10 + 54_000_000_000
    assert clock.log_time_ns(None, T0_NS + 24_000_000_000) == T0_NS + 10 + 54_000_000_000  # latest vehicle time
    assert clock.log_time_ns(58.9995, T0_NS) == T0_NS + 10 + 54_000_000_000  # a jitter back: held
    restarted = clock.log_time_ns(0.5, T0_NS)  # the autopilot rebooted: re-anchored at the last log time
    assert restarted == T0_NS + 10 + 54_000_000_000
    assert clock.log_time_ns(1.5, T0_NS) == restarted + 1_000_000_000
    assert clock.log_time_ns(math.nan, T0_NS) == restarted + 1_000_000_000


def test_log_times_follow_the_vehicle_clock_and_publish_times_the_wall(tmp_path):
    path = tmp_path / "clock.mcap"
    wall0 = time.time_ns()
    with FlightLog(path, {}) as log:
        for i in range(50):
            log.write(T.CONTROL_CYCLE, {"t_vehicle_s": 10.0 + i, "phase": "hold"})  # 49 s of flight in no time
            log.frame_transform((0.0, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0))
        log.event(LogLevel.INFO, "t", "after the last sample")
    records = list(read_raw(path))
    cycles = [m for m in records if m.topic == T.CONTROL_CYCLE]
    assert cycles[-1].log_time_ns - cycles[0].log_time_ns == 49_000_000_000
    assert wall0 <= cycles[0].log_time_ns <= time.time_ns()  # anchored at the first sample's wall time
    assert all(wall0 <= m.publish_time_ns <= time.time_ns() for m in records)
    tf = [json.loads(m.data) for m in records if m.topic == T.TF]
    assert tf[0]["parent_frame_id"] == "world" and tf[0]["child_frame_id"] == "ned"  # the z-up frame, once
    assert [t["child_frame_id"] for t in tf[1:]] == ["base_link"] * 50
    # a transform and an event carry the log time of the cycle they follow as their own timestamp
    last_tf = [m for m in records if m.topic == T.TF][-1]
    assert last_tf.log_time_ns == cycles[-1].log_time_ns
    assert foxglove_time(last_tf.log_time_ns) == tf[-1]["timestamp"]
    assert [m for m in records if m.topic == T.EVENTS][-1].log_time_ns == cycles[-1].log_time_ns


def _rotate(q: Mapping[str, float], v: tuple[float, float, float]) -> np.ndarray:
    w, x, y, z = q["w"], q["x"], q["y"], q["z"]
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return r @ np.asarray(v)


def test_ned_frame_in_the_z_up_world():
    x, y, z, w = NED_IN_WORLD_Q_XYZW
    q = {"x": x, "y": y, "z": z, "w": w}
    assert np.allclose(_rotate(q, (1.0, 0.0, 0.0)), (0.0, 1.0, 0.0))  # north = world y
    assert np.allclose(_rotate(q, (0.0, 1.0, 0.0)), (1.0, 0.0, 0.0))  # east = world x
    assert np.allclose(_rotate(q, (0.0, 0.0, 1.0)), (0.0, 0.0, -1.0))  # down = world -z


def test_scene_update_draws_target_arm_and_force_arrows():
    phi = math.radians(30.0)
    normal = (-math.sin(phi), 0.0, -math.cos(phi))  # NED: up and back towards home
    tip = (3.0, 0.0, -0.87)
    p = scene_update_payload(
        T0_NS,
        target_point_ned_m=(3.0, 0.0, -0.866),
        normal_ned=normal,
        tip_ned_m=tip,
        arm_root_ned_m=(2.6, 0.0, -1.0),
        force_cmd_n=10.0,
        force_measured_n=9.5,
    )
    assert schema_errors(TOPICS[T.SCENE].schema, p) == []
    target, scene = p["entities"]
    cube = target["cubes"][0]
    assert np.allclose(_rotate(cube["pose"]["orientation"], (0.0, 0.0, 1.0)), normal)  # the slab's thin side
    arm, cmd, measured = scene["arrows"]
    arm_length = arm["shaft_length"] + arm["head_length"]
    assert np.allclose(
        _rotate(arm["pose"]["orientation"], (1.0, 0.0, 0.0)) * arm_length, np.subtract(tip, (2.6, 0, -1))
    )
    for arrow, force in ((cmd, 10.0), (measured, 9.5)):
        d = _rotate(arrow["pose"]["orientation"], (1.0, 0.0, 0.0))
        assert np.allclose(d, np.negative(normal))  # pushing into the surface
        length = arrow["shaft_length"] + arrow["head_length"]
        assert length == pytest.approx(force * FORCE_ARROW_M_PER_N)
        head = np.array([arrow["pose"]["position"][k] for k in "xyz"]) + length * d
        assert np.allclose(head, tip)  # ends at the tip
    no_force = scene_update_payload(
        T0_NS, target_point_ned_m=tip, normal_ned=normal, tip_ned_m=None, arm_root_ned_m=None,
        force_cmd_n=None, force_measured_n=None,
    )  # fmt: skip
    assert no_force["entities"][1]["arrows"] == []


# --- input checks -----------------------------------------------------------------------------------------------


def test_bad_calls_raise_on_the_callers_thread(tmp_path):
    with FlightLog(tmp_path / "bad.mcap", {}) as log:
        with pytest.raises(ValueError, match="unknown flight-log topic '/nope'"):
            log.write("/nope", {"t_vehicle_s": 0.0})
        with pytest.raises(TypeError, match="mapping"):
            log.write(T.CONTROL_CYCLE, [1, 2])  # type: ignore[arg-type]
        with pytest.raises(ValueError, match=">= 0"):
            log.write(T.CONTROL_CYCLE, {"t_vehicle_s": 0.0, "phase": "X"}, log_time_ns=-1)
        with pytest.raises(TypeError, match="int of ns"):
            log.write(T.CONTROL_CYCLE, {"t_vehicle_s": 0.0, "phase": "X"}, log_time_ns=1.7e18)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="7"):
            log.event(7, "app", "bad level")
        with pytest.raises(ValueError, match="'rx' or 'tx'"):
            log.mavlink("up", None, b"", 0.0)  # type: ignore[arg-type]
        log.write(T.CONTROL_CYCLE, {"t_vehicle_s": 0.0, "phase": "X"}, log_time_ns=T0_NS)
    assert log.stats.messages_queued == log.stats.messages_written == 1  # only the good call reached the file


@pytest.mark.parametrize(
    ("metadata", "fragment"),
    [
        ({"version": {"a": "b"}}, "written by FlightLog"),
        ({"config": {"yaml": 3}}, "config.'yaml'"),
        ({"": {}}, "non-empty"),
        ({"config": "text"}, "mapping"),
    ],
)
def test_bad_metadata_is_rejected(tmp_path, metadata, fragment):
    with pytest.raises(ValueError, match=fragment):
        FlightLog(tmp_path / "m.mcap", metadata)
    assert not (tmp_path / "m.mcap").exists()


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"flush_interval_s": 2.0}, "flush_interval_s"),
        ({"flush_interval_s": 0.0}, "flush_interval_s"),
        ({"chunk_size_kib": 0.5}, "chunk_size_kib"),
    ],
)
def test_log_params_are_range_checked(tmp_path, kwargs, name):
    with pytest.raises(ValueError, match=name):
        FlightLog(tmp_path / "p.mcap", {}, **kwargs)
    with pytest.raises(ValueError, match=name):
        LogParams(**kwargs)


def test_unwritable_paths_raise_a_clear_error_at_open(tmp_path):
    missing_dir = tmp_path / "no" / "such" / "dir" / "flight.mcap"
    with pytest.raises(FlightLogError, match=re.escape(str(missing_dir))):
        FlightLog(missing_dir, {})
    existing = tmp_path / "existing.mcap"
    existing.write_bytes(b"earlier flight")
    with pytest.raises(FlightLogError, match=r"existing\.mcap"):
        FlightLog(existing, {})
    assert existing.read_bytes() == b"earlier flight"  # a flight log is never overwritten
    with pytest.raises(OSError):  # FlightLogError is an OSError, so callers may catch either
        FlightLog(tmp_path, {})


def test_payload_problems_are_counted_not_raised(tmp_path, caplog):
    path = tmp_path / "problems.mcap"
    with caplog.at_level(logging.WARNING, logger="companion.log.writer"), FlightLog(path, {}) as log:
        log.write(T.CONTROL_CYCLE, {"t_vehicle_s": 0.0})  # no phase: written, counted
        log.write(T.CONTROL_CYCLE, {"t_vehicle_s": 0.1, "phase": "HOLD", "obj": object()})  # not JSON: counted
        log.write(T.CONTROL_CYCLE, {"t_vehicle_s": 0.2, "phase": "HOLD"})
    stats = log.stats
    assert (stats.schema_violations, stats.encode_errors, stats.messages_written) == (1, 1, 2)
    assert [r.payload["t_vehicle_s"] for r in read_log(path)] == [0.0, 0.2]
    assert any("lacks required key" in m for m in caplog.messages)
    assert any("was not written" in m for m in caplog.messages)


# --- flushing, killed writers, truncated files ------------------------------------------------------------------


def test_end_chunk_and_flush_writes_a_complete_chunk(tmp_path):
    buf = io.BytesIO()
    writer = Writer(buf)
    writer.start()
    schema_id = writer.register_schema("uam.ControlCycle", "jsonschema", TOPICS[T.CONTROL_CYCLE].schema_json)
    channel_id = writer.register_channel(T.CONTROL_CYCLE, "json", schema_id)
    writer.add_message(channel_id, log_time=T0_NS, data=b'{"t_vehicle_s":1.0,"phase":"HOLD"}', publish_time=T0_NS)
    before = len(buf.getvalue())
    _end_chunk_and_flush(writer)
    assert len(buf.getvalue()) > before  # the open chunk was written out, not kept in memory
    path = tmp_path / "partial.mcap"
    path.write_bytes(buf.getvalue())  # no DataEnd, summary or footer: what a killed process leaves
    records, truncated = read_log_report(path)
    assert truncated
    assert [(r.topic, r.payload) for r in records] == [(T.CONTROL_CYCLE, {"t_vehicle_s": 1.0, "phase": "HOLD"})]


def test_an_open_log_is_readable_after_each_flush(tmp_path):
    path = tmp_path / "open.mcap"
    with FlightLog(path, {"config": config_metadata("a: 1\n", "a.yaml")}, flush_interval_s=0.05) as log:
        assert _wait_for(lambda: read_metadata(path)["config"]["file_name"] == "a.yaml")
        for i in range(10):
            log.write(T.SERVO_COMMAND, {"t_vehicle_s": i * 0.1, "angle_rad": 0.1 * i})
        assert _wait_for(lambda: len(read_log_report(path).records) == 10)
        assert read_log_report(path).truncated  # still being written: no footer yet
        assert log.stats.flushes >= 1
    assert not read_log_report(path).truncated


def _wait_for(condition, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if condition():
                return True
        except (KeyError, ValueError):
            pass
        time.sleep(0.02)
    return condition()


def test_every_truncation_point_reads_a_prefix(tmp_path):
    path = tmp_path / "full.mcap"
    n = 120
    with FlightLog(path, {"config": config_metadata("x: 1\n", "x.yaml")}, chunk_size_kib=1.0) as log:
        for i in range(n):
            log.write(T.ESTIMATOR_CONTACT_FORCE, {"t_vehicle_s": i * 0.01, "force_n": 0.1 * i, "i": i})
    data = path.read_bytes()
    full = [r.payload["i"] for r in read_log(path)]
    assert full == list(range(n))
    cut_path = tmp_path / "cut.mcap"
    previous = 0
    for cut in [*range(8, len(data), 37), len(data) - 1]:
        cut_path.write_bytes(data[:cut])
        records, truncated = read_log_report(cut_path)
        got = [r.payload["i"] for r in records]
        assert truncated, cut
        assert got == list(range(len(got))), cut  # a prefix, without holes
        assert len(got) >= previous, cut  # more file never means fewer messages
        previous = len(got)
    assert previous == n  # a file cut inside its summary still holds every message
    # A zero-filled tail, as a power loss can leave: stop at it, keep what precedes it.
    cut_path.write_bytes(data[: len(data) // 2] + bytes(4096))
    records, truncated = read_log_report(cut_path)
    assert truncated and [r.payload["i"] for r in records] == list(range(len(records))) and records


def test_reader_rejects_missing_and_non_mcap_files_at_once(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nothing\.mcap"):
        read_log(tmp_path / "nothing.mcap")
    other = tmp_path / "notes.txt"
    other.write_text("not a flight log, clearly")
    with pytest.raises(ValueError, match=r"notes\.txt is not an MCAP file"):
        read_log(other)
    with pytest.raises(ValueError, match=r"notes\.txt"):
        read_metadata(other)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty\.mcap"):
        read_log_report(empty)


_CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from companion.log import FlightLog

    log = FlightLog(Path(sys.argv[1]), {"config": {"file_name": "child.yaml", "yaml": "x: 1"}})
    side = open(sys.argv[2], "w", buffering=1)  # line-buffered: every line reaches the OS at once
    print("ready", flush=True)
    i = 0
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        t_ns = time.time_ns()
        log.write("/control/cycle", {"t_vehicle_s": i * 0.005, "phase": "HOLD", "counter": i}, log_time_ns=t_ns)
        side.write(f"{i} {t_ns}\\n")
        i += 1
        time.sleep(0.005)
    """
)


def test_sigkill_mid_hold_loses_at_most_the_last_second(tmp_path):
    path = tmp_path / "killed.mcap"
    side = tmp_path / "written.txt"
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path), str(side)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready", child.stderr.read() if child.stderr else ""
        time.sleep(3.0)
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(timeout=10) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    lines = [ln.split() for ln in side.read_text().splitlines()]
    written = [(int(a), int(b)) for a, b in (ln for ln in lines if len(ln) == 2)]
    last_written_i, last_written_ns = written[-1]

    records, truncated = read_log_report(path)
    assert truncated  # the footer was never written
    counters = [r.payload["counter"] for r in records]
    assert counters == list(range(len(counters)))  # everything up to the last chunk, no holes
    assert len(counters) > 200  # 3 s at up to 200 messages/s: at least the first flushed second is there
    last_read_ns = records[-1].log_time_ns
    assert records[-1].log_time_ns == dict(written)[counters[-1]]
    lost_s = (last_written_ns - last_read_ns) * 1e-9
    assert lost_s <= 1.5, f"lost {lost_s:.2f} s: last written {last_written_i}, last read {counters[-1]}"
    assert read_metadata(path)["config"]["file_name"] == "child.yaml"


# --- the disk never stalls or kills the caller ------------------------------------------------------------------


class _SlowFile(io.BufferedWriter):
    """A file whose every write takes `delay_s`, like a stalled SD card."""

    delay_s = 0.05

    def write(self, data: Any) -> int:
        time.sleep(self.delay_s)
        return super().write(data)


class _FullDiskFile(io.BufferedWriter):
    """A file that accepts `capacity` bytes, then fails with ENOSPC."""

    def __init__(self, raw: Any, capacity: int) -> None:
        super().__init__(raw)
        self.capacity = capacity

    def write(self, data: Any) -> int:
        if self.tell() + len(data) > self.capacity:
            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(data)


def test_write_never_blocks_on_a_slow_disk(tmp_path):
    path = tmp_path / "slow.mcap"
    log = FlightLog(path, {}, flush_interval_s=0.2, opener=lambda p: _SlowFile(open(p, "xb")))
    n = 300
    worst_s = 0.0
    for i in range(n):
        start = time.perf_counter()
        log.write(T.TIMING_CYCLE, {"t_vehicle_s": i * 0.01, "compute_s": 2e-4, "pad": "x" * 40}, T0_NS + i)
        worst_s = max(worst_s, time.perf_counter() - start)
        if i % 10 == 0:
            time.sleep(0.02)  # ~0.6 s of writing, while the writer thread sits in 50 ms disk writes
    behind = log.stats
    log.close()
    # below the 50 ms a disk write takes, with room for a loaded host's scheduling (a write() that waited for the
    # disk would take >= 50 ms)
    assert worst_s < 0.04, f"a write() took {worst_s * 1e3:.1f} ms while the disk takes 50 ms per write"
    assert behind.max_queue_depth > 10  # the writer thread was behind, the caller was not
    # A flush slower than the interval is followed by a whole interval: a slow disk must not end a chunk per message.
    assert log.stats.flushes <= 10 and log.stats.messages_written == n
    assert [r.payload["t_vehicle_s"] for r in read_log(path)] == pytest.approx([i * 0.01 for i in range(n)])


@pytest.mark.parametrize("capacity", [10, 4000])  # full at the header, or after some chunks
def test_a_full_disk_is_logged_once_counted_and_survived(tmp_path, caplog, capacity):
    path = tmp_path / "full_disk.mcap"
    with caplog.at_level(logging.ERROR, logger="companion.log.writer"):
        log = FlightLog(
            path,
            {},
            flush_interval_s=0.01,
            chunk_size_kib=1.0,
            opener=lambda p: _FullDiskFile(open(p, "xb"), capacity),
        )
        n = 2000
        for i in range(n):
            log.write(T.CONTROL_CYCLE, {"t_vehicle_s": i * 0.01, "phase": "HOLD", "i": i, "pad": "y" * 30})
            if i % 100 == 0:
                time.sleep(0.005)
        log.close()  # must not raise either
    stats = log.stats
    assert stats.write_errors == 1
    assert stats.messages_lost > 0 and stats.messages_written + stats.messages_lost == n
    assert len([r for r in caplog.records if "writing failed" in r.getMessage()]) == 1
    records, truncated = read_log_report(path)  # what reached the disk is still a readable prefix
    assert truncated
    assert [r.payload["i"] for r in records] == list(range(len(records)))


def test_writer_thread_is_not_the_callers_thread(tmp_path):
    writer_threads: list[int] = []

    class _RecordingFile(io.BufferedWriter):
        def write(self, data: Any) -> int:
            writer_threads.append(threading.get_ident())
            return super().write(data)

    with FlightLog(tmp_path / "t.mcap", {}, opener=lambda p: _RecordingFile(open(p, "xb"))) as log:
        log.write(T.SAFETY_EVENT, {"t_vehicle_s": 1.0, "cause": "tilt"})
    assert writer_threads and threading.get_ident() not in writer_threads


def test_a_hostile_string_or_a_non_finite_value_is_still_written():
    """A forged frame's text may decode to a lone surrogate, which orjson refuses: the record is still written
    (by `json`, escaped), and NaN or infinity never appears as a token."""
    data = encode_payload({"text": "ok\ud800", "roll": math.nan, "v": [math.inf, 1.0]})
    assert b"NaN" not in data and b"Infinity" not in data
    assert json.loads(data) == {"text": "ok\ud800", "roll": None, "v": [None, 1.0]}

"""Reading a flight log into columns for the review: one pass over the file, decoding only what the review uses.

The control cycle's own record (`/control/cycle`) carries the reference, the estimate, the load cell, the ground
truth (when the log has it), the attitude, the outputs and the saturation flags of every cycle; the review reads it
rather than the per-part topics that repeat it. `/mavlink/rx` is the bulk of a log: of each frame only the header
keys (type, seq, source) and the receive time are decoded, the fields only of SERVO_OUTPUT_RAW.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from companion.config import CompanionConfig, ConfigError, config_from_mapping
from companion.log.reader import read_raw
from companion.log.topics import (
    CONTROL_CYCLE,
    EVENTS,
    MAVLINK_RX,
    MISSION_PHASE,
    SAFETY_EVENT,
    SERVO_COMMAND,
    TIMING_CYCLE,
)
from companion.log.writer import CONFIG_RECORD
from companion.servo import ServoConfig
from companion.yamlfile import parse_yaml

REVIEW_TOPICS = (CONTROL_CYCLE, TIMING_CYCLE, MISSION_PHASE, SAFETY_EVENT, SERVO_COMMAND, EVENTS, MAVLINK_RX)
_NAN3 = (math.nan, math.nan, math.nan)


class NotAFlightLog(ValueError):
    """The file is not MCAP, or an MCAP without the companion's topics (the message says which)."""


@dataclasses.dataclass(frozen=True, slots=True)
class Cycles:
    """One row per control cycle; NaN where the cycle had no value (no estimate, no load cell, no truth ...).

    Times are vehicle time in s; forces in N along the surface normal, positive pressing; angles in rad."""

    t_s: np.ndarray
    dt_s: np.ndarray
    phase: np.ndarray  # str objects, the mission phase of the cycle
    force_ref_n: np.ndarray
    force_estimate_n: np.ndarray
    load_cell_n: np.ndarray
    truth_n: np.ndarray
    tilt_rad: np.ndarray
    thrust_n: np.ndarray
    throttle: np.ndarray
    arm_target_rad: np.ndarray
    euler_rad: np.ndarray  # (N, 3) roll, pitch, yaw in the mission frame
    attitude_target_rad: np.ndarray  # (N, 3)
    position_error_m: np.ndarray  # (N, 3) mission frame, as the position loop computed it
    weight_norm: np.ndarray  # (N, 3) RBF weight norms of the x, y, z position channels
    tilt_limited: np.ndarray  # bool
    thrust_limited: np.ndarray  # bool
    setpoint_sent: np.ndarray  # bool
    loop_delay_s: np.ndarray  # the setpoints' round trip as the cycle saw it (companion/mavlink/echo.py), NaN: none

    def __len__(self) -> int:
        return len(self.t_s)


@dataclasses.dataclass(frozen=True, slots=True)
class Flight:
    """What the review knows of one flight log."""

    path: Path
    truncated: bool
    truth_ignored: bool
    cycles: Cycles
    phase_changes: tuple[Mapping[str, Any], ...]  # /mission/phase payloads: t_vehicle_s, phase, from, why
    safety_events: tuple[Mapping[str, Any], ...]  # /safety/event payloads: t_vehicle_s, cause, message, phase
    events: tuple[Mapping[str, Any], ...]  # /events (foxglove.Log) payloads
    timing: np.ndarray  # (N, 4) period_s, compute_s, latency_s (NaN when none), overruns counter
    cycle_wall_s: np.ndarray  # wall time of each /timing/cycle record, s since the Unix epoch
    servo_commands: np.ndarray  # (N, 2) vehicle time s, PWM us
    servo_outputs: np.ndarray  # (N, 2) vehicle time s, PWM us of the arm's output (SERVO_OUTPUT_RAW)
    rx_seq: Mapping[tuple[int, int], np.ndarray]  # (system, component) -> MAVLink sequence numbers in order
    rx_mono_s: Mapping[tuple[int, int], np.ndarray]  # (system, component) -> companion receive times, s
    rx_order: Mapping[tuple[int, int], np.ndarray]  # (system, component) -> index of each frame among all received
    rx_rejected: int  # BAD_DATA frames
    rx_non_finite: int  # frames carrying NaN or infinity
    metadata: Mapping[str, Mapping[str, str]]
    config: CompanionConfig | None  # as flown (from the metadata), None when absent or refused today


def _f(v: Any) -> float:
    return math.nan if v is None else float(v)


def _v3(v: Any) -> tuple[float, float, float]:
    return _NAN3 if v is None else (_f(v[0]), _f(v[1]), _f(v[2]))


# the app's event when it tares the load cell at the standoff (companion/app.py _fuse); the cycles log the cell
# before the tare unless they carry `load_cell_tare_n` themselves
_TARE_EVENT = re.compile(r"load cell tared: ([-+0-9.eE]+) N")


def _tare_from_events(events: list[Mapping[str, Any]]) -> float:
    for e in events:
        m = _TARE_EVENT.search(str(e.get("message", "")))
        if m is not None:
            return float(m[1])
    return 0.0


def _cycle_row(p: Mapping[str, Any], ignore_truth: bool) -> tuple[Any, ...]:
    ch = p.get("channels")  # absent when the loop did not run (on the ground, no state)
    norms = (
        _NAN3 if ch is None else (_f(ch["x"]["weight_norm"]), _f(ch["y"]["weight_norm"]), _f(ch["z"]["weight_norm"]))
    )
    return (
        _f(p["t_vehicle_s"]),
        _f(p.get("dt_s")),
        p["phase"],
        _f(p.get("force_ref_n")),
        _f(p.get("force_estimate_n")),
        _f(p.get("load_cell_n")) - _f(p.get("load_cell_tare_n", 0.0)),
        math.nan if ignore_truth else _f(p.get("truth_normal_force_n")),
        _f(p.get("tilt_rad")),
        _f(p.get("thrust_n")),
        _f(p.get("throttle")),
        _f(p.get("arm_target_rad")),
        _v3(p.get("euler_rad")),
        _v3(p.get("attitude_target_rad")),
        _v3(p.get("position_error_m")),
        norms,
        bool(p.get("tilt_limited")),
        bool(p.get("thrust_limited")),
        bool(p.get("setpoint_sent", True)),  # logs from before the field: every cycle sent one
        _f(p.get("loop_delay_s")),  # NaN: unmeasured, or a log from before the field
    )


def _cycles(rows: list[tuple[Any, ...]]) -> Cycles:
    cols = list(zip(*rows, strict=True)) if rows else [()] * 19

    def num(i: int) -> np.ndarray:
        return np.asarray(cols[i], dtype=float)

    def vec(i: int) -> np.ndarray:
        return np.asarray(cols[i], dtype=float).reshape(-1, 3)

    return Cycles(
        t_s=num(0),
        dt_s=num(1),
        phase=np.asarray(cols[2], dtype=object),
        force_ref_n=num(3),
        force_estimate_n=num(4),
        load_cell_n=num(5),
        truth_n=num(6),
        tilt_rad=num(7),
        thrust_n=num(8),
        throttle=num(9),
        arm_target_rad=num(10),
        euler_rad=vec(11),
        attitude_target_rad=vec(12),
        position_error_m=vec(13),
        weight_norm=vec(14),
        tilt_limited=np.asarray(cols[15], dtype=bool),
        thrust_limited=np.asarray(cols[16], dtype=bool),
        setpoint_sent=np.asarray(cols[17], dtype=bool),
        loop_delay_s=num(18),
    )


_MONO_KEY = b'"t_mono_s":'
_FINITE = b'"non_finite_fields":[]'


# the writer's compact JSON puts the header keys first, in this order (companion.log.writer.mavlink_payload)
_RX_HEADER = re.compile(
    rb'\{"type":"([A-Za-z0-9_]+)","msg_id":-?\d+,"seq":(\d+),"src_system":(\d+),"src_component":(\d+),'
)


def _rx_header(data: bytes) -> tuple[str, int, int, int]:
    """Type, sequence number, system and component of a /mavlink/rx payload, its fields not decoded."""
    m = _RX_HEADER.match(data)
    if m is not None:
        return m[1].decode(), int(m[2]), int(m[3]), int(m[4])
    p = json.loads(data)  # another key order: decode it all
    return p["type"], int(p.get("seq", 0)), int(p["src_system"]), int(p["src_component"])


def _rx_mono_s(data: bytes) -> float:
    i = data.rfind(_MONO_KEY)
    return float(data[i + len(_MONO_KEY) : data.index(b"}", i)]) if i > 0 else json.loads(data)["t_mono_s"]


def _servo_output(fields: Mapping[str, Any], servo_number: int) -> float:
    port = int(fields.get("port", 0))  # port 1 carries servos 9..16 on MAVLink 1 links
    i = servo_number - 8 * port
    return _f(fields.get(f"servo{i}_raw"))


def flight_config(metadata: Mapping[str, Mapping[str, str]]) -> CompanionConfig | None:
    """The companion configuration the flight was flown with (its "config" metadata record), None when the log
    has none or this version of the companion would refuse it."""
    record = metadata.get(CONFIG_RECORD)
    if record is None or "yaml" not in record:
        return None
    try:
        return config_from_mapping(parse_yaml(record["yaml"]))
    except (ConfigError, yaml.YAMLError):
        return None


def _servo_number(config: CompanionConfig | None) -> int:
    return int((config.servo if config is not None else ServoConfig()).servo_number)


def load_flight(
    path: Path | str,
    *,
    ignore_truth: bool = False,
    progress: Callable[[float], None] | None = None,
) -> Flight:
    """Read the flight log at `path`. Raises FileNotFoundError, or NotAFlightLog for a file that is not MCAP or
    has no control cycle. A log whose writer was killed is read to its last complete chunk (`truncated` True).
    `ignore_truth` reads the log as if it carried no ground truth; `progress(fraction)` is called as it reads."""
    p = Path(path)
    try:
        it = read_raw(p, REVIEW_TOPICS)
    except ValueError as exc:
        raise NotAFlightLog(str(exc)) from None
    rows: list[tuple[Any, ...]] = []
    phases: list[dict[str, Any]] = []
    safety: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    timing: list[tuple[float, float, float, float]] = []
    cycle_wall: list[float] = []
    servo_cmd: list[tuple[float, float]] = []
    servo_out: list[Mapping[str, Any]] = []  # SERVO_OUTPUT_RAW fields
    seqs: dict[tuple[int, int], list[int]] = {}
    monos: dict[tuple[int, int], list[float]] = {}
    order: dict[tuple[int, int], list[int]] = {}
    rejected = non_finite = 0
    n = 0
    tare_logged = False
    try:
        for m in it:
            n += 1
            if progress is not None and n % 4096 == 0:
                progress(it.fraction_read)
            topic = m.topic
            if topic == MAVLINK_RX:
                msg_type, seq, system, component = _rx_header(m.data)
                if msg_type == "BAD_DATA":
                    rejected += 1
                    continue
                if _FINITE not in m.data:
                    non_finite += 1
                key = (system, component)
                if key not in seqs:
                    seqs[key], monos[key], order[key] = [], [], []
                seqs[key].append(seq)
                monos[key].append(_rx_mono_s(m.data))
                order[key].append(n)
                if msg_type == "SERVO_OUTPUT_RAW":
                    servo_out.append(json.loads(m.data)["fields"])
                continue
            payload = json.loads(m.data)
            if topic == CONTROL_CYCLE:
                rows.append(_cycle_row(payload, ignore_truth))
                tare_logged = tare_logged or "load_cell_tare_n" in payload
            elif topic == TIMING_CYCLE:
                timing.append(
                    (
                        _f(payload.get("period_s")),
                        _f(payload.get("compute_s")),
                        _f(payload.get("latency_s")),
                        _f(payload.get("overruns")),
                    )
                )
                cycle_wall.append(m.publish_time_ns * 1e-9)
            elif topic == MISSION_PHASE:
                phases.append(payload)
            elif topic == SAFETY_EVENT:
                safety.append(payload)
            elif topic == SERVO_COMMAND:
                servo_cmd.append((_f(payload["t_vehicle_s"]), _f(payload["pwm_us"])))
            elif topic == EVENTS:
                events.append(payload)
    except ValueError as exc:
        raise NotAFlightLog(str(exc)) from None
    if CONTROL_CYCLE not in it.schema_names:
        raise NotAFlightLog(f"{p} is an MCAP file without the companion's topics (no {CONTROL_CYCLE})")
    if progress is not None:
        progress(1.0)
    metadata = it.metadata
    cycles = _cycles(rows)
    if not tare_logged:  # a log from before the field: the tare from the app's event
        tare = _tare_from_events(events)
        cycles = dataclasses.replace(cycles, load_cell_n=cycles.load_cell_n - tare)
    config = flight_config(metadata)
    servo_no = _servo_number(config)
    return Flight(
        path=p,
        truncated=bool(it.truncated),
        truth_ignored=ignore_truth,
        cycles=cycles,
        phase_changes=tuple(phases),
        safety_events=tuple(safety),
        events=tuple(events),
        timing=np.asarray(timing, dtype=float).reshape(-1, 4),
        cycle_wall_s=np.asarray(cycle_wall, dtype=float),
        servo_commands=np.asarray(servo_cmd, dtype=float).reshape(-1, 2),
        servo_outputs=np.asarray(
            [(f["time_usec"] * 1e-6, _servo_output(f, servo_no)) for f in servo_out], dtype=float
        ).reshape(-1, 2),
        rx_seq={k: np.asarray(v, dtype=np.int64) for k, v in seqs.items()},
        rx_mono_s={k: np.asarray(v, dtype=float) for k, v in monos.items()},
        rx_order={k: np.asarray(v, dtype=np.int64) for k, v in order.items()},
        rx_rejected=rejected,
        rx_non_finite=non_finite,
        metadata=metadata,
        config=config,
    )

"""The companion's MCAP flight log, written off the control path.

`FlightLog.write()` only puts the payload on an unbounded queue: it never blocks and never touches the disk on the
caller's thread (the asyncio event loop). A background thread serialises each payload to JSON, writes it with
`mcap.writer.Writer` into zstd-compressed chunks (lz4 or none when zstd is not installed) and, at least every
`flush_interval_s`, ends the current chunk and flushes the file to the OS, so a process killed with SIGKILL loses at
most the last interval (the OS keeps what was handed to it; power loss is not covered: there is no fsync).

A failing disk (OSError, e.g. full) must not end the flight: the first error is logged once through `logging`,
the file is left as it was (readable up to its last complete chunk by `companion.log.reader`), and every later
message is drained and counted as lost in `stats`.

Payload ownership: a payload handed to `write()` is serialised later on the writer thread; the caller must not
mutate it afterwards (build a fresh dict per call, as the helpers here do).
"""

from __future__ import annotations

import asyncio
import base64
import dataclasses
import enum
import importlib.util
import json
import logging
import math
import platform
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from importlib import metadata as importlib_metadata
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Literal

import numpy as np
import orjson
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

import companion
from companion.control.params import param, validate
from companion.log.topics import (
    EVENTS,
    MAVLINK_RX,
    MAVLINK_TX,
    MESSAGE_ENCODING,
    SCENE,
    SCHEMA_ENCODING,
    TF,
    TOPICS,
    LogLevel,
)

_log = logging.getLogger(__name__)

VERSION_RECORD = "version"
CONFIG_RECORD = "config"


@dataclasses.dataclass(frozen=True, slots=True)
class LogParams:
    """Flight-log parameters (the `log` section of the companion config)."""

    flush_interval_s: float = param(
        1.0,
        unit="s",
        doc="End the current chunk and flush the file to the OS at least this often; a killed process loses at "
        "most this much (the issue asks for at most 1 s)",
        min=0.01,
        max=1.0,
    )
    chunk_size_kib: float = param(
        1024.0,
        unit="KiB",
        doc="Uncompressed size at which a chunk is ended before the flush interval (mcap's default, 1 MiB)",
        min=1.0,
        max=65536.0,
    )
    # housekeeping of the log directory (companion/log/retention.py), read by `uam fly` at start and before arming
    keep_max_gb: float = param(
        16.0, unit="GB", doc="Run folders kept in log.dir at most; the oldest are deleted at start", min=0.01, max=1e4
    )
    keep_days: float = param(
        90.0, unit="d", doc="Run folders older than this are deleted at start (0: no age limit)", min=0.0, max=1e5
    )
    min_free_gb: float = param(
        1.0, unit="GB", doc="Refuse to arm with less free space than this for the log (0: no check)", min=0.0, max=1e4
    )

    def __post_init__(self) -> None:
        validate(self)


_DEFAULTS = LogParams()


class FlightLogError(OSError):
    """The flight log cannot be opened (the message names the path)."""


@dataclasses.dataclass(frozen=True, slots=True)
class LogStats:
    """Counters of a `FlightLog`; a snapshot taken when `FlightLog.stats` is read."""

    messages_queued: int  # accepted by write() and the helpers
    messages_written: int  # handed to the MCAP writer (on disk after the next flush)
    payload_bytes: int  # uncompressed JSON bytes of the written messages
    file_bytes: int  # size of the file at the last flush or at close
    queue_depth: int  # messages waiting for the writer thread now
    max_queue_depth: int  # largest depth seen after a write()
    flushes: int  # chunk-end-and-flush operations done
    write_errors: int  # failures writing the file, OSError from the disk mostly (writing stops at the first)
    messages_lost: int  # queued but not written: disk failed, or write() raced with close()
    rejected_after_close: int  # write() calls after close(), not queued
    encode_errors: int  # payloads that could not be turned into JSON (not written)
    schema_violations: int  # written payloads missing a key their schema requires
    compression: str  # "zstd", "lz4" or "none"


def _compression() -> CompressionType:
    # mcap imports its compressors optionally; use the best one installed.
    if importlib.util.find_spec("zstandard") is not None:
        return CompressionType.ZSTD
    if importlib.util.find_spec("lz4") is not None:
        return CompressionType.LZ4
    return CompressionType.NONE


def _dist_version(name: str) -> str:
    try:
        return importlib_metadata.version(name)
    except importlib_metadata.PackageNotFoundError:
        return "not installed"


def version_metadata() -> dict[str, str]:
    """The "version" metadata record: package, interpreter and library versions, and the chunk compression."""
    return {
        "uam_contact": companion.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "pymavlink": _dist_version("pymavlink"),
        "mcap": _dist_version("mcap"),
        "compression": _compression().name.lower(),
    }


def config_metadata(yaml_text: str, file_name: str) -> dict[str, str]:
    """The "config" metadata record: the YAML text exactly as loaded and the name of its file."""
    return {"file_name": file_name, "yaml": yaml_text}


def _check_metadata(metadata: Mapping[str, Mapping[str, str]]) -> dict[str, dict[str, str]]:
    records: dict[str, dict[str, str]] = {}
    for name, record in metadata.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"flight-log metadata record name {name!r} must be a non-empty string")
        if name == VERSION_RECORD:
            raise ValueError(f"flight-log metadata record {name!r} is written by FlightLog itself")
        if not isinstance(record, Mapping):
            raise ValueError(f"flight-log metadata record {name!r} must be a mapping of str to str")
        for key, value in record.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise ValueError(f"flight-log metadata {name}.{key!r} = {value!r}: keys and values must be strings")
        records[name] = dict(record)
    records[VERSION_RECORD] = version_metadata()
    return records


def to_jsonable(value: Any) -> Any:
    """`value` as plain JSON data: non-finite floats become None, bytes lists of ints, numpy values Python ones,
    enums their value (as orjson, and `json` for IntEnum and StrEnum, write them), dataclasses dicts of their
    fields.

    Raises TypeError for anything else.
    """
    if value is None or isinstance(value, (str, bool, int)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k if isinstance(k, str) else str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, (bytes, bytearray, memoryview)):
        return list(bytes(value))
    if isinstance(value, (np.ndarray, np.generic)):
        return to_jsonable(value.tolist())
    if isinstance(value, enum.Enum):
        return to_jsonable(value.value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    raise TypeError(f"a {type(value).__name__} cannot be written to the flight log")


# orjson's fast path takes plain data only: dataclasses and subclasses of str, int, dict and list (IntEnum, StrEnum,
# numpy's float64) go to `_not_plain`, which sends the payload to `to_jsonable`'s path (orjson writes non-finite
# floats as null there too, and plain enums by their value, as `to_jsonable` does)
_ORJSON_PLAIN = orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_PASSTHROUGH_SUBCLASS | orjson.OPT_PASSTHROUGH_DATETIME


def _not_plain(value: Any) -> Any:
    raise TypeError(type(value).__name__)


def encode_payload(payload: Mapping[str, Any]) -> bytes:
    """The JSON bytes of `payload` (compact, non-finite floats as null, no NaN or Infinity token): orjson, in C (about
    15x as fast as `json` on the log's records, most of the writer thread's time); a payload that is not plain data
    goes through `to_jsonable` first; integers beyond 64 bits, which orjson refuses, through `json`."""
    try:
        return orjson.dumps(payload, default=_not_plain, option=_ORJSON_PLAIN)
    except TypeError:  # (orjson.JSONEncodeError is a TypeError)
        plain = to_jsonable(payload)
    try:
        return orjson.dumps(plain)
    except TypeError:
        return json.dumps(plain, allow_nan=False, separators=(",", ":")).encode()


def _has_non_finite(value: Any) -> bool:
    if isinstance(value, float):
        return not math.isfinite(value)
    if isinstance(value, (list, tuple)):
        return any(_has_non_finite(v) for v in value)
    return False


def mavlink_payload(msg: Any, raw: bytes, t_mono_s: float) -> dict[str, Any]:
    """The `/mavlink/rx|tx` payload of a pymavlink message `msg` whose exact frame bytes are `raw`.

    `t_mono_s` is the companion's monotonic clock at receive or send, in s.
    """
    fields: dict[str, Any] = {}
    non_finite: list[str] = []
    for key, value in msg.to_dict().items():
        if key == "mavpackettype":
            continue
        if _has_non_finite(value):
            non_finite.append(key)
        fields[key] = to_jsonable(value)
    return {
        "type": msg.get_type(),
        "msg_id": msg.get_msgId(),
        "seq": msg.get_seq(),
        "src_system": msg.get_srcSystem(),
        "src_component": msg.get_srcComponent(),
        "fields": fields,
        "non_finite_fields": non_finite,
        "raw_b64": base64.b64encode(raw).decode("ascii"),
        "t_mono_s": t_mono_s,
    }


def foxglove_time(log_time_ns: int) -> dict[str, int]:
    """A Foxglove `time` object {sec, nsec} from nanoseconds since the Unix epoch."""
    sec, nsec = divmod(log_time_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


WORLD_FRAME = "world"  # z up (east, north, up): the 3D panel's display frame
NED_FRAME = "ned"
# the NED frame's axes in the z-up world frame (x north = world y, y east = world x, z down = world -z): a half
# turn about (1, 1, 0) / sqrt 2
NED_IN_WORLD_Q_XYZW = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)
FORCE_ARROW_M_PER_N = 0.05  # a 10 N force is drawn 0.5 m long


def _q_from_x_to(d: Sequence[float]) -> dict[str, float]:
    """The quaternion {x, y, z, w} turning +x onto the unit direction d (an ArrowPrimitive points along +x)."""
    dx, dy, dz = d
    w = 1.0 + dx  # half-angle form: q = (1 + x.d, x cross d) normalised
    if w < 1e-9:
        return {"x": 0.0, "y": 0.0, "z": 1.0, "w": 0.0}  # d = -x: a half turn about z
    n = math.sqrt(w * w + dz * dz + dy * dy)
    return {"x": 0.0, "y": -dz / n, "z": dy / n, "w": w / n}


def _q_from_z_to(d: Sequence[float]) -> dict[str, float]:
    """The quaternion {x, y, z, w} turning +z onto the unit direction d (a cube's thin side along the normal)."""
    dx, dy, dz = d
    w = 1.0 + dz
    if w < 1e-9:
        return {"x": 1.0, "y": 0.0, "z": 0.0, "w": 0.0}
    n = math.sqrt(w * w + dy * dy + dx * dx)
    return {"x": -dy / n, "y": dx / n, "z": 0.0, "w": w / n}


def _vec(v: Sequence[float]) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _arrow(tail: Sequence[float], direction: Sequence[float], length_m: float, rgba: Sequence[float]) -> dict[str, Any]:
    return {
        "pose": {"position": _vec(tail), "orientation": _q_from_x_to(direction)},
        "shaft_length": max(0.0, 0.8 * length_m),
        "shaft_diameter": 0.02,
        "head_length": max(0.0, 0.2 * length_m),
        "head_diameter": 0.05,
        "color": dict(zip("rgba", (float(c) for c in rgba), strict=True)),
    }


def scene_update_payload(
    log_time_ns: int,
    *,
    target_point_ned_m: Sequence[float],
    normal_ned: Sequence[float],
    tip_ned_m: Sequence[float] | None,
    arm_root_ned_m: Sequence[float] | None,
    force_cmd_n: float | None,
    force_measured_n: float | None,
) -> dict[str, Any]:
    """A `foxglove.SceneUpdate` in the NED frame: the target plane (a 2 m square slab through the point, normal
    `normal_ned`, outward unit), the arm (root to tip) and the commanded (blue) and measured (orange) normal force
    as arrows pushing into the surface at the tip, FORCE_ARROW_M_PER_N long per N."""
    stamp = foxglove_time(log_time_ns)
    n = tuple(float(v) for v in normal_ned)
    into = (-n[0], -n[1], -n[2])
    entities: list[dict[str, Any]] = [
        {
            "timestamp": stamp,
            "frame_id": NED_FRAME,
            "id": "target",
            "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False,
            "cubes": [
                {
                    "pose": {"position": _vec(target_point_ned_m), "orientation": _q_from_z_to(n)},
                    "size": {"x": 2.0, "y": 2.0, "z": 0.01},
                    "color": {"r": 0.6, "g": 0.6, "b": 0.65, "a": 0.6},
                }
            ],
        }
    ]
    arrows = []
    if tip_ned_m is not None and arm_root_ned_m is not None:
        arm = [float(t) - float(r) for t, r in zip(tip_ned_m, arm_root_ned_m, strict=True)]
        length = math.sqrt(sum(a * a for a in arm))
        if length > 1e-6:
            arrows.append(_arrow(arm_root_ned_m, [a / length for a in arm], length, (0.2, 0.2, 0.2, 1.0)))
    if tip_ned_m is not None:
        for force, rgba in ((force_cmd_n, (0.1, 0.4, 0.9, 0.9)), (force_measured_n, (1.0, 0.55, 0.0, 0.9))):
            if force is not None and math.isfinite(force) and force > 0.0:
                length = force * FORCE_ARROW_M_PER_N  # the head ends at the tip, pushing into the surface
                tail = [float(t) - length * d for t, d in zip(tip_ned_m, into, strict=True)]
                arrows.append(_arrow(tail, into, length, rgba))
    entities.append(
        {
            "timestamp": stamp,
            "frame_id": NED_FRAME,
            "id": "arm_and_force",
            "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False,
            "arrows": arrows,
        }
    )
    return {"deletions": [], "entities": entities}


@dataclasses.dataclass(frozen=True, slots=True)
class _PendingMavlink:
    # Decoding a message to a dict is deferred to the writer thread to keep the caller's cost to a queue put.
    msg: Any
    raw: bytes
    t_mono_s: float

    def to_payload(self) -> dict[str, Any]:
        return mavlink_payload(self.msg, self.raw, self.t_mono_s)


class VehicleClock:
    """Log times on the vehicle's clock: a sample stamped `t_vehicle_s` is logged at the wall time of the first
    stamped sample plus the vehicle time since it, so a lockstep rehearsal's 54 s of flight span 54 s in Foxglove
    (its wall time may be 23 s). A record without a vehicle time is logged at the latest vehicle time seen (wall
    time before the first one). Log times never go back: a vehicle clock that restarts (an autopilot reboot) is
    re-anchored at the last log time. Thread-safe (logging handlers may write from any thread)."""

    __slots__ = ("_anchor_ns", "_anchor_vehicle_s", "_last_ns", "_last_vehicle_s", "_lock")

    def __init__(self) -> None:
        self._anchor_ns: int | None = None
        self._anchor_vehicle_s = 0.0
        self._last_ns = 0
        self._last_vehicle_s = 0.0
        self._lock = threading.Lock()

    def log_time_ns(self, t_vehicle_s: float | None, wall_ns: int) -> int:
        """The log time of a record written at `wall_ns` (ns since the Unix epoch) carrying `t_vehicle_s`."""
        finite = isinstance(t_vehicle_s, (int, float)) and math.isfinite(t_vehicle_s)
        with self._lock:
            if self._anchor_ns is None:
                if not finite:
                    self._last_ns = max(self._last_ns, wall_ns)
                    return self._last_ns
                self._anchor_ns, self._anchor_vehicle_s = max(wall_ns, self._last_ns), float(t_vehicle_s)  # type: ignore
                self._last_vehicle_s = self._anchor_vehicle_s
            elif not finite:
                return self._last_ns
            elif t_vehicle_s < self._last_vehicle_s - 1.0:  # type: ignore[operator]
                self._anchor_ns, self._anchor_vehicle_s = self._last_ns, float(t_vehicle_s)  # type: ignore[arg-type]
            self._last_vehicle_s = float(t_vehicle_s)  # type: ignore[arg-type]
            t_ns = self._anchor_ns + round((self._last_vehicle_s - self._anchor_vehicle_s) * 1e9)
            self._last_ns = max(self._last_ns, t_ns)
            return self._last_ns


_STOP = object()
# The writer thread drains the queue, then sleeps this long before it waits on the queue again, so a producer
# queues a batch rather than waking the thread (and taking the GIL back from it) once per message: at ~1000
# messages a second that ping-pong cost the control loop about a sixth of its process's time (`uam rehearse
# --in-process` under py-spy). It delays a write to disk by at most this; the flush interval bounds the loss.
_DRAIN_PERIOD_S = 0.02
_QueueItem = tuple[str, int, int, Any]  # topic, log time, publish time (wall clock), payload


def _open_for_write(path: Path) -> IO[bytes]:
    # Exclusive creation: a flight log is evidence and is never overwritten.
    return open(path, "xb")  # closed by the writer thread


def _end_chunk_and_flush(writer: Writer) -> None:
    """End the open chunk (if it holds messages), write it with its message indexes and flush the stream to the OS.

    The public `Writer.flush()` of the installed mcap (1.6.0) does exactly this; `FlightLog.__init__` checks that
    it exists, so an older mcap fails at open rather than silently never ending chunks. There is no fsync.
    """
    writer.flush()


class FlightLog:
    """The MCAP flight log; a context manager (sync and async) that finishes the file on exit.

    `path` must not exist yet (FlightLogError otherwise, or when it cannot be created). `metadata` holds extra
    metadata records, typically {"config": config_metadata(yaml_text, file_name)}; the "version" record is added
    here. `opener` opens the file for binary writing (tests inject slow or failing files).
    """

    def __init__(
        self,
        path: Path,
        metadata: Mapping[str, Mapping[str, str]],
        flush_interval_s: float = _DEFAULTS.flush_interval_s,
        *,
        chunk_size_kib: float = _DEFAULTS.chunk_size_kib,
        opener: Callable[[Path], IO[bytes]] = _open_for_write,
    ) -> None:
        self._params = LogParams(flush_interval_s=flush_interval_s, chunk_size_kib=chunk_size_kib)
        if not callable(getattr(Writer, "flush", None)):
            raise RuntimeError(
                "the installed mcap library's Writer has no flush(); the flight log needs one (1.6.0 has)"
            )
        self._path = Path(path)
        self._metadata = _check_metadata(metadata)
        self._compression = _compression()
        try:
            self._stream = opener(self._path)
        except OSError as exc:
            raise FlightLogError(f"cannot create the flight log {self._path}: {exc.strerror or exc}") from exc
        self._queue: queue.SimpleQueue[_QueueItem | object] = queue.SimpleQueue()
        self._closed = False
        self._close_lock = threading.Lock()
        self._warned: set[str] = set()
        # Counters: the caller's thread owns the first three, the writer thread the rest.
        self._queued = 0
        self._max_depth = 0
        self._rejected = 0
        self._written = 0
        self._payload_bytes = 0
        self._file_bytes = 0
        self._flushes = 0
        self._write_errors = 0
        self._lost = 0
        self._encode_errors = 0
        self._schema_violations = 0
        self._disk_failed = False
        self._writer: Writer | None = None
        self._channel_ids: dict[str, int] = {}
        self._sequences: dict[str, int] = dict.fromkeys(TOPICS, 0)
        self._clock = VehicleClock()
        self._world_sent = False
        self._thread = threading.Thread(target=self._run, name=f"flight-log {self._path.name}", daemon=True)
        self._thread.start()

    @property
    def path(self) -> Path:
        return self._path

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def stats(self) -> LogStats:
        return LogStats(
            messages_queued=self._queued,
            messages_written=self._written,
            payload_bytes=self._payload_bytes,
            file_bytes=self._file_bytes,
            queue_depth=self._queue.qsize(),
            max_queue_depth=self._max_depth,
            flushes=self._flushes,
            write_errors=self._write_errors,
            messages_lost=self._lost,
            rejected_after_close=self._rejected,
            encode_errors=self._encode_errors,
            schema_violations=self._schema_violations,
            compression=self._compression.name.lower(),
        )

    # --- caller's side: cheap, never blocks, never touches the disk -------------------------------------------

    def write(self, topic: str, payload: Mapping[str, Any], log_time_ns: int | None = None) -> None:
        """Queue `payload` for `topic` (one of `topics.TOPICS`); `log_time_ns` defaults to the vehicle clock
        (`VehicleClock`, from the payload's `t_vehicle_s`); the publish time is the wall clock now.

        Raises ValueError for an unknown topic or a negative time, TypeError for a payload that is not a mapping.
        """
        if topic not in TOPICS:
            raise ValueError(f"unknown flight-log topic {topic!r}; known topics: {', '.join(TOPICS)}")
        if not isinstance(payload, Mapping):
            raise TypeError(f"flight-log payload for {topic} must be a mapping, got {type(payload).__name__}")
        self._enqueue(topic, payload, *self._times(log_time_ns, payload.get("t_vehicle_s")))

    def event(
        self,
        level: LogLevel | int,
        name: str,
        message: str,
        log_time_ns: int | None = None,
        *,
        file: str = "",
        line: int = 0,
    ) -> None:
        """Queue a `foxglove.Log` record on `/events`; `level` 1 DEBUG ... 5 FATAL, `name` the emitting part."""
        t_ns, wall_ns = self._times(log_time_ns, None)
        payload = {
            "timestamp": foxglove_time(t_ns),
            "level": int(LogLevel(level)),
            "message": message,
            "name": name,
            "file": file,
            "line": line,
        }
        self._enqueue(EVENTS, payload, t_ns, wall_ns)

    def frame_transform(
        self,
        translation_m: Sequence[float],
        q_wxyz: Sequence[float],
        log_time_ns: int | None = None,
        *,
        parent_frame_id: str = "ned",
        child_frame_id: str = "base_link",
        t_vehicle_s: float | None = None,
    ) -> None:
        """Queue a `foxglove.FrameTransform` on `/tf`: the pose of `child_frame_id` in `parent_frame_id`.

        `translation_m` is the child origin in the parent frame (NED position of the vehicle, m); `q_wxyz` rotates
        child axes into parent axes (the body FRD -> NED attitude quaternion of MAVLink's ATTITUDE_QUATERNION).
        `t_vehicle_s` places it on the vehicle clock (default: the latest vehicle time written).
        """
        t_ns, wall_ns = self._times(log_time_ns, t_vehicle_s)
        if not self._world_sent:  # the z-up display frame, once: Foxglove keeps a transform until replaced
            self._world_sent = True
            qx, qy, qz, qw = NED_IN_WORLD_Q_XYZW
            world = {
                "timestamp": foxglove_time(t_ns),
                "parent_frame_id": WORLD_FRAME,
                "child_frame_id": NED_FRAME,
                "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
                "rotation": {"x": qx, "y": qy, "z": qz, "w": qw},
            }
            self._enqueue(TF, world, t_ns, wall_ns)
        x, y, z = (float(v) for v in translation_m)
        w, qx, qy, qz = (float(v) for v in q_wxyz)
        payload = {
            "timestamp": foxglove_time(t_ns),
            "parent_frame_id": parent_frame_id,
            "child_frame_id": child_frame_id,
            "translation": {"x": x, "y": y, "z": z},
            "rotation": {"x": qx, "y": qy, "z": qz, "w": w},
        }
        self._enqueue(TF, payload, t_ns, wall_ns)

    def scene(
        self,
        t_vehicle_s: float | None,
        *,
        target_point_ned_m: Sequence[float],
        normal_ned: Sequence[float],
        tip_ned_m: Sequence[float] | None = None,
        arm_root_ned_m: Sequence[float] | None = None,
        force_cmd_n: float | None = None,
        force_measured_n: float | None = None,
    ) -> None:
        """Queue a `foxglove.SceneUpdate` on `/scene` (see `scene_update_payload`) at vehicle time `t_vehicle_s`."""
        t_ns, wall_ns = self._times(None, t_vehicle_s)
        payload = scene_update_payload(
            t_ns,
            target_point_ned_m=target_point_ned_m,
            normal_ned=normal_ned,
            tip_ned_m=tip_ned_m,
            arm_root_ned_m=arm_root_ned_m,
            force_cmd_n=force_cmd_n,
            force_measured_n=force_measured_n,
        )
        self._enqueue(SCENE, payload, t_ns, wall_ns)

    def mavlink(
        self,
        direction: Literal["rx", "tx"],
        msg: Any,
        raw: bytes,
        t_mono_s: float,
        log_time_ns: int | None = None,
    ) -> None:
        """Queue a pymavlink message received ("rx") or sent ("tx") with its exact frame bytes `raw`.

        The message is decoded to a dict on the writer thread; it must not be modified afterwards.
        """
        if direction == "rx":
            topic = MAVLINK_RX
        elif direction == "tx":
            topic = MAVLINK_TX
        else:
            raise ValueError(f"MAVLink log direction must be 'rx' or 'tx', got {direction!r}")
        self._enqueue(topic, _PendingMavlink(msg, bytes(raw), t_mono_s), *self._times(log_time_ns, None))

    def _times(self, log_time_ns: int | None, t_vehicle_s: Any) -> tuple[int, int]:
        """(log time, publish time): an explicit `log_time_ns` is both; else the vehicle clock and the wall clock."""
        if log_time_ns is not None:
            return log_time_ns, log_time_ns
        wall_ns = time.time_ns()
        return self._clock.log_time_ns(t_vehicle_s, wall_ns), wall_ns

    def _enqueue(self, topic: str, payload: Any, t_ns: int, publish_ns: int) -> None:
        # Checked here, not on the writer thread: a bad time there would be a write failure and end the log.
        if not isinstance(t_ns, int) or isinstance(t_ns, bool):
            raise TypeError(f"flight-log time must be an int of ns since the epoch, got {t_ns!r}")
        if not 0 <= t_ns < 2**64:
            raise ValueError(f"flight-log time must be >= 0 ns since the epoch (and fit 64 bits), got {t_ns}")
        if self._closed:
            self._rejected += 1
            self._warn_once("closed", "flight log %s is closed; %s message not written", self._path, topic)
            return
        self._queue.put((topic, t_ns, publish_ns, payload))
        self._queued += 1
        depth = self._queue.qsize()
        if depth > self._max_depth:
            self._max_depth = depth

    # --- lifecycle ---------------------------------------------------------------------------------------------

    def close(self) -> None:
        """Write everything queued, finish the file (summary, footer) and close it. Idempotent; blocks."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
            self._queue.put(_STOP)
        self._thread.join()
        # A write() racing with close() may have queued behind the stop mark: count it, do not hide it.
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP:
                self._lost += 1

    async def aclose(self) -> None:
        """`close()` on a worker thread, so that the event loop does not wait on the disk."""
        await asyncio.to_thread(self.close)

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    async def __aenter__(self) -> FlightLog:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    # --- writer thread -----------------------------------------------------------------------------------------

    def _warn_once(self, key: str, fmt: str, *args: Any, level: int = logging.WARNING) -> None:
        if key in self._warned:
            return
        self._warned.add(key)  # before logging: a FlightLogHandler may route the record back into this log
        _log.log(level, fmt, *args)

    def _fail_disk(self, exc: Exception) -> None:
        self._write_errors += 1
        self._disk_failed = True
        self._warn_once(
            "disk",
            "flight log %s: writing failed (%s); the log stops here, the flight continues",
            self._path,
            exc,
            level=logging.ERROR,
        )

    def _run(self) -> None:
        interval_s = self._params.flush_interval_s
        self._start_file()
        next_flush_s = time.monotonic() + interval_s
        get, get_nowait, now = self._queue.get, self._queue.get_nowait, time.monotonic
        while True:
            try:
                item = get(timeout=max(0.0, next_flush_s - now()))
            except queue.Empty:
                item = None
            # everything queued by now, in order, until the stop mark or the flush is due (a backlog must not
            # hold the flush off)
            while item is not None and item is not _STOP:
                self._write_item(item)  # type: ignore[arg-type]
                if now() >= next_flush_s:
                    item = None
                    break
                try:
                    item = get_nowait()
                except queue.Empty:
                    item = None
                    break
            if item is _STOP:
                break
            if now() >= next_flush_s:
                started_s = now()
                self._flush()
                # Counted from the start of the flush, so a killed process loses at most the interval (counted from
                # its end, the period was the interval plus the flush: a SIGKILL 1.0 s into the hold on a loaded
                # host found no hold record on disk). But a flush that outlasts the interval (a disk slower than
                # it) waits a whole interval more: flushing again at once would end a chunk per message and
                # collapse the throughput (seen with a 50 ms-per-write file).
                next_flush_s = started_s + interval_s
                if next_flush_s <= now():
                    next_flush_s = now() + interval_s
            elif self._queue.empty():
                time.sleep(min(_DRAIN_PERIOD_S, max(0.0, next_flush_s - now())))
        self._finish()

    def _start_file(self) -> None:
        try:
            writer = Writer(
                self._stream,
                chunk_size=int(self._params.chunk_size_kib * 1024),
                compression=self._compression,
            )
            writer.start(profile="", library=f"uam-contact/{companion.__version__} {LIBRARY_IDENTIFIER}")
            for name, record in self._metadata.items():
                writer.add_metadata(name, record)
            schema_ids: dict[str, int] = {}
            for topic in TOPICS.values():
                if topic.schema_name not in schema_ids:
                    schema_ids[topic.schema_name] = writer.register_schema(
                        topic.schema_name, SCHEMA_ENCODING, topic.schema_json
                    )
                self._channel_ids[topic.name] = writer.register_channel(
                    topic.name, MESSAGE_ENCODING, schema_ids[topic.schema_name], {}
                )
            # Header and metadata reach the OS at once: even a log killed in its first second names its config.
            self._stream.flush()
            self._file_bytes = self._stream.tell()
        except Exception as exc:  # OSError from the disk, or anything else: the log stops, the flight does not
            self._fail_disk(exc)
            return
        self._writer = writer

    def _write_item(self, item: _QueueItem) -> None:
        topic, log_time_ns, publish_time_ns, payload = item
        if self._disk_failed or self._writer is None:
            self._lost += 1
            return
        try:
            if isinstance(payload, _PendingMavlink):
                payload = payload.to_payload()
            data = encode_payload(payload)
        except Exception as exc:  # a bad payload must not end the log thread
            self._encode_errors += 1
            self._warn_once(f"encode {topic}", "flight log: a %s payload was not written: %r", topic, exc)
            return
        missing = [key for key in TOPICS[topic].required if key not in payload]
        if missing:
            self._schema_violations += 1
            self._warn_once(f"schema {topic}", "flight log: %s payload lacks required key(s) %s", topic, missing)
        sequence = self._sequences[topic]
        self._sequences[topic] = (sequence + 1) % 2**32
        try:
            self._writer.add_message(
                self._channel_ids[topic],
                log_time=log_time_ns,
                data=data,
                publish_time=publish_time_ns,
                sequence=sequence,
            )
        except Exception as exc:  # OSError from the disk (a chunk may end here), or a compressor failure
            self._fail_disk(exc)
            self._lost += 1
            return
        self._written += 1
        self._payload_bytes += len(data)

    def _flush(self) -> None:
        if self._disk_failed or self._writer is None:
            return
        try:
            _end_chunk_and_flush(self._writer)
            self._file_bytes = self._stream.tell()
        except Exception as exc:  # as in _write_item
            self._fail_disk(exc)
            return
        self._flushes += 1

    def _finish(self) -> None:
        if not self._disk_failed and self._writer is not None:
            try:
                self._writer.finish()
                self._stream.flush()
                self._file_bytes = self._stream.tell()
            except Exception as exc:  # as in _write_item
                self._fail_disk(exc)
        try:
            self._stream.close()
        except OSError as exc:  # the buffer of a failed disk cannot be flushed either
            if not self._disk_failed:
                self._fail_disk(exc)


_LOGGING_TO_FOXGLOVE = (
    (logging.CRITICAL, LogLevel.FATAL),
    (logging.ERROR, LogLevel.ERROR),
    (logging.WARNING, LogLevel.WARNING),
    (logging.INFO, LogLevel.INFO),
)


def foxglove_level(levelno: int) -> LogLevel:
    """The foxglove.LogLevel of a `logging` level number (below INFO is DEBUG)."""
    for threshold, level in _LOGGING_TO_FOXGLOVE:
        if levelno >= threshold:
            return level
    return LogLevel.DEBUG


class FlightLogHandler(logging.Handler):
    """A `logging` handler that copies records into the flight log's `/events` topic (never blocks)."""

    def __init__(self, flight_log: FlightLog, level: int = logging.INFO) -> None:
        super().__init__(level)
        self._flight_log = flight_log

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self._flight_log.event(
                foxglove_level(record.levelno),
                record.name,
                self.format(record),  # at the vehicle clock's now (VehicleClock), beside the samples it is about
                file=record.pathname,
                line=record.lineno,
            )
        except Exception:
            self.handleError(record)


__all__ = [
    "CONFIG_RECORD",
    "VERSION_RECORD",
    "FlightLog",
    "FlightLogError",
    "FlightLogHandler",
    "LogParams",
    "LogStats",
    "VehicleClock",
    "config_metadata",
    "encode_payload",
    "foxglove_level",
    "foxglove_time",
    "mavlink_payload",
    "scene_update_payload",
    "to_jsonable",
    "version_metadata",
]

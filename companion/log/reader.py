"""Reading a flight log back, including one whose writer was killed.

A finished MCAP file ends with a summary, a footer and the closing magic; a log whose process was killed has none
of these and may end inside a chunk. The reader walks the top-level record framing (opcode, length) and stops at
the first record that is incomplete or damaged (a chunk whose CRC, size or compression fails). So a killed log
yields everything up to its last complete chunk and stops cleanly, and `truncated` says so.
"""

from __future__ import annotations

import json
import logging
import struct
import zlib
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from mcap.opcode import Opcode

from companion.log.topics import MESSAGE_ENCODING

_log = logging.getLogger(__name__)

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length of the record body


@dataclass(frozen=True, slots=True)
class LogRecord:
    """One message of the flight log."""

    topic: str
    log_time_ns: int  # nanoseconds since the Unix epoch (the writer's default clock)
    payload: dict[str, Any]  # the decoded JSON object
    sequence: int  # per-topic counter assigned by the writer, from 0
    schema_name: str  # e.g. "uam.MavlinkMessage", "foxglove.Log"
    publish_time_ns: int = 0  # wall clock when the message was written (ns since the Unix epoch)


class RawMessage(NamedTuple):
    """One message of the flight log, its JSON not decoded (for readers that decode only what they need)."""

    topic: str
    log_time_ns: int  # on the vehicle's clock anchored at wall time (companion.log.writer), ns
    publish_time_ns: int  # wall clock when it was written, ns
    sequence: int  # per-topic counter assigned by the writer, from 0
    data: bytes  # the JSON text


class LogReadReport(NamedTuple):
    """All records of a log and whether the file stopped before a complete end (killed writer, damaged tail)."""

    records: list[LogRecord]
    truncated: bool


def _check_log(path: Path | str) -> Path:
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"flight log not found: {p}")
    if not p.is_file():
        raise ValueError(f"flight log {p} is not a regular file")
    with open(p, "rb") as f:
        if f.read(len(_MAGIC)) != _MAGIC:
            raise ValueError(f"{p} is not an MCAP file (it does not start with the MCAP magic)")
    return p


_CHUNK_HEAD = struct.Struct("<QQQI")  # message start and end time, uncompressed size, uncompressed CRC
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_WANTED_TOP = frozenset({Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK, Opcode.METADATA, Opcode.FOOTER})


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + n
    return buf[pos + 4 : end].decode(), end


def _string_map(buf: bytes, pos: int) -> dict[str, str]:
    (size,) = _U32.unpack_from(buf, pos)
    pos, end = pos + 4, pos + 4 + size
    out: dict[str, str] = {}
    while pos < end:
        key, pos = _string(buf, pos)
        out[key], pos = _string(buf, pos)
    return out


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _chunk_records(body: bytes) -> bytes:
    """The records of a Chunk record's body, decompressed and CRC-checked (ValueError when damaged)."""
    _, _, size, crc = _CHUNK_HEAD.unpack_from(body, 0)
    compression, pos = _string(body, _CHUNK_HEAD.size)
    (n,) = _U64.unpack_from(body, pos)
    data = _decompress(compression, body[pos + 8 : pos + 8 + n], size)
    if len(data) != size or (crc != 0 and zlib.crc32(data) != crc):
        raise ValueError("chunk CRC or size mismatch")
    return data


class _FastScan:
    """The records of one log file in file order, as (opcode, buffer, start, end) with the record's body at
    buffer[start:end], walked with `struct` alone (mcap's own StreamReader builds an object per record and reads
    the message indexes: 3-5 times slower), chunks decompressed and CRC-checked, only the records a reader of
    messages needs; `truncated` is known once iteration has ended. Tests compare it with mcap's reader."""

    def __init__(self, path: Path | str, chunks: bool = True) -> None:
        self.path = _check_log(path)
        self._chunks = chunks  # False: chunks (messages only, here) are skipped, not decompressed
        self.truncated: bool | None = None
        self._size = 0
        self._pos = 0

    @property
    def fraction_read(self) -> float:
        return 0.0 if self._size == 0 else min(1.0, self._pos / self._size)

    def records(self) -> Iterator[tuple[int, bytes, int, int]]:
        head = _RECORD_HEADER
        with open(self.path, "rb") as f:
            self._size = size = f.seek(0, 2)
            pos = len(_MAGIC)
            f.seek(pos)
            truncated = True
            while pos + head.size <= size:
                opcode, length = head.unpack(f.read(head.size))
                end = pos + head.size + length
                if opcode == 0 or end > size:
                    break  # a zero-filled or damaged tail, or the record being written when the process died
                if opcode == Opcode.FOOTER:
                    f.seek(end)
                    truncated = f.read(len(_MAGIC)) != _MAGIC
                    break
                if opcode not in _WANTED_TOP or (opcode == Opcode.CHUNK and not self._chunks):
                    f.seek(end)
                    pos = self._pos = end
                    continue
                body = f.read(length)
                pos = self._pos = end
                if opcode != Opcode.CHUNK:
                    yield opcode, body, 0, length
                    continue
                try:
                    data = _chunk_records(body)
                except Exception as exc:  # struct, zstd, lz4 or CRC: keep what precedes the damaged chunk
                    _log.warning("flight log %s: stopped reading at a damaged record: %s", self.path, exc)
                    break
                i, n = 0, len(data)
                while i + head.size <= n:
                    op, ln = head.unpack_from(data, i)
                    start = i + head.size
                    i = start + ln
                    yield op, data, start, i
            self.truncated = truncated


class RawMessageIterator(Iterator[RawMessage]):
    """Iterator over the messages of a flight log, JSON undecoded; `truncated` is None until it is exhausted."""

    def __init__(self, path: Path | str, topics: Collection[str] | None) -> None:
        self._scan = _FastScan(path)
        self._topics = None if topics is None else frozenset(topics)
        self.schema_names: dict[str, str] = {}  # topic -> schema name, as channels are met
        self.metadata: dict[str, dict[str, str]] = {}  # metadata records by name, as they are met
        self._messages = self._generate()

    @property
    def truncated(self) -> bool | None:
        return self._scan.truncated

    @property
    def fraction_read(self) -> float:
        """How far into the file the iterator is, 0 .. 1."""
        return self._scan.fraction_read

    def __iter__(self) -> RawMessageIterator:
        return self

    def __next__(self) -> RawMessage:
        return next(self._messages)

    def _generate(self) -> Iterator[RawMessage]:
        schemas: dict[int, str] = {}
        wanted: dict[int, str] = {}  # channel id -> topic, for the channels to yield
        declared: set[int] = set()
        unpack_message = _MESSAGE_HEAD.unpack_from
        data_offset = _MESSAGE_HEAD.size
        for opcode, buf, start, end in self._scan.records():
            if opcode == Opcode.MESSAGE:
                channel_id, sequence, log_time, publish_time = unpack_message(buf, start)
                topic = wanted.get(channel_id)
                if topic is not None:
                    yield RawMessage(topic, log_time, publish_time, sequence, buf[start + data_offset : end])
                elif channel_id not in declared:
                    raise ValueError(f"flight log {self._scan.path}: message on undeclared channel {channel_id}")
            elif opcode == Opcode.CHANNEL:
                channel_id, schema_id = _U16.unpack_from(buf, start)[0], _U16.unpack_from(buf, start + 2)[0]
                topic, pos = _string(buf, start + 4)
                encoding, _ = _string(buf, pos)
                declared.add(channel_id)
                self.schema_names[topic] = schemas.get(schema_id, "")
                if self._topics is not None and topic not in self._topics:
                    continue
                if encoding != MESSAGE_ENCODING:
                    raise ValueError(
                        f"flight log {self._scan.path}: topic {topic} has encoding {encoding!r}, "
                        f"not {MESSAGE_ENCODING!r}"
                    )
                wanted[channel_id] = topic
            elif opcode == Opcode.SCHEMA:
                (schema_id,) = _U16.unpack_from(buf, start)
                schemas[schema_id], _ = _string(buf, start + 2)
            elif opcode == Opcode.METADATA:
                name, pos = _string(buf, start)
                self.metadata[name] = _string_map(buf, pos)


class LogIterator(Iterator[LogRecord]):
    """Iterator over the records of a flight log; `truncated` is None until it is exhausted, then a bool."""

    def __init__(
        self, path: Path | str, topics: Collection[str] | None, keep: Callable[[str, bytes], bool] | None = None
    ) -> None:
        self._raw = RawMessageIterator(path, topics)
        self._sequences: dict[str, int] = {}
        self._keep = keep
        self._records = self._generate()

    @property
    def truncated(self) -> bool | None:
        return self._raw.truncated

    def __iter__(self) -> LogIterator:
        return self

    def __next__(self) -> LogRecord:
        return next(self._records)

    def _generate(self) -> Iterator[LogRecord]:
        keep = self._keep
        for m in self._raw:
            if keep is not None and not keep(m.topic, m.data):
                continue
            try:
                payload = json.loads(m.data)
            except ValueError as exc:
                raise ValueError(f"flight log {self._raw._scan.path}: bad JSON on {m.topic}: {exc}") from exc
            yield LogRecord(
                topic=m.topic,
                log_time_ns=m.log_time_ns,
                payload=payload,
                sequence=m.sequence,
                schema_name=self._raw.schema_names[m.topic],
                publish_time_ns=m.publish_time_ns,
            )


def read_log(path: Path | str, topics: Collection[str] | None = None) -> LogIterator:
    """The messages of the flight log at `path` in file order (write order), optionally only `topics`.

    Works on a log whose writer was killed: it yields everything up to the last complete chunk, then stops; the
    returned iterator's `truncated` is then True. Raises FileNotFoundError for a missing file and ValueError for a
    file that is not MCAP, both at once (not at the first `next()`).
    """
    return LogIterator(path, topics)


def read_raw(path: Path | str, topics: Collection[str] | None = None) -> RawMessageIterator:
    """The messages of the flight log at `path` with their JSON undecoded (see `read_log`); its `fraction_read`
    tells how far into the file it is, `schema_names` the schema of each topic met so far."""
    return RawMessageIterator(path, topics)


def read_log_report(
    path: Path | str, topics: Collection[str] | None = None, keep: Callable[[str, bytes], bool] | None = None
) -> LogReadReport:
    """All messages of the flight log at `path` and whether the file was truncated (see `read_log`). `keep(topic,
    the record's JSON bytes)`, when given, picks the records worth decoding; the others are skipped undecoded (a
    reader that wants a few message types of the MAVLink topics: their JSON is most of the log)."""
    it = LogIterator(path, topics, keep)
    records = list(it)
    return LogReadReport(records, bool(it.truncated))


def read_metadata(path: Path | str) -> dict[str, dict[str, str]]:
    """The metadata records of the flight log at `path` by name (e.g. "config", "version")."""
    out: dict[str, dict[str, str]] = {}
    for opcode, buf, start, _ in _FastScan(path, chunks=False).records():
        if opcode == Opcode.METADATA:
            name, pos = _string(buf, start)
            out[name] = _string_map(buf, pos)
    return out


__all__ = [
    "LogIterator",
    "LogReadReport",
    "LogRecord",
    "RawMessage",
    "RawMessageIterator",
    "read_log",
    "read_log_report",
    "read_metadata",
    "read_raw",
]

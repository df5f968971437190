"""Reading a flight log back, including one whose writer was killed.

A finished MCAP file ends with a summary, a footer and the closing magic; a log whose process was killed has none
of these and may end inside a chunk. The reader first walks the top-level record framing (opcode, length) to find
the prefix of complete records, then decodes that prefix with mcap's own `StreamReader` (chunk CRCs checked). So a
killed log yields everything up to its last complete chunk and stops cleanly, and `truncated` says so.
"""

from __future__ import annotations

import json
import logging
import struct
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, NamedTuple

from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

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


def _complete_prefix(f: IO[bytes]) -> tuple[int, bool]:
    """Length in bytes of the file's prefix made of complete records, and whether it ends with footer and magic."""
    size = f.seek(0, 2)
    pos = len(_MAGIC)
    while pos + _RECORD_HEADER.size <= size:
        f.seek(pos)
        opcode, length = _RECORD_HEADER.unpack(f.read(_RECORD_HEADER.size))
        if opcode == 0:
            break  # no record has opcode 0: a zero-filled or damaged tail
        end = pos + _RECORD_HEADER.size + length
        if end > size:
            break  # the record being written when the process died
        if opcode == Opcode.FOOTER:
            f.seek(end)
            if f.read(len(_MAGIC)) == _MAGIC:
                return end + len(_MAGIC), True
            return end, False
        pos = end
    return pos, False


class _Bounded:
    """A read-only view of the first `limit` bytes of a file (what StreamReader sees as the whole file)."""

    def __init__(self, f: IO[bytes], limit: int) -> None:
        self._f = f
        self._remaining = limit
        f.seek(0)

    def read(self, n: int = -1) -> bytes:
        if n < 0 or n > self._remaining:
            n = self._remaining
        data = self._f.read(n)
        self._remaining -= len(data)
        return data


class _Scan:
    """The records of one log file, in file order; `truncated` is known once iteration has ended."""

    def __init__(self, path: Path | str, emit_chunks: bool) -> None:
        self.path = _check_log(path)
        self._emit_chunks = emit_chunks
        self.truncated: bool | None = None

    def records(self) -> Iterator[Any]:
        with open(self.path, "rb") as f:
            limit, complete = _complete_prefix(f)
            reader = StreamReader(
                _Bounded(f, limit),  # type: ignore[arg-type]
                emit_chunks=self._emit_chunks,
                validate_crcs=True,
                record_size_limit=None,  # the framing walk already bounded every record by the file size
            )
            stream = reader.records
            truncated = not complete
            while True:
                try:
                    record = next(stream)
                except StopIteration:
                    break
                except EndOfFile:
                    break  # end of the complete prefix of a log without footer
                except Exception as exc:  # a damaged chunk fails in struct, zstd, lz4 or utf-8; keep what precedes it
                    _log.warning("flight log %s: stopped reading at a damaged record: %s", self.path, exc)
                    truncated = True
                    break
                yield record
            self.truncated = truncated


class LogIterator(Iterator[LogRecord]):
    """Iterator over the records of a flight log; `truncated` is None until it is exhausted, then a bool."""

    def __init__(self, path: Path | str, topics: Collection[str] | None) -> None:
        self._scan = _Scan(path, emit_chunks=False)
        self._topics = None if topics is None else frozenset(topics)
        self._records = self._generate()

    @property
    def truncated(self) -> bool | None:
        return self._scan.truncated

    def __iter__(self) -> LogIterator:
        return self

    def __next__(self) -> LogRecord:
        return next(self._records)

    def _generate(self) -> Iterator[LogRecord]:
        schemas: dict[int, str] = {}
        channels: dict[int, Channel] = {}
        for record in self._scan.records():
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                if record.channel_id not in channels:
                    raise ValueError(f"flight log {self._scan.path}: message on undeclared channel {record.channel_id}")
                channel = channels[record.channel_id]
                if self._topics is not None and channel.topic not in self._topics:
                    continue
                if channel.message_encoding != MESSAGE_ENCODING:
                    raise ValueError(
                        f"flight log {self._scan.path}: topic {channel.topic} has encoding "
                        f"{channel.message_encoding!r}, not {MESSAGE_ENCODING!r}"
                    )
                try:
                    payload = json.loads(record.data)
                except ValueError as exc:
                    raise ValueError(f"flight log {self._scan.path}: bad JSON on {channel.topic}: {exc}") from exc
                yield LogRecord(
                    topic=channel.topic,
                    log_time_ns=record.log_time,
                    payload=payload,
                    sequence=record.sequence,
                    schema_name=schemas[channel.schema_id] if channel.schema_id in schemas else "",
                )


def read_log(path: Path | str, topics: Collection[str] | None = None) -> LogIterator:
    """The messages of the flight log at `path` in file order (write order), optionally only `topics`.

    Works on a log whose writer was killed: it yields everything up to the last complete chunk, then stops; the
    returned iterator's `truncated` is then True. Raises FileNotFoundError for a missing file and ValueError for a
    file that is not MCAP, both at once (not at the first `next()`).
    """
    return LogIterator(path, topics)


def read_log_report(path: Path | str, topics: Collection[str] | None = None) -> LogReadReport:
    """All messages of the flight log at `path` and whether the file was truncated (see `read_log`)."""
    it = read_log(path, topics)
    records = list(it)
    return LogReadReport(records, bool(it.truncated))


def read_metadata(path: Path | str) -> dict[str, dict[str, str]]:
    """The metadata records of the flight log at `path` by name (e.g. "config", "version")."""
    scan = _Scan(path, emit_chunks=True)  # chunks hold only messages here: not decompressed
    out: dict[str, dict[str, str]] = {}
    for record in scan.records():
        if isinstance(record, Metadata):
            out[record.name] = dict(record.metadata)
    return out


__all__ = ["LogIterator", "LogReadReport", "LogRecord", "read_log", "read_log_report", "read_metadata"]

"""The companion's MCAP flight log: topics and schemas, a writer off the control path, a reader for killed logs.

The names below are loaded on first use (PEP 562), so that importing `companion.log.topics` (topic names, levels,
schemas: what the pure control cycle needs) does not import the writer, the reader and mcap with it."""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "LogReadReport": "reader",
    "LogRecord": "reader",
    "read_log": "reader",
    "read_log_report": "reader",
    "read_metadata": "reader",
    "TOPICS": "topics",
    "LogLevel": "topics",
    "Topic": "topics",
    "FlightLog": "writer",
    "FlightLogError": "writer",
    "FlightLogHandler": "writer",
    "LogParams": "writer",
    "LogStats": "writer",
    "config_metadata": "writer",
    "version_metadata": "writer",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)

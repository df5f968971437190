"""The companion's MCAP flight log: topics and schemas, a writer off the control path, a reader for killed logs."""

from companion.log.reader import LogReadReport, LogRecord, read_log, read_log_report, read_metadata
from companion.log.topics import TOPICS, LogLevel, Topic
from companion.log.writer import (
    FlightLog,
    FlightLogError,
    FlightLogHandler,
    LogParams,
    LogStats,
    config_metadata,
    version_metadata,
)

__all__ = [
    "TOPICS",
    "FlightLog",
    "FlightLogError",
    "FlightLogHandler",
    "LogLevel",
    "LogParams",
    "LogReadReport",
    "LogRecord",
    "LogStats",
    "Topic",
    "config_metadata",
    "read_log",
    "read_log_report",
    "read_metadata",
    "version_metadata",
]

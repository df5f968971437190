"""Flight-log housekeeping on the Pi: retention by size and age, the free-space check before arming, and the run
folder's time when the Pi has no clock source.

Run folders are `<log.dir>/<UTC stamp>/` (`RUN_NAME`, as `uam fly` names them); nothing else in the log directory is
ever touched. Retention deletes whole run folders, oldest first (by the stamp in the name, which sorts as time), until
what is left is within `keep_max_gb` and younger than `keep_days`; the folder being written is never deleted.
Sizes are in bytes, times in seconds since the Unix epoch (UTC); the functions that decide are pure and are handed
the listing and the time, `apply_retention` does the listing and the deleting.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import re
import shutil
from collections.abc import Sequence
from pathlib import Path

log = logging.getLogger(__name__)

RUN_NAME = re.compile(r"^\d{8}T\d{6}(\.\d{6})?Z$")  # 20260417T093012.123456Z
RUN_STAMP_FORMAT = "%Y%m%dT%H%M%S.%fZ"
# a wall clock before this is not set (a Pi without network or RTC boots at its last shutdown's time or 1970)
CLOCK_VALID_AFTER_S = datetime.datetime(2020, 1, 1, tzinfo=datetime.UTC).timestamp()
GB = 1e9


@dataclasses.dataclass(frozen=True, slots=True)
class RunFolder:
    path: Path
    size_bytes: int
    stamp_s: float  # the time in its name, s since the epoch


def run_stamp(t_unix_s: float) -> str:
    """The run folder name for a start at `t_unix_s`."""
    return datetime.datetime.fromtimestamp(t_unix_s, datetime.UTC).strftime(RUN_STAMP_FORMAT)


def parse_run_stamp(name: str) -> float | None:
    if not RUN_NAME.match(name):
        return None
    fmt = RUN_STAMP_FORMAT if "." in name else "%Y%m%dT%H%M%SZ"
    return datetime.datetime.strptime(name, fmt).replace(tzinfo=datetime.UTC).timestamp()


def clock_is_set(t_unix_s: float) -> bool:
    return t_unix_s >= CLOCK_VALID_AFTER_S


def start_time(wall_unix_s: float, autopilot_unix_s: float | None) -> tuple[float, str]:
    """(time, source) to name a run by: the wall clock when it is set, else the autopilot's SYSTEM_TIME when that
    carries a real time (GPS or a ground station set it), else the unset wall clock."""
    if clock_is_set(wall_unix_s) or autopilot_unix_s is None or not clock_is_set(autopilot_unix_s):
        return wall_unix_s, "system clock"
    return autopilot_unix_s, "autopilot SYSTEM_TIME"


def to_delete(
    runs: Sequence[RunFolder], now_s: float, keep_max_bytes: float, keep_days: float, current: Path | None
) -> list[RunFolder]:
    """The run folders retention removes, oldest first: every one older than `keep_days` (0: no age limit; no age
    rule while the clock is unset, as ages then mean nothing), then the oldest until the rest fits `keep_max_bytes`
    (the current run counts towards the size but is never removed)."""
    ordered = sorted(runs, key=lambda r: (r.stamp_s, r.path.name))
    total = sum(r.size_bytes for r in ordered)
    out: list[RunFolder] = []
    for r in ordered:
        if current is not None and r.path == current:
            continue
        too_old = keep_days > 0.0 and clock_is_set(now_s) and now_s - r.stamp_s > keep_days * 86400.0
        if too_old or total > keep_max_bytes:
            out.append(r)
            total -= r.size_bytes
    return out


def list_runs(log_dir: Path) -> list[RunFolder]:
    runs = []
    if not log_dir.is_dir():
        return runs
    for p in log_dir.iterdir():
        stamp = parse_run_stamp(p.name)
        if stamp is None or not p.is_dir() or p.is_symlink():
            continue
        size = sum(f.stat().st_size for f in p.rglob("*") if f.is_file() and not f.is_symlink())
        runs.append(RunFolder(p, size, stamp))
    return runs


def apply_retention(
    log_dir: Path, now_s: float, keep_max_gb: float, keep_days: float, current: Path | None
) -> list[Path]:
    """Delete what `to_delete` names under `log_dir`; returns the folders removed (a failure is logged, not raised:
    housekeeping never stops a flight)."""
    removed = []
    cur = None if current is None else current.resolve()
    runs = [dataclasses.replace(r, path=r.path.resolve()) for r in list_runs(log_dir)]
    for r in to_delete(runs, now_s, keep_max_gb * GB, keep_days, cur):
        try:
            shutil.rmtree(r.path)
        except OSError as exc:
            log.warning("log retention: cannot remove %s: %s", r.path, exc)
            continue
        removed.append(r.path)
    return removed


def free_space_refusal(log_dir: Path, min_free_gb: float) -> str | None:
    """Why not to arm for lack of log space (None: enough, or the check is off with min_free_gb = 0)."""
    if min_free_gb <= 0.0:
        return None
    probe = log_dir
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free >= min_free_gb * GB:
        return None
    return f"log: {free / GB:.2f} GB free in {log_dir}, below log.writer.min_free_gb = {min_free_gb:g} GB"


def rename_run(log_path: Path, log_dir: Path, t_unix_s: float) -> Path | None:
    """Move the run folder of `log_path` (a `<log_dir>/<stamp>/FILE` that `uam fly` named) to the stamp of
    `t_unix_s`; the file may be open (a rename keeps it). Returns the new path of the file, or None when the log is
    not in a run folder of `log_dir` (named by `--log`) or the new name is taken."""
    run = log_path.parent
    if parse_run_stamp(run.name) is None or run.parent.resolve() != log_dir.resolve():
        return None
    target = run.parent / run_stamp(t_unix_s)
    if target.exists():
        return None
    run.rename(target)
    return target / log_path.name

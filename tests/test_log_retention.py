"""Flight-log housekeeping (issue 13: B): retention by size and age, the free-space refusal before arming, no empty
run folder from a failed start, the run folder named by the autopilot's SYSTEM_TIME when the Pi's clock is unset."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import types
from pathlib import Path

import pytest

from companion import app as app_module
from companion.app import EXIT_FAILED, CompanionApp
from companion.config import config_from_mapping
from companion.log import retention
from companion.log.reader import read_log_report
from companion.log.topics import EVENTS
from companion.log.writer import LogParams

DAY = 86400.0
NOW = 1.8e9  # 2027-01-15


def _run(t: float, size: int) -> retention.RunFolder:
    return retention.RunFolder(Path("/logs") / retention.run_stamp(t), size, t)


def test_retention_removes_the_oldest_until_the_rest_fits_and_never_the_current_run() -> None:
    runs = [_run(NOW - 3 * DAY, 400), _run(NOW - 2 * DAY, 300), _run(NOW - DAY, 200), _run(NOW, 500)]
    gone = retention.to_delete(list(reversed(runs)), NOW, keep_max_bytes=900, keep_days=0.0, current=runs[3].path)
    assert gone == runs[:2]  # 1400 -> 700: oldest first
    # the current run alone is over the limit: everything else goes, it stays
    gone = retention.to_delete(runs, NOW, keep_max_bytes=100, keep_days=0.0, current=runs[3].path)
    assert gone == runs[:3]


def test_retention_by_age_and_not_while_the_clock_is_unset() -> None:
    runs = [_run(NOW - 100 * DAY, 1), _run(NOW - 10 * DAY, 1), _run(NOW, 1)]
    assert retention.to_delete(runs, NOW, 1e9, keep_days=30.0, current=None) == runs[:1]
    assert retention.to_delete(runs, NOW, 1e9, keep_days=0.0, current=None) == []  # 0: no age limit
    assert retention.to_delete(runs, 1e6, 1e9, keep_days=30.0, current=None) == []  # a 1970 clock judges no age


def test_apply_retention_deletes_whole_run_folders_and_nothing_else(tmp_path: Path) -> None:
    names = [retention.run_stamp(NOW - d * DAY) for d in (3, 2, 1, 0)]
    for name in names:
        (tmp_path / name).mkdir()
        (tmp_path / name / "flight.mcap").write_bytes(b"x" * 1000)
    (tmp_path / "notes").mkdir()  # not a run folder: never touched, not counted
    (tmp_path / "notes" / "big").write_bytes(b"x" * 5000)
    current = tmp_path / names[0]  # even the oldest is kept while it is written
    removed = retention.apply_retention(tmp_path, NOW, keep_max_gb=2500 / retention.GB, keep_days=0.0, current=current)
    assert sorted(p.name for p in removed) == names[1:3]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([names[0], names[3], "notes"])


def test_the_retention_parameters_are_declared_with_ranges() -> None:
    assert LogParams().keep_max_gb > 0 and LogParams().min_free_gb > 0
    with pytest.raises(ValueError, match="keep_days"):
        LogParams(keep_days=-1.0)


def test_free_space_refusal_names_the_space_and_the_key(tmp_path: Path) -> None:
    assert retention.free_space_refusal(tmp_path / "not" / "yet", 0.0) is None
    assert retention.free_space_refusal(tmp_path / "not" / "yet", 1e-6) is None  # probes the existing parent
    why = retention.free_space_refusal(tmp_path, 1e4)
    assert why is not None and "GB free in" in why and "log.writer.min_free_gb = 10000 GB" in why


def test_the_free_space_check_refuses_to_arm(tmp_path: Path) -> None:
    """Over real MAVLink bytes: the rehearsal with a minimum no disk has; refused after the preflight, not armed."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "companion.cli", "rehearse", "--out", str(out), "--no-gcs", "--json"]
    cmd += ["--companion-extra", "{log: {writer: {min_free_gb: 10000}}}"]
    proc = subprocess.run(cmd, capture_output=True, timeout=120, check=False)
    summary = json.loads(proc.stdout)
    assert summary["exit_code"] == EXIT_FAILED
    records, _ = read_log_report(out / "flight.mcap")
    messages = [r.payload["message"] for r in records if r.topic == EVENTS]
    assert any("preflight: log:" in m and "log.writer.min_free_gb = 10000 GB" in m for m in messages), messages
    assert not any(m.startswith("armed") for m in messages)


def _app(tmp_path: Path, log_path: Path) -> CompanionApp:
    config = config_from_mapping({"link": {"endpoint": "udpout:127.0.0.1:9"}, "log": {"dir": str(tmp_path)}})
    return CompanionApp(config, "", "companion.yaml", log_path)


def test_a_failed_start_leaves_no_empty_run_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_args: object, **_kwargs: object) -> None:
        raise OSError("disk says no")

    monkeypatch.setattr(app_module, "FlightLog", refuse)
    run = tmp_path / retention.run_stamp(NOW)
    with pytest.raises(OSError, match="disk says no"):
        asyncio.run(_app(tmp_path, run / "flight.mcap").run())
    assert not run.exists()


def test_the_run_folder_takes_the_autopilots_time_when_the_pis_clock_is_unset(tmp_path: Path) -> None:
    assert retention.start_time(NOW, 1.0e9) == (NOW, "system clock")  # a set clock is kept
    assert retention.start_time(1e6, 0.0) == (1e6, "system clock")  # the autopilot has no time either
    unset = tmp_path / retention.run_stamp(1e6)  # 19700112T...: what a Pi without RTC or network names it
    unset.mkdir()
    (unset / "flight.mcap").write_bytes(b"")
    app = _app(tmp_path, unset / "flight.mcap")
    app.wall_clock = lambda: 1e6  # type: ignore[method-assign]
    msg = types.SimpleNamespace(time_unix_usec=int(NOW * 1e6), time_boot_ms=0)
    app._system_time(msg)
    assert not unset.exists()
    started = retention.parse_run_stamp(app.log_path.parent.name)  # the autopilot's time less the time run so far
    assert started is not None and NOW - 10.0 < started <= NOW
    assert app.log_path.is_file()
    # a set clock: nothing renamed
    ok = _app(tmp_path, app.log_path)
    ok._system_time(types.SimpleNamespace(time_unix_usec=int(1.7e15), time_boot_ms=0))
    assert ok.log_path == app.log_path


def test_the_app_applies_retention_to_its_own_log_dir_only(tmp_path: Path) -> None:
    old = tmp_path / retention.run_stamp(NOW - 400 * DAY)
    old.mkdir()
    (old / "flight.mcap").write_bytes(b"x")
    elsewhere = _app(tmp_path, tmp_path / "out" / "rehearsal" / "flight.mcap")  # --log outside a run folder of log.dir
    elsewhere.wall_clock = lambda: NOW  # type: ignore[method-assign]
    elsewhere._log_housekeeping()
    assert old.exists()
    current = tmp_path / retention.run_stamp(NOW)
    current.mkdir()
    own = _app(tmp_path, current / "flight.mcap")
    own.wall_clock = lambda: NOW  # type: ignore[method-assign]
    own._log_housekeeping()  # older than keep_days (90 by default)
    assert not old.exists() and current.exists()

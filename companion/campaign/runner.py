"""One campaign run, and the executors that spread runs over this machine's cores or a Dask cluster.

`fly_run` is what a worker executes: the run's rehearsal with the SITL and the companion back to back in the
worker's own process over the in-memory MAVLink transport (`uam rehearse --in-process`: the same bytes as UDP,
lockstep, no process started per run), scored on the simulator's ground truth, reduced to one row of plain data.
It takes and returns plain data only, so a process pool and a Dask cluster can both carry it.

The executors hand back rows as runs finish, in whatever order; the results do not depend on that order or on the
executor (a run is drawn from the campaign's seed and its index alone, `scenario.Scenario.run`).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import logging
import multiprocessing
import os
import re
import shutil
import signal
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from companion.campaign.scenario import RunSpec

OUTCOMES = ("passed", "failed", "aborted", "refused", "error", "crashed")
SAFE_END_PHASES = ("abort", "land", "pilot", "link_lost")  # the phases a flight that ends early ends through


def _quiet_logging() -> None:
    """A worker logs to each run's own files (rehearse's handlers); nothing reaches the worker's stderr."""
    root = logging.getLogger()
    if not any(isinstance(h, logging.NullHandler) for h in root.handlers):
        root.addHandler(logging.NullHandler())  # keeps logging's last-resort handler from printing warnings
    root.setLevel(logging.INFO)


def cause_of(text: str) -> str:
    """A failure's or an abort's cause with its figures taken out, so runs that failed alike count together:
    'abort in hold: force_limit: 25.3 N' -> 'force_limit: # N'."""
    text = re.sub(r"^abort in [a-z_]+: ", "", text.strip())
    return re.sub(r"[-+]?\d+(\.\d+)?", "#", text)[:120]


def _row(spec: RunSpec, run_dir: Path, outcome: str, reason: str, wall_s: float, **extra: Any) -> dict[str, Any]:
    row: dict[str, Any] = {"run_id": spec.run_id, "index": spec.index, "seed": spec.seed, **dict(spec.values)}
    row.update(
        outcome=outcome,
        cause=cause_of(reason) if reason else "",
        reason=reason,
        hold_samples=0,
        hold_error_max_n=None,
        hold_error_rms_n=None,
        hold_error_mean_n=None,
        contact_lost=None,
        flight_time_s=None,
        wall_time_s=round(wall_s, 3),
        log=str(run_dir / "flight.mcap") if (run_dir / "flight.mcap").is_file() else "",
        command=spec.command(run_dir),
    )
    row.update(extra)
    return row


def fly_run(index: int, seed: int, values: dict[str, Any], out_root: str) -> dict[str, Any]:
    """Fly run `index` (its seed and values as the scenario drew them) into `out_root`/runs/<run_id>; its row."""
    from companion.rehearse import RehearsalError, add_arguments, run

    _quiet_logging()
    spec = RunSpec(index, seed, values)
    run_dir = Path(out_root) / "runs" / spec.run_id
    if run_dir.exists():
        shutil.rmtree(run_dir)  # the unfinished run of an interrupted campaign: flown again from the start
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args([*spec.flags(), "--in-process", "--no-gcs", "--json", "--out", str(run_dir)])
    t0 = time.monotonic()
    try:
        s = run(args)
    except RehearsalError as exc:  # the validator's refusal: the envelope's edge, nothing flown
        return _row(spec, run_dir, "refused", str(exc), time.monotonic() - t0)
    except Exception as exc:  # a crash is a finding: reported as its row, never taking the campaign down
        return _row(spec, run_dir, "error", f"{type(exc).__name__}: {exc}", time.monotonic() - t0)
    hold = s["phases"].get("hold") or {}
    outcome, reason = classify(s)
    return _row(
        spec,
        run_dir,
        outcome,
        reason,
        time.monotonic() - t0,
        hold_samples=int(hold.get("samples", 0)),
        hold_error_max_n=hold.get("force_error_max_n"),
        hold_error_rms_n=hold.get("force_error_rms_n"),
        hold_error_mean_n=hold.get("force_error_mean_n"),
        contact_lost=bool(s["contact_lost"]),
        flight_time_s=s.get("flight_time_s"),
    )


def classify(s: dict[str, Any]) -> tuple[str, str]:
    """(outcome, reason) of a flown rehearsal's summary: crashed (the simulated vehicle crashed, whatever the
    companion did: never a safe end); passed; aborted (a safe end: the abort sequence, or the take-off handed to the
    autopilot's land mode); error (the flight did not finish, the companion died); failed (flown to the end, a
    limit missed)."""
    if s.get("crash"):
        outcome, reason = "crashed", s["crash"]
    elif s["passed"]:
        outcome, reason = "passed", ""
    elif s["aborts"]:
        outcome, reason = "aborted", s["aborts"][0]["message"]
    elif any("exited with status 3" in f for f in s["failures"]):
        # a safe end that is not an ABORT phase: the take-off handed to the autopilot's land mode (no lift-off),
        # the vehicle handed back to the pilot
        ended = [p for p in s["phase_log"] if p["phase"] in SAFE_END_PHASES]
        outcome, reason = "aborted", ended[0]["why"] if ended else s["failures"][0]
    elif any("did not finish" in f or "exited with status" in f for f in s["failures"][:1]):
        outcome, reason = "error", s["failures"][0]
    else:
        outcome, reason = "failed", s["failures"][0] if s["failures"] else "not passed"
    return outcome, reason


# What the command sees of an executor: submit every run, then take rows as they finish.
Rows = Iterator[dict[str, Any]]


class WorkersLost(RuntimeError):
    """The executor lost its workers (a worker process killed, the cluster gone): the campaign stops where it is;
    what is done is kept, and the same command resumes it."""


def _worker_init() -> None:
    """A local worker leaves the terminal's process group and ignores SIGINT: Ctrl-C reaches the campaign's own
    process alone, which ends the workers itself (`LocalExecutor.stop`) after writing what is done. (A run's
    companion installs its own SIGINT handler, an operator abort: reached by a Ctrl-C, the run in flight would end
    as an aborted run and be recorded as one.)"""
    os.setpgrp()
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class LocalExecutor:
    """Runs on this machine's cores: a process pool (spawned workers: no state shared with this process)."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.description = f"{workers} local worker process{'es' if workers != 1 else ''}"
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None

    def run(self, specs: Iterable[RunSpec], out_root: Path, on_start: Callable[[int], None]) -> Rows:
        ctx = multiprocessing.get_context("spawn")
        self._pool = pool = concurrent.futures.ProcessPoolExecutor(
            self.workers, mp_context=ctx, initializer=_worker_init
        )
        futures = [pool.submit(fly_run, s.index, s.seed, dict(s.values), str(out_root)) for s in specs]
        on_start(len(futures))
        try:
            for f in concurrent.futures.as_completed(futures):
                try:
                    row = f.result()
                except concurrent.futures.process.BrokenProcessPool as exc:
                    raise WorkersLost(f"a worker process died ({exc})") from None
                yield row
        finally:
            self.stop()

    def stop(self) -> None:
        """Cancel what has not started and end the workers now (a run in flight is flown again on resume)."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        processes = list(getattr(pool, "_processes", {}).values())  # CPython's pool keeps its workers here
        pool.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            if p.is_alive():
                p.terminate()
        for p in processes:
            p.join(timeout=5.0)


class DaskExecutor:
    """Runs on a Dask (`dask.distributed`) cluster: the same function, the same rows, per seed."""

    def __init__(self, address: Any) -> None:
        from distributed import Client

        self.client = Client(address, timeout="30s")
        workers = self.client.scheduler_info().get("workers", {})
        self.workers = sum(int(w.get("nthreads", 1)) for w in workers.values()) or 1
        self.description = f"Dask scheduler {self.client.scheduler.address} ({self.workers} worker threads)"
        self._futures: list[Any] = []

    def run(self, specs: Iterable[RunSpec], out_root: Path, on_start: Callable[[int], None]) -> Rows:
        from distributed import as_completed

        self._futures = [
            self.client.submit(fly_run, s.index, s.seed, dict(s.values), str(out_root), pure=False) for s in specs
        ]
        on_start(len(self._futures))
        try:
            for f in as_completed(self._futures):
                yield f.result()
        finally:
            self.stop()

    def stop(self) -> None:
        futures, self._futures = self._futures, []
        if futures:
            self.client.cancel(futures)

    def close(self) -> None:
        self.client.close()

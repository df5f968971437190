"""`uam campaign`: fly many rehearsals over a swept scenario and write the envelope they measure."""

from __future__ import annotations

import argparse
import datetime
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from companion.campaign.results import CampaignError, RowLog, plot_envelope, prepare, summarize, table, write_csv
from companion.campaign.runner import DaskExecutor, LocalExecutor, WorkersLost
from companion.campaign.scenario import DIMENSIONS, ScenarioError, load_scenario
from companion.extras import missing
from companion.progress import Progress, on_terminal

DESCRIPTION = (
    "Fly many rehearsals over swept or randomized scenarios (slope, force, wind, friction, mass and thrust-model "
    "error, load cell, fan, flavour, controller, control rate) and measure the envelope: each run flies the SITL and "
    "the companion back to back in a worker process over the in-memory MAVLink transport, scored on the "
    "simulator's ground truth. Writes every run's row (results.jsonl, results.csv), the summary (success rate, "
    "hold-phase force error distribution, aborts by cause, runs per minute) and envelope plots to --out; run "
    "again with the same --out to resume an interrupted campaign. Each run's `uam rehearse` command is in its row. "
    f"Scenario dimensions: {', '.join(DIMENSIONS)}. Exit status 0 when every run is done, 1 when a worker died, 2 when "
    "refused, 130 when interrupted by Ctrl-C or SIGTERM (what was done is written either way)."
)
EXIT_REFUSED = 2
EXIT_INTERRUPTED = 130


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", type=int, default=None, help="how many runs (default: the scenario's, else 50)")
    p.add_argument("--seed", type=int, default=None, help="the campaign's seed (default: the scenario's, else 1)")
    p.add_argument(
        "--scenario",
        type=Path,
        default=None,
        help="YAML: runs, seed and a sweep of dimension -> value | {uniform: [lo, hi]} | {choice: [...]} "
        "(default: the operating range: slopes 0-90 deg, forces 2-15 N, wind to 5 m/s from anywhere, ...)",
    )
    p.add_argument("--out", type=Path, default=None, help="output folder (default campaigns/<UTC time>)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="local worker processes (default: one per core); not with --scheduler",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="submit the runs to this Dask scheduler (tcp://host:8786) instead of local workers; needs the "
        "campaign extra (pip install 'uam-contact[campaign]') and --out on a filesystem the workers share",
    )


def _executor(args: argparse.Namespace) -> LocalExecutor | DaskExecutor:
    if args.scheduler is not None:
        if args.workers is not None:
            raise CampaignError("--workers is for local workers; a Dask cluster has its own")
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise CampaignError(
                "--scheduler needs dask.distributed, from the campaign extra: pip install 'uam-contact[campaign]' "
                "(or run without --scheduler on this machine's cores)"
            ) from None
        try:
            return DaskExecutor(args.scheduler)
        except (OSError, TimeoutError, ValueError) as exc:
            raise CampaignError(f"cannot reach the Dask scheduler at {args.scheduler}: {exc}") from None
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if not 1 <= workers <= 256:
        raise CampaignError(f"--workers = {workers}: 1 to 256")
    return LocalExecutor(workers)


def _stop_on_sigterm(signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def run(args: argparse.Namespace, show_progress: bool = False) -> dict[str, Any]:
    """The campaign `args` describe; its summary. Raises ScenarioError or CampaignError before anything flies;
    KeyboardInterrupt after writing what was done (the summary then says `interrupted`)."""
    scenario = load_scenario(args.scenario, args.runs, args.seed)
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    out: Path = args.out if args.out is not None else Path("campaigns") / stamp
    executor = _executor(args)
    try:
        done = prepare(out, scenario)
        todo = [scenario.run(i) for i in range(scenario.runs) if i not in done]
        rows = dict(done)
        log = RowLog(out)
        t0 = time.monotonic()
        flown = failed = 0
        interrupted = False
        lost: str | None = None
        # SIGTERM (a service manager, a CI runner, `kill`) ends it as Ctrl-C does: the workers ended, what is done
        # written; in the main thread only (a Dask or test caller may run this elsewhere)
        main_thread = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGTERM, _stop_on_sigterm) if main_thread else None
        with Progress("uam campaign", show_progress) as bar:
            if done:
                bar.line(f"resuming: {len(done)} of {scenario.runs} runs already done in {out}")
            total = len(todo)
            running = min(executor.workers, total)

            def started(n: int) -> None:
                bar.update(0.0 if n else 1.0, f"0/{n} done, {min(executor.workers, n)} running")

            try:
                for row in executor.run(todo, out, started):
                    rows[row["index"]] = row
                    log.add(row)
                    flown += 1
                    failed += row["outcome"] not in ("passed", "refused")
                    running = min(executor.workers, total - flown)
                    bar.update(flown / total, f"{flown}/{total} done, {running} running, {failed} not passed")
            except KeyboardInterrupt:
                interrupted = True
                executor.stop()
            except WorkersLost as exc:
                interrupted, lost = True, str(exc)
                executor.stop()
            finally:
                log.close()
                if main_thread:
                    signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
        wall = time.monotonic() - t0
        all_rows = list(rows.values())
        summary = summarize(scenario, all_rows, wall, flown, executor.description)
        summary["interrupted"] = interrupted
        summary["workers_lost"] = lost
        summary["out"] = str(out)
        summary["results_csv"] = str(write_csv(out, all_rows)) if all_rows else None
        no_mpl = missing("matplotlib", "the envelope plots", "the table and the results are written")
        summary["plots"] = [] if no_mpl else [str(p) for p in plot_envelope(out, all_rows)]
        summary["plots_note"] = no_mpl
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        (out / "summary.txt").write_text(table(summary) + "\n")
        return summary
    finally:
        close = getattr(executor, "close", None)
        if close is not None:
            close()


def main(args: argparse.Namespace) -> int:
    try:
        summary = run(args, show_progress=on_terminal(args.json) and not getattr(args, "quiet", False))
    except (ScenarioError, CampaignError) as exc:
        print(f"uam campaign: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(table(summary))
        for p in summary["plots"]:
            print(f"  plot: {p}")
        if summary["plots_note"]:
            print(f"  no plots: {summary['plots_note']}")
        print(f"  results: {summary['results_csv']}; each run's replay command is in its row (`command`)")
    if summary["workers_lost"]:
        print(
            f"uam campaign: stopped: {summary['workers_lost']}; run it again with the same --out to resume",
            file=sys.stderr,
        )
        return 1
    if summary["interrupted"]:
        print("uam campaign: interrupted; run it again with the same --out to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0

"""`uam review`: the command line of the flight review (the thin shell around load, metrics, limits and report)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from companion.extras import missing
from companion.progress import Progress, on_terminal

DESCRIPTION = (
    "Review a flight log (flight.mcap of `uam fly` or `uam rehearse`): per mission phase the force error against "
    "the commanded profile (from the on-board estimate, the load cell where fitted, the ground truth where the log "
    "has it), settling, overshoot, contact, tilt, position error along and across the surface, servo tracking, "
    "saturation, RBF weight norms, control timing, link health, safety events and the configuration flown. "
    "Exit status 0, 1 when --check finds a limit broken, 2 for a file that is not a flight log (or --out without "
    "the desktop extra's matplotlib)."
)
EXIT_OK, EXIT_CHECK_FAILED, EXIT_NOT_A_LOG = 0, 1, 2


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", type=Path, help="the flight log (MCAP)")
    p.add_argument("--out", type=Path, default=None, help="write metrics.json, PNG plots and report.html here")
    p.add_argument("--check", type=Path, default=None, metavar="LIMITS.yaml", help="exit 1 if a limit is broken")
    p.add_argument("--baseline", type=Path, default=None, metavar="OTHER.mcap", help="compare with another flight")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--ignore-truth", action="store_true", help="review as if the log had no ground truth")


def _load(path: Path, ignore_truth: bool, show_progress: bool) -> Any:
    from companion.review.load import load_flight

    with Progress("uam review", show_progress) as bar:
        return load_flight(path, ignore_truth=ignore_truth, progress=lambda f: bar.update(f, f"reading {path.name}"))


def run(args: argparse.Namespace) -> tuple[int, dict[str, Any], list[str]]:
    """Review: (exit status, the JSON document, the text lines); raises NotAFlightLog, LimitsError, OSError."""
    from companion.review.limits import check, load_limits
    from companion.review.metrics import review_metrics
    from companion.review.report import check_lines, comparison, comparison_lines, summary_lines, write_html

    limits = load_limits(args.check) if args.check is not None else None  # a bad file fails before the long read
    flight = _load(args.log, args.ignore_truth, on_terminal(args.json))
    metrics = review_metrics(flight)
    doc: dict[str, Any] = dict(metrics)
    lines = summary_lines(metrics)
    results = None
    if limits is not None:
        results = check(metrics, limits)
        doc["check"] = {
            "limits_file": str(args.check),
            "passed": all(r.passed for r in results),
            "failed": [r.message for r in results if not r.passed],
        }
        lines += check_lines(results)
    base_lines = None
    if args.baseline is not None:
        base = review_metrics(_load(args.baseline, args.ignore_truth, on_terminal(args.json)))
        rows = comparison(metrics, base)
        doc["baseline"] = {"log": str(args.baseline), "comparison": rows}
        base_lines = [f"against the baseline {args.baseline}:", *comparison_lines(rows)]
        lines += base_lines
    if args.out is not None:
        from companion.review.plots import write_plots

        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "metrics.json").write_text(json.dumps(doc, indent=2))
        plots = write_plots(flight, args.out)
        write_html(args.out / "report.html", metrics, plots, results, base_lines)
        lines.append(f"  wrote {args.out / 'metrics.json'}, {len(plots)} plots and {args.out / 'report.html'}")
    code = EXIT_CHECK_FAILED if results is not None and not all(r.passed for r in results) else EXIT_OK
    return code, doc, lines


def main(args: argparse.Namespace) -> int:
    from companion.review.limits import LimitsError
    from companion.review.load import NotAFlightLog

    if args.out is not None:  # before the log is read
        without = "the table, --json and --check need nothing more"
        no_plots = missing("matplotlib", "--out (PNG plots, report.html)", without)
        if no_plots is not None:
            print(f"uam review: {no_plots}", file=sys.stderr)
            return EXIT_NOT_A_LOG  # 2: refused before reading anything, as a file that is not a flight log
    try:
        code, doc, lines = run(args)
    except (NotAFlightLog, LimitsError, FileNotFoundError, IsADirectoryError) as exc:
        print(f"uam review: {exc}", file=sys.stderr)
        return EXIT_NOT_A_LOG
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print("\n".join(lines))
    return code

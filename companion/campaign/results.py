"""A campaign's results: the run table, the summary, the envelope plots; and resuming from what is done.

The output folder holds:
- `campaign.json`: the scenario (runs, seed, sweep) the rows belong to; a resume must match it (`runs` may grow).
- `results.jsonl`: one row per finished run, appended and flushed as each finishes (a killed campaign loses at most
  the runs in flight: they are flown again on resume); `results.csv`: the same rows as a table.
- `summary.json` and `summary.txt`: the success rate, the hold-phase force error distribution, aborts and failures
  by cause, runs per minute.
- `envelope_*.png`: success and the hold's force error over slope x force, wind x mass error, friction x slope.
- `runs/<run_id>/`: each run's rehearsal folder (configs, logs, `flight.mcap` for `uam review`).
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from companion.campaign.runner import OUTCOMES
from companion.campaign.scenario import Scenario

HOLD_LIMIT_N = 0.5  # the rehearsal's hold limit (companion/rehearse.py): a run passes only inside it
PLOTS = (("slope_deg", "force_n"), ("wind_m_s", "mass_error"), ("friction", "slope_deg"))


class CampaignError(ValueError):
    """A campaign that cannot start (an output folder holding another campaign)."""


def prepare(out: Path, scenario: Scenario) -> dict[int, dict[str, Any]]:
    """Make `out` ready for `scenario`: the rows already done there (by index), empty for a new campaign. Raises
    CampaignError when `out` holds another campaign (another seed or sweep)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".writable"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise CampaignError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    meta = out / "campaign.json"
    want = scenario.to_jsonable()
    if meta.is_file():
        try:
            have = json.loads(meta.read_text())
        except (OSError, ValueError) as exc:
            raise CampaignError(f"{meta} is not readable JSON ({exc}); choose another --out") from None
        if not isinstance(have, dict) or (have.get("seed"), have.get("sweep")) != (want["seed"], want["sweep"]):
            raise CampaignError(f"{out} holds another campaign (its seed or sweep differ); choose another --out")
    meta.write_text(json.dumps(want, indent=2))
    return {i: r for i, r in read_rows(out).items() if i < scenario.runs}


def read_rows(out: Path) -> dict[int, dict[str, Any]]:
    """The rows in `out`/results.jsonl by index (a torn last line, from a kill mid-write, is skipped)."""
    path = out / "results.jsonl"
    rows: dict[int, dict[str, Any]] = {}
    if not path.is_file():
        return rows
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict) and isinstance(row.get("index"), int):
            rows[row["index"]] = row
    return rows


class RowLog:
    """Appends rows to results.jsonl as they come, each flushed."""

    def __init__(self, out: Path) -> None:
        self._f = open(out / "results.jsonl", "a", encoding="utf-8")

    def add(self, row: dict[str, Any]) -> None:
        self._f.write(json.dumps(row) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def write_csv(out: Path, rows: Sequence[dict[str, Any]]) -> Path:
    path = out / "results.csv"
    columns: list[str] = []
    for r in rows:
        columns += [k for k in r if k not in columns]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, columns)
        w.writeheader()
        for r in sorted(rows, key=lambda r: r["index"]):
            w.writerow(r)
    return path


def _quantile(xs: Sequence[float], q: float) -> float:
    """Linear-interpolation quantile of sorted `xs` (numpy's default)."""
    pos = (len(xs) - 1) * q
    lo = math.floor(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def summarize(
    scenario: Scenario, rows: Iterable[dict[str, Any]], wall_s: float, flown_now: int, workers: str
) -> dict[str, Any]:
    """The campaign's figures. `success_rate` is passed / (done - refused): a refused run is the validator's edge
    of the envelope, not a miss of the controller. `runs_per_minute` counts the runs flown in this invocation."""
    rows = sorted(rows, key=lambda r: r["index"])
    counts = Counter(r["outcome"] for r in rows)
    attempted = len(rows) - counts["refused"]
    held = sorted(
        float(r["hold_error_max_n"]) for r in rows if r.get("hold_samples") and r["hold_error_max_n"] is not None
    )
    dist = None
    if held:
        dist = {
            "runs": len(held),
            "p50": round(_quantile(held, 0.5), 4),
            "p90": round(_quantile(held, 0.9), 4),
            "p99": round(_quantile(held, 0.99), 4),
            "max": round(held[-1], 4),
            "within_limit": sum(1 for x in held if x <= HOLD_LIMIT_N),
        }
    return {
        "runs": scenario.runs,
        "done": len(rows),
        **{k: counts[k] for k in OUTCOMES},
        "success_rate": round(counts["passed"] / attempted, 4) if attempted else None,
        "hold_error_max_n": dist,
        "hold_limit_n": HOLD_LIMIT_N,
        "aborts_by_cause": dict(Counter(r["cause"] for r in rows if r["outcome"] == "aborted").most_common()),
        "failures_by_cause": dict(
            Counter(r["cause"] for r in rows if r["outcome"] in ("failed", "error", "crashed")).most_common()
        ),
        "refusals_by_cause": dict(Counter(r["cause"] for r in rows if r["outcome"] == "refused").most_common()),
        "flown_now": flown_now,
        "wall_time_s": round(wall_s, 2),
        "runs_per_minute": round(60.0 * flown_now / wall_s, 2) if wall_s > 0 and flown_now else None,
        "executor": workers,
        "seed": scenario.seed,
    }


def table(s: dict[str, Any]) -> str:
    """The summary as the lines the command prints."""
    rate = "n/a" if s["success_rate"] is None else f"{100.0 * s['success_rate']:.1f} %"
    lines = [
        f"uam campaign: {s['done']} of {s['runs']} runs done (seed {s['seed']}; {s['executor']})",
        f"  passed {s['passed']}, failed {s['failed']}, aborted {s['aborted']}, refused {s['refused']}, "
        f"errors {s['error']}: success rate {rate} (of the runs not refused)",
    ]
    d = s["hold_error_max_n"]
    if d is not None:
        lines.append(
            f"  hold force error, largest per run: median {d['p50']:.3f} N, 90 % {d['p90']:.3f} N, 99 % "
            f"{d['p99']:.3f} N, max {d['max']:.3f} N; {d['within_limit']} of {d['runs']} within {s['hold_limit_n']} N"
        )
    for title, key in (
        ("aborts", "aborts_by_cause"),
        ("failures", "failures_by_cause"),
        ("refused", "refusals_by_cause"),
    ):
        for cause, n in list(s[key].items())[:8]:
            lines.append(f"  {title}: {n} x {cause}")
    if s["runs_per_minute"] is not None:
        lines.append(
            f"  {s['flown_now']} runs flown in {s['wall_time_s']:.0f} s: {s['runs_per_minute']} runs per minute"
        )
    return "\n".join(lines)


def plot_envelope(out: Path, rows: Sequence[dict[str, Any]]) -> list[Path]:
    """The envelope plots (matplotlib; the caller checks it is installed). A pair whose dimensions the scenario
    did not vary is still drawn (the points on a line)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for x, y in PLOTS:
        pts = [r for r in rows if isinstance(r.get(x), int | float) and isinstance(r.get(y), int | float)]
        if not pts:
            continue
        fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=100)
        refused = [r for r in pts if r["outcome"] == "refused"]
        if refused:
            ax.scatter(
                [r[x] for r in refused], [r[y] for r in refused], c="0.6", marker=".", label=f"refused ({len(refused)})"
            )
        for outcome, marker in (("passed", "o"), ("failed", "x"), ("aborted", "s"), ("error", "X"), ("crashed", "*")):
            sel = [r for r in pts if r["outcome"] == outcome]
            if not sel:
                continue
            err = [min(float(r["hold_error_max_n"] or 0.0) if r["hold_samples"] else 1.0, 1.0) for r in sel]
            sc = ax.scatter(
                [r[x] for r in sel], [r[y] for r in sel], c=err, cmap="viridis", vmin=0.0, vmax=1.0, marker=marker,
                label=f"{outcome} ({len(sel)})",
            )  # fmt: skip
        if any(r["outcome"] != "refused" for r in pts):
            fig.colorbar(sc, ax=ax, label="hold: largest force error (N; 1 = none flown or >= 1)")
        ax.set_xlabel(x)
        ax.set_ylabel(y)
        ax.set_title(f"campaign envelope: {y} over {x} ({len(pts)} runs)")
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
        path = out / f"envelope_{x}_{y}.png"
        fig.savefig(path, bbox_inches="tight")
        plt.close(fig)
        written.append(path)
    return written

"""The review's text table, its side-by-side comparison of two flights and its self-contained HTML report."""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from companion.review.limits import LimitResult
from companion.review.metrics import flatten

_PHASE_COLUMNS = (
    ("dur s", "duration_s", "{:.2f}"),
    ("F err max", "force_error_max_n", "{:.3f}"),
    ("rms", "force_error_rms_n", "{:.3f}"),
    ("mean", "force_error_mean_n", "{:+.3f}"),
    ("est max", "estimate_force_error_max_n", "{:.3f}"),
    ("est rms", "estimate_force_error_rms_n", "{:.3f}"),
    ("cell max", "load_cell_force_error_max_n", "{:.3f}"),
    ("cell rms", "load_cell_force_error_rms_n", "{:.3f}"),
    ("tilt deg", "tilt_max_deg", "{:.1f}"),
    ("sat s", None, "{:.2f}"),
    ("along m", "position_error_along_max_m", "{:.3f}"),
    ("across m", "position_error_across_max_m", "{:.3f}"),
)
_NOT_FLOWN = ("wait_link", "preflight", "arm", "done")


def _fmt(value: Any, pattern: str) -> str:
    return "-" if value is None else pattern.format(value)


def _cell(st: Mapping[str, Any], key: str | None, pattern: str) -> str:
    if key is None:  # saturation: tilt + thrust
        return _fmt(st.get("tilt_saturated_s", 0.0) + st.get("thrust_saturated_s", 0.0), pattern)
    return _fmt(st.get(key), pattern)


def phase_table(m: Mapping[str, Any]) -> list[str]:
    """One row per flown phase: force errors vs truth (F err), estimate (est) and load cell (cell), in N."""
    widths = [max(len(h), 8) for h, _, _ in _PHASE_COLUMNS]
    head = f"  {'phase':13s}" + " ".join(h.rjust(w) for (h, _, _), w in zip(_PHASE_COLUMNS, widths, strict=True))
    rows = [head]
    for name, st in m["phases"].items():
        if name in _NOT_FLOWN:
            continue
        cells = [_cell(st, k, p).rjust(w) for (_, k, p), w in zip(_PHASE_COLUMNS, widths, strict=True)]
        rows.append(f"  {name:13s}" + " ".join(cells))
    return rows


def summary_lines(m: Mapping[str, Any]) -> list[str]:
    """The compact table of one flight's review."""
    state = f"TRUNCATED, reviewed to t = {m['reviewed_to_s']} s" if m["log_truncated"] else "complete"
    version = m["version"].get("uam_contact", "?")
    truth = "ignored" if m["truth_ignored"] else ("yes" if m["truth"] else "no")
    lines = [
        f"review {m['log']}  ({state})",
        f"  config {m['config_file'] or '-'} (uam {version}); truth {truth}, load cell "
        f"{'yes' if m['load_cell'] else 'no'}; force judged on: {m['force_source'] or 'nothing'}",
        f"  flight {m['flight_time_s']} s, last phase {m['last_phase']}, loop {m['loop_rate_hz']} Hz",
        *phase_table(m),
    ]
    hold = m["phases"].get("hold", {})
    lost = m["contact_lost_at_s"]
    lines.append(
        f"  contact {'kept' if not m['contact_lost'] else f'LOST at {lost} s'}; hold settling "
        f"{_fmt(hold.get('settling_time_s'), '{:.2f}')} s (band {_fmt(hold.get('settling_band_n'), '{:.2f}')} N), "
        f"overshoot {_fmt(hold.get('overshoot_n'), '{:.3f}')} N"
    )
    lines.append(
        f"  max tilt {m['max_tilt_deg']} deg; saturated: tilt {m['tilt_saturated_s']} s, thrust "
        f"{m['thrust_saturated_s']} s; servo tracking max {m['servo_tracking_max_us']} us"
    )
    rbf = ", ".join(
        f"{a} {hold[f'rbf_{a}_weight_norm_final']:.3f} (max {m[f'rbf_{a}_weight_norm_max']:.3f} in flight, "
        f"settled {hold[f'rbf_{a}_settled_s']:.2f} s into the hold)"
        for a in "xyz"
        if f"rbf_{a}_weight_norm_final" in hold
    )
    lines.append(f"  RBF weight norms at the end of the hold: {rbf or '-'}")
    lines.append(
        f"  timing: period {m.get('period_nominal_ms')} ms jitter {m.get('period_jitter_ms')} ms (wall p50/p99 "
        f"{m.get('period_wall_p50_ms')}/{m.get('period_wall_p99_ms')} ms), compute p50/p99 "
        f"{m.get('compute_p50_ms')}/{m.get('compute_p99_ms')} ms, latency p50/p99 {m.get('latency_p50_ms')}/"
        f"{m.get('latency_p99_ms')} ms, overruns {m.get('overruns')}, loop delay p50/p99/max "
        f"{m.get('loop_delay_p50_ms')}/{m.get('loop_delay_p99_ms')}/{m.get('loop_delay_max_ms')} ms"
    )
    lines.append(
        f"  link: {m['link_frames_received']} frames, {m['link_frames_lost']} lost ({m['link_loss_pct']} %), "
        f"{m['link_stale_intervals']} stale intervals (max gap {m['link_gap_max_s']} s), "
        f"{m['link_rejected_frames']} rejected, {m['link_non_finite_frames']} with NaN"
    )
    for e in m["safety_events"]:
        lines.append(f"  safety at {e['t_s']:.2f} s in {e['phase']}: {e['cause']}: {e['message']}")
    for a in m["aborts"][len(m["safety_events"]) :]:
        lines.append(f"  mission ended at {a['t_s']:.2f} s: {a['cause']}: {a['message']}")
    if not m["aborts"]:
        lines.append("  safety events: none")
    return lines


def check_lines(results: Sequence[LimitResult]) -> list[str]:
    failed = [r for r in results if not r.passed]
    if not failed:
        return [f"check: all {len(results)} limits hold"]
    return [f"check: {len(failed)} of {len(results)} limits FAILED"] + [f"  FAILED {r.message}" for r in failed]


def comparison(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The numeric metrics of two flights side by side: key, this flight, baseline, difference (this - base)."""
    fa, fb = flatten(a), flatten(b)
    rows = []
    for key in [*fa, *(k for k in fb if k not in fa)]:
        va, vb = fa.get(key), fb.get(key)
        diff = None if va is None or vb is None else round(va - vb, 6)
        rows.append({"metric": key, "flight": va, "baseline": vb, "difference": diff})
    return rows


_COMPARED = (
    "flight_time_s",
    "max_tilt_deg",
    "tilt_saturated_s",
    "thrust_saturated_s",
    "servo_tracking_max_us",
    "compute_p99_ms",
    "latency_p99_ms",
    "link_loss_pct",
    "abort_count",
)


def comparison_lines(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The comparison's main rows: force errors per scored phase, settling, tilt, timing, link."""
    keep = [
        r
        for r in rows
        if r["metric"] in _COMPARED
        or (
            r["metric"].startswith(("phases.ramp.", "phases.hold.", "phases.release."))
            and ("force_error_" in r["metric"] or r["metric"].endswith(("settling_time_s", "overshoot_n")))
        )
    ]
    lines = [f"  {'metric':44s} {'flight':>10s} {'baseline':>10s} {'difference':>11s}"]
    for r in keep:
        va = "-" if r["flight"] is None else f"{r['flight']:.4g}"
        vb = "-" if r["baseline"] is None else f"{r['baseline']:.4g}"
        d = "-" if r["difference"] is None else f"{r['difference']:+.4g}"
        lines.append(f"  {r['metric']:44s} {va:>10s} {vb:>10s} {d:>11s}")
    return lines


def write_html(
    path: Path,
    metrics: Mapping[str, Any],
    plots: Sequence[Path],
    check: Sequence[LimitResult] | None,
    baseline_lines: Sequence[str] | None,
) -> None:
    """A self-contained report.html: the table, the check, the comparison and the plots (embedded, works offline)."""
    esc = html.escape
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>uam review {esc(Path(metrics['log']).name)}</title>",
        "<style>body{font-family:sans-serif;margin:1.5em;max-width:1200px}pre{background:#f4f4f4;padding:1em;"
        "overflow-x:auto}img{max-width:100%;border:1px solid #ddd;margin:0.5em 0}.fail{color:#b00}</style>",
        "</head><body>",
        f"<h1>Flight review: {esc(metrics['log'])}</h1>",
        f"<pre>{esc(chr(10).join(summary_lines(metrics)))}</pre>",
    ]
    if check is not None:
        cls = "" if all(r.passed for r in check) else " class='fail'"
        parts.append(f"<h2>Limits</h2><pre{cls}>{esc(chr(10).join(check_lines(check)))}</pre>")
    if baseline_lines is not None:
        parts.append(f"<h2>Against the baseline</h2><pre>{esc(chr(10).join(baseline_lines))}</pre>")
    parts.append("<h2>Plots</h2>")
    for p in plots:
        data = base64.b64encode(p.read_bytes()).decode("ascii")
        parts.append(
            f"<h3>{esc(p.stem.replace('_', ' '))}</h3><img alt='{esc(p.stem)}' src='data:image/png;base64,{data}'>"
        )
    shown = {k: v for k, v in metrics.items() if k != "config_yaml"}
    parts.append(f"<h2>Metrics</h2><pre>{esc(json.dumps(shown, indent=2))}</pre>")
    if metrics.get("config_yaml"):
        parts.append(f"<h2>Configuration flown</h2><pre>{esc(metrics['config_yaml'])}</pre>")
    parts.append("</body></html>")
    path.write_text("\n".join(parts), encoding="utf-8")

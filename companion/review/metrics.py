"""The review's metrics: pure functions of a `Flight` (companion.review.load) and of plain sequences.

Force errors are measured minus commanded (N, along the surface normal; positive = pressing harder than the profile).
The reference of a sample is the profile the mission commanded in that cycle (`force_ref_n`). Keys carry units;
`phases.<name>.<metric>` uses the names of `uam rehearse --json` where the two overlap (`samples`,
`force_error_max_n`, `force_error_rms_n`, `force_error_mean_n`: against the ground truth).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from companion.review.load import Cycles, Flight

CONTACT_PHASES = ("contact", "ramp", "hold", "release")
SCORED_PHASES = ("ramp", "hold", "release")  # the phases `uam rehearse` scores against the truth
# mission phases that end a flight early: its own aborts, refusals, a pilot taking the vehicle, a silent link
ABORT_PHASES = ("abort", "failed", "pilot", "link_lost")
GROUND_PHASES = ("wait_link", "preflight", "arm", "done", "failed")  # not flying: left out of flight time and tilt
SETTLING_BAND_FRACTION = 0.02  # settled: within 2 % of the held force (0.2 N of 10 N) to the end of the hold
SETTLING_AVERAGE_S = 0.1  # ... judged on the error averaged over this long (a load cell's noise is not unsettled)
RBF_SETTLED_FRACTION = 0.05  # an RBF weight norm has settled once it stays within 5 % of its final value
STALE_GAP_S = 0.1  # a stream of the autopilot silent longer than this (companion clock) is a stale interval
SERVO_LAG_S = 0.05  # a servo command is compared with the output this long after it was sent
FORCE_SOURCES = ("truth", "load_cell", "estimate")  # best first: what contact, overshoot and settling are judged on


def percentile(values: Sequence[float], q: float) -> float | None:
    """The q-th percentile (0..100) by the nearest-rank method, None for no values."""
    if not values:
        return None
    s = sorted(values)
    k = min(len(s) - 1, max(0, math.ceil(q / 100.0 * len(s)) - 1))
    return s[k]


def force_error_stats(errors_n: Sequence[float], prefix: str = "force_error") -> dict[str, float]:
    """Max of |error|, RMS and mean of force errors (N), rounded as `uam rehearse` prints them; {} for none."""
    if not errors_n:
        return {}
    return {
        f"{prefix}_max_n": round(max(abs(e) for e in errors_n), 4),
        f"{prefix}_rms_n": round(math.sqrt(sum(e * e for e in errors_n) / len(errors_n)), 4),
        f"{prefix}_mean_n": round(statistics.fmean(errors_n), 4),
    }


def handed_back_after_task(before: str | None, phase: str) -> bool:
    """PILOT entered from HOVER: the operator flow's normal end (the pilot took the vehicle back once the task was
    flown), not an early end."""
    return phase == "pilot" and before == "hover"


def ended_early(phases: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The phase changes ({t_s, phase, why}, in order) that end a flight early: into ABORT_PHASES, but the hand-back
    after the task; and into land other than from return (no lift-off within its timeout, a blind abort: the
    mission gave the vehicle to the autopilot's land mode early; from an abort phase that abort is counted already).
    The one rule of `uam rehearse`'s score and `uam review`'s abort count."""
    out = []
    for i, p in enumerate(phases):
        before = phases[i - 1]["phase"] if i else None
        early = p["phase"] in ABORT_PHASES and not handed_back_after_task(before, p["phase"])
        if early or (p["phase"] == "land" and before not in ("return", *ABORT_PHASES)):
            out.append(p)
    return out


def mission_end(phases: Sequence[Mapping[str, Any]]) -> str | None:
    """How the mission ended: "done" (landed and disarmed), "handed_back" (the pilot took it back after the task),
    else the last phase (None without one)."""
    if not phases:
        return None
    last = phases[-1]["phase"]
    if len(phases) >= 2 and handed_back_after_task(phases[-2]["phase"], last):
        return "handed_back"
    return last


def mission_aborts(ended: Sequence[Mapping[str, Any]], safety: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The mission's own ends among `ended` (phase changes into ABORT_PHASES, {t_s, phase, why}) as aborts, cause =
    the phase; a supervisor's abort is already in `safety` ({cause, message}; the phase change quotes it)."""
    quoted = [f"{a['cause']}: {a['message']}" for a in safety]
    return [
        {"t_s": e["t_s"], "cause": e["phase"], "message": e["why"]}
        for e in ended
        if not any(q in e["why"] for q in quoted)
    ]


def moving_average(values: np.ndarray, n: int) -> np.ndarray:
    """Trailing mean over the last n samples (fewer at the start)."""
    if n <= 1 or len(values) == 0:
        return values
    c = np.cumsum(np.concatenate(([0.0], values)))
    i = np.arange(1, len(values) + 1)
    lo = np.maximum(0, i - n)
    return (c[i] - c[lo]) / (i - lo)


def settling_time_s(t_s: np.ndarray, error_n: np.ndarray, band_n: float) -> float | None:
    """Time from t_s[0] after which |error| stays within band_n to the end; None when it never does."""
    ok = np.abs(error_n) <= band_n
    if len(ok) == 0 or not ok[-1]:
        return None
    outside = np.flatnonzero(~ok)
    if len(outside) == 0:
        return 0.0
    return float(t_s[outside[-1] + 1] - t_s[0])


def _finite(a: np.ndarray) -> np.ndarray:
    return a[np.isfinite(a)]


def _r(v: float | None, digits: int = 4) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), digits)


def force_source(flight: Flight) -> str | None:
    """The best force measurement the log has in contact: "truth", "load_cell" or "estimate" (None: none)."""
    c = flight.cycles
    in_contact = np.isin(c.phase, CONTACT_PHASES)
    for name, col in zip(FORCE_SOURCES, (c.truth_n, c.load_cell_n, c.force_estimate_n), strict=True):
        if np.isfinite(col[in_contact]).any():
            return name
    return None


def _measured(flight: Flight, source: str | None) -> np.ndarray:
    c = flight.cycles
    cols = {"truth": c.truth_n, "load_cell": c.load_cell_n, "estimate": c.force_estimate_n}
    return cols[source] if source is not None else np.full(len(c), math.nan)


def _phase_force(flight: Flight, sel: np.ndarray) -> dict[str, Any]:
    c = flight.cycles
    ref = c.force_ref_n[sel]
    out: dict[str, Any] = {}
    for prefix, col in (
        ("force_error", c.truth_n),
        ("estimate_force_error", c.force_estimate_n),
        ("load_cell_force_error", c.load_cell_n),
    ):
        err = col[sel] - ref
        err = err[np.isfinite(err)]
        out.update(force_error_stats(err.tolist(), prefix))
    return out


def _surface_errors(flight: Flight, sel: np.ndarray) -> dict[str, Any]:
    """Position error in the surface (along) and through it (across, along the normal), m."""
    cfg = flight.config
    if cfg is None:
        return {}
    n = np.asarray(cfg.target.normal_m)
    e = flight.cycles.position_error_m[sel]
    e = e[np.isfinite(e).all(axis=1)]
    if len(e) == 0:
        return {}
    across = e @ n
    along = np.sqrt(np.maximum(0.0, (e * e).sum(axis=1) - across * across))
    return {
        "position_error_along_max_m": _r(float(along.max())),
        "position_error_along_rms_m": _r(float(math.sqrt((along * along).mean()))),
        "position_error_across_max_m": _r(float(np.abs(across).max())),
        "position_error_across_rms_m": _r(float(math.sqrt((across * across).mean()))),
    }


def phase_segments(flight: Flight) -> list[tuple[str, int, int]]:
    """The flight's phases in order as (phase, first cycle, end cycle exclusive), from the cycles' own phase."""
    ph = flight.cycles.phase
    if len(ph) == 0:
        return []
    edges = np.flatnonzero(ph[1:] != ph[:-1]) + 1
    starts = np.concatenate(([0], edges))
    ends = np.concatenate((edges, [len(ph)]))
    return [(str(ph[s]), int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


def _phase_metrics(flight: Flight, name: str, sel: np.ndarray) -> dict[str, Any]:
    c = flight.cycles
    t = c.t_s[sel]
    dt = c.dt_s[sel]
    out: dict[str, Any] = {
        "samples": int(sel.sum()),
        "start_s": _r(float(t[0]), 3),
        "duration_s": _r(float(t[-1] - t[0] + dt[-1]), 3),
    }
    if name in CONTACT_PHASES:
        out.update(_phase_force(flight, sel))
    tilt = _finite(c.tilt_rad[sel])
    if len(tilt):
        out["tilt_max_deg"] = _r(math.degrees(float(tilt.max())), 2)
    out["tilt_saturated_s"] = _r(float(dt[c.tilt_limited[sel]].sum()), 3)
    out["thrust_saturated_s"] = _r(float(dt[c.thrust_limited[sel]].sum()), 3)
    out.update(_surface_errors(flight, sel))
    return out


def _hold_response(flight: Flight, source: str | None) -> dict[str, Any]:
    """Settling after the ramp (in the hold) and overshoot over ramp and hold, on the best force measurement."""
    c = flight.cycles
    hold = c.phase == "hold"
    if source is None or not hold.any():
        return {}
    measured = _measured(flight, source)
    target = float(np.nanmax(c.force_ref_n[hold]))
    err = measured[hold] - c.force_ref_n[hold]
    ok = np.isfinite(err)
    band = SETTLING_BAND_FRACTION * target
    period = float(np.median(c.dt_s[hold])) if np.isfinite(c.dt_s[hold]).any() else 0.01
    averaged = moving_average(err[ok], max(1, round(SETTLING_AVERAGE_S / period)))
    pushed = np.isin(c.phase, ("ramp", "hold")) & np.isfinite(measured)
    overshoot = float(np.max(measured[pushed]) - target) if pushed.any() else math.nan
    return {
        "force_source": source,
        "settling_band_n": _r(band),
        "settling_time_s": _r(settling_time_s(c.t_s[hold][ok], averaged, band), 3),
        "overshoot_n": _r(max(0.0, overshoot)),
        "overshoot_pct": _r(100.0 * max(0.0, overshoot) / target, 2) if target > 0 else None,
    }


def _contact(flight: Flight, source: str | None) -> dict[str, Any]:
    """Contact kept through ramp, hold and release: the best force measurement stays above 0 (as `uam rehearse`)."""
    c = flight.cycles
    measured = _measured(flight, source)
    sel = np.isin(c.phase, ("ramp", "hold", "release")) & np.isfinite(measured) & (measured <= 0.0)
    lost = np.flatnonzero(sel)
    return {
        "contact_source": source,
        "contact_lost": bool(len(lost)),
        "contact_lost_at_s": _r(float(c.t_s[lost[0]]), 3) if len(lost) else None,
    }


def _rbf(flight: Flight, sel: np.ndarray) -> dict[str, Any]:
    """Per position channel over the cycles `sel`: the RBF weight norm's largest and last value and how long after
    the first cycle it settled (stayed within RBF_SETTLED_FRACTION of the last value), s."""
    c = flight.cycles
    out: dict[str, Any] = {}
    for i, axis in enumerate("xyz"):
        w = c.weight_norm[sel, i]
        ok = np.isfinite(w)
        if not ok.any():
            continue
        t, w = c.t_s[sel][ok], w[ok]
        final = float(w[-1])
        off = np.flatnonzero(np.abs(w - final) > RBF_SETTLED_FRACTION * max(abs(final), 1e-9))
        out[f"rbf_{axis}_weight_norm_max"] = _r(float(w.max()))
        out[f"rbf_{axis}_weight_norm_final"] = _r(final)
        out[f"rbf_{axis}_settled_s"] = _r(float((t[off[-1] + 1] if len(off) else t[0]) - t[0]), 3)
    return out


def _timing(flight: Flight) -> dict[str, Any]:
    tm = flight.timing
    if len(tm) == 0:
        return {}
    c = flight.cycles
    # period and jitter while the loop streams setpoints (before, the loop waits on a link that may idle)
    streaming = c.setpoint_sent if len(c) == len(tm) else np.ones(len(tm), dtype=bool)
    if not streaming.any():
        streaming = np.ones(len(tm), dtype=bool)
    period, compute, latency = tm[streaming, 0], _finite(tm[:, 1]), _finite(tm[:, 2])
    nominal = flight.config.control.period_s if flight.config is not None else float(np.median(period))
    wall = np.diff(flight.cycle_wall_s)[streaming[1:] & streaming[:-1]]

    def ms(v: float | None) -> float | None:
        return None if v is None else round(1e3 * v, 3)

    return {
        "period_nominal_ms": ms(nominal),
        "period_jitter_ms": ms(float(np.std(period))),
        "period_error_max_ms": ms(float(np.max(np.abs(period - nominal)))),
        "period_wall_p50_ms": ms(percentile(wall.tolist(), 50)),
        "period_wall_p99_ms": ms(percentile(wall.tolist(), 99)),
        "compute_p50_ms": ms(percentile(compute.tolist(), 50)),
        "compute_p99_ms": ms(percentile(compute.tolist(), 99)),
        "latency_p50_ms": ms(percentile(latency.tolist(), 50)),
        "latency_p99_ms": ms(percentile(latency.tolist(), 99)),
        "overruns": int(np.nanmax(tm[:, 3])) if np.isfinite(tm[:, 3]).any() else 0,
        **_loop_delay(c),
    }


def _loop_delay(c: Cycles) -> dict[str, Any]:
    """The setpoints' round trip while the loop streamed (ms): its median, 99th percentile and largest; None where
    the flight measured none (an older log, no echo)."""
    d = sorted(_finite(c.loop_delay_s[c.setpoint_sent]).tolist()) if len(c) else []
    p50, p99 = percentile(d, 50), percentile(d, 99)
    return {
        "loop_delay_p50_ms": None if p50 is None else round(1e3 * p50, 3),
        "loop_delay_p99_ms": None if p99 is None else round(1e3 * p99, 3),
        "loop_delay_max_ms": round(1e3 * d[-1], 3) if d else None,
    }


def _missing(seq: np.ndarray) -> int:
    steps = np.diff(seq) % 256
    return int(np.maximum(steps - 1, 0).sum())  # a repeated number (step 0) is a duplicate, not a loss


def frames_lost(rx_seq: Mapping[tuple[int, int], np.ndarray], order: Mapping[tuple[int, int], np.ndarray]) -> int:
    """Frames lost on the link, from MAVLink sequence numbers. A sender counts per link (ArduPilot, the SITL: one
    counter for all its components) or per component (separate MAVLink senders): per system, the smaller count.
    `order` gives each stream's frames' places in the receive order, to interleave the components of one system."""
    total = 0
    for system in sorted({k[0] for k in rx_seq}):
        keys = [k for k in rx_seq if k[0] == system]
        per_component = sum(_missing(rx_seq[k]) for k in keys)
        place = np.concatenate([order[k] for k in keys])
        seq = np.concatenate([rx_seq[k] for k in keys])[np.argsort(place)]
        total += min(per_component, _missing(seq))
    return total


def _link(flight: Flight) -> dict[str, Any]:
    """Frames lost (from MAVLink sequence numbers), stale intervals of the autopilot, rejected frames."""
    received = sum(len(v) for v in flight.rx_seq.values())
    lost = frames_lost(flight.rx_seq, flight.rx_order)
    stale, gap_max = 0, 0.0
    for key, t in flight.rx_mono_s.items():
        if key[1] == 1 and len(t) > 1:  # the autopilot itself: its silences are what the supervisor calls stale
            gaps = np.diff(t)
            stale += int((gaps > STALE_GAP_S).sum())
            gap_max = max(gap_max, float(gaps.max()))
    return {
        "link_frames_received": received,
        "link_frames_lost": lost,
        "link_loss_pct": _r(100.0 * lost / (received + lost), 3) if received + lost else None,
        "link_stale_intervals": stale,
        "link_gap_max_s": _r(gap_max, 3),
        "link_rejected_frames": flight.rx_rejected,
        "link_non_finite_frames": flight.rx_non_finite,
    }


def _servo(flight: Flight) -> dict[str, Any]:
    """|output - command| of the arm servo (us), each output against the last command sent SERVO_LAG_S before."""
    cmd, outp = flight.servo_commands, flight.servo_outputs
    if len(cmd) == 0 or len(outp) == 0:
        return {"servo_tracking_max_us": None}
    outp = outp[np.isfinite(outp[:, 1]) & (outp[:, 1] > 0.0)]  # 0 = output not driven yet
    idx = np.searchsorted(cmd[:, 0], outp[:, 0] - SERVO_LAG_S, side="right") - 1
    ok = idx >= 0
    err = np.abs(outp[ok, 1] - cmd[idx[ok], 1])
    return {
        "servo_tracking_max_us": _r(float(err.max()), 1) if len(err) else None,
        "servo_tracking_mean_us": _r(float(err.mean()), 1) if len(err) else None,
    }


def _events(flight: Flight) -> dict[str, Any]:
    phases = [
        {"t_s": round(float(p["t_vehicle_s"]), 3), "phase": p["phase"], "why": p.get("why", "")}
        for p in flight.phase_changes
    ]
    safety = [
        {
            "t_s": round(float(e["t_vehicle_s"]), 3),
            "cause": e["cause"],
            "message": e["message"],
            "phase": e.get("phase"),
        }
        for e in flight.safety_events
    ]
    aborts = safety + mission_aborts(ended_early(phases), safety)
    return {"phase_log": phases, "safety_events": safety, "aborts": aborts, "abort_count": len(aborts)}


def _configuration(flight: Flight) -> dict[str, Any]:
    md = flight.metadata
    cfg = md.get("config", {})
    version = md.get("version", {})
    return {
        "config_file": cfg.get("file_name"),
        "config_yaml": cfg.get("yaml"),
        "config_understood": flight.config is not None,
        "version": dict(version),
    }


def review_metrics(flight: Flight) -> dict[str, Any]:
    """Every metric of one flight, as JSON-ready data (see the module docstring for the keys)."""
    c = flight.cycles
    source = force_source(flight)
    phases: dict[str, Any] = {}
    for name, _, _ in phase_segments(flight):
        if name not in phases:  # a phase flown twice (a retried approach) is scored over all its cycles
            phases[name] = _phase_metrics(flight, name, c.phase == name)
    if "hold" in phases:
        phases["hold"].update(_hold_response(flight, source))
        phases["hold"].update(_rbf(flight, c.phase == "hold"))
    flying = ~np.isin(c.phase, GROUND_PHASES)
    t_fly = c.t_s[flying]
    events = _events(flight)
    last = events["phase_log"][-1]["phase"] if events["phase_log"] else None
    span = float(t_fly[-1] - t_fly[0]) if len(t_fly) > 1 else 0.0
    tilt = _finite(c.tilt_rad[flying])
    return {
        "log": str(flight.path),
        "log_truncated": flight.truncated,
        "reviewed_to_s": _r(float(c.t_s[-1]), 3) if len(c) else None,
        "truth": bool(np.isfinite(c.truth_n).any()),
        "truth_ignored": flight.truth_ignored,
        "load_cell": bool(np.isfinite(c.load_cell_n).any()),
        "force_source": source,
        "last_phase": last,
        "mission_end": mission_end(events["phase_log"]),
        "flight_time_s": round(span, 2),
        "loop_rate_hz": round(int(flying.sum()) / span, 2) if span > 0 else None,
        "max_tilt_deg": _r(math.degrees(float(tilt.max())), 2) if len(tilt) else None,
        "tilt_saturated_s": _r(float(c.dt_s[c.tilt_limited].sum()), 3),
        "thrust_saturated_s": _r(float(c.dt_s[c.thrust_limited].sum()), 3),
        **_contact(flight, source),
        "phases": phases,
        **_rbf(flight, np.ones(len(c), dtype=bool)),
        **_timing(flight),
        **_link(flight),
        **_servo(flight),
        **events,
        **_configuration(flight),
    }


def flatten(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    """The numeric metrics at dotted keys (`phases.hold.force_error_max_n`), for comparisons."""
    out: dict[str, float] = {}
    for k, v in metrics.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{key}."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[key] = float(v)
    return out

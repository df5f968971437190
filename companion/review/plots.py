"""The review's PNG plots (matplotlib, imported here only: `uam review --json` does not load it)."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from companion.review.load import Flight
from companion.review.metrics import phase_segments

_SHADED = {
    "contact": "#fde9c8",
    "ramp": "#fcd9a0",
    "hold": "#c9e7c5",
    "release": "#d9d2ef",
    "abort": "#f6b8b8",
    "pilot": "#f6b8b8",
    "link_lost": "#f6b8b8",
}


def _shade_phases(ax: Any, flight: Flight, label: bool) -> None:
    t = flight.cycles.t_s
    for name, i, j in phase_segments(flight):
        color = _SHADED.get(name)
        if color is None:
            continue
        t1 = t[j] if j < len(t) else t[-1]
        ax.axvspan(t[i], t1, color=color, alpha=0.8, lw=0, zorder=0)
        if label:
            mid = (t[i] + t1) / 2
            ax.text(mid, 0.98, name, transform=ax.get_xaxis_transform(), ha="center", va="top", fontsize=8, zorder=5)


def _contact_window(flight: Flight) -> tuple[float, float] | None:
    c = flight.cycles
    sel = np.flatnonzero(np.isin(c.phase, ("contact", "ramp", "hold", "release")))
    if len(sel) == 0:
        return None
    t0, t1 = c.t_s[sel[0]], c.t_s[sel[-1]]
    return t0 - 2.0, t1 + 2.0


def _y_range(ax: Any, window: tuple[float, float]) -> tuple[float, float]:
    """The y range of the lines' points inside the x window, with a margin (room for the phase names on top)."""
    lo, hi = math.inf, -math.inf
    for line in ax.get_lines():
        x, y = (np.asarray(v, dtype=float) for v in line.get_data())
        y = y[(x >= window[0]) & (x <= window[1]) & np.isfinite(y)]
        if len(y):
            lo, hi = min(lo, float(y.min())), max(hi, float(y.max()))
    if not math.isfinite(lo):
        return (-1.0, 1.0)
    pad = 0.08 * max(hi - lo, 1e-3)
    return (lo - pad, hi + 2.5 * pad)


def _force(ax: Any, flight: Flight) -> None:
    c = flight.cycles
    ax.plot(c.t_s, c.force_ref_n, "k--", lw=1.5, label="commanded profile")
    for col, name, style in (
        (c.truth_n, "ground truth", "C0-"),
        (c.load_cell_n, "load cell", "C2-"),
        (c.force_estimate_n, "on-board estimate", "C1-"),
    ):
        if np.isfinite(col).any():
            ax.plot(c.t_s, col, style, lw=1.0, label=name)
    ax.set_ylabel("normal force [N]")
    ax.set_title("Contact force against the commanded profile (phases shaded)")
    ax.legend(loc="upper left", fontsize=8)


def _error(ax: Any, flight: Flight) -> None:
    c = flight.cycles
    for col, name, style in (
        (c.truth_n, "truth - profile", "C0-"),
        (c.load_cell_n, "load cell - profile", "C2-"),
        (c.force_estimate_n, "estimate - profile", "C1-"),
    ):
        err = col - c.force_ref_n
        err[~np.isin(c.phase, ("contact", "ramp", "hold", "release"))] = math.nan
        if np.isfinite(err).any():
            ax.plot(c.t_s, err, style, lw=1.0, label=name)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_ylabel("force error [N]")
    ax.set_title("Force error in contact (measured - commanded)")
    ax.legend(loc="upper left", fontsize=8)


def _attitude(ax: Any, flight: Flight) -> None:
    c = flight.cycles
    for i, (name, color) in enumerate((("roll", "C0"), ("pitch", "C1"), ("yaw", "C2"))):
        ax.plot(c.t_s, np.degrees(c.euler_rad[:, i]), color=color, lw=1.0, label=f"{name} measured")
        ax.plot(c.t_s, np.degrees(c.attitude_target_rad[:, i]), color=color, lw=0.8, ls="--", label=f"{name} target")
    ax.plot(c.t_s, np.degrees(c.tilt_rad), "k", lw=0.8, alpha=0.6, label="tilt")
    ax.set_ylabel("angle [deg]")
    ax.set_title("Attitude (mission frame): measured and commanded")
    ax.legend(loc="upper left", fontsize=7, ncol=4)


def _thrust(ax: Any, flight: Flight) -> None:
    c = flight.cycles
    ax.plot(c.t_s, c.thrust_n, "C3", lw=1.0, label="commanded thrust")
    sat = c.thrust_limited | c.tilt_limited
    if sat.any():
        ax.plot(c.t_s[sat], c.thrust_n[sat], "rx", ms=3, label="thrust or tilt saturated")
    ax.set_ylabel("thrust [N]")
    ax2 = ax.twinx()
    ax2.plot(c.t_s, c.throttle, "C7", lw=0.8, alpha=0.7, label="throttle")
    ax2.set_ylabel("throttle [0..1]")
    ax.set_title("Thrust and throttle")
    ax.legend(loc="upper left", fontsize=8)
    ax2.legend(loc="upper right", fontsize=8)


def _arm(ax: Any, flight: Flight) -> None:
    c = flight.cycles
    ax.plot(c.t_s, np.degrees(c.arm_target_rad), "C4", lw=1.2, label="arm joint target")
    ax.set_ylabel("arm angle [deg]")
    ax.set_title("Arm joint")
    ax.legend(loc="upper left", fontsize=8)


def _timeline(flight: Flight, draw: Callable[[Any, Flight], None], zoom: bool, out: Path) -> Path:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4.2))
    fig.subplots_adjust(left=0.07, right=0.93, top=0.92, bottom=0.12)
    draw(ax, flight)
    ax.set_xlabel("vehicle time [s]")
    ax.grid(True, alpha=0.3)
    window = _contact_window(flight) if zoom else None
    if window is not None:
        ax.set_xlim(*window)
        ax.set_ylim(*_y_range(ax, window))
    _shade_phases(ax, flight, label=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _timing(flight: Flight, out: Path) -> Path:
    import matplotlib.pyplot as plt

    tm = flight.timing
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.6))
    fig.subplots_adjust(left=0.06, right=0.98, top=0.88, bottom=0.15, wspace=0.3)
    for ax, col, name in (
        (axes[0], tm[:, 1], "compute time [ms]"),
        (axes[1], tm[:, 2], "receive-to-send latency [ms]"),
        (axes[2], np.diff(flight.cycle_wall_s), "cycle period, wall clock [ms]"),
    ):
        v = 1e3 * col[np.isfinite(col)]
        if len(v):
            p50, p99, top = np.percentile(v, (50, 99, 99.8))
            ax.hist(np.minimum(v, top), bins=50, range=(0.0, max(top, 1e-3)), color="C0")
            ax.axvline(p50, color="C2", ls="--", label=f"p50 {p50:.2f} ms")
            ax.axvline(p99, color="C3", ls="--", label=f"p99 {p99:.2f} ms")
            ax.set_yscale("symlog", linthresh=10)
            ax.legend(fontsize=8, title=f"max {v.max():.1f} ms (last bin: >= p99.8)", title_fontsize=7)
        ax.set_xlabel(name)
        ax.set_ylabel("cycles")
    fig.suptitle("Control timing")
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def write_plots(flight: Flight, out_dir: Path) -> list[Path]:
    """Write the plots as PNG files into out_dir; returns their paths in reading order."""
    import matplotlib

    matplotlib.use("Agg")
    if len(flight.cycles) == 0:
        return []
    return [
        _timeline(flight, _force, True, out_dir / "force.png"),
        _timeline(flight, _error, True, out_dir / "force_error.png"),
        _timeline(flight, _attitude, False, out_dir / "attitude.png"),
        _timeline(flight, _thrust, False, out_dir / "thrust.png"),
        _timeline(flight, _arm, False, out_dir / "arm_angle.png"),
        _timing(flight, out_dir / "timing.png"),
    ]

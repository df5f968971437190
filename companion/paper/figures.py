"""PNG figures matching the paper's Figs. 6-16 (both controllers overlaid) and the time series."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from companion.paper.scenario import COLUMNS, RunResult

# (file stem, paper figure, column, reference column, y label, scale)
FIGURES = (
    ("fig06_x", "Fig. 6", "x_m", "x_d_m", "x (m)", 1.0),
    ("fig07_y", "Fig. 7", "y_m", "y_d_m", "y (m)", 1.0),
    ("fig08_z", "Fig. 8", "z_m", "z_d_m", "z (m)", 1.0),
    ("fig09_roll", "Fig. 9", "roll_rad", "roll_d_rad", "roll phi (deg)", 57.29577951308232),
    ("fig10_pitch", "Fig. 10", "pitch_rad", "pitch_d_rad", "pitch theta (deg)", 57.29577951308232),
    ("fig11_yaw", "Fig. 11", "yaw_rad", "yaw_d_rad", "yaw psi (deg)", 57.29577951308232),
    ("fig12_u1", "Fig. 12", "u1_n", None, "u1 thrust (N)", 1.0),
    ("fig13_u2", "Fig. 13", "u2", None, "u2 roll input (N m with r = 1 m)", 1.0),
    ("fig14_u3", "Fig. 14", "u3", None, "u3 pitch input (N m with r = 1 m)", 1.0),
    ("fig15_u4", "Fig. 15", "u4_nm", None, "u4 yaw torque (N m)", 1.0),
    ("fig16_force", "Fig. 16", "force_n", "force_d_n", "contact force (N)", 1.0),
)


def write_series(runs: Mapping[str, RunResult], out_dir: Path) -> list[Path]:
    """One NPZ per run (every column of `scenario.COLUMNS`, SI units as in the names)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for key, res in runs.items():
        path = out_dir / f"series_{key.replace('/', '_')}.npz"
        np.savez_compressed(path, **{c: res.series[c] for c in COLUMNS})
        paths.append(path)
    return paths


def write_figures(runs: Mapping[str, RunResult], out_dir: Path, title: str) -> list[Path]:
    """One PNG per paper figure, each run overlaid (with its reference dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for stem, fig_name, col, ref_col, ylabel, scale in FIGURES:
        with_error = col == "force_n"  # the force errors are far below the plot's resolution
        if with_error:
            fig, (ax, ax_err) = plt.subplots(2, 1, figsize=(7.0, 5.4), dpi=110, sharex=True)
        else:
            fig, ax = plt.subplots(figsize=(7.0, 3.6), dpi=110)
        for i, (key, res) in enumerate(runs.items()):
            s = res.series
            label = key.split("/")[-1].upper()
            ax.plot(s["t_s"], s[col] * scale, lw=1.0, color=f"C{i}", label=label)
            if ref_col is not None and i == 0:
                ax.plot(s["t_s"], s[ref_col] * scale, "k--", lw=0.9, label="reference")
            if with_error:
                ax_err.plot(s["t_s"], s["force_n"] - s["force_d_n"], lw=0.8, color=f"C{i}", label=label)
        if with_error:
            ax_err.set_xlabel("time (s)")
            ax_err.set_ylabel("force error (N)")
            ax_err.grid(True, alpha=0.3)
            ax_err.legend(fontsize=8)
        if not with_error:
            ax.set_xlabel("time (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{fig_name}: {ylabel.split(' (')[0]} — {title}", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out_dir / f"{stem}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths

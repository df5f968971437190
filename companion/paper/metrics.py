"""Figures of merit of one run, and the paper's claims set against ours (SPEC section 6)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from companion.paper.scenario import BOUND_LIMITS, Z_REACH_TOLERANCE_M, RunResult


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _phase_force(run: RunResult, phase: str) -> dict[str, float | None]:
    s = run.series
    mask = run.phase_mask(phase)  # type: ignore[arg-type]
    err = s["force_n"][mask] - s["force_d_n"][mask]
    if err.size == 0:
        return {"force_error_max_n": None, "force_error_rms_n": None, "force_mean_n": None, "samples": 0}
    err = np.where(np.isfinite(err), err, np.inf)
    return {
        "force_error_max_n": _finite_or_none(float(np.max(np.abs(err)))),
        "force_error_rms_n": _finite_or_none(float(np.sqrt(np.mean(err * err)))),
        "force_mean_n": _finite_or_none(float(np.mean(s["force_n"][mask]))),
        "samples": int(err.size),
    }


def z_reach_time_s(run: RunResult, tolerance_m: float = Z_REACH_TOLERANCE_M) -> float | None:
    """Earliest time after which |z - z_d| stays within `tolerance_m` to the end; None if never."""
    s = run.series
    outside = np.abs(s["z_m"] - s["z_d_m"]) > tolerance_m
    if run.diverged is not None:
        return None
    if not outside.any():
        return 0.0
    last = int(np.nonzero(outside)[0][-1])
    if last + 1 >= outside.size:
        return None
    return float(s["t_s"][last + 1])


def contact_lost_s(run: RunResult, min_force_n: float = 0.5) -> float | None:
    """First time the true contact force is zero while the planner asks for at least `min_force_n`;
    None if contact was kept (or the target gives no reaction, where there is no contact to lose)."""
    if not run.scenario.has_reaction:
        return None
    s = run.series
    lost = (s["force_d_n"] >= min_force_n) & (s["force_n"] <= 0.0)
    idx = np.nonzero(lost)[0]
    return float(s["t_s"][idx[0]]) if idx.size else None


def contact_lost_total_s(run: RunResult, min_force_n: float = 0.5) -> float:
    """Total time without contact while the planner asks for at least `min_force_n`."""
    if not run.scenario.has_reaction or run.series["t_s"].size < 2:
        return 0.0
    s = run.series
    lost = (s["force_d_n"] >= min_force_n) & (s["force_n"] <= 0.0)
    return float(np.count_nonzero(lost) * (s["t_s"][1] - s["t_s"][0]))


def run_metrics(run: RunResult) -> dict[str, Any]:
    s = run.series
    t = s["t_s"]
    errs = {
        "x": s["x_m"] - s["x_d_m"],
        "y": s["y_m"] - s["y_d_m"],
        "z": s["z_m"] - s["z_d_m"],
        "roll": s["roll_rad"] - s["roll_d_rad"],
        "pitch": s["pitch_rad"] - s["pitch_d_rad"],
        "yaw": s["yaw_rad"] - s["yaw_d_rad"],
    }
    units = {"x": "m", "y": "m", "z": "m", "roll": "rad", "pitch": "rad", "yaw": "rad"}
    error_max = {f"{k}_error_max_{units[k]}": float(np.max(np.abs(v))) for k, v in errs.items()}
    completed = run.diverged is None
    bounded = {
        k: bool(completed or k not in ("z", "pitch", "yaw", "x")) and float(np.max(np.abs(v))) <= BOUND_LIMITS[k]
        for k, v in errs.items()
    }
    if not run.scenario.has_reaction:
        bounded.pop("x")  # x drifts by design without a reaction (the paper's Fig. 6)
    torque = {}
    for key in ("u2", "u3", "u4_nm"):
        a = np.abs(s[key])
        torque[key.split("_")[0]] = {"peak_abs": float(a.max()), "mean_abs": float(a.mean())}
    chatter = {
        "u1_mean_abs_step_n": float(np.mean(np.abs(np.diff(s["u1_n"])))) if t.size > 1 else 0.0,
        "u3_mean_abs_step": float(np.mean(np.abs(np.diff(s["u3"])))) if t.size > 1 else 0.0,
    }
    return {
        "diverged": run.diverged,
        "contact_lost_s": contact_lost_s(run),
        "contact_lost_total_s": contact_lost_total_s(run),
        "completed_s": float(t[-1]) if t.size else 0.0,
        "ramp": _phase_force(run, "ramp"),
        "hold": _phase_force(run, "hold"),
        "z_reach_time_s": z_reach_time_s(run),
        "torque": torque,
        "chatter": chatter,
        "errors": error_max,
        "roll_rms_rad": float(np.sqrt(np.mean(s["roll_rad"] ** 2))),
        "y_rms_m": float(np.sqrt(np.mean(errs["y"] ** 2))),
        "x_final_drift_m": float(errs["x"][-1]),
        "bounded": bounded,
        "weights_final_norm": {
            "z": float(s["weights_z_norm"][-1]),
            "pitch": float(s["weights_pitch_norm"][-1]),
        },
    }


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0.0 or not (math.isfinite(a) and math.isfinite(b)):
        return None
    return a / b


def torque_ratios(rbf: dict[str, Any], plain: dict[str, Any]) -> dict[str, float | None]:
    return {
        f"{k}_mean_abs_rbfnn_over_ngftsmc": _ratio(rbf["torque"][k]["mean_abs"], plain["torque"][k]["mean_abs"])
        for k in ("u2", "u3", "u4")
    }


def claims(rbf: dict[str, Any], plain: dict[str, Any], ratios: dict[str, float | None]) -> list[dict[str, Any]]:
    """Each of the paper's simulation claims, its figure, ours, and whether it holds here."""

    def lt(a: float | None, b: float | None) -> bool | None:
        return None if a is None or b is None else a < b

    per_axis = [ratios[f"{k}_mean_abs_rbfnn_over_ngftsmc"] for k in ("u2", "u3", "u4")]
    torque_holds = None if any(r is None for r in per_axis) else all(r < 0.5 for r in per_axis)  # type: ignore[operator]
    zr, zp = rbf["z_reach_time_s"], plain["z_reach_time_s"]
    # both 0: z never left its band, so there is no reach time to compare
    z_holds = None if (zr == 0.0 and zp == 0.0) else lt(zr, zp)
    return [
        {
            "claim": "ramp force error: RBFNN smaller than NGFTSMC",
            "paper": "0.002 N vs 0.017 N",
            "ours": [rbf["ramp"]["force_error_max_n"], plain["ramp"]["force_error_max_n"]],
            "holds": lt(rbf["ramp"]["force_error_max_n"], plain["ramp"]["force_error_max_n"]),
        },
        {
            "claim": "z reaches its reference sooner with RBFNN",
            "paper": "0.03 s vs 0.04 s",
            "ours": [zr, zp],
            "holds": z_holds,
        },
        {
            "claim": "torque output u2-u4 about 1/6 of NGFTSMC's (judged: each mean ratio below 0.5)",
            "paper": "ratio ~0.17",
            "ours": per_axis,
            "holds": torque_holds,
        },
        {
            "claim": "roll smoother with the network",
            "paper": "smaller roll variation",
            "ours": [rbf["roll_rms_rad"], plain["roll_rms_rad"]],
            # an unbounded roll is not "smoother" or rougher: not judged unless both stayed bounded
            "holds": lt(rbf["roll_rms_rad"], plain["roll_rms_rad"])
            if rbf["bounded"]["roll"] and plain["bounded"]["roll"]
            else None,
        },
        {
            "claim": "hold phase: RBFNN error smaller",
            "paper": "converges faster, insensitive to disturbance",
            "ours": [rbf["hold"]["force_error_max_n"], plain["hold"]["force_error_max_n"]],
            "holds": lt(rbf["hold"]["force_error_max_n"], plain["hold"]["force_error_max_n"]),
        },
    ]

"""`uam paper`: the paper's simulation study reproduced side by side (SPEC sections 4-6)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

from companion.extras import missing
from companion.paper.controller import CONTROLLER_METHODS, LATERAL_MODES
from companion.paper.metrics import claims, torque_ratios
from companion.paper.scenario import BOUND_LIMITS, MAX_PLANT_STEP_S, Scenario
from companion.paper.study import SWEEP_PERIODS_S, Task, comparison_tasks, default_jobs, run_tasks
from companion.progress import on_terminal

DESCRIPTION = (
    "Reproduce the paper's simulation study (Sec. 5.1): Table 1 vehicle, Table 2 gains, 30 deg slope, "
    "force ramp 0-10 N over 0-2 s and hold to 4 s, the paper's random + sinusoidal disturbances, both "
    "controllers (NGFTSMC with RBF estimate, plain NGFTSMC) on identical disturbance sequences. Prints the "
    "paper's claims beside our figures; also runs the physical planner against a target that pushes back."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--dt",
        type=float,
        default=1e-4,
        metavar="S",
        help="controller period in s, output held between steps (default 1e-4)",
    )
    p.add_argument(
        "--scenario",
        choices=("paper", "physical", "both"),
        default="both",
        help="paper: Eq. 6 planner, force from pitch by Eq. 5, no reaction (as the paper); "
        "physical: a stiff frictionless plane pushes back, both planner formulas; "
        "both (default)",
    )
    p.add_argument("--seed", type=int, default=1, help="seed of the disturbance generator (default 1)")
    p.add_argument(
        "--lateral",
        choices=LATERAL_MODES,
        default="eq29",
        help="eq29: desired roll from the y loop by Eq. 29 (the paper, default); level: roll held level, y open loop",
    )
    p.add_argument(
        "--z0-offset-m",
        type=float,
        default=0.0,
        metavar="M",
        help="start this far from the reference altitude (default 0: hovering on it, as the paper)",
    )
    p.add_argument(
        "--ngftsmc-knows-disturbance",
        action="store_true",
        help="give the plain NGFTSMC's equivalent control the true disturbance (Eq. 13 as printed)",
    )
    p.add_argument(
        "--sweep-dt",
        action="store_true",
        help="repeat the comparison over loop periods 1e-5 .. 2e-3 s and 1e-2 s (a few minutes)",
    )
    p.add_argument("--out", type=Path, metavar="DIR", help="write time series (NPZ) and PNG figures (Figs. 6-16)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--jobs", type=int, default=default_jobs(), help="parallel simulation processes")


def _scenario(args: argparse.Namespace, **kw: Any) -> Scenario:
    base: dict[str, Any] = dict(
        dt_s=args.dt,
        seed=args.seed,
        lateral=args.lateral,
        z0_offset_m=args.z0_offset_m,
        ngftsmc_knows_disturbance=args.ngftsmc_knows_disturbance,
    )
    base.update(kw)
    return Scenario(**base)


def build_report(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run everything asked for. Returns (JSON-able report, runs kept for --out)."""
    keep = args.out is not None
    tasks: list[Task] = []
    paper_sc = _scenario(args, name="paper", formula="paper")
    level_too = args.lateral == "eq29" and args.scenario in ("paper", "both")
    if args.scenario in ("paper", "both"):
        tasks += comparison_tasks(paper_sc, "paper", keep)
    if level_too:  # the same study with roll held level: what the controllers do where Eq. 29 fails
        tasks += comparison_tasks(dataclasses.replace(paper_sc, lateral="level"), "paper-level", False)
    if args.scenario in ("physical", "both"):
        for formula in ("physical", "paper"):
            sc = _scenario(args, name="physical", formula=formula, disturbance=False)
            tasks += comparison_tasks(sc, f"physical-{formula}", keep)
        sc = _scenario(args, name="physical", formula="physical", disturbance=True)
        tasks += comparison_tasks(sc, "physical-physical-disturbed", False)
    if args.sweep_dt:
        for dt in SWEEP_PERIODS_S:
            tasks += comparison_tasks(_scenario(args, name="paper", formula="paper", dt_s=dt), f"sweep-{dt:g}", False)
    results = run_tasks(tasks, max(1, args.jobs), show_progress=on_terminal(args.json))
    by_key = {r.task.key: r for r in results}
    report: dict[str, Any] = {"scenario": _describe(paper_sc)}
    if args.scenario in ("paper", "both"):
        ctrl = {m: by_key[f"paper/{m}"].metrics for m in CONTROLLER_METHODS}
        ratios = torque_ratios(ctrl["rbfnn"], ctrl["ngftsmc"])
        report["controllers"] = ctrl
        report["torque_ratios"] = ratios
        report["claims"] = claims(ctrl["rbfnn"], ctrl["ngftsmc"], ratios)
    if level_too:
        lvl = {m: by_key[f"paper-level/{m}"].metrics for m in CONTROLLER_METHODS}
        lvl_ratios = torque_ratios(lvl["rbfnn"], lvl["ngftsmc"])
        report["lateral_level"] = {
            "controllers": lvl,
            "torque_ratios": lvl_ratios,
            "claims": claims(lvl["rbfnn"], lvl["ngftsmc"], lvl_ratios),
        }
    if args.scenario in ("physical", "both"):
        phys: dict[str, Any] = {}
        for key in ("physical-physical", "physical-paper", "physical-physical-disturbed"):
            phys[key.removeprefix("physical-")] = {
                m: _physical_summary(by_key[f"{key}/{m}"].metrics) for m in CONTROLLER_METHODS
            }
        report["physical"] = phys
    if args.sweep_dt:
        report["sweep"] = _sweep(by_key)
    report["findings"] = findings(report)
    runs = {r.task.key: r.result for r in results if r.result is not None}
    return report, runs


def _describe(sc: Scenario) -> dict[str, Any]:
    return {
        "loop_period_s": sc.dt_s,
        "plant_step_s": sc.dt_s / max(1, math.ceil(sc.dt_s / MAX_PLANT_STEP_S - 1e-9)),
        "duration_s": sc.duration_s,
        "ramp_s": sc.ramp_s,
        "force_n": sc.force_n,
        "inclination_deg": sc.inclination_deg,
        "seed": sc.seed,
        "lateral": sc.lateral,
        "z0_offset_m": sc.z0_offset_m,
        "ngftsmc_knows_disturbance": sc.ngftsmc_knows_disturbance,
        "disturbance": "position 10 rand + 10 cos(0.1 t) m/s^2, attitude 5 rand + 5 sin(0.1 t) rad/s^2, "
        "rand uniform [0,1) per axis, redrawn every 1e-4 s",
    }


def _physical_summary(m: dict[str, Any]) -> dict[str, Any]:
    return {
        "hold_force_mean_n": m["hold"]["force_mean_n"],
        "ramp": m["ramp"],
        "hold": m["hold"],
        "diverged": m["diverged"],
        "contact_lost_s": m["contact_lost_s"],
        "contact_lost_total_s": m["contact_lost_total_s"],
        "completed_s": m["completed_s"],
        "x_error_max_m": m["errors"]["x_error_max_m"],
    }


def _sweep(by_key: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {
        "periods_s": list(SWEEP_PERIODS_S),
        "controllers": {},
        "largest_bounded_period_s": {},
    }
    for m in CONTROLLER_METHODS:
        rows = []
        largest = None
        for dt in SWEEP_PERIODS_S:
            met = by_key[f"sweep-{dt:g}/{m}"].metrics
            bounded = met["diverged"] is None
            rows.append(
                {
                    "dt_s": dt,
                    "bounded": bounded,
                    "diverged": met["diverged"],
                    "roll_bounded": met["bounded"]["roll"],
                    "ramp": met["ramp"],
                    "hold": met["hold"],
                    "z_reach_time_s": met["z_reach_time_s"],
                    "torque": met["torque"],
                    "chatter": met["chatter"],
                }
            )
            if bounded:
                largest = dt
        out["controllers"][m] = rows
        out["largest_bounded_period_s"][m] = largest
    # each of the paper's claims, judged at every period where both controllers stayed bounded
    holds_at: dict[str, list[float]] = {}
    undecided_at: dict[str, list[float]] = {}
    judged_at: list[float] = []
    for dt in SWEEP_PERIODS_S:
        r, p = (by_key[f"sweep-{dt:g}/{m}"].metrics for m in CONTROLLER_METHODS)
        if r["diverged"] is not None or p["diverged"] is not None:
            continue
        judged_at.append(dt)
        for c in claims(r, p, torque_ratios(r, p)):
            holds_at.setdefault(c["claim"], [])
            undecided_at.setdefault(c["claim"], [])
            if c["holds"]:
                holds_at[c["claim"]].append(dt)
            elif c["holds"] is None:
                undecided_at[c["claim"]].append(dt)
    out["claims_judged_at_periods_s"] = judged_at
    out["claim_holds_at_periods_s"] = holds_at
    out["claim_undecided_at_periods_s"] = undecided_at
    return out


def _g(x: Any, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        if not math.isfinite(x):
            return str(x)
        return f"{x:.{digits}g}"
    return str(x)


def findings(report: dict[str, Any]) -> list[str]:
    """Plain statements derived from the figures (nothing here is fixed in advance)."""
    out: list[str] = []
    ctrl = report.get("controllers")
    if ctrl:
        r, p = ctrl["rbfnn"], ctrl["ngftsmc"]
        for name, met in (("RBFNN", r), ("NGFTSMC", p)):
            stopped = met["diverged"]
            out.append(
                f"{name}: "
                + (f"diverged ({stopped})" if stopped else "z, pitch and yaw stayed bounded to the end")
                + f"; roll {'bounded' if met['bounded']['roll'] else 'NOT bounded'} "
                f"(max |roll - roll_d| {_g(met['errors']['roll_error_max_rad'])} rad, "
                f"limit {BOUND_LIMITS['roll']} rad)."
            )
        if not (r["bounded"]["roll"] and p["bounded"]["roll"]) and report["scenario"]["lateral"] == "eq29":
            out.append(
                "The lateral loop closed through Eq. 29 with Table 2 gains does not hold roll: the position gains "
                "turn millimetre y errors into |u_y| of hundreds of N, so the desired roll (Eq. 29) swings between "
                "the +-45 deg tilt limit and the roll loop chases a bang-bang command; rejecting the paper's mean "
                "lateral disturbance (about 15 m/s^2) would itself need about 57 deg of roll. z, pitch and the force "
                "barely couple to it (the altitude input gain carries 1/(cos phi cos theta)). "
                "`--lateral level` holds roll level instead and leaves y open loop."
            )
        out.append(
            "Ramp force error, max: RBFNN "
            + _g(r["ramp"]["force_error_max_n"])
            + " N, NGFTSMC "
            + _g(p["ramp"]["force_error_max_n"])
            + " N (paper: 0.002 vs 0.017 N)."
        )
        if r["z_reach_time_s"] == 0.0 and p["z_reach_time_s"] == 0.0:
            out.append(
                "Starting on the reference (the paper's stated initial hover), z never leaves the 1 mm band, so the "
                "paper's reach times (0.03 vs 0.04 s) have nothing to measure; try --z0-offset-m."
            )
    phys = report.get("physical")
    if phys:
        for formula in ("physical", "paper"):
            f_r = phys[formula]["rbfnn"]["hold_force_mean_n"]
            f_p = phys[formula]["ngftsmc"]["hold_force_mean_n"]
            out.append(
                f"Against a target that pushes back (no disturbance), the {formula} planner formula reaches "
                f"{_g(f_r)} N (RBFNN) / {_g(f_p)} N (NGFTSMC) in the hold, for 10 N asked."
            )
            for name, m in (("RBFNN", "rbfnn"), ("NGFTSMC", "ngftsmc")):
                d = phys[formula][m]
                if d["contact_lost_s"] is not None:
                    out.append(
                        f"With the {formula} formula and no disturbance, {name} lost contact at "
                        f"t={d['contact_lost_s']:.3f} s, {d['contact_lost_total_s']:.3f} s in all while the ramp "
                        "asked for force: x is open loop in the paper's split, the arm base moves with pitch "
                        "(d sin theta), and only the contact and the thrust's x part move the vehicle."
                    )
        dist = phys["physical-disturbed"]
        for name, m in (("RBFNN", "rbfnn"), ("NGFTSMC", "ngftsmc")):
            d = dist[m]
            if d["contact_lost_s"] is not None:
                out.append(
                    f"With the paper's disturbance and a real target, {name} lost contact at "
                    f"t={d['contact_lost_s']:.3f} s (run stopped: {d['diverged'] or 'no'}). "
                    "In the paper's split the pitch is fixed by the planner and u_x is never applied, so nothing "
                    "holds the vehicle against a push away from the surface (mean 15 m/s^2 along -x)."
                )
    sweep = report.get("sweep")
    if sweep:
        lb = sweep["largest_bounded_period_s"]
        out.append(
            f"Largest loop period with z, pitch and yaw bounded: RBFNN {_g(lb['rbfnn'])} s, "
            f"NGFTSMC {_g(lb['ngftsmc'])} s."
        )
        judged = ", ".join(f"{d:g}" for d in sweep["claims_judged_at_periods_s"]) or "none"
        out.append(f"Claims judged across the loop periods where both controllers stayed bounded ({judged} s):")
        for claim, periods in sweep["claim_holds_at_periods_s"].items():
            undecided = sweep["claim_undecided_at_periods_s"][claim]
            where = "at " + ", ".join(f"{d:g} s" for d in periods) if periods else "at no period"
            extra = f" (could not be judged at {', '.join(f'{d:g} s' for d in undecided)})" if undecided else ""
            out.append(f"'{claim}' holds {where}{extra}.")
    return out


def _comparison_lines(ctrl: dict[str, Any], claim_list: list[dict[str, Any]]) -> list[str]:
    lines: list[str] = []
    r, p = ctrl["rbfnn"], ctrl["ngftsmc"]
    rows: list[tuple[str, str, Any, Any]] = [
        (
            "ramp force error max (N)",
            "0.002 / 0.017",
            r["ramp"]["force_error_max_n"],
            p["ramp"]["force_error_max_n"],
        ),
        ("ramp force error RMS (N)", "-", r["ramp"]["force_error_rms_n"], p["ramp"]["force_error_rms_n"]),
        ("hold force error max (N)", "-", r["hold"]["force_error_max_n"], p["hold"]["force_error_max_n"]),
        ("hold force error RMS (N)", "-", r["hold"]["force_error_rms_n"], p["hold"]["force_error_rms_n"]),
        ("time for z to reach ref (s)", "0.03 / 0.04", r["z_reach_time_s"], p["z_reach_time_s"]),
        ("max |z - z_d| (m)", "-", r["errors"]["z_error_max_m"], p["errors"]["z_error_max_m"]),
        (
            "max |pitch - pitch_d| (rad)",
            "-",
            r["errors"]["pitch_error_max_rad"],
            p["errors"]["pitch_error_max_rad"],
        ),
        (
            "max |yaw - yaw_d| (rad)",
            "-",
            r["errors"]["yaw_error_max_rad"],
            p["errors"]["yaw_error_max_rad"],
        ),
        (
            "max |roll - roll_d| (rad)",
            "-",
            r["errors"]["roll_error_max_rad"],
            p["errors"]["roll_error_max_rad"],
        ),
        ("roll RMS (rad)", "smoother w/ RBF", r["roll_rms_rad"], p["roll_rms_rad"]),
        ("y error RMS (m)", "smoother w/ RBF", r["y_rms_m"], p["y_rms_m"]),
        ("x drift at end (m)", "diverges", r["x_final_drift_m"], p["x_final_drift_m"]),
    ]
    for k in ("u2", "u3", "u4"):
        rows.append((f"peak |{k}|", "-", r["torque"][k]["peak_abs"], p["torque"][k]["peak_abs"]))
        rows.append((f"mean |{k}|", "~1/6 of NGFTSMC", r["torque"][k]["mean_abs"], p["torque"][k]["mean_abs"]))
    rows.append(
        (
            "chatter u1: mean |du1|/step (N)",
            "-",
            r["chatter"]["u1_mean_abs_step_n"],
            p["chatter"]["u1_mean_abs_step_n"],
        )
    )
    rows.append(
        (
            "chatter u3: mean |du3|/step",
            "-",
            r["chatter"]["u3_mean_abs_step"],
            p["chatter"]["u3_mean_abs_step"],
        )
    )
    rows.append(("diverged", "-", r["diverged"] or "no", p["diverged"] or "no"))
    w = (34, 18, 12, 12, 10)
    lines.append(f"{'figure':<{w[0]}}{'paper RBF/NGF':<{w[1]}}{'RBFNN':>{w[2]}}{'NGFTSMC':>{w[3]}}{'ratio':>{w[4]}}")
    for name, paper, a, b in rows:
        ratio = a / b if isinstance(a, float) and isinstance(b, float) and b != 0.0 else None
        lines.append(f"{name:<{w[0]}}{paper:<{w[1]}}{_g(a):>{w[2]}}{_g(b):>{w[3]}}{_g(ratio, 2):>{w[4]}}")
    lines.append("")
    lines.append("the paper's claims, here:")
    for c in claim_list:
        verdict = {True: "HOLDS", False: "DOES NOT HOLD", None: "n/a"}[c["holds"]]
        ours = c["ours"]
        ours_s = " / ".join(_g(x) for x in ours) if isinstance(ours, list) else _g(ours)
        lines.append(f"  {verdict:<14} {c['claim']} (paper: {c['paper']}; ours: {ours_s})")
    return lines


def format_text(report: dict[str, Any]) -> str:
    lines: list[str] = []
    sc = report["scenario"]
    lines.append("uam paper - the paper's simulation study (Sec. 5.1), Table 1 vehicle, Table 2 gains")
    lines.append(
        f"slope {sc['inclination_deg']:g} deg, force 0 -> {sc['force_n']:g} N over 0-{sc['ramp_s']:g} s, hold to "
        f"{sc['duration_s']:g} s; loop period {sc['loop_period_s']:g} s (output held), RK4 plant step "
        f"{sc['plant_step_s']:g} s; seed {sc['seed']}; lateral {sc['lateral']}"
    )
    lines.append(f"disturbance: {sc['disturbance']}")
    if report.get("controllers"):
        lines.append("")
        lines.append(
            f"paper scenario (lateral {sc['lateral']}): planner Eq. 6, force from the actual pitch by Eq. 5, "
            "target gives no reaction"
        )
        lines += _comparison_lines(report["controllers"], report["claims"])
    lvl = report.get("lateral_level")
    if lvl:
        lines.append("")
        lines.append(
            "the same with roll held level (--lateral level; y left open loop), where Eq. 29 does not hold roll:"
        )
        lines += _comparison_lines(lvl["controllers"], lvl["claims"])
    phys = report.get("physical")
    if phys:
        lines.append("")
        lines.append("physical scenario: a stiff frictionless plane pushes back; force = the plane's true reaction")
        lines.append(
            f"{'planner formula':<28}{'controller':<10}{'hold mean (N)':>14}{'hold err max':>14}"
            f"{'ramp err max':>14}  outcome"
        )
        labels = {
            "physical": "physical, no disturbance",
            "paper": "paper Eq. 6, no disturbance",
            "physical-disturbed": "physical, paper disturbance",
        }
        for key, label in labels.items():
            for m in CONTROLLER_METHODS:
                d = phys[key][m]
                lost = d["contact_lost_s"]
                outcome = (
                    f"contact lost at {lost:.3f} s ({d['contact_lost_total_s']:.3f} s in all)"
                    if lost is not None
                    else "contact kept"
                )
                if d["diverged"]:
                    outcome += f", stopped: {d['diverged']}"
                lines.append(
                    f"{label:<28}{m:<10}{_g(d['hold_force_mean_n']):>14}"
                    f"{_g(d['hold']['force_error_max_n']):>14}{_g(d['ramp']['force_error_max_n']):>14}  {outcome}"
                )
    sweep = report.get("sweep")
    if sweep:
        lines.append("")
        lines.append("loop-period sweep (paper scenario): bounded = z, pitch, yaw within limits to the end")
        lines.append(
            f"{'dt (s)':<9}"
            + "".join(
                f"{m + ' ' + col:>16}"
                for m in CONTROLLER_METHODS
                for col in ("bounded", "ramp max N", "hold max N", "mean|u3|")
            )
        )
        for i, dt in enumerate(sweep["periods_s"]):
            cells = []
            for m in CONTROLLER_METHODS:
                row = sweep["controllers"][m][i]
                cells += [
                    _g(row["bounded"]),
                    _g(row["ramp"]["force_error_max_n"]),
                    _g(row["hold"]["force_error_max_n"]),
                    _g(row["torque"]["u3"]["mean_abs"]),
                ]
            lines.append(f"{dt:<9g}" + "".join(f"{c:>12}" for c in cells))
    lines.append("")
    lines.append("findings:")
    lines.extend(f"  - {f}" for f in report["findings"])
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    try:
        _scenario(args)  # validate the options before simulating anything
    except ValueError as exc:
        print(f"uam paper: {exc}", file=sys.stderr)
        return 2
    if args.jobs < 1:
        print(f"uam paper: --jobs = {args.jobs}; allowed: 1 or more", file=sys.stderr)
        return 2
    if args.out is not None:  # before the simulations
        no_figures = missing("matplotlib", "--out (PNG figures)", "the printed study and --json need nothing more")
        if no_figures is not None:
            print(f"uam paper: {no_figures}", file=sys.stderr)
            return 2
    report, runs = build_report(args)
    if args.out is not None:
        from companion.paper.figures import write_figures, write_series

        paths = write_series(runs, args.out)
        for prefix, title in (
            ("paper", "paper scenario"),
            ("physical-physical", "physical target, physical planner"),
        ):
            sel = {k: v for k, v in runs.items() if k.startswith(prefix + "/")}
            if sel:
                paths += write_figures(sel, args.out / prefix, title)
        (args.out / "report.json").write_text(json.dumps(report, indent=2))
        report["written"] = [str(p) for p in paths] + [str(args.out / "report.json")]
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_text(report))
        if "written" in report:
            print(f"\nwrote {len(report['written'])} files to {args.out}")
    return 0

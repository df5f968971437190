"""`uam bench`: benchmarks that print figures (never timed tests; the machines are shared)."""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from typing import Any

DESCRIPTION = "Benchmarks. Each prints its figures; --json prints them as one JSON object with units in the keys."


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    c = sub.add_parser(
        "control",
        help="time per full control step (planner + 3 position + 3 attitude channels with RBF estimates)",
        description="Time one full control step of the contact-force controller on Python floats: planner, "
        "three position channels and three attitude channels, each with its RBF estimate and weight update. "
        "Goal: median at or under 50 us.",
    )
    c.add_argument("--steps", type=int, default=20000, help="timed steps (at least 10000; default 20000)")
    c.add_argument("--method", choices=("rbfnn", "ngftsmc"), default="rbfnn", help="controller (default rbfnn)")
    c.add_argument("--json", action="store_true", help="print the figures as JSON")
    c.set_defaults(func=bench_control_main)


def bench_control(steps: int, method: str = "rbfnn", warmup: int = 2000) -> dict[str, Any]:
    from companion.control.controller import ContactForceController, ControllerConfig
    from companion.control.loops import VehicleState
    from companion.control.model import VehicleParams
    from companion.control.planner import ContactSurface, ForcePlanner, ForceProfile

    vehicle = VehicleParams()
    planner = ForcePlanner(vehicle, ContactSurface(), ForceProfile())
    ctrl = ContactForceController(vehicle, planner, ControllerConfig(method=method))  # type: ignore[arg-type]
    dt = 0.01
    # States that wander around the reference, so no branch or cache sees the same input twice.
    n = steps + warmup
    states = []
    for k in range(n):
        t = k * dt
        sp = planner.setpoint(t % 4.0)
        a = 1e-3 * math.sin(0.7 * k)
        states.append(
            VehicleState(
                (sp.pos_m[0] + a, sp.pos_m[1] - a, sp.pos_m[2] + 0.5 * a),
                (0.01 * math.cos(0.3 * k), 0.0, -0.01 * math.sin(0.2 * k)),
                (0.5 * a, sp.pitch_rad + a, -a),
                (0.02 * math.sin(0.1 * k), 0.01, 0.0),
            )
        )
    timings = []
    clock = time.perf_counter_ns
    for k in range(n):
        st = states[k]
        t0 = clock()
        ctrl.step((k * dt) % 4.0, st, dt)
        t1 = clock()
        if k >= warmup:
            timings.append((t1 - t0) / 1000.0)
    timings.sort()
    median = statistics.median(timings)
    p99 = timings[min(len(timings) - 1, math.ceil(0.99 * len(timings)) - 1)]
    return {
        "method": method,
        "steps": len(timings),
        "step_median_us": median,
        "step_p99_us": p99,
        "step_mean_us": sum(timings) / len(timings),
        "steps_per_s": 1e6 / median,
        "goal_median_us": 50.0,
        "goal_met": median <= 50.0,
    }


def bench_control_main(args: argparse.Namespace) -> int:
    if args.steps < 10000:
        print(f"uam bench control: --steps = {args.steps}; allowed: 10000 or more", file=sys.stderr)
        return 2
    res = bench_control(args.steps, args.method)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"control step ({res['method']}: planner + 3 position + 3 attitude channels), {res['steps']} steps")
        print(
            f"  median {res['step_median_us']:.1f} us   p99 {res['step_p99_us']:.1f} us   "
            f"mean {res['step_mean_us']:.1f} us   {res['steps_per_s']:.0f} steps/s"
        )
        print(f"  goal: median <= {res['goal_median_us']:.0f} us: {'met' if res['goal_met'] else 'MISSED'}")
    return 0

"""`uam bench`: benchmarks that print figures (never timed tests; the machines are shared)."""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from companion.progress import Progress, on_terminal

DESCRIPTION = "Benchmarks. Each prints its figures; --json prints them as one JSON object with units in the keys."


def add_arguments(p: argparse.ArgumentParser, parents: Sequence[argparse.ArgumentParser] = ()) -> None:
    """The benches as subcommands of `p`; `parents` adds the command line's common flags to each."""
    sub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    c = sub.add_parser(
        "control",
        parents=list(parents),
        help="time per full control step (planner + 3 position + 3 attitude channels with RBF estimates)",
        description="Time the control cycle as flown (companion/control/cycle.py: ControlCycle.step with the "
        "force fusion, safety supervisor, mission, flight controller and thrust model), on the snapshots of a "
        "rehearsal flown in this process and replayed through a fresh ControlCycle; and, separately, one step of "
        "the paper study's controller on Python floats: planner, three position channels and three attitude "
        "channels, each with its RBF estimate and weight update. Goal: median at or under 50 us.",
    )
    c.add_argument("--steps", type=int, default=20000, help="timed steps (at least 10000; default 20000)")
    c.add_argument("--method", choices=("rbfnn", "ngftsmc"), default="rbfnn", help="controller (default rbfnn)")
    c.add_argument(
        "--no-flight",
        action="store_true",
        help="skip the flown cycle (by default a rehearsal is flown in this process, and each control cycle's "
        "snapshot replayed through a fresh ControlCycle and timed)",
    )
    c.add_argument("--json", action="store_true", help="print the figures as JSON")
    c.set_defaults(func=bench_control_main)
    s = sub.add_parser(
        "sitl",
        parents=list(parents),
        help="real-time factor of `uam sitl` in lockstep over MAVLink on loopback",
        description="Start `uam sitl --lockstep` (1 kHz physics) as its own process, fly it from a pymavlink client "
        "sending one SET_ATTITUDE_TARGET per 10 ms of simulation time (100 Hz setpoints, ATTITUDE streamed at 100 "
        "Hz): arm, climb, hover. Prints simulation time over wall time, beside the same flight through the Python "
        "kernel and the readable model and a reference figure of the host, all in the same run. Goal: at least 50x.",
    )
    s.add_argument("--sim-seconds", type=float, default=20.0, help="simulation time to fly (default 20 s)")
    s.add_argument("--json", action="store_true", help="print the figures as JSON")
    s.set_defaults(func=bench_sitl_main)
    c2 = sub.add_parser(
        "companion",
        parents=list(parents),
        help="per-cycle compute time and receive-to-send latency of `uam fly` against the lockstep SITL",
        description="Fly the default rehearsal (the companion and the SITL as separate processes on loopback UDP, "
        "lockstep, or paced with --realtime) at 100 Hz and at 250 Hz and print the companion's per-cycle compute "
        "time (telemetry in to setpoint out, measured inside the companion) and its receive-to-send latency "
        "(ATTITUDE datagram received to SET_ATTITUDE_TARGET handed to the socket), p50 and p99 over every cycle of "
        "the flight. Goal: p99 compute under 1 ms.",
    )
    c2.add_argument("--rates", type=float, nargs="+", default=[100.0, 250.0], help="control rates (Hz)")
    c2.add_argument(
        "--realtime",
        action="store_true",
        help="pace the SITL at real time instead of lockstep: the loop rate this host reaches (lockstep waits for "
        "every setpoint, so its loop rate is the configured one on any host)",
    )
    c2.add_argument("--json", action="store_true", help="print the figures as JSON")
    c2.set_defaults(func=bench_companion_main)
    r = sub.add_parser(
        "review",
        parents=list(parents),
        help="time of `uam review` on a flight log beside the time to just iterate its MCAP records",
        description="Time the review of a flight log (read, metrics; plots separately) beside reference figures "
        "measured in the same run on the same file: iterating its records with mcap's own reader and with the "
        "companion's reader. Without LOG, flies the default rehearsal first (lockstep, ~60 s of flight). Goal: a 60 s "
        "flight reviewed in at most 2 s.",
    )
    r.add_argument("log", type=Path, nargs="?", default=None, help="the flight log (default: fly a rehearsal)")
    r.add_argument("--repeat", type=int, default=3, help="timed runs of each, the best is reported (default 3)")
    r.add_argument("--plots", action="store_true", help="also time writing the plots and the report")
    r.add_argument("--json", action="store_true", help="print the figures as JSON")
    r.set_defaults(func=bench_review_main)
    cp = sub.add_parser(
        "campaign",
        parents=list(parents),
        help="campaign runs per minute on this machine's cores, beside one run flown alone",
        description="Fly a small campaign (`uam campaign`: each run the SITL and the companion back to back in a "
        "worker process over the in-memory transport) of the default mission with a 1 s hold, on one worker per "
        "core, and print runs per minute; beside it, the same mission flown once alone in this process first (the "
        "host's speed for one run, same moment). Goal: 200 ten-second missions in under 5 minutes (40 runs per "
        "minute) on this 2-core machine.",
    )
    cp.add_argument("--runs", type=int, default=8, help="campaign runs (default 8)")
    cp.add_argument("--json", action="store_true", help="print the figures as JSON")
    cp.set_defaults(func=bench_campaign_main)


REFERENCE_MULTIPLY_ADDS = 200


def _reference_work() -> float:
    """A fixed piece of pure-Python float arithmetic, timed beside the control step on the same interpreter and
    host at the same moments: the figure to read a step time against on a shared or slower machine."""
    x = 0.0
    for i in range(REFERENCE_MULTIPLY_ADDS):
        x = x * 0.999 + i * 1e-3
    return x


def _reference_us() -> float:
    t0 = time.perf_counter_ns()
    _reference_work()
    return (time.perf_counter_ns() - t0) / 1000.0


def bench_control(steps: int, method: str = "rbfnn", warmup: int = 2000, bar: Progress | None = None) -> dict[str, Any]:
    from companion.control.model import VehicleParams
    from companion.control.planner import ContactSurface, ForcePlanner, ForceProfile
    from companion.control.state import VehicleState
    from companion.paper.controller import ContactForceController, ControllerConfig

    vehicle = VehicleParams()
    planner = ForcePlanner(vehicle, ContactSurface(), ForceProfile())
    ctrl = ContactForceController(vehicle, planner, ControllerConfig(method=method))  # type: ignore[arg-type]
    dt = 0.01
    # States that wander around the reference, so no branch or cache sees the same input twice.
    n = steps + warmup
    bar = bar if bar is not None else Progress("", False)
    states = []
    for k in range(n):
        if k % 1000 == 0:
            bar.update(0.2 * k / n, f"preparing {n} states")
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
    timings, reference = [], []
    clock = time.perf_counter_ns
    for k in range(n):
        if k % 1000 == 0:  # outside the timed interval
            bar.update(0.2 + 0.8 * k / n, f"timing {method} steps, {max(0, k - warmup)}/{steps} done")
        st = states[k]
        t0 = clock()
        ctrl.step((k * dt) % 4.0, st, dt)
        t1 = clock()
        if k >= warmup:
            timings.append((t1 - t0) / 1000.0)
            if k % 4 == 0:  # interleaved, so both see the same load
                reference.append(_reference_us())
    bar.update(1.0, f"timed {steps} {method} steps")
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
        "reference_median_us": statistics.median(reference),
        "reference_multiply_adds": REFERENCE_MULTIPLY_ADDS,
        "goal_median_us": 50.0,
        "goal_met": median <= 50.0,
    }


def bench_cycle(bar: Progress | None = None) -> dict[str, Any]:
    """`ControlCycle.step` as flown: the default rehearsal flown in this process (lockstep, in-memory MAVLink), each
    cycle's `Snapshot` kept; then the snapshots replayed through a fresh `ControlCycle` of the same config and each
    step timed (the reference interleaved). The replay must give back the flown setpoints: the cycle is pure."""
    import tempfile

    from companion import rehearse
    from companion.config import load_config
    from companion.control import cycle as cycle_mod

    bar = bar if bar is not None else Progress("", False)
    flown: list[tuple[Any, Any]] = []
    step = cycle_mod.ControlCycle.step

    def recording(self: Any, snap: Any) -> Any:
        res = step(self, snap)
        flown.append((snap, res.setpoint))
        return res

    parser = argparse.ArgumentParser()
    rehearse.add_arguments(parser)
    with tempfile.TemporaryDirectory() as tmp:
        args = parser.parse_args(["--in-process", "--out", str(Path(tmp) / "run")])
        cycle_mod.ControlCycle.step = recording  # type: ignore[method-assign]
        try:
            summary = rehearse.run(args, rehearse.FlightWatch(bar, "flying the rehearsal, "))
        finally:
            cycle_mod.ControlCycle.step = step  # type: ignore[method-assign]
        config, _ = load_config(Path(tmp) / "run" / "companion.yaml")
    replay = cycle_mod.ControlCycle(config)
    timings, reference = [], []
    identical = True
    clock = time.perf_counter_ns
    for k, (snap, setpoint) in enumerate(flown):
        if k % 500 == 0:
            bar.update(k / len(flown), f"replaying {len(flown)} cycles, {k} done")
        t0 = clock()
        res = replay.step(snap)
        t1 = clock()
        timings.append((t1 - t0) / 1000.0)
        identical = identical and res.setpoint == setpoint
        if k % 4 == 0:
            reference.append(_reference_us())
    timings.sort()
    median = statistics.median(timings)
    return {
        "cycle_steps": len(timings),
        "cycle_flight_passed": summary["passed"],
        "cycle_replay_identical": identical,
        "cycle_median_us": median,
        "cycle_p99_us": timings[min(len(timings) - 1, math.ceil(0.99 * len(timings)) - 1)],
        "cycle_max_us": timings[-1],
        "cycle_reference_median_us": statistics.median(reference),
        "cycle_goal_median_us": 50.0,
        "cycle_goal_met": median <= 50.0,
    }


def bench_control_main(args: argparse.Namespace) -> int:
    if args.steps < 10000:
        print(f"uam bench control: --steps = {args.steps}; allowed: 10000 or more", file=sys.stderr)
        return 2
    with Progress("uam bench control", on_terminal(args.json)) as bar:
        res = bench_control(args.steps, args.method, bar=bar)
        if not args.no_flight:
            res.update(bench_cycle(bar))
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        if not args.no_flight:
            print(
                f"control cycle as flown (ControlCycle.step), {res['cycle_steps']} cycles of a rehearsal replayed"
                f"{'' if res['cycle_replay_identical'] else ' (NOT identical to the flown setpoints)'}"
            )
            print(
                f"  median {res['cycle_median_us']:.1f} us   p99 {res['cycle_p99_us']:.1f} us   "
                f"max {res['cycle_max_us']:.1f} us; {res['reference_multiply_adds']} multiply-adds "
                f"{res['cycle_reference_median_us']:.1f} us in the same run"
            )
            met = "met" if res["cycle_goal_met"] else "MISSED"
            print(f"  goal: median <= {res['cycle_goal_median_us']:.0f} us: {met}")
            print("paper study's controller step, separately:")
        print(f"control step ({res['method']}: planner + 3 position + 3 attitude channels), {res['steps']} steps")
        print(
            f"  median {res['step_median_us']:.1f} us   p99 {res['step_p99_us']:.1f} us   "
            f"mean {res['step_mean_us']:.1f} us   {res['steps_per_s']:.0f} steps/s"
        )
        print(
            f"  reference, same run: {res['reference_multiply_adds']} Python float multiply-adds take "
            f"{res['reference_median_us']:.1f} us (median), so a step costs "
            f"{res['step_median_us'] / res['reference_median_us']:.1f} of them"
        )
        print(f"  goal: median <= {res['goal_median_us']:.0f} us: {'met' if res['goal_met'] else 'MISSED'}")
    return 0


def bench_sitl(sim_seconds: float, bar: Progress | None = None) -> dict[str, Any]:
    """The flight through the kernel `uam sitl` runs (the compiled one where built), then the same flight through
    the Python kernel and through the readable physics model, in the same run: the kernel's figures, with the
    others' beside them."""
    from sitl.physics.world import World

    res = _bench_sitl_flight(sim_seconds, "kernel", bar, "kernel")
    res["kernel"] = "c" if World.compiled_kernel_built() else "python"
    # the host, right after the kernel's flight (as in uam bench control): a step in multiply-adds of plain Python
    res["reference_median_us"] = statistics.median(_reference_us() for _ in range(2000))
    res["reference_multiply_adds"] = REFERENCE_MULTIPLY_ADDS
    if res.get("sitl_step_us") is not None:
        res["sitl_step_references"] = res["sitl_step_us"] / res["reference_median_us"]
    python = _bench_sitl_flight(sim_seconds, "python-kernel", bar, "Python kernel")
    readable = _bench_sitl_flight(sim_seconds, "readable", bar, "readable model")
    res["python_kernel_real_time_factor"] = python["real_time_factor"]
    res["python_kernel_sitl_step_us"] = python.get("sitl_step_us")
    res["compiled_speedup"] = res["real_time_factor"] / python["real_time_factor"]
    res["readable_real_time_factor"] = readable["real_time_factor"]
    res["readable_sitl_step_us"] = readable.get("sitl_step_us")
    res["kernel_speedup"] = res["real_time_factor"] / readable["real_time_factor"]
    return res


def _bench_sitl_flight(sim_seconds: float, model: str, bar: Progress | None, what: str) -> dict[str, Any]:
    from sitl.loopback import Client, Flight, LockstepPilot, free_udp_port, read_log, sitl_process

    bar = bar if bar is not None else Progress("", False)
    bar.update(0.0, f"starting uam sitl --lockstep ({what})")
    port = free_udp_port()
    args = ["--mavlink", f"udpin:127.0.0.1:{port}", "--lockstep", "--arming-settle-s", "0", "--json"]
    args += ["--physics-model", model]
    with sitl_process(args, 1.0) as proc:
        client = Client(port)
        try:
            client.heartbeat()
            setup = Flight(client)  # the handshake, with its acks and waits, is not timed
            if setup.wait("HEARTBEAT") is None:
                raise RuntimeError("uam sitl did not answer")
            for msg_id, interval_us in ((30, 10000), (32, 20000), (36, 100000)):
                client.set_interval(msg_id, interval_us)
            client.command(176, 1, 20)  # GUIDED_NOGPS
            client.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8.0, 6)
            client.command(400, 1)  # arm
            bar.update(0.0, f"flying {sim_seconds:g} s of simulation ({what})")
            # the timed loop: a lean client (every frame decoded by pymavlink, one setpoint per ATTITUDE)
            pilot = LockstepPilot(client)
            pilot.thrust = 0.5
            t0_sim, t0_wall = pilot.sim_s(), time.monotonic()
            pilot.run(3.0)  # spool-up and climb
            while (flown := pilot.sim_s() - t0_sim) < sim_seconds:  # hover, in 1 s pieces for the progress
                bar.update(flown / sim_seconds)
                pilot.run(min(1.0, sim_seconds - flown), hold_climb_m_s=0.0)
                if pilot.sim_s() - t0_sim <= flown:
                    break  # the SITL stopped stepping: the figures say how far it got
            sim = pilot.sim_s() - t0_sim
            wall = time.monotonic() - t0_wall
            airborne = pilot.alt_m > 0.5
        finally:
            client.close()
    # the SITL's own summary (printed as JSON when it stops): its time spent stepping, without waits
    text = read_log(proc)
    i = text.rfind("\n{\n")
    summary = json.loads(text[i + 1 :]) if i >= 0 else None
    res: dict[str, Any] = {
        "sim_time_s": sim,
        "wall_time_s": wall,
        "real_time_factor": sim / wall,
        "physics_rate_hz": 1000.0,
        "setpoint_rate_hz": 100.0,
        "airborne": airborne,
        "goal_real_time_factor": 50.0,
        "goal_met": sim / wall >= 50.0,
    }
    if summary is not None and summary["physics_steps"] > 0:
        # the in-process cost per physics step (flight controller, physics, encoding, sending), averaged over
        # the SITL's whole run, and the share of the timed wall time it accounts for; the rest is messaging
        # (the SITL's receive and decode, the client's decode and send, the wake-ups between them)
        step_us = 1e6 * summary["step_wall_s"] / summary["physics_steps"]
        res["sitl_step_us"] = step_us
        res["sitl_step_share"] = step_us * 1e-6 * (sim * 1000.0) / wall
    return res


def bench_sitl_main(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.sim_seconds) and 5.0 <= args.sim_seconds <= 600.0):
        print(f"uam bench sitl: --sim-seconds = {args.sim_seconds}; allowed: [5, 600]", file=sys.stderr)
        return 2
    with Progress("uam bench sitl", on_terminal(args.json)) as bar:
        res = bench_sitl(args.sim_seconds, bar)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(
            f"uam sitl, lockstep, 1 kHz physics, 100 Hz setpoints over loopback UDP: {res['sim_time_s']:.1f} s "
            f"simulated in {res['wall_time_s']:.2f} s wall"
        )
        print(
            f"  real-time factor {res['real_time_factor']:.1f}x "
            f"(goal >= {res['goal_real_time_factor']:.0f}x: {'met' if res['goal_met'] else 'MISSED'}); "
            f"vehicle {'airborne' if res['airborne'] else 'NOT airborne'}"
        )
        if "sitl_step_us" in res:
            print(
                f"  uam sitl in-process: {res['sitl_step_us']:.1f} us per 1 ms physics step (flight controller, "
                f"physics, encoding, sending): {100.0 * res['sitl_step_share']:.0f} % of the wall time, the rest "
                "is messaging"
            )
            print(
                f"  reference, same run: {res['reference_multiply_adds']} Python float multiply-adds take "
                f"{res['reference_median_us']:.1f} us (median), so a physics step costs "
                f"{res['sitl_step_references']:.1f} of them (as in uam bench control)"
            )
        print(
            f"  the kernel run: {'compiled (C)' if res['kernel'] == 'c' else 'Python (the C kernel was not built)'}; "
            f"the same flight through the Python kernel, same run: {res['python_kernel_real_time_factor']:.1f}x "
            f"(the kernel run is {res['compiled_speedup']:.2f}x as fast)"
        )
        print(
            f"  the same flight through the readable physics model, same run: real-time factor "
            f"{res['readable_real_time_factor']:.1f}x; the kernel is {res['kernel_speedup']:.2f}x as fast"
        )
    return 0


def bench_companion(rates_hz: list[float], bar: Progress | None = None, realtime: bool = False) -> dict[str, Any]:
    import tempfile
    from pathlib import Path

    from companion import rehearse

    parser = argparse.ArgumentParser()
    rehearse.add_arguments(parser)
    out: dict[str, Any] = {"clock": "realtime" if realtime else "lockstep", "runs": []}
    clock = ["--realtime"] if realtime else []
    with tempfile.TemporaryDirectory() as tmp:
        for i, rate in enumerate(rates_hz):
            argv = ["--rate-hz", str(rate), "--no-gcs", *clock, "--out", str(Path(tmp) / f"r{rate:g}")]
            args = parser.parse_args(argv)
            prefix = f"rehearsal {i + 1}/{len(rates_hz)} at {rate:g} Hz, "
            s = rehearse.run(args, None if bar is None else rehearse.FlightWatch(bar, prefix))
            reference = statistics.median(_reference_us() for _ in range(2000))  # the host, right after the flight
            out["runs"].append(
                {
                    "rate_hz": rate,
                    "passed": s["passed"],
                    "loop_rate_hz": s["loop_rate_hz"],
                    "overruns": s["overruns"],
                    "compute_p50_ms": s["compute_p50_ms"],
                    "compute_p99_ms": s["compute_p99_ms"],
                    "latency_p50_ms": s["latency_p50_ms"],
                    "latency_p99_ms": s["latency_p99_ms"],
                    "hold_force_error_max_n": s["phases"].get("hold", {}).get("force_error_max_n"),
                    "reference_median_us": reference,
                }
            )
    out["goal_compute_p99_ms"] = 1.0
    out["goal_met"] = all(r["compute_p99_ms"] is not None and r["compute_p99_ms"] < 1.0 for r in out["runs"])
    return out


def bench_companion_main(args: argparse.Namespace) -> int:
    with Progress("uam bench companion", on_terminal(args.json)) as bar:
        res = bench_companion(list(args.rates), bar, realtime=args.realtime)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"uam fly against the {res['clock']} SITL")
    for r in res["runs"]:
        print(
            f"{r['rate_hz']:5.0f} Hz: loop {r['loop_rate_hz']} Hz, compute p50 {r['compute_p50_ms']} ms, p99 "
            f"{r['compute_p99_ms']} ms; receive-to-send latency p50 {r['latency_p50_ms']} ms, p99 "
            f"{r['latency_p99_ms']} ms; overruns {r['overruns']}; hold error max {r['hold_force_error_max_n']} N"
        )
        print(
            f"       reference right after it: {REFERENCE_MULTIPLY_ADDS} Python float multiply-adds take "
            f"{r['reference_median_us']:.1f} us (as in uam bench control)"
        )
    print(f"goal p99 compute < 1 ms: {'met' if res['goal_met'] else 'MISSED'}")
    return 0


def _best_s(fn: Any, repeat: int, bar: Progress, what: str) -> float:
    best = math.inf
    for i in range(max(1, repeat)):
        bar.update(note=f"timing {what}, run {i + 1}/{max(1, repeat)}")
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench_review(log: Path, repeat: int, plots: bool, bar: Progress | None = None) -> dict[str, Any]:
    import tempfile

    from mcap.reader import make_reader

    from companion.log.reader import read_raw
    from companion.review.load import load_flight
    from companion.review.metrics import review_metrics

    def mcap_iterate() -> None:
        with open(log, "rb") as f:
            for _ in make_reader(f).iter_messages():
                pass

    def raw_iterate() -> None:
        for _ in read_raw(log):
            pass

    def review() -> None:
        review_metrics(load_flight(log))

    bar = bar if bar is not None else Progress("", False)
    bar.update(note=f"reviewing {log.name} once")
    flight = load_flight(log)
    metrics = review_metrics(flight)
    out: dict[str, Any] = {
        "log": str(log),
        "log_mib": round(log.stat().st_size / 2**20, 2),
        "flight_time_s": metrics["flight_time_s"],
        "mcap_iterate_s": round(_best_s(mcap_iterate, repeat, bar, "mcap's reader"), 3),
        "reader_iterate_s": round(_best_s(raw_iterate, repeat, bar, "the companion's reader"), 3),
        "review_s": round(_best_s(review, repeat, bar, "the review"), 3),
        "goal_review_s": 2.0,
    }
    out["review_over_mcap_iterate"] = round(out["review_s"] / out["mcap_iterate_s"], 2)
    out["goal_met"] = out["review_s"] <= 2.0
    if plots:
        from companion.review.plots import write_plots
        from companion.review.report import write_html

        bar.update(note="timing the plots and report.html")
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            written = write_plots(flight, Path(tmp))
            write_html(Path(tmp) / "report.html", metrics, written, None, None)
            out["plots_and_report_s"] = round(time.perf_counter() - t0, 3)
    return out


def bench_review_main(args: argparse.Namespace) -> int:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp, Progress("uam bench review", on_terminal(args.json)) as bar:
        log = args.log
        if log is None:
            from companion import rehearse

            parser = argparse.ArgumentParser()
            rehearse.add_arguments(parser)
            run_args = parser.parse_args(["--no-gcs", "--json", "--out", str(Path(tmp) / "run")])
            rehearse.run(run_args, rehearse.FlightWatch(bar, "flying a rehearsal first, "))
            log = Path(tmp) / "run" / "flight.mcap"
        res = bench_review(log, args.repeat, args.plots, bar)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(
        f"review of {res['log_mib']} MiB, {res['flight_time_s']} s of flight: {res['review_s']:.3f} s "
        f"(read + metrics, best of {args.repeat}); reference, same file, same run: mcap's reader iterates its "
        f"records in {res['mcap_iterate_s']:.3f} s, the companion's reader in {res['reader_iterate_s']:.3f} s"
    )
    if "plots_and_report_s" in res:
        print(f"plots and report.html: {res['plots_and_report_s']:.3f} s")
    print(f"goal review <= 2 s: {'met' if res['goal_met'] else 'MISSED'}")
    return 0


CAMPAIGN_GOAL_RUNS_PER_MINUTE = 200 / 5.0  # issue 15: 200 ten-second missions in under 5 minutes


def bench_campaign(runs: int, bar: Progress) -> dict[str, Any]:
    import os
    import tempfile

    from companion.campaign.command import add_arguments as campaign_arguments
    from companion.campaign.command import run as run_campaign
    from companion.campaign.runner import fly_run
    from companion.campaign.scenario import scenario_from_mapping

    # the goal's runs: ten-second missions (the 5 s ramp and a 5 s hold) starting in hover near the target
    doc = {"runs": runs, "seed": 1, "sweep": {"start": "hover", "ramp_s": 5.0, "hold_s": 5.0}}
    with tempfile.TemporaryDirectory() as tmp:
        bar.update(None, "one run alone in this process (the reference)")
        spec = scenario_from_mapping(doc).run(0)
        t0 = time.monotonic()
        alone = fly_run(spec.index, spec.seed, dict(spec.values), str(Path(tmp) / "alone"))
        alone_s = time.monotonic() - t0
        bar.update(None, f"a campaign of {runs} runs on {os.cpu_count()} workers")
        scenario = Path(tmp) / "scenario.yaml"
        scenario.write_text(json.dumps(doc))
        p = argparse.ArgumentParser()
        campaign_arguments(p)
        s = run_campaign(p.parse_args(["--scenario", str(scenario), "--out", str(Path(tmp) / "campaign")]))
    flight_s = float(alone["flight_time_s"] or 0.0)
    rpm = s["runs_per_minute"] or 0.0
    # the host right after the campaign, as in uam bench sitl and control: a step of plain Python arithmetic
    reference_us = statistics.median(_reference_us() for _ in range(2000))
    return {
        "runs": runs,
        "workers": os.cpu_count(),
        "runs_per_minute": rpm,
        "campaign_wall_time_s": s["wall_time_s"],
        "passed": s["passed"],
        "alone_wall_time_s": round(alone_s, 2),
        "alone_runs_per_minute": round(60.0 / alone_s, 2),
        "flight_time_s": flight_s,
        "alone_real_time_factor": round(flight_s / alone_s, 2) if alone_s > 0 else None,
        "reference_median_us": round(reference_us, 2),
        "reference_multiply_adds": REFERENCE_MULTIPLY_ADDS,
        "goal_runs_per_minute": CAMPAIGN_GOAL_RUNS_PER_MINUTE,
        "goal_met": rpm >= CAMPAIGN_GOAL_RUNS_PER_MINUTE,
        "goal_note": "ten-second missions (5 s ramp, 5 s hold) starting in hover at the standoff point: the pilot's "
        "hand-over, hover calibration, approach, contact, ramp, hold, release, retract, the pilot's take-back",
    }


def bench_campaign_main(args: argparse.Namespace) -> int:
    if not 1 <= args.runs <= 1000:
        print(f"uam bench campaign: --runs = {args.runs}; allowed: [1, 1000]", file=sys.stderr)
        return 2
    with Progress("uam bench campaign", on_terminal(args.json)) as bar:
        res = bench_campaign(args.runs, bar)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(
        f"uam campaign, {res['runs']} ten-second missions from hover (5 s ramp, 5 s hold, {res['flight_time_s']:.0f} s "
        f"of flight each) on {res['workers']} workers: {res['runs_per_minute']:.1f} runs per minute "
        f"({res['campaign_wall_time_s']:.0f} s; {res['passed']} passed)"
    )
    print(
        f"  one run alone in this process, same run: {res['alone_wall_time_s']:.1f} s "
        f"({res['alone_runs_per_minute']:.1f} runs per minute, {res['alone_real_time_factor']:.1f}x real time); "
        f"the host: {res['reference_multiply_adds']} multiply-adds of plain Python in "
        f"{res['reference_median_us']:.1f} us"
    )
    print(
        f"  goal >= {res['goal_runs_per_minute']:.0f} runs per minute: {'met' if res['goal_met'] else 'MISSED'} "
        f"({res['goal_note']})"
    )
    return 0

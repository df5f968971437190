"""Issue 15, `uam campaign`: a run is drawn from the campaign's seed and its index alone and flies as the `uam rehearse`
command in its row; scenarios outside what a rehearsal accepts are refused before anything flies; a real campaign
writes its rows, table and plots, resumes from what is done, and a local Dask cluster flies the same runs."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from companion.campaign.results import CampaignError, prepare, read_rows, summarize, table
from companion.campaign.runner import cause_of
from companion.campaign.scenario import DEFAULT_SWEEP, Scenario, ScenarioError, scenario_from_mapping
from companion.rehearse import add_arguments, build_configs

# a campaign the tests can fly: defaults (30 deg, 10 N, the fan) but the hold shortened; two slopes and both flavours
SMALL = {
    "runs": 2,
    "seed": 7,
    "sweep": {"slope_deg": {"uniform": [25.0, 35.0]}, "flavor": {"choice": ["ardupilot", "px4"]}, "hold_s": 1.0},
}


def rehearse_args(flags: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(flags)


# ---- scenarios -----------------------------------------------------------------------------------------


def test_a_run_is_drawn_from_the_campaign_seed_and_its_index_alone() -> None:
    a = scenario_from_mapping(None, runs=40, seed=5)
    b = scenario_from_mapping(None, runs=40, seed=5)
    forwards = [a.run(i) for i in range(40)]
    backwards = [b.run(i) for i in reversed(range(40))][::-1]
    assert forwards == backwards  # any worker, any order
    other = scenario_from_mapping(None, runs=40, seed=6)
    assert [r.values for r in forwards] != [other.run(i).values for i in range(40)]
    assert len({r.seed for r in forwards}) == 40  # each run its own simulation seed
    for r in forwards:  # inside the default sweep: the operating range
        v = r.values
        assert 0.0 <= v["slope_deg"] <= 90.0 and 2.0 <= v["force_n"] <= 15.0 and 0.0 <= v["wind_m_s"] <= 5.0
        assert 0.2 <= v["friction"] <= 1.0 and -0.2 <= v["mass_error"] <= 0.2 and -0.15 <= v["thrust_error"] <= 0.15
        assert v["flavor"] in ("ardupilot", "px4") and v["rate_hz"] in (50.0, 100.0, 250.0) and v["load_cell"] is True
    assert {r.values["flavor"] for r in forwards} == {"ardupilot", "px4"}  # the choices are all drawn
    with pytest.raises(IndexError):
        a.run(40)


def test_each_runs_command_is_the_rehearsal_the_campaign_flies() -> None:
    s = scenario_from_mapping(None, runs=10, seed=2)
    for i in range(10):
        spec = s.run(i)
        words = shlex.split(spec.command("/tmp/run"))
        assert words[:3] == ["uam", "rehearse", "--in-process"]
        args = rehearse_args(words[2:])
        v = spec.values
        assert args.seed == spec.seed and str(args.out) == "/tmp/run"
        assert args.slope_deg == pytest.approx(v["slope_deg"]) and args.force_n == pytest.approx(v["force_n"])
        assert args.wind_m_s == pytest.approx(v["wind_m_s"]) and args.wind_from_deg == pytest.approx(v["wind_from_deg"])
        assert args.mass_error == pytest.approx(v["mass_error"]) and args.thrust_error == pytest.approx(
            v["thrust_error"]
        )
        assert args.load_cell is v["load_cell"] and args.no_fan is (not v["fan"])
        assert args.flavor == v["flavor"] and args.rate_hz == v["rate_hz"] and args.ramp_s == DEFAULT_SWEEP["ramp_s"]
        assert args.in_process
        assert args.link_loss == v["link_loss"] == 0.0  # the default sweep flies a clean link
    assert (args.latency_ms, args.jitter_ms, args.inertia_error, args.sensor_noise) == (0.0, 0.0, 0.0, 1.0)
    # a lossy or late link, an inertia error, noisier sensors are dimensions as the others are: each run's command
    # carries its draw
    sweep = {
        "link_loss": {"uniform": [0.0, 0.1]},
        "latency_ms": {"uniform": [0.0, 30.0]},
        "jitter_ms": {"choice": [0.0, 10.0]},
        "inertia_error": {"uniform": [-0.2, 0.2]},
        "sensor_noise": {"uniform": [0.5, 3.0]},
    }
    lossy = scenario_from_mapping({"sweep": sweep}, runs=5, seed=2)
    for i in range(5):
        spec = lossy.run(i)
        args = rehearse_args(shlex.split(spec.command("/tmp/run"))[2:])
        v = spec.values
        assert 0.0 <= v["link_loss"] <= 0.1 and args.link_loss == pytest.approx(v["link_loss"])
        assert 0.0 <= v["latency_ms"] <= 30.0 and args.latency_ms == pytest.approx(v["latency_ms"])
        assert args.jitter_ms in (0.0, 10.0) and args.inertia_error == pytest.approx(v["inertia_error"])
        assert 0.5 <= args.sensor_noise <= 3.0
        sitl_cfg, _ = build_configs(args, 14550, None)
        faults = sitl_cfg["link_faults"]
        assert faults["latency_s"] == pytest.approx(v["latency_ms"] / 1e3) and faults["loss"] == args.link_loss
        assert sitl_cfg["scenario"]["inertia_error_fraction"] == args.inertia_error
        assert sitl_cfg["scenario"]["sensor_noise_scale"] == args.sensor_noise


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ({"sweep": {"slope_deg": {"uniform": [0, 120]}}}, "sweep.slope_deg: --slope-deg = 120.0 is out of range"),
        ({"sweep": {"rate_hz": {"choice": [100, 1000]}}}, "sweep.rate_hz: --rate-hz = 1000.0 is out of range"),
        ({"sweep": {"link_loss": 0.7}}, "sweep.link_loss: --link-loss = 0.7 is out of range"),
        ({"sweep": {"latency_ms": 900}}, "sweep.latency_ms: --latency-ms = 900.0 is out of range"),
        ({"sweep": {"inertia_error": -0.9}}, "sweep.inertia_error: --inertia-error = -0.9 is out of range"),
        ({"sweep": {"force_n": {"uniform": [10, 2]}}}, "sweep.force_n.uniform: lo 10 above hi 2"),
        ({"sweep": {"force_n": {"uniform": [2]}}}, "sweep.force_n.uniform: [lo, hi] of a numeric dimension"),
        ({"sweep": {"flavor": {"uniform": [0, 1]}}}, "sweep.flavor.uniform: [lo, hi] of a numeric dimension"),
        ({"sweep": {"force_n": {"normal": [2, 1]}}}, "sweep.force_n: a value, {uniform: [lo, hi]} or {choice:"),
        ({"sweep": {"force_n": "ten"}}, "sweep.force_n: 'ten' is not a finite number"),
        ({"sweep": {"force_n": float("nan")}}, "sweep.force_n: nan is not a finite number"),
        ({"sweep": {"slope_deg": True}}, "sweep.slope_deg: True is not a finite number"),
        ({"sweep": {"load_cell": "yes"}}, "sweep.load_cell: 'yes' is not true or false"),
        ({"sweep": {"flavor": {"choice": ["ardupilot", "betaflight"]}}}, "sweep.flavor: 'betaflight' is not one of"),
        ({"sweep": {"windspeed": 3}}, "sweep: unknown dimension 'windspeed'; known: slope_deg, force_n"),
        ({"sweep": {}}, "sweep: a mapping of dimension"),
        ({"runs": 0}, "runs = 0: an integer in [1, 100000]"),
        ({"runs": 2.5}, "runs = 2.5: an integer"),
        ({"seed": -1}, "seed = -1: an integer in [0, "),
        ({"rns": 5}, "unknown key(s) rns; known: runs, seed, sweep"),
        ([1, 2], "a scenario file is a mapping"),
    ],
)
def test_a_scenario_outside_what_a_rehearsal_accepts_is_refused_naming_the_key(doc: Any, message: str) -> None:
    with pytest.raises(ScenarioError) as e:
        scenario_from_mapping(doc)
    assert str(e.value).startswith(message), str(e.value)


def test_scenario_files_that_are_missing_or_not_yaml_are_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion.cli import main

    bad = tmp_path / "dup.yaml"
    bad.write_text("runs: 2\nruns: 3\n")
    torn = tmp_path / "torn.yaml"
    torn.write_text("sweep: {slope_deg: [\n")
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("sweep: {slope_deg: 95}\n")
    cases = [
        (tmp_path / "none.yaml", "cannot read"),
        (bad, "is not valid YAML"),
        (torn, "is not valid YAML"),
        (wrong, f"{wrong}: sweep.slope_deg: --slope-deg = 95.0 is out of range"),
    ]
    for path, message in cases:
        assert main(["campaign", "--scenario", str(path), "--out", str(tmp_path / "never")]) == 2
        out, err = capsys.readouterr()
        lines = err.strip().splitlines()
        assert out == "" and len(lines) == 1 and message in lines[0], (path, err)
        assert lines[0].startswith("uam campaign: ")
    assert not (tmp_path / "never").exists()  # refused before anything was made
    assert main(["campaign", "--workers", "0", "--out", str(tmp_path / "never")]) == 2
    assert "--workers = 0: 1 to 256" in capsys.readouterr().err


# ---- results -------------------------------------------------------------------------------------------


def _row(i: int, outcome: str, err: float | None = None, cause: str = "") -> dict[str, Any]:
    return {
        "run_id": f"run{i:05d}", "index": i, "outcome": outcome, "cause": cause, "hold_samples": 100 if err else 0,
        "hold_error_max_n": err,
    }  # fmt: skip


def test_the_summary_counts_outcomes_rates_and_the_hold_error_distribution() -> None:
    sc = Scenario(runs=8, seed=1, dimensions=())
    rows = [
        _row(0, "passed", 0.1), _row(1, "passed", 0.2), _row(2, "passed", 0.3), _row(3, "failed", 0.9, "hold #"),
        _row(4, "aborted", None, "tilt_limit: # deg"), _row(5, "aborted", None, "tilt_limit: # deg"),
        _row(6, "refused", None, "mission.ramp_s = # s is too fast"),
    ]  # fmt: skip
    s = summarize(sc, rows, wall_s=120.0, flown_now=4, workers="2 local worker processes")
    assert (s["runs"], s["done"], s["passed"], s["failed"], s["aborted"], s["refused"], s["error"]) == (
        8,
        7,
        3,
        1,
        2,
        1,
        0,
    )
    assert s["success_rate"] == pytest.approx(3 / 6)  # of the runs not refused
    d = s["hold_error_max_n"]
    assert d["runs"] == 4 and d["max"] == 0.9 and d["p50"] == pytest.approx(0.25) and d["within_limit"] == 3
    assert s["aborts_by_cause"] == {"tilt_limit: # deg": 2} and s["failures_by_cause"] == {"hold #": 1}
    assert s["runs_per_minute"] == 2.0  # 4 flown in 2 minutes
    text = table(s)
    assert "success rate 50.0 %" in text and "aborts: 2 x tilt_limit: # deg" in text and "2.0 runs per minute" in text


def test_causes_count_together_whatever_their_figures() -> None:
    assert cause_of("abort in hold: force_limit: 25.3 N") == "force_limit: # N"
    assert cause_of("hold force error 0.853 N above the 0.5 N limit") == "hold force error # N above the # N limit"
    assert cause_of("contact lost at t = 36.40 s") == cause_of("contact lost at t = 12.00 s")


def test_resuming_keeps_what_is_done_skips_a_torn_line_and_refuses_another_campaign(tmp_path: Path) -> None:
    sc = scenario_from_mapping(SMALL)
    assert prepare(tmp_path, sc) == {}
    rows = [json.dumps({"index": 0, "outcome": "passed"}), json.dumps({"index": 1, "outcome": "failed"})]
    (tmp_path / "results.jsonl").write_text("\n".join(rows) + '\n{"index": 2, "outco')  # killed mid-write
    assert sorted(read_rows(tmp_path)) == [0, 1]
    assert sorted(prepare(tmp_path, scenario_from_mapping({**SMALL, "runs": 1}))) == [0]  # beyond runs: not counted
    assert sorted(prepare(tmp_path, scenario_from_mapping({**SMALL, "runs": 5}))) == [0, 1]  # runs may grow
    with pytest.raises(CampaignError, match="holds another campaign"):
        prepare(tmp_path, scenario_from_mapping({**SMALL, "seed": 8}))
    with pytest.raises(CampaignError, match="holds another campaign"):
        prepare(tmp_path, scenario_from_mapping({**SMALL, "sweep": {"hold_s": 2.0}}))
    (tmp_path / "a-file").write_text("x")
    with pytest.raises(CampaignError, match="cannot write there"):
        prepare(tmp_path / "a-file", sc)  # --out naming a file


# ---- real campaigns ------------------------------------------------------------------------------------


def campaign(*args: str) -> tuple[int, dict[str, Any]]:
    proc = subprocess.run(
        [sys.executable, "-m", "companion.cli", "campaign", "--json", *args],
        capture_output=True,
        text=True,
        timeout=600,
    )
    try:
        return proc.returncode, json.loads(proc.stdout)
    except json.JSONDecodeError:
        raise AssertionError(f"exit {proc.returncode}: {proc.stdout[-2000:]} {proc.stderr[-2000:]}") from None


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_a_campaign_flies_writes_resumes_and_a_local_dask_cluster_flies_the_same_runs(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed", reason="the campaign extra (dev installs it)")
    from companion.campaign.command import run as run_campaign

    scenario = tmp_path / "small.yaml"
    scenario.write_text(json.dumps(SMALL))  # JSON is YAML
    out = tmp_path / "local"
    code, s = campaign("--scenario", str(scenario), "--runs", "1", "--out", str(out))
    assert code == 0 and (s["done"], s["flown_now"], s["runs"]) == (1, 1, 1), s
    first = read_rows(out)[0]
    assert s["runs_per_minute"] > 0 and s["executor"].startswith("2 local worker")
    code, s = campaign("--scenario", str(scenario), "--runs", "1", "--out", str(out))  # again: resumed, all done
    assert code == 0 and (s["done"], s["flown_now"], s["runs"]) == (1, 0, 1), s
    rows = read_rows(out)
    assert rows[0] == first and len((out / "results.jsonl").read_text().splitlines()) == 1  # run 0 not flown again
    assert s["passed"] == 1 and s["success_rate"] == 1.0 and s["hold_error_max_n"]["max"] <= 0.5, (s, rows)
    assert s["runs_per_minute"] is None  # none flown by the second invocation
    for key in ("runs", "success_rate", "runs_per_minute", "hold_error_max_n"):
        assert key in s
    assert [Path(p).name for p in s["plots"]] == [
        "envelope_slope_deg_force_n.png", "envelope_wind_m_s_mass_error.png", "envelope_friction_slope_deg.png"
    ]  # fmt: skip
    for p in s["plots"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert len(csv_lines) == 2 and csv_lines[0].startswith("run_id,index,seed,slope_deg,force_n,ramp_s,hold_s,wind_m_s")
    assert (
        json.loads((out / "summary.json").read_text())["done"] == 1
        and "success rate 100.0 %" in (out / "summary.txt").read_text()
    )
    for r in rows.values():  # each run's own rehearsal folder, with a log `uam review` opens
        assert r["outcome"] == "passed" and Path(r["log"]).is_file() and r["command"].startswith("uam rehearse ")
    review = subprocess.run(
        [sys.executable, "-m", "companion.cli", "review", rows[0]["log"], "--json"], capture_output=True, text=True
    )
    assert review.returncode == 0 and json.loads(review.stdout)["phases"]["hold"]["samples"] > 0, review.stderr[-500:]
    # the same campaign's first run on a local Dask cluster: the same run (seed, values), the same hold
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        p = argparse.ArgumentParser()
        from companion.campaign.command import add_arguments as campaign_arguments

        campaign_arguments(p)
        args = p.parse_args(["--scenario", str(scenario), "--runs", "1", "--out", str(tmp_path / "dask")])
        args.scheduler = cl.scheduler_address
        d = run_campaign(args)
    assert d["done"] == 1 and d["executor"].startswith("Dask scheduler tcp://"), d
    on_dask = read_rows(tmp_path / "dask")[0]
    for k in ("run_id", "seed", "slope_deg", "flavor", "hold_s", "outcome"):
        assert on_dask[k] == first[k], k
    # in-process runs are on the simulation's clock (sitl/inprocess.py): the same run, to the bit, wherever it flies
    for k in ("hold_error_max_n", "hold_error_rms_n", "hold_error_mean_n", "hold_samples", "flight_time_s"):
        assert on_dask[k] == first[k], (k, on_dask, first)


def _children(pid: int) -> set[int]:
    """The processes whose parent is `pid` (Linux /proc)."""
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize("how", ["sigterm", "ctrl-c"])
def test_a_signal_ends_a_campaign_within_seconds_its_workers_too_writing_what_is_done(tmp_path: Path, how: str) -> None:
    """SIGTERM to the campaign (a service manager, a CI runner), or Ctrl-C at a terminal (SIGINT to the whole process
    group): the campaign ends its workers and writes what is done, within seconds. The workers leave the terminal's
    process group, so a Ctrl-C does not reach the runs in flight (their companion would take it as an operator abort
    and the run would be recorded as aborted)."""
    import signal
    import time

    scenario = tmp_path / "small.yaml"
    scenario.write_text(json.dumps(SMALL))
    out = tmp_path / "c"
    cmd = [sys.executable, "-m", "companion.cli", "campaign", "--json", "--scenario", str(scenario), "--out", str(out)]
    # its own process group, as at a terminal; SIGINT at its default whatever this process inherited (a shell starts
    # background jobs with SIGINT ignored, and Python keeps an ignored SIGINT ignored)
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 60.0
        while not (out / "runs").is_dir() and time.monotonic() < deadline:  # a worker has started a run
            time.sleep(0.1)
        time.sleep(1.0)
        workers = _children(proc.pid)
        t0 = time.monotonic()
        if how == "sigterm":
            os.kill(proc.pid, signal.SIGTERM)
        else:
            os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=20)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130 and took < 10.0, (proc.returncode, took, stderr[-2000:])
    s = json.loads(stdout)
    assert s["interrupted"] is True and s["done"] == len(read_rows(out)) < 2, s
    assert s["aborted"] == 0, s  # no run in flight was taken down as an aborted run
    assert "interrupted; run it again with the same --out to resume" in stderr
    assert json.loads((out / "summary.json").read_text())["interrupted"] is True
    assert workers, "no worker process seen"
    end = time.monotonic() + 5.0
    while any(_alive(w) for w in workers) and time.monotonic() < end:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), [w for w in workers if _alive(w)]


def test_the_wind_comes_from_the_bearing_given(capsys: pytest.CaptureFixture[str]) -> None:
    from companion.cli import main
    from companion.rehearse import build_configs, wind_ned_m_s

    assert wind_ned_m_s(3.0, 90.0) == [0.0, -3.0, 0.0]  # from the east (the default): blows west
    assert wind_ned_m_s(3.0, 0.0) == [-3.0, 0.0, 0.0]  # from the north: head-on to an approach northwards
    assert wind_ned_m_s(2.0, 225.0) == pytest.approx([2.0**0.5, 2.0**0.5, 0.0])  # from the south-west
    sitl, _ = build_configs(rehearse_args(["--wind-m-s", "4", "--wind-from-deg", "180"]), 14550, None)
    assert sitl["scenario"]["wind"]["mean_ned_m_s"] == [4.0, 0.0, 0.0]
    assert main(["rehearse", "--no-gcs", "--wind-from-deg", "400", "--out", "/nonexistent/never"]) == 2
    assert "--wind-from-deg = 400.0 is out of range; allowed: [0, 360] (deg)" in capsys.readouterr().err

"""`uam bench control` prints its figures (it asserts no speed: the machines are shared)."""

import json
import subprocess
import sys


def test_bench_control_json_keys():
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "bench", "control", "--steps", "10000", "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["steps"] == 10000
    for key in ("step_median_us", "step_p99_us", "steps_per_s", "reference_median_us"):
        assert res[key] > 0
    assert res["step_p99_us"] >= res["step_median_us"]
    assert res["steps_per_s"] == 1e6 / res["step_median_us"]
    # the cycle as flown: a whole rehearsal's cycles (about 54 s at 100 Hz), replayed through a fresh ControlCycle,
    # give back the setpoints flown (the cycle is pure)
    assert res["cycle_flight_passed"] is True
    assert res["cycle_steps"] > 4000
    assert res["cycle_replay_identical"] is True
    assert 0 < res["cycle_median_us"] <= res["cycle_p99_us"] <= res["cycle_max_us"]
    assert res["cycle_reference_median_us"] > 0 and res["cycle_goal_median_us"] == 50.0


def test_bench_control_without_the_flight():
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "bench", "control", "--steps", "10000", "--no-flight", "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["steps"] == 10000 and "cycle_steps" not in res


def test_bench_refuses_too_few_steps():
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "bench", "control", "--steps", "10"], capture_output=True, text=True
    )
    assert out.returncode == 2


def test_bench_campaign_refuses_a_run_count_out_of_range():
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "bench", "campaign", "--runs", "0"], capture_output=True, text=True
    )
    assert out.returncode == 2 and out.stderr.strip() == "uam bench campaign: --runs = 0; allowed: [1, 1000]"

"""`uam bench control` prints its figures (it asserts no speed: the machines are shared)."""

import json
import subprocess
import sys


def test_bench_control_json_keys():
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "bench", "control", "--steps", "10000", "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["steps"] == 10000
    for key in ("step_median_us", "step_p99_us", "steps_per_s", "reference_median_us"):
        assert res[key] > 0
    assert res["step_p99_us"] >= res["step_median_us"]
    assert res["steps_per_s"] == 1e6 / res["step_median_us"]


def test_bench_refuses_too_few_steps():
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "bench", "control", "--steps", "10"], capture_output=True, text=True
    )
    assert out.returncode == 2

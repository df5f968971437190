"""`uam paper`: the reproduction runs, both controllers reach the hold, figures and JSON are right."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from companion.cli import build_parser
from companion.paper import command, study
from companion.paper.figures import FIGURES, write_figures, write_series
from companion.paper.metrics import run_metrics
from companion.paper.scenario import Scenario, disturbance_table, run

# one xdist worker runs this module's tests: the study `uam paper --json` runs once for the tests that read it
pytestmark = pytest.mark.xdist_group("paper-study")


@pytest.fixture(scope="module")
def paper_json():
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "paper", "--json"], capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_both_controllers_reach_the_hold_without_diverging(paper_json):
    for method in ("rbfnn", "ngftsmc"):
        m = paper_json["controllers"][method]
        assert m["diverged"] is None
        assert m["completed_s"] == pytest.approx(4.0, abs=1e-3)
        for ch in ("z", "pitch", "yaw"):
            assert m["bounded"][ch], ch
        assert m["hold"]["force_mean_n"] == pytest.approx(10.0, abs=0.05)
        for phase in ("ramp", "hold"):
            for key in ("force_error_max_n", "force_error_rms_n"):
                assert math.isfinite(m[phase][key])
        assert set(m["torque"]) == {"u2", "u3", "u4"}
        assert {"u1_mean_abs_step_n", "u3_mean_abs_step"} <= set(m["chatter"])
    # roll: either bounded or the report says why not
    if not all(paper_json["controllers"][m]["bounded"]["roll"] for m in ("rbfnn", "ngftsmc")):
        assert any("Eq. 29" in f for f in paper_json["findings"])
        lvl = paper_json["lateral_level"]["controllers"]
        assert all(lvl[m]["bounded"]["roll"] and lvl[m]["diverged"] is None for m in lvl)


def test_claims_are_reported_with_a_verdict(paper_json):
    claims = paper_json["claims"]
    assert len(claims) >= 4
    for c in claims:
        assert c["holds"] in (True, False, None) and c["paper"] and "ours" in c
    assert set(paper_json["torque_ratios"]) == {f"{k}_mean_abs_rbfnn_over_ngftsmc" for k in ("u2", "u3", "u4")}


def test_physical_scenario_formulas(paper_json):
    phys = paper_json["physical"]
    for m in ("rbfnn", "ngftsmc"):
        assert phys["physical"][m]["hold_force_mean_n"] == pytest.approx(10.0, abs=0.1)
        # SPEC section 3: the paper's Eq. 6 on a real 30 deg slope forms about 5 N
        assert phys["paper"][m]["hold_force_mean_n"] == pytest.approx(5.05, abs=0.1)
        assert phys["physical"][m]["diverged"] is None
        # contact may break briefly early in the ramp (x is open loop in the paper's split); it must
        # be reported, and the hold must have it back
        assert phys["physical"][m]["contact_lost_total_s"] < 0.5
        assert phys["physical"][m]["hold"]["force_error_max_n"] < 0.5
        assert "contact_lost_s" in phys["physical-disturbed"][m]


def test_identical_disturbances_for_both_controllers_and_deterministic_runs():
    sc = Scenario(duration_s=2.2, dt_s=1e-3)
    np.testing.assert_array_equal(disturbance_table(sc), disturbance_table(sc))
    assert not np.array_equal(disturbance_table(sc), disturbance_table(Scenario(duration_s=2.2, seed=2)))
    a, b = run(sc, "rbfnn"), run(sc, "rbfnn")
    np.testing.assert_array_equal(a.series["u1_n"], b.series["u1_n"])


def test_loop_period_sweep_bounds():
    """Table 2 gains stay bounded at 1 ms and diverge at 100 Hz, with either controller."""
    for method in ("rbfnn", "ngftsmc"):
        slow = run(Scenario(dt_s=1e-2), method)
        assert slow.diverged is not None and ("pitch" in slow.diverged or "z" in slow.diverged)
        fast = run(Scenario(dt_s=1e-3, duration_s=2.5), method)
        assert fast.diverged is None


def test_sweep_report(monkeypatch):
    monkeypatch.setattr(study, "SWEEP_PERIODS_S", (1e-3, 1e-2))
    monkeypatch.setattr(command, "SWEEP_PERIODS_S", (1e-3, 1e-2))
    args = build_parser().parse_args(["paper", "--scenario", "paper", "--sweep-dt", "--dt", "1e-3", "--jobs", "2"])
    report, _ = command.build_report(args)
    sw = report["sweep"]
    assert sw["periods_s"] == [1e-3, 1e-2]
    assert sw["largest_bounded_period_s"] == {"rbfnn": 1e-3, "ngftsmc": 1e-3}
    assert any("Largest loop period" in f for f in report["findings"])
    text = command.format_text(report)
    assert "loop-period sweep" in text
    assert "HOLD" in text


def test_figures_and_series(tmp_path):
    runs = {f"paper/{m}": run(Scenario(dt_s=1e-3, duration_s=2.2), m) for m in ("rbfnn", "ngftsmc")}
    pngs = write_figures(runs, tmp_path / "fig", "test")
    assert len(pngs) == len(FIGURES) == 11
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
    npz = write_series(runs, tmp_path)
    data = np.load(npz[0])
    assert data["t_s"].shape == data["force_n"].shape and data["t_s"][-1] > 2.0


def test_metrics_of_a_short_run():
    res = run(Scenario(dt_s=1e-3, duration_s=2.2, disturbance=False), "ngftsmc")
    m = run_metrics(res)
    assert m["diverged"] is None
    assert m["ramp"]["force_error_max_n"] < 0.05
    assert m["z_reach_time_s"] == 0.0


def test_cli_rejects_bad_options():
    out = subprocess.run([sys.executable, "-m", "companion.cli", "paper", "--dt", "-1"], capture_output=True, text=True)
    assert out.returncode == 2 and "dt_s" in out.stderr
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "paper", "--jobs", "0"], capture_output=True, text=True
    )
    assert out.returncode == 2 and "--jobs" in out.stderr


def test_help_texts():
    for cmd in (["--help"], ["paper", "--help"], ["bench", "--help"], ["bench", "control", "--help"]):
        out = subprocess.run([sys.executable, "-m", "companion.cli", *cmd], capture_output=True, text=True)
        assert out.returncode == 0 and "usage: uam" in out.stdout

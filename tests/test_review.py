"""`uam review` on logs of real rehearsals flown in this test run: metrics agree with values computed here from the
raw logged samples, `--check` passes a good flight and fails one flown against a moved target naming the limit,
plots and report are written, truncated and foreign files behave, a log without truth is reviewed from the
estimate and the load cell."""

from __future__ import annotations

import io
import json
import math
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from companion.cli import build_parser
from companion.log.reader import read_log, read_raw
from companion.log.topics import CONTROL_CYCLE, TIMING_CYCLE
from companion.review.limits import LimitsError, check, load_limits
from companion.review.metrics import frames_lost, percentile, settling_time_s

# one xdist worker runs this module's tests: the `good` and `moved` rehearsals are flown once for all of them
pytestmark = pytest.mark.xdist_group("review-flights")

ROOT = Path(__file__).resolve().parents[1]
LIMITS = ROOT / "deploy" / "review-limits.yaml"


def _rehearse(out: Path, *args: str) -> dict[str, Any]:
    proc = subprocess.run(
        [sys.executable, "-m", "companion.cli", "rehearse", "--no-gcs", "--json", "--out", str(out), *args],
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert (out / "flight.mcap").is_file(), proc.stderr[-2000:]
    return json.loads(proc.stdout)


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """The default rehearsal with the load cell fitted: truth, estimate and load cell in one log."""
    out = tmp_path_factory.mktemp("good") / "run"
    summary = _rehearse(out, "--load-cell")
    assert summary["passed"], summary["failures"]
    return out / "flight.mcap", summary


@pytest.fixture(scope="module")
def moved(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The companion told the target is 0.3 m north of where the SITL has it."""
    out = tmp_path_factory.mktemp("moved") / "run"
    _rehearse(out, "--companion-extra", "target: {point_ned_m: [3.3, 0.0, -0.866025]}")
    return out / "flight.mcap"


def review(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    args = build_parser().parse_args(["review", *argv])
    code = int(args.func(args))
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def review_json(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict[str, Any]]:
    code, out, err = review(capsys, *argv, "--json")
    assert out, err
    return code, json.loads(out)


def _stats(errors: list[float]) -> tuple[float, float, float]:
    return max(abs(e) for e in errors), math.sqrt(sum(e * e for e in errors) / len(errors)), statistics.fmean(errors)


def test_metrics_agree_with_the_raw_samples(good, capsys):
    log, summary = good
    code, m = review_json(capsys, str(log))
    assert code == 0 and m["log_truncated"] is False and m["truth"] and m["load_cell"]
    cycles = [r.payload for r in read_log(log, [CONTROL_CYCLE])]
    timing = [r.payload for r in read_log(log, [TIMING_CYCLE])]
    for phase in ("ramp", "hold", "release"):
        rows = [p for p in cycles if p["phase"] == phase]
        st = m["phases"][phase]
        assert st["samples"] == len(rows)
        truth = [p["truth_normal_force_n"] - p["force_ref_n"] for p in rows if p["truth_normal_force_n"] is not None]
        est = [p["force_estimate_n"] - p["force_ref_n"] for p in rows if p["force_estimate_n"] is not None]
        for prefix, errs in (("force_error", truth), ("estimate_force_error", est)):
            mx, rms, mean = _stats(errs)
            assert st[f"{prefix}_max_n"] == pytest.approx(mx, abs=1e-4)
            assert st[f"{prefix}_rms_n"] == pytest.approx(rms, abs=1e-4)
            assert st[f"{prefix}_mean_n"] == pytest.approx(mean, abs=1e-4)
        # the keys `uam rehearse --json` has mean the same thing and carry the same values
        for key in ("samples", "force_error_max_n", "force_error_rms_n", "force_error_mean_n"):
            assert st[key] == summary["phases"][phase][key], (phase, key)
        tilt = max(p["tilt_rad"] for p in rows)
        assert st["tilt_max_deg"] == pytest.approx(math.degrees(tilt), abs=0.01)
    hold = [p for p in cycles if p["phase"] == "hold"]
    assert m["phases"]["hold"]["thrust_saturated_s"] == pytest.approx(
        sum(p["dt_s"] for p in hold if p.get("thrust_limited")), abs=1e-3
    )
    compute = [p["compute_s"] for p in timing]
    assert m["compute_p99_ms"] == pytest.approx(1e3 * percentile(compute, 99), abs=1e-3)
    assert m["overruns"] == max(p["overruns"] for p in timing)
    assert m["compute_p99_ms"] == summary["compute_p99_ms"] and m["max_tilt_deg"] == summary["max_tilt_deg"]
    assert m["contact_lost"] is False and m["last_phase"] == "done" and m["aborts"] == []
    assert [p["phase"] for p in m["phase_log"]] == [p["phase"] for p in summary["phase_log"]]
    assert m["link_frames_lost"] == 0 and m["link_rejected_frames"] == 0  # loopback: nothing lost
    assert m["phases"]["hold"]["settling_time_s"] is not None and m["phases"]["hold"]["overshoot_n"] >= 0.0
    assert m["config_understood"] and "inclination_deg: 30.0" in m["config_yaml"]


def test_check_passes_a_good_flight(good, capsys):
    code, out, _ = review(capsys, str(good[0]), "--check", str(LIMITS))
    assert code == 0, out
    assert "check: all" in out and "limits hold" in out


def test_check_fails_a_flight_against_a_moved_target_naming_the_limit(moved, capsys):
    code, out, _ = review(capsys, str(moved), "--check", str(LIMITS))
    assert code == 1, out
    failed = [ln for ln in out.splitlines() if ln.strip().startswith("FAILED")]
    assert failed, out
    assert any(key in out for key in ("phases.hold.", "contact_lost", "last_phase", "abort_count")), out


def test_out_writes_metrics_plots_and_a_self_contained_report(good, tmp_path, capsys):
    out = tmp_path / "review"
    code, text, _ = review(capsys, str(good[0]), "--out", str(out), "--check", str(LIMITS))
    assert code == 0, text
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["check"]["passed"] is True and "hold" in doc["phases"]
    pngs = sorted(out.glob("*.png"))
    assert {p.stem for p in pngs} == {"force", "force_error", "attitude", "thrust", "arm_angle", "timing"}
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000, p
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(pngs)  # embedded: opens offline
    assert "src='http" not in html and "limits hold" in html


def test_a_truncated_log_is_reviewed_to_where_it_ends(good, tmp_path, capsys):
    cut = tmp_path / "killed.mcap"
    data = good[0].read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    code, full = review_json(capsys, str(good[0]))
    code, m = review_json(capsys, str(cut))
    assert code == 0 and m["log_truncated"] is True
    assert 0.0 < m["reviewed_to_s"] < full["reviewed_to_s"]
    code, out, _ = review(capsys, str(cut), "--check", str(LIMITS))
    assert code == 1 and "TRUNCATED, reviewed to t = " in out and "FAILED log_truncated" in out


def test_foreign_files_get_one_line_and_exit_2(tmp_path, capsys):
    text = tmp_path / "notes.mcap"
    text.write_text("not a flight log\n")
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/camera/info", "json", sid)
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    for path in (text, other, tmp_path / "missing.mcap"):
        code, out, err = review(capsys, str(path))
        assert code == 2 and out == "" and len(err.strip().splitlines()) == 1, (path, err)
    assert "without the companion's topics" in review(capsys, str(other))[2]


def test_a_log_without_truth_is_reviewed_from_the_estimate_and_the_load_cell(good, capsys):
    code, m = review_json(capsys, str(good[0]), "--ignore-truth", "--check", str(LIMITS))
    assert code == 0, m["check"]
    assert m["truth"] is False and m["force_source"] == "load_cell" and m["contact_source"] == "load_cell"
    hold = m["phases"]["hold"]
    assert "force_error_max_n" not in hold  # truth only
    assert hold["estimate_force_error_max_n"] < 0.6 and hold["load_cell_force_error_max_n"] < 0.6
    assert hold["force_source"] == "load_cell" and hold["settling_time_s"] is not None


def test_baseline_puts_two_flights_side_by_side(good, moved, capsys):
    _, m = review_json(capsys, str(good[0]), "--baseline", str(moved))
    rows = {r["metric"]: r for r in m["baseline"]["comparison"]}
    r = rows["flight_time_s"]
    assert r["difference"] == pytest.approx(r["flight"] - r["baseline"])
    _, out, _ = review(capsys, str(good[0]), "--baseline", str(moved))
    assert "against the baseline" in out and "phases.hold.force_error_max_n" in out


def test_the_fast_reader_reads_what_mcap_reads(good):
    with open(good[0], "rb") as f:
        ref = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data) for _, c, m in make_reader(f).iter_messages()]
    fast = [(m.topic, m.log_time_ns, m.publish_time_ns, m.sequence, m.data) for m in read_raw(good[0])]
    assert fast == ref


# --- pure parts ------------------------------------------------------------------------------------------------


def test_settling_time():
    t = np.arange(10) * 0.1
    assert settling_time_s(t, np.zeros(10), 0.2) == 0.0
    assert settling_time_s(t, np.array([1.0, 0.5, 0.3, 0.1, 0, 0, 0, 0, 0, 0]), 0.2) == pytest.approx(0.3)
    assert settling_time_s(t, np.array([0, 0, 0, 0, 0, 0, 0, 0, 0, 1.0]), 0.2) is None


def test_frames_lost_per_link_and_per_component():
    # one counter for both components (ArduPilot, the SITL): interleaved, nothing lost
    shared = {(1, 1): np.array([0, 2, 4]), (1, 25): np.array([1, 3, 5])}
    order = {(1, 1): np.array([0, 2, 4]), (1, 25): np.array([1, 3, 5])}
    assert frames_lost(shared, order) == 0
    # a counter per component, one frame of component 1 lost (2 missing), wrapping at 255
    own = {(1, 1): np.array([254, 255, 1]), (1, 25): np.array([7, 8, 9])}
    assert frames_lost(own, {(1, 1): np.array([0, 1, 2]), (1, 25): np.array([3, 4, 5])}) == 1


def test_limits_file_errors_name_the_entry(tmp_path):
    bad = tmp_path / "l.yaml"
    for text, fragment in (
        ("limits: {x: {maxx: 1}}", "unknown key"),
        ("limits: {x: {max: nope}}", "x.max"),
        ("limits: {x: {}}", "no bound"),
        ("nolimits: 1", "'limits'"),
        ("limits: {x: {in: []}}", "x.in"),
        ("limits: {x: {in: done}}", "x.in"),
    ):
        bad.write_text(text)
        with pytest.raises(LimitsError, match=fragment):
            load_limits(bad)


def test_limits_semantics(tmp_path):
    f = tmp_path / "l.yaml"
    f.write_text("limits: {a: {max: 1}, b.c: {min: 2, if_present: true}, d: {equals: done}, e: {max: 0}}")
    limits = load_limits(f)
    results = check({"a": 1.5, "b": {"c": None}, "d": "done", "e": [1]}, limits)
    assert [r.passed for r in results] == [False, True, True, False]
    assert "a: 1.5 above the limit 1" in results[0].message and "e: 1 above" in results[3].message
    assert not check({}, limits)[0].passed  # a metric the log lacks fails unless if_present


def test_a_limit_of_allowed_values(tmp_path):
    f = tmp_path / "l.yaml"
    f.write_text("limits: {mission_end: {in: [done, handed_back], why: as planned}}")
    limits = load_limits(f)
    assert [r.passed for r in check({"mission_end": "handed_back"}, limits)] == [True]
    (bad,) = check({"mission_end": "pilot"}, limits)
    assert not bad.passed and "is 'pilot', must be one of 'done', 'handed_back' (as planned)" in bad.message


def test_the_hand_back_after_the_task_is_the_operator_flows_end_not_an_abort():
    from companion.review.metrics import ended_early, mission_end

    def log(*names: str) -> list[dict[str, object]]:
        return [{"t_s": float(i), "phase": n, "why": ""} for i, n in enumerate(names)]

    operator = log("arm", "calibrate", "hold", "release", "retract", "hover", "pilot")
    assert mission_end(operator) == "handed_back" and ended_early(operator) == []
    taken = log("arm", "calibrate", "hold", "pilot")  # the pilot took it mid-task
    assert mission_end(taken) == "pilot" and [p["phase"] for p in ended_early(taken)] == ["pilot"]
    landed = log("hold", "release", "retract", "hover", "return", "land", "done")
    assert mission_end(landed) == "done" and ended_early(landed) == []
    # no lift-off within its timeout: the autopilot's land mode from the take-off, an early end the review counts
    # as the rehearsal's score does (one rule); from an abort, the abort is the early end, not its landing
    no_liftoff = log("arm", "takeoff", "land", "done")
    assert [p["phase"] for p in ended_early(no_liftoff)] == ["land"] and mission_end(no_liftoff) == "done"
    aborted = log("hold", "abort", "land", "done")
    assert [p["phase"] for p in ended_early(aborted)] == ["abort"]
    assert mission_end([]) is None


def test_review_json_does_not_import_matplotlib(good):
    code = (
        "import sys; from companion.cli import main; "
        f"rc = main(['review', {str(good[0])!r}, '--json']); "
        "assert 'matplotlib' not in sys.modules; sys.exit(rc)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.load(io.StringIO(proc.stdout))["phases"]["hold"]["samples"] > 400

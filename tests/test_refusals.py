"""Missions that cannot be flown are refused before arming (issue 10 A), and bad config files are refused with one
line (issue 10 E): the pure bounds of companion/feasibility.py, their use in the config validation, and `uam fly`
(with and without --check) by subprocess."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from companion.config import ConfigError, config_from_mapping, flight_envelope
from companion.feasibility import (
    DISTURBANCE_RESERVE,
    FlightEnvelope,
    disturbance_tilt_rad,
    pitch_lag_rad,
    pitch_per_newton,
    tilt_rad,
    violations,
)
from companion.mission import Geometry, MissionParams
from companion.yamlfile import parse_yaml

ENDPOINT = "udpout:127.0.0.1:14550"
# the rehearsal's servo travel (companion/rehearse.py): -90..90 deg, so the joint never decides these tests
SERVO = {"angle_at_min_rad": -math.pi / 2, "angle_at_max_rad": math.pi / 2, "angle_min_rad": -math.pi / 2}
SERVO["angle_max_rad"] = math.pi / 2
WEIGHT_N = 1.8 * 9.80665


def slope(deg: float) -> Geometry:
    phi = math.radians(deg)
    return Geometry((-math.sin(phi), 0.0, math.cos(phi)), 0.4, 0.1, WEIGHT_N)


def cfg(**sections: object) -> dict[str, object]:
    return {"link": {"endpoint": ENDPOINT}, "servo": SERVO, **sections}


# ---- the pure bounds ------------------------------------------------------------------------------------


def test_equilibrium_tilt_and_its_derivative_follow_spec_section_3():
    g = slope(30.0)
    assert math.degrees(tilt_rad(g, 10.0)) == pytest.approx(29.1, abs=0.05)  # SPEC section 3's example
    assert math.degrees(tilt_rad(slope(60.0), 12.0)) == pytest.approx(41.7, abs=0.1)  # "about 42 deg"
    # d theta / d f = -n_x m g / |T|^2 (closed form of the derivative of atan2(-f n_x, m g - f n_z))
    t2 = 10.0**2 - 2.0 * WEIGHT_N * math.cos(math.radians(30.0)) * 10.0 + WEIGHT_N**2
    assert pitch_per_newton(g, 10.0) == pytest.approx(0.5 * WEIGHT_N / t2, rel=1e-6)
    assert pitch_per_newton(slope(0.0), 5.0) == 0.0  # a floor: the force does not move the pitch
    # the disturbance headroom atan(D / |T|), D = 10 % of the weight
    assert disturbance_tilt_rad(g, 10.0) == pytest.approx(math.atan(DISTURBANCE_RESERVE * WEIGHT_N / math.sqrt(t2)))
    assert pitch_lag_rad(g, 10.0, 2.0, 0.16) == pytest.approx(0.16 * 2.0 * pitch_per_newton(g, 10.0))


@pytest.mark.parametrize(
    ("inclination", "force"), [(30.0, 10.0), (0.0, 10.0), (60.0, 10.0), (90.0, 10.0), (90.0, 14.0), (45.0, 8.0)]
)
def test_flyable_missions_have_no_violations(inclination, force):
    env = FlightEnvelope(joint_min_rad=-math.pi / 2, joint_max_rad=math.pi / 2)
    assert violations(slope(inclination), MissionParams(force_n=force), env) == []


@pytest.mark.parametrize(
    ("inclination", "mission", "envelope", "pattern"),
    [
        # 1: tilt. SPEC's example, 12 N on 60 deg, needs 41.7 deg: above the loop's 40 deg clamp
        (60.0, {"force_n": 12.0}, {}, r"needs 41\.7 deg of tilt, above control\.tilt_max_deg = 40 deg"),
        # ... and under a 45 deg clamp it still leaves no headroom under the 45 deg abort
        (60.0, {"force_n": 12.0}, {"tilt_command_max_deg": 45.0}, r"41\.7 deg .* plus 6\.5 deg of headroom"),
        # 2: collective. 30 N on a wall: 34.8 N of collective, over 80 % of 42.9 N
        (90.0, {"force_n": 30.0, "ramp_s": 20.0}, {"tilt_command_max_deg": 70, "tilt_abort_deg": 80}, r"34\.8 N"),
        # ... a floor pushed with 15 N leaves 2.65 N, under 40 % of the weight
        (0.0, {"force_n": 15.0}, {}, r"leaves 2\.7 N of collective, below the 7\.1 N"),
        # ... 17 N lifts the 17.65 N vehicle off
        (0.0, {"force_n": 17.0}, {}, r"17 N cannot be formed .* lift the vehicle off"),
        # 3: rate. The issue's --ramp-s 0.5: 33.8 N/s, 161 deg/s of pitch, 26 deg behind
        (30.0, {"ramp_s": 0.5}, {}, r"mission\.ramp_s = 0\.5 s is too fast: .* 33\.8 N/s .* 161\.2 deg/s"),
        (30.0, {"release_s": 1.0}, {}, r"mission\.release_s = 1 s is too fast"),
        # 4: joint. A floor needs the arm straight down: 90 deg, beyond a 1 rad servo
        (0.0, {}, {"joint_max_rad": 1.0}, r"contact pose needs a joint angle of 90\.0 deg"),
    ],
)
def test_each_bound_names_its_limit(inclination, mission, envelope, pattern):
    env = FlightEnvelope(**{"joint_min_rad": -math.pi / 2, "joint_max_rad": math.pi / 2, **envelope})
    found = violations(slope(inclination), MissionParams(**mission), env)
    assert any(re.search(pattern, v) for v in found), found


def test_the_rate_bound_sits_between_the_default_ramp_and_the_issues_ramp():
    env = FlightEnvelope(joint_min_rad=-math.pi / 2, joint_max_rad=math.pi / 2)
    g = slope(30.0)
    shortest = [r for r in (0.5, 1.0, 1.3, 1.35, 1.5, 2.0, 5.0) if not violations(g, MissionParams(ramp_s=r), env)]
    assert shortest[0] == 1.35  # derived: 1.32 s on defaults (a slower attitude loop needs longer)
    # the bound scales with the attitude loop's time constant: 0.3 s needs 0.3 / 0.16 times as long (2.48 s)
    slow = FlightEnvelope(joint_min_rad=-1.5, joint_max_rad=1.5, attitude_time_constant_s=0.3)
    assert violations(g, MissionParams(ramp_s=2.5), slow) == []
    (refused,) = violations(g, MissionParams(ramp_s=2.4), slow)
    assert refused.endswith("(at least 2.48 s)"), refused


# ---- in the config validation ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "sections",
    [
        {},  # the default mission
        # the rehearsal variants of tests/test_rehearse.py (their config side: slope, flavour, rate)
        {"target": {"inclination_deg": 0.0}},
        {"target": {"inclination_deg": 60.0}},
        {"target": {"inclination_deg": 90.0}},
        {"autopilot": {"flavor": "px4"}},
        {"autopilot": {"attitude_rate_hz": 250.0}, "control": {"rate_hz": 250.0}},
        {"autopilot": {"attitude_rate_hz": 50.0}, "control": {"rate_hz": 50.0}},
        {"load_cell": {"enabled": True}},
    ],
)
def test_the_default_mission_and_the_rehearsal_variants_are_accepted(sections):
    c = config_from_mapping(cfg(**sections))
    g = Geometry(c.target.normal_m, c.vehicle.arm_length_m, c.vehicle.arm_base_offset_m, c.vehicle.weight_n)
    assert violations(g, c.mission, flight_envelope(c)) == []


def test_the_envelope_comes_from_the_config():
    c = config_from_mapping(cfg(safety={"tilt_max_deg": 50.0}, control={"attitude_time_constant_s": 0.3}))
    env = flight_envelope(c)
    assert (env.tilt_command_max_deg, env.tilt_abort_deg, env.attitude_time_constant_s) == (40.0, 50.0, 0.3)
    # linear thrust model: throttle 0.9 at hover 0.37 is 2.43 W = 42.9 N, under vehicle.thrust_max_n = 48 N
    assert env.thrust_high_n == pytest.approx(0.9 / 0.37 * 1.8 * 9.80665)
    assert env.thrust_low_n == 0.0
    assert env.collective_min_weight_fraction == pytest.approx(0.4)  # 1 / contact_lateral_filter_full
    assert (env.joint_min_rad, env.joint_max_rad) == (-math.pi / 2, math.pi / 2)


def test_config_validation_refuses_with_the_first_violation_on_one_line():
    with pytest.raises(ConfigError, match=r"^mission\.ramp_s = 0\.5 s is too fast") as info:
        config_from_mapping(cfg(mission={"ramp_s": 0.5}))
    assert "\n" not in str(info.value)
    with pytest.raises(ConfigError, match=r"^mission\.force_n = 20 N needs 48\.6 deg .* \(and 2 more\)$"):
        config_from_mapping(cfg(target={"inclination_deg": 90.0}, mission={"force_n": 20.0}))
    # a slower attitude loop than the default makes the default ramp too fast for a steep slope
    with pytest.raises(ConfigError, match=r"mission\.ramp_s = 5 s is too fast"):
        config_from_mapping(cfg(control={"attitude_time_constant_s": 0.9}))


# ---- `uam fly` by subprocess ----------------------------------------------------------------------------


def fly(path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion.cli", "fly", "--config", str(path), *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


BAD_FILES: dict[str, tuple[bytes, str]] = {
    "latin1": (b"link: {endpoint: 'udpout:127.0.0.1:9'}\n# caf\xe9\n", r"is not UTF-8 text: byte 0xe9 at offset 44"),
    "duplicate": (
        b"link: {endpoint: 'udpout:127.0.0.1:9'}\nmission:\n  force_n: 5\n  ramp_s: 6\n  force_n: 7\n",
        r"duplicate key 'force_n' \(first at line 3\) at line 5",
    ),
    "duplicate_section": (
        b"link: {endpoint: 'udpout:127.0.0.1:9'}\nmission: {force_n: 5}\nmission: {force_n: 7}\n",
        r"duplicate key 'mission'",
    ),
    "log_dir_number": (b"link: {endpoint: 'udpout:127.0.0.1:9'}\nlog: {dir: 5}\n", r"log\.dir = 5 must be a directory"),
    "string_for_number": (
        b"link: {endpoint: 'udpout:127.0.0.1:9'}\nmission: {force_n: ten}\n",
        r"MissionParams\.force_n = 'ten' is not a number",
    ),
    "list_for_mapping": (b"link: {endpoint: 'udpout:127.0.0.1:9'}\ncontrol: [1, 2]\n", r"control: expected a mapping"),
    "nested_list": (
        b"link: {endpoint: 'udpout:127.0.0.1:9'}\ncontrol: {position_gains: [1]}\n",
        r"control\.position_gains: expected a mapping",
    ),
    "bad_yaml": (b"link: {endpoint: [unclosed\n", r"is not valid YAML: expected ',' or ']'.* at line 2"),
    "too_fast_ramp": (
        b"link: {endpoint: 'udpout:127.0.0.1:9'}\nmission: {ramp_s: 0.5}\n",
        r"mission\.ramp_s = 0\.5 s is too fast",
    ),
}


def assert_refused_in_one_line(path: Path, code: int, out: str, err: str, pattern: str) -> None:
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and out == "", (code, out, err)
    assert lines[0].startswith(f"uam fly: config file {path}")
    assert re.search(pattern, lines[0]), lines[0]


@pytest.mark.parametrize("check", [True, False], ids=["check", "run"])
@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_fly_refuses_a_bad_file_with_one_line_and_exit_2(tmp_path, capsys, name, check):
    # in this process (the CLI's path less the interpreter start); by subprocess below
    from companion.cli import main

    body, pattern = BAD_FILES[name]
    path = tmp_path / "companion.yaml"
    path.write_bytes(body)
    log = tmp_path / "flight.mcap"
    code = main(["fly", "--config", str(path), *(["--check"] if check else ["--log", str(log)])])
    out, err = capsys.readouterr()
    assert_refused_in_one_line(path, code, out, err, pattern)
    assert not log.exists() and not log.parent.joinpath("runs").exists()  # nothing flown, nothing logged


@pytest.mark.parametrize(("name", "check"), [("latin1", False), ("duplicate", True), ("log_dir_number", False)])
def test_fly_refuses_a_bad_file_by_subprocess(tmp_path, name, check):
    body, pattern = BAD_FILES[name]
    path = tmp_path / "companion.yaml"
    path.write_bytes(body)
    log = tmp_path / "flight.mcap"
    proc = fly(path, *(["--check"] if check else ["--log", str(log)]))
    assert_refused_in_one_line(path, proc.returncode, proc.stdout, proc.stderr, pattern)
    assert not log.exists()


def test_yaml_merge_keys_may_still_be_overridden():
    # `<<` merges are not duplicates: YAML lets the mapping's own key win
    assert parse_yaml("a: &x {b: 1, c: 2}\nd:\n  <<: *x\n  b: 3\n") == {"a": {"b": 1, "c": 2}, "d": {"b": 3, "c": 2}}
    with pytest.raises(yaml.YAMLError, match="duplicate key 'b'"):
        parse_yaml("d: {b: 1, c: 2, b: 3}\n")


def test_a_good_file_passes_the_check(tmp_path):
    path = tmp_path / "companion.yaml"
    path.write_text("link: {endpoint: 'udpout:127.0.0.1:9'}  # caf\u00e9, UTF-8\n", encoding="utf-8")
    proc = fly(path, "--check")
    lines = proc.stdout.splitlines()
    assert proc.returncode == 0 and lines[0] == f"{path}: valid", proc.stderr
    # it says what it validated (issue 12)
    assert [line.split()[0] for line in lines[1:]] == [
        "link",
        "flavour",
        "control",
        "mission",
        "limits",
        "servo",
        "log",
    ]

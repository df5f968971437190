"""`uam fly` configuration (companion/config.py): defaults, unknown keys, ranges, cross-checks, files."""

import dataclasses
import math
from pathlib import Path

import pytest

from companion.config import CompanionConfig, ConfigError, config_from_mapping, load_config
from companion.control.flight import FLIGHT_POSITION_GAINS, FLIGHT_RBF
from companion.control.thrust_model import HoverCalibrationParams, ThrustModelParams
from companion.mission import MissionParams
from companion.safety import SafetyLimits
from companion.servo import ServoConfig

ENDPOINT = "udpout:127.0.0.1:14550"
MINIMAL = {"link": {"endpoint": ENDPOINT}}
REPO = Path(__file__).resolve().parents[1]


def cfg(**sections) -> dict:
    return {**MINIMAL, **sections}


def test_minimal_config_takes_the_documented_defaults():
    c = config_from_mapping(MINIMAL)
    assert isinstance(c, CompanionConfig)
    assert c.link.endpoint == ENDPOINT
    assert (c.link.source_system, c.link.source_component) == (1, 191)
    assert c.mission == MissionParams()
    assert c.servo == ServoConfig()
    assert c.safety == SafetyLimits()
    assert c.thrust_model == ThrustModelParams()
    assert c.hover_calibration == HoverCalibrationParams()
    assert (c.autopilot.flavor, c.autopilot.attitude_rate_hz) == ("auto", 100.0)
    assert (c.control.method, c.control.rate_hz, c.control.trigger) == ("rbfnn", 100.0, "attitude")
    assert c.control.period_s == pytest.approx(0.01)
    assert c.control.position_gains == FLIGHT_POSITION_GAINS and c.control.rbf == FLIGHT_RBF
    assert not c.control.attitude_feedforward and not c.load_cell.enabled
    assert (c.vehicle.mass_kg, c.vehicle.arm_length_m, c.vehicle.arm_base_offset_m) == (1.8, 0.4, 0.1)
    assert c.vehicle.weight_n == pytest.approx(1.8 * 9.80665)
    assert c.target.point_ned_m == (3.0, 0.0, -1.0)
    assert c.target.normal_m == pytest.approx((-0.5, 0.0, math.sqrt(3) / 2))
    assert c.log.dir == "runs"
    # a section given as null takes its defaults too
    assert config_from_mapping(cfg(mission=None)).mission == MissionParams()


def test_flight_params_come_from_the_vehicle_and_control_sections():
    c = config_from_mapping(
        cfg(vehicle={"mass_kg": 2.5, "thrust_max_n": 60.0}, control={"tilt_max_deg": 25.0, "force_trim_max_n": 2.0})
    )
    fp = c.flight_params()
    assert (fp.mass_kg, fp.thrust_max_n, fp.tilt_max_deg, fp.force_trim_max_n) == (2.5, 60.0, 25.0, 2.0)
    assert fp.weight_n == pytest.approx(2.5 * 9.80665)
    assert (fp.arm_length_m, fp.arm_base_offset_m) == (0.4, 0.1)


def test_values_are_taken_from_the_mapping():
    c = config_from_mapping(
        cfg(
            mission={"force_n": 6.0, "takeoff": False},
            target={"inclination_deg": 90.0, "point_ned_m": [1, 2, -3]},
            servo={"angle_at_min_rad": -0.5, "angle_min_rad": -0.5},  # a wall: the arm points a little up
        )
    )
    assert c.mission.force_n == 6.0 and c.mission.takeoff is False
    assert c.mission.ramp_s == MissionParams().ramp_s  # the rest of the section keeps its defaults
    assert c.target.point_ned_m == (1.0, 2.0, -3.0)
    assert c.target.normal_m == pytest.approx((-1.0, 0.0, 0.0), abs=1e-12)


def test_a_partial_gain_section_keeps_the_flight_defaults_for_the_rest():
    c = config_from_mapping(cfg(control={"position_gains": {"alpha1": 1.5}, "rbf": {"learning_rate_xi": 0.5}}))
    assert c.control.position_gains == dataclasses.replace(FLIGHT_POSITION_GAINS, alpha1=1.5)
    assert c.control.rbf == dataclasses.replace(FLIGHT_RBF, learning_rate_xi=0.5)
    assert config_from_mapping(cfg(control={"position_gains": {}})).control.position_gains == FLIGHT_POSITION_GAINS


# ---- unknown keys --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "section",
    [
        "link",
        "autopilot",
        "vehicle",
        "target",
        "control",
        "thrust_model",
        "hover_calibration",
        "mission",
        "servo",
        "load_cell",
        "safety",
        "log",
    ],
)
def test_each_section_rejects_an_unknown_key_naming_the_path(section):
    body = {"endpoint": ENDPOINT, "bogus": 1} if section == "link" else {"bogus": 1}
    with pytest.raises(ConfigError, match=rf"^{section}: unknown key\(s\) bogus; known keys: "):
        config_from_mapping({**MINIMAL, section: body})


def test_unknown_keys_are_named_with_their_nested_path():
    with pytest.raises(ConfigError, match=r"^mission: unknown key\(s\) forcee; known keys: .*force_n"):
        config_from_mapping(cfg(mission={"forcee": 10.0}))
    with pytest.raises(ConfigError, match=r"^control\.position_gains: unknown key\(s\) alpha3"):
        config_from_mapping(cfg(control={"position_gains": {"alpha3": 1.0}}))
    with pytest.raises(ConfigError, match=r"^log\.writer: unknown key\(s\) x"):
        config_from_mapping(cfg(log={"writer": {"x": 1}}))
    with pytest.raises(ConfigError, match=r"^unknown key\(s\) misson; known keys: "):
        config_from_mapping(cfg(misson={}))


def test_not_a_mapping_and_missing_link():
    with pytest.raises(ConfigError, match="mapping at its top level"):
        config_from_mapping([1, 2])
    with pytest.raises(ConfigError, match=r"^link: missing"):
        config_from_mapping({"mission": {}})
    with pytest.raises(ConfigError, match=r"^link: .*endpoint"):
        config_from_mapping({"link": {}})
    with pytest.raises(ConfigError, match=r"endpoint 'com3' not understood"):
        config_from_mapping({"link": {"endpoint": "com3"}})
    with pytest.raises(ConfigError, match=r"^mission: expected a mapping"):
        config_from_mapping(cfg(mission=5))


# ---- ranges --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("section", "key", "value", "pattern"),
    [
        ("mission", "force_n", 100.0, r"force_n = 100\.0 is out of range; allowed: \(0, 60\] \(N\)"),
        ("mission", "ramp_s", 0.0, r"ramp_s = 0\.0 is out of range; allowed: \[0\.1, 120\] \(s\)"),
        ("vehicle", "mass_kg", 0.0, r"vehicle\.mass_kg = 0\.0 is out of range; allowed: \[0\.05, 50\] \(kg\)"),
        ("control", "rate_hz", 500.0, r"control\.rate_hz = 500\.0 is out of range; allowed: \[50, 250\] \(Hz\)"),
        ("target", "inclination_deg", 95.0, r"target\.inclination_deg = 95\.0 is out of range; allowed: \[0, 90\]"),
        ("autopilot", "attitude_rate_hz", 5.0, r"autopilot\.attitude_rate_hz = 5\.0 is out of range"),
        ("safety", "force_max_n", -1.0, r"force_max_n = -1\.0 is out of range; allowed: \[0, 500\] \(N\)"),
        ("vehicle", "mass_kg", "heavy", r"vehicle\.mass_kg = 'heavy' is not a number"),
        ("control", "tilt_max_deg", math.nan, r"control\.tilt_max_deg = nan is not finite"),
    ],
)
def test_out_of_range_values_name_key_value_and_range(section, key, value, pattern):
    with pytest.raises(ConfigError, match=pattern) as info:
        config_from_mapping(cfg(**{section: {key: value}}))
    assert str(info.value).startswith(f"{section}")


@pytest.mark.parametrize(
    ("section", "body", "pattern"),
    [
        ("control", {"method": "pid"}, r"control\.method = 'pid'; allowed: rbfnn, ngftsmc"),
        ("control", {"trigger": "sometimes"}, r"control\.trigger = 'sometimes'; allowed: attitude, fixed"),
        ("autopilot", {"flavor": "inav"}, r"autopilot\.flavor = 'inav'; allowed: auto, ardupilot, px4"),
        ("mission", {"takeoff": "yes"}, r"MissionParams\.takeoff = 'yes' must be true or false"),
        ("mission", {"preload_n": 3.0, "force_n": 2.0}, r"preload_n = 3\.0 N must be below force_n = 2\.0 N"),
        ("target", {"point_ned_m": [1.0, 2.0]}, r"target\.point_ned_m = \[1\.0, 2\.0\] must be three finite numbers"),
        ("load_cell", {"name": "A_VERY_LONG_NAME"}, r"load_cell\.name = 'A_VERY_LONG_NAME'"),
    ],
)
def test_bad_choices_and_in_section_checks(section, body, pattern):
    with pytest.raises(ConfigError, match=pattern):
        config_from_mapping(cfg(**{section: body}))


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


# ---- cross-checks --------------------------------------------------------------------------------------


def test_contact_pose_outside_the_servo_limits():
    # a floor puts the arm straight down: 90 deg, beyond a servo limited to 1 rad (57.3 deg)
    with pytest.raises(ConfigError, match=r"^servo: the contact pose needs a joint angle of 90\.0 deg") as info:
        config_from_mapping(cfg(target={"inclination_deg": 0.0}, servo={"angle_max_rad": 1.0}))
    assert "target inclined 0 deg, force 10 N" in str(info.value)
    assert "0.0..57.3 deg" in str(info.value)
    # the same floor within the default 0..90 deg travel is fine
    assert config_from_mapping(cfg(target={"inclination_deg": 0.0})).target.inclination_deg == 0.0


def test_stow_angle_outside_the_servo_limits():
    with pytest.raises(ConfigError, match=r"^servo: mission\.stow_joint_rad needs a joint angle of -28\.6 deg"):
        config_from_mapping(cfg(mission={"stow_joint_rad": -0.5}))


def test_force_at_or_above_the_safety_limit():
    with pytest.raises(ConfigError, match=r"mission\.force_n = 10 N must be below safety\.force_max_n = 10 N"):
        config_from_mapping(cfg(safety={"force_max_n": 10.0}))
    assert config_from_mapping(cfg(safety={"force_max_n": 10.5})).safety.force_max_n == 10.5


def test_force_that_would_lift_the_vehicle_off_a_floor():
    # 17 N up against a 17.65 N weight leaves 0.65 N of thrust, under the loop's 10 % floor (1.77 N)
    with pytest.raises(ConfigError, match=r"mission\.force_n = 17 N cannot be formed .* inclined 0 deg .* 17\.65 N"):
        config_from_mapping(cfg(target={"inclination_deg": 0.0}, mission={"force_n": 17.0}))
    # 15 N leaves 2.65 N: no lift-off, but too little collective for attitude authority (under 40 % of the weight;
    # companion/feasibility.py)
    with pytest.raises(ConfigError, match=r"mission\.force_n = 15 N leaves 2\.7 N of collective, below the 7\.1 N"):
        config_from_mapping(cfg(target={"inclination_deg": 0.0}, mission={"force_n": 15.0}))
    ok = config_from_mapping(cfg(target={"inclination_deg": 0.0}, mission={"force_n": 10.0}))
    assert ok.mission.force_n == 10.0
    # a heavier vehicle can push 17 N
    heavy = config_from_mapping(cfg(target={"inclination_deg": 0.0}, mission={"force_n": 17.0}, vehicle={"mass_kg": 3}))
    assert heavy.vehicle.mass_kg == 3


def test_a_calibration_that_could_never_finish():
    with pytest.raises(ConfigError, match=r"calibrate_timeout_s = 2 s is shorter .*hover_calibration\.window_s = 3 s"):
        config_from_mapping(cfg(mission={"calibrate_timeout_s": 2.0}, hover_calibration={"window_s": 3.0}))
    assert config_from_mapping(cfg(mission={"calibrate_timeout_s": 2.0})).mission.calibrate_timeout_s == 2.0


def test_log_dir_must_be_a_path():
    with pytest.raises(ConfigError, match=r"^log: log\.dir = 5 must be a directory path"):
        config_from_mapping(cfg(log={"dir": 5}))


def test_attitude_rate_below_the_control_rate():
    with pytest.raises(ConfigError, match=r"autopilot\.attitude_rate_hz = 50 is below control\.rate_hz = 100"):
        config_from_mapping(cfg(autopilot={"attitude_rate_hz": 50.0}))
    # a fixed-rate loop does not run on ATTITUDE samples
    c = config_from_mapping(cfg(autopilot={"attitude_rate_hz": 50.0}, control={"trigger": "fixed"}))
    assert c.control.trigger == "fixed"
    assert (
        config_from_mapping(cfg(autopilot={"attitude_rate_hz": 50.0}, control={"rate_hz": 50.0})).control.rate_hz == 50
    )


# ---- files ---------------------------------------------------------------------------------------------


def test_load_config_reads_a_file_and_returns_its_text(tmp_path):
    path = tmp_path / "companion.yaml"
    text = f"link:\n  endpoint: {ENDPOINT}\nmission:\n  force_n: 7.5  # N\n"
    path.write_text(text)
    c, got = load_config(path)
    assert got == text
    assert c.mission.force_n == 7.5


def test_load_config_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match=rf"^config file {missing}: No such file or directory"):
        load_config(missing)
    bad = tmp_path / "bad.yaml"
    bad.write_text("link: {endpoint: [unclosed\n")
    with pytest.raises(ConfigError, match=rf"^config file {bad} is not valid YAML"):
        load_config(bad)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(ConfigError, match=rf"^config file {empty}: link: missing"):
        load_config(empty)
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text(f"link:\n  endpoint: {ENDPOINT}\nmission:\n  forcee: 3\n")
    with pytest.raises(ConfigError, match=rf"^config file {wrong}: mission: unknown key\(s\) forcee"):
        load_config(wrong)


@pytest.mark.skipif(not (REPO / "deploy" / "companion.yaml").exists(), reason="deploy/companion.yaml not written yet")
def test_the_deployed_example_loads():
    c, text = load_config(REPO / "deploy" / "companion.yaml")
    assert text.strip()
    assert c.link.endpoint
    c.flight_params()

"""`uam sitl` configuration: YAML validated at start, CLI overrides, clear errors."""

import json
import subprocess
import sys

import pytest

from sitl.config import SitlConfig, config_from_mapping, load_config
from sitl.physics.world import World


def test_defaults_and_yaml(tmp_path):
    cfg = SitlConfig()
    assert cfg.flavor == "ardupilot" and cfg.vehicle == "x680"
    assert [str(e) for e in cfg.mavlink] == ["udpout:127.0.0.1:14550"]
    path = tmp_path / "sitl.yaml"
    path.write_text(
        "vehicle: paper\nflavor: px4\nseed: 3\nmavlink: [udpin:127.0.0.1:15000, tcpin:127.0.0.1:5760]\n"
        "clock: {lockstep: true}\nscenario: {load_cell_fitted: true, target: {inclination_deg: 60.0}}\n"
        "autopilot: {arming_settle_s: 0.0}\n"
    )
    cfg = load_config(path)
    assert (cfg.vehicle, cfg.flavor, cfg.seed, cfg.clock.lockstep) == ("paper", "px4", 3, True)
    assert cfg.scenario.load_cell_fitted and cfg.scenario.target.inclination_deg == 60.0
    assert cfg.autopilot.arming_settle_s == 0.0 and len(cfg.mavlink) == 2


@pytest.mark.parametrize(
    ("raw", "match"),
    [
        ({"flavour": "px4"}, "unknown key.*flavour"),
        ({"flavor": "betaflight"}, "flavor"),
        ({"seed": -1}, "seed"),
        ({"mavlink": ["udp:1.2.3.4"]}, "endpoint"),
        ({"clock": {"speedup": 0.0}}, "speedup"),
        ({"scenario": {"target": {"mu": -1.0}}}, "mu"),
        ({"autopilot": {"arming_settle_s": -5}}, "arming_settle_s"),
        ({"signing": {"require": True}}, "key_file"),
    ],
)
def test_bad_config_values_are_named(raw, match):
    with pytest.raises(ValueError, match=match):
        config_from_mapping(raw)


def test_cli_rejects_bad_config_before_serving(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("clock: {speedup: -3}\n")
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "sitl", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "speedup" in out.stderr
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "sitl", "--config", str(tmp_path / "none.yaml")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "none.yaml" in out.stderr
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "sitl", "--vehicle", "x999"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 2 and "x999" in out.stderr


def test_bench_sitl_prints_real_time_factor():
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "bench", "sitl", "--sim-seconds", "6", "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["sim_time_s"] >= 5.5 and res["real_time_factor"] > 0 and res["airborne"]
    # the same flight through the readable model, beside it (no speed asserted: the machines are shared)
    assert res["readable_real_time_factor"] > 0 and res["readable_sitl_step_us"] > 0
    assert res["kernel_speedup"] == res["real_time_factor"] / res["readable_real_time_factor"]
    # and through the Python kernel: the compiled one is what ran first, where the package built it
    assert res["kernel"] == ("c" if World.compiled_kernel_built() else "python")
    assert res["python_kernel_real_time_factor"] > 0 and res["python_kernel_sitl_step_us"] > 0
    assert res["compiled_speedup"] == res["real_time_factor"] / res["python_kernel_real_time_factor"]
    assert res["goal_real_time_factor"] == 50.0
    # the host's reference figure, same run: a physics step in plain-Python multiply-adds
    assert res["reference_median_us"] > 0 and res["reference_multiply_adds"] == 200
    assert res["sitl_step_references"] == res["sitl_step_us"] / res["reference_median_us"]


def test_sitl_config_physics_model(tmp_path):
    from sitl.config import config_from_mapping

    assert config_from_mapping({}).physics_model == "kernel"
    assert config_from_mapping({"physics_model": "readable"}).physics_model == "readable"
    assert config_from_mapping({"physics_model": "python-kernel"}).physics_model == "python-kernel"
    with pytest.raises(ValueError, match="physics_model = 'fast'; allowed: kernel, python-kernel, readable"):
        config_from_mapping({"physics_model": "fast"})


@pytest.mark.parametrize(
    ("model", "kernel"),
    [
        ("kernel", "c" if World.compiled_kernel_built() else "python"),
        ("python-kernel", "python"),
        ("readable", "readable"),
    ],
)
def test_the_physics_model_chooses_what_steps_the_world(model: str, kernel: str) -> None:
    from sitl.app import build_world_and_flavour

    world, _ = build_world_and_flavour(config_from_mapping({"physics_model": model}))
    assert world.kernel == kernel

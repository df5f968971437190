"""`uam sitl`: the MAVLink-speaking plant simulator as a command."""

from __future__ import annotations

import argparse
import dataclasses
import faulthandler
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from companion.mavlink.signing import SigningKey, load_signing_key
from sitl.config import DEFAULT_ENDPOINT, FLAVORS, PHYSICS_MODELS, SigningConfig, SitlConfig, load_config
from sitl.endpoints import parse_endpoint
from sitl.server import RunSummary, SitlServer

log = logging.getLogger("uam.sitl")

DESCRIPTION = (
    "Simulate the UAM (quadrotor, one-joint arm, contact with the target, wind, sensors) behind an emulated "
    "flight controller (ArduPilot Copter or PX4) that speaks MAVLink 2 on UDP, TCP or serial endpoints, so the "
    "companion, a ground station or MAVSDK/MAVProxy can fly it without hardware. Ctrl-C or SIGTERM stops it."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, metavar="FILE", help="SITL YAML config (see sitl/config.py)")
    p.add_argument(
        "--mavlink",
        action="append",
        metavar="ENDPOINT",
        help=f"udpout:HOST:PORT, udpin:HOST:PORT, tcpin:HOST:PORT or DEVICE,BAUD; repeat for more "
        f"clients (default {DEFAULT_ENDPOINT})",
    )
    p.add_argument("--flavor", choices=FLAVORS, help="emulated autopilot (default ardupilot)")
    p.add_argument("--vehicle", metavar="PRESET", help="paper, x680 (default) or a preset YAML file")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument(
        "--lockstep",
        action="store_true",
        help="advance one control period per SET_ATTITUDE_TARGET (fast, identical runs)",
    )
    clock.add_argument("--speedup", type=float, metavar="N", help="simulation time at N x wall time (default 1)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of simulation time")
    p.add_argument("--seed", type=int, help="random seed (default 1)")
    p.add_argument(
        "--signing-key",
        type=Path,
        metavar="FILE",
        help="MAVLink 2 signing key file (`uam keygen FILE` writes one): 32 bytes, 64 hex digits or a passphrase, "
        "readable by its owner only",
    )
    p.add_argument(
        "--require-signing",
        action="store_true",
        help="reject unsigned or wrongly signed commands and setpoints (needs --signing-key)",
    )
    p.add_argument(
        "--attitude-controller",
        choices=("ardupilot", "ngftsmc"),
        help="the emulated flight controller's attitude loop (default ardupilot)",
    )
    p.add_argument("--load-cell", action="store_true", help="fit the tip load cell (reported from its own component)")
    p.add_argument(
        "--arming-settle-s",
        type=float,
        metavar="S",
        help="refuse arming before this simulation time after boot (ArduPilot default 15)",
    )
    p.add_argument(
        "--physics-model",
        choices=PHYSICS_MODELS,
        help="kernel (default): the compiled kernel where the package built it (a C compiler at install), else the "
        "Python kernel; python-kernel: the Python kernel, bit for bit the same results, slower; readable: the "
        "readable model (one function per law), the same results within float rounding, slower still",
    )
    p.add_argument("--readable-physics", action="store_true", help="the same as --physics-model readable")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON when stopped")


def config_from_args(args: argparse.Namespace) -> SitlConfig:
    cfg = load_config(args.config) if args.config is not None else SitlConfig()
    changes: dict[str, Any] = {}
    if args.mavlink:
        changes["mavlink"] = tuple(parse_endpoint(e) for e in args.mavlink)
    for key in ("flavor", "vehicle", "seed"):
        if getattr(args, key) is not None:
            changes[key] = getattr(args, key)
    clock_changes: dict[str, Any] = {}
    if args.lockstep:
        clock_changes["lockstep"] = True
    if args.speedup is not None:
        clock_changes.update(lockstep=False, speedup=args.speedup)
    if args.duration is not None:
        clock_changes["duration_s"] = args.duration
    if clock_changes:
        changes["clock"] = dataclasses.replace(cfg.clock, **clock_changes)
    if args.signing_key is not None or args.require_signing:
        key = str(args.signing_key) if args.signing_key is not None else cfg.signing.key_file
        changes["signing"] = SigningConfig(key, args.require_signing or cfg.signing.require)
    ap_changes: dict[str, Any] = {}
    if args.attitude_controller is not None:
        ap_changes["attitude_controller"] = args.attitude_controller
    if args.arming_settle_s is not None:
        ap_changes["arming_settle_s"] = args.arming_settle_s
    if ap_changes:
        changes["autopilot"] = dataclasses.replace(cfg.autopilot, **ap_changes)
    if args.load_cell:
        changes["scenario"] = dataclasses.replace(cfg.scenario, load_cell_fitted=True)
    if args.readable_physics:
        changes["physics_model"] = "readable"
    elif args.physics_model is not None:
        changes["physics_model"] = args.physics_model
    return dataclasses.replace(cfg, **changes) if changes else cfg


def build_world_and_flavour(cfg: SitlConfig) -> tuple[Any, Any]:
    """The World and the flight-controller flavour a config describes."""
    from sitl.autopilot.ardupilot import ArduPilotFlavour
    from sitl.autopilot.attitude import (
        ArduAttitudeController,
        ArduAttitudeParams,
        NgftsmcAttitudeController,
        NgftsmcAttitudeParams,
        torque_per_unit_demand,
    )
    from sitl.autopilot.climb import ClimbRateController, ClimbRateParams
    from sitl.autopilot.mixer import MixerParams, QuadXMixer
    from sitl.autopilot.px4 import Px4Flavour
    from sitl.physics.presets import load_preset
    from sitl.physics.world import World, hover_thrust_fraction

    preset = load_preset(cfg.vehicle)
    model = cfg.physics_model
    rot = preset.rotors
    # the autopilot is configured for the vehicle's nominal motors (a thrust-model error lives in the world)
    mixer_params = MixerParams(
        spin_min=rot.motor_spin_min, spin_max=rot.motor_spin_max, thst_expo=rot.motor_thrust_expo
    )
    att_params = ArduAttitudeParams()
    if cfg.autopilot.attitude_controller == "ngftsmc":
        body = preset.body
        attitude: Any = NgftsmcAttitudeController(
            NgftsmcAttitudeParams(),
            (body.ixx_kg_m2, body.iyy_kg_m2, body.izz_kg_m2),
            torque_per_unit_demand(rot.motor_arm_m, rot.motor_thrust_max_n, rot.motor_yaw_torque_per_thrust_m),
        )
    else:
        attitude = ArduAttitudeController(att_params)
    climb = ClimbRateController(ClimbRateParams())
    if cfg.flavor == "ardupilot":
        values = {**att_params.ardupilot_params(), **mixer_params.ardupilot_params()}
        flavour: Any = ArduPilotFlavour(cfg.autopilot, attitude, QuadXMixer(mixer_params), climb, values)
    else:
        flavour = Px4Flavour(cfg.autopilot, attitude, QuadXMixer(mixer_params), climb)
    scenario = cfg.scenario
    if cfg.autopilot.start_airborne:
        clearance_m = -scenario.initial_pos_ned_m[2] - preset.gear.gear_height_m
        if clearance_m <= 0.0:
            raise ValueError(
                f"scenario.initial_pos_ned_m = {list(scenario.initial_pos_ned_m)}: a hover start there has the feet "
                f"{-clearance_m:.2f} m in the ground (they hang {preset.gear.gear_height_m:g} m below the centre): "
                "start it higher"
            )
        # a hover start trimmed as a pilot's hover leaves it: the rotors at the real vehicle's hover thrust and the
        # autopilot's altitude loop integrated to the throttle that gives it; at its hover parameter instead, a heavy
        # weak vehicle (+16 % mass, -13 % thrust) sank into a shallow target at the start
        throttle = min(hover_thrust_fraction(preset, scenario), 1.0)
        flavour.trim_hover_start(throttle)
        pwm = QuadXMixer(mixer_params).thrust_to_pwm(throttle)
        scenario = dataclasses.replace(scenario, initial_motor_pwm_us=pwm)
    world = World(preset, scenario, cfg.seed, readable=model == "readable", compiled=model == "kernel")
    return world, flavour


def build_server(cfg: SitlConfig) -> SitlServer:
    if cfg.link_faults.active:
        raise ValueError(
            "link_faults apply to the in-process transport only (uam rehearse --in-process, uam campaign); over a "
            "socket the operating system carries the bytes (on Linux, tc netem injects loss and delay there)"
        )
    # one SigningKey for all endpoints: one stream-timestamp table, so a frame replayed across links is old
    key = SigningKey(load_signing_key(Path(cfg.signing.key_file))) if cfg.signing.key_file is not None else None
    world, flavour = build_world_and_flavour(cfg)
    return SitlServer(world, flavour, cfg.mavlink, cfg.clock, key, cfg.signing.require, faults=cfg.faults)


def summary_dict(summary: RunSummary) -> dict[str, Any]:
    return {
        "sim_time_s": summary.sim_time_s,
        "wall_time_s": summary.wall_time_s,
        "real_time_factor": summary.real_time_factor,
        "physics_steps": summary.physics_steps,
        "step_wall_s": summary.step_wall_s,
        "crashed": summary.crashed,
        "crash_reason": summary.crash_reason,
        "links": {
            name: {
                "rx_messages": st.rx_messages,
                "tx_messages": st.tx_messages,
                "rx_bad": st.rx_bad,
                "rejected_signing": st.rejected_signing,
                "bad_reasons": dict(st.bad_reasons),
            }
            for name, st in summary.links.items()
        },
    }


def main(args: argparse.Namespace) -> int:
    try:
        cfg = config_from_args(args)
        server = build_server(cfg)
    except (ValueError, FileNotFoundError) as exc:
        print(f"uam sitl: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"uam sitl: {exc}", file=sys.stderr)
        return 1
    clock = cfg.clock
    pace = "lockstep" if clock.lockstep else f"speedup {clock.speedup:g}"
    log.info(
        "uam sitl: %s flavour, vehicle %s, %s, seed %d, physics kernel %s, endpoints %s",
        cfg.flavor,
        cfg.vehicle,
        pace,
        cfg.seed,
        server.world.kernel,
        ", ".join(str(e) for e in cfg.mavlink),
    )
    # `kill -USR1 <pid>` prints every thread's stack: how to see where a stuck simulation is
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    with server:
        server.install_signal_handlers()
        summary = server.run()
    if args.json:
        print(json.dumps(summary_dict(summary), indent=2))
    else:
        log.info(
            "stopped at sim time %.3f s after %.3f s wall (x%.1f)%s",
            summary.sim_time_s,
            summary.wall_time_s,
            summary.real_time_factor,
            f"; CRASHED: {summary.crash_reason}" if summary.crashed else "",
        )
        for name, st in summary.links.items():
            log.info(
                "link %s: rx %d, tx %d, bad %d, rejected (signing) %d",
                name,
                st.rx_messages,
                st.tx_messages,
                st.rx_bad,
                st.rejected_signing,
            )
    return 0

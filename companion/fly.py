"""`uam fly --config FILE`: run the companion on the vehicle (or against `uam sitl`)."""

from __future__ import annotations

import argparse
import asyncio
import datetime
import logging
import sys
from pathlib import Path

from companion.config import CompanionConfig, ConfigError, load_config

DESCRIPTION = (
    "Run the onboard companion: connect to the flight controller over MAVLink, fly the contact mission "
    "(approach, form and hold the force, release, retract) and log everything to MCAP. The config is validated "
    "before anything is sent. Setpoints go out only while the companion owns the vehicle (its own take-off, or "
    "a hand-over into GUIDED_NOGPS / OFFBOARD it saw); a mode change hands the vehicle back and never cuts thrust. "
    "Exit status: 0 mission done (operator flow: the pilot took the vehicle back after the task), 2 bad config, "
    "3 aborted or handed over (safe), 4 failed, 5 the autopilot fell silent (its failsafe has the vehicle)."
)
EXIT_CONFIG = 2
EXIT_START = 4  # the hardware or the log could not be opened: nothing was flown
log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, help="companion YAML config (example: deploy/companion.yaml)")
    p.add_argument(
        "--log", type=Path, default=None, help="MCAP file to write (default: <log.dir>/<UTC time>/flight.mcap)"
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="validate the config, print what was checked (link, flavour, mission, limits, servo) and exit",
    )
    p.add_argument(
        "--autopilot",
        action="store_true",
        help="with --check: also connect to the flight controller and read back its setup (the parameter file, "
        "--params) and stream rates: pass/fail per line, no arming, no thrust; exit 4 when one fails, 5 without a "
        "HEARTBEAT",
    )
    p.add_argument(
        "--params",
        type=Path,
        default=None,
        help="with --check --autopilot: parameter file to check against (default: the shipped deploy/ardupilot.param "
        "or deploy/px4.params for the flavour heard)",
    )


def default_log_path(log_dir: str) -> Path:
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    return Path(log_dir) / stamp / "flight.mcap"


def main(args: argparse.Namespace) -> int:
    try:
        config, text = load_config(args.config)
    except ConfigError as exc:
        print(f"uam fly: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    if args.check:
        print(f"{args.config}: valid")
        print(describe_config(config))
        if not args.autopilot:
            return 0
        return check_autopilot(config, args.params)
    if args.autopilot or args.params is not None:
        print("uam fly: --autopilot and --params go with --check", file=sys.stderr)
        return EXIT_CONFIG
    from companion.app import CompanionApp

    path = args.log if args.log is not None else default_log_path(config.log.dir)
    if path.exists():
        print(f"uam fly: log file {path} exists; a flight log is never overwritten", file=sys.stderr)
        return EXIT_CONFIG
    from companion.servo import BackendUnavailableError

    app = CompanionApp(config, text, str(args.config), path)
    try:
        code = asyncio.run(app.run())
    except (BackendUnavailableError, OSError) as exc:  # no serial port, no servo library/device, unwritable log
        print(f"uam fly: cannot start: {exc}", file=sys.stderr)
        return EXIT_START

    log.info("log: %s", path)
    return code


def describe_config(c: CompanionConfig) -> str:
    """What `--check` validated, one line per part (offline: nothing is sent)."""
    ep = c.link.parsed_endpoint
    signing = "signed (key file readable, mode 0600)" if c.link.signing_key_file else "unsigned"
    m, lim, sv = c.mission, c.safety, c.servo
    flow = "take-off flow (the companion arms and takes off)" if m.takeoff else "operator flow (the pilot hands over)"
    rows = [
        (
            "link",
            f"{ep.kind} {ep}, {signing}, as {c.link.source_system}/{c.link.source_component} to the "
            f"flight controller {c.link.autopilot_system}/{c.link.autopilot_component}",
        ),
        (
            "flavour",
            f"{c.autopilot.flavor}; streams ATTITUDE {c.autopilot.attitude_rate_hz:g} Hz, "
            f"LOCAL_POSITION_NED {c.autopilot.position_rate_hz:g} Hz; first HEARTBEAT: "
            + ("wait for ever" if c.autopilot.link_timeout_s <= 0 else f"within {c.autopilot.link_timeout_s:g} s"),
        ),
        ("control", f"{c.control.method} at {c.control.rate_hz:g} Hz ({c.control.trigger} trigger)"),
        (
            "mission",
            f"{m.force_n:g} N on a {c.target.inclination_deg:g} deg surface at {list(c.target.point_ned_m)} "
            f"NED: ramp {m.ramp_s:g} s, hold {m.hold_s:g} s, release {m.release_s:g} s; {flow}; flyable within the "
            "envelope (tilt, collective, force rate, joint range)",
        ),
        (
            "limits",
            f"force <= {lim.force_max_n:g} N, tilt <= {lim.tilt_max_deg:g} deg, position error <= "
            f"{lim.position_error_max_m:g} m, telemetry age <= {lim.telemetry_stale_s:g} s, setpoint gap <= "
            f"{lim.setpoint_gap_max_s:g} s; link lost exit after {m.link_lost_exit_s:g} s",
        ),
        (
            "servo",
            f"{sv.backend}"
            + (f" output {sv.servo_number}" if sv.backend == "mavlink" else "")
            + f", {sv.pwm_min_us:g}-{sv.pwm_max_us:g} us for {sv.angle_at_min_rad:.3f}..{sv.angle_at_max_rad:.3f} rad, "
            f"commanded within {sv.angle_min_rad:.3f}..{sv.angle_max_rad:.3f} rad at <= {sv.rate_limit_rad_s:g} rad/s",
        ),
        ("log", f"{c.log.dir}"),
    ]
    return "\n".join(f"  {name:8} {text}" for name, text in rows)


def check_autopilot(config: CompanionConfig, params: Path | None) -> int:
    """`--check --autopilot`: the flight controller's parameters and streams, pass/fail; no arming, no thrust."""
    from companion.app import EXIT_FAILED, EXIT_LINK_LOST
    from companion.fccheck import check_autopilot as run_check
    from companion.fccheck import format_report

    try:
        flavour, items = asyncio.run(run_check(config, params))
    except (OSError, ValueError) as exc:  # no port, an unreadable or malformed parameter file
        print(f"uam fly: --check --autopilot: {exc}", file=sys.stderr)
        return EXIT_FAILED
    print(f"flight controller on {config.link.endpoint}:")
    print(format_report(items))
    if flavour is None:
        return EXIT_LINK_LOST
    return EXIT_FAILED if any(i.status == "fail" for i in items) else 0

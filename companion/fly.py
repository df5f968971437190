"""`uam fly --config FILE`: run the companion on the vehicle (or against `uam sitl`)."""

from __future__ import annotations

import argparse
import asyncio
import datetime
import logging
import sys
from pathlib import Path

from companion.config import ConfigError, load_config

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
    p.add_argument("--check", action="store_true", help="validate the config, print it and exit")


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
        return 0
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

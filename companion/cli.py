"""`uam`: the project's one command line."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import Any


def _add_logging_flags(p: argparse.ArgumentParser, default: Any) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("-v", "--verbose", action="store_true", default=default, help="debug logging")
    g.add_argument(
        "--quiet", action="store_true", default=default, help="log warnings and errors only; no progress line"
    )


# (name, module, one-line help): a subcommand's module is imported only when that subcommand runs (or for the whole
# parser, `build_parser()`), so `uam fly` on the Pi loads neither the simulator nor the paper study
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("paper", "companion.paper.command", "reproduce the paper's simulation study, both controllers side by side"),
    ("sitl", "sitl.app", "MAVLink-speaking UAM simulator with ArduPilot or PX4 emulation"),
    ("fly", "companion.fly", "the onboard companion: fly the contact mission"),
    ("rehearse", "companion.rehearse", "fly the whole contact mission against the SITL, scored on ground truth"),
    ("campaign", "companion.campaign.command", "many rehearsals over swept scenarios: the measured envelope"),
    ("keygen", "companion.keygen", "write a new MAVLink 2 signing key file (mode 0600)"),
    ("review", "companion.review.command", "metrics, plots and a report of a flight log; --check gates on limits"),
    ("bench", "companion.bench", "benchmarks that print figures"),
)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; with `only`, the other subcommands are listed by name and help line alone."""
    from companion import __version__

    parser = argparse.ArgumentParser(
        prog="uam",
        description="Flight software for an unmanned aerial manipulator that forms and holds a contact force.",
    )
    parser.add_argument("--version", action="version", version=f"uam {__version__}")
    _add_logging_flags(parser, False)
    # the same flags after the subcommand (`uam fly --config F -v`); SUPPRESS keeps a flag given before it
    common = argparse.ArgumentParser(add_help=False)
    _add_logging_flags(common, argparse.SUPPRESS)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module_name, help_line in COMMANDS:
        if only is not None and name != only:
            sub.add_parser(name, parents=[common], help=help_line)
            continue
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, parents=[common], help=help_line, description=module.DESCRIPTION)
        if name == "bench":
            module.add_arguments(p, parents=[common])  # its own subcommands take the flags too
        else:
            module.add_arguments(p)
            p.set_defaults(func=module.main)
    return parser


def _command_in(argv: Sequence[str]) -> str | None:
    """The subcommand named in `argv` (the first word that is one), or None."""
    names = {name for name, _, _ in COMMANDS}
    for word in argv:
        if word in names:
            return word
        if not word.startswith("-"):
            return None  # a word that is no subcommand: argparse says so
    return None


def main(argv: Sequence[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else list(argv)
    command = _command_in(words)
    parser = build_parser(command) if command is not None else build_parser()
    args = parser.parse_args(words)
    if args.verbose and args.quiet:  # one before the subcommand, the other after it
        parser.error("-v/--verbose and --quiet exclude each other")
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())

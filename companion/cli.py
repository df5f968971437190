"""`uam`: the project's one command line."""

from __future__ import annotations

import argparse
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


def build_parser() -> argparse.ArgumentParser:
    from companion import __version__, bench
    from companion.paper import command as paper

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

    def add_parser(name: str, **kw: Any) -> argparse.ArgumentParser:
        return sub.add_parser(name, parents=[common], **kw)

    p = add_parser(
        "paper",
        help="reproduce the paper's simulation study, both controllers side by side",
        description=paper.DESCRIPTION,
    )
    paper.add_arguments(p)
    p.set_defaults(func=paper.main)
    from sitl import app as sitl_app

    s = add_parser(
        "sitl", help="MAVLink-speaking UAM simulator with ArduPilot or PX4 emulation", description=sitl_app.DESCRIPTION
    )
    sitl_app.add_arguments(s)
    s.set_defaults(func=sitl_app.main)
    from companion import fly

    f = add_parser("fly", help="the onboard companion: fly the contact mission", description=fly.DESCRIPTION)
    fly.add_arguments(f)
    f.set_defaults(func=fly.main)
    from companion import rehearse

    r = add_parser(
        "rehearse",
        help="fly the whole contact mission against the SITL, scored on ground truth",
        description=rehearse.DESCRIPTION,
    )
    rehearse.add_arguments(r)
    r.set_defaults(func=rehearse.main)
    from companion import keygen

    k = add_parser("keygen", help="write a new MAVLink 2 signing key file (mode 0600)", description=keygen.DESCRIPTION)
    keygen.add_arguments(k)
    k.set_defaults(func=keygen.main)
    from companion.review import command as review

    v = add_parser(
        "review",
        help="metrics, plots and a report of a flight log; --check gates on limits",
        description=review.DESCRIPTION,
    )
    review.add_arguments(v)
    v.set_defaults(func=review.main)
    b = add_parser("bench", help="benchmarks that print figures", description=bench.DESCRIPTION)
    bench.add_arguments(b, parents=[common])
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.verbose and args.quiet:  # one before the subcommand, the other after it
        parser.error("-v/--verbose and --quiet exclude each other")
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())

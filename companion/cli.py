"""`uam`: the project's one command line."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence


def build_parser() -> argparse.ArgumentParser:
    from companion import __version__, bench
    from companion.paper import command as paper

    parser = argparse.ArgumentParser(
        prog="uam",
        description="Flight software for an unmanned aerial manipulator that forms and holds a contact force.",
    )
    parser.add_argument("--version", action="version", version=f"uam {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    p = sub.add_parser(
        "paper",
        help="reproduce the paper's simulation study, both controllers side by side",
        description=paper.DESCRIPTION,
    )
    paper.add_arguments(p)
    p.set_defaults(func=paper.main)
    from sitl import app as sitl_app

    s = sub.add_parser(
        "sitl", help="MAVLink-speaking UAM simulator with ArduPilot or PX4 emulation", description=sitl_app.DESCRIPTION
    )
    sitl_app.add_arguments(s)
    s.set_defaults(func=sitl_app.main)
    from companion import fly

    f = sub.add_parser("fly", help="the onboard companion: fly the contact mission", description=fly.DESCRIPTION)
    fly.add_arguments(f)
    f.set_defaults(func=fly.main)
    from companion import rehearse

    r = sub.add_parser(
        "rehearse",
        help="fly the whole contact mission against the SITL, scored on ground truth",
        description=rehearse.DESCRIPTION,
    )
    rehearse.add_arguments(r)
    r.set_defaults(func=rehearse.main)
    from companion import keygen

    k = sub.add_parser(
        "keygen", help="write a new MAVLink 2 signing key file (mode 0600)", description=keygen.DESCRIPTION
    )
    keygen.add_arguments(k)
    k.set_defaults(func=keygen.main)
    from companion.review import command as review

    v = sub.add_parser(
        "review",
        help="metrics, plots and a report of a flight log; --check gates on limits",
        description=review.DESCRIPTION,
    )
    review.add_arguments(v)
    v.set_defaults(func=review.main)
    b = sub.add_parser("bench", help="benchmarks that print figures", description=bench.DESCRIPTION)
    bench.add_arguments(b)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())

"""`uam keygen FILE`: write a new MAVLink 2 signing key for `uam fly` (link.signing_key_file) and `uam sitl`
(--signing-key)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from companion.mavlink.signing import write_new_key

DESCRIPTION = (
    "Write a new random MAVLink 2 signing key (32 bytes as 64 hex digits) to FILE, readable by its owner only "
    "(mode 0600). The same file goes to the companion (link.signing_key_file) and, on the flight controller, "
    "to its signing setup. An existing file is never overwritten without --force. Exit status: 0 written, "
    "1 the file cannot be written, 2 it exists."
)
EXIT_EXISTS = 2
EXIT_WRITE = 1


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, metavar="FILE", help="the key file to create")
    p.add_argument("--force", action="store_true", help="replace FILE if it exists (the old key is lost)")


def main(args: argparse.Namespace) -> int:
    try:
        path = write_new_key(args.file, force=args.force)
    except FileExistsError:
        print(f"uam keygen: {args.file} exists; not overwritten (use --force to replace it)", file=sys.stderr)
        return EXIT_EXISTS
    except OSError as exc:
        print(f"uam keygen: cannot write {args.file}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_WRITE
    print(path)
    return 0

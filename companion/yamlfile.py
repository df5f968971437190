"""Reading a YAML configuration file: one place for the file, syntax and validation errors of `uam fly` and
`uam sitl` configs, each naming the file."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


def load_yaml_config(path: Path, build: Callable[[Any], T], error: type[ValueError] = ValueError) -> tuple[T, str]:
    """(build(parsed mapping), file text). An unreadable file, invalid YAML or a ValueError from `build` raises
    `error` with the file name in front; an empty file builds from an empty mapping (all defaults)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise error(f"config file {path}: {exc.strerror}") from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise error(f"config file {path} is not valid YAML: {exc}") from None
    try:
        return build(raw or {}), text
    except ValueError as exc:
        raise error(f"config file {path}: {exc}") from None

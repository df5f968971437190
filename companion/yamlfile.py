"""Reading a YAML configuration file: one place for the file, syntax and validation errors of `uam fly` and
`uam sitl` configs, each naming the file, each on one line.

The file must be UTF-8 (whatever the locale) and a key may appear only once in a mapping: PyYAML's own loaders
keep the last of two equal keys without a word, so a second `force_n:` further down a file would silently win.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a mapping with the same key twice."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Hashable, Any]:
        # the keys written in this mapping; keys merged in with << may be overridden, as YAML says
        seen: dict[Any, yaml.Node] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)  # type: ignore[no-untyped-call]
            if not isinstance(key, Hashable):
                continue  # PyYAML refuses it below, with its own message
            if key in seen:
                first = seen[key].start_mark.line + 1
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r} (first at line {first})", key_node.start_mark
                )
            seen[key] = key_node
        return super().construct_mapping(node, deep=deep)


def yaml_error_line(exc: yaml.YAMLError) -> str:
    """A PyYAML error as one line: what is wrong and where (its own message spans several lines)."""
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        what = exc.problem or exc.context or "syntax error"
        return f"{what}{where}"
    return " ".join(str(exc).split())


def parse_yaml(text: str) -> Any:
    """The document in `text` (safe types only); a duplicate key raises yaml.YAMLError."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader: safe types only


def load_yaml_config(path: Path, build: Callable[[Any], T], error: type[ValueError] = ValueError) -> tuple[T, str]:
    """(build(parsed mapping), file text). An unreadable file, a file that is not UTF-8, invalid YAML, a duplicate
    key or a ValueError from `build` raises `error` with the file name in front, on one line; an empty file builds
    from an empty mapping (all defaults)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise error(f"config file {path}: {exc.strerror}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(
            f"config file {path} is not UTF-8 text: byte 0x{data[exc.start]:02x} at offset {exc.start}"
        ) from None
    try:
        raw = parse_yaml(text)
    except yaml.YAMLError as exc:
        raise error(f"config file {path} is not valid YAML: {yaml_error_line(exc)}") from None
    try:
        return build(raw or {}), text
    except ValueError as exc:
        raise error(f"config file {path}: {' '.join(str(exc).split())}") from None

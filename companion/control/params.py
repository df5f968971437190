"""Declared, validated parameters.

Every tunable is declared once on a frozen dataclass with `param(...)`: its default, unit, valid
range and a description. `validate()` runs on construction (call it from `__post_init__`) and
raises `ValueError` naming the parameter, the value and the allowed range. `from_mapping()` builds
a parameter dataclass from a plain mapping (e.g. parsed YAML), rejecting unknown keys.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

T = TypeVar("T")

_META_KEY = "uam_param"


@dataclasses.dataclass(frozen=True, slots=True)
class ParamSpec:
    unit: str
    doc: str
    min: float | None = None
    max: float | None = None
    min_exclusive: bool = False
    max_exclusive: bool = False
    odd_integer: bool = False
    allow_inf: bool = False

    def describe_range(self) -> str:
        if self.odd_integer:
            return "a positive odd integer"
        lo = "-inf" if self.min is None else f"{self.min:g}"
        hi = "inf" if self.max is None else f"{self.max:g}"
        lb = "(" if (self.min is None or self.min_exclusive) else "["
        rb = ")" if (self.max is None or self.max_exclusive) else "]"
        return f"{lb}{lo}, {hi}{rb}"


def param(
    default: Any,
    *,
    unit: str,
    doc: str,
    min: float | None = None,
    max: float | None = None,
    min_exclusive: bool = False,
    max_exclusive: bool = False,
    odd_integer: bool = False,
    allow_inf: bool = False,
) -> Any:
    """Declare a numeric parameter field with its unit and valid range."""
    spec = ParamSpec(unit, doc, min, max, min_exclusive, max_exclusive, odd_integer, allow_inf)
    return dataclasses.field(default=default, metadata={_META_KEY: spec})


def spec_of(cls: type, name: str) -> ParamSpec | None:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f.metadata.get(_META_KEY)
    raise KeyError(name)


def _check(owner: str, name: str, value: Any, spec: ParamSpec) -> None:
    where = f"{owner}.{name}" if owner else name
    allowed = spec.describe_range()
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where} = {value!r} is not a number; allowed: {allowed} ({spec.unit})")
    if spec.odd_integer:
        if isinstance(value, float) and not value.is_integer():
            raise ValueError(f"{where} = {value!r} is not an integer; allowed: {allowed}")
        iv = int(value)
        if iv <= 0 or iv % 2 == 0:
            raise ValueError(f"{where} = {value!r} is not {allowed}")
        return
    v = float(value)
    if math.isnan(v) or (math.isinf(v) and not spec.allow_inf):
        raise ValueError(f"{where} = {value!r} is not finite; allowed: {allowed} ({spec.unit})")
    if spec.min is not None and (v < spec.min or (spec.min_exclusive and v == spec.min)):
        raise ValueError(f"{where} = {value!r} is out of range; allowed: {allowed} ({spec.unit})")
    if spec.max is not None and (v > spec.max or (spec.max_exclusive and v == spec.max)):
        raise ValueError(f"{where} = {value!r} is out of range; allowed: {allowed} ({spec.unit})")


def validate(obj: Any, owner: str | None = None) -> None:
    """Check every declared parameter of dataclass instance `obj` against its range."""
    label = type(obj).__name__ if owner is None else owner
    for f in dataclasses.fields(obj):
        spec = f.metadata.get(_META_KEY)
        if spec is not None:
            _check(label, f.name, getattr(obj, f.name), spec)


def from_mapping(cls: type[T], mapping: Mapping[str, Any], where: str = "") -> T:
    """Build dataclass `cls` from `mapping`; unknown keys and bad values raise ValueError.

    Missing keys take the declared default. Nested dataclass fields take nested mappings.
    """
    if not isinstance(mapping, Mapping):
        raise ValueError(f"{where or cls.__name__}: expected a mapping, got {type(mapping).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise ValueError(
            f"{where or cls.__name__}: unknown key(s) {', '.join(map(str, unknown))}; "
            f"known keys: {', '.join(sorted(fields))}"
        )
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in mapping.items():
        hint = hints.get(key)
        path = f"{where}.{key}" if where else key
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            kwargs[key] = value  # already built (a default carried over by _onto)
        elif isinstance(hint, type) and dataclasses.is_dataclass(hint):
            # A partial section keeps the field's own default for the keys it does not name (a default instance
            # such as tuned flight gains, not the class's defaults such as the paper's).
            default = fields[key].default
            if dataclasses.is_dataclass(default) and not isinstance(default, type):
                kwargs[key] = _onto(default, value, path)
            else:
                kwargs[key] = from_mapping(hint, value, path)
        else:
            kwargs[key] = value
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{where + ': ' if where else ''}{exc}") from None


def _onto(default: Any, mapping: Any, where: str) -> Any:
    """`from_mapping` for a nested section whose field default is an instance: unnamed keys keep its values."""
    if not isinstance(mapping, Mapping):
        raise ValueError(f"{where}: expected a mapping, got {type(mapping).__name__}")
    base = {f.name: getattr(default, f.name) for f in dataclasses.fields(default)}
    unknown = sorted(set(mapping) - set(base))
    if unknown:
        raise ValueError(
            f"{where}: unknown key(s) {', '.join(map(str, unknown))}; known keys: {', '.join(sorted(base))}"
        )
    return from_mapping(type(default), {**base, **mapping}, where)

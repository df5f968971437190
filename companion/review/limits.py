"""`uam review --check LIMITS.yaml`: metrics against limits, for a release gate or a CI job.

The file maps a metric key (dotted for nested metrics, e.g. `phases.hold.force_error_max_n`) to its bound:

    limits:
      phases.hold.force_error_max_n: {max: 0.5, if_present: true}
      contact_lost: {equals: false}

`max` and `min` bound a number (a list counts as its length), `equals` any value, `in` a list of the values
allowed (e.g. `mission_end: {in: [done, handed_back]}`). A metric the log does not have
fails its limit, unless the limit says `if_present: true` (e.g. truth metrics, which only rehearsals carry).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from companion.yamlfile import parse_yaml

_BOUNDS = ("max", "min", "equals", "in")
_KEYS = frozenset((*_BOUNDS, "if_present", "why"))


class LimitsError(ValueError):
    """A limits file that cannot be used (the message names the file and the entry)."""


@dataclasses.dataclass(frozen=True, slots=True)
class Limit:
    metric: str  # dotted key into the metrics
    max: float | None = None
    min: float | None = None
    equals: Any = None
    has_equals: bool = False
    one_of: tuple[Any, ...] | None = None  # `in`: the values allowed
    if_present: bool = False
    why: str = ""  # shown with a failure


@dataclasses.dataclass(frozen=True, slots=True)
class LimitResult:
    limit: Limit
    value: Any
    passed: bool
    message: str  # one line: metric, value, bound


def _limit(where: str, metric: Any, spec: Any) -> Limit:
    if not isinstance(metric, str) or not metric:
        raise LimitsError(f"{where}: metric key {metric!r} must be a non-empty string")
    if not isinstance(spec, Mapping):
        raise LimitsError(f"{where}: {metric}: expected a mapping like {{max: 0.5}}, got {spec!r}")
    unknown = set(spec) - _KEYS
    if unknown:
        raise LimitsError(f"{where}: {metric}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_KEYS)}")
    if not any(b in spec for b in _BOUNDS):
        raise LimitsError(f"{where}: {metric}: no bound (one of {', '.join(_BOUNDS)})")
    for b in ("max", "min"):
        v = spec.get(b)
        if b in spec and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
            raise LimitsError(f"{where}: {metric}.{b} = {v!r} must be a finite number")
    if "in" in spec and (not isinstance(spec["in"], list) or not spec["in"]):
        raise LimitsError(f"{where}: {metric}.in = {spec['in']!r} must be a non-empty list of the values allowed")
    if not isinstance(spec.get("if_present", False), bool):
        raise LimitsError(f"{where}: {metric}.if_present must be true or false")
    return Limit(
        metric=metric,
        max=None if "max" not in spec else float(spec["max"]),
        min=None if "min" not in spec else float(spec["min"]),
        equals=spec.get("equals"),
        has_equals="equals" in spec,
        one_of=tuple(spec["in"]) if "in" in spec else None,
        if_present=bool(spec.get("if_present", False)),
        why=str(spec.get("why", "")),
    )


def load_limits(path: Path) -> tuple[Limit, ...]:
    """The limits of a YAML file; LimitsError naming the file and the bad entry."""
    try:
        raw = parse_yaml(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise LimitsError(f"cannot read the limits file {path}: {exc.strerror or exc}") from None
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise LimitsError(f"{path} is not valid YAML: {' '.join(str(exc).split())}") from None
    if not isinstance(raw, Mapping) or not isinstance(raw.get("limits"), Mapping):
        raise LimitsError(f"{path}: expected a mapping with a 'limits' mapping of metric -> bound")
    return tuple(_limit(str(path), k, v) for k, v in raw["limits"].items())


_MISSING = object()


def metric_value(metrics: Mapping[str, Any], key: str) -> Any:
    """The value at a dotted key, or _MISSING (None counts as missing: the log had no such data)."""
    value: Any = metrics
    for part in key.split("."):
        if not isinstance(value, Mapping) or part not in value:
            return _MISSING
        value = value[part]
    return _MISSING if value is None else value


def check_limit(metrics: Mapping[str, Any], limit: Limit) -> LimitResult:
    value = metric_value(metrics, limit.metric)
    if value is _MISSING:
        ok = limit.if_present
        return LimitResult(limit, None, ok, f"{limit.metric}: not in this log" + ("" if ok else " (required)"))
    number = len(value) if isinstance(value, (list, tuple)) else value
    problems = []
    if limit.has_equals and value != limit.equals:
        problems.append(f"is {value!r}, must be {limit.equals!r}")
    if limit.one_of is not None and value not in limit.one_of:
        problems.append(f"is {value!r}, must be one of {', '.join(map(repr, limit.one_of))}")
    if limit.max is not None and not (isinstance(number, (int, float)) and number <= limit.max):
        problems.append(f"{number!r} above the limit {limit.max:g}")
    if limit.min is not None and not (isinstance(number, (int, float)) and number >= limit.min):
        problems.append(f"{number!r} below the limit {limit.min:g}")
    why = f" ({limit.why})" if limit.why and problems else ""
    text = "; ".join(problems) if problems else f"{number!r} within limits"
    return LimitResult(limit, value, not problems, f"{limit.metric}: {text}{why}")


def check(metrics: Mapping[str, Any], limits: tuple[Limit, ...]) -> list[LimitResult]:
    """Every limit checked, in file order."""
    return [check_limit(metrics, lim) for lim in limits]

"""What a campaign sweeps, and the run it draws for each index.

A scenario file (YAML) names, per dimension, a fixed value, a uniform range or a list of choices:

    runs: 50                       # how many runs (the command line's --runs wins)
    seed: 1                        # the campaign's seed (--seed wins)
    sweep:
      slope_deg: {uniform: [0, 90]}
      force_n: {uniform: [2, 15]}
      flavor: {choice: [ardupilot, px4]}
      ramp_s: 3                    # a plain value: the same in every run

Every dimension is a `uam rehearse` flag (`slope_deg` is `--slope-deg`), so each run is a rehearsal command a user
can fly alone (`RunSpec.command`). Dimensions not named are fixed at the rehearsal's defaults (and written out in
every row and command). Run `i` of a campaign with
seed `s` is drawn from a generator seeded with (s, i) alone: the same run whichever worker flies it and in whatever
order, so a campaign on a Dask cluster gives the same runs as on this machine. Its simulation seed is drawn too.

Bounds are checked before anything flies: a range or choice outside what `uam rehearse` accepts is refused naming
the dimension (a campaign whose every run would be refused is a typo, not an envelope). A run the companion's
validator refuses (a force the tilt limit cannot reach on that slope) is flown as far as the validator: it counts
as `refused`, the envelope's edge, not as a failure.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from companion.rehearse import RehearsalError, RehearsalFlags, check_flags

# dimension -> (kind, the rehearsal flag). kind: "float", "bool" (a switch: --load-cell; `fan` is --no-fan's
# negation), or a tuple of the allowed words
DIMENSIONS: dict[str, tuple[Any, str]] = {
    "slope_deg": ("float", "--slope-deg"),
    "force_n": ("float", "--force-n"),
    "ramp_s": ("float", "--ramp-s"),
    "hold_s": ("float", "--hold-s"),
    "wind_m_s": ("float", "--wind-m-s"),
    "wind_from_deg": ("float", "--wind-from-deg"),
    "gust_m_s": ("float", "--gust-m-s"),
    "friction": ("float", "--friction"),
    "mass_error": ("float", "--mass-error"),
    "thrust_error": ("float", "--thrust-error"),
    "rate_hz": ("float", "--rate-hz"),
    "link_loss": ("float", "--link-loss"),
    "latency_ms": ("float", "--latency-ms"),
    "jitter_ms": ("float", "--jitter-ms"),
    "inertia_error": ("float", "--inertia-error"),
    "sensor_noise": ("float", "--sensor-noise"),
    "load_cell": ("bool", "--load-cell"),
    "fan": ("bool", "--no-fan"),
    "flavor": (("ardupilot", "px4"), "--flavor"),
    "controller": (("rbfnn", "ngftsmc"), "--controller"),
    "start": (("ground", "hover"), "--start"),
}
MAX_RUNS = 100_000
SEED_LIMIT = 2**31  # simulation seeds are drawn below this


class ScenarioError(ValueError):
    """A scenario file or value that is refused (one line, naming the key)."""


@dataclasses.dataclass(frozen=True, slots=True)
class Dimension:
    """One swept quantity: `fixed` (one value), `uniform` (lo, hi) or `choice` (values)."""

    name: str
    kind: str  # fixed | uniform | choice
    values: tuple[Any, ...]

    def draw(self, rng: np.random.Generator) -> Any:
        if self.kind == "fixed":
            return self.values[0]
        if self.kind == "uniform":
            lo, hi = self.values
            return round(float(rng.uniform(lo, hi)), 4)
        return self.values[int(rng.integers(len(self.values)))]

    def to_jsonable(self) -> Any:
        if self.kind == "fixed":
            return self.values[0]
        return {self.kind: list(self.values)}


# The operating range (what the controller must hold inside): slopes 0-90 deg, forces 2-15 N, mean wind up
# to 5 m/s from any direction with gusts up to 2 m/s, friction >= 0.2, thrust-model error +-15 %, mass error +-20 %
# with the load cell; both flavours, the supported control rates, the paper's method (RBF). The ramp is the paper's
# 5 s (a faster one is a different envelope: see the notes), the hold shortened to 3 s so a run costs less, and every
# run starts hovering at the standoff point (`--start hover`: the contact task without take-off and landing).
DEFAULT_SWEEP: dict[str, Any] = {
    "slope_deg": {"uniform": [0.0, 90.0]},
    "force_n": {"uniform": [2.0, 15.0]},
    "ramp_s": 5.0,
    "hold_s": 3.0,
    "wind_m_s": {"uniform": [0.0, 5.0]},
    "wind_from_deg": {"uniform": [0.0, 360.0]},
    "gust_m_s": {"uniform": [0.0, 2.0]},
    "friction": {"uniform": [0.2, 1.0]},
    "mass_error": {"uniform": [-0.2, 0.2]},
    "thrust_error": {"uniform": [-0.15, 0.15]},
    "load_cell": True,
    "fan": {"choice": [True, False]},
    "flavor": {"choice": ["ardupilot", "px4"]},
    "controller": "rbfnn",
    "rate_hz": {"choice": [50.0, 100.0, 250.0]},
    "start": "hover",
}
DEFAULT_RUNS = 50


@dataclasses.dataclass(frozen=True, slots=True)
class RunSpec:
    """One run: its index, its simulation seed and the value of every dimension the scenario names."""

    index: int
    seed: int
    values: Mapping[str, Any]

    @property
    def run_id(self) -> str:
        return f"run{self.index:05d}"

    def flags(self) -> list[str]:
        """The `uam rehearse` flags of this run (without --out, --json and --in-process)."""
        out: list[str] = []
        for name, value in self.values.items():
            kind, flag = DIMENSIONS[name]
            if kind == "bool":
                # --load-cell switches the cell on; --no-fan switches the fan off
                if (name == "fan" and not value) or (name != "fan" and value):
                    out.append(flag)
            else:
                out += [flag, format(value, ".10g") if isinstance(value, float) else str(value)]
        return [*out, "--seed", str(self.seed)]

    def command(self, out_dir: Path | str) -> str:
        """The command that flies this run alone, as the campaign flew it."""
        return " ".join(["uam rehearse --in-process", *self.flags(), "--out", str(out_dir)])


@dataclasses.dataclass(frozen=True, slots=True)
class Scenario:
    runs: int
    seed: int
    dimensions: tuple[Dimension, ...]

    def run(self, index: int) -> RunSpec:
        """Run `index`: drawn from a generator seeded with (seed, index) alone."""
        if not 0 <= index < self.runs:
            raise IndexError(f"run {index} of a {self.runs}-run campaign")
        rng = np.random.default_rng([self.seed, index])
        values = {d.name: d.draw(rng) for d in self.dimensions}
        return RunSpec(index, int(rng.integers(SEED_LIMIT)), values)

    def to_jsonable(self) -> dict[str, Any]:
        return {"runs": self.runs, "seed": self.seed, "sweep": {d.name: d.to_jsonable() for d in self.dimensions}}


def _number(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise ScenarioError(f"sweep.{name}: {v!r} is not a finite number")
    return float(v)


def _value(name: str, kind: Any, v: Any) -> Any:
    if kind == "float":
        return _number(name, v)
    if kind == "bool":
        if not isinstance(v, bool):
            raise ScenarioError(f"sweep.{name}: {v!r} is not true or false")
        return v
    if v not in kind:
        raise ScenarioError(f"sweep.{name}: {v!r} is not one of {', '.join(kind)}")
    return v


def _dimension(name: str, spec: Any) -> Dimension:
    if name not in DIMENSIONS:
        raise ScenarioError(f"sweep: unknown dimension {name!r}; known: {', '.join(DIMENSIONS)}")
    kind = DIMENSIONS[name][0]
    if not isinstance(spec, dict):
        return Dimension(name, "fixed", (_value(name, kind, spec),))
    if len(spec) != 1 or next(iter(spec)) not in ("uniform", "choice"):
        raise ScenarioError(f"sweep.{name}: a value, {{uniform: [lo, hi]}} or {{choice: [a, b, ...]}}; got {spec!r}")
    how, arg = next(iter(spec.items()))
    if not isinstance(arg, list) or not arg:
        raise ScenarioError(f"sweep.{name}.{how}: a non-empty list; got {arg!r}")
    if how == "uniform":
        if kind != "float" or len(arg) != 2:
            raise ScenarioError(f"sweep.{name}.uniform: [lo, hi] of a numeric dimension; got {arg!r}")
        lo, hi = _number(name, arg[0]), _number(name, arg[1])
        if not lo <= hi:
            raise ScenarioError(f"sweep.{name}.uniform: lo {lo:g} above hi {hi:g}")
        return Dimension(name, "uniform", (lo, hi))
    return Dimension(name, "choice", tuple(_value(name, kind, v) for v in arg))


def _check_bounds(d: Dimension) -> None:
    """A numeric dimension's every end within what `uam rehearse` accepts (RehearsalFlags' ranges)."""
    if DIMENSIONS[d.name][0] != "float" or d.name not in {f.name for f in dataclasses.fields(RehearsalFlags)}:
        return
    for v in d.values:
        try:
            check_flags(_Flags(**{d.name: v}))
        except RehearsalError as exc:
            raise ScenarioError(f"sweep.{d.name}: {exc}") from None


class _Flags:
    """The attributes `check_flags` reads: one dimension's value, every other flag unset."""

    def __init__(self, **given: float) -> None:
        for f in dataclasses.fields(RehearsalFlags):
            setattr(self, f.name, given.get(f.name))


def scenario_from_mapping(doc: Any, runs: int | None = None, seed: int | None = None) -> Scenario:
    """The scenario a parsed YAML document describes (None: the default sweep), `runs` and `seed` overriding it."""
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise ScenarioError("a scenario file is a mapping with runs, seed and sweep")
    unknown = set(doc) - {"runs", "seed", "sweep"}
    if unknown:
        raise ScenarioError(f"unknown key(s) {', '.join(sorted(map(str, unknown)))}; known: runs, seed, sweep")
    sweep = doc.get("sweep", DEFAULT_SWEEP)
    if not isinstance(sweep, dict) or not sweep:
        raise ScenarioError("sweep: a mapping of dimension -> value, {uniform: [lo, hi]} or {choice: [...]}")
    n = runs if runs is not None else doc.get("runs", DEFAULT_RUNS)
    s = seed if seed is not None else doc.get("seed", 1)
    for key, v, lo, hi in (("runs", n, 1, MAX_RUNS), ("seed", s, 0, SEED_LIMIT - 1)):
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ScenarioError(f"{key} = {v!r}: an integer in [{lo}, {hi}]")
    given = {str(k): _dimension(str(k), v) for k, v in sweep.items()}
    for d in given.values():
        _check_bounds(d)
    # every dimension in every run, those not named at the rehearsal's default: a row and its replay command say
    # everything the run flew with (and a later change of a rehearsal default does not change an old campaign's runs)
    defaults = rehearsal_defaults()
    dims = tuple(given.get(name) or Dimension(name, "fixed", (defaults[name],)) for name in DIMENSIONS)
    return Scenario(int(n), int(s), dims)


def rehearsal_defaults() -> dict[str, Any]:
    """Each dimension's value when `uam rehearse` is not given its flag."""
    import argparse

    from companion.rehearse import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    d = vars(p.parse_args([]))
    out = {name: d[flag[2:].replace("-", "_")] for name, (_, flag) in DIMENSIONS.items() if name != "fan"}
    out["fan"] = not d["no_fan"]
    return out


def load_scenario(path: Path | None, runs: int | None = None, seed: int | None = None) -> Scenario:
    """The scenario in `path` (None: the default sweep). Raises ScenarioError, one line, for anything refused."""
    if path is None:
        return scenario_from_mapping(None, runs, seed)
    import yaml

    from companion.yamlfile import parse_yaml, yaml_error_line

    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"cannot read {path}: {exc}") from None
    try:
        doc = parse_yaml(text)
    except yaml.YAMLError as exc:  # a duplicate key too
        raise ScenarioError(f"{path} is not valid YAML: {yaml_error_line(exc)}") from None
    try:
        return scenario_from_mapping(doc, runs, seed)
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None


def describe(dims: Sequence[Dimension]) -> str:
    """One line per dimension, for the campaign's header."""
    return "\n".join(f"  {d.name}: {d.to_jsonable()}" for d in dims)

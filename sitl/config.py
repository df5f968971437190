"""`uam sitl` configuration: one YAML file, validated at start; command-line options override it.

```yaml
vehicle: x680                 # preset name (paper | x680) or a preset YAML path
flavor: ardupilot             # ardupilot | px4
seed: 1
mavlink: [udpout:127.0.0.1:14550]
clock: {lockstep: false, speedup: 1.0, control_period_s: 0.01, lockstep_guard_s: 0.2, duration_s: null}
signing: {key_file: null, require: false}
scenario: {...}               # sitl.physics.world.WorldScenario: target, wind, fan, load cell, errors, ...
autopilot: {...}              # sitl.autopilot.flavour.FlavourConfig: arming settle, servo map, param values, ...
link_faults: {...}            # sitl.linkfaults.LinkFaultParams (in-process links only)
faults: [{kind: telemetry_nan, start_s: 35.3, duration_s: 0.3}, ...]   # sitl.faults: telemetry, vehicle, target
```
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from companion.control.params import from_mapping
from companion.mavlink.signing import load_signing_key
from companion.yamlfile import load_yaml_config
from sitl.autopilot.flavour import FlavourConfig
from sitl.endpoints import EndpointSpec, parse_endpoint
from sitl.faults import Fault, faults_from_raw
from sitl.linkfaults import LinkFaultParams
from sitl.physics.world import WorldScenario
from sitl.server import ClockConfig

FLAVORS = ("ardupilot", "px4")
DEFAULT_ENDPOINT = "udpout:127.0.0.1:14550"
_TOP_KEYS = (
    "vehicle", "flavor", "seed", "physics_model", "mavlink", "clock", "signing", "scenario", "autopilot", "link_faults",
    "faults",
)  # fmt: skip
# kernel: `World._rk4`, the laws written out (the default); readable: sitl/physics/readable.py, one function per
# law (the same results within float rounding, slower: for checking the kernel)
# kernel: the compiled kernel where the package built it, else the Python kernel; python-kernel: the Python kernel
# (`World._rk4`); readable: the readable model (sitl/physics/readable.py). All three give the same flight (the two
# kernels bit for bit, the readable model within float rounding)
PHYSICS_MODELS = ("kernel", "python-kernel", "readable")


@dataclasses.dataclass(frozen=True, slots=True)
class SigningConfig:
    key_file: str | None = None
    require: bool = False

    def __post_init__(self) -> None:
        if self.key_file is not None and not isinstance(self.key_file, str):
            raise ValueError(f"signing.key_file = {self.key_file!r} must be a path or null")
        if not isinstance(self.require, bool):
            raise ValueError(f"signing.require = {self.require!r} must be true or false")
        if self.require and self.key_file is None:
            raise ValueError("signing.require is true but signing.key_file is not set")
        if self.key_file is not None:
            try:
                load_signing_key(self.key_file)  # refused at start with one line, not when a link opens
            except ValueError as exc:
                raise ValueError(f"signing.key_file: {exc}") from None


@dataclasses.dataclass(frozen=True, slots=True)
class SitlConfig:
    vehicle: str = "x680"
    flavor: str = "ardupilot"
    seed: int = 1
    physics_model: str = "kernel"
    mavlink: tuple[EndpointSpec, ...] = (parse_endpoint(DEFAULT_ENDPOINT),)
    clock: ClockConfig = dataclasses.field(default_factory=ClockConfig)
    signing: SigningConfig = dataclasses.field(default_factory=SigningConfig)
    scenario: WorldScenario = dataclasses.field(default_factory=WorldScenario)
    autopilot: FlavourConfig = dataclasses.field(default_factory=FlavourConfig)
    link_faults: LinkFaultParams = dataclasses.field(default_factory=LinkFaultParams)  # in-process links only
    faults: tuple[Fault, ...] = ()  # telemetry, vehicle and target faults on simulation time (sitl/faults.py)

    def __post_init__(self) -> None:
        if self.flavor not in FLAVORS:
            raise ValueError(f"flavor = {self.flavor!r}; allowed: {', '.join(FLAVORS)}")
        if self.physics_model not in PHYSICS_MODELS:
            raise ValueError(f"physics_model = {self.physics_model!r}; allowed: {', '.join(PHYSICS_MODELS)}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed = {self.seed!r}; allowed: an integer >= 0")
        if not isinstance(self.vehicle, str) or not self.vehicle:
            raise ValueError(f"vehicle = {self.vehicle!r}; allowed: paper, x680 or a preset file path")
        if not self.mavlink:
            raise ValueError("mavlink: at least one endpoint is needed")
        if self.autopilot.start_airborne == self.scenario.initial_on_ground:
            raise ValueError(
                "autopilot.start_airborne and scenario.initial_on_ground disagree: a hover start needs the world "
                "in the air (initial_on_ground: false, initial_pos_ned_m above the ground) and the autopilot "
                "flying it (start_airborne: true); a ground start neither"
            )


def _section(cls: type, raw: Any, where: str) -> Any:
    if raw is None:
        return cls()
    return from_mapping(cls, raw, where)


def config_from_mapping(raw: Mapping[str, Any]) -> SitlConfig:
    if not isinstance(raw, Mapping):
        raise ValueError("the SITL config must be a YAML mapping at its top level")
    unknown = sorted(set(raw) - set(_TOP_KEYS))
    if unknown:
        raise ValueError(f"unknown key(s) {', '.join(map(str, unknown))}; known keys: {', '.join(_TOP_KEYS)}")
    kwargs: dict[str, Any] = {}
    for key in ("vehicle", "flavor", "seed", "physics_model"):
        if key in raw:
            kwargs[key] = raw[key]
    if "mavlink" in raw:
        eps = raw["mavlink"]
        if isinstance(eps, str):
            eps = [eps]
        if not isinstance(eps, list) or not all(isinstance(e, str) for e in eps):
            raise ValueError(f"mavlink = {eps!r}: expected a list of endpoint strings")
        kwargs["mavlink"] = tuple(parse_endpoint(e) for e in eps)
    if "clock" in raw:
        kwargs["clock"] = _section(ClockConfig, raw["clock"], "clock")
    if "signing" in raw:
        kwargs["signing"] = _section(SigningConfig, raw["signing"], "signing")
    if "scenario" in raw:
        kwargs["scenario"] = _section(WorldScenario, raw["scenario"], "scenario")
    if "autopilot" in raw:
        kwargs["autopilot"] = _section(FlavourConfig, raw["autopilot"], "autopilot")
    if "faults" in raw:
        kwargs["faults"] = faults_from_raw(raw["faults"])
    if "link_faults" in raw:
        kwargs["link_faults"] = _section(LinkFaultParams, raw["link_faults"], "link_faults")
    return SitlConfig(**kwargs)


def load_config(path: Path) -> SitlConfig:
    return load_yaml_config(path, config_from_mapping)[0]

"""`uam rehearse`: fly the whole contact mission against `uam sitl`, end to end over MAVLink on loopback.

Three parts, as on the vehicle: the SITL (its own process: physics, target, wind and fan, ArduPilot or PX4
emulation), the companion (`uam fly`, its own process, the same code as on the Raspberry Pi) and a ground station
(MAVSDK in this process, on a second SITL endpoint, watching armed state, mode and attitude as an operator would).
With `--in-process` the SITL and the companion run in this process instead, back to back over an in-memory MAVLink
transport (the same frames and bytes, no sockets, no processes, no ground station; lockstep only; sitl/inprocess.py):
the same configs, log, summary and scoring, in less wall time.
Writes `runs/<UTC time>/` (flight.mcap, sitl.yaml, companion.yaml, companion.log, sitl.log, summary.json) and
prints a summary scored against the SITL's ground truth (component 25), which the companion logs but never flies on.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import datetime
import json
import logging
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from companion.config import ConfigError, ControlConfig, TargetConfig, config_from_mapping
from companion.control.params import param, validate
from companion.extras import missing
from companion.mission import FLYING_PHASES, MissionParams, Phase
from companion.progress import Progress, on_terminal
from companion.review.metrics import (
    ABORT_PHASES,
    CONTACT_PHASES,
    SCORED_PHASES,
    ended_early,
    force_error_stats,
    mission_aborts,
    mission_end,
    percentile,
)
from companion.yamlfile import parse_yaml, yaml_error_line
from sitl.linkfaults import LinkFaultParams
from sitl.loopback import free_udp_port, stop_process
from sitl.physics.world import WorldScenario

if TYPE_CHECKING:
    from companion.config import CompanionConfig
    from companion.mavlink.transport import Transport
    from sitl.inprocess import InProcessSitl

DESCRIPTION = (
    "Rehearse a contact flight: start `uam sitl` (x680, ArduPilot, 30 deg slope, friction, fan gusts) and the "
    "companion (`uam fly`) as separate processes on loopback UDP with a MAVSDK ground station watching, fly "
    "take-off, approach, contact, ramp to the force, hold, release, retract and landing, and score the force "
    "against the simulator's ground truth. With --in-process both run in this process over an in-memory MAVLink "
    "transport instead (no sockets, no ground station, lockstep). Exit status 0 when the flight met its limits, 1 "
    "when not, 2 when refused."
)

LOCKSTEP_IDLE_SPEEDUP = 4.0  # sim time per wall time in lockstep while no setpoints flow (sitl/server.py)
HOLD_LIMIT_N = 0.5  # issue 4: in the hold phase the true force stays within 0.5 N of the target
MAX_STATUS_TEXTS = 200  # the ground station keeps the first ones (a flight sends about 20)


EXIT_REFUSED = 2  # a flag or a configuration refused: nothing was started
# --in-process: the port named in the configs written (nothing opens it: the link is the in-memory transport)
IN_PROCESS_PORT = 14550
START_CHOICES = ("ground", "hover")
# --start hover: the emulated pilot's hand-over (sim time): after the companion has seen the hold mode in a HEARTBEAT
# (1 Hz, the first at 1 s) and done its preflight (about 1 s); one that first sees the attitude mode stays passive
PILOT_HANDOVER_S = 2.0
ENGAGE_WAIT_S = 10.0  # --start hover: the companion not flying this long (sim time) after the hand-over: ended
IN_PROCESS_NOTE = (
    "# uam rehearse --in-process: the SITL and the companion ran in one process over an in-memory MAVLink transport;\n"
    "# the endpoints below were not opened\n"
)


class RehearsalError(ValueError):
    """A rehearsal that cannot start: a flag out of range or a configuration the companion or SITL would refuse."""


def _same_as(cls: type, name: str, default: float) -> Any:
    """A flag declared with the range of the config parameter it sets (declared once, there)."""
    field = next(f for f in dataclasses.fields(cls) if f.name == name)
    return dataclasses.field(default=default, metadata=field.metadata)


@dataclasses.dataclass(frozen=True, slots=True)
class RehearsalFlags:
    """The numeric flags, with the ranges of the parameters they set; `validate` names flag, value and range."""

    slope_deg: float = _same_as(TargetConfig, "inclination_deg", 30.0)
    force_n: float = _same_as(MissionParams, "force_n", 10.0)
    ramp_s: float = _same_as(MissionParams, "ramp_s", 5.0)
    hold_s: float = _same_as(MissionParams, "hold_s", 5.0)
    wind_m_s: float = param(0.0, unit="m/s", min=0.0, max=20.0, doc="mean wind")
    wind_from_deg: float = param(90.0, unit="deg", min=0.0, max=360.0, doc="where the mean wind comes from")
    gust_m_s: float = param(0.0, unit="m/s", min=0.0, max=20.0, doc="largest random gust")
    friction: float = param(0.5, unit="-", min=0.0, max=2.0, doc="Coulomb friction coefficient of the tip")
    mass_error: float = _same_as(WorldScenario, "mass_error_fraction", 0.0)
    thrust_error: float = _same_as(WorldScenario, "thrust_error_fraction", 0.0)
    rate_hz: float = _same_as(ControlConfig, "rate_hz", 100.0)
    link_loss: float = _same_as(LinkFaultParams, "loss", 0.0)
    latency_ms: float = param(0.0, unit="ms", min=0.0, max=500.0, doc="one-way delay of every datagram, each way")
    jitter_ms: float = param(0.0, unit="ms", min=0.0, max=200.0, doc="the delay's random part, up to this")
    inertia_error: float = _same_as(WorldScenario, "inertia_error_fraction", 0.0)
    sensor_noise: float = _same_as(WorldScenario, "sensor_noise_scale", 1.0)
    seed: int = param(1, unit="-", min=0, doc="random seed of the simulation")
    speedup: float = param(1.0, unit="x", min=0.0, min_exclusive=True, max=1000.0, doc="paced: times real time")
    timeout_s: float = param(240.0, unit="s", min=0.0, min_exclusive=True, max=86400.0, doc="wall-time limit")
    companion_port: int = param(1, unit="-", min=1, max=65535, doc="fixed companion loopback port")
    gcs_port: int = param(1, unit="-", min=1, max=65535, doc="fixed ground-station loopback port")

    def __post_init__(self) -> None:
        validate(self, "")


def check_flags(args: argparse.Namespace) -> None:
    """Raise RehearsalError naming the flag, its value and the allowed range, for the first numeric flag out of it."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(RehearsalFlags)}
    try:
        RehearsalFlags(**{k: v for k, v in given.items() if v is not None})
    except ValueError as exc:
        name, _, rest = str(exc).partition(" ")
        raise RehearsalError(f"--{name.replace('_', '-')} {rest}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--slope-deg", type=float, default=30.0, help="target inclination: 0 floor .. 90 wall (default 30)")
    p.add_argument("--force-n", type=float, default=10.0, help="force to form and hold (default 10 N)")
    p.add_argument("--ramp-s", type=float, default=5.0, help="ramp duration (default 5 s, the paper's flight)")
    p.add_argument("--hold-s", type=float, default=5.0, help="hold duration (default 5 s)")
    p.add_argument("--wind-m-s", type=float, default=0.0, help="mean wind, m/s (default 0)")
    p.add_argument(
        "--wind-from-deg",
        type=float,
        default=90.0,
        help="where the mean wind comes from, degrees clockwise from north (default 90: from the east, across the "
        "approach to the target 3 m north; 0: head-on, 180: from behind)",
    )
    p.add_argument("--gust-m-s", type=float, default=0.0, help="largest random gust, m/s (default 0; the fan is on)")
    p.add_argument(
        "--friction", type=float, default=0.5, help="Coulomb friction coefficient of the tip (default 0.5; 0 = none)"
    )
    p.add_argument("--no-fan", action="store_true", help="switch the pulsing fan beside the target off")
    p.add_argument("--mass-error", type=float, default=0.0, help="real mass = configured * (1 + this), e.g. 0.2")
    p.add_argument("--thrust-error", type=float, default=0.0, help="real thrust = modelled * (1 + this), e.g. -0.15")
    p.add_argument("--load-cell", action="store_true", help="fit the tip load cell and let the companion use it")
    p.add_argument("--flavor", choices=("ardupilot", "px4"), default="ardupilot", help="autopilot (default ardupilot)")
    p.add_argument("--controller", choices=("rbfnn", "ngftsmc"), default="rbfnn", help="position loop (default rbfnn)")
    p.add_argument("--rate-hz", type=float, default=100.0, help="control rate, 50-250 Hz (default 100)")
    p.add_argument(
        "--link-loss",
        type=float,
        default=0.0,
        help="share of the MAVLink datagrams lost each way, drawn from the seed (default 0; --in-process only)",
    )
    p.add_argument(
        "--latency-ms",
        type=float,
        default=0.0,
        help="every MAVLink datagram this late, each way, in simulation time (default 0; --in-process only)",
    )
    p.add_argument(
        "--jitter-ms", type=float, default=0.0, help="plus a random delay up to this, order kept (--in-process only)"
    )
    p.add_argument(
        "--inertia-error", type=float, default=0.0, help="real body inertia = modelled * (1 + this), e.g. 0.2"
    )
    p.add_argument("--sensor-noise", type=float, default=1.0, help="every sensor's noise times this (default 1)")
    p.add_argument("--seed", type=int, default=1, help="random seed of the simulation (default 1)")
    p.add_argument(
        "--start",
        choices=START_CHOICES,
        default="ground",
        help="ground (default): the companion arms and takes off 3 m from the target, flies the task and lands; "
        "hover: the vehicle already hovers at the standoff point in the autopilot's hold mode (ArduPilot LOITER, "
        f"PX4 Hold), an emulated pilot hands it over {PILOT_HANDOVER_S:g} s in (the operator flow) and takes it "
        "back once the task is flown or aborted: approach, contact, ramp, hold, release, no take-off or landing "
        "(--in-process only)",
    )
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true", help="one control period per setpoint (the default)")
    clock.add_argument("--speedup", type=float, default=None, help="paced at N times real time instead")
    clock.add_argument("--realtime", action="store_true", help="paced at real time (--speedup 1)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/<UTC time>)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--timeout-s", type=float, default=240.0, help="wall-time limit of the flight (default 240 s)")
    p.add_argument("--no-gcs", action="store_true", help="no MAVSDK ground station")
    p.add_argument(
        "--in-process",
        action="store_true",
        help="run the SITL and the companion in this process, over an in-memory MAVLink transport (the same bytes, "
        "no sockets, no processes; faster): lockstep only, and no MAVSDK ground station (implies --no-gcs)",
    )
    p.add_argument("--sitl-extra", type=str, default=None, help=argparse.SUPPRESS)  # tests: YAML merged into sitl.yaml
    p.add_argument("--companion-extra", type=str, default=None, help=argparse.SUPPRESS)  # tests: merged into companion
    # tests: fixed loopback ports instead of free ones (e.g. a proxy between the companion and the SITL)
    p.add_argument("--companion-port", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--gcs-port", type=int, default=None, help=argparse.SUPPRESS)


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def wind_ned_m_s(speed_m_s: float, from_deg: float) -> list[float]:
    """The mean wind's velocity (NED, m/s) of a wind of `speed_m_s` coming from `from_deg` (clockwise from north):
    it blows towards the opposite bearing. From the east (90 deg): (0, -speed, 0)."""
    b = math.radians(from_deg)
    # exact zeros for the four cardinal bearings (a wind from the east has no north part, not -6e-17)
    north, east = (round(-math.cos(b), 12) + 0.0) * speed_m_s, (round(-math.sin(b), 12) + 0.0) * speed_m_s
    return [north, east, 0.0]


def target_point_ned(slope_deg: float) -> list[float]:
    """The contact point, 3 m north of home. Up to 1 m high, lower for shallow slopes so that the (infinite)
    plane meets the ground between home and the point: home stays outside the target."""
    height = min(1.0, 1.5 * math.tan(math.radians(slope_deg)))
    return [3.0, 0.0, -round(height, 6)]


def build_configs(
    args: argparse.Namespace, companion_port: int, gcs_port: int | None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The SITL's and the companion's configs; `gcs_port` None: the SITL has the companion's link alone."""
    lockstep = args.speedup is None and not args.realtime
    exact = not lockstep or args.in_process  # the companion's clock runs with the vehicle's (see the safety limits)
    # lockstep: the pace of the simulation while the companion sends no setpoints (before it takes the vehicle,
    # while the autopilot lands it): faster than real time, as the lockstep flight itself is
    speedup = 1.0 if args.realtime else (args.speedup if args.speedup is not None else LOCKSTEP_IDLE_SPEEDUP)
    point = target_point_ned(args.slope_deg)
    servo_map = {"angle_at_min_rad": -math.pi / 2.0, "angle_at_max_rad": math.pi / 2.0}
    links = [f"udpin:127.0.0.1:{companion_port}"]
    if gcs_port is not None:
        links.append(f"udpout:127.0.0.1:{gcs_port}" if args.flavor == "ardupilot" else f"udpin:127.0.0.1:{gcs_port}")
    sitl: dict[str, Any] = {
        "vehicle": "x680",
        "flavor": args.flavor,
        "seed": args.seed,
        "mavlink": links,
        # lockstep: one control period of simulation time per setpoint, at the companion's rate
        "clock": {"lockstep": lockstep, "speedup": speedup, "control_period_s": 1.0 / args.rate_hz},
        "scenario": {
            "target": {"point_ned_m": point, "inclination_deg": args.slope_deg, "mu": args.friction},
            "fan": {"enabled": not args.no_fan},
            "wind": {"mean_ned_m_s": wind_ned_m_s(args.wind_m_s, args.wind_from_deg), "gust_max_m_s": args.gust_m_s},
            "load_cell_fitted": bool(args.load_cell),
            "mass_error_fraction": args.mass_error,
            "thrust_error_fraction": args.thrust_error,
            "inertia_error_fraction": args.inertia_error,
            "sensor_noise_scale": args.sensor_noise,
        },
        "autopilot": {"arming_settle_s": 0.0, "arm_servo": servo_map},
    }
    if args.flavor == "ardupilot":
        # what an operator sets once on the real vehicle (deploy/ardupilot.param, deploy/README.md): thrust as
        # thrust, and the last setpoint held 0.5 s (not ArduPilot's 3 s) before the autopilot levels and holds
        sitl["autopilot"]["param_values"] = {"GUID_OPTIONS": 8, "GUID_TIMEOUT": 0.5}
    faults: dict[str, float] = {}  # on the in-memory transport (run(): --in-process)
    if args.link_loss:
        faults["loss"] = args.link_loss
    if args.latency_ms or args.jitter_ms:
        faults.update(latency_s=args.latency_ms / 1e3, jitter_s=args.jitter_ms / 1e3)
    if faults:
        sitl["link_faults"] = faults
    companion: dict[str, Any] = {
        "link": {"endpoint": f"udpout:127.0.0.1:{companion_port}"},
        "autopilot": {"flavor": args.flavor, "attitude_rate_hz": args.rate_hz},
        "vehicle": {"mass_kg": 1.8},
        "target": {"point_ned_m": point, "inclination_deg": args.slope_deg},
        # wall-time limits as on the vehicle where the companion's clock is exact: paced, or in-process (the loop's
        # clock is the simulation's); in lockstep over sockets the simulation pauses while a process waits for the
        # CPU, so wall-time ages say nothing there (and a deadline cycle would buy an extra period: results would
        # depend on the host's load)
        "control": {"method": args.controller, "rate_hz": args.rate_hz, "deadline_periods": 2.0 if exact else 50.0},
        "mission": {"force_n": args.force_n, "ramp_s": args.ramp_s, "hold_s": args.hold_s, "takeoff": True},
        "servo": {**servo_map, "angle_min_rad": -math.pi / 2.0, "angle_max_rad": math.pi / 2.0},
        "load_cell": {"enabled": bool(args.load_cell), "max_age_s": 0.1 if exact else 1.0},
        "safety": {
            "telemetry_stale_wall_s": 0.3 if exact else 5.0,
            "setpoint_gap_max_s": 0.25 if exact else 5.0,
            "telemetry_late_max_s": 0.15 if exact else 5.0,  # the wall clock against the vehicle's
            "loop_delay_max_s": 0.055 if exact else 5.0,  # the setpoints' round trip, on the wall clock
        },
    }
    if args.start == "hover":
        # the operator flow: the pilot hands over a hovering vehicle and takes it back at the end (no landing)
        companion["mission"].update(takeoff=False, land_after=False)
        sitl["scenario"]["initial_on_ground"] = False
        sitl["autopilot"].update(start_airborne=True, pilot_handover_s=PILOT_HANDOVER_S)
    for name, extra in (("--sitl-extra", args.sitl_extra), ("--companion-extra", args.companion_extra)):
        if not extra:
            continue
        try:
            parsed = parse_yaml(extra)
        except yaml.YAMLError as exc:
            raise RehearsalError(f"{name} is not valid YAML: {yaml_error_line(exc)}") from None
        if not isinstance(parsed, dict):
            raise RehearsalError(f"{name} must be a YAML mapping")
        if name == "--sitl-extra":
            sitl = _merge(sitl, parsed)
        else:
            companion = _merge(companion, parsed)
    if args.start == "hover" and "initial_pos_ned_m" not in sitl["scenario"]:
        try:
            sitl["scenario"]["initial_pos_ned_m"] = hover_start_ned(config_from_mapping(companion))
        except ConfigError:
            pass  # check_configs refuses the companion's config with its reason
    return sitl, companion


def hover_start_ned(config: CompanionConfig) -> list[float]:
    """Where `--start hover` puts the vehicle (NED, m): the centre at the mission's standoff point (the tip
    `mission.standoff_m` off the surface, the arm posed), as the pilot would bring it there."""
    from companion.control.frames import mission_to_ned
    from companion.mission import Geometry, Mission

    c = config
    geometry = Geometry(c.target.normal_m, c.vehicle.arm_length_m, c.vehicle.arm_base_offset_m, c.vehicle.weight_n)
    offset = mission_to_ned(Mission(c.mission, geometry).standoff_m, c.target.azimuth_rad)
    return [round(p + o, 6) for p, o in zip(c.target.point_ned_m, offset, strict=True)]


def check_configs(sitl_cfg: dict[str, Any], comp_cfg: dict[str, Any]) -> None:
    """Refuse up front what the SITL or the companion would refuse at start (the companion's refusal includes a
    mission the loop cannot fly, companion/feasibility.py), so a bad rehearsal ends at once with the reason."""
    from sitl.config import config_from_mapping as sitl_config_from_mapping

    try:
        config_from_mapping(comp_cfg)
    except ConfigError as exc:
        raise RehearsalError(f"the companion would refuse its config: {exc}") from None
    try:
        sitl_config_from_mapping(sitl_cfg)
    except ValueError as exc:
        raise RehearsalError(f"the SITL would refuse its config: {' '.join(str(exc).split())}") from None


@contextlib.contextmanager
def _process(cmd: list[str], log_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    with open(log_path, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            yield proc
        finally:
            stop_process(proc)


class GroundStation:
    """MAVSDK (its C++ core in-process) as the operator's ground station: armed state, flight mode, attitude."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.connected = False
        self.armed_seen: set[bool] = set()
        self.modes: list[str] = []
        self.attitude_samples = 0
        self.max_tilt_deg = 0.0
        self.error: str | None = None
        self.log_lines = 0  # MAVSDK core log lines routed to Python logging
        self.status_texts: list[list[str]] = []  # [severity name, text] as MAVSDK delivered them
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavsdk-gcs", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=15.0)

    def _run(self) -> None:
        try:
            asyncio.run(self._watch())
        except Exception as exc:  # the ground station is an observer: report, never break the flight
            self.error = f"{type(exc).__name__}: {exc}"

    async def _watch(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
        from mavsdk.logging import LogLevel, log_subscribe

        mlog = logging.getLogger("mavsdk")

        def route(level: LogLevel, message: str, file: str | None, line: int) -> bool:
            # MAVSDK's core would print to stderr over the rehearsal's own output: keep it in Python logging
            mlog.log(logging.WARNING if level >= LogLevel.WARN else logging.DEBUG, "%s", message)
            self.log_lines += 1
            return True

        log_subscribe(route)

        async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mavsdk:
            await mavsdk.add_any_connection(self.url)
            system = await mavsdk.first_autopilot(timeout_s=20.0)
            if system is None:
                self.error = f"MAVSDK found no autopilot on {self.url}"
                return
            self.connected = True
            tel = TelemetryAsync(system)
            with contextlib.suppress(Exception):
                await tel.set_rate_attitude_euler(10.0)

            async def armed() -> None:
                async for a in tel.subscribe_armed():
                    self.armed_seen.add(bool(a))

            async def mode() -> None:
                async for m in tel.subscribe_flight_mode():
                    name = getattr(m, "name", str(m))
                    if not self.modes or self.modes[-1] != name:
                        self.modes.append(name)

            async def attitude() -> None:
                async for e in tel.subscribe_attitude_euler():
                    self.attitude_samples += 1
                    tilt = math.degrees(
                        math.acos(
                            max(
                                -1.0, min(1.0, math.cos(math.radians(e.roll_deg)) * math.cos(math.radians(e.pitch_deg)))
                            )
                        )
                    )
                    self.max_tilt_deg = max(self.max_tilt_deg, tilt)

            async def status_text() -> None:
                # what the pilot's ground station shows: the autopilot's own texts and the companion's (1/191),
                # which the SITL routes here as ArduPilot does
                async for st in tel.subscribe_status_text():
                    if len(self.status_texts) < MAX_STATUS_TEXTS:
                        self.status_texts.append([getattr(st.type, "name", str(st.type)), str(st.text)])

            tasks = [asyncio.ensure_future(f()) for f in (armed, mode, attitude, status_text)]
            while not self._stop.is_set():
                await asyncio.sleep(0.1)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    def report(self) -> dict[str, Any]:
        return {
            "connected": self.connected,
            "armed_seen": sorted(self.armed_seen),
            "modes": self.modes,
            "attitude_samples": self.attitude_samples,
            "max_tilt_deg": round(self.max_tilt_deg, 2),
            "status_texts": self.status_texts,
            "error": self.error,
        }


def _scored(topic: str, data: bytes) -> bool:
    """The records the score decodes: all of its topics but the received MAVLink frames, of which only the truth
    rig's STATUSTEXTs (the SITL's faults and crash) and SERVO_OUTPUT_RAW (the servo's tracking); the rest of that
    topic, most of the log, is skipped undecoded (the type's name is in the record's bytes: a cheap, exact test of
    absence)."""
    from companion.log.topics import MAVLINK_RX

    return topic != MAVLINK_RX or b'"STATUSTEXT"' in data or b'"SERVO_OUTPUT_RAW"' in data


def summarize(log_path: Path, args: argparse.Namespace, exit_code: int | None) -> dict[str, Any]:
    """Score a flight log against the ground truth it carries (SITL component 25, logged by the companion)."""
    from companion.log.reader import read_log_report
    from companion.log.topics import CONTROL_CYCLE, MAVLINK_RX, MISSION_PHASE, SAFETY_EVENT, SERVO_COMMAND, TIMING_CYCLE
    from companion.mavlink.telemetry import GROUND_TRUTH_COMPONENT
    from sitl.server import SIM_CRASH_PREFIX

    topics = [CONTROL_CYCLE, MISSION_PHASE, SAFETY_EVENT, TIMING_CYCLE, SERVO_COMMAND, MAVLINK_RX]
    # no log: the companion was stopped (or failed) before it opened one; the summary says what it can
    records, truncated = read_log_report(log_path, topics, _scored) if log_path.is_file() else ([], False)
    errors: dict[str, list[float]] = {p: [] for p in SCORED_PHASES}
    contact_lost_at: float | None = None
    phases: list[dict[str, Any]] = []
    aborts: list[dict[str, Any]] = []
    tilt_max = 0.0
    compute: list[float] = []
    latency: list[float] = []
    cycles_flying = 0
    t_first = t_last = None
    servo_cmds: list[tuple[float, int]] = []
    servo_errors: list[float] = []
    overruns = 0
    sim_events: list[dict[str, Any]] = []  # the SITL's own word (faults on and off, a crash), from its truth rig
    t_now = 0.0
    for r in records:
        p = r.payload
        if r.topic == CONTROL_CYCLE:
            t_now = p["t_vehicle_s"] if p.get("t_vehicle_s") is not None else t_now
            ph = p["phase"]
            truth = p.get("truth_normal_force_n")
            if ph in errors and truth is not None:
                errors[ph].append(float(truth) - float(p["force_ref_n"]))
            if ph in CONTACT_PHASES and ph != "contact" and truth is not None and float(truth) <= 0.0:
                contact_lost_at = p["t_vehicle_s"] if contact_lost_at is None else contact_lost_at
            if ph not in ("wait_link", "preflight", "arm", "done", "failed"):
                cycles_flying += 1
                tilt_max = max(tilt_max, float(p.get("tilt_rad") or 0.0))
                t_first = p["t_vehicle_s"] if t_first is None else t_first
                t_last = p["t_vehicle_s"]
        elif r.topic == MISSION_PHASE:
            phases.append({"t_s": round(p["t_vehicle_s"], 3), "phase": p["phase"], "why": p.get("why", "")})
        elif r.topic == SAFETY_EVENT:
            aborts.append({"t_s": round(p["t_vehicle_s"], 3), "cause": p["cause"], "message": p["message"]})
        elif r.topic == TIMING_CYCLE:
            if p.get("compute_s") is not None:
                compute.append(float(p["compute_s"]))
            if p.get("latency_s") is not None:
                latency.append(float(p["latency_s"]))
            overruns = max(overruns, int(p.get("overruns") or 0))
        elif r.topic == SERVO_COMMAND:
            servo_cmds.append((r.log_time_ns * 1e-9, int(p["pwm_us"])))
        elif r.topic == MAVLINK_RX and p["type"] == "STATUSTEXT" and p["src_component"] == GROUND_TRUTH_COMPONENT:
            text = str(p["fields"]["text"])
            if text.startswith("SIM ") and not any(e["text"] == text for e in sim_events):  # a crash is told again
                sim_events.append({"t_s": round(t_now, 3), "text": text})
        elif r.topic == MAVLINK_RX and p["type"] == "SERVO_OUTPUT_RAW" and servo_cmds:
            t_rx = r.log_time_ns * 1e-9
            done = [pwm for t, pwm in servo_cmds if t <= t_rx - 0.05]
            if done and float(p["fields"]["servo9_raw"]) > 0.0:  # 0 = output not driven yet
                servo_errors.append(abs(float(p["fields"]["servo9_raw"]) - done[-1]))
    aborts += mission_aborts(ended_early(phases), aborts)
    phase_stats = {ph: {"samples": len(errs), **force_error_stats(errs)} for ph, errs in errors.items() if errs}
    last_phase = phases[-1]["phase"] if phases else None
    hold = phase_stats.get("hold")
    failures = []
    if exit_code != 0:
        failures.append(f"the companion exited with status {exit_code}")
    if mission_end(phases) not in ("done", "handed_back"):
        failures.append(f"the mission ended in phase {last_phase}")
    if hold is None:
        failures.append("no hold phase was flown")
    elif hold["force_error_max_n"] > HOLD_LIMIT_N:
        failures.append(f"hold force error {hold['force_error_max_n']:.3f} N above the {HOLD_LIMIT_N} N limit")
    if contact_lost_at is not None:
        failures.append(f"contact lost at t = {contact_lost_at:.2f} s")
    if aborts:
        first = aborts[0]
        mission_ended = first["cause"] in (*ABORT_PHASES, "land")  # its message says where and why ("abort in ...")
        failures.append(f"ended early: {first['message']}" if mission_ended else f"aborted: {first['cause']}")
    crash = next((e["text"] for e in sim_events if e["text"].startswith(SIM_CRASH_PREFIX)), None)
    if crash is not None:
        failures.insert(0, f"the vehicle crashed in the simulation: {crash}")
    span = (t_last - t_first) if (t_first is not None and t_last is not None) else 0.0
    warnings = []
    if not args.load_cell:
        msg = (
            "no load cell: the force is inferred from thrust and attitude, so it is only as right as the configured "
            "mass (a mass error cannot be told from a thrust error; SPEC section 5)"
        )
        if args.mass_error:
            msg += f"; this run's real mass differs by {args.mass_error:+.0%}"
        warnings.append(msg)
    return {
        "passed": not failures,
        "failures": failures,
        "warnings": warnings,
        "log": str(log_path),
        "log_truncated": truncated,
        "contact_lost": contact_lost_at is not None,
        "contact_lost_at_s": contact_lost_at,
        "phases": phase_stats,
        "phase_log": phases,
        "aborts": aborts,
        "crash": crash,  # the SITL's "SIM crash <t> s: <reason>", or None
        "sim_events": sim_events,  # the SITL's faults on and off, its crash: [{t_s, text}]
        "max_tilt_deg": round(math.degrees(tilt_max), 2),
        "servo_tracking_max_us": round(max(servo_errors), 1) if servo_errors else None,
        "loop_rate_hz": round(cycles_flying / span, 2) if span > 0 else None,
        "overruns": overruns,
        "compute_p50_ms": None if not compute else round(1e3 * percentile(compute, 50), 3),
        "compute_p99_ms": None if not compute else round(1e3 * percentile(compute, 99), 3),
        # in-process the loop's clock is the simulation's, which waits for the companion: no latency to measure
        "latency_p50_ms": None if not latency or args.in_process else round(1e3 * percentile(latency, 50), 3),
        "latency_p99_ms": None if not latency or args.in_process else round(1e3 * percentile(latency, 99), 3),
        "flight_time_s": round(span, 2),
        "exit_code": exit_code,
    }


# a whole mission's phases in order: a rehearsal's steps
MISSION_PHASES = tuple(p.value for p in Phase)[: list(Phase).index(Phase.DONE) + 1]


def _new_lines(log_file: Path, seen: int) -> tuple[list[str], int]:
    """The companion's phase, safety and error lines completed since `seen` bytes, and the bytes now read."""
    try:
        data = log_file.read_bytes()
    except OSError:
        return [], seen
    end = data.rfind(b"\n", seen) + 1  # a line still being written waits for the next read
    if end <= seen:
        return [], seen
    lines = [
        line.split("companion.app: ", 1)[-1]
        for line in data[seen:end].decode(errors="replace").splitlines()
        if " phase " in line or "safety:" in line or "ERROR" in line
    ]
    return lines, end


class FlightWatch:
    """A rehearsal's progress from the companion's log: the phase reached (k of a whole mission's phases) on the
    status line after `prefix`, and with `echo` each phase, safety and error line printed above it."""

    def __init__(self, bar: Progress, prefix: str = "", echo: bool = False) -> None:
        self._bar = bar
        self._prefix = prefix
        self._echo = echo
        self._phase = ""

    def stage(self, text: str) -> None:
        """Show what the rehearsal does now that the flight has ended."""
        self._bar.update(note=self._prefix + text)

    def __call__(self, lines: list[str]) -> None:
        for text in lines:
            if self._echo:
                self._bar.line(f"  {text}")
            if text.startswith("phase "):
                self._phase = text.removeprefix("phase ").split(":", 1)[0]
        if not self._phase:
            note = "starting the SITL and the companion"
        elif self._phase in MISSION_PHASES:
            note = f"phase {self._phase} ({MISSION_PHASES.index(self._phase) + 1}/{len(MISSION_PHASES)})"
        else:
            note = f"phase {self._phase}"
        self._bar.update(note=self._prefix + note)


def last_error_line(log_file: Path) -> str | None:
    """A process's own reason for ending, from its log: the last line of its last traceback, else its last ERROR
    (or CRITICAL) line, else its last WARNING, else its last line; None for an empty or missing log."""
    try:
        lines = [ln.strip(" |+-\t") for ln in log_file.read_text(errors="replace").splitlines()]
    except OSError:
        return None
    lines = [ln for ln in lines if ln]
    if not lines:
        return None
    if any(ln.startswith("Traceback (most recent call last)") for ln in lines):
        # the exception line: the last "Name: message" or bare "Name" after the last traceback header
        tail = lines[max(i for i, ln in enumerate(lines) if ln.startswith("Traceback (most recent call last)")) :]
        for ln in reversed(tail):
            head = ln.split(":", 1)[0]
            if head.replace(".", "").isidentifier() and (head.endswith(("Error", "Exception", "Exit", "Interrupt"))):
                return ln
    for marks in (("ERROR", "CRITICAL", "uam fly:", "uam sitl:"), ("WARNING",)):
        found = [ln for ln in lines if ln.startswith(marks)]
        if found:
            return found[-1]
    return lines[-1]


def _child_failure(name: str, code: int | None, log_file: Path) -> str:
    reason = last_error_line(log_file)
    return f"{name} exited with status {code}" + (f": {reason}" if reason else "")


def check_in_process(args: argparse.Namespace) -> None:
    """`--in-process` flies in lockstep on no socket: refuse the flags that say otherwise."""
    if args.speedup is not None or args.realtime:
        flag = "--realtime" if args.realtime else "--speedup"
        raise RehearsalError(f"--in-process flies in lockstep only: {flag} needs the SITL as its own process")
    if args.companion_port is not None or args.gcs_port is not None:
        raise RehearsalError("--in-process opens no sockets: --companion-port and --gcs-port do not apply")


@contextlib.contextmanager
def _log_to(path: Path, logger_name: str) -> Iterator[None]:
    """In-process: what `logger_name` logs goes to `path` as its process's output would (INFO and up, the
    children's format), not to the terminal."""
    logger = logging.getLogger(logger_name)
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    saved = logger.propagate, logger.level
    logger.addHandler(handler)
    logger.propagate = False
    logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.propagate, logger.level = saved
        handler.close()


def _fly_in_process(
    args: argparse.Namespace, out: Path, log_path: Path, watch: FlightWatch | None
) -> tuple[int | None, str | None]:
    """The flight with the SITL and the companion in this process over an in-memory pair: (the companion's exit
    status or None when it did not finish in time, the SITL's failure or None)."""
    from companion.config import load_config
    from companion.mavlink.transport import InMemoryPair
    from sitl.config import load_config as load_sitl_config
    from sitl.inprocess import InProcessSitl

    # read back from the files written, as `uam fly` and `uam sitl` read them
    config, text = load_config(out / "companion.yaml")
    sitl_cfg = load_sitl_config(out / "sitl.yaml")
    pair = InMemoryPair("companion", "sitl")
    with _log_to(out / "sitl.log", "sitl"), _log_to(out / "companion.log", "companion"):
        sitl = InProcessSitl(sitl_cfg, pair.b)
        try:
            return sitl.run(_in_process_flight(args, config, text, out, log_path, sitl, pair.a, watch))
        finally:
            sitl.close()


OPERATOR_PERIOD_S = 0.2  # in-process: how often (simulation time) the rehearsal looks at the flight
CANCEL_TRIES, CANCEL_WAIT_S = 20, 0.5  # in-process: a flight past its limit is cancelled this often, this far apart


class _Pilot:
    """`--start hover`'s pilot and operator, beside the emulated pilot's hand-over in the SITL: once the companion
    hovers waiting for the pilot (the task flown, or an abort backed off), the pilot switches the autopilot back to
    its hold mode; once the companion has seen that (PILOT) or ended, the operator stops it, as a crew ends the
    operator flow (`uam fly` under systemd: `systemctl stop`)."""

    def __init__(self, app: Any, sitl: InProcessSitl) -> None:
        self.app, self.sitl = app, sitl
        self.taken_back = False
        self.stopped = False
        self.engaged = False

    def step(self) -> None:
        mission = self.app.mission
        self.engaged = self.engaged or mission.phase in FLYING_PHASES
        if not self.taken_back:
            # a companion that has not taken the vehicle ENGAGE_WAIT_S after the hand-over never will (it stays
            # passive): the pilot takes it back and the operator ends the run, not the wall-time limit minutes on
            handover_s = self.sitl.cfg.autopilot.pilot_handover_s
            handover_s = PILOT_HANDOVER_S if handover_s is None else handover_s
            late = not self.engaged and self.sitl.server.sim_time_s >= handover_s + ENGAGE_WAIT_S
            if mission.waiting_for_pilot or late:
                if late:
                    logging.getLogger("companion.fly").error(
                        "the companion did not take the vehicle within %g s of the pilot's hand-over", ENGAGE_WAIT_S
                    )
                self.sitl.server.flavour.pilot_take_back()
                self.taken_back = True
        elif not self.stopped and mission.phase not in FLYING_PHASES:
            self.stopped = self.app.stop("the pilot has the vehicle back")


async def _in_process_flight(
    args: argparse.Namespace,
    config: CompanionConfig,
    text: str,
    out: Path,
    log_path: Path,
    sitl: InProcessSitl,
    transport: Transport,
    watch: FlightWatch | None,
) -> tuple[int | None, str | None]:
    from companion.app import CompanionApp
    from companion.fly import EXIT_START
    from companion.servo import BackendUnavailableError

    app = CompanionApp(config, text, str(out / "companion.yaml"), log_path, transport=transport)
    sitl.start()
    failed = sitl.failed
    assert failed is not None  # made by start()
    flight = asyncio.ensure_future(app.run())
    deadline = time.monotonic() + args.timeout_s  # wall time: the loop's clock is the simulation's
    # the loop's clock moves only while the companion waits: one that never waits would stop it, and this task's
    # waits with it, so the wall-time deadline is also a thread's (the loop still runs what it is handed)
    loop = asyncio.get_running_loop()

    def cancel_from_thread() -> None:
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile: the flight is over anyway
            loop.call_soon_threadsafe(flight.cancel)

    watchdog = threading.Timer(args.timeout_s, cancel_from_thread)
    watchdog.daemon = True
    watchdog.start()
    seen = 0
    pilot = _Pilot(app, sitl) if args.start == "hover" else None
    try:
        while True:
            ended = flight.done() or failed.done() or time.monotonic() >= deadline
            if watch is not None:
                lines, seen = _new_lines(out / "companion.log", seen)
                watch(lines)
            if ended:
                break
            if pilot is not None:
                pilot.step()
            await asyncio.wait({flight, failed}, timeout=OPERATOR_PERIOD_S, return_when=asyncio.FIRST_COMPLETED)
    finally:
        watchdog.cancel()
        # cancelled again while it runs on: a coroutine that swallowed one cancellation must not outlive the limit
        # (one did: companion/app.py `_wait_for_attitude`); each wait is on the simulation's clock, so bounded
        for _ in range(CANCEL_TRIES):
            if flight.done():
                break
            flight.cancel()
            await asyncio.wait({flight}, timeout=CANCEL_WAIT_S)
        if flight.done():
            with contextlib.suppress(asyncio.CancelledError):
                await flight
    failure = failed.result() if failed.done() else None
    clog = logging.getLogger("companion.fly")
    if not flight.done():
        clog.error("uam fly did not end when cancelled %d times", CANCEL_TRIES)
        return None, failure
    if flight.cancelled():
        return None, failure
    try:
        return flight.result(), failure
    except (BackendUnavailableError, OSError) as exc:  # as `uam fly`: it could not start
        clog.error("uam fly: cannot start: %s", exc)
        return EXIT_START, failure
    except Exception:  # as a `uam fly` process that died of it: status 1, its traceback in companion.log
        clog.exception("uam fly failed")
        return 1, failure


def _fly_processes(
    args: argparse.Namespace, out: Path, log_path: Path, gcs_port: int | None, wall0: float, watch: FlightWatch | None
) -> tuple[int | None, str | None, GroundStation | None]:
    """The flight with `uam sitl` and `uam fly` as processes on loopback UDP (and MAVSDK watching unless --no-gcs):
    (the companion's exit status or None when it did not finish in time, the SITL's failure or None, the GCS)."""
    py = sys.executable
    gcs = None
    code: int | None = None
    sitl_code: int | None = None
    with _process([py, "-m", "companion.cli", "sitl", "--config", str(out / "sitl.yaml")], out / "sitl.log") as sitl:
        if not args.no_gcs and gcs_port is not None:
            url = f"udpin://127.0.0.1:{gcs_port}" if args.flavor == "ardupilot" else f"udpout://127.0.0.1:{gcs_port}"
            gcs = GroundStation(url)
            gcs.start()
        cmd = [py, "-m", "companion.cli", "fly", "--config", str(out / "companion.yaml"), "--log", str(log_path)]
        with _process(cmd, out / "companion.log") as comp:
            seen = 0
            deadline = wall0 + args.timeout_s
            while True:
                ended = comp.poll() is not None or sitl.poll() is not None or time.monotonic() >= deadline
                if watch is not None:  # read after the check, so the lines of a companion that just exited count
                    lines, seen = _new_lines(out / "companion.log", seen)
                    watch(lines)
                if ended:
                    break
                time.sleep(0.2)
            code = comp.poll()
            sitl_code = sitl.poll()  # None: still running, as it should be until the companion is done
        if gcs is not None:
            gcs.stop()
    failure = None
    if sitl_code is not None:
        failure = _child_failure("the SITL", sitl_code, out / "sitl.log") + " before the flight ended"
    return code, failure, gcs


def run(args: argparse.Namespace, watch: FlightWatch | None = None) -> dict[str, Any]:
    """Fly one rehearsal; raises RehearsalError (before anything starts) for a flag or config that is refused.
    `watch` is handed the companion's new phase, safety and error lines about every 0.2 s of the flight."""
    if args.in_process:
        check_in_process(args)
    elif not args.no_gcs:
        no_mavsdk = missing("mavsdk", "the watching ground station", "or pass --no-gcs")
        if no_mavsdk is not None:
            raise RehearsalError(no_mavsdk)
    check_flags(args)
    link = (("--link-loss", args.link_loss), ("--latency-ms", args.latency_ms), ("--jitter-ms", args.jitter_ms))
    for flag, value in link:
        if value and not args.in_process:
            raise RehearsalError(f"{flag} needs --in-process: over sockets the operating system carries the bytes")
    if args.start == "hover" and not args.in_process:
        raise RehearsalError(
            "--start hover needs --in-process: the rehearsal plays the pilot who takes the vehicle back at the end"
        )
    if args.in_process:
        companion_port: int = IN_PROCESS_PORT
    else:
        companion_port = args.companion_port if args.companion_port is not None else free_udp_port()
    # no ground station and no port asked for: the SITL gets no GCS link (nobody would read what it sent there)
    gcs_port: int | None = args.gcs_port
    if gcs_port is None and not args.no_gcs and not args.in_process:
        gcs_port = free_udp_port()
    sitl_cfg, comp_cfg = build_configs(args, companion_port, gcs_port)
    check_configs(sitl_cfg, comp_cfg)
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    out = args.out if args.out is not None else Path("runs") / stamp
    log_path = out / "flight.mcap"
    if log_path.exists():
        raise RehearsalError(f"{log_path} exists; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    note = IN_PROCESS_NOTE if args.in_process else ""
    (out / "sitl.yaml").write_text(note + yaml.safe_dump(sitl_cfg, sort_keys=False))
    (out / "companion.yaml").write_text(note + yaml.safe_dump(comp_cfg, sort_keys=False))
    wall0 = time.monotonic()
    gcs = None
    if args.in_process:
        code, sitl_failure = _fly_in_process(args, out, log_path, watch)
    else:
        code, sitl_failure, gcs = _fly_processes(args, out, log_path, gcs_port, wall0, watch)
    if watch is not None:
        watch.stage("scoring the flight against the ground truth")
    summary = summarize(log_path, args, code)
    summary["wall_time_s"] = round(time.monotonic() - wall0, 2)
    summary["run_dir"] = str(out)
    summary["ground_station"] = gcs.report() if gcs is not None else None
    summary["in_process"] = bool(args.in_process)
    failures = summary["failures"]
    if code not in (0, 3) or sitl_failure is not None:  # 3: aborted safely, its cause is in the aborts
        failures[:] = [f for f in failures if not f.startswith("the companion exited with status")]
    if code not in (None, 0, 3):
        failures.insert(0, _child_failure("the companion", code, out / "companion.log"))
    if sitl_failure is not None:
        summary["passed"] = False
        failures.insert(0, sitl_failure)
    elif code is None:
        summary["passed"] = False
        failures.insert(0, f"the flight did not finish within {args.timeout_s:g} s of wall time")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _print(summary: dict[str, Any]) -> None:
    print(f"rehearsal {'PASSED' if summary['passed'] else 'FAILED'}  ({summary['run_dir']})")
    for ph, st in summary["phases"].items():
        print(
            f"  {ph:8s} force error vs truth: max {st['force_error_max_n']:.3f} N  rms {st['force_error_rms_n']:.3f} N"
            f"  mean {st['force_error_mean_n']:+.3f} N  ({st['samples']} samples)"
        )
    lost = summary["contact_lost_at_s"]
    print(f"  contact {'kept' if lost is None else f'LOST at {lost:.2f} s'}")
    print(f"  max tilt {summary['max_tilt_deg']:.1f} deg, servo tracking max {summary['servo_tracking_max_us']} us")
    print(
        f"  loop {summary['loop_rate_hz']} Hz, overruns {summary['overruns']}, compute p50/p99 "
        f"{summary['compute_p50_ms']}/{summary['compute_p99_ms']} ms, latency p50/p99 "
        f"{summary['latency_p50_ms']}/{summary['latency_p99_ms']} ms"
    )
    print(f"  aborts: {summary['aborts'] or 'none'}")
    g = summary.get("ground_station")
    if g:
        err = f", ERROR {g['error']}" if g["error"] else ""
        print(
            f"  ground station (MAVSDK): modes {g['modes']}, armed seen {g['armed_seen']}, "
            f"{g['attitude_samples']} attitude samples{err}"
        )
    for w in summary["warnings"]:
        print(f"  warning: {w}")
    for f in summary["failures"]:
        print(f"  failed: {f}")
    print(f"  flight {summary['flight_time_s']} s simulated in {summary['wall_time_s']} s; log {summary['log']}")
    print(f"  review: uam review {summary['log']} --out {summary['run_dir']}/review --check deploy/review-limits.yaml")


def main(args: argparse.Namespace) -> int:
    try:
        with Progress("uam rehearse", on_terminal(args.json)) as bar:
            summary = run(args, FlightWatch(bar, echo=True))
    except RehearsalError as exc:
        print(f"uam rehearse: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print(summary)
    return 0 if summary["passed"] else 1

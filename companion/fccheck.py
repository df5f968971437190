"""`uam fly --check --autopilot`: the flight controller's setup read back against the shipped parameter file, and
its stream rates, with no arming and no thrust (only PARAM_REQUEST_READ, SET_MESSAGE_INTERVAL and our HEARTBEAT go
out).

The files are `deploy/ardupilot.param` and `deploy/px4.params`: `NAME VALUE` lines (a comma also separates them, as
Mission Planner writes), `#` comments. A parameter passes when the autopilot reports the file's value (float32
tolerance); a bitmask (`BITMASK_PARAMS`) when every bit of the file's value is set. The companion's own port
(`PORT_PARAM_PREFIXES`: SERIALn_, BRD_SERn_, MAV_n_, SER_TELn_) is reported "n/a" when the autopilot has no such
parameter (the emulation in `uam sitl` has none): the link it is being read over works. Any other parameter the
autopilot does not report fails.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

from companion.config import CompanionConfig
from companion.mavlink.autopilot import detect_flavour, make_autopilot, wait_for_autopilot
from companion.mavlink.link import MavlinkLink, open_link
from companion.mavlink.telemetry import Telemetry, TelemetrySources

BITMASK_PARAMS = frozenset({"GUID_OPTIONS", "COM_RCL_EXCEPT"})
PORT_PARAM_PREFIXES = re.compile(r"^(SERIAL\d+_|BRD_SER\d+_|MAV_\d+_|SER_TEL\d+_)")
PARAM_FILES = {"ardupilot": "ardupilot.param", "px4": "px4.params"}
RATE_WINDOW_S = 2.0  # stream rates are measured over this much vehicle time
RATE_MIN_FRACTION = 0.8  # a stream passes at this fraction of the rate asked for
HEARTBEAT_WAIT_S = 30.0


@dataclasses.dataclass(frozen=True, slots=True)
class ParamLine:
    name: str
    value: float
    comment: str
    line: int


@dataclasses.dataclass(frozen=True, slots=True)
class CheckItem:
    """One line of the report: status is "pass", "fail" or "n/a"."""

    what: str
    status: str
    detail: str


def parse_param_file(text: str, source: str = "param file") -> list[ParamLine]:
    """`NAME VALUE  # comment` lines; ValueError naming the file and line for anything else."""
    out: list[ParamLine] = []
    for i, raw in enumerate(text.splitlines(), start=1):
        body, _, comment = raw.partition("#")
        body = body.strip()
        if not body:
            continue
        parts = body.replace(",", " ").split()
        if len(parts) != 2 or not re.fullmatch(r"[A-Z][A-Z0-9_]{0,15}", parts[0]):
            raise ValueError(f"{source}:{i}: expected 'NAME VALUE', got {raw.strip()!r}")
        try:
            value = float(parts[1])
        except ValueError:
            raise ValueError(f"{source}:{i}: {parts[0]} value {parts[1]!r} is not a number") from None
        if not math.isfinite(value):
            raise ValueError(f"{source}:{i}: {parts[0]} value {parts[1]!r} is not finite")
        out.append(ParamLine(parts[0], value, comment.strip(), i))
    return out


def judge_param(p: ParamLine, reported: float | None) -> CheckItem:
    """The verdict on one parameter as the autopilot reported it (None: not reported)."""
    if reported is None:
        if PORT_PARAM_PREFIXES.match(p.name):
            return CheckItem(p.name, "n/a", "not reported by the autopilot; the link it is read over works")
        return CheckItem(p.name, "fail", f"not reported by the autopilot; set {p.name} = {p.value:g}")
    if p.name in BITMASK_PARAMS:
        want, have = int(p.value), int(reported)
        if have & want == want:
            return CheckItem(p.name, "pass", f"{have} (bits {want} set)")
        return CheckItem(p.name, "fail", f"{have}: bits {want & ~have} not set; set {p.name} = {have | want}")
    if abs(reported - p.value) <= 1e-5 * max(1.0, abs(p.value)):
        return CheckItem(p.name, "pass", f"{reported:g}")
    return CheckItem(p.name, "fail", f"{reported:g}, expected {p.value:g} ({p.comment})")


def judge_rate(name: str, asked_hz: float, samples_t_s: Sequence[float]) -> CheckItem:
    """A stream's rate from its samples' vehicle times (s)."""
    what = f"{name} stream"
    if len(samples_t_s) < 2 or samples_t_s[-1] <= samples_t_s[0]:
        return CheckItem(what, "fail", f"{len(samples_t_s)} sample(s) in {RATE_WINDOW_S:g} s (asked {asked_hz:g} Hz)")
    hz = (len(samples_t_s) - 1) / (samples_t_s[-1] - samples_t_s[0])
    status = "pass" if hz >= RATE_MIN_FRACTION * asked_hz else "fail"
    return CheckItem(what, status, f"{hz:.1f} Hz (asked {asked_hz:g} Hz, pass from {RATE_MIN_FRACTION * asked_hz:g})")


def default_param_file(flavour: str) -> Path:
    """The shipped file for the flavour: the checkout's deploy/ or, installed, /opt/uam/."""
    name = PARAM_FILES[flavour]
    for d in (Path(__file__).resolve().parents[1] / "deploy", Path("/opt/uam")):
        if (d / name).is_file():
            return d / name
    return Path("/opt/uam") / name


def format_report(items: Sequence[CheckItem]) -> str:
    width = max((len(i.what) for i in items), default=10)
    lines = [f"  {i.status.upper():4}  {i.what:<{width}}  {i.detail}" for i in items]
    failed = sum(i.status == "fail" for i in items)
    lines.append(f"{'FAILED' if failed else 'passed'}: {failed} of {len(items)} checks failed")
    return "\n".join(lines)


async def check_autopilot(
    config: CompanionConfig, param_file: Path | None = None, heartbeat_wait_s: float = HEARTBEAT_WAIT_S
) -> tuple[str | None, list[CheckItem]]:
    """Connect, read the flavour's parameter file back and measure the streams: (flavour or None when no HEARTBEAT
    came, the report's items). Sends no arming command and no setpoint."""
    c = config
    telemetry = Telemetry(TelemetrySources.for_link(c.link, load_cell_component=c.load_cell.component))
    target = (c.link.autopilot_system, c.link.autopilot_component)
    async with open_link(c.link) as link:
        link.add_listener(telemetry.update)
        status = await wait_for_autopilot(link, telemetry, heartbeat_wait_s, target=target)
        if status is None:
            return None, [
                CheckItem("HEARTBEAT", "fail", f"none from {target[0]}/{target[1]} in {heartbeat_wait_s:g} s")
            ]
        flavour = detect_flavour(status) if c.autopilot.flavor == "auto" else c.autopilot.flavor
        items = [CheckItem("HEARTBEAT", "pass", f"{flavour} (autopilot {status.autopilot}) on {link.endpoint}")]
        path = param_file if param_file is not None else default_param_file(flavour)
        lines = parse_param_file(path.read_text(), str(path))
        # all at once: a parameter the autopilot does not have costs its retries once, not once per line
        reported = await asyncio.gather(
            *(link.param_read(p.name, target, timeout_s=0.5, retries=2, bytewise=flavour == "px4") for p in lines)
        )
        items.extend(judge_param(p, v) for p, v in zip(lines, reported, strict=True))
        items.extend(await _stream_rates(link, flavour, c))
    return flavour, items


async def _stream_rates(link: MavlinkLink, flavour: str, c: CompanionConfig) -> list[CheckItem]:
    from companion.mavlink.autopilot import FlavourSettings

    rates: Mapping[str, tuple[int, float]] = {
        "ATTITUDE": (30, c.autopilot.attitude_rate_hz),
        "LOCAL_POSITION_NED": (32, c.autopilot.position_rate_hz),
    }
    ap = make_autopilot(flavour, FlavourSettings(c.link.autopilot_system, c.link.autopilot_component))
    refused = await ap.request_streams(link, {msg_id: hz for msg_id, hz in rates.values()})
    seen: dict[str, list[float]] = {name: [] for name in rates}
    target = (c.link.autopilot_system, c.link.autopilot_component)

    def on_frame(frame: object) -> None:
        m = frame.msg  # type: ignore[attr-defined]
        if frame.direction == "rx" and m.get_type() in seen and (m.get_srcSystem(), m.get_srcComponent()) == target:  # type: ignore[attr-defined]
            seen[m.get_type()].append(m.time_boot_ms / 1000.0)

    link.add_listener(on_frame)
    try:
        wall_end = asyncio.get_running_loop().time() + 4.0 * RATE_WINDOW_S
        while asyncio.get_running_loop().time() < wall_end:
            t = seen["ATTITUDE"]
            if len(t) > 1 and t[-1] - t[0] >= RATE_WINDOW_S:
                break
            await asyncio.sleep(0.05)
    finally:
        link.remove_listener(on_frame)
    items = []
    for name, (msg_id, hz) in rates.items():
        if msg_id in refused:
            items.append(
                CheckItem(f"{name} stream", "fail", f"SET_MESSAGE_INTERVAL refused: {refused[msg_id].describe()}")
            )
        else:
            t0 = seen[name][0] if seen[name] else 0.0
            items.append(judge_rate(name, hz, [t for t in seen[name] if t - t0 <= RATE_WINDOW_S]))
    return items

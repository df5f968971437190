"""Issue 14, the transport seam: the in-memory transport carries exactly the bytes UDP would, as whole datagrams; the
companion's link and the SITL's endpoint speak MAVLink over it; `uam rehearse --in-process` flies the default mission
with the SITL and the companion in one process and holds the force as the UDP rehearsal does (same seed, lockstep)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any

import pytest

from companion.mavlink.link import LinkConfig, MavlinkLink
from companion.mavlink.transport import InMemoryPair
from sitl.config import SitlConfig
from sitl.endpoints import MEMORY_SPEC, Endpoint
from sitl.inprocess import InProcessSitl
from sitl.server import ClockConfig


def test_in_memory_pair_carries_exact_bytes_both_ways_as_whole_datagrams() -> None:
    async def main() -> tuple[list[Any], list[Any]]:
        pair = InMemoryPair("companion", "sitl")
        at_a: list[Any] = []
        at_b: list[Any] = []
        assert not pair.a.send(b"nobody listens yet")  # as UDP to a closed port: dropped, and said so
        pair.a.start(lambda data, src: at_a.append((data, src)))
        pair.b.start(lambda data, src: at_b.append((data, src)))
        every_byte = bytes(range(256))
        assert pair.a.send(every_byte) and pair.a.send(b"\xfd\x00second") and pair.b.send(b"reply")
        assert at_b == [] and at_a == []  # delivered later in the loop, as from a socket, never inside send
        await asyncio.sleep(0)
        pair.b.close()
        assert not pair.a.send(b"after close")
        await asyncio.sleep(0)
        return at_a, at_b

    at_a, at_b = asyncio.run(main())
    assert at_b == [(bytes(range(256)), ("memory", "companion")), (b"\xfd\x00second", ("memory", "companion"))]
    assert at_a == [(b"reply", ("memory", "sitl"))]


def test_the_link_and_a_sitl_endpoint_speak_mavlink_over_the_pair() -> None:
    async def main() -> tuple[Any, Any, list[Any], Endpoint]:
        pair = InMemoryPair("companion", "sitl")
        ep = Endpoint(MEMORY_SPEC, 0, 1, transport=pair.b)
        async with MavlinkLink(LinkConfig("udpout:127.0.0.1:14550", heartbeat_hz=10.0), pair.a) as link:
            heard = link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0)
            for _ in range(3):  # two frames in one datagram (the SITL batches a step's frames), then one
                ep.send(ep.conn.mav.heartbeat_encode(2, 3, 0, 0, 3), 1)
                ep.send(ep.conn.mav.system_time_encode(0, 1234), 1)
                ep.flush()
            msg = await heard
            await asyncio.sleep(0.15)  # our own HEARTBEATs reach the endpoint
            got = ep.poll(50)
            stats = link.stats
        return msg, stats, got, ep

    msg, stats, got, ep = asyncio.run(asyncio.wait_for(main(), 30.0))
    assert msg is not None and msg.get_srcSystem() == 1
    assert stats.rx_by_type["HEARTBEAT"] == 3 and stats.rx_by_type["SYSTEM_TIME"] == 3, stats
    assert stats.rx_truncated == 0 and stats.rx_bad_crc == 0 and stats.tx_dropped == 0, stats
    assert got and {m.get_type() for m in got} == {"HEARTBEAT"} and ep.stats.rx_bad == 0
    assert all((m.get_srcSystem(), m.get_srcComponent()) == (1, 191) for m in got)


def test_the_in_process_sitl_runs_the_loops_clock_moving_only_while_the_companion_waits() -> None:
    """The loop's clock is the simulation's: setpoints sent back to back with no wait move no time (each is handled
    as it arrives); a 1.5 s sleep is 1.5 s of simulation, one period per wake-up, at once while the vehicle is
    flown (a setpoint within the last second) and paced at the speedup once the flight is over; the SITL refuses a
    loop of another kind; a SITL that failed leaves the clock on wall time."""
    clock = ClockConfig(lockstep=True, speedup=4.0, control_period_s=0.01)
    pair = InMemoryPair("companion", "sitl")
    sitl = InProcessSitl(SitlConfig(clock=clock), pair.b)

    async def main() -> dict[str, float]:
        loop = asyncio.get_running_loop()
        sitl.start()
        async with MavlinkLink(LinkConfig("udpout:127.0.0.1:14550"), pair.a) as link:
            t0, lt0 = sitl.server.sim_time_s, loop.time()
            for _ in range(50):
                link.send(link.mav.set_attitude_target_encode(0, 1, 1, 0b00000111, (1.0, 0.0, 0.0, 0.0), 0, 0, 0, 0.5))
                await asyncio.sleep(0)
            by_setpoints = sitl.server.sim_time_s - t0
            sitl.server.flavour.armed = True  # a flight (one period), then over: disarmed, no setpoints
            await asyncio.sleep(0.005)
            sitl.server.flavour.armed = False
            t1, wall1 = sitl.server.sim_time_s, time.monotonic()
            await asyncio.sleep(1.5)
            out = {
                "by_setpoints": by_setpoints,
                "slept_sim": sitl.server.sim_time_s - t1,
                "loop_vs_sim": (loop.time() - lt0) - (sitl.server.sim_time_s - t0),
                "slept_wall": time.monotonic() - wall1,
                "paced": sitl.paced_periods,
            }
            sitl.server.advance = _broken  # type: ignore[method-assign]  # the SITL fails, the loop's clock goes on
            t2 = loop.time()
            await asyncio.sleep(0.05)
            out["after_failure"] = loop.time() - t2
            return out

    try:
        got = sitl.run(asyncio.wait_for(main(), 30.0))
    finally:
        sitl.close()
    assert got["by_setpoints"] == 0.0 and got["loop_vs_sim"] == pytest.approx(0.0, abs=1e-9), got
    assert got["slept_sim"] == pytest.approx(1.5, abs=0.011), got
    # the first second after the last setpoint at once, the rest paced at 4x: about 50 periods of 2.5 ms
    assert 40 <= got["paced"] <= 51 and got["slept_wall"] >= 0.1, got
    assert sitl.failed is not None and sitl.failed.done() and "the world broke" in sitl.failed.result()
    assert got["after_failure"] >= 0.05, got
    with pytest.raises(RuntimeError, match=r"InProcessSitl\.run"):
        asyncio.run(_start(InProcessSitl(SitlConfig(clock=clock), InMemoryPair("c", "s").b)))


def _broken(_duration_s: float) -> None:
    raise RuntimeError("the world broke")


async def _start(sitl: InProcessSitl) -> None:
    sitl.start()


# hold figures, default mission, seed 1 (force error max / rms / mean, samples): in-process 0.1349 / 0.0478 / -0.0148 N,
# 500, to the bit in every run (the loop runs on the simulation's clock: three runs beside two busy loops, their logs
# compared record by record); UDP 0.1362 / 0.0467 / -0.0021, 0.1406 / 0.0481 / -0.0049 and 0.1069 / 0.0486 / +0.0179
# N, 500, in three runs. Not bit-identical over UDP: the steps before setpoints flow (link-up, preflight, arming) run
# on the SITL's wall-time guard, paced at 4x real time, so the simulation time at which the companion takes the
# vehicle, and with it the phase of the fan's gusts, depends on scheduling. The tolerances are about three times the
# spread of the UDP runs (0.034 N in the max, 0.002 N in the rms), well inside the 0.5 N limit.
HOLD_MAX_TOLERANCE_N = 0.1
HOLD_RMS_TOLERANCE_N = 0.02
HOLD_SAMPLES_TOLERANCE = 5


@pytest.mark.xdist_group("default-udp-flight")  # the worker that flies the session's default UDP rehearsal
def test_in_process_rehearsal_holds_as_the_udp_one(
    tmp_path: Path, default_udp_flight: tuple[dict[str, Any], int, Path], rehearse_helpers: Any
) -> None:
    h = rehearse_helpers
    code, s = h.rehearse(tmp_path / "memory", "--in-process", "--seed", "1")
    h.assert_flight_met_limits(code, s)
    assert s["in_process"] is True and s["ground_station"] is None
    phases = [p["phase"] for p in s["phase_log"]]
    assert phases[:4] == ["wait_link", "preflight", "arm", "takeoff"] and phases[-1] == "done"
    # the SITL's and the companion's lines are in their logs, as from the processes
    assert "in-process" in (tmp_path / "memory" / "run" / "sitl.log").read_text()
    assert " phase hold" in (tmp_path / "memory" / "run" / "companion.log").read_text()
    udp, code_udp, _ = default_udp_flight  # the same mission and seed (1, the default) over UDP
    h.assert_flight_met_limits(code_udp, udp)
    mem_hold, udp_hold = s["phases"]["hold"], udp["phases"]["hold"]
    detail = f"in-process {mem_hold} ({s['wall_time_s']} s), UDP {udp_hold} ({udp['wall_time_s']} s)"
    assert abs(mem_hold["force_error_max_n"] - udp_hold["force_error_max_n"]) <= HOLD_MAX_TOLERANCE_N, detail
    assert abs(mem_hold["force_error_rms_n"] - udp_hold["force_error_rms_n"]) <= HOLD_RMS_TOLERANCE_N, detail
    assert abs(mem_hold["samples"] - udp_hold["samples"]) <= HOLD_SAMPLES_TOLERANCE, detail
    print(detail)


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        (("--realtime",), "--in-process flies in lockstep only: --realtime needs the SITL as its own process"),
        (("--speedup", "2"), "--in-process flies in lockstep only: --speedup needs the SITL as its own process"),
        (("--companion-port", "14600"), "--in-process opens no sockets"),
    ],
)
def test_in_process_refuses_flags_that_need_processes_or_sockets(
    args: tuple[str, ...], pattern: str, rehearse_helpers: Any
) -> None:
    line = rehearse_helpers.refused_by_subprocess("--in-process", *args)  # exit 2, one line, nothing started
    assert line.startswith(f"uam rehearse: {pattern}"), line


def test_a_companion_that_never_waits_still_ends_at_the_wall_time_limit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """In-process the clock moves only while the companion waits: a companion that never waits (a loop that only
    yields) stops it, and with it every timeout on the loop. The rehearsal's wall-time limit is a thread's, so the
    flight still ends then, reported as not finished."""
    import argparse

    from companion import app as app_mod
    from companion import rehearse

    async def spin(self: Any) -> int:
        while True:
            await asyncio.sleep(0)

    monkeypatch.setattr(app_mod.CompanionApp, "run", spin)
    p = argparse.ArgumentParser()
    rehearse.add_arguments(p)
    args = p.parse_args(["--in-process", "--json", "--timeout-s", "2", "--out", str(tmp_path / "run")])
    t0 = time.monotonic()
    s = rehearse.run(args)
    took = time.monotonic() - t0
    assert 2.0 <= took < 30.0, took
    assert s["passed"] is False and any("did not finish within 2 s of wall time" in f for f in s["failures"]), s

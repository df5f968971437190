"""Issue 14, the transport seam: the in-memory transport carries exactly the bytes UDP would, as whole datagrams; the
companion's link and the SITL's endpoint speak MAVLink over it; `uam rehearse --in-process` flies the default mission
with the SITL and the companion in one process and holds the force as the UDP rehearsal does (same seed, lockstep)."""

from __future__ import annotations

import asyncio
import importlib.util
from pathlib import Path
from typing import Any

import pytest

from companion.mavlink.link import LinkConfig, MavlinkLink
from companion.mavlink.transport import InMemoryPair
from sitl.endpoints import MEMORY_SPEC, Endpoint


def _rehearsal_helpers() -> Any:
    """tests/test_rehearse.py's runner and limits (the suite imports test modules by path, not as a package)."""
    spec = importlib.util.spec_from_file_location("_rehearse_helpers", Path(__file__).with_name("test_rehearse.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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


# hold figures, default mission, seed 1 (force error max / rms / mean, samples): in-process 0.1406 / 0.0481 / -0.0050 N,
# 500, the same in three runs; UDP 0.1362 / 0.0467 / -0.0021, 0.1406 / 0.0481 / -0.0049 and 0.1069 / 0.0486 / +0.0179
# N, 500, in three runs. Not bit-identical over UDP: the steps before setpoints flow (link-up, preflight, arming) run
# on the SITL's wall-time guard, paced at 4x real time, so the simulation time at which the companion takes the
# vehicle, and with it the phase of the fan's gusts, depends on scheduling. The tolerances are about three times the
# spread of the UDP runs (0.034 N in the max, 0.002 N in the rms), well inside the 0.5 N limit.
HOLD_MAX_TOLERANCE_N = 0.1
HOLD_RMS_TOLERANCE_N = 0.02
HOLD_SAMPLES_TOLERANCE = 5


def test_in_process_rehearsal_holds_as_the_udp_one(tmp_path: Path) -> None:
    h = _rehearsal_helpers()
    code, s = h.rehearse(tmp_path / "memory", "--in-process", "--seed", "1")
    h.assert_flight_met_limits(code, s)
    assert s["in_process"] is True and s["ground_station"] is None
    phases = [p["phase"] for p in s["phase_log"]]
    assert phases[:4] == ["wait_link", "preflight", "arm", "takeoff"] and phases[-1] == "done"
    # the SITL's and the companion's lines are in their logs, as from the processes
    assert "in-process" in (tmp_path / "memory" / "run" / "sitl.log").read_text()
    assert " phase hold" in (tmp_path / "memory" / "run" / "companion.log").read_text()
    code_udp, udp = h.rehearse(tmp_path / "udp", "--seed", "1")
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
def test_in_process_refuses_flags_that_need_processes_or_sockets(args: tuple[str, ...], pattern: str) -> None:
    line = _rehearsal_helpers().refused_by_subprocess("--in-process", *args)  # exit 2, one line, nothing started
    assert line.startswith(f"uam rehearse: {pattern}"), line

"""End to end, link trust (issue 10): a signed rehearsal (`uam sitl --require-signing` and `uam fly` with the same
`uam keygen` key, lockstep, real processes on loopback UDP) with forged frames injected mid-hold on the flight
controller's stream by the UDP proxy of the fly e2e tests. One flight carries both forgeries: an unsigned HEARTBEAT
claiming 1/1 (armed, custom_mode 0: ArduPilot's STABILIZE, which the companion takes as the pilot taking over) and
a frame with a garbage signature and a timestamp near 2**48 (which pymavlink's own check would let make every
genuine later frame of the stream "old"). The hold must pass as if neither had been sent."""

from __future__ import annotations

import base64
import importlib.util
from pathlib import Path
from typing import Any

import yaml
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion import rehearse
from companion.log.topics import MAVLINK_RX
from companion.mavlink.signing import write_new_key
from sitl.loopback import free_udp_port


def _fly_e2e() -> Any:
    # the fly e2e tests' proxy and process helpers, used as they are (tests/ is not a package)
    spec = importlib.util.spec_from_file_location("_fly_e2e", Path(__file__).with_name("test_fly_e2e.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


fly_e2e = _fly_e2e()
FAR_FUTURE = 2**48 - 16
ARMED_STABILIZE = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def _forged_unsigned_heartbeat() -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    return bytes(mav.heartbeat_encode(2, 3, ARMED_STABILIZE, 0, 4).pack(mav))


def _forged_timestamp_heartbeat() -> bytes:
    """Signed under the SITL's link id 0 as 1/1, but with a key nobody has, at a timestamp near 2**48."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.signing.secret_key, mav.signing.sign_outgoing = bytes([0xEE] * 32), True
    mav.signing.link_id, mav.signing.timestamp = 0, FAR_FUTURE
    return bytes(mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav))


def test_forged_frames_mid_hold_on_a_signed_link_leave_the_hold_passing(tmp_path: Path) -> None:
    key = write_new_key(tmp_path / "vehicle.key")
    forged = {"unsigned": _forged_unsigned_heartbeat(), "timestamp": _forged_timestamp_heartbeat()}
    at_s = {"unsigned": fly_e2e.HOLD_T_S, "timestamp": fly_e2e.HOLD_T_S + 1.0}  # both inside the 5 s hold
    injected: dict[str, float] = {}

    def hook(proxy: Any, direction: str, m: Any) -> list[bytes] | None:
        if direction != "down" or m.get_type() != "ATTITUDE":
            return None
        for name, t_s in at_s.items():
            if name not in injected and m.time_boot_ms >= t_s * 1e3:
                injected[name] = m.time_boot_ms / 1e3
                return [bytes(m.get_msgbuf()), forged[name]]
        return None

    sitl_port = free_udp_port()
    with fly_e2e.MavProxy(sitl_port, hook) as proxy:
        link = {"endpoint": f"udpout:127.0.0.1:{proxy.port}", "signing_key_file": str(key)}
        summary, code = fly_e2e._rehearse(
            tmp_path / "run",
            "--companion-port",
            str(sitl_port),
            "--gcs-port",
            str(free_udp_port()),
            "--sitl-extra",
            yaml.safe_dump({"signing": {"key_file": str(key), "require": True}}, default_flow_style=True),
            "--companion-extra",
            yaml.safe_dump({"link": link}, default_flow_style=True),
        )
    assert proxy.errors == [] and set(injected) == {"unsigned", "timestamp"}, (proxy.errors, injected)
    assert code == 0 and summary["passed"], summary["failures"]
    assert summary["aborts"] == []
    assert summary["phases"]["hold"]["force_error_max_n"] <= rehearse.HOLD_LIMIT_N
    hold = [p["t_s"] for p in summary["phase_log"] if p["phase"] == "hold"]
    assert hold and hold[0] <= injected["unsigned"] < injected["timestamp"] < hold[0] + 5.0
    records, _ = fly_e2e._records(tmp_path / "run" / "flight.mcap")
    rx = [base64.b64decode(p["raw_b64"]) for p in fly_e2e._topic(records, MAVLINK_RX) if p["src_system"] == 1]
    assert rx and all(raw[2] & mavlink2.MAVLINK_IFLAG_SIGNED for raw in rx)  # every frame the companion took
    assert not set(forged.values()) & set(rx)
    # the flight controller's stream went on after the forged timestamp: its attitude kept coming for the hold
    after_ms = injected["timestamp"] * 1e3
    attitude = [p for p in fly_e2e._topic(records, MAVLINK_RX) if p["type"] == "ATTITUDE"]
    assert sum(p["fields"]["time_boot_ms"] > after_ms for p in attitude) >= 100

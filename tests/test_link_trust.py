"""Link trust (issue 10) over real sockets and real MAVLink bytes (pymavlink encoding): with a key, frames that are
not correctly signed never reach the telemetry; a forged far-future timestamp cannot cut a signed stream (companion
and SITL); a signed frame replayed on another SITL link is refused; a udpin link talks only to the flight
controller's address; key files are checked strictly at config time; `uam keygen` writes keys both sides accept."""

import argparse
import asyncio
import contextlib
import logging
import os
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import rehearse
from companion.mavlink.link import LinkConfig, MavlinkLink
from companion.mavlink.signing import (
    SigningKey,
    load_signing_key,
    signing_timestamp_now,
    verify_signature_first,
    write_new_key,
)
from companion.mavlink.telemetry import VEHICLE_STATUS, Telemetry
from sitl.app import build_server
from sitl.config import SigningConfig, SitlConfig
from sitl.endpoints import Endpoint, parse_endpoint
from sitl.loopback import free_udp_port

PY = sys.executable
ARMED_GUIDED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
FAR_FUTURE = 2**48 - 16  # a signing timestamp near the 48-bit limit: every real one is older
WRONG_KEY = bytes([0xEE] * 32)


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 60.0))


def codec(system: int, component: int, key: bytes | None = None, link_id: int = 0, timestamp: int | None = None):
    """A pymavlink codec packing frames as another node would (signed with `key` when given)."""
    mav = mavlink.MAVLink(None, system, component)
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id = key, True, link_id
        mav.signing.timestamp = signing_timestamp_now() if timestamp is None else timestamp
    return mav


def pack(mav, msg) -> bytes:
    raw = bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return raw


def heartbeat(custom_mode: int = 4, base_mode: int = ARMED_GUIDED):
    return mavlink.MAVLink_heartbeat_message(2, 3, base_mode, custom_mode, 4, 3)


def forged_timestamp_frame(system: int, component: int, msg, link_id: int = 0) -> bytes:
    """`msg` claiming stream (link_id, system, component) with a garbage signature and a timestamp near 2**48."""
    return pack(codec(system, component, WRONG_KEY, link_id, FAR_FUTURE), msg)


def key_file(tmp_path: Path, name: str = "key") -> tuple[Path, bytes]:
    path = write_new_key(tmp_path / name)
    return path, load_signing_key(path)


@contextlib.asynccontextmanager
async def udpin_link(**config):
    """A companion link on `udpin` and a UDP socket playing the flight controller (connected to it)."""
    port = free_udp_port()
    async with MavlinkLink(LinkConfig(f"udpin:127.0.0.1:{port}", **config)) as link:
        fc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fc.bind(("127.0.0.1", 0))
        fc.connect(("127.0.0.1", port))
        fc.setblocking(False)
        try:
            yield link, fc
        finally:
            fc.close()


def drain(s: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(s.recv(65536))
        except BlockingIOError:
            return out


# ---- 1. with a key, unsigned frames never reach the telemetry -------------------------------------------------


def test_forged_unsigned_heartbeat_is_dropped_before_listeners_and_telemetry(tmp_path):
    path, key = key_file(tmp_path)

    async def main():
        async with udpin_link(signing_key_file=str(path)) as (link, fc):
            tel, rx = Telemetry(), []
            link.add_listener(tel.update)
            link.add_listener(lambda f: f.direction == "rx" and rx.append(f.msg))
            genuine, forger = codec(1, 1, key), codec(1, 1)
            fc.send(pack(genuine, heartbeat(custom_mode=4)))
            await asyncio.sleep(0.1)
            # the forgery comes the way the flight controller's frames do: only its missing signature tells
            fc.send(pack(forger, heartbeat(custom_mode=0, base_mode=0)))
            fc.send(pack(forger, mavlink.MAVLink_attitude_message(1000, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
            fc.send(pack(codec(51, 68), mavlink.MAVLink_radio_status_message(200, 190, 90, 30, 20, 0, 0)))
            v1 = mavlink.MAVLink(None, 1, 1)
            v1.WIRE_PROTOCOL_VERSION = "1.0"
            fc.send(bytes(heartbeat(custom_mode=0).pack(v1, force_mavlink1=True)))
            await asyncio.sleep(0.2)
            status = tel.latest(VEHICLE_STATUS).value
            assert (status.armed, status.custom_mode) == (True, 4)
            assert [m.get_type() for m in rx] == ["HEARTBEAT", "RADIO_STATUS"]
            assert rx[0].get_signed() and not rx[1].get_signed()  # RADIO_STATUS: the one unsigned message taken
            st = link.stats
            assert (st.rx_unsigned_dropped, st.rx_unsigned, st.rx_bad_signature) == (3, 1, 0)

    run(main())


def test_wrong_signature_and_replay_are_dropped(tmp_path):
    path, key = key_file(tmp_path)

    async def main():
        async with udpin_link(signing_key_file=str(path)) as (link, fc):
            rx = []
            link.add_listener(lambda f: f.direction == "rx" and rx.append(f.msg))
            first = pack(codec(1, 1, key), heartbeat())
            fc.send(first)
            fc.send(pack(codec(1, 1, bytes(32)), heartbeat(custom_mode=0)))  # signed, but not with our key
            fc.send(first)  # replayed: its timestamp is not newer than the stream's
            await asyncio.sleep(0.2)
            assert len(rx) == 1 and rx[0].custom_mode == 4
            assert link.stats.rx_bad_signature == 2 and link.stats.rx_unsigned_dropped == 0

    run(main())


# ---- 2. a forged far-future timestamp cannot cut a signed stream ----------------------------------------------


def test_forged_timestamp_frame_does_not_cut_the_flight_controller_stream(tmp_path):
    path, key = key_file(tmp_path)

    async def main():
        async with udpin_link(signing_key_file=str(path)) as (link, fc):
            rx = []
            link.add_listener(lambda f: f.direction == "rx" and rx.append(f.msg.custom_mode))
            fc_codec = codec(1, 1, key)  # the flight controller's stream: link id 0, 1/1
            fc.send(pack(fc_codec, heartbeat(custom_mode=4)))
            await asyncio.sleep(0.1)
            fc.send(forged_timestamp_frame(1, 1, heartbeat(custom_mode=0)))
            await asyncio.sleep(0.1)
            for mode in (5, 6):
                fc.send(pack(fc_codec, heartbeat(custom_mode=mode)))
            await asyncio.sleep(0.2)
            assert rx == [4, 5, 6]
            assert link.stats.rx_bad_signature == 1
            assert link.mav.signing.stream_timestamps[(0, 1, 1)] < FAR_FUTURE
            assert link.mav.signing.timestamp < FAR_FUTURE  # our own next timestamp was not dragged along

    run(main())


def test_verify_signature_first_on_a_new_stream_leaves_no_entry():
    key = bytes(range(32))
    mav = mavlink.MAVLink(None, 1, 191)
    mav.robust_parsing = True
    mav.signing.secret_key, mav.signing.timestamp = key, signing_timestamp_now()
    verify_signature_first(mav)
    verify_signature_first(mav)  # idempotent: one wrapper, not two
    msgs = mav.parse_buffer(forged_timestamp_frame(1, 1, heartbeat()))
    assert msgs and msgs[0].get_type() == "BAD_DATA"
    assert mav.signing.stream_timestamps == {}
    good = mav.parse_buffer(pack(codec(1, 1, key), heartbeat()))
    assert good and good[0].get_type() == "HEARTBEAT"


def _poll(ep: Endpoint, wait_s: float = 0.3) -> list:
    got, end = [], time.monotonic() + wait_s
    while time.monotonic() < end:
        got += ep.poll(100)
        time.sleep(0.01)
    return got


def _sender(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect(("127.0.0.1", port))
    return s


def arm_command(mav) -> bytes:
    return pack(mav, mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))


def test_sitl_endpoint_forged_timestamp_does_not_cut_the_companion_stream():
    key = bytes(range(32))
    port = free_udp_port()
    ep = Endpoint(parse_endpoint(f"udpin:127.0.0.1:{port}"), 0, 1, signing_key=key, require_signing=True)
    s = _sender(port)
    try:
        companion = codec(1, 191, key)  # the companion's stream: link id 0, 1/191
        s.send(arm_command(companion))
        assert [m.get_type() for m in _poll(ep)] == ["COMMAND_LONG"]
        s.send(forged_timestamp_frame(1, 191, mavlink.MAVLink_command_long_message(1, 1, 400, 0, 0, *[0] * 6)))
        assert _poll(ep) == [] and ep.stats.rejected_signing == 1
        s.send(arm_command(companion))
        got = _poll(ep)
        assert [m.get_type() for m in got] == ["COMMAND_LONG"] and got[0].get_signed()
        assert ep.stats.rejected_signing == 1
    finally:
        s.close()
        ep.close()


# ---- 3. a signed frame replayed on another SITL link is refused -----------------------------------------------


def test_sitl_refuses_a_signed_command_replayed_on_another_link(tmp_path):
    path, key = key_file(tmp_path)
    ports = free_udp_port(), free_udp_port()
    cfg = SitlConfig(
        mavlink=tuple(parse_endpoint(f"udpin:127.0.0.1:{p}") for p in ports),
        signing=SigningConfig(str(path), require=True),
    )
    with build_server(cfg) as server:
        a, b = server.links
        to_a, to_b = _sender(ports[0]), _sender(ports[1])
        try:
            companion = codec(1, 191, key)
            captured = arm_command(companion)
            to_a.send(captured)
            assert [m.get_type() for m in _poll(a)] == ["COMMAND_LONG"]
            to_b.send(captured)  # the same bytes, another link
            assert _poll(b) == [] and b.stats.rejected_signing == 1
            to_b.send(arm_command(companion))  # a newer frame of the same stream is fine on either link
            assert [m.get_type() for m in _poll(b)] == ["COMMAND_LONG"]
        finally:
            to_a.close()
            to_b.close()


def test_endpoints_given_raw_key_bytes_keep_working_alone():
    key = bytes(range(32))
    port = free_udp_port()
    ep = Endpoint(parse_endpoint(f"udpin:127.0.0.1:{port}"), 3, 1, signing_key=SigningKey(key))
    try:
        assert ep.conn.mav.signing.link_id == 3 and ep.conn.mav.signing.secret_key == key
    finally:
        ep.close()


# ---- 4. a udpin link talks only to the flight controller ------------------------------------------------------


def _intruder(port: int) -> socket.socket:
    s = _sender(port)
    s.setblocking(False)
    return s


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_udpin_locks_to_the_flight_controller_and_refuses_others(tmp_path, caplog, signed):
    path, key = key_file(tmp_path)
    config = {"heartbeat_hz": 10.0, **({"signing_key_file": str(path)} if signed else {})}
    fc_key = key if signed else None

    async def main():
        async with udpin_link(**config) as (link, fc):
            port = link.endpoint.port
            intruder = _intruder(port)
            try:
                rx = []
                link.add_listener(lambda f: f.direction == "rx" and rx.append(f.msg.get_srcComponent()))
                # before the flight controller is heard nobody gets an answer, whoever talks first
                intruder.send(pack(codec(255, 190), heartbeat()))  # a ground station
                if signed:
                    intruder.send(pack(codec(1, 1), heartbeat()))  # claims to be the FC, but unsigned
                await asyncio.sleep(0.2)
                assert drain(intruder) == [] and link.stats.tx_frames == 0 and rx == []
                fc.send(pack(codec(1, 1, fc_key), heartbeat()))
                await asyncio.sleep(0.2)
                assert rx == [1] and drain(fc)
                # now an intruder: one stray byte, then a frame as good as the flight controller's
                for data in (b"\x00", pack(codec(1, 1, fc_key), heartbeat(custom_mode=0)), b"\xfd" * 3):
                    intruder.send(data)
                await asyncio.sleep(0.3)
                fc.send(pack(codec(1, 1, fc_key), heartbeat()))
                await asyncio.sleep(0.2)
                assert drain(intruder) == []  # nothing ever went to it
                assert len(drain(fc)) >= 3  # the heartbeats kept going to the flight controller
                assert rx == [1, 1]
                assert link.stats.rx_refused_sender == 3
            finally:
                intruder.close()

    with caplog.at_level(logging.INFO, logger="companion.mavlink.link"):
        run(main())
    refused = [r for r in caplog.records if "refusing" in r.getMessage()]
    locked = [r for r in caplog.records if "heard at" in r.getMessage()]
    assert len(refused) == 1 and len(locked) == 1  # each logged once


def test_udpin_locks_to_a_configured_autopilot_id():
    async def main():
        async with udpin_link(autopilot_system=7, autopilot_component=3) as (link, fc):
            rx = []
            link.add_listener(lambda f: f.direction == "rx" and rx.append(f.msg.get_srcSystem()))
            fc.send(pack(codec(1, 1), heartbeat()) + pack(codec(7, 3), heartbeat()) + pack(codec(7, 158), heartbeat()))
            await asyncio.sleep(0.2)
            assert rx == [7, 7] and link.stats.rx_before_peer == 1

    run(main())


# ---- 5. key files ---------------------------------------------------------------------------------------------


def _bad_key_file(tmp_path: Path, case: str) -> tuple[Path, str]:
    """A key file with problem `case` and a word the refusal must contain."""
    p = tmp_path / f"key-{case}"
    if case == "missing":
        return p, "does not exist"
    if case == "directory":
        p.mkdir()
        return p, "directory"
    if case == "empty":
        p.write_text(" \n")
        p.chmod(0o600)
        return p, "empty"
    p.write_text(bytes(range(32)).hex())
    modes = {"group_readable": 0o640, "other_readable": 0o604, "group_writable": 0o620, "unreadable": 0o000}
    p.chmod(modes[case])
    return p, "permission denied" if case == "unreadable" else "group or others"


KEY_FILE_CASES = ["missing", "directory", "empty", "group_readable", "other_readable", "group_writable", "unreadable"]


@pytest.mark.parametrize("case", KEY_FILE_CASES)
def test_bad_key_file_is_refused_naming_file_and_problem(tmp_path, case):
    if case == "unreadable" and os.geteuid() == 0:
        pytest.skip("root reads any file")
    path, word = _bad_key_file(tmp_path, case)
    for make in (
        lambda: load_signing_key(path),
        lambda: LinkConfig("udpin:127.0.0.1:14550", signing_key_file=str(path)),
        lambda: SigningConfig(str(path)),
    ):
        with pytest.raises(ValueError) as err:
            make()
        text = str(err.value)
        assert str(path) in text and word in text.lower() and "\n" not in text


def _companion_config(tmp_path: Path, key: Path, port: int) -> Path:
    _, comp = rehearse.build_configs(_rehearse_args(), port, free_udp_port())  # the rehearsal's, signed
    comp["link"]["signing_key_file"] = str(key)
    path = tmp_path / "companion.yaml"
    path.write_text(yaml.safe_dump(comp))
    return path


def _rehearse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser()
    rehearse.add_arguments(p)
    return p.parse_args(["--no-gcs"])


def _uam(*argv: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PY, "-m", "companion.cli", *argv], capture_output=True, text=True, timeout=timeout_s, check=False
    )


@pytest.mark.parametrize("case", ["group_readable", "missing"])
def test_uam_fly_and_sitl_refuse_a_bad_key_file_with_one_line_and_exit_2(tmp_path, case):
    key, word = _bad_key_file(tmp_path, case)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as autopilot:
        autopilot.bind(("127.0.0.1", 0))
        autopilot.setblocking(False)
        config = _companion_config(tmp_path, key, int(autopilot.getsockname()[1]))
        runs = {
            "fly --check": _uam("fly", "--config", str(config), "--check"),
            "fly": _uam("fly", "--config", str(config), "--log", str(tmp_path / "flight.mcap")),
            "sitl": _uam("sitl", "--signing-key", str(key), "--lockstep", "--duration", "1"),
        }
        assert drain(autopilot) == []  # nothing was sent
    for name, proc in runs.items():
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2, f"{name}: {proc.returncode} {proc.stderr}"
        assert len(lines) == 1 and str(key) in lines[0] and word in lines[0].lower(), f"{name}: {proc.stderr}"
        assert lines[0].startswith("uam fly: " if name.startswith("fly") else "uam sitl: ")
    assert not (tmp_path / "flight.mcap").exists()


def test_keygen_writes_a_0600_key_refuses_to_overwrite_and_forces(tmp_path):
    path = tmp_path / "vehicle.key"
    first = _uam("keygen", str(path))
    assert first.returncode == 0 and first.stdout.strip() == str(path), first.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    text = path.read_text()
    assert len(text) == 65 and text.endswith("\n") and bytes.fromhex(text.strip()) == load_signing_key(path)
    again = _uam("keygen", str(path))
    assert again.returncode == 2 and "exists" in again.stderr and path.read_text() == text
    forced = _uam("keygen", "--force", str(path))
    assert forced.returncode == 0 and path.read_text() != text
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert [p.name for p in tmp_path.iterdir()] == ["vehicle.key"]  # no temporary file left behind


def test_a_keygen_key_is_accepted_by_the_companion_link_and_the_sitl(tmp_path):
    assert _uam("keygen", str(tmp_path / "k")).returncode == 0
    path, key = tmp_path / "k", load_signing_key(tmp_path / "k")
    SigningConfig(str(path), require=True)  # the SITL's config takes it
    port = free_udp_port()
    ep = Endpoint(parse_endpoint(f"udpin:127.0.0.1:{port}"), 0, 1, signing_key=key, require_signing=True)

    async def main():
        async with MavlinkLink(LinkConfig(f"udpout:127.0.0.1:{port}", signing_key_file=str(path))) as link:
            link.send(link.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
            got = []
            for _ in range(30):
                await asyncio.sleep(0.01)
                got += ep.poll(100)
            assert "COMMAND_LONG" in [m.get_type() for m in got] and ep.stats.rejected_signing == 0
            rx = link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0)
            ep.send(ep.conn.mav.heartbeat_encode(2, 3, 0, 0, 3), 1)
            ep.flush()
            msg = await rx
            assert msg is not None and msg.get_signed() and link.stats.rx_bad_signature == 0

    try:
        run(main())
    finally:
        ep.close()

"""SITL endpoints over real sockets: parsing, garbage tolerance, signing."""

import os
import pty
import random
import socket
import time

import pytest

from companion.mavlink.signing import load_signing_key
from sitl.endpoints import Endpoint, mavlink2, parse_endpoint


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    ("text", "kind", "address", "baud"),
    [
        ("udpin:127.0.0.1:14550", "udpin", "127.0.0.1:14550", 0),
        ("udpout:localhost:14551", "udpout", "localhost:14551", 0),
        ("tcpin:0.0.0.0:5760", "tcpin", "0.0.0.0:5760", 0),
        ("/dev/ttyAMA0,921600", "serial", "/dev/ttyAMA0", 921600),
    ],
)
def test_parse_endpoint(text, kind, address, baud):
    spec = parse_endpoint(text)
    assert (spec.kind, spec.address, spec.baud) == (kind, address, baud)
    assert str(spec) == text


@pytest.mark.parametrize(
    "text", ["udp:1.2.3.4", "udpin:host", "udpin:127.0.0.1:0", "tcpin:x:99999", "ttyS0,abc", "COM3"]
)
def test_parse_endpoint_rejects(text):
    with pytest.raises(ValueError, match="endpoint"):
        parse_endpoint(text)


def test_signing_key_formats(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "hex").write_text(raw.hex() + "\n")
    (tmp_path / "pass").write_text("correct horse\n")
    (tmp_path / "empty").write_text("")
    for f in tmp_path.iterdir():
        f.chmod(0o600)  # a key file readable by anyone else is refused
    assert load_signing_key(tmp_path / "raw") == raw
    assert load_signing_key(tmp_path / "hex") == raw
    assert len(load_signing_key(tmp_path / "pass")) == 32
    with pytest.raises(ValueError, match="empty"):
        load_signing_key(tmp_path / "empty")
    with pytest.raises(ValueError, match="missing does not exist"):
        load_signing_key(tmp_path / "missing")


def _client(port, key=None):
    mavutil = mavlink2()
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=191)
    if key is not None:
        c.setup_signing(key, sign_outgoing=True)
    return c


def _poll_until(ep, n, timeout=2.0):
    got = []
    end = time.monotonic() + timeout
    while time.monotonic() < end and len(got) < n:
        got += ep.poll(100)
        time.sleep(0.005)
    return got


def test_garbage_and_bad_crc_are_counted_not_returned():
    port = free_port()
    ep = Endpoint(parse_endpoint(f"udpin:127.0.0.1:{port}"), 0, 1)
    cli = _client(port)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        raw.sendto(random.Random(1).randbytes(300), ("127.0.0.1", port))
        hb = cli.mav.heartbeat_encode(18, 8, 0, 0, 4)
        buf = bytearray(hb.pack(cli.mav))
        buf[-1] ^= 0xFF  # break the CRC
        raw.sendto(bytes(buf), ("127.0.0.1", port))
        raw.sendto(bytes(buf[:7]), ("127.0.0.1", port))  # truncated
        for _ in range(5):
            cli.mav.heartbeat_send(18, 8, 0, 0, 4)
        got = _poll_until(ep, 5, timeout=1.0)
        # the parser resynchronises: garbage never comes out as a message, and most heartbeats do
        assert got and all(m.get_type() == "HEARTBEAT" for m in got)
        assert len(got) >= 3
        assert ep.stats.rx_bad >= 2
    finally:
        raw.close()
        ep.close()


def test_require_signing_rejects_unsigned_commands_but_not_heartbeats():
    key = bytes(range(32))
    port = free_port()
    ep = Endpoint(parse_endpoint(f"udpin:127.0.0.1:{port}"), 0, 1, signing_key=key, require_signing=True)
    unsigned = _client(port)
    wrong = _client(port, key=bytes(32))
    signed = _client(port, key=key)
    try:
        unsigned.mav.heartbeat_send(18, 8, 0, 0, 4)
        unsigned.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        wrong.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        signed.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        got = _poll_until(ep, 2)
        time.sleep(0.05)
        got += ep.poll(100)
        types = sorted(m.get_type() for m in got)
        assert types == ["COMMAND_LONG", "HEARTBEAT"]
        # the unsigned and the wrongly signed command, each counted once as rejected
        assert ep.stats.rejected_signing == 2
    finally:
        ep.close()


def test_serial_endpoint_on_a_pty():
    master, slave = pty.openpty()
    name = os.ttyname(slave)
    ep = Endpoint(parse_endpoint(f"{name},115200"), 0, 1)
    try:
        mavutil = mavlink2()
        enc = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        os.write(master, enc.heartbeat_encode(18, 8, 0, 0, 4).pack(enc))
        got = _poll_until(ep, 1)
        assert [m.get_type() for m in got] == ["HEARTBEAT"]
        ep.send(enc.heartbeat_encode(2, 3, 81, 0, 3), 1)
        time.sleep(0.05)
        data = os.read(master, 1024)
        assert data[0] == 0xFD  # MAVLink 2 frame start
    finally:
        ep.close()
        os.close(master)
        os.close(slave)

"""The companion's MAVLink link over real sockets: UDP (udpin, udpout), TCP and a pty as serial port, against
`uam sitl` as a separate process and against raw pymavlink peers; malformed input; signing; the command
protocol (retries with confirmation, IN_PROGRESS); parameters."""

import asyncio
import contextlib
import logging
import os
import socket
import time
import tty

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.link import (
    Endpoint,
    Frame,
    LinkConfig,
    MavlinkLink,
    open_link,
    parse_endpoint,
)
from companion.mavlink.signing import load_signing_key
from sitl.loopback import driving, free_tcp_port, free_udp_port, sitl_process

ARDU_LOCKSTEP = ["--lockstep", "--seed", "1"]


# ---- helpers shared with the telemetry and autopilot tests ---------------------------------------------------


def peer_mav(system: int = 1, component: int = 1) -> mavlink.MAVLink:
    """A pymavlink codec for building raw frames as another node would send them."""
    return mavlink.MAVLink(None, system, component)


def frame_bytes(mav: mavlink.MAVLink, msg) -> bytes:
    raw = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return raw


def heartbeat(system_status: int = 3):
    return mavlink.MAVLink_heartbeat_message(2, 3, 81, 0, system_status, 3)


async def sitl_answering(link) -> None:
    """Wait for the SITL's first HEARTBEAT: on a loaded machine it starts later than its start-up sleep."""
    assert await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 30.0) is not None


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 60.0))


# ---- endpoints and config -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("udpin:0.0.0.0:14550", Endpoint("udpin", host="0.0.0.0", port=14550)),
        ("udpout:127.0.0.1:14551", Endpoint("udpout", host="127.0.0.1", port=14551)),
        ("tcp:10.0.0.2:5760", Endpoint("tcp", host="10.0.0.2", port=5760)),
        ("/dev/serial0,921600", Endpoint("serial", device="/dev/serial0", baud=921600)),
        ("/dev/ttyACM0", Endpoint("serial", device="/dev/ttyACM0", baud=115200)),
    ],
)
def test_parse_endpoint_forms(text, expected):
    assert parse_endpoint(text) == expected
    assert LinkConfig(text).parsed_endpoint == expected


@pytest.mark.parametrize(
    "text", ["udp:1.2.3.4:5", "udpin:14550", "udpout:host:0", "tcp:h:99999", "/dev/tty,fast", "serial0", "", "tcp::5"]
)
def test_bad_endpoint_names_value_and_forms(text):
    with pytest.raises(ValueError) as err:
        LinkConfig(text)
    assert repr(text) in str(err.value) and "udpin:HOST:PORT" in str(err.value)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("source_system", 0),
        ("source_system", 256),
        ("source_component", 1.5),
        ("heartbeat_hz", 0.0),
        ("autopilot_system", 0),
        ("autopilot_component", 256),
        ("autopilot_component", 1.5),
    ],
)
def test_link_config_ranges(field, value):
    with pytest.raises(ValueError, match=field):
        LinkConfig("udpin:127.0.0.1:14550", **{field: value})


def test_link_config_defaults():
    c = LinkConfig("udpin:127.0.0.1:14550")
    assert (c.source_system, c.source_component, c.heartbeat_hz, c.signing_key_file) == (1, 191, 1.0, None)
    assert (c.autopilot_system, c.autopilot_component) == (1, 1)


def test_load_signing_key_forms(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "hex").write_text(raw.hex().upper() + "\n")
    (tmp_path / "pass").write_text("correct horse\n")
    (tmp_path / "empty").write_text("  \n")
    for f in tmp_path.iterdir():
        f.chmod(0o600)  # a key file readable by anyone else is refused
    assert load_signing_key(tmp_path / "raw") == raw
    assert load_signing_key(tmp_path / "hex") == raw
    import hashlib

    assert load_signing_key(str(tmp_path / "pass")) == hashlib.sha256(b"correct horse").digest()
    with pytest.raises(ValueError, match="empty"):
        load_signing_key(tmp_path / "empty")
    with pytest.raises(ValueError, match="missing does not exist"):
        load_signing_key(tmp_path / "missing")


# ---- against the SITL -------------------------------------------------------------------------------------------


def test_udpout_heartbeat_commands_streams_and_listeners():
    port = free_udp_port()

    async def main():
        frames: list[Frame] = []
        async with open_link(LinkConfig(f"udpout:127.0.0.1:{port}")) as link:
            link.add_listener(frames.append)
            async with driving(link):
                await sitl_answering(link)
                result = await link.command_long(1, 1, 511, (30, 10000))  # ATTITUDE at 100 Hz
                assert result.accepted and result.attempts == 1 and result.result == 0
                att = await link.wait_for(lambda m: m.get_type() == "ATTITUDE", 5.0)
                assert att is not None and att.get_srcSystem() == 1
                hb = await link.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, 10.0)
                assert hb is not None and hb.autopilot == 3
        st = link.stats
        assert st.rx_frames > 0 and st.rx_by_type["ATTITUDE"] >= 1 and st.rx_by_type["COMMAND_ACK"] == 1
        assert st.rx_bad_crc == st.rx_bad_prefix == st.rx_truncated == st.tx_dropped == 0
        tx = [f for f in frames if f.direction == "tx"]
        ours = [f.msg for f in tx if f.msg.get_type() == "HEARTBEAT"]
        assert ours and (ours[0].type, ours[0].autopilot) == (18, 8)  # onboard controller, no autopilot
        assert all(f.msg.get_srcSystem() == 1 and f.msg.get_srcComponent() == 191 for f in tx)
        # the raw bytes are the exact frames: they decode to the same message
        for f in frames[:50]:
            again = peer_mav(9, 9).parse_buffer(f.raw)
            assert again is not None and again[0].get_type() == f.msg.get_type()
        assert st.tx_frames == len(tx) and st.rx_frames == len(frames) - len(tx)

    with sitl_process(["--mavlink", f"udpin:127.0.0.1:{port}", *ARDU_LOCKSTEP], startup_s=1.0):
        run(main())


def test_udpin_drops_before_a_peer_then_replies_to_the_sender():
    port = free_udp_port()

    async def main_before():
        async with open_link(LinkConfig(f"udpin:127.0.0.1:{port}", heartbeat_hz=10.0)) as link:
            await asyncio.sleep(0.25)
            frame = link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))
            assert frame.direction == "tx" and frame.raw[0] == 0xFD
            assert link.stats.tx_dropped >= 3 and link.stats.tx_frames == 0

    run(main_before())

    async def main():
        async with open_link(LinkConfig(f"udpin:127.0.0.1:{port}")) as link:
            with sitl_process(["--mavlink", f"udpout:127.0.0.1:{port}", *ARDU_LOCKSTEP]):
                first = await link.wait_for(lambda m: True, 15.0)
                assert first is not None and first.get_srcSystem() == 1
                async with driving(link):
                    result = await link.command_long(1, 1, 176, (1, 20))  # reply goes to the last sender
                assert result.accepted
                assert link.stats.tx_frames > 0

    run(main())


def _accepts_tcp(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_tcp_client_to_sitl():
    port = free_tcp_port()

    async def main():
        deadline = time.monotonic() + 30.0
        while not _accepts_tcp(port) and time.monotonic() < deadline:  # the SITL may start slowly on a loaded machine
            await asyncio.sleep(0.1)
        async with open_link(LinkConfig(f"tcp:127.0.0.1:{port}")) as link:
            async with driving(link):
                result = await link.command_long(1, 1, 511, (30, 10000))
                assert result.accepted
                att = await link.wait_for(lambda m: m.get_type() == "ATTITUDE", 5.0)
                assert att is not None
            assert link.stats.rx_bad_crc == link.stats.rx_bad_other == 0

    with sitl_process(["--mavlink", f"tcpin:127.0.0.1:{port}", *ARDU_LOCKSTEP], startup_s=1.5):
        run(main())


def test_tcp_connect_refused_is_a_clear_oserror():
    port = free_tcp_port()

    async def main():
        async with open_link(LinkConfig(f"tcp:127.0.0.1:{port}")):
            pass

    with pytest.raises(OSError, match=f"tcp:127.0.0.1:{port}"):
        run(main())


def test_serial_over_a_pty_split_frames_both_ways():
    master, slave = os.openpty()
    tty.setraw(master)
    path = os.ttyname(slave)
    peer = peer_mav()

    async def main():
        got: list = []
        async with open_link(LinkConfig(f"{path},921600", heartbeat_hz=10.0)) as link:
            link.add_listener(lambda f: f.direction == "rx" and got.append(f.msg))
            blob = b"".join(frame_bytes(peer, heartbeat(s)) for s in (3, 4, 5))
            # one frame split across writes, as a UART delivers it
            for chunk in (blob[:7], blob[7:20], blob[20:]):
                os.write(master, chunk)
                await asyncio.sleep(0.02)
            await asyncio.sleep(0.1)
            assert [m.system_status for m in got] == [3, 4, 5]
            # our heartbeat (10 Hz) came out on the other side
            data = b""
            end = time.monotonic() + 2.0
            while time.monotonic() < end and len(data) < 12:
                await asyncio.sleep(0.05)
                with contextlib.suppress(BlockingIOError):
                    data += os.read(master, 4096)
            msgs = peer_mav(9, 9).parse_buffer(data) or []
            assert any(m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191 for m in msgs)
            assert link.stats.rx_frames == 3 and link.stats.rx_bad_crc == 0

    os.set_blocking(master, False)
    try:
        run(main())
    finally:
        os.close(master)
        os.close(slave)


def test_serial_full_buffer_drops_and_counts_never_blocks():
    master, slave = os.openpty()
    path = os.ttyname(slave)

    async def main():
        async with open_link(LinkConfig(path)) as link:
            msg = link.mav.statustext_encode(6, b"x" * 50)
            t0 = time.monotonic()
            for _ in range(3000):  # ~190 kB into a pty nobody reads
                link.send(msg)
            assert time.monotonic() - t0 < 2.0
            assert link.stats.tx_dropped > 0
            assert link.stats.tx_frames + link.stats.tx_dropped >= 3000

    try:
        run(main())
    finally:
        os.close(master)
        os.close(slave)


# ---- malformed input, echo, signing (raw peers) ---------------------------------------------------------------


async def _raw_peer_and_link(config_kwargs=None):
    port = free_udp_port()
    link = MavlinkLink(LinkConfig(f"udpin:127.0.0.1:{port}", **(config_kwargs or {})))
    await link.__aenter__()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", port))
    return link, sock


def test_malformed_datagrams_are_counted_and_good_frames_survive():
    async def main():
        link, sock = await _raw_peer_and_link()
        got: list[int] = []
        link.add_listener(lambda f: f.direction == "rx" and got.append(f.msg.system_status))
        peer = peer_mav()
        good = [frame_bytes(peer, heartbeat(s)) for s in range(10)]
        bad_crc = bytearray(frame_bytes(peer, heartbeat(99)))
        bad_crc[-1] ^= 0xFF
        unknown = bytearray(good[0])
        unknown[7:10] = (0x39, 0x30, 0x00)  # msg id 12345: no such message in the dialect
        datagrams = [
            good[0],
            b"\x00\x11garbage\x22",
            good[1],
            good[2][:9],  # truncated frame alone
            good[3],
            bytes(bad_crc),
            good[4],
            b"junk" + good[5],  # garbage then a good frame in one datagram
            good[6] + good[7][:5],  # a good frame then a truncated one
            bytes(unknown),
            good[8] + good[9],
        ]
        for d in datagrams:
            sock.send(d)
        await asyncio.sleep(0.3)
        st = link.stats
        assert got == [0, 1, 3, 4, 5, 6, 8, 9]
        assert st.rx_bad_crc == 1
        assert st.rx_bad_prefix == 2
        assert st.rx_truncated == 2
        assert st.rx_unknown_id == 1
        assert st.rx_frames == 8
        assert st.rx_bytes == sum(len(d) for d in datagrams)
        sock.close()
        await link.__aexit__(None, None, None)

    run(main())


def test_parser_exceptions_are_counted_not_raised():
    async def main():
        link, sock = await _raw_peer_and_link()
        link.mav.robust_parsing = False  # pymavlink then raises MAVError instead of returning BAD_DATA
        got = []
        link.add_listener(lambda f: f.direction == "rx" and got.append(f.msg.system_status))
        peer = peer_mav()
        sock.send(b"\x01\x02garbage")
        bad_crc = bytearray(frame_bytes(peer, heartbeat(7)))
        bad_crc[-2] ^= 0xFF
        sock.send(bytes(bad_crc))
        sock.send(frame_bytes(peer, heartbeat(4)))
        await asyncio.sleep(0.2)
        assert got == [4] and link.stats.rx_bad_other == 2 and link.stats.rx_frames == 1
        sock.close()
        await link.__aexit__(None, None, None)

    run(main())


def test_own_echo_is_ignored():
    async def main():
        link, sock = await _raw_peer_and_link()
        got = []
        link.add_listener(lambda f: f.direction == "rx" and got.append(f))
        sock.send(frame_bytes(peer_mav(1, 191), heartbeat()))  # our own ids
        sock.send(frame_bytes(peer_mav(1, 1), heartbeat()))
        await asyncio.sleep(0.2)
        assert link.stats.rx_echo == 1 and len(got) == 1 and got[0].msg.get_srcComponent() == 1
        sock.close()
        await link.__aexit__(None, None, None)

    run(main())


def test_signing_drops_unsigned_and_wrong_signatures(tmp_path):
    key = bytes(range(1, 33))
    (tmp_path / "key").write_bytes(key)
    (tmp_path / "key").chmod(0o600)

    async def main():
        link, sock = await _raw_peer_and_link({"signing_key_file": str(tmp_path / "key")})
        got = []
        link.add_listener(lambda f: got.append(f))
        signed_peer, wrong_peer, plain_peer = peer_mav(1, 1), peer_mav(1, 2), peer_mav(1, 3)
        for mav, k in ((signed_peer, key), (wrong_peer, bytes(32))):
            mav.signing.secret_key, mav.signing.sign_outgoing = k, True
            mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
        sock.send(frame_bytes(signed_peer, heartbeat()))
        sock.send(frame_bytes(wrong_peer, heartbeat()))
        sock.send(frame_bytes(plain_peer, heartbeat()))
        await asyncio.sleep(0.3)
        rx = [f.msg for f in got if f.direction == "rx"]
        assert [m.get_srcComponent() for m in rx] == [1]
        assert link.stats.rx_bad_signature == 1 and link.stats.rx_unsigned_dropped == 1 and link.stats.rx_unsigned == 0
        # what we send is signed with our key: the signed peer's codec verifies it
        link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))
        tx = [f for f in got if f.direction == "tx"]
        assert tx and tx[0].raw[2] & mavlink.MAVLINK_IFLAG_SIGNED
        checker = peer_mav(9, 9)
        checker.signing.secret_key = key
        checker.robust_parsing = True
        decoded = checker.parse_buffer(tx[0].raw)
        assert decoded is not None and decoded[0].get_type() == "HEARTBEAT" and decoded[0].get_signed()
        sock.close()
        await link.__aexit__(None, None, None)

    run(main())


def test_sitl_requiring_signing_accepts_ours_and_ignores_unsigned(tmp_path):
    key = bytes(range(1, 33))
    (tmp_path / "key").write_bytes(key)
    (tmp_path / "key").chmod(0o600)
    cfg = tmp_path / "sitl.yaml"
    cfg.write_text(f"signing: {{key_file: {tmp_path / 'key'}, require: true}}\n")
    port = free_udp_port()

    async def main():
        async with open_link(LinkConfig(f"udpout:127.0.0.1:{port}", signing_key_file=str(tmp_path / "key"))) as link:
            async with driving(link):
                await sitl_answering(link)
                result = await link.command_long(1, 1, 176, (1, 20))
                assert result.accepted
            # SITL frames are signed with the same key: none were unsigned or rejected
            assert link.stats.rx_bad_signature == link.stats.rx_unsigned_dropped == 0 and link.stats.rx_frames > 0
        async with open_link(LinkConfig(f"udpout:127.0.0.1:{port}", source_component=190)) as plain:
            result = await plain.command_long(1, 1, 176, (1, 4), timeout_s=0.3, retries=1)
            assert result.timed_out and result.attempts == 2 and result.result_name == "NO_ACK"

    with sitl_process(["--config", str(cfg), "--mavlink", f"udpin:127.0.0.1:{port}", *ARDU_LOCKSTEP], startup_s=1.0):
        run(main())


# ---- command protocol -----------------------------------------------------------------------------------------


def test_command_retries_increment_confirmation_and_time_out_without_raising():
    port = free_udp_port()  # nobody listens there

    async def main():
        async with open_link(LinkConfig(f"udpout:127.0.0.1:{port}")) as link:
            sent = []
            link.add_listener(lambda f: f.direction == "tx" and f.msg.get_type() == "COMMAND_LONG" and sent.append(f))
            t0 = asyncio.get_running_loop().time()
            result = await link.command_long(1, 1, 400, (1.0,), timeout_s=0.1, retries=3)
            elapsed = asyncio.get_running_loop().time() - t0
        assert result.timed_out and not result.accepted and result.attempts == 4
        assert [f.msg.confirmation for f in sent] == [0, 1, 2, 3]
        assert all(f.msg.command == 400 and f.msg.param1 == 1.0 for f in sent)
        assert 0.35 < elapsed < 1.5

    run(main())


class _FakeAutopilot(asyncio.DatagramProtocol):
    """Answers COMMAND_LONG 31010 with IN_PROGRESS twice (0.3 s apart), then ACCEPTED, with a STATUSTEXT."""

    def __init__(self) -> None:
        self.mav = peer_mav()
        self.commands = []
        self.transport = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data, addr) -> None:
        for m in self.mav.parse_buffer(data) or []:
            if m.get_type() == "COMMAND_LONG":
                self.commands.append(m)
                loop = asyncio.get_running_loop()
                for i, (delay, result, progress) in enumerate(((0.0, 5, 10), (0.3, 5, 60), (0.6, 0, 100))):
                    ack = mavlink.MAVLink_command_ack_message(m.command, result, progress, 7, 1, 191)
                    loop.call_later(delay, self.transport.sendto, frame_bytes(self.mav, ack), addr)
                    if i == 1:
                        text = mavlink.MAVLink_statustext_message(6, b"calibrating", 0, 0)
                        loop.call_later(delay, self.transport.sendto, frame_bytes(self.mav, text), addr)


def test_in_progress_waits_for_the_final_ack_without_resending():
    async def main():
        loop = asyncio.get_running_loop()
        fake = _FakeAutopilot()
        transport, _ = await loop.create_datagram_endpoint(lambda: fake, local_addr=("127.0.0.1", 0))
        port = transport.get_extra_info("sockname")[1]
        async with open_link(LinkConfig(f"udpout:127.0.0.1:{port}")) as link:
            result = await link.command_long(1, 1, 31010, (), timeout_s=0.2, retries=3, progress_timeout_s=1.0)
        transport.close()
        assert result.accepted and result.attempts == 1 and result.progress_pct == 60
        assert result.result_param2 == 7 and result.statustexts == ("calibrating",)
        assert len(fake.commands) == 1  # timeout_s passed twice while in progress: no re-send

    run(main())


def test_wait_for_times_out_with_none_and_sees_early_messages():
    async def main():
        link, sock = await _raw_peer_and_link()
        fut = link.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.system_status == 4, 2.0)
        sock.send(frame_bytes(peer_mav(), heartbeat(3)))
        sock.send(frame_bytes(peer_mav(), heartbeat(4)))
        await asyncio.sleep(0.1)  # arrives before the await: still delivered
        msg = await fut
        assert msg is not None and msg.system_status == 4
        assert await link.wait_for(lambda m: False, 0.05) is None
        sock.close()
        await link.__aexit__(None, None, None)
        assert not link._waiters

    run(main())


def test_param_read_and_set_against_sitl():
    port = free_udp_port()

    async def main():
        async with open_link(LinkConfig(f"udpout:127.0.0.1:{port}")) as link:
            async with driving(link):
                await sitl_answering(link)
                assert await link.param_read("GUID_OPTIONS") == 0.0
                assert await link.param_read("MOT_THST_HOVER") == pytest.approx(0.39, abs=1e-6)
                assert await link.param_set("GUID_OPTIONS", 8, mavlink.MAV_PARAM_TYPE_INT32) == 8.0
                assert await link.param_read("GUID_OPTIONS") == 8.0
                assert await link.param_read("NO_SUCH_PARAM", timeout_s=0.1, retries=1) is None
            with pytest.raises(ValueError, match="characters"):
                await link.param_read("A_NAME_LONGER_THAN_16")

    with sitl_process(["--mavlink", f"udpin:127.0.0.1:{port}", *ARDU_LOCKSTEP], startup_s=1.0):
        run(main())


def test_px4_bytewise_parameters():
    port = free_udp_port()

    async def main():
        async with open_link(LinkConfig(f"udpout:127.0.0.1:{port}")) as link:
            async with driving(link):
                await sitl_answering(link)
                value = await link.param_read("COM_OBL_RC_ACT", bytewise=True)
                assert value is not None and float(value).is_integer() and 0 <= value <= 7
                assert await link.param_set("COM_OBL_RC_ACT", 4, mavlink.MAV_PARAM_TYPE_INT32, bytewise=True) == 4.0
                assert await link.param_read("COM_OBL_RC_ACT", bytewise=True) == 4.0

    with sitl_process(["--mavlink", f"udpin:127.0.0.1:{port}", "--flavor", "px4", *ARDU_LOCKSTEP], startup_s=1.0):
        run(main())


def test_tcp_close_says_who_closed_it(caplog: pytest.LogCaptureFixture) -> None:
    """Our own close at the end of a flight is an INFO line, not a 'link lost' WARNING; the peer's close is one."""

    async def scenario() -> None:
        server = socket.socket()
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        port = server.getsockname()[1]
        try:
            async with open_link(LinkConfig(f"tcp:127.0.0.1:{port}")):
                peer, _ = server.accept()
            await asyncio.sleep(0.1)
            peer.close()
            async with open_link(LinkConfig(f"tcp:127.0.0.1:{port}")):
                peer, _ = server.accept()
                peer.close()  # the autopilot's side goes away mid-flight
                await asyncio.sleep(0.2)
        finally:
            server.close()

    with caplog.at_level(logging.INFO, logger="companion.mavlink.link"):
        asyncio.run(scenario())
    lines = [(r.levelname, r.getMessage()) for r in caplog.records if "tcp:127.0.0.1" in r.getMessage()]
    closed = [line for line in lines if line[1].endswith(" closed")]
    lost = [line for line in lines if " lost: " in line[1]]
    assert [lvl for lvl, _ in closed] == ["INFO"], lines
    assert [lvl for lvl, _ in lost] == ["WARNING"], lines
    assert "closed by the autopilot's side" in lost[0][1]


# ---- outages and reconnection (issue 13: 3) -------------------------------------------------------------------

FAST_RECONNECT = {"reconnect_interval_s": 0.05, "outage_s": 0.2, "peer_relock_s": 0.3}


class Pty:
    """A pty whose slave is reached through a symlink, as udev names a USB flight controller
    (/dev/serial/by-id/...): `replug()` closes the master (the link reads EIO) and makes a new pty behind the link."""

    def __init__(self, link_path) -> None:
        self.path = link_path
        self.master = self.slave = -1
        self.plug()

    def plug(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        os.symlink(os.ttyname(self.slave), self.path)

    def unplug(self) -> None:
        os.close(self.master)
        os.close(self.slave)
        os.unlink(self.path)

    def read(self) -> bytes:
        with contextlib.suppress(BlockingIOError, OSError):
            return os.read(self.master, 65536)
        return b""


def test_serial_replugged_is_reopened_and_the_outage_logged(tmp_path, caplog: pytest.LogCaptureFixture) -> None:
    port = Pty(tmp_path / "ttyFC")
    peer = peer_mav()

    async def main():
        restored: list[float] = []
        got: list[int] = []
        async with open_link(LinkConfig(f"{port.path},921600", heartbeat_hz=10.0, **FAST_RECONNECT)) as link:
            link.add_listener(lambda f: f.direction == "rx" and got.append(f.msg.system_status))
            link.add_restored_listener(restored.append)
            os.write(port.master, frame_bytes(peer, heartbeat(3)))
            await asyncio.sleep(0.1)
            port.unplug()  # the cable comes out: EIO on the link's side
            await asyncio.sleep(0.5)
            assert not link.connected and link.stats.outages == 1
            assert link.send(heartbeat()) is not None  # sending meanwhile is dropped, never raises
            port.plug()
            deadline = time.monotonic() + 5.0
            while not link.connected and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            assert link.connected and link.stats.reconnects == 1
            os.write(port.master, frame_bytes(peer, heartbeat(4)))
            await asyncio.sleep(0.1)
            assert got == [3, 4]
            assert len(restored) == 1 and restored[0] >= 0.4
            data = b""
            while len(data) < 12 and time.monotonic() < deadline:  # our heartbeat reaches the new port
                data += port.read()
                await asyncio.sleep(0.05)
            assert any(m.get_type() == "HEARTBEAT" for m in peer_mav(9, 9).parse_buffer(data) or [])

    with caplog.at_level(logging.INFO, logger="companion.mavlink.link"):
        try:
            run(main())
        finally:
            port.unplug()
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "lost: serial read failed" in text and "reopened after" in text
    assert "no frame from the flight controller for" in text and "heard again after" in text


def test_serial_missing_at_start_is_waited_for(tmp_path) -> None:
    path = tmp_path / "ttyACM0"

    async def main():
        async with open_link(LinkConfig(f"{path},115200", **FAST_RECONNECT)) as link:
            assert not link.connected  # no device yet: no error, the link waits for it
            await asyncio.sleep(0.2)
            port = Pty(path)
            try:
                deadline = time.monotonic() + 5.0
                while not link.connected and time.monotonic() < deadline:
                    await asyncio.sleep(0.02)
                assert link.connected and link.stats.reconnects == 1
                os.write(port.master, frame_bytes(peer_mav(), heartbeat(5)))
                assert await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0) is not None
            finally:
                port.unplug()

    run(main())


def test_tcp_dropped_by_the_peer_is_reconnected() -> None:
    async def main():
        server = socket.socket()
        server.bind(("127.0.0.1", 0))
        server.listen(2)
        server.settimeout(5.0)
        port = server.getsockname()[1]
        try:
            async with open_link(LinkConfig(f"tcp:127.0.0.1:{port}", **FAST_RECONNECT)) as link:
                first, _ = await asyncio.to_thread(server.accept)
                first.close()  # the autopilot's side restarts
                second, _ = await asyncio.to_thread(server.accept)
                second.sendall(frame_bytes(peer_mav(), heartbeat(6)))
                assert await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0) is not None
                assert link.stats.reconnects == 1
                second.close()
        finally:
            server.close()

    run(main())


def test_udpin_relocks_only_after_the_peer_fell_silent() -> None:
    """A datagram from a new address is refused while the locked flight controller talks; once it has been silent
    for peer_relock_s (restarted on a new port), a frame from the flight controller locks the new address."""

    async def main():
        port = free_udp_port()
        async with open_link(LinkConfig(f"udpin:127.0.0.1:{port}", heartbeat_hz=10.0, **FAST_RECONNECT)) as link:
            old, new = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
            peer = peer_mav()
            try:
                old.sendto(frame_bytes(peer, heartbeat(1)), ("127.0.0.1", port))
                await asyncio.sleep(0.05)
                new.sendto(frame_bytes(peer, heartbeat(2)), ("127.0.0.1", port))
                await asyncio.sleep(0.05)
                assert link.stats.rx_refused_sender == 1
                await asyncio.sleep(0.4)  # the old address silent for longer than peer_relock_s
                new.sendto(frame_bytes(peer, heartbeat(3)), ("127.0.0.1", port))
                msg = await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 1.0)
                assert msg is not None and msg.system_status == 3
                new.settimeout(1.0)
                assert await asyncio.to_thread(new.recv, 65536)  # we now talk to the new address
            finally:
                old.close()
                new.close()

    run(main())

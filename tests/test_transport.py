"""Issue 14, the transport seam: the link's UDP, TCP and serial carriers are `LinkTransport`s chosen from the endpoint
in one place, each tested here on its own over real sockets and a real pty, and one injected into a link."""

from __future__ import annotations

import asyncio
import os
import socket
import tty

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.link import LinkConfig, MavlinkLink
from companion.mavlink.transport import (
    GivenTransport,
    InMemoryPair,
    LinkTransport,
    SerialPort,
    TcpClient,
    UdpConnect,
    UdpListen,
    link_transport,
    parse_endpoint,
)

FLAGS = ("datagrams", "learns_peer", "reopens", "waits_for_device")


@pytest.mark.parametrize(
    ("text", "cls", "flags"),
    [
        ("udpin:127.0.0.1:14550", UdpListen, (True, True, False, False)),
        ("udpout:127.0.0.1:14550", UdpConnect, (True, False, False, False)),
        ("tcp:127.0.0.1:5760", TcpClient, (False, False, True, False)),
        ("/dev/serial0,921600", SerialPort, (False, False, True, True)),
    ],
)
def test_each_endpoint_kind_is_one_transport_class_with_its_flags(text, cls, flags) -> None:
    t = link_transport(parse_endpoint(text))
    assert type(t) is cls and isinstance(t, LinkTransport)
    assert tuple(getattr(t, f) for f in FLAGS) == flags
    assert t.name == str(parse_endpoint(text))
    assert t.send(b"x", ("127.0.0.1", 1)) is False  # not open: refused, never raised


def test_a_plain_transport_is_not_taken_for_a_link_transport() -> None:
    pair = InMemoryPair()
    assert not isinstance(pair.a, LinkTransport)
    given = GivenTransport(pair.a, learns_peer=True)
    assert isinstance(given, LinkTransport) and given.datagrams and not given.reopens and given.name == "memory:a"


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_udp_listen_replies_only_to_the_peer_it_is_given_and_udp_connect_talks_to_its_address() -> None:
    async def main() -> None:
        port = free_port(socket.SOCK_DGRAM)
        listen = UdpListen(parse_endpoint(f"udpin:127.0.0.1:{port}"))
        connect = UdpConnect(parse_endpoint(f"udpout:127.0.0.1:{port}"))
        at_listen: list[tuple[bytes, tuple]] = []
        at_connect: list[bytes] = []
        got = asyncio.Event()

        def on_listen(data: bytes, addr: tuple) -> None:
            at_listen.append((data, addr))
            got.set()

        def on_connect(data: bytes, addr: tuple) -> None:
            at_connect.append(data)
            got.set()

        await listen.open(on_listen, lambda why: pytest.fail(why))
        await connect.open(on_connect, lambda why: pytest.fail(why))
        try:
            assert listen.send(b"nobody", None) is False  # no peer yet: nothing to reply to
            assert connect.send(b"\xfd hello", ("10.9.9.9", 9)) is True  # its own address, whatever `to` says
            await asyncio.wait_for(got.wait(), 2.0)
            data, addr = at_listen[0]
            assert data == b"\xfd hello" and addr[0] == "127.0.0.1"
            got.clear()
            assert listen.send(b"reply", addr) is True
            await asyncio.wait_for(got.wait(), 2.0)
            assert at_connect == [b"reply"]
        finally:
            listen.close()
            connect.close()
            listen.close()  # idempotent
        assert listen.send(b"x", addr) is False and connect.send(b"x", None) is False

    asyncio.run(main())


def test_tcp_client_reports_a_dropped_connection_once_and_not_its_own_close() -> None:
    async def main() -> None:
        server = socket.socket()
        server.bind(("127.0.0.1", 0))
        server.listen(2)
        server.setblocking(False)
        port = server.getsockname()[1]
        loop = asyncio.get_running_loop()
        t = TcpClient(parse_endpoint(f"tcp:127.0.0.1:{port}"))
        lost: list[str] = []
        received = bytearray()
        try:
            await t.open(lambda data, _addr: received.extend(data), lost.append)
            peer, _ = await loop.sock_accept(server)
            assert t.send(b"to the autopilot", None)
            assert await asyncio.wait_for(loop.sock_recv(peer, 100), 2.0) == b"to the autopilot"
            await loop.sock_sendall(peer, b"\xfd\x09")
            await loop.sock_sendall(peer, b"rest")  # a stream: bytes, not datagrams
            for _ in range(100):
                if len(received) >= 6:
                    break
                await asyncio.sleep(0.01)
            assert bytes(received) == b"\xfd\x09rest"
            peer.close()  # the autopilot's side goes away
            for _ in range(100):
                if lost:
                    break
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.05)
            assert lost == ["closed by the autopilot's side"]
            assert t.send(b"x", None) is False
            # reopened (as the link's reconnect loop does), then closed by our side: no loss reported
            await t.open(lambda data, _addr: None, lost.append)
            peer2, _ = await loop.sock_accept(server)
            t.close()
            await asyncio.sleep(0.05)
            assert lost == ["closed by the autopilot's side"]
            peer2.close()
        finally:
            t.close()
            server.close()

    asyncio.run(main())


def test_serial_port_reads_and_writes_a_pty_and_reports_the_cable_pulled_once(tmp_path) -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    os.set_blocking(master, False)
    path = tmp_path / "ttyFC"
    os.symlink(os.ttyname(slave), path)

    async def main() -> None:
        t = SerialPort(parse_endpoint(f"{path},921600"))
        received = bytearray()
        lost: list[str] = []
        await t.open(lambda data, addr: received.extend(data), lost.append)
        try:
            os.write(master, b"\xfd from the autopilot")
            for _ in range(100):
                if len(received) >= 20:
                    break
                await asyncio.sleep(0.01)
            assert bytes(received) == b"\xfd from the autopilot"
            assert t.send(b"to it", None) is True
            await asyncio.sleep(0.05)
            assert os.read(master, 100) == b"to it"
            os.close(master)
            os.close(slave)  # the cable comes out: EIO, then nothing more to read
            for _ in range(100):
                if lost:
                    break
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.1)  # unwatched at once: no second report, no spinning loop
            assert len(lost) == 1 and lost[0].startswith("serial read failed"), lost
            assert t.send(b"x", None) is False
        finally:
            t.close()

    asyncio.run(main())


def test_the_link_drives_an_injected_link_transport() -> None:
    """A LinkTransport handed to the link is the one it opens, sends on and closes (no socket of its own)."""

    class Recorder:
        datagrams, learns_peer, reopens, waits_for_device = True, False, False, False
        name = "recorder"

        def __init__(self) -> None:
            self.sent: list[bytes] = []
            self.receive = None
            self.closed = 0

        async def open(self, receive, lost) -> None:
            self.receive = receive

        def send(self, data: bytes, to) -> bool:
            self.sent.append(data)
            return True

        def close(self) -> None:
            self.closed += 1

    async def main() -> None:
        rec = Recorder()
        fc = mavlink.MAVLink(None, 1, 1)
        hb = fc.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3)
        async with MavlinkLink(LinkConfig("udpout:127.0.0.1:9"), transport=rec) as link:
            heard = link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0)
            rec.receive(hb.pack(fc), ("fc",))
            assert (await heard).get_srcSystem() == 1
            await asyncio.sleep(0.05)
        assert rec.sent and rec.sent[0][0] == 0xFD  # its own heartbeat, a MAVLink 2 frame
        assert rec.closed == 1

    asyncio.run(main())

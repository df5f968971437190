"""Fuzz `uam sitl` over real sockets: random bytes and mutated MAVLink frames (bit flips, truncations, wrong
CRCs, wrong lengths, bad flags, unknown message ids, huge bursts) poured into one `udpin` endpoint while a
well-behaved client on another endpoint checks that its ATTITUDE stream stays at rate, that simulation time
keeps pace with wall time, that the SITL still answers commands, and that it logs what it dropped.

Everything is seeded (`random.Random`), bounded in count and wall time, and sent to 127.0.0.1 only."""

from __future__ import annotations

import itertools
import json
import random
import re
import signal
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from sitl.endpoints import mavlink2
from sitl.loopback import Client, free_udp_port, read_log, sitl_process

SEED = 20240611
FUZZ_WALL_S = 6.0  # spans the SITL's 5 s (sim) "dropped N bad frames" report
BATCH = 12  # datagrams between two drains of the good client (keeps its receive times accurate)
BATCH_PERIOD_S = 0.004  # -> about 3000 datagrams/s besides the bursts
BURST_PERIOD_S = 1.0  # a back-to-back burst every second
BURST_DATAGRAMS = 1500
MAX_DATAGRAMS = 60_000  # hard bound on the whole run
MIN_DATAGRAMS = 5_000  # what even a slow machine sends in FUZZ_WALL_S (about 20 000 here)
ATTITUDE_ID, AUTOPILOT_VERSION_ID = 30, 148
ATTITUDE_INTERVAL_US = 20_000  # 50 Hz
FUZZ_SYSID = 200  # what intact fuzz frames claim to be (not the vehicle's 1, not the GCS's 255)
PROBE_SYSID = 254  # the clean command sent on the fuzzed link afterwards
PROBES_PER_ROUND = 8  # x 44 bytes: more than a pending frame can absorb (MAVLink 2 frame: at most 280 bytes)
UNKNOWN_MSG_ID = 0xABCDE  # not in the ardupilotmega dialect
MAV_RESULT_UNSUPPORTED = 3


def _mavlink() -> Any:
    mavutil = mavlink2()
    return mavutil.mavlink


class Frames:
    """Valid MAVLink 2 frames to mutate, encoded by pymavlink as system FUZZ_SYSID."""

    def __init__(self) -> None:
        mavlink = _mavlink()
        self.mavlink = mavlink
        self.mav = mavlink.MAVLink(None, srcSystem=FUZZ_SYSID, srcComponent=1)
        self.mav.robust_parsing = True

    def encode(self, msg: Any) -> bytes:
        return bytes(msg.pack(self.mav))

    def samples(self, rng: random.Random) -> bytes:
        """One valid frame of a kind a GCS sends; harmless when it gets through intact."""
        m = self.mavlink
        kind = rng.randrange(6)
        if kind == 0:
            msg = m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
        elif kind == 1:
            msg = m.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1)
        elif kind == 2:
            msg = m.MAVLink_command_long_message(1, 1, 31999, 0, *(rng.uniform(-1e6, 1e6) for _ in range(7)))
        elif kind == 3:
            msg = m.MAVLink_system_time_message(rng.getrandbits(64), rng.getrandbits(32))
        elif kind == 4:
            # a non-unit quaternion: the vehicle ignores it (and it is disarmed anyway)
            msg = m.MAVLink_set_attitude_target_message(0, 1, 1, 7, [2.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)
        else:
            msg = m.MAVLink_timesync_message(rng.getrandbits(40), rng.getrandbits(40))
        return self.encode(msg)

    def unknown_id(self, rng: random.Random) -> bytes:
        """A well-formed frame with a message id no dialect knows (its CRC cannot be checked)."""
        payload = rng.randbytes(rng.randrange(1, 40))
        header = struct.pack(
            "<BBBBBBBHB",
            253,
            len(payload),
            0,
            0,
            rng.randrange(256),
            FUZZ_SYSID,
            1,
            UNKNOWN_MSG_ID & 0xFFFF,
            UNKNOWN_MSG_ID >> 16,
        )
        return header + payload + rng.randbytes(2)


def _flip_bits(rng: random.Random, frame: bytes) -> bytes:
    buf = bytearray(frame)
    for _ in range(rng.randrange(1, 9)):
        i = rng.randrange(len(buf))
        buf[i] ^= 1 << rng.randrange(8)
    return bytes(buf)


def _truncate(rng: random.Random, frame: bytes) -> bytes:
    return frame[: rng.randrange(1, len(frame))]


def _wrong_crc(rng: random.Random, frame: bytes) -> bytes:
    crc = frame[-2:]
    new = crc
    while new == crc:
        new = rng.randbytes(2)
    return frame[:-2] + new


def _wrong_length(rng: random.Random, frame: bytes) -> bytes:
    buf = bytearray(frame)
    buf[1] = (buf[1] + rng.choice((-3, -1, 1, 2, 7, 100))) % 256
    return bytes(buf)


def _bad_incompat_flags(rng: random.Random, frame: bytes) -> bytes:
    buf = bytearray(frame)
    buf[2] |= 1 << rng.randrange(1, 8)  # only bit 0 (signed) is defined
    return bytes(buf)


def _signed_flag_no_signature(rng: random.Random, frame: bytes) -> bytes:
    buf = bytearray(frame)
    buf[2] |= 1  # claims a 13-byte signature block that is not there
    return bytes(buf)


@dataclass
class Fuzzer:
    """Builds seeded fuzz datagrams and counts them by kind."""

    rng: random.Random
    frames: Frames = field(default_factory=Frames)
    sent: dict[str, int] = field(default_factory=dict)

    def datagram(self) -> bytes:
        rng = self.rng
        f = self.frames
        r = rng.random()
        mutations: list[tuple[str, Callable[[random.Random, bytes], bytes]]] = [
            ("bit flips", _flip_bits),
            ("truncated", _truncate),
            ("wrong crc", _wrong_crc),
            ("wrong length", _wrong_length),
            ("bad incompat flags", _bad_incompat_flags),
            ("signed flag, no signature", _signed_flag_no_signature),
        ]
        if r < 0.15:
            kind, data = "random bytes", rng.randbytes(rng.randrange(1, 300))
        elif r < 0.20:
            # random bytes sprinkled with MAVLink 2 / 1 start markers: many false frame starts
            buf = bytearray(rng.randbytes(rng.randrange(20, 600)))
            for _ in range(len(buf) // 16):
                buf[rng.randrange(len(buf))] = rng.choice((0xFD, 0xFE))
            kind, data = "random with markers", bytes(buf)
        elif r < 0.70:
            name, mutate = rng.choice(mutations)
            kind, data = name, mutate(rng, f.samples(rng))
        elif r < 0.80:
            kind, data = "unknown id", f.unknown_id(rng)
        elif r < 0.93:
            # garbage, then truncated and broken frames, then an intact frame in one datagram: the parser must
            # resynchronise inside a datagram
            parts = [rng.randbytes(rng.randrange(0, 30)), _truncate(rng, f.samples(rng))]
            parts += [_wrong_crc(rng, f.samples(rng)), f.samples(rng)]
            kind, data = "mixed", b"".join(parts)
        elif r < 0.99:
            kind, data = "intact", f.samples(rng)
        else:
            kind, data = "huge", rng.randbytes(rng.randrange(8_000, 60_000))
        self.sent[kind] = self.sent.get(kind, 0) + 1
        return data


@dataclass
class Stream:
    """ATTITUDE samples the good client received: (wall s, time_boot_ms)."""

    samples: list[tuple[float, int]] = field(default_factory=list)

    def drain(self, c: Client) -> None:
        for _ in range(500):  # bounded: far more than arrive between two drains
            msg = c.conn.recv_match(blocking=False)
            if msg is None:
                return
            if msg.get_type() == "ATTITUDE" and msg.get_srcComponent() == 1:
                self.samples.append((time.monotonic(), int(msg.time_boot_ms)))

    def between(self, wall0: float, wall1: float) -> list[tuple[float, int]]:
        return [s for s in self.samples if wall0 <= s[0] <= wall1]


def _wait_frame(sock: socket.socket, parser: Any, timeout_s: float, cond: Callable[[Any], bool]) -> Any:
    """The first frame the SITL sent to the raw socket that satisfies `cond`, or None after `timeout_s`."""
    end = time.monotonic() + timeout_s
    for _ in range(100_000):  # bounded: the socket may still hold thousands of answers to the fuzz frames
        left = end - time.monotonic()
        if left <= 0.0:
            return None
        sock.settimeout(left)
        try:
            data = sock.recv(65536)
        except TimeoutError:
            return None
        for m in parser.parse_buffer(data) or []:
            if cond(m):
                return m
    return None


def _request_attitude(c: Client) -> None:
    """SET_MESSAGE_INTERVAL for ATTITUDE, repeated until acknowledged (the SITL may still be starting)."""
    for _ in range(10):
        c.heartbeat()
        ack = c.command(511, ATTITUDE_ID, ATTITUDE_INTERVAL_US, timeout_s=1.0)
        if ack is not None:
            assert ack.result == 0
            return
    raise AssertionError("the SITL never acknowledged SET_MESSAGE_INTERVAL")


def test_fuzzed_link_does_not_disturb_the_stream_the_clock_or_the_commands():
    rng = random.Random(SEED)
    good_port, fuzz_port = free_udp_port(), free_udp_port()
    args = ["--mavlink", f"udpin:127.0.0.1:{good_port}", "--mavlink", f"udpin:127.0.0.1:{fuzz_port}"]
    with sitl_process([*args, "--speedup", "1"], startup_s=1.0) as proc:
        c = Client(good_port)
        fuzz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            _request_attitude(c)
            stream = Stream()
            settle_end = time.monotonic() + 0.5
            while time.monotonic() < settle_end:
                stream.drain(c)
                time.sleep(0.005)

            fuzzer = Fuzzer(rng)
            wall0 = time.monotonic()
            next_burst = wall0 + 0.5
            n_sent = 0
            while time.monotonic() - wall0 < FUZZ_WALL_S and n_sent < MAX_DATAGRAMS:
                count = BATCH
                if time.monotonic() >= next_burst:
                    count, next_burst = BURST_DATAGRAMS, next_burst + BURST_PERIOD_S
                for _ in range(count):
                    fuzz.sendto(fuzzer.datagram(), ("127.0.0.1", fuzz_port))
                    n_sent += 1
                    if count > BATCH and n_sent % 100 == 0:
                        stream.drain(c)
                stream.drain(c)
                time.sleep(BATCH_PERIOD_S)
            wall1 = time.monotonic()

            # 1. the stream stayed at rate in simulation time: every 20 ms exactly, none lost
            window = stream.between(wall0, wall1)
            stamps = [ms for _, ms in window]
            assert len(stamps) > 0.9 * FUZZ_WALL_S * 50, (len(stamps), fuzzer.sent)
            steps = {b - a for a, b in itertools.pairwise(stamps)}
            assert steps == {ATTITUDE_INTERVAL_US // 1000}, sorted(steps)[:10]
            # 2. ... and simulation time kept pace with wall time (--speedup 1), with no stall on the way
            sim_s = (stamps[-1] - stamps[0]) / 1000.0
            wall_s = window[-1][0] - window[0][0]
            # (a loaded host may hold the SITL back a little: the bound is about stalls, not pace to the percent)
            assert 0.85 < sim_s / wall_s < 1.15, (sim_s, wall_s)
            gaps = [b[0] - a[0] for a, b in itertools.pairwise(window)]
            assert max(gaps) < 0.25, max(gaps)
            assert n_sent > MIN_DATAGRAMS, n_sent  # the flood was real
            assert fuzzer.sent.get("huge", 0) > 10 and fuzzer.sent.get("intact", 0) > 100, fuzzer.sent

            # 3. still alive and answering, on the good link and on the fuzzed one
            assert proc.poll() is None
            ack = c.command(512, AUTOPILOT_VERSION_ID)  # MAV_CMD_REQUEST_MESSAGE
            assert ack is not None and ack.result == 0
            assert c.wait("AUTOPILOT_VERSION", 2.0) is not None
            # the fuzzed link still parses a clean command once the garbage stops. pymavlink parses a UDP link as
            # one byte stream, as autopilots do: a truncated frame left pending absorbs up to 280 bytes of what
            # follows, so the probe goes out PROBES_PER_ROUND times back to back (more than 280 bytes)
            parser = _mavlink().MAVLink(None)
            parser.robust_parsing = True
            probe = Frames()
            probe.mav.srcSystem = PROBE_SYSID
            probe_cmd = probe.encode(probe.mavlink.MAVLink_command_long_message(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0))
            # up to 10 rounds of 2 s: the simulator first drains what the flood left in its socket buffer (5
            # rounds of 1 s went unanswered once, with the suite beside two busy loops on 2 cores); the claim is
            # that a clean command is parsed after the garbage, not how fast
            ack = None
            for _ in range(10):
                for _ in range(PROBES_PER_ROUND):
                    fuzz.sendto(probe_cmd, ("127.0.0.1", fuzz_port))
                ack = _wait_frame(
                    fuzz,
                    parser,
                    2.0,
                    lambda m: m.get_type() == "COMMAND_ACK" and m.command == 31999 and m.target_system == PROBE_SYSID,
                )
                if ack is not None:
                    break
            assert ack is not None and ack.result == MAV_RESULT_UNSUPPORTED
        finally:
            fuzz.close()
            c.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        log = read_log(proc)

    # 4. the log reports the dropped frames on the fuzzed link only, and no traceback
    assert "Traceback" not in log, log[-3000:]
    fuzz_name = re.escape(f"udpin:127.0.0.1:{fuzz_port}")
    good_name = re.escape(f"udpin:127.0.0.1:{good_port}")
    periodic = [int(n) for n in re.findall(rf"link 1 \({fuzz_name}\): dropped (\d+) bad frames", log)]
    assert periodic and periodic[0] > 1000, log[-3000:]
    assert periodic == sorted(periodic)
    assert not re.search(rf"\({good_name}\): dropped", log)
    final = re.search(rf"link {fuzz_name}: rx (\d+), tx \d+, bad (\d+)", log)
    assert final is not None, log[-3000:]
    rx, bad = int(final.group(1)), int(final.group(2))
    assert bad >= periodic[-1]
    assert rx > 100  # the intact frames amid the garbage were parsed (resynchronisation)
    good_final = re.search(rf"link {good_name}: rx \d+, tx \d+, bad (\d+)", log)
    assert good_final is not None and int(good_final.group(1)) == 0


def test_bad_frames_are_counted_by_kind():
    """500 frames that differ only in a wrong CRC are one kind of bad frame, counted as such."""
    rng = random.Random(SEED)
    frames = Frames()
    heartbeat = frames.encode(frames.mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    n = 500
    port = free_udp_port()
    with sitl_process(["--mavlink", f"udpin:127.0.0.1:{port}", "--speedup", "1", "--json"], startup_s=1.0) as proc:
        c = Client(port)  # on the same endpoint, only to know the SITL is listening before the frames go out
        _request_attitude(c)
        c.close()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for i in range(n):
                s.sendto(_wrong_crc(rng, heartbeat), ("127.0.0.1", port))
                if i % 10 == 9:
                    # 1000 frames a second: the socket's buffer (about 270 datagrams) holds a 0.25 s stall of a
                    # simulator on a loaded host, so every frame arrives
                    time.sleep(0.01)
        time.sleep(2.0)  # the simulator reads what is left in its socket before the SIGTERM
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        log = read_log(proc)
    summary = json.loads(log[log.index("\n{") + 1 :])
    link = summary["links"][f"udpin:127.0.0.1:{port}"]
    assert link["rx_bad"] == n
    reasons = link["bad_reasons"]
    assert len(reasons) == 1, f"{len(reasons)} distinct reasons, e.g. {list(reasons)[:3]}"
    ((reason, count),) = reasons.items()
    assert "crc" in reason.lower() and count == n

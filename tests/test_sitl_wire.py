"""`uam sitl` over real MAVLink bytes on loopback: streams, modes, arming, attitude following,
timeout failsafe, servo, parameters, endpoints, signing. The SITL runs as its own process."""

import itertools
import math
import os
import pty
import signal
import time

import pytest

from companion.control.frames import euler_from_quat, quat_from_euler
from sitl.loopback import Client, Flight, free_tcp_port, free_udp_port, read_log, sitl_process

DEG = math.pi / 180.0
LOCKSTEP = ["--lockstep", "--arming-settle-s", "1"]


def until_served(c: Client, timeout_s: float = 30.0) -> None:
    """HEARTBEATs until the SITL answers: a udpin SITL learns the client's address from its first datagram, and
    one sent before the process has bound its port (a loaded 2-core machine takes seconds to start it) is lost.
    Heartbeats only (no setpoint): the lockstep clock then moves paced, after its guard."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        c.heartbeat()
        if c.recv(0.2) is not None:
            return
    raise AssertionError("the SITL never answered")


def start_streams(c: Client) -> None:
    for msg_id, interval in ((30, 10000), (31, 20000), (32, 20000), (1, 500000), (36, 100000), (83, 40000)):
        ack = c.set_interval(msg_id, interval)
        assert ack is not None and ack.result == 0


@pytest.fixture
def lockstep_sitl():
    port = free_udp_port()
    with sitl_process(["--mavlink", f"udpin:127.0.0.1:{port}", *LOCKSTEP], startup_s=1.0) as proc:
        c = Client(port)
        until_served(c)
        c.attitude_target((1, 0, 0, 0), 0.0)
        yield proc, c
        c.close()


def test_streams_follow_set_message_interval(lockstep_sitl):
    _, c = lockstep_sitl
    f = Flight(c)
    assert f.wait("HEARTBEAT") is not None
    start_streams(c)
    f.run(0.5)
    t0 = f.sim_s()
    f.run(5.0)
    span = f.sim_s() - t0
    for mtype, hz in (("ATTITUDE", 100), ("ATTITUDE_QUATERNION", 50), ("SERVO_OUTPUT_RAW", 10), ("SYS_STATUS", 2)):
        n = len(f.messages(mtype, t0))
        assert n == pytest.approx(hz * span, rel=0.1), (mtype, n, span)
    # LOCAL_POSITION_NED appears once the position source is up (5 s after boot by default)
    assert len(f.messages("LOCAL_POSITION_NED", t0)) > 0
    # the time fields carry simulation time: ATTITUDE stamps step 10 ms exactly
    stamps = [m.time_boot_ms for _, m in f.messages("ATTITUDE", t0)]
    steps = {b - a for a, b in itertools.pairwise(stamps)}
    assert steps == {10}


def test_no_streams_before_request_then_heartbeat_values(lockstep_sitl):
    _, c = lockstep_sitl
    f = Flight(c)
    f.run(2.0)
    kinds = {m.get_type() for _, m in f.log if m.get_srcComponent() == 1}
    assert "ATTITUDE" not in kinds and "LOCAL_POSITION_NED" not in kinds
    hb = [m for _, m in f.log if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    assert hb and hb[-1].type == 2 and hb[-1].autopilot == 3


def test_arm_mode_flight_step_timeout_servo(lockstep_sitl):
    _, c = lockstep_sitl
    start_streams(c)
    f = Flight(c)
    ack = c.command(176, 1, 20)  # DO_SET_MODE GUIDED_NOGPS
    assert ack.result == 0
    hb = f.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and m.custom_mode == 20)
    assert hb is not None and hb.base_mode == 89
    c.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8.0, 6)
    pv = f.wait("PARAM_VALUE", lambda m: m.param_id == "GUID_OPTIONS")
    assert pv is not None and pv.param_value == 8.0 and pv.param_type == 6
    f.run(1.2)  # past the arming settle time
    ack = c.command(400, 1)
    assert ack is not None and ack.result == 0
    # spool: motors stay at 1000 us for 2 s after arming
    f.thrust = 0.6
    t_arm = f.sim_s()
    f.run(1.5)
    early = [m for t, m in f.messages("SERVO_OUTPUT_RAW", t_arm + 0.1)]
    assert early and all(m.servo1_raw == 1000 for m in early)
    # take off and climb to ~2.5 m, then hold altitude on a climb-rate loop
    end = time.monotonic() + 60
    while f.alt_m < 2.5 and time.monotonic() < end:
        f.tick()
    assert f.alt_m >= 2.5
    f.run(3.0, hold_climb_m_s=0.0)
    hb = [m for _, m in f.messages("HEARTBEAT") if m.get_srcComponent() == 1][-1]
    assert hb.base_mode == 209 and hb.system_status == 4
    # pitch step of -10 deg (MAVLink pitch; nose down)
    f.q = quat_from_euler((0.0, -10 * DEG, 0.0))
    t_step = f.sim_s()
    f.run(1.5, hold_climb_m_s=0.0)
    pitch = [(t, m.pitch) for t, m in f.messages("ATTITUDE", t_step)]
    t90 = next(t for t, p in pitch if p <= -9 * DEG) - t_step
    assert 0.2 < t90 < 0.5, t90
    assert min(p for _, p in pitch) > -10.8 * DEG  # overshoot below 8 %
    assert pitch[-1][1] == pytest.approx(-10 * DEG, abs=0.5 * DEG)
    # back level, then the servo
    f.q = (1.0, 0.0, 0.0, 0.0)
    f.run(1.0, hold_climb_m_s=0.0)
    ack = c.command(183, 9, 1900)
    assert ack.result == 0
    t_servo = f.sim_s()
    f.run(0.3, hold_climb_m_s=0.0)
    servo = [m.servo9_raw for _, m in f.messages("SERVO_OUTPUT_RAW", t_servo)]
    assert servo and servo[-1] == 1900
    # timeout: roll +5 deg, then only non-unit quaternions (ignored, and they do not refresh the timeout)
    f.q = quat_from_euler((5 * DEG, 0.0, 0.0))
    f.run(1.0, hold_climb_m_s=0.0)
    f.q = tuple(2.0 * x for x in f.q)
    t_last = f.sim_s()
    f.run(4.0)
    targets = [(t - t_last, euler_from_quat(tuple(m.q))[0]) for t, m in f.messages("ATTITUDE_TARGET", t_last)]
    before = [r for dt, r in targets if dt < 2.8]
    after = [r for dt, r in targets if dt > 3.5]
    assert before and all(r == pytest.approx(5 * DEG, abs=0.5 * DEG) for r in before)
    assert after and all(abs(r) < 1 * DEG for r in after)
    alts = [-m.z for t, m in f.messages("LOCAL_POSITION_NED", t_last + 3.0)]
    assert alts and max(alts) - min(alts) < 0.3  # ArduPilot holds altitude itself after the timeout


def test_commands_and_parameters(lockstep_sitl):
    _, c = lockstep_sitl
    assert c.command(31999).result == 3  # unknown -> UNSUPPORTED
    c.mav.param_request_read_send(1, 1, b"GUID_TIMEOUT", -1)
    pv = c.wait("PARAM_VALUE", 5.0, lambda m: m.param_id == "GUID_TIMEOUT")
    assert pv.param_value == pytest.approx(3.0) and pv.param_type == 9
    c.mav.param_request_list_send(1, 1)
    seen = {}
    f = Flight(c)
    end = time.monotonic() + 30
    while time.monotonic() < end:
        f.tick()
        for _, m in f.messages("PARAM_VALUE"):
            seen[m.param_index] = m
        if seen and len(seen) == next(iter(seen.values())).param_count:
            break
    count = next(iter(seen.values())).param_count
    assert len(seen) == count > 20
    assert {"GUID_OPTIONS", "GUID_TIMEOUT", "MOT_THST_HOVER", "SERVO9_FUNCTION"} <= {m.param_id for m in seen.values()}


def test_arming_refused_before_settle_and_sigterm_stops_cleanly():
    port = free_udp_port()
    with sitl_process(["--mavlink", f"udpin:127.0.0.1:{port}", "--speedup", "1"], startup_s=1.0) as proc:
        c = Client(port)
        until_served(c)
        ack = c.command(400, 1)
        assert ack is not None and ack.result == 4
        assert c.wait("STATUSTEXT", 2.0, lambda m: "Accels inconsistent" in m.text) is not None
        c.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert "stopped at sim time" in read_log(proc)


def test_tcp_and_serial_endpoints_serve_at_once():
    tcp = free_tcp_port()
    master, slave = pty.openpty()
    dev = os.ttyname(slave)
    args = ["--mavlink", f"tcpin:127.0.0.1:{tcp}", "--mavlink", f"{dev},921600", "--speedup", "2"]
    with sitl_process(args, startup_s=1.0):
        from sitl.endpoints import mavlink2

        mavutil = mavlink2()
        t = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp}", source_system=255)
        hb = t.recv_match(type="HEARTBEAT", blocking=True, timeout=10, condition="HEARTBEAT.autopilot == 3")
        assert hb is not None and hb.get_srcComponent() == 1
        t.close()
        buf = b""
        end = time.monotonic() + 10
        parser = mavutil.mavlink.MAVLink(None)
        got = None
        while time.monotonic() < end and got is None:
            buf = os.read(master, 4096)
            for m in parser.parse_buffer(buf) or []:
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    got = m
        assert got is not None and got.type == 2
    os.close(master)
    os.close(slave)


def test_require_signing(tmp_path):
    key = bytes(range(1, 33))
    (tmp_path / "key").write_bytes(key)
    (tmp_path / "key").chmod(0o600)  # the SITL refuses a key file others may read
    port = free_udp_port()
    args = [
        "--mavlink",
        f"udpin:127.0.0.1:{port}",
        "--speedup",
        "1",
        "--signing-key",
        str(tmp_path / "key"),
        "--require-signing",
        "--arming-settle-s",
        "0",
    ]
    with sitl_process(args, startup_s=1.0):
        plain = Client(port)
        plain.heartbeat()
        assert plain.command(176, 1, 20, timeout_s=1.5) is None  # unsigned command: no answer
        plain.close()
        signed = Client(port, signing_key=key)
        until_served(signed)
        ack = signed.command(176, 1, 20)
        assert ack is not None and ack.result == 0
        signed.close()


def test_px4_offboard_needs_a_setpoint_stream():
    port = free_udp_port()
    with sitl_process(["--mavlink", f"udpin:127.0.0.1:{port}", "--flavor", "px4", *LOCKSTEP], startup_s=1.0):
        c = Client(port)
        until_served(c)
        f = Flight(c)
        hb = f.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1)
        assert hb.autopilot == 12
        offboard = 6 << 16
        ack = c.command(176, 1, 6)  # no stream yet
        assert ack is not None and ack.result != 0
        f.run(1.5)  # PX4 streams ATTITUDE by default: one setpoint per sample
        ack = c.command(176, 1, 6)
        assert ack is not None and ack.result == 0
        hb = f.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and m.custom_mode == offboard)
        assert hb is not None
        c.close()


def test_a_companion_on_the_vehicles_own_system_id_is_served(lockstep_sitl):
    """The companion computer is 1/191 (MAV_COMP_ID_ONBOARD_COMPUTER on the vehicle's system): not an echo."""
    proc, _ = lockstep_sitl
    port = int(proc.args[proc.args.index("--mavlink") + 1].rsplit(":", 1)[1])
    companion = Client(port, system=1, component=191)
    try:
        companion.heartbeat()
        ack = companion.command(31999)
        assert ack is not None and ack.result == 3
        assert (ack.target_system, ack.target_component) == (1, 191)
    finally:
        companion.close()


def _scripted_lockstep_flight() -> list[tuple]:
    port = free_udp_port()
    with sitl_process(["--mavlink", f"udpin:127.0.0.1:{port}", *LOCKSTEP], startup_s=1.0):
        c = Client(port)
        try:
            c.heartbeat()
            f = Flight(c)
            assert f.wait("HEARTBEAT") is not None
            start_streams(c)
            assert c.command(176, 1, 20).result == 0
            c.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8.0, 6)
            assert f.wait("PARAM_VALUE", lambda m: m.param_id == "GUID_OPTIONS") is not None
            f.run(1.2)
            assert c.command(400, 1).result == 0
            f.thrust = 0.5
            f.run(4.0)
            f.q = quat_from_euler((3 * DEG, -5 * DEG, 0.0))
            f.run(1.0)
        finally:
            c.close()
    return [(m.time_boot_ms, m.roll, m.pitch, m.yaw, m.rollspeed) for _, m in f.messages("ATTITUDE")]


def test_lockstep_runs_are_identical():
    a, b = _scripted_lockstep_flight(), _scripted_lockstep_flight()
    assert len(a) > 400
    assert a[-1][2] < -3 * DEG  # it flew the pitch command
    n = min(len(a), len(b))  # the runs end where the client stopped; the overlap must agree exactly
    assert n > 0.95 * max(len(a), len(b))
    assert a[:n] == b[:n]

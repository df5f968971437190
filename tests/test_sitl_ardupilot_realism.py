"""The ArduPilot flavour's realism options over real MAVLink bytes (`uam sitl` as its own process, lockstep):
GUIDED / LOITER flying (NAV_TAKEOFF, position hold, a pilot's RC throttle, hand-over and take-back), battery
sag with ArduPilot's voltage compensation, the spool-up timing, the pre-arm window, a vehicle without a
position source, and ATC_ANGLE_BOOST.

Pacing: `Flight` answers every ATTITUDE with one SET_ATTITUDE_TARGET (the lockstep clock). Where the
autopilot must fly by itself (GUIDED's position controller, LOITER), the setpoints carry the throttle-ignore
bit (type_mask 64), which ArduPilot drops: they pace the clock and command nothing.
"""

import math
import statistics

import pytest

from companion.control.frames import quat_from_euler
from sitl.loopback import Client, Flight, free_udp_port, sitl_process

DEG = math.pi / 180.0
PACE_ONLY = 7 | 64  # body rates and throttle ignored: ArduPilot drops the message
GUIDED, LOITER, GUIDED_NOGPS = 4, 5, 20


def _start(c: Client, intervals: tuple[tuple[int, int], ...]) -> None:
    for msg_id, interval in intervals:
        ack = c.set_interval(msg_id, interval)
        assert ack is not None and ack.result == 0


STREAMS = ((30, 10000), (32, 20000), (36, 20000), (83, 40000), (1, 500000), (147, 500000))


@pytest.fixture
def sitl(tmp_path):
    """Start `uam sitl --lockstep` with an optional autopilot section; yields (Client, Flight)."""
    started = []

    def start(autopilot: str = "{}", settle_s: float | None = 1.0):
        port = free_udp_port()
        cfg = tmp_path / "sitl.yaml"
        cfg.write_text(f"autopilot: {autopilot}\n")
        args = ["--config", str(cfg), "--mavlink", f"udpin:127.0.0.1:{port}", "--lockstep"]
        if settle_s is not None:
            args += ["--arming-settle-s", str(settle_s)]
        cm = sitl_process(args, startup_s=1.0)
        cm.__enter__()
        c = Client(port)
        started.append((cm, c))
        c.heartbeat()
        f = Flight(c)
        f.type_mask = PACE_ONLY
        assert f.wait("HEARTBEAT", timeout_s=30.0) is not None  # it re-sends while the SITL is starting
        return c, f

    yield start
    for cm, c in started:
        c.close()
        cm.__exit__(None, None, None)


def _rc_throttle(c: Client, pwm: int) -> None:
    """A pilot's throttle stick through RC_CHANNELS_OVERRIDE (65535: channel left alone)."""
    keep = 65535
    c.mav.rc_channels_override_send(1, 1, keep, keep, pwm, keep, keep, keep, keep, keep)


def _fly_with_stick(f: Flight, c: Client, pwm: int, seconds: float) -> None:
    end = f.sim_s() + seconds
    while f.sim_s() < end:
        _rc_throttle(c, pwm)
        f.run(0.25)


def _mode(c: Client, f: Flight, mode: int) -> None:
    assert c.command(176, 1, mode).result == 0
    assert f.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and m.custom_mode == mode) is not None


def _ned(f: Flight, since_s: float) -> list[tuple[float, float, float]]:
    return [(m.x, m.y, -m.z) for _, m in f.messages("LOCAL_POSITION_NED", since_s)]


def test_guided_nav_takeoff_holds_position_then_attitude_targets_apply_in_guided(sitl):
    c, f = sitl()
    _start(c, STREAMS)
    f.run(5.5)  # the position source comes up 5 s after boot
    _mode(c, f, GUIDED)
    assert c.command(22, 0, 0, 0, 0, 0, 0, 3.0).result == 4  # NAV_TAKEOFF disarmed: FAILED
    assert c.command(400, 1).result == 0
    assert c.command(22, 0, 0, 0, 0, 0, 0, 3.0).result == 0  # armed in GUIDED: ACCEPTED
    ground = _ned(f, 0.0)[-1][2]  # home is where it armed (the EKF origin sits lower, at the ground)
    t0 = f.sim_s()
    f.run(12.0)
    held = _ned(f, t0 + 8.0)
    assert held and all(a - ground == pytest.approx(3.0, abs=0.15) for _, _, a in held)
    assert max(math.hypot(n, e) for n, e, _ in held) < 0.5  # position hold, no drift
    assert c.command(22, 0, 0, 0, 0, 0, 0, 5.0).result == 4  # airborne: no second takeoff
    # SET_ATTITUDE_TARGET in GUIDED: the attitude follows (thrust 0.5 = hold the climb rate at 0)
    f.type_mask, f.q, f.thrust = 7, quat_from_euler((0.0, -10 * DEG, 0.0)), 0.5
    t1 = f.sim_s()
    f.run(1.5)
    pitch = [m.pitch for _, m in f.messages("ATTITUDE", t1 + 1.0)]
    assert pitch and all(p == pytest.approx(-10 * DEG, abs=1 * DEG) for p in pitch)


def test_loiter_pilot_takeoff_hand_over_to_guided_nogps_and_take_back(sitl):
    c, f = sitl()
    _start(c, STREAMS)
    f.run(5.5)
    _mode(c, f, LOITER)
    assert c.command(400, 1).result == 0
    ground = _ned(f, 0.0)[-1][2]
    t0 = f.sim_s()
    f.run(4.0)  # no RC: sticks centred, ArduPilot does not climb by itself in LOITER
    assert max(a for _, _, a in _ned(f, t0)) - ground < 0.05
    _fly_with_stick(f, c, 1800, 8.0)  # the pilot raises the throttle: 1800 us -> +2.1 m/s once spooled
    assert f.alt_m - ground > 3.0
    _fly_with_stick(f, c, 1500, 4.0)  # centred: hold altitude and position
    t1 = f.sim_s()
    _fly_with_stick(f, c, 1500, 2.0)
    held = _ned(f, t1)
    assert max(a for _, _, a in held) - min(a for _, _, a in held) < 0.15
    alt_hold = held[-1][2]
    # hand-over: GUIDED_NOGPS, the companion's attitude targets fly it (climb-rate hold, nose down 5 deg)
    _mode(c, f, GUIDED_NOGPS)
    f.type_mask, f.q, f.thrust = 7, quat_from_euler((0.0, -5 * DEG, 0.0)), 0.5
    t2 = f.sim_s()
    f.run(2.0)
    pitch = [m.pitch for _, m in f.messages("ATTITUDE", t2 + 1.0)]
    assert pitch and all(p == pytest.approx(-5 * DEG, abs=1 * DEG) for p in pitch)
    moved = _ned(f, t2)
    assert moved[-1][0] - moved[0][0] > 0.3  # nose down: it flies north
    # take back: LOITER stops it and holds where it is, at the altitude it has
    f.type_mask = PACE_ONLY
    _mode(c, f, LOITER)
    t3 = f.sim_s()
    f.run(6.0)
    vel = [(m.vx, m.vy, m.vz) for _, m in f.messages("LOCAL_POSITION_NED", t3 + 4.0)]
    assert vel and all(math.hypot(*v) < 0.2 for v in vel)
    assert _ned(f, t3 + 4.0)[-1][2] == pytest.approx(alt_hold, abs=0.5)
    hb = [m for _, m in f.messages("HEARTBEAT") if m.get_srcComponent() == 1][-1]
    assert hb.custom_mode == LOITER and hb.system_status == 4


def _mean_thrust(f: Flight, t_from: float, t_to: float) -> float:
    return statistics.fmean(m.thrust for t, m in f.messages("ATTITUDE_TARGET", t_from) if t < t_to)


def test_battery_sag_and_voltage_compensation_lower_the_hover_throttle(sitl):
    """With `battery.sag` on, the pack sags (0.42 V at once, 0.66 V more over ~10 s at the x680's 28 A hover);
    ArduPilot's compensation (MOT_BAT_VOLT_MAX 12.6 / MIN 9.9 as SITL runs, resting voltage, lift_max) raises
    the motor output for a given throttle, so the throttle that hovers falls: 3.2 % from a hover calibration
    3-5 s into the hold to 10 s later (in process: 0.348 -> 0.337)."""
    c, f = sitl("{battery: {sag: true}}")
    _start(c, STREAMS)
    f.run(1.2)
    _mode(c, f, GUIDED_NOGPS)
    assert c.command(400, 1).result == 0
    f.type_mask, f.thrust = 7, 0.8  # climb-rate mode: 0.8 = +1.5 m/s
    f.run(4.5)
    f.thrust = 0.5  # hold: ArduPilot's z controller finds the hover throttle
    t0 = f.sim_s()
    f.run(16.0)
    calibrated = _mean_thrust(f, t0 + 3.0, t0 + 5.0)
    later = _mean_thrust(f, t0 + 13.0, t0 + 15.0)
    fall = 1.0 - later / calibrated
    assert 0.02 < fall < 0.05, (calibrated, later)
    volts = [m.voltage_battery for t, m in f.messages("SYS_STATUS", t0)]
    assert volts and volts[-1] < 11.8e3 and volts[0] > volts[-1]
    cells = [m.voltages[0] for t, m in f.messages("BATTERY_STATUS", t0)]
    assert cells and abs(cells[-1] - volts[-1]) < 60
    assert c.command(512, 147).result == 0  # REQUEST_MESSAGE BATTERY_STATUS


def test_spool_up_timing_as_the_capture(sitl):
    """Capture: 2.0 s at 1000 us and ATTITUDE_TARGET.thrust 0 after the ARM ACK, then the spool ramp, the
    commanded thrust out by 2.57 s. Here: MOT_SPOOL_TIME 0.5 s after the 2 s arming delay."""
    c, f = sitl()
    _start(c, ((36, 10000), (83, 10000), (30, 10000)))
    f.run(1.2)
    _mode(c, f, GUIDED_NOGPS)
    f.type_mask, f.thrust = 7, 0.6
    assert c.command(400, 1).result == 0
    t_arm = f.sim_s()
    f.run(3.0)
    servo = [(t - t_arm, m.servo1_raw) for t, m in f.messages("SERVO_OUTPUT_RAW", t_arm)]
    first_pwm = next(t for t, pwm in servo if pwm > 1000)
    assert all(pwm == 1000 for t, pwm in servo if t < 1.95)
    assert 1.95 <= first_pwm <= 2.1
    target = [(t - t_arm, m.thrust) for t, m in f.messages("ATTITUDE_TARGET", t_arm)]
    first_thrust = next(t for t, th in target if th > 0.0)
    assert 2.45 <= first_thrust <= 2.65


def test_arming_refused_for_15_s_after_boot(sitl):
    """As the capture: ACK 4 (FAILED) and STATUSTEXT severity 2 "Arm: Accels inconsistent" until the sensors
    settle, 15 s after boot by default; then ACK 0."""
    c, f = sitl(settle_s=None)
    f.run(14.5 - f.sim_s())
    ack = c.command(400, 1)
    assert ack is not None and ack.result == 4
    text = f.wait("STATUSTEXT", lambda m: "Arm:" in m.text)
    assert text is not None and text.text == "Arm: Accels inconsistent" and text.severity == 2
    f.run(15.2 - f.sim_s())
    assert c.command(400, 1).result == 0


def test_no_position_source_local_position_accepted_never_sent(sitl):
    c, f = sitl("{position_source: false}")
    # LOCAL_POSITION_NED interval: ACCEPTED. ATTITUDE at the 100 Hz lockstep period: the pilot sends a setpoint per
    # sample, so a slower stream would leave the SITL waiting for it each other period (8 s took 21 s of wall time)
    _start(c, ((32, 20000), (30, 10000)))
    f.run(8.0)  # well past the default position-source delay
    assert not f.messages("LOCAL_POSITION_NED") and f.messages("ATTITUDE")
    _mode(c, f, GUIDED)  # disarmed: a position mode may be entered, not armed in
    assert c.command(400, 1).result == 4
    assert f.wait("STATUSTEXT", lambda m: m.text == "Arm: Need Position Estimate") is not None
    _mode(c, f, GUIDED_NOGPS)
    assert c.command(400, 1).result == 0


def _mean_pwm(f: Flight, since_s: float) -> float:
    msgs = [m for _, m in f.messages("SERVO_OUTPUT_RAW", since_s)]
    return statistics.fmean((m.servo1_raw + m.servo2_raw + m.servo3_raw + m.servo4_raw) / 4 for m in msgs)


def test_atc_angle_boost_readable_and_divides_thrust_by_the_lean(sitl):
    c, f = sitl("{param_values: {GUID_OPTIONS: 8}}")
    _start(c, ((30, 10000), (36, 20000), (32, 20000)))
    c.mav.param_request_read_send(1, 1, b"ATC_ANGLE_BOOST", -1)
    pv = f.wait("PARAM_VALUE", lambda m: m.param_id == "ATC_ANGLE_BOOST")
    assert pv is not None and pv.param_value == 1.0 and pv.param_type == 2  # INT8, default 1
    f.run(1.2)
    _mode(c, f, GUIDED_NOGPS)
    assert c.command(400, 1).result == 0
    f.type_mask, f.thrust = 7, 0.6  # GUID_OPTIONS 8: thrust is thrust
    f.run(3.2)
    f.run(1.5, hold_climb_m_s=0.0, hover=0.39)
    tilt = quat_from_euler((0.0, -20 * DEG, 0.0))

    def tilted_pwm() -> float:
        f.q, f.thrust = tilt, 0.39
        t = f.sim_s()
        f.run(0.8)
        pwm = _mean_pwm(f, t + 0.4)
        f.q = (1.0, 0.0, 0.0, 0.0)
        f.run(1.5, hold_climb_m_s=0.0, hover=0.39)
        return pwm

    boosted = tilted_pwm()
    c.mav.param_set_send(1, 1, b"ATC_ANGLE_BOOST", 0.0, 2)
    assert f.wait("PARAM_VALUE", lambda m: m.param_id == "ATC_ANGLE_BOOST" and m.param_value == 0.0) is not None
    plain = tilted_pwm()
    # 0.39 / cos(20 deg) = 0.415 of full thrust against 0.39: about 25 us more on every motor
    assert boosted - plain > 12.0, (boosted, plain)

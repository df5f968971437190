"""Arm servo: calibration agreeing with the SITL, limits, rate limit, send decisions and the backends."""

import itertools
import math
import sys

import pytest

from companion.control.params import from_mapping
from companion.servo import (
    MODE1_AI,
    MODE1_RESTART,
    MODE1_SLEEP,
    ArmServo,
    BackendUnavailableError,
    MavlinkServoBackend,
    Pca9685Backend,
    ServoConfig,
    SysfsPwmBackend,
    make_backend,
    pca9685_counts,
    pca9685_prescale,
)
from sitl.autopilot.flavour import ArmServoMap

HALF_US_RAD = (math.pi / 2) / 800.0 / 2  # rounding to whole microseconds moves the angle by at most this


def test_defaults_agree_with_the_sitl_map():
    cfg, sitl = ServoConfig(), ArmServoMap()
    assert cfg.servo_number == sitl.servo
    assert (cfg.pwm_min_us, cfg.pwm_max_us) == (sitl.pwm_min_us, sitl.pwm_max_us)
    assert (cfg.angle_at_min_rad, cfg.angle_at_max_rad) == (sitl.angle_at_min_rad, sitl.angle_at_max_rad)


@pytest.mark.parametrize("angle", [0.0, 0.1, 0.5, math.pi / 4, 1.2, math.pi / 2])
def test_angle_pwm_both_ways_match_sitl(angle):
    cfg, sitl = ServoConfig(), ArmServoMap()
    cmd = ArmServo(cfg).command(0.0, angle)
    assert sitl.angle_rad(cmd.pwm_us) == pytest.approx(angle, abs=HALF_US_RAD + 1e-12)
    assert cfg.angle_for_pwm(cmd.pwm_us) == pytest.approx(sitl.angle_rad(cmd.pwm_us), abs=1e-12)
    assert cfg.pwm_for_angle(angle) == pytest.approx(1100.0 + 800.0 * angle / (math.pi / 2))


def test_reversed_calibration_agrees_with_sitl():
    cfg = ServoConfig(angle_at_min_rad=math.pi / 2, angle_at_max_rad=0.0)
    sitl = ArmServoMap(angle_at_min_rad=math.pi / 2, angle_at_max_rad=0.0)
    cmd = ArmServo(cfg).command(0.0, 0.3)
    assert cmd.pwm_us > 1500
    assert sitl.angle_rad(cmd.pwm_us) == pytest.approx(0.3, abs=HALF_US_RAD + 1e-12)


def test_angle_limits_clamp():
    cfg = ServoConfig(angle_min_rad=0.2, angle_max_rad=1.0)
    servo = ArmServo(cfg)
    low = servo.command(0.0, -1.0)
    assert low.angle_rad == 0.2 and low.clamped and low.pwm_us == round(1100 + 800 * 0.2 / (math.pi / 2))
    servo = ArmServo(cfg)
    high = servo.command(0.0, 3.0)
    assert high.angle_rad == 1.0 and high.clamped
    assert not ArmServo(cfg).command(0.0, 0.5).clamped


def test_rate_limit_over_time():
    servo = ArmServo(ServoConfig(rate_limit_rad_s=3.0, min_command_interval_s=0.0), initial_angle_rad=0.0)
    first = servo.command(0.0, 1.5)  # known start: the first call holds and starts the clock
    assert first.angle_rad == 0.0 and first.clamped
    angles = [servo.command(0.01 * k, 1.5).angle_rad for k in range(1, 61)]
    assert angles[0] == pytest.approx(0.03)
    assert angles[9] == pytest.approx(0.30)  # 3 rad/s for 0.1 s
    assert angles[49] == pytest.approx(1.5)  # reached after 0.5 s
    assert all(b - a <= 0.03 + 1e-12 for a, b in itertools.pairwise(angles))
    last = servo.command(0.61, 1.5)
    assert last.angle_rad == pytest.approx(1.5) and not last.clamped
    down = servo.command(0.71, 0.0)
    assert down.angle_rad == pytest.approx(1.2) and down.clamped


def test_time_going_back_does_not_move():
    servo = ArmServo(ServoConfig(), initial_angle_rad=0.5)
    servo.command(1.0, 0.5)
    assert servo.command(0.5, 1.5).angle_rad == 0.5
    assert servo.command(1.1, 1.5).angle_rad == pytest.approx(0.8)


def test_send_decisions():
    servo = ArmServo(ServoConfig(min_command_interval_s=0.02, resend_interval_s=1.0, rate_limit_rad_s=50.0))
    assert servo.command(0.00, 0.5).send
    assert not servo.command(0.01, 0.5).send  # unchanged
    assert not servo.command(0.015, 0.6).send  # changed but too soon after the last send
    c = servo.command(0.02, 0.6)
    assert c.send and c.pwm_us == round(1100 + 800 * 0.6 / (math.pi / 2))
    assert not servo.command(0.5, 0.6).send
    assert servo.command(1.02, 0.6).send  # refresh of an unchanged pulse after resend_interval_s
    no_refresh = ArmServo(ServoConfig(resend_interval_s=0.0))
    no_refresh.command(0.0, 0.5)
    assert not no_refresh.command(30.0, 0.5).send


def test_non_finite_request_holds():
    servo = ArmServo(ServoConfig())
    servo.command(0.0, 0.7)
    held = servo.command(0.1, math.nan)
    assert held.angle_rad == 0.7 and held.clamped and not held.send
    assert ArmServo(ServoConfig()).command(0.0, math.inf).angle_rad == 0.0
    with pytest.raises(ValueError, match="t_s"):
        servo.command(math.nan, 0.5)


def test_config_validated():
    with pytest.raises(ValueError, match="backend"):
        ServoConfig(backend="can")
    with pytest.raises(ValueError, match="calibrated travel"):
        ServoConfig(angle_max_rad=2.0)
    with pytest.raises(ValueError, match="pwm_max_us"):
        ServoConfig(pwm_min_us=1900.0, pwm_max_us=1100.0)
    with pytest.raises(ValueError, match="channel"):
        ServoConfig(channel=16)
    with pytest.raises(ValueError, match="i2c_address"):
        ServoConfig(i2c_address=64.5)
    with pytest.raises(ValueError, match="unknown key"):
        from_mapping(ServoConfig, {"servo": 9})
    assert from_mapping(ServoConfig, {"backend": "pca9685", "channel": 3}).channel == 3


def test_mavlink_backend_and_factory():
    sent = []
    backend = make_backend(ServoConfig(servo_number=10), lambda servo, pwm: sent.append((servo, pwm)))
    assert isinstance(backend, MavlinkServoBackend)
    backend.write(1500)
    assert sent == [(10, 1500)]
    with pytest.raises(ValueError, match="send_command"):
        make_backend(ServoConfig(), None)


class FakeBus:
    def __init__(self):
        self.calls = []

    def write_byte_data(self, addr, reg, value):
        self.calls.append(("byte", addr, reg, value))

    def write_i2c_block_data(self, addr, reg, data):
        self.calls.append(("block", addr, reg, list(data)))


def test_pca9685_register_protocol_exact():
    assert pca9685_prescale(50.0) == 121  # round(25e6 / (4096 * 50)) - 1 = round(122.07) - 1
    assert pca9685_counts(1500, 121) == 307  # 1500 us / (122 / 25 MHz = 4.88 us)
    bus = FakeBus()
    backend = Pca9685Backend(ServoConfig(backend="pca9685", channel=3, i2c_address=0x41), bus=bus)
    assert bus.calls == [
        ("byte", 0x41, 0x00, MODE1_SLEEP),
        ("byte", 0x41, 0xFE, 121),
        ("byte", 0x41, 0x01, 0x04),
        ("byte", 0x41, 0x00, MODE1_AI),
        ("byte", 0x41, 0x00, MODE1_RESTART | MODE1_AI),
    ]
    bus.calls.clear()
    backend.write(1500)
    assert bus.calls == [("block", 0x41, 0x06 + 4 * 3, [0, 0, 307 & 0xFF, 307 >> 8])]
    assert bus.calls[0][3] == [0x00, 0x00, 0x33, 0x01]
    bus.calls.clear()
    backend.write(1900)  # 389 counts
    assert bus.calls == [("block", 0x41, 0x12, [0, 0, 389 & 0xFF, 1])]


def test_pca9685_without_smbus2_names_the_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "smbus2", None)  # makes `import smbus2` raise ImportError
    with pytest.raises(BackendUnavailableError, match="smbus2") as info:
        Pca9685Backend(ServoConfig(backend="pca9685"))
    assert "pip install smbus2" in str(info.value)
    with pytest.raises(BackendUnavailableError, match="smbus2"):
        make_backend(ServoConfig(backend="pca9685"), None)


def test_servo_module_imports_no_hardware_library():
    import companion.servo  # noqa: F401

    assert "smbus2" not in sys.modules or sys.modules["smbus2"] is None


def make_sysfs(tmp_path, channel_exists: bool):
    chip = tmp_path / "pwmchip0"
    chip.mkdir()
    (chip / "export").write_text("")
    if channel_exists:
        ch = chip / "pwm0"
        ch.mkdir()
        for name in ("period", "duty_cycle", "enable"):
            (ch / name).write_text("0\n")
    return chip


def test_sysfs_backend_writes_period_duty_enable(tmp_path):
    chip = make_sysfs(tmp_path, channel_exists=True)
    cfg = ServoConfig(backend="gpio", sysfs_root=str(tmp_path))
    backend = make_backend(cfg, None)
    assert isinstance(backend, SysfsPwmBackend)
    assert (chip / "export").read_text() == ""  # already exported: left alone
    assert (chip / "pwm0" / "period").read_text() == "20000000"
    assert (chip / "pwm0" / "enable").read_text() == "1"
    backend.write(1500)
    assert (chip / "pwm0" / "duty_cycle").read_text() == "1500000"
    backend.write(1900)
    assert (chip / "pwm0" / "duty_cycle").read_text() == "1900000"


def test_sysfs_backend_exports_and_reports_a_missing_channel(tmp_path):
    chip = make_sysfs(tmp_path, channel_exists=False)
    cfg = ServoConfig(backend="gpio", sysfs_root=str(tmp_path))
    with pytest.raises(BackendUnavailableError, match="did not appear"):
        SysfsPwmBackend(cfg, export_timeout_s=0.05)
    assert (chip / "export").read_text() == "0"
    with pytest.raises(BackendUnavailableError, match="pwmchip2"):
        SysfsPwmBackend(ServoConfig(backend="gpio", pwm_chip=2, sysfs_root=str(tmp_path)))

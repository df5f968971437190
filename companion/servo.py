"""The arm servo: command shaping (limits, rate limit, PWM calibration) and three output backends.

`ArmServo.command(t_s, angle_rad)` is pure: it limits the joint angle, rate-limits it on the given time,
maps it to a PWM pulse width through the linear calibration (the same map as the SITL's
`sitl.autopilot.flavour.ArmServoMap`, so both sides must be configured alike) and decides whether the
pulse is worth sending. A backend then puts the pulse on the wire:

- `MavlinkServoBackend`: MAV_CMD_DO_SET_SERVO (183) through the flight controller (SERVOn_FUNCTION = 0 on
  ArduPilot); the app's callable sends the command without waiting for the ACK;
- `Pca9685Backend`: a PCA9685 I2C PWM board on the Pi (smbus2, imported lazily);
- `SysfsPwmBackend`: the Pi's hardware PWM through the kernel's sysfs PWM interface.

Every backend's `write(pwm_us)` is synchronous and short (one I2C block write, one sysfs write or one
datagram queued); none blocks on a reply.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from companion.control.params import param, validate

log = logging.getLogger(__name__)

SERVO_BACKENDS: tuple[str, ...] = ("mavlink", "pca9685", "gpio")
MAV_CMD_DO_SET_SERVO = 183

# PCA9685 registers (NXP datasheet rev. 4, section 7.3) and MODE1 bits.
PCA9685_MODE1 = 0x00
PCA9685_MODE2 = 0x01
PCA9685_LED0_ON_L = 0x06
PCA9685_PRESCALE = 0xFE
MODE1_RESTART = 0x80
MODE1_AI = 0x20  # register auto-increment: one block write sets ON_L..OFF_H
MODE1_SLEEP = 0x10
MODE2_OUTDRV = 0x04  # totem-pole outputs, what servo signal lines want
PCA9685_OSC_WAKE_S = 0.0005  # the oscillator needs 500 us after SLEEP is cleared before RESTART


class BackendUnavailableError(RuntimeError):
    """A hardware backend cannot run here (library missing, device absent); the message says what to do."""


@dataclasses.dataclass(frozen=True, slots=True)
class ServoConfig:
    """The arm servo: backend, PWM calibration (must match the SITL's ArmServoMap), limits and hardware."""

    backend: str = "mavlink"  # "mavlink" | "pca9685" | "gpio"
    servo_number: int = param(9, unit="-", min=1, max=16, doc="FC servo output for DO_SET_SERVO (SITL: 9)")
    pwm_min_us: float = param(1100.0, unit="us", min=500.0, max=2500.0, doc="pulse at angle_at_min_rad")
    pwm_max_us: float = param(1900.0, unit="us", min=500.0, max=2500.0, doc="pulse at angle_at_max_rad")
    angle_at_min_rad: float = param(0.0, unit="rad", min=-math.pi, max=math.pi, doc="joint angle at pwm_min_us")
    angle_at_max_rad: float = param(math.pi / 2, unit="rad", min=-math.pi, max=math.pi, doc="joint angle at pwm_max")
    angle_min_rad: float = param(0.0, unit="rad", min=-math.pi, max=math.pi, doc="lowest joint angle commanded")
    angle_max_rad: float = param(math.pi / 2, unit="rad", min=-math.pi, max=math.pi, doc="highest angle commanded")
    rate_limit_rad_s: float = param(3.0, unit="rad/s", min=0.01, max=50.0, doc="joint command slew rate limit")
    min_command_interval_s: float = param(
        0.02, unit="s", min=0.0, max=1.0, doc="at most one command per interval (don't flood the FC)"
    )
    resend_interval_s: float = param(
        1.0, unit="s", min=0.0, max=60.0, doc="re-send an unchanged pulse this often (a lost command heals); 0 = never"
    )
    i2c_bus: int = param(1, unit="-", min=0, max=20, doc="pca9685: /dev/i2c-N (the Pi's header pins 3/5: 1)")
    i2c_address: int = param(0x40, unit="-", min=0x03, max=0x77, doc="pca9685: 7-bit I2C address")
    channel: int = param(0, unit="-", min=0, max=15, doc="pca9685: output channel 0..15")
    pwm_frequency_hz: float = param(50.0, unit="Hz", min=24.0, max=400.0, doc="servo frame rate (pca9685, gpio)")
    oscillator_hz: float = param(
        25.0e6, unit="Hz", min=20.0e6, max=30.0e6, doc="pca9685: internal oscillator (nominal 25 MHz, boards vary)"
    )
    pwm_chip: int = param(0, unit="-", min=0, max=63, doc="gpio: sysfs pwmchipN")
    pwm_channel: int = param(0, unit="-", min=0, max=63, doc="gpio: channel of the chip (Pi: 0 = GPIO18)")
    sysfs_root: str = "/sys/class/pwm"

    def __post_init__(self) -> None:
        if self.backend not in SERVO_BACKENDS:
            raise ValueError(f"ServoConfig.backend = {self.backend!r}; allowed: {', '.join(SERVO_BACKENDS)}")
        validate(self)
        for name in ("servo_number", "i2c_bus", "i2c_address", "channel", "pwm_chip", "pwm_channel"):
            v = getattr(self, name)
            if isinstance(v, bool) or not float(v).is_integer():
                raise ValueError(f"ServoConfig.{name} = {v!r} must be an integer")
        if self.pwm_max_us <= self.pwm_min_us:
            raise ValueError(f"ServoConfig.pwm_max_us = {self.pwm_max_us!r} must exceed pwm_min_us")
        if self.angle_at_min_rad == self.angle_at_max_rad:
            raise ValueError("ServoConfig.angle_at_min_rad and angle_at_max_rad must differ")
        if self.angle_max_rad <= self.angle_min_rad:
            raise ValueError(f"ServoConfig.angle_max_rad = {self.angle_max_rad!r} must exceed angle_min_rad")
        lo = min(self.angle_at_min_rad, self.angle_at_max_rad)
        hi = max(self.angle_at_min_rad, self.angle_at_max_rad)
        if self.angle_min_rad < lo - 1e-12 or self.angle_max_rad > hi + 1e-12:
            raise ValueError(
                f"ServoConfig: angle limits [{self.angle_min_rad:g}, {self.angle_max_rad:g}] rad must lie within the "
                f"calibrated travel [{lo:g}, {hi:g}] rad"
            )
        period_us = 1e6 / self.pwm_frequency_hz
        if self.pwm_max_us >= period_us:
            raise ValueError(
                f"ServoConfig.pwm_max_us = {self.pwm_max_us!r} does not fit a {self.pwm_frequency_hz:g} Hz frame"
            )
        if not isinstance(self.sysfs_root, str) or not self.sysfs_root:
            raise ValueError(f"ServoConfig.sysfs_root = {self.sysfs_root!r} must be a directory path")

    def pwm_for_angle(self, angle_rad: float) -> float:
        """Pulse width (us) for a joint angle, on the linear calibration (no limits applied)."""
        f = (angle_rad - self.angle_at_min_rad) / (self.angle_at_max_rad - self.angle_at_min_rad)
        return self.pwm_min_us + f * (self.pwm_max_us - self.pwm_min_us)

    def angle_for_pwm(self, pwm_us: float) -> float:
        """Joint angle (rad) for a pulse width, clamped to the calibrated travel (as the SITL reads it)."""
        pwm = min(max(pwm_us, self.pwm_min_us), self.pwm_max_us)
        f = (pwm - self.pwm_min_us) / (self.pwm_max_us - self.pwm_min_us)
        return self.angle_at_min_rad + f * (self.angle_at_max_rad - self.angle_at_min_rad)


@dataclasses.dataclass(frozen=True, slots=True)
class ServoCommand:
    angle_rad: float  # the shaped joint command (limited and rate limited)
    pwm_us: int  # its pulse width
    clamped: bool  # the request was changed: outside the angle limits, rate limited, or non-finite (held)
    send: bool  # False when the pulse is unchanged (and no refresh is due) or the last send was too recent


class ArmServo:
    """Pure command shaping; time is an input (s, monotonic)."""

    __slots__ = ("_angle_rad", "_last_pwm", "_last_send_s", "_last_t_s", "config")

    def __init__(self, config: ServoConfig, initial_angle_rad: float | None = None) -> None:
        """initial_angle_rad: where the servo is known to be (rate limiting starts from there); None =
        unknown, the first command is only limited in position."""
        self.config = config
        if initial_angle_rad is not None and not math.isfinite(initial_angle_rad):
            raise ValueError(f"ArmServo: initial_angle_rad = {initial_angle_rad!r} is not finite")
        self._angle_rad = (
            None
            if initial_angle_rad is None
            else min(max(initial_angle_rad, config.angle_min_rad), config.angle_max_rad)
        )
        self._last_t_s: float | None = None
        self._last_send_s: float | None = None
        self._last_pwm: int | None = None

    @property
    def angle_rad(self) -> float | None:
        """The last shaped command (rad), None before the first."""
        return self._angle_rad

    def command(self, t_s: float, angle_rad: float) -> ServoCommand:
        """Shape the joint command `angle_rad` (rad, the SITL's joint convention) at time `t_s` (s).

        A non-finite request holds the previous command (flagged clamped); with no previous command it
        holds the angle limit nearest the calibration's zero end (`angle_min_rad`).
        """
        if not math.isfinite(t_s):
            raise ValueError(f"ArmServo.command: t_s = {t_s!r} is not finite")
        c = self.config
        prev = self._angle_rad
        if not math.isfinite(angle_rad):
            log.warning("arm servo: non-finite angle request %r held at the last command", angle_rad)
            target = c.angle_min_rad if prev is None else prev
            clamped = True
        else:
            target = min(max(angle_rad, c.angle_min_rad), c.angle_max_rad)
            clamped = target != angle_rad
        if prev is not None:
            # From a known initial angle the first call only starts the clock (dt 0); time going back: dt 0.
            last_t = self._last_t_s
            dt = t_s - last_t if last_t is not None and t_s > last_t else 0.0
            step = c.rate_limit_rad_s * dt
            if target > prev + step:
                target, clamped = prev + step, True
            elif target < prev - step:
                target, clamped = prev - step, True
        self._angle_rad = target
        self._last_t_s = t_s if self._last_t_s is None or t_s > self._last_t_s else self._last_t_s
        pwm = round(c.pwm_for_angle(target))
        since = None if self._last_send_s is None else t_s - self._last_send_s
        due = since is None or since >= c.min_command_interval_s - 1e-9
        changed = pwm != self._last_pwm
        refresh = c.resend_interval_s > 0.0 and since is not None and since >= c.resend_interval_s - 1e-9
        send = due and (changed or refresh)
        if send:
            self._last_send_s = t_s
            self._last_pwm = pwm
        return ServoCommand(target, pwm, clamped, send)


class ServoBackend(Protocol):
    def write(self, pwm_us: int) -> None:
        """Put the pulse width (us) on the servo line; synchronous, short, never waits for a reply."""
        ...

    def close(self) -> None: ...


class MavlinkServoBackend:
    """DO_SET_SERVO through the flight controller: `send_command(servo_number, pwm_us)` queues the command."""

    __slots__ = ("_send", "servo_number")

    def __init__(self, send_command: Callable[[int, int], None], servo_number: int) -> None:
        self._send = send_command
        self.servo_number = servo_number

    def write(self, pwm_us: int) -> None:
        self._send(self.servo_number, int(pwm_us))

    def close(self) -> None:
        """Nothing to release: the link belongs to the app."""


def pca9685_prescale(pwm_frequency_hz: float, oscillator_hz: float = 25.0e6) -> int:
    """PRESCALE register value: round(osc / (4096 f)) - 1 (datasheet eq. 1), limited to 3..255."""
    value = round(oscillator_hz / (4096.0 * pwm_frequency_hz)) - 1
    return min(max(value, 3), 255)


def pca9685_counts(pwm_us: float, prescale: int, oscillator_hz: float = 25.0e6) -> int:
    """OFF count (0..4095) for a pulse of `pwm_us` starting at count 0, one count = (prescale + 1) / osc."""
    tick_us = (prescale + 1) * 1e6 / oscillator_hz
    return min(max(round(pwm_us / tick_us), 0), 4095)


class Pca9685Backend:
    """A PCA9685 16-channel PWM board over I2C (register protocol implemented here, smbus2 for the bus).

    `bus`: an object with smbus2's `write_byte_data(addr, reg, value)` and `write_i2c_block_data(addr, reg,
    data)`; None opens /dev/i2c-<i2c_bus> with smbus2 (imported here, so the app runs without it).
    The constructor initialises the chip (sleep, prescale, wake, restart: about 0.5 ms).
    """

    __slots__ = ("_bus", "_owns_bus", "address", "channel", "oscillator_hz", "prescale")

    def __init__(self, config: ServoConfig, bus: Any | None = None) -> None:
        self._owns_bus = bus is None
        if bus is None:
            try:
                import smbus2  # lazily: only a Pi with the board needs it
            except ImportError as exc:
                raise BackendUnavailableError(
                    "the pca9685 servo backend needs the Python package 'smbus2': install it into the companion's "
                    "venv (e.g. /opt/uam/venv/bin/pip install smbus2) or choose servo.backend mavlink"
                ) from exc
            try:
                bus = smbus2.SMBus(config.i2c_bus)
            except OSError as exc:
                raise BackendUnavailableError(
                    f"pca9685: cannot open /dev/i2c-{config.i2c_bus} ({exc}); enable I2C (raspi-config) and check "
                    f"that the user is in the i2c group"
                ) from exc
        self._bus = bus
        self.address = int(config.i2c_address)
        self.channel = int(config.channel)
        self.oscillator_hz = config.oscillator_hz
        self.prescale = pca9685_prescale(config.pwm_frequency_hz, config.oscillator_hz)
        self._init_chip()

    def _init_chip(self) -> None:
        bus, a = self._bus, self.address
        bus.write_byte_data(a, PCA9685_MODE1, MODE1_SLEEP)  # PRESCALE can only be written while asleep
        bus.write_byte_data(a, PCA9685_PRESCALE, self.prescale)
        bus.write_byte_data(a, PCA9685_MODE2, MODE2_OUTDRV)
        bus.write_byte_data(a, PCA9685_MODE1, MODE1_AI)  # wake (SLEEP cleared), auto-increment on
        time.sleep(PCA9685_OSC_WAKE_S)
        bus.write_byte_data(a, PCA9685_MODE1, MODE1_RESTART | MODE1_AI)

    def write(self, pwm_us: int) -> None:
        off = pca9685_counts(pwm_us, self.prescale, self.oscillator_hz)
        reg = PCA9685_LED0_ON_L + 4 * self.channel
        # ON at count 0, OFF at `off`: LEDn_ON_L, LEDn_ON_H, LEDn_OFF_L, LEDn_OFF_H
        self._bus.write_i2c_block_data(self.address, reg, [0x00, 0x00, off & 0xFF, (off >> 8) & 0x0F])

    def close(self) -> None:
        """Leaves the output running (a servo that goes limp drops the arm); closes a bus it opened."""
        if self._owns_bus:
            self._bus.close()


class SysfsPwmBackend:
    """The kernel's sysfs PWM interface (<root>/pwmchipN/pwmM/{period,duty_cycle,enable}, nanoseconds).

    On a Pi 4B: `dtoverlay=pwm,pin=18,func=2` in /boot/firmware/config.txt gives pwmchip0 channel 0 on GPIO18.
    The constructor exports the channel if needed, waits up to `export_timeout_s` for the kernel (and udev's
    permission change) to create it, then sets the period and enables the output.
    """

    __slots__ = ("_duty_path", "channel_dir", "period_ns")

    def __init__(self, config: ServoConfig, export_timeout_s: float = 1.0) -> None:
        chip = Path(config.sysfs_root) / f"pwmchip{int(config.pwm_chip)}"
        if not chip.is_dir():
            raise BackendUnavailableError(
                f"gpio servo backend: {chip} does not exist; enable the PWM overlay (dtoverlay=pwm,pin=18,func=2 in "
                f"config.txt) and reboot"
            )
        self.channel_dir = chip / f"pwm{int(config.pwm_channel)}"
        if not self.channel_dir.is_dir():
            _write(chip / "export", str(int(config.pwm_channel)))
            deadline = time.monotonic() + export_timeout_s
            while not (self.channel_dir / "duty_cycle").exists():
                if time.monotonic() >= deadline:
                    raise BackendUnavailableError(
                        f"gpio servo backend: {self.channel_dir} did not appear {export_timeout_s:g} s after export "
                        f"(is the user in the gpio group?)"
                    )
                time.sleep(0.01)
        self.period_ns = round(1e9 / config.pwm_frequency_hz)
        self._duty_path = self.channel_dir / "duty_cycle"
        _write(self.channel_dir / "period", str(self.period_ns))
        _write(self.channel_dir / "enable", "1")

    def write(self, pwm_us: int) -> None:
        duty_ns = min(max(round(pwm_us * 1000), 0), self.period_ns)
        _write(self._duty_path, str(duty_ns))

    def close(self) -> None:
        """Leaves the output running, as the PCA9685 backend does."""


def _write(path: Path, text: str) -> None:
    # One write() on an O_WRONLY descriptor, as sysfs attributes expect (no truncate-then-append games).
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.write(fd, text.encode("ascii"))
    finally:
        os.close(fd)


def make_backend(config: ServoConfig, send_command: Callable[[int, int], None] | None) -> ServoBackend:
    """The backend `config.backend` names; `send_command` (servo, pwm) is required for "mavlink"."""
    if config.backend == "mavlink":
        if send_command is None:
            raise ValueError("make_backend: the mavlink servo backend needs a send_command callable")
        return MavlinkServoBackend(send_command, int(config.servo_number))
    if config.backend == "pca9685":
        return Pca9685Backend(config)
    return SysfsPwmBackend(config)

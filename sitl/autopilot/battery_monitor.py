"""The flight controller's battery monitor: the pack (sitl/physics/battery.py) loaded by the motors, and the figures
the autopilot reports of it (SYS_STATUS, BATTERY_STATUS; ArduPilot's voltage compensation reads the voltage too).

The current is linear in the motors' thrust: `current_at_full_a` with all four at full thrust, none disarmed. Pure:
`step` advances the pack by the current of the outputs it is given; the figures are read between steps."""

from __future__ import annotations

from collections.abc import Sequence

from sitl.physics.battery import Battery, BatteryParams


class BatteryMonitor:
    __slots__ = ("_current_at_full_a", "battery")

    def __init__(self, params: BatteryParams, current_at_full_a: float) -> None:
        self.battery = Battery(params)
        self._current_at_full_a = current_at_full_a

    def current_a(self, armed: bool, motor_fractions: Sequence[float]) -> float:
        """The pack's current (A) for the motors' thrust fractions (0 disarmed)."""
        return self._current_at_full_a * sum(motor_fractions) / 4.0 if armed else 0.0

    def step(self, armed: bool, motor_fractions: Sequence[float], dt_s: float) -> None:
        self.battery.step(self.current_a(armed, motor_fractions), dt_s)

    @property
    def voltage_v(self) -> float:
        """The terminal voltage the monitor reads."""
        return self.battery.voltage_v

    @property
    def charge_used_mah(self) -> float:
        return self.battery.charge_used_ah * 1000.0

    def remaining_pct(self, capacity_mah: float) -> int:
        """The charge left of `capacity_mah` (the autopilot's capacity parameter), 0-100 %; 100 with none set."""
        if capacity_mah <= 0:
            return 100
        return max(0, min(100, round(100.0 * (1.0 - self.charge_used_mah / capacity_mah))))

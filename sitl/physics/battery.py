"""The flight battery: a LiPo pack as a Thevenin equivalent circuit (one RC pair).

    V = OCV(charge used) - I R0 - V_p,    dV_p/dt = (I R1 - V_p) / tau

R0 is the ohmic resistance (the sag that follows the current at once), R1 with tau the polarization
(the sag that keeps building for tens of seconds after the load steps up, and recovers after it drops).
OCV falls linearly with the charge used, from `cell_full_v` to `cell_empty_v` per cell over the capacity
(a LiPo's flat middle region; the knees at both ends are not modelled). Units: V, A, Ah, s, ohm.

Pure: `step(current_a, dt_s)` advances the state, `voltage_v` is the terminal voltage the battery monitor
reads. The rotor thrust does not depend on this voltage (the physics maps PWM to thrust at a fixed
curve), so an autopilot's voltage compensation shows as a falling hover throttle as the pack sags.
"""

from __future__ import annotations

import dataclasses
import math

from companion.control.params import param, validate


@dataclasses.dataclass(frozen=True, slots=True)
class BatteryParams:
    """A 3S pack; the defaults give the x680's hover (28 A) a sag of 0.42 V at once and 0.66 V more over ~10 s."""

    sag: bool = False  # False: the terminal voltage stays at the full pack voltage (today's emulation)
    cells: int = param(3, unit="-", min=1, max=14, doc="cells in series")
    capacity_ah: float = param(3.3, unit="Ah", min=0.1, max=100.0, doc="charge from full to empty")
    cell_full_v: float = param(4.2, unit="V", min=3.0, max=4.4, doc="open-circuit cell voltage when full")
    cell_empty_v: float = param(3.5, unit="V", min=2.5, max=4.0, doc="open-circuit cell voltage when empty")
    r0_ohm: float = param(0.015, unit="ohm", min=0.0, max=1.0, doc="pack ohmic resistance (instant sag)")
    r1_ohm: float = param(0.0235, unit="ohm", min=0.0, max=1.0, doc="pack polarization resistance")
    tau_s: float = param(10.0, unit="s", min=0.1, max=600.0, doc="polarization time constant")

    def __post_init__(self) -> None:
        validate(self)
        if not isinstance(self.sag, bool):
            raise ValueError(f"BatteryParams.sag = {self.sag!r} must be true or false")
        if isinstance(self.cells, bool) or not float(self.cells).is_integer():
            raise ValueError(f"BatteryParams.cells = {self.cells!r} must be an integer")
        if self.cell_empty_v >= self.cell_full_v:
            raise ValueError(
                f"BatteryParams.cell_empty_v = {self.cell_empty_v!r} must be below cell_full_v = {self.cell_full_v!r}"
            )

    @property
    def full_v(self) -> float:
        return self.cells * self.cell_full_v


class Battery:
    """State: charge used (Ah) and the polarization voltage (V)."""

    __slots__ = ("_current_a", "charge_used_ah", "params", "polarization_v")

    def __init__(self, params: BatteryParams) -> None:
        self.params = params
        self.charge_used_ah = 0.0
        self.polarization_v = 0.0
        self._current_a = 0.0

    def open_circuit_v(self) -> float:
        p = self.params
        used = min(max(self.charge_used_ah / p.capacity_ah, 0.0), 1.0)
        return p.cells * (p.cell_full_v - used * (p.cell_full_v - p.cell_empty_v))

    def step(self, current_a: float, dt_s: float) -> None:
        """Draw `current_a` (A, >= 0) for `dt_s` (s)."""
        if not (math.isfinite(current_a) and math.isfinite(dt_s)):
            raise ValueError(f"Battery.step: current_a = {current_a!r}, dt_s = {dt_s!r} must be finite")
        if dt_s <= 0.0:
            return
        current = max(current_a, 0.0)
        self._current_a = current
        self.charge_used_ah += current * dt_s / 3600.0
        p = self.params
        if p.sag:
            # exact step of the first-order lag for a current held over dt
            a = math.exp(-dt_s / p.tau_s)
            self.polarization_v = current * p.r1_ohm + (self.polarization_v - current * p.r1_ohm) * a

    @property
    def voltage_v(self) -> float:
        """Terminal voltage: the open-circuit voltage less both sags (the full voltage when `sag` is off)."""
        p = self.params
        if not p.sag:
            return p.full_v
        return self.open_circuit_v() - self._current_a * p.r0_ohm - self.polarization_v

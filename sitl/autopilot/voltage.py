"""ArduPilot's battery voltage compensation of the motor output (pure).

Two pieces of the firmware, emulated rule for rule:

- `RestingVoltageEstimator` is AP_BattMonitor_Backend::update_resistance_estimate: the pack resistance
  learnt from how the voltage moves against the current (a short-term estimate weighted by how far the
  current is from its 0.5 s-filtered value, capped by the largest sag seen against the highest voltage),
  and the resting voltage V + I R, the voltage with the sag removed.
- `VoltageCompensation` is Thrust_Linearization::update_lift_max_from_batt_voltage and
  apply_thrust_curve_and_volt_scaling: with MOT_BAT_VOLT_MAX > 0 and MOT_BAT_VOLT_MIN < MOT_BAT_VOLT_MAX,
  the resting voltage is clamped to [max(MIN, 0.6 MAX), MAX], divided by MAX and low-passed at 0.5 Hz
  (v_filt); lift_max = v_filt (1 - expo) + expo v_filt^2. The mixer works on thrust scaled by
  1 / lift_max (get_compensation_gain) and the thrust curve is applied to lift_max * thrust, which undoes
  that scale inside the curve, then the actuator is divided by v_filt. Net effect on one motor: its
  linearised command x = curve^-1(thrust) / v_filt, and the thrust range the mixer may use shrinks to
  lift_max. Otherwise (compensation disabled or a voltage below 0.25 MIN) v_filt = lift_max = 1.
"""

from __future__ import annotations

import math

BATT_VOLT_FILT_HZ = 0.5  # AP_MOTORS_BATT_VOLT_FILT_HZ
RES_EST_TC_1_S = 0.5  # AP_BATT_MONITOR_RES_EST_TC_1: voltage and current filter
RES_EST_TC_2 = 0.1  # AP_BATT_MONITOR_RES_EST_TC_2: resistance estimate weight


class RestingVoltageEstimator:
    """The battery monitor's resistance estimate and resting voltage (V, A, ohm, s)."""

    __slots__ = (
        "_current_filt_a",
        "_current_max_a",
        "_current_ref_a",
        "_voltage_filt_v",
        "_voltage_ref_v",
        "resistance_ohm",
        "resting_v",
    )

    def __init__(self, voltage_v: float) -> None:
        self.resistance_ohm = 0.0
        self.resting_v = voltage_v
        self._voltage_filt_v = voltage_v
        self._current_filt_a = 0.0
        self._current_max_a = 0.0
        self._voltage_ref_v = 0.0
        self._current_ref_a = 0.0

    def update(self, voltage_v: float, current_a: float, dt_s: float) -> float:
        """One battery-monitor reading; returns the resting voltage estimate."""
        if current_a <= 0.0:
            return self.resting_v  # no current: nothing learnt, the estimate holds
        self._current_max_a = max(self._current_max_a, current_a)
        current_delta = current_a - self._current_filt_a
        if current_delta != 0.0:
            if voltage_v > self._voltage_ref_v:
                self._voltage_ref_v, self._current_ref_a = voltage_v, current_a
            filt_alpha = min(max(dt_s / (dt_s + RES_EST_TC_1_S), 0.0), 0.5)
            resistance_alpha = min(1.0, RES_EST_TC_2 * abs(current_delta / self._current_max_a))
            estimate = -(voltage_v - self._voltage_filt_v) / current_delta
            if estimate > 0.0:
                self.resistance_ohm = self.resistance_ohm * (1.0 - resistance_alpha) + estimate * resistance_alpha
            if self._voltage_ref_v > voltage_v and current_a > self._current_ref_a:
                r_max = (self._voltage_ref_v - voltage_v) / (current_a - self._current_ref_a)
                self.resistance_ohm = min(self.resistance_ohm, r_max)
            self._voltage_filt_v += (voltage_v - self._voltage_filt_v) * filt_alpha
            self._current_filt_a += (current_a - self._current_filt_a) * filt_alpha
        self.resting_v = voltage_v + current_a * self.resistance_ohm
        return self.resting_v


class VoltageCompensation:
    """lift_max and the filtered, normalised resting voltage v_filt (both 1 when compensation is off)."""

    __slots__ = ("lift_max", "v_filt")

    def __init__(self) -> None:
        self.v_filt = 1.0
        self.lift_max = 1.0

    def update(self, resting_v: float, volt_max: float, volt_min: float, expo: float, dt_s: float) -> None:
        """One main-loop run (dt_s, s) with the resting voltage (V) and MOT_BAT_VOLT_MAX / MIN, MOT_THST_EXPO."""
        if volt_max <= 0.0 or volt_min >= volt_max or resting_v < 0.25 * volt_min:
            self.v_filt = self.lift_max = 1.0
            return
        lo = max(volt_min, volt_max * 0.6)
        v = min(max(resting_v, lo), volt_max) / volt_max
        alpha = dt_s / (dt_s + 1.0 / (2.0 * math.pi * BATT_VOLT_FILT_HZ)) if dt_s > 0.0 else 0.0
        self.v_filt += (v - self.v_filt) * alpha
        e = min(max(expo, -1.0), 1.0)
        self.lift_max = self.v_filt * (1.0 - e) + e * self.v_filt * self.v_filt

    @property
    def active(self) -> bool:
        return self.v_filt != 1.0

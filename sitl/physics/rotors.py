"""Four rotors in quad X, ArduPilot's order and spin directions, with a static thrust curve and motor lag.

Motor 1 front-right CCW, 2 back-left CCW, 3 front-left CW, 4 back-right CW, each at 45 deg from the
body axes and `motor_arm_m` from the centre (body FRD). Thrust acts along -z_B. A CCW rotor (seen from
above) drags the body clockwise seen from above, which is +yaw in FRD: yaw torque = +k_yaw * thrust for
CCW rotors, -k_yaw * thrust for CW rotors.

Static thrust curve (ArduPilot's MOT_THST_EXPO model, so an autopilot with matching MOT_SPIN_MIN,
MOT_SPIN_MAX and MOT_THST_EXPO inverts it exactly):
    a = clamp((pwm - 1000) / 1000, 0, 1)
    x = clamp((a - spin_min) / (spin_max - spin_min), 0, 1)
    thrust = thrust_max * ((1 - expo) x + expo x^2)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from sitl.physics.presets import RotorParams

PWM_MIN_US = 1000.0
PWM_RANGE_US = 1000.0

# (x, y) unit directions of the motors in FRD, and their spin sign (+1 CCW, -1 CW), motor order 1..4
_S = math.sqrt(0.5)
MOTOR_DIRECTIONS_FRD: tuple[tuple[float, float], ...] = ((_S, _S), (-_S, -_S), (_S, -_S), (-_S, _S))
MOTOR_SPIN_CCW: tuple[int, ...] = (1, 1, -1, -1)


def thrust_fraction_for_pwm(pwm_us: float, spin_min: float, spin_max: float, expo: float) -> float:
    """Static thrust as a fraction of the maximum (0..1) for a motor PWM in microseconds."""
    a = (pwm_us - PWM_MIN_US) / PWM_RANGE_US
    a = 0.0 if a < 0.0 else (1.0 if a > 1.0 else a)
    x = (a - spin_min) / (spin_max - spin_min)
    x = 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)
    return (1.0 - expo) * x + expo * x * x


def thrust_for_pwm(pwm_us: float, thrust_max_n: float, spin_min: float, spin_max: float, expo: float) -> float:
    """Static thrust of one rotor (N, >= 0, <= thrust_max_n) for a motor PWM in microseconds."""
    return thrust_max_n * thrust_fraction_for_pwm(pwm_us, spin_min, spin_max, expo)


def pwm_for_thrust(thrust_n: float, thrust_max_n: float, spin_min: float, spin_max: float, expo: float) -> float:
    """Inverse of `thrust_for_pwm` (us). Thrust is clamped to [0, thrust_max_n]; 0 N gives the spin_min PWM."""
    frac = thrust_n / thrust_max_n
    frac = 0.0 if frac < 0.0 else (1.0 if frac > 1.0 else frac)
    if expo <= 0.0:
        x = frac
    else:
        # root of expo x^2 + (1 - expo) x - frac = 0 in [0, 1] (the form ArduPilot uses)
        x = ((expo - 1.0) + math.sqrt((1.0 - expo) * (1.0 - expo) + 4.0 * expo * frac)) / (2.0 * expo)
        x = 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)  # round-off at the ends
    a = spin_min + (spin_max - spin_min) * x
    return PWM_MIN_US + PWM_RANGE_US * a


class Rotors:
    """The four motors' thrust states (first-order lag toward the static curve's thrust)."""

    __slots__ = (
        "_alpha",
        "_cmd",
        "_dt",
        "_expo",
        "_pwm",
        "_scales",
        "_spin_max",
        "_spin_min",
        "_tau",
        "thrust_max_n",
        "thrusts_n",
    )

    def __init__(self, params: RotorParams, thrust_max_n: float, dt_s: float, initial_pwm_us: float) -> None:
        """`thrust_max_n` is the real rotor's maximum (the preset's scaled by any thrust-model error)."""
        self.thrust_max_n = thrust_max_n
        self._spin_min = params.motor_spin_min
        self._spin_max = params.motor_spin_max
        self._expo = params.motor_thrust_expo
        self._tau = params.motor_time_constant_s
        self._dt = dt_s
        # exact discretisation of T' = (T_cmd - T) / tau with T_cmd held over the step
        self._alpha = 1.0 - math.exp(-dt_s / params.motor_time_constant_s)
        t0 = self.static_thrust(initial_pwm_us)
        self.thrusts_n: list[float] = [t0, t0, t0, t0]
        # the PWMs of the last update and their static thrusts: the flight controller holds its outputs between
        # its main-loop runs, so most steps reuse them
        self._pwm: tuple[float, ...] | None = None
        self._cmd = (0.0, 0.0, 0.0, 0.0)
        self._scales: tuple[float, ...] | None = None  # per-motor share of the thrust kept (a fault); None: all

    def set_thrust_scales(self, scales: Sequence[float]) -> None:
        """Each motor's share of its static thrust from now on (motors 1..4; 1 = healthy): a damaged propeller,
        a sagging battery (sitl/faults.py). All ones restore the healthy rotors exactly."""
        if len(scales) != 4 or not all(math.isfinite(x) and 0.0 <= x <= 1.0 for x in scales):
            raise ValueError(f"thrust scales = {list(scales)!r}: four shares in [0, 1]")
        self._scales = None if all(x == 1.0 for x in scales) else tuple(float(x) for x in scales)
        self._pwm = None  # the static thrusts are computed anew on the next update

    def static_thrust(self, pwm_us: float) -> float:
        return thrust_for_pwm(pwm_us, self.thrust_max_n, self._spin_min, self._spin_max, self._expo)

    def update(self, motor_pwm_us: Sequence[float]) -> list[float]:
        """Advance the lag by one step with the PWMs held; returns the thrusts (N) at the end of the step."""
        if len(motor_pwm_us) != 4:
            raise ValueError(f"motor_pwm_us must have 4 values (motors 1..4), got {len(motor_pwm_us)}")
        pwms = motor_pwm_us if type(motor_pwm_us) is tuple else tuple(motor_pwm_us)
        if pwms != self._pwm:
            tmax, spin_min, expo = self.thrust_max_n, self._spin_min, self._expo
            spin_range = self._spin_max - spin_min
            cmds = []
            for v in pwms:
                pwm = float(v)
                # a NaN PWM (a broken command) is treated as motor off rather than poisoning the state
                if pwm == pwm:
                    # thrust_for_pwm, written out (same arithmetic) to save two calls per motor at 1 kHz
                    a = (pwm - PWM_MIN_US) / PWM_RANGE_US
                    a = 0.0 if a < 0.0 else (1.0 if a > 1.0 else a)
                    x = (a - spin_min) / spin_range
                    x = 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)
                    cmds.append(tmax * ((1.0 - expo) * x + expo * x * x))
                else:
                    cmds.append(0.0)
            sc = self._scales
            if sc is not None:
                cmds = [c * k for c, k in zip(cmds, sc, strict=True)]
            self._pwm, self._cmd = pwms, tuple(cmds)
        c1, c2, c3, c4 = self._cmd
        th = self.thrusts_n
        al = self._alpha
        t1, t2, t3, t4 = th
        th[0] = t1 + (c1 - t1) * al
        th[1] = t2 + (c2 - t2) * al
        th[2] = t3 + (c3 - t3) * al
        th[3] = t4 + (c4 - t4) * al
        return th


def rotor_body_torque(thrusts_n: Sequence[float], motor_arm_m: float, k_yaw_m: float) -> tuple[float, float, float]:
    """Body torque (N m, FRD) of the four rotor thrusts (along -z_B) and their yaw reactions."""
    t1, t2, t3, t4 = thrusts_n[0], thrusts_n[1], thrusts_n[2], thrusts_n[3]
    (x1, y1), (x2, y2), (x3, y3), (x4, y4) = MOTOR_DIRECTIONS_FRD
    c1, c2, c3, c4 = MOTOR_SPIN_CCW
    la = motor_arm_m
    # r x F with r = L (dx, dy, 0), F = (0, 0, -t), summed motor by motor from zero (unrolled)
    tx = 0.0 - la * y1 * t1 - la * y2 * t2 - la * y3 * t3 - la * y4 * t4
    ty = 0.0 + la * x1 * t1 + la * x2 * t2 + la * x3 * t3 + la * x4 * t4
    tz = 0.0 + c1 * k_yaw_m * t1 + c2 * k_yaw_m * t2 + c3 * k_yaw_m * t3 + c4 * k_yaw_m * t4
    return (tx, ty, tz)

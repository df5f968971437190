"""The physics kernel (`World._rk4`, the laws written out in one stage loop) against the readable model
(sitl/physics/readable.py, one function per law): two worlds of one scenario and seed, one stepping each, fed the
same inputs, stay equal step by step within float rounding over free flight, wind with turbulence and gusts, the
ground (resting, lift-off) and the target (pressing, stick, slip). Equal to the rounding of a different order of
the same sums: the kernel sums each RK4 stage as a (b + c) + d, the readable model term by term."""

from __future__ import annotations

import math
import random
from collections.abc import Callable

import pytest

from companion.control.frames import euler_from_quat, mission_attitude_to_frd_quat, mission_to_ned, rotation_from_quat
from sitl.autopilot import attitude as attitude_module
from sitl.autopilot import mixer as mixer_module
from sitl.autopilot.mixer import MixerParams
from sitl.physics import world as world_module
from sitl.physics.arm import tip_position_frd
from sitl.physics.contact import TargetParams
from sitl.physics.environment import WindParams
from sitl.physics.presets import Preset, load_preset
from sitl.physics.rotors import pwm_for_thrust
from sitl.physics.world import World, WorldScenario

X680 = load_preset("x680")
# a state differs by at most this, relative to its magnitude (or absolute below 1): the two sum the same terms in
# another order, and an RK4 step of a stiff contact (5000 N/m) amplifies a rounding difference a little
TOLERANCE = 1e-9

Inputs = Callable[[int], tuple[tuple[float, float, float, float], float]]


def _pwm(thrust_n: float, preset: Preset = X680) -> float:
    r = preset.rotors
    return pwm_for_thrust(thrust_n, r.motor_thrust_max_n, r.motor_spin_min, r.motor_spin_max, r.motor_thrust_expo)


def _hover_quarter_n() -> float:
    return X680.body.mass_kg * X680.body.gravity_m_s2 / 4.0


def _free_flight() -> tuple[WorldScenario, Inputs]:
    scn = WorldScenario(
        initial_on_ground=False,
        initial_pos_ned_m=(0.0, 0.0, -5.0),
        initial_euler_frd_rad=(0.05, -0.1, 0.3),
        initial_motor_pwm_us=_pwm(_hover_quarter_n()),
    )
    h = _hover_quarter_n()

    def inputs(k: int) -> tuple[tuple[float, float, float, float], float]:
        # a little more on the front motors (1 and 3), then on the back ones, every 0.2 s (a pitch torque that
        # rocks the body), motors 1 and 2 (counter-clockwise) a little faster (a yaw torque), the arm swinging down
        d = 0.004 * h if (k // 200) % 2 == 0 else -0.004 * h
        return (_pwm(h + d + 0.002 * h), _pwm(h - d + 0.002 * h), _pwm(h + d), _pwm(h - d)), min(0.8, k * 1e-3)

    return scn, inputs


def _wind() -> tuple[WorldScenario, Inputs]:
    scn, inputs = _free_flight()
    wind = WindParams(mean_ned_m_s=(3.0, -2.0, 0.0), turbulence_std_m_s=0.8, gust_max_m_s=2.0, gust_interval_mean_s=0.5)
    return WorldScenario(**{**_fields(scn), "wind": wind}), inputs


def _ground() -> tuple[WorldScenario, Inputs]:
    scn = WorldScenario(initial_on_ground=True, initial_euler_frd_rad=(0.0, 0.0, 0.4))
    h = _hover_quarter_n()

    def inputs(k: int) -> tuple[tuple[float, float, float, float], float]:
        # stopped, then spinning up to 1.2 x hover over 2 s (resting on the feet, sliding a little, lifting off)
        t = max(0.0, min(1.0, (k - 300) / 2000.0))
        thrust = 1.2 * h * t
        return (_pwm(thrust * 1.01), _pwm(thrust), _pwm(thrust * 0.99), _pwm(thrust)), 0.0

    return scn, inputs


def _slope(lock: bool, mu: float, thrust_from_n: float, thrust_to_n: float) -> tuple[WorldScenario, Inputs]:
    """Pressed against a 30 deg slope at 20 deg pitch (the arm along -n, the tip 1 mm in), the thrust ramped."""
    th, ph, az = math.radians(20.0), math.radians(30.0), math.radians(30.0)
    q = mission_attitude_to_frd_quat((0.0, th, 0.0), az)
    delta = math.pi / 2.0 - ph - th
    point = (1.0, 2.0, -3.0)
    tip_b = tip_position_frd(delta, X680.arm.arm_length_m, X680.arm.arm_base_offset_m)
    rot = rotation_from_quat(q)
    n_ned = mission_to_ned((-math.sin(ph), 0.0, math.cos(ph)), az)
    pos = tuple(point[i] - sum(rot[i][j] * tip_b[j] for j in range(3)) - 1e-3 * n_ned[i] for i in range(3))
    scn = WorldScenario(
        target=TargetParams(point_ned_m=point, inclination_deg=30.0, azimuth_deg=30.0, mu=mu),
        initial_on_ground=False,
        initial_pos_ned_m=pos,  # type: ignore[arg-type]
        initial_euler_frd_rad=euler_from_quat(q),
        initial_arm_rad=delta,
        initial_motor_pwm_us=_pwm(thrust_from_n / 4.0),
        lock_attitude=lock,
    )

    def inputs(k: int) -> tuple[tuple[float, float, float, float], float]:
        u1 = thrust_from_n + (thrust_to_n - thrust_from_n) * min(1.0, k / 2000.0)
        return (_pwm(u1 / 4.0),) * 4, delta

    return scn, inputs


def _fields(scn: WorldScenario) -> dict[str, object]:
    return {f: getattr(scn, f) for f in WorldScenario.__dataclass_fields__}


# steps compared: 3 s each, but 0.7 s for the free attitude against the slope (the contact moment pitches the body
# onto the target, a crash, by 0.8 s)
STEPS = {"slope-pressing-free-attitude": 700}
SCENARIOS: dict[str, Callable[[], tuple[WorldScenario, Inputs]]] = {
    "free-flight": _free_flight,
    "wind-turbulence-gusts": _wind,
    "ground-rest-and-lift-off": _ground,
    # the thrust lowered slowly: the friction that holds the vehicle up the slope reaches mu f and it slips
    "slope-stick-then-slip": lambda: _slope(True, 0.5, 4.0, 2.0),
    # free attitude: pressing, the body pitching and rolling under the contact moment
    "slope-pressing-free-attitude": lambda: _slope(False, 0.5, 6.0, 8.0),
}


def _close(a: list[float], b: list[float]) -> float:
    """The largest difference, relative above 1."""
    return max(abs(x - y) / max(1.0, abs(x)) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_the_kernel_steps_as_the_readable_model(name: str) -> None:
    scn, inputs = SCENARIOS[name]()
    kernel, model = World(X680, scn, seed=3), World(X680, scn, seed=3, readable=True)
    assert not kernel.readable and model.readable
    worst = 0.0
    seen = {"contact": False, "slip": False, "ground": False}
    for k in range(STEPS.get(name, 3000)):
        pwm, servo = inputs(k)
        kernel.step(pwm, servo)
        model.step(pwm, servo)
        diff = _close(kernel._s, model._s)
        worst = max(worst, diff)
        assert diff <= TOLERANCE, f"{name}: step {k}: states differ by {diff:.3g}"
        a, b = kernel.state(), model.state()
        assert (a.contact.in_contact, a.contact.slipping, a.on_ground, a.crashed) == (
            b.contact.in_contact,
            b.contact.slipping,
            b.on_ground,
            b.crashed,
        ), f"{name}: step {k}"
        seen["contact"] |= a.contact.in_contact
        seen["slip"] |= a.contact.slipping
        seen["ground"] |= a.on_ground
    # each scenario exercised what it is named for
    if name.startswith("slope"):
        assert seen["contact"]
    if name == "slope-stick-then-slip":
        assert seen["slip"]
    if name == "ground-rest-and-lift-off":
        assert seen["ground"] and not kernel.state().on_ground  # rested, then lifted off
    assert not kernel.crashed


@pytest.mark.skipif(world_module._compiled is None, reason="the C kernel was not built (no C compiler at install)")
@pytest.mark.parametrize("name", list(SCENARIOS))
def test_the_compiled_kernel_steps_as_the_python_kernel_bit_for_bit(name: str) -> None:
    """The C kernel (sitl/physics/_kernel.c) does the Python kernel's arithmetic in its order, without fused
    multiply-adds: every state, the first step's derivative (the accelerometer's sample before a step) and every
    sensor sample equal, not merely close."""
    scn, inputs = SCENARIOS[name]()
    c, py = World(X680, scn, seed=3), World(X680, scn, seed=3, compiled=False)
    assert (c.kernel, py.kernel) == ("c", "python")
    assert c.attitude_sample() == py.attitude_sample()  # before any step: the derivative at the initial state
    for k in range(STEPS.get(name, 3000)):
        pwm, servo = inputs(k)
        c.step(pwm, servo)
        py.step(pwm, servo)
        assert c._s == py._s, f"{name}: step {k}"
        assert c.sensor_samples() == py.sensor_samples(), f"{name}: step {k}"
    assert c.state() == py.state()


def test_the_world_says_which_kernel_it_runs() -> None:
    scn, _ = _free_flight()
    assert World(X680, scn, seed=1, readable=True).kernel == "readable"
    assert World(X680, scn, seed=1, compiled=False).kernel == "python"
    assert World(X680, scn, seed=1).kernel == ("python" if world_module._compiled is None else "c")


def test_without_the_compiled_kernel_the_world_steps_the_python_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    """An install without a C compiler has no `_kernel` module: the world then runs the Python kernel (and the
    SITL says so), with the results the compiled kernel gives where it is built."""
    scn, inputs = _free_flight()
    reference = World(X680, scn, seed=1)  # the compiled kernel where built, stepped before it is taken away
    states = []
    for k in range(500):
        reference.step(*inputs(k))
        states.append(list(reference._s))
    monkeypatch.setattr(world_module, "_compiled", None)
    assert not World.compiled_kernel_built()
    fallback = World(X680, scn, seed=1)
    assert fallback.kernel == "python"
    for k in range(500):
        fallback.step(*inputs(k))
        assert fallback._s == states[k], f"step {k}"


def _bits(value: object) -> object:
    """`value` with every float as its exact bits (float.hex: -0.0 and 0.0 differ), for bit-for-bit comparisons."""
    if isinstance(value, float):
        return value.hex()
    if isinstance(value, tuple):
        return tuple(_bits(v) for v in value)
    return value


def _random_quat(rng: random.Random, near: tuple[float, ...] | None = None, spread: float = 1.0) -> tuple[float, ...]:
    """A unit quaternion: uniform, or `near` moved by up to `spread` per component (then normalised)."""
    base = near or (0.0, 0.0, 0.0, 0.0)
    q = [b + rng.uniform(-spread, spread) for b in base]
    n = math.sqrt(sum(c * c for c in q))
    return tuple(c / n for c in q)


def _attitude_cases(seed: int) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
    """(target, body) pairs: far apart, close, a few ulps apart, identical, and opposite hemispheres."""
    rng = random.Random(seed)
    cases = []
    for k in range(3000):
        body = _random_quat(rng)
        spread = (1.0, 0.1, 1e-4, 1e-9, 1e-15, 0.0)[k % 6]
        target = body if spread == 0.0 else _random_quat(rng, body, spread)
        cases.append((target, body if k % 7 else tuple(-c for c in body)))
    cases.append(((1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)))
    return cases


@pytest.mark.skipif(attitude_module._compiled is None, reason="the C kernel was not built (no C compiler at install)")
def test_the_compiled_attitude_geometry_is_the_python_one_bit_for_bit() -> None:
    """thrust_heading_rotation_angles, _rate_targets, _shaped_rates and _advanced_attitude in C (`_kernel.c`) give
    the Python functions' results exactly, over far, close and equal attitudes (tilt errors past the yaw hand-back
    too), limited and unlimited rates."""
    rng = random.Random(5)
    for target, body in _attitude_cases(4):
        assert _bits(attitude_module.thrust_heading_rotation_angles(target, body)) == _bits(
            attitude_module._python_thrust_heading_rotation_angles(target, body)
        )
        rates = tuple(rng.uniform(-3.0, 3.0) for _ in range(3))
        cur = tuple(rng.uniform(-3.0, 3.0) for _ in range(3))
        rate_max = (rng.choice((0.0, 1.0, 5.0)), rng.choice((0.0, 2.0)), rng.choice((0.0, 0.5)))
        accel = (rng.choice((0.0, 19.2)), rng.choice((0.0, 19.2, 1.0)), rng.choice((0.0, 4.7)))
        p, dt = rng.choice((0.0, 1.0 / 0.15, 100.0)), rng.choice((0.0025, 0.003, 1e-4))
        args = (body, target, rates, rate_max, any(m > 0.0 for m in rate_max), cur, accel, p, dt)
        assert _bits(attitude_module._shaped_rates(*args)) == _bits(attitude_module._python_shaped_rates(*args))
        angle_p, angle_accel = (4.5, 4.5, rng.choice((0.0, 4.5))), (rng.choice((0.0, 9.6)), 9.6, 2.4)
        targets = (target, body, rates, angle_p, angle_accel, rate_max, rng.uniform(-1.0, 1.0), dt)
        assert _bits(attitude_module._rate_targets(*targets)) == _bits(attitude_module._python_rate_targets(*targets))
        for r in (rates, (0.0, 0.0, 0.0), (1e-10, 0.0, -1e-10)):
            assert _bits(attitude_module._advanced_attitude(body, r, dt)) == _bits(
                attitude_module._python_advanced_attitude(body, r, dt)
            )


@pytest.mark.skipif(mixer_module._compiled is None, reason="the C kernel was not built (no C compiler at install)")
def test_the_compiled_mixer_is_the_python_one_bit_for_bit() -> None:
    """_mix_core in C (`_kernel.c`) gives the Python function's PWMs, thrusts and limit flags exactly: demands in and
    out of range, spooling and spooled, with and without the voltage compensation and a collective ceiling, three
    thrust curves and yaw headrooms."""
    rng = random.Random(8)
    for expo, headroom in ((0.65, 200.0), (0.0, 0.0), (1.0, 500.0)):
        consts = mixer_module._mix_constants(MixerParams(thst_expo=expo, yaw_headroom=headroom))
        for k in range(4000):
            spread = (0.05, 0.4, 1.5)[k % 3]
            roll, pitch, yaw = (rng.uniform(-spread, spread) for _ in range(3))
            throttle = rng.uniform(-0.2, 1.2)
            spool = rng.choice((1.0, 1.0, rng.uniform(0.01, 1.0)))
            avg_max = rng.choice((1.0, rng.uniform(0.0, 1.0)))
            compensated = k % 2 == 1
            lift_max, v_filt = (rng.uniform(0.7, 1.0), rng.uniform(0.8, 1.0)) if compensated else (1.0, 1.0)
            args = (roll, pitch, yaw, throttle, spool, avg_max, lift_max, v_filt, compensated, consts)
            assert _bits(mixer_module._mix_core(*args)) == _bits(mixer_module._python_mix_core(*args)), args

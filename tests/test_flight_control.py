"""The flying contact-force controller (companion/control/flight.py): force balance, signs, limits, trim, stability."""

import dataclasses
import math

import pytest

from companion.control.flight import (
    FLIGHT_RBF,
    MAX_DT_S,
    FlightController,
    FlightControlParams,
    FlightReference,
)
from companion.control.state import VehicleState
from companion.mission import Geometry

P = FlightControlParams()
W = P.mass_kg * P.gravity_m_s2
DT = 0.01
UP = (0.0, 0.0, 1.0)
ZERO = (0.0, 0.0, 0.0)


def slope_normal(deg: float) -> tuple[float, float, float]:
    phi = math.radians(deg)
    return (-math.sin(phi), 0.0, math.cos(phi))


def state(pos=ZERO, vel=ZERO) -> VehicleState:
    return VehicleState(pos, vel, ZERO, ZERO)


def free_ref(pos=ZERO, vel=ZERO, acc=ZERO, normal=UP) -> FlightReference:
    return FlightReference(pos, vel, acc, normal)


def contact_ref(force_n: float, normal, pos=ZERO, rate_n_s: float = 0.0) -> FlightReference:
    return FlightReference(pos, ZERO, ZERO, normal, True, force_n, rate_n_s)


def add(a, b, k=1.0):
    return (a[0] + k * b[0], a[1] + k * b[1], a[2] + k * b[2])


def dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def weights(c: FlightController) -> list[list[float]]:
    return [list(ch.rbf.weights) if ch.rbf is not None else [] for ch in c.channels]


# ---- free flight ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["rbfnn", "ngftsmc"])
def test_hover_with_zero_error_commands_the_weight_level(method):
    c = FlightController(P, method)
    for _ in range(20):
        out = c.step(state((1.0, -2.0, 3.0)), free_ref((1.0, -2.0, 3.0)), DT)
    assert out.thrust_vec_n == pytest.approx((0.0, 0.0, W), abs=1e-12)
    assert out.thrust_n == pytest.approx(W)
    assert out.euler_rad == pytest.approx(ZERO, abs=1e-12)
    assert out.force_cmd_n == 0.0
    assert not out.tilt_limited and not out.thrust_limited
    # out of contact the arm is along -n of the configured surface at the level plan: atan2(n_z, -n_x)
    out = c.step(state(), free_ref(normal=slope_normal(30.0)), DT)
    assert out.arm_joint_rad == pytest.approx(math.radians(60.0))


def test_reference_acceleration_is_fed_forward_as_m_a():
    c = FlightController(P, "ngftsmc")
    out = c.step(state(), free_ref(acc=(0.5, -0.2, 1.0)), DT)
    assert out.thrust_vec_n == pytest.approx((P.mass_kg * 0.5, -P.mass_kg * 0.2, W + P.mass_kg * 1.0), abs=1e-12)


@pytest.mark.parametrize("method", ["rbfnn", "ngftsmc"])
def test_position_error_signs(method):
    # vehicle 0.2 m beyond the reference along +x: thrust tilts towards -x (negative pitch)
    out = FlightController(P, method).step(state((0.2, 0.0, 0.0)), free_ref(), DT)
    assert out.thrust_vec_n[0] < -0.1
    assert out.euler_rad[1] < -0.01
    assert out.euler_rad[0] == pytest.approx(0.0, abs=1e-12)
    # +y error: thrust towards -y, which is a positive roll (R e3 = (., -sin(roll), .))
    out = FlightController(P, method).step(state((0.0, 0.2, 0.0)), free_ref(), DT)
    assert out.thrust_vec_n[1] < -0.1
    assert out.euler_rad[0] > 0.01
    # too high: less than the weight; too low: more
    assert FlightController(P, method).step(state((0.0, 0.0, 0.2)), free_ref(), DT).thrust_n < W - 0.1
    assert FlightController(P, method).step(state((0.0, 0.0, -0.2)), free_ref(), DT).thrust_n > W + 0.1
    # moving away from the reference along +x also pushes back (damping)
    assert FlightController(P, method).step(state(vel=(0.3, 0.0, 0.0)), free_ref(), DT).thrust_vec_n[0] < -0.1


def test_attitude_is_the_direction_of_the_thrust_vector():
    out = FlightController(P).step(state((0.3, -0.2, 0.1)), free_ref(), DT)
    tx, ty, tz = out.thrust_vec_n
    mag = math.sqrt(tx * tx + ty * ty + tz * tz)
    roll, pitch, yaw = out.euler_rad
    assert yaw == 0.0
    # R e3 at yaw 0 (ZYX) = (cos roll sin pitch, -sin roll, cos roll cos pitch)
    assert (math.cos(roll) * math.sin(pitch), -math.sin(roll), math.cos(roll) * math.cos(pitch)) == pytest.approx(
        (tx / mag, ty / mag, tz / mag), abs=1e-12
    )


def test_tilt_limit_shortens_the_horizontal_part_only():
    out = FlightController(P).step(state((10.0, 0.0, 0.0)), free_ref(), DT)
    tx, _, tz = out.thrust_vec_n
    assert out.tilt_limited
    assert tz == pytest.approx(W)  # vertical part kept: weight support first
    assert math.degrees(math.atan2(-tx, tz)) == pytest.approx(P.tilt_max_deg)
    assert out.euler_rad[1] == pytest.approx(-math.radians(P.tilt_max_deg))
    tighter = FlightController(FlightControlParams(tilt_max_deg=10.0)).step(state((10.0, 0.0, 0.0)), free_ref(), DT)
    assert tighter.euler_rad[1] == pytest.approx(-math.radians(10.0))


def test_thrust_limits():
    far_below = FlightController(P).step(state((0.0, 0.0, -50.0)), free_ref(), DT)
    assert far_below.thrust_limited
    assert far_below.thrust_n == P.thrust_max_n
    # far above: the vertical part is floored at a tenth of the weight (never pointing down)
    far_above = FlightController(P).step(state((0.0, 0.0, 50.0)), free_ref(), DT)
    assert far_above.thrust_vec_n[2] == pytest.approx(0.1 * W)
    assert far_above.thrust_n == pytest.approx(0.1 * W)
    floor = FlightController(FlightControlParams(thrust_min_n=5.0)).step(state((0.0, 0.0, 50.0)), free_ref(), DT)
    assert floor.thrust_n == 5.0 and floor.thrust_limited
    with pytest.raises(ValueError, match="thrust_max_n"):
        FlightControlParams(thrust_min_n=10.0, thrust_max_n=10.0)


# ---- contact -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("slope_deg", [0.0, 30.0, 60.0, 90.0])
def test_contact_force_balance_along_the_normal(slope_deg):
    n = slope_normal(slope_deg)
    f = 6.0
    c = FlightController(P, "ngftsmc")
    out = c.step(state(), contact_ref(f, n), DT)
    # zero error: T = m g e3 - f n exactly, so T.n = m g n_z - f
    assert out.thrust_vec_n == pytest.approx((-f * n[0], -f * n[1], W - f * n[2]), abs=1e-12)
    assert out.force_cmd_n == f
    assert dot(out.thrust_vec_n, n) == pytest.approx(W * n[2] - f)
    # with a tangential error too, the normal part of T is still the force balance
    tangent = (n[2], 0.0, -n[0])
    out = FlightController(P, "ngftsmc").step(state(add(add(ZERO, tangent, 0.05), n, 0.1)), contact_ref(f, n), DT)
    assert not out.tilt_limited
    assert dot(out.thrust_vec_n, n) == pytest.approx(W * n[2] - f, abs=1e-9)
    assert dot(out.virtual_force_n, n) == pytest.approx(0.0, abs=1e-12)
    assert dot(out.position_error_m, n) == pytest.approx(0.0, abs=1e-12)
    assert dot(out.position_error_m, tangent) == pytest.approx(0.05)


@pytest.mark.parametrize("method", ["rbfnn", "ngftsmc"])
def test_contact_ignores_an_error_along_the_normal(method):
    n = slope_normal(30.0)
    ref = contact_ref(8.0, n, pos=(0.1, 0.0, 0.2))
    a, b = FlightController(P, method), FlightController(P, method)
    for _ in range(50):
        at_ref = a.step(state(ref.pos_m), ref, DT)
        off_n = b.step(state(add(ref.pos_m, n, 0.15), vel=(0.2 * n[0], 0.0, 0.2 * n[2])), ref, DT)
    assert off_n.thrust_vec_n == pytest.approx(at_ref.thrust_vec_n, abs=1e-12)
    assert off_n.euler_rad == pytest.approx(at_ref.euler_rad, abs=1e-12)
    assert weights(a) == weights(b)
    # out of contact the same normal error is acted on
    free = FlightController(P, method).step(state(add(ZERO, n, 0.15)), free_ref(normal=n), DT)
    assert dot(free.thrust_vec_n, n) < W * n[2] - 0.1


def test_arm_and_pitch_feedforward_follow_the_planned_equilibrium():
    n = slope_normal(30.0)
    g = Geometry(n, P.arm_length_m, P.arm_base_offset_m, W)
    f, rate = 7.0, 2.5
    out = FlightController(P).step(state((0.05, 0.0, 0.0)), contact_ref(f, n, rate_n_s=rate), DT)
    assert out.arm_joint_rad == pytest.approx(g.arm_joint_rad(f))
    h = 1e-6  # d(pitch)/df numerically, times the force rate
    dpitch_df = (g.pitch(f + h) - g.pitch(f - h)) / (2 * h)
    assert out.body_rates_ff_rad_s == pytest.approx((0.0, dpitch_df * rate, 0.0), rel=1e-6)
    assert out.body_rates_ff_rad_s[1] > 0.0  # a slope rising along +x: more force tilts the thrust further to +x


def test_force_trim_integrates_the_error_and_is_clamped():
    n = slope_normal(30.0)
    # the tilt limit out of the way: the trim's own bound is shown (against the tilt limit it does not wind up:
    # test_the_force_trim_does_not_wind_up_against_the_tilt_limit)
    c = FlightController(dataclasses.replace(P, tilt_max_deg=70.0))
    ref = contact_ref(10.0, n)
    out = c.step(state(), ref, DT, measured_force_n=8.0)
    # the gain is raised by W / |T_plan| (capped at 2) where the equilibrium needs little collective thrust
    t_plan = math.hypot(10.0 * n[0], W - 10.0 * n[2])
    step = P.force_trim_gain_1_s * min(2.0, W / t_plan) * 2.0 * DT  # 0.08 N per cycle times that factor
    assert out.force_trim_n == pytest.approx(step)
    assert out.force_cmd_n == pytest.approx(10.0 + step)
    for _ in range(9):
        out = c.step(state(), ref, DT, measured_force_n=8.0)
    assert out.force_trim_n == pytest.approx(10 * step)
    # no measurement: the trim holds
    assert c.step(state(), ref, DT, measured_force_n=None).force_trim_n == pytest.approx(10 * step)
    assert c.step(state(), ref, DT, measured_force_n=math.nan).force_trim_n == pytest.approx(10 * step)
    for _ in range(100):
        out = c.step(state(), ref, DT, measured_force_n=8.0)
    assert out.force_trim_n == P.force_trim_max_n
    assert out.force_cmd_n == pytest.approx(10.0 + P.force_trim_max_n)
    # out of contact: no force commanded, the trim untouched; reset clears it
    out = c.step(state(), free_ref(normal=n), DT, measured_force_n=0.0)
    assert out.force_cmd_n == 0.0 and c.force_trim_n == P.force_trim_max_n
    c.reset_force_trim()
    assert c.force_trim_n == 0.0
    for _ in range(200):
        out = c.step(state(), ref, DT, measured_force_n=14.0)
    assert out.force_trim_n == -P.force_trim_max_n
    # a long gap is clamped to MAX_DT_S
    c.reset_force_trim()
    assert c.step(state(), ref, 5.0, measured_force_n=9.0).force_trim_n == pytest.approx(
        P.force_trim_gain_1_s * min(2.0, W / t_plan) * 1.0 * MAX_DT_S
    )


def test_a_measured_force_scale_is_fed_forward_and_divides_the_trim_gain():
    # a load cell showing 1.25 N per commanded newton (the vehicle 25 % heavier than configured): the profile is
    # commanded divided by it, and the trim (on what the scale leaves) moves 1.25 times slower
    n = slope_normal(30.0)
    ref = contact_ref(10.0, n)
    t_plan = math.hypot(10.0 * n[0], W - 10.0 * n[2])
    step = P.force_trim_gain_1_s * min(2.0, W / t_plan) * 2.0 * DT
    c = FlightController(P)
    assert c.step(state(), ref, DT, None, force_scale=1.25).force_cmd_n == pytest.approx(8.0)
    out = c.step(state(), ref, DT, 8.0, force_scale=1.25)
    assert out.force_trim_n == pytest.approx(step / 1.25)
    assert out.force_cmd_n == pytest.approx(8.0 + step / 1.25)
    # the thrust vector carries the scaled force: its normal part is W n_z - f / scale
    assert dot(out.thrust_vec_n, n) == pytest.approx(W * n[2] - out.force_cmd_n, abs=0.2)
    for bad in (0.0, -1.0, 0.2, 5.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="force_scale"):
            c.step(state(), ref, DT, 8.0, force_scale=bad)
    assert c.force_trim_n == pytest.approx(step / 1.25)  # unchanged by the refused calls


def _output_steps(params: FlightControlParams, normal, force_n: float = 10.0) -> tuple[float, float]:
    """Cycle-to-cycle change (rms) of the channels' output in mission x and y under noisy position and velocity
    (1 mm, 5 mm/s, the x680 preset's motion capture) while pressing `force_n`."""
    import random

    rng = random.Random(3)
    c = FlightController(params)
    prev, dx, dy = None, [], []
    for _ in range(400):
        s = state((rng.gauss(0, 0.001), rng.gauss(0, 0.001), 0.0), (rng.gauss(0, 0.005), rng.gauss(0, 0.005), 0.0))
        u = c.step(s, contact_ref(force_n, normal), DT, force_n).virtual_force_n
        if prev is not None:
            dx.append(u[0] - prev[0])
            dy.append(u[1] - prev[1])
        prev = u
    return math.sqrt(sum(d * d for d in dx) / len(dx)), math.sqrt(sum(d * d for d in dy) / len(dy))


def test_contact_low_pass_takes_the_noise_chatter_out_of_the_output():
    slope = slope_normal(30.0)
    raw = _output_steps(FlightControlParams(contact_filter_s=0.0), slope)
    filt = _output_steps(P, slope)
    # in the plane of the normal (x here) always: k = dt / tau = 0.2 of the step passes
    assert filt[0] < 0.4 * raw[0]
    # sideways only where the collective is small: a 10 N push on a 30 deg slope needs |T| ~ 10 N of the 17.7 N
    # weight (W / |T| ~ 1.7, below contact_lateral_filter_from): not filtered
    assert filt[1] == pytest.approx(raw[1], rel=1e-9)
    # 15 N on a 15 deg slope from above needs |T| ~ 5 N (W / |T| ~ 3.5, past contact_lateral_filter_full): filtered
    shallow = slope_normal(15.0)
    raw_y = _output_steps(FlightControlParams(contact_filter_s=0.0), shallow, 15.0)[1]
    assert _output_steps(P, shallow, 15.0)[1] < 0.4 * raw_y
    with pytest.raises(ValueError, match="contact_lateral_filter_full"):
        FlightControlParams(contact_lateral_filter_from=2.5, contact_lateral_filter_full=2.0)


def test_force_command_never_pulls():
    c = FlightController(FlightControlParams(force_trim_max_n=4.0))
    for _ in range(200):
        out = c.step(state(), contact_ref(1.0, UP), DT, measured_force_n=5.0)
    assert out.force_trim_n == -4.0
    assert out.force_cmd_n == 0.0


# ---- validation, adaptation ----------------------------------------------------------------------------


def test_invalid_inputs_raise_and_change_nothing():
    n = slope_normal(30.0)
    c = FlightController(P)
    for _ in range(30):
        c.step(state((0.2, 0.1, -0.1)), contact_ref(5.0, n), DT, measured_force_n=4.0)
    w0, trim0 = weights(c), c.force_trim_n
    assert trim0 != 0.0 and any(abs(x) > 0.0 for row in w0 for x in row)
    bad_states = [
        state((math.nan, 0.0, 0.0)),
        state(vel=(0.0, math.inf, 0.0)),
        VehicleState(ZERO, ZERO, (0.0, math.nan, 0.0), ZERO),
        VehicleState(ZERO, ZERO, ZERO, (0.0, 0.0, -math.inf)),
    ]
    for s in bad_states:
        with pytest.raises(ValueError, match="not finite"):
            c.step(s, contact_ref(5.0, n), DT, measured_force_n=0.0)
    for dt in (0.0, -0.01, math.nan, math.inf):
        with pytest.raises(ValueError, match="dt_s"):
            c.step(state(), contact_ref(5.0, n), dt, measured_force_n=0.0)
    with pytest.raises(ValueError, match="force_n"):
        c.step(state(), FlightReference(ZERO, ZERO, ZERO, n, False, 2.0), DT)
    with pytest.raises(ValueError, match="force_n"):
        c.step(state(), contact_ref(-1.0, n), DT, measured_force_n=0.0)
    with pytest.raises(ValueError, match="force_rate_n_s"):
        c.step(state(), contact_ref(5.0, n, rate_n_s=math.nan), DT, measured_force_n=0.0)
    assert weights(c) == w0
    assert c.force_trim_n == trim0
    with pytest.raises(ValueError, match="method"):
        FlightController(P, "pid")  # type: ignore[arg-type]


def test_rbf_weights_stay_within_the_bound_under_a_long_constant_error():
    c = FlightController(P, "rbfnn")
    norms = []
    for _ in range(3000):  # 30 s of a 0.5 m error the loop is not allowed to remove
        out = c.step(state((0.5, -0.5, 0.5)), free_ref(), DT)
        norms.append([ch.weight_norm for ch in out.channels])
    assert max(max(row) for row in norms) <= FLIGHT_RBF.weight_bound * (1 + 1e-12)
    assert min(norms[-1]) == pytest.approx(FLIGHT_RBF.weight_bound)  # it did learn, up to the bound
    assert all(ch.adapted for ch in out.channels)


def test_plain_ngftsmc_does_not_adapt():
    c = FlightController(P, "ngftsmc")
    assert all(ch.rbf is None for ch in c.channels)
    first = c.step(state((0.2, 0.0, 0.0)), free_ref(), DT)
    for _ in range(200):
        out = c.step(state((0.2, 0.0, 0.0)), free_ref(), DT)
    assert out.thrust_vec_n == first.thrust_vec_n  # memoryless: same error, same command
    assert not any(ch.adapted for ch in out.channels)
    assert all(ch.weight_norm == 0.0 for ch in out.channels)
    # the adaptive method does change its command under the same error
    a = FlightController(P, "rbfnn")
    a_first = a.step(state((0.2, 0.0, 0.0)), free_ref(), DT)
    for _ in range(200):
        a_out = a.step(state((0.2, 0.0, 0.0)), free_ref(), DT)
    assert abs(a_out.thrust_vec_n[0] - a_first.thrust_vec_n[0]) > 0.05


# ---- discrete-time stability margin --------------------------------------------------------------------

LAG_S = 0.1  # first-order lag on the horizontal force: a crude stand-in for the autopilot's attitude loop


def step_response(period_s: float, method: str, x0_m: float = 0.3, horizon_s: float = 10.0) -> list[float]:
    """x after each control period: x'' = F / m, F' = (F_cmd - F) / LAG_S, F_cmd = T_d.x held over the period
    (zero-order hold; the plant is integrated in 1 ms substeps, exact lag decay per substep)."""
    c = FlightController(P, method)  # type: ignore[arg-type]
    m = P.mass_kg
    x, v, f = x0_m, 0.0, 0.0
    sub = max(1, round(period_s / 1e-3))
    h = period_s / sub
    decay = 1.0 - math.exp(-h / LAG_S)
    xs = []
    for _ in range(round(horizon_s / period_s)):
        f_cmd = c.step(state((x, 0.0, 0.0), (v, 0.0, 0.0)), free_ref(), period_s).thrust_vec_n[0]
        for _ in range(sub):
            f += decay * (f_cmd - f)
            v += f / m * h
            x += v * h
        xs.append(x)
    return xs


def converged(xs: list[float], period_s: float) -> bool:
    """Below 1 cm over the last 2 s of the 10 s run."""
    return max(abs(x) for x in xs[-max(1, round(2.0 / period_s)) :]) < 0.01


@pytest.mark.parametrize("method", ["rbfnn", "ngftsmc"])
@pytest.mark.parametrize("rate_hz", [50.0, 100.0, 250.0])
def test_step_response_decays_without_sustained_oscillation(method, rate_hz):
    period = 1.0 / rate_hz
    xs = step_response(period, method)
    t_in = next(i for i in range(len(xs)) if all(abs(x) < 0.01 for x in xs[i:])) * period
    assert t_in < 5.0  # found ~2.2 s (ngftsmc) and ~2.9 s (rbfnn) at all three rates
    last_2s = xs[-round(2.0 / period) :]
    assert max(abs(x) for x in last_2s) < 1e-3  # no limit cycle: the residual is sub-millimetre
    assert min(xs) > -0.1  # overshoot below a third of the step (found 0.05 m with rbfnn, ~0 with ngftsmc)


def test_stability_margin_sweep_over_the_control_period():
    # Found with this plant: the largest period that still converges is 0.26 s for rbfnn and 0.36 s for ngftsmc
    # (1 cm over the last 2 s of 10 s; 10 ms sweep), i.e. >= 13x the slowest supported period (50 Hz). The RBF
    # adaptation step is clamped at MAX_DT_S = 0.1 s, so the sweep past that is a margin on the feedback alone.
    largest = {}
    for method in ("rbfnn", "ngftsmc"):
        periods = [round(0.02 * k, 2) for k in range(1, 26)]  # 0.02 .. 0.5 s
        ok = [converged(step_response(p, method), p) for p in periods]
        first_bad = ok.index(False)
        assert all(ok[:first_bad])
        largest[method] = periods[first_bad - 1]
    assert largest["rbfnn"] >= 0.2
    assert largest["ngftsmc"] >= 0.3
    assert largest["rbfnn"] < 0.5 and largest["ngftsmc"] < 0.5  # the sweep does find the edge


def test_the_force_trim_does_not_wind_up_against_the_tilt_limit():
    """On a wall a force beyond the tilt limit's reach: the command is cut, and a shortfall is not integrated while it
    is (the trim wound up to its bound kept the command there through the release, the vehicle pivoted about the
    tip and a rotor struck the target); a surplus still is, and once uncut the shortfall integrates again."""
    wall = (-1.0, 0.0, 0.0)
    c = FlightController(P)
    out = c.step(state(), contact_ref(25.0, wall), DT, measured_force_n=12.0)
    assert out.tilt_limited  # atan(25 / W) = 54.8 deg, beyond the 40 deg limit
    first = out.force_trim_n
    assert first > 0.0  # the first cycle had no cut before it
    for _ in range(100):
        out = c.step(state(), contact_ref(25.0, wall), DT, measured_force_n=12.0)
        assert out.tilt_limited and out.force_trim_n == first
    out = c.step(state(), contact_ref(25.0, wall), DT, measured_force_n=26.0)  # a surplus: integrated
    assert out.force_trim_n < first
    c = FlightController(P)
    for _ in range(10):  # within reach: the shortfall integrates every cycle
        out = c.step(state(), contact_ref(8.0, wall), DT, measured_force_n=7.0)
    step = out.force_trim_n / 10
    assert not out.tilt_limited and step > 0.0
    assert c.step(state(), contact_ref(8.0, wall), DT, measured_force_n=7.0).force_trim_n == pytest.approx(11 * step)

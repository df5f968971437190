"""Sliding-mode channel (Eqs. 9-15) and RBF estimator (Eqs. 18-24): signs, bounds, adaptation."""

import math

import pytest

from companion.control.model import RbfParams, SlidingModeGains
from companion.control.rbf import RbfNetwork
from companion.control.sliding_mode import SlidingModeChannel, sig_pow

SLOW = SlidingModeGains(alpha1=2.0, beta1=0.5, alpha2=2.0, beta2=0.5)


def test_sig_pow_keeps_sign():
    assert sig_pow(8.0, 1 / 3) == pytest.approx(2.0)
    assert sig_pow(-8.0, 1 / 3) == pytest.approx(-2.0)
    assert sig_pow(0.0, 0.6) == 0.0


def test_sliding_surface_eq9():
    ch = SlidingModeChannel(SlidingModeGains())
    e, ed = 0.01, -0.3
    assert ch.sliding_surface(e, ed) == pytest.approx(ed + 200 * e + 10 * e**0.6)
    assert ch.sliding_surface(-e, -ed) == pytest.approx(-ch.sliding_surface(e, ed))


@pytest.mark.parametrize("e", [0.0, 1e-300, -1e-300, 1e-12, -1e-9])
@pytest.mark.parametrize("e_dot", [1.0, -50.0, 1e3])
def test_singular_term_stays_finite_at_zero_error(e, e_dot):
    g = SlidingModeGains()
    ch = SlidingModeChannel(g)
    term = ch.surface_rate_terms(e, e_dot)
    assert math.isfinite(term)
    bound = (g.alpha1 + g.beta1 * g.mu1 / g.nu1 * g.singular_band ** (g.mu1 / g.nu1 - 1.0)) * abs(e_dot)
    assert abs(term) <= bound * (1 + 1e-12)
    out = ch.step(e, e_dot, 0.0, -9.8, 1.8, 1e-3)
    assert math.isfinite(out.u)


def test_singular_term_is_exact_outside_the_band():
    g = SlidingModeGains()
    ch = SlidingModeChannel(g)
    e, ed = 0.05, 0.2
    assert ch.surface_rate_terms(e, ed) == pytest.approx(200 * ed + 10 * 0.6 * e ** (-0.4) * ed)


def test_model_based_equivalent_control_cancels_the_model():
    """With the exact model and s = 0, s' = 0: u / G equals q_d'' - drift - S."""
    ch = SlidingModeChannel(SlidingModeGains())
    out = ch.step(0.0, 0.0, 0.5, -9.8, 1.8, 1e-3)
    assert out.u == pytest.approx(1.8 * (0.5 + 9.8))
    assert out.u_sw == 0.0


def _closed_loop(channel, d=5.0, g=2.0, t_end=20.0, dt=1e-3, e0=0.2):
    """Plant e'' = u / G - d (constant unknown disturbance). Returns (final e, max |W|, outputs)."""
    e, ed = e0, 0.0
    max_w = 0.0
    for _ in range(int(t_end / dt)):
        out = channel.step(e, ed, 0.0, 0.0, g, dt)
        ed += (out.u / g - d) * dt
        e += ed * dt
        max_w = max(max_w, out.weight_norm)
        if not math.isfinite(e) or abs(e) > 1e6:
            break
    return e, max_w


class FlippedSign(RbfNetwork):
    """The adaptation law with the opposite sign: W_hat' = +xi s h / G."""

    def adapt(self, s, h, input_gain, dt_s, saturated):
        return super().adapt(-s, h, input_gain, dt_s, saturated)


def test_adaptation_sign_learns_the_disturbance_and_flipped_sign_runs_away():
    params = RbfParams(learning_rate_xi=5.0, paper_exact=True)
    good = SlidingModeChannel(SLOW, params)
    e_good, w_good = _closed_loop(good)
    assert abs(e_good) < 1e-6
    # the weights converged to the equivalent control G d = 10 (h ~ 1 near the origin with b = 10)
    assert sum(good.rbf.weights) == pytest.approx(10.0, rel=0.02)

    bad = SlidingModeChannel(SLOW, params)
    bad.rbf = FlippedSign(params)
    e_bad, w_bad = _closed_loop(bad)
    assert abs(e_bad) > 1.0
    assert w_bad > 20 * w_good


def test_weights_stay_in_their_ball_under_sustained_disturbance():
    params = RbfParams(learning_rate_xi=50.0, weight_bound=3.0)
    ch = SlidingModeChannel(SLOW, params)
    _, max_w = _closed_loop(ch, d=50.0)
    assert max_w <= 3.0 + 1e-12
    # paper_exact has no bound: the same case goes past it
    ch2 = SlidingModeChannel(SLOW, RbfParams(learning_rate_xi=50.0, weight_bound=3.0, paper_exact=True))
    _, max_w2 = _closed_loop(ch2, d=50.0)
    assert max_w2 > 3.0


def test_adaptation_frozen_while_saturated_unless_paper_exact():
    ch = SlidingModeChannel(SLOW, RbfParams(), u_min=0.0, u_max=1.0)
    out = ch.step(-1.0, 0.0, 0.0, 0.0, 1.0, 0.01)  # wants u >> 1
    assert out.saturated and out.u == 1.0
    assert not out.adapted and ch.rbf.weights == [0.0] * 5
    exact = SlidingModeChannel(SLOW, RbfParams(paper_exact=True), u_min=0.0, u_max=1.0)
    out = exact.step(-1.0, 0.0, 0.0, 0.0, 1.0, 0.01)
    assert out.saturated and out.adapted and any(w != 0.0 for w in exact.rbf.weights)


def test_rbf_activation_table2():
    net = RbfNetwork(RbfParams())
    h = net.activations(0.0, 0.0)
    assert len(h) == 5
    assert h[2] == 1.0
    assert h[0] == pytest.approx(math.exp(-2.0 / 200.0))
    assert net.output(h) == 0.0  # W_hat(0) = 0


def test_limits_are_validated():
    with pytest.raises(ValueError, match="u_min"):
        SlidingModeChannel(SLOW, None, u_min=1.0, u_max=1.0)

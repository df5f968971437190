"""One non-singular global fast terminal sliding-mode channel (SPEC section 4, Eqs. 9-15).

For a coordinate q with reference q_d, error e = q - q_d and plant q'' = drift + u / G:

    s       = e' + alpha1 e + beta1 sig(e)^(mu1/nu1)                      (Eq. 9)
    S       = alpha1 e' + beta1 (mu1/nu1) max(|e|, band)^(mu1/nu1 - 1) e'  (the e-terms of s', Eq. 11)
    u_eq    = G (q_d'' - drift - S)                                        (model-based, Eq. 13)
            | W_hat^T h(e, e')                                             (RBF estimate, Eq. 18)
    u_sw    = -G (alpha2 s + beta2 sig(s)^(mu2/nu2))                       (Eq. 14)
    u       = clamp(u_eq + u_sw, u_min, u_max)

sig(x)^p = |x|^p sgn(x). The singular term |e|^(mu1/nu1 - 1) e' (exponent -2/5 with Table 2) is
unbounded as e -> 0 with e' != 0; |e| is floored at `singular_band` there, which bounds the
term's gain on e' by beta1 (mu1/nu1) band^(mu1/nu1 - 1). (The paper's printed Eq. 11 carries an
extra sgn(e) factor on this term; the derivative of Eq. 9 has none, and neither does this code.)
"""

from __future__ import annotations

import dataclasses
import math

from companion.control.model import RbfParams, SlidingModeGains
from companion.control.rbf import RbfNetwork


def sig_pow(x: float, p: float) -> float:
    """|x|^p sgn(x), defined as 0 at x = 0."""
    if x > 0.0:
        return x**p
    if x < 0.0:
        return -((-x) ** p)
    return 0.0


@dataclasses.dataclass(frozen=True, slots=True)
class ChannelOutput:
    """What one channel computed on one step (units of the channel's input u)."""

    u: float  # applied (clamped) input
    u_eq: float  # equivalent part: model-based or RBF estimate
    u_sw: float  # switching (reaching-law) part
    s: float  # sliding variable
    e: float  # error q - q_d
    e_dot: float  # error rate
    saturated: bool  # u_eq + u_sw was clamped
    adapted: bool  # the RBF weights were updated on this step
    weight_norm: float  # |W_hat| (0 for model-based)


class SlidingModeChannel:
    """NGFTSMC on one coordinate, with the model-based or the RBF equivalent control."""

    __slots__ = ("_a1", "_a2", "_b1", "_b2", "_band", "_limits", "_p1", "_p2", "_sing_gain", "rbf")

    def __init__(
        self,
        gains: SlidingModeGains,
        rbf: RbfParams | None = None,
        u_min: float = -math.inf,
        u_max: float = math.inf,
    ) -> None:
        if not u_min < u_max:
            raise ValueError(f"SlidingModeChannel: u_min = {u_min} must be below u_max = {u_max}")
        self._a1, self._b1 = gains.alpha1, gains.beta1
        self._a2, self._b2 = gains.alpha2, gains.beta2
        self._p1 = gains.mu1 / gains.nu1
        self._p2 = gains.mu2 / gains.nu2
        self._band = gains.singular_band
        self._sing_gain = gains.beta1 * self._p1
        self._limits = (u_min, u_max)
        self.rbf = RbfNetwork(rbf) if rbf is not None else None

    def sliding_surface(self, e: float, e_dot: float) -> float:
        """s = e' + alpha1 e + beta1 sig(e)^(mu1/nu1) (Eq. 9)."""
        return e_dot + self._a1 * e + self._b1 * sig_pow(e, self._p1)

    def surface_rate_terms(self, e: float, e_dot: float) -> float:
        """alpha1 e' + beta1 (mu1/nu1) max(|e|, band)^(mu1/nu1 - 1) e' (the bounded Eq. 11 terms)."""
        ae = abs(e)
        if ae < self._band:
            ae = self._band
        return self._a1 * e_dot + self._sing_gain * ae ** (self._p1 - 1.0) * e_dot

    def reaching_law(self, s: float) -> float:
        """alpha2 s + beta2 sig(s)^(mu2/nu2) (Eq. 14 without -G)."""
        return self._a2 * s + self._b2 * sig_pow(s, self._p2)

    def step(
        self,
        e: float,
        e_dot: float,
        accel_ref: float,
        drift: float,
        input_gain: float,
        dt_s: float,
    ) -> ChannelOutput:
        """One control step.

        e, e_dot: error and its rate; accel_ref: q_d''; drift: the model's known acceleration
        without the input (used only by the model-based equivalent control); input_gain: G > 0,
        so that the input adds u / G to q''; dt_s: step for the weight update.
        """
        s = self.sliding_surface(e, e_dot)
        u_sw = -input_gain * self.reaching_law(s)
        rbf = self.rbf
        if rbf is None:
            u_eq = input_gain * (accel_ref - drift - self.surface_rate_terms(e, e_dot))
        else:
            h = rbf.activations(e, e_dot)
            u_eq = rbf.output(h)
        raw = u_eq + u_sw
        lo, hi = self._limits
        u = lo if raw < lo else hi if raw > hi else raw
        saturated = u != raw
        adapted = False
        norm = 0.0
        if rbf is not None:
            adapted = rbf.adapt(s, h, input_gain, dt_s, saturated)
            norm = rbf.weight_norm()
        return ChannelOutput(u, u_eq, u_sw, s, e, e_dot, saturated, adapted, norm)

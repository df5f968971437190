"""Adaptive RBF network estimate of a channel's equivalent control (SPEC section 4, Eqs. 18-24).

    h_j(X) = exp(-|X - c_j|^2 / (2 b^2)),   u_eq_hat = W_hat^T h(X),   X = (e, e')
    W_hat' = -xi * s * h(X) / G

where G is the channel's input gain (u enters the error dynamics as u / G, e.g. G = m / (cos phi
cos theta) for altitude). The sign follows from V2 = s^2/2 + W~^T W~ / (2 xi), W~ = W* - W_hat:
with this law V2' <= 0; with the opposite sign the weights run away (tested).

Safeguards (off with `paper_exact`): the weight vector is projected back onto the ball
|W_hat| <= weight_bound after each update, and adaptation is frozen on a step where the channel's
actuator saturated (the error then reflects the limit, not the model).
"""

from __future__ import annotations

import math

from companion.control.model import RbfParams


class RbfNetwork:
    """One channel's network: fixed centres and width, adapted output weights (plain floats)."""

    __slots__ = ("_bound", "_centers", "_exact", "_inv_2b2", "_xi", "weights")

    def __init__(self, params: RbfParams) -> None:
        self._centers = tuple(float(c) for c in params.centers)
        self._inv_2b2 = 1.0 / (2.0 * params.width_b * params.width_b)
        self._xi = params.learning_rate_xi
        self._bound = params.weight_bound
        self._exact = params.paper_exact
        self.weights = [0.0] * len(self._centers)  # W_hat(0) = 0 (Table 2)

    def activations(self, e: float, e_dot: float) -> list[float]:
        """h(X) for X = (e, e'), each centre used for both inputs."""
        k = self._inv_2b2
        exp = math.exp
        return [exp(-((e - c) * (e - c) + (e_dot - c) * (e_dot - c)) * k) for c in self._centers]

    def output(self, h: list[float]) -> float:
        """u_eq_hat = W_hat^T h."""
        w = self.weights
        return sum(w[j] * h[j] for j in range(len(h)))

    def adapt(self, s: float, h: list[float], input_gain: float, dt_s: float, saturated: bool) -> bool:
        """One Euler step of W_hat' = -xi s h / G. Returns True if the step was applied."""
        if saturated and not self._exact:
            return False
        k = -self._xi * s / input_gain * dt_s
        w = self.weights
        for j in range(len(w)):
            w[j] += k * h[j]
        if not self._exact:
            norm = math.sqrt(sum(x * x for x in w))
            if norm > self._bound:
                scale = self._bound / norm
                for j in range(len(w)):
                    w[j] *= scale
        return True

    def weight_norm(self) -> float:
        return math.sqrt(sum(x * x for x in self.weights))

    def reset(self) -> None:
        for j in range(len(self.weights)):
            self.weights[j] = 0.0

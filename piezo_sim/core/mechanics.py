"""Linear mechanics of the stage, eq. (2): ``m x_ddot + b x_dot + k x = g(t)``, exactly.

Init-time matrix exponentials (scaling-and-squaring Taylor, in volt-scaled coordinates
``X = k x``, ``Y = sqrt(k m) x_dot``, valid for any damping) give the zero-order-hold responses
over one sample period that ``piezo_sim.core.plant.Stage`` precomputes; the closed forms
``transition(s)`` and ``exp_gain(rate)`` give the same responses over any sub-interval ``s`` in
pure Python, for a command that switches inside a sample. No rclpy; numpy only at init.
"""

from __future__ import annotations

import math

import numpy as np


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (error ~1e-16 * ||e^a||)."""
    norm = float(np.abs(a).sum(axis=0).max())
    squarings = max(0, math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0
    x = a / (2.0 ** squarings)
    eye = np.eye(a.shape[0])
    out, term = eye.copy(), eye.copy()
    for i in range(1, 20):  # ||x|| <= 1/4: the 20th term is below 1e-30
        term = term @ x / i
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


class Mechanics:
    """Zero-order-hold responses of the mass-spring-damper ``[x, x_dot]`` (volt-scaled inside)."""

    def __init__(self, m: float, b: float, k: float):
        w0 = math.sqrt(k / m)
        # X = k x, Y = sqrt(k m) x_dot: both in volts, entries of A of similar size
        self.a = np.array([[0.0, w0], [-w0, -b / m]])
        self.b = np.array([0.0, w0])
        self.scale = np.array([k, math.sqrt(k * m)])
        self._m, self._b_m, self._k_m = m, b / m, k / m
        self._mu = -0.5 * b / m
        self._delta2 = self._mu * self._mu - k / m
        self._delta = math.sqrt(abs(self._delta2))

    def phi(self, d: float) -> np.ndarray:
        """State transition over ``d`` in physical units (x, x_dot)."""
        ps = expm(self.a * d)
        s = self.scale
        return ps * (1.0 / s)[:, None] * s[None, :]

    def forced(self, gen: np.ndarray, c: np.ndarray, w0: np.ndarray, d: float,
               scaled: bool = False) -> np.ndarray:
        """Response at ``d`` from rest to input ``c . w(s)``, ``w' = gen w``, ``w(0) = w0``."""
        n = gen.shape[0]
        big = np.zeros((2 + n, 2 + n))
        big[:2, :2] = self.a
        big[:2, 2:] = np.outer(self.b, c)
        big[2:, 2:] = gen
        resp = expm(big * d)[:2, 2:] @ w0
        return resp if scaled else resp / self.scale

    def exp_responses(self, rates, d: float):
        """Scaled responses to each ``exp(rate s)`` over ``d``: array (len(rates), 2)."""
        one = np.ones(1)
        return np.array([self.forced(np.array([[r]]), one, one, d, scaled=True) for r in rates])

    def exp_series(self, rates, coeffs, d: float) -> np.ndarray:
        """Physical response to ``sum coeffs[n] exp(rates[n] s)`` over ``d`` (one expm)."""
        return self.forced(np.diag(rates), np.asarray(coeffs, float), np.ones(len(rates)), d)

    # -- closed forms for any sub-interval (pure Python, the real-time per-sample path) --------
    def transition(self, s: float):
        """``(p00, p01, p10, p11)``: the state transition over ``s`` in physical units, in closed
        form (``exp(A s) = exp(mu s) [C(s) I + S(s) (A - mu I)]``, ``mu = -b/2m``,
        ``delta^2 = mu^2 - k/m``; cosh/sinh, cos/sin or the critical limit)."""
        mu, d2 = self._mu, self._delta2
        if d2 > 0.0:
            dl = self._delta
            x = dl * s
            if x > 1e-3:
                ep, em = math.exp((mu + dl) * s), math.exp((mu - dl) * s)
                c, sh = 0.5 * (ep + em), 0.5 * (ep - em) / dl
            else:
                e, x2 = math.exp(mu * s), x * x
                c, sh = e * (1.0 + x2 * (0.5 + x2 / 24.0)), e * s * (1.0 + x2 * (1.0 / 6.0 + x2 / 120.0))
        elif d2 < 0.0:
            w = self._delta
            e = math.exp(mu * s)
            c, sh = e * math.cos(w * s), e * math.sin(w * s) / w
        else:
            e = math.exp(mu * s)
            c, sh = e, e * s
        # A - mu I = [[-mu, 1], [-k/m, -b/m - mu]]
        return (c - mu * sh, sh, -self._k_m * sh, c + (-self._b_m - mu) * sh)

    def exp_gain(self, rate: float):
        """``z = (rate I - A)^-1 b`` (physical): the response from rest to ``exp(rate s)`` is
        ``exp(rate s) z - exp(A s) z``. Requires ``rate`` not a pole of the mechanics."""
        det = rate * rate + self._b_m * rate + self._k_m
        return (1.0 / (self._m * det), rate / (self._m * det))


def series_terms(q: float) -> int:
    """Terms of the Poisson series exp(-q) sum q^n/n! needed far past any tolerance."""
    return int(q + 12.0 * math.sqrt(q) + 40.0)


__all__ = ["Mechanics", "expm", "series_terms"]

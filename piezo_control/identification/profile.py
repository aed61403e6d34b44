"""Profile-likelihood confidence bounds of one parameter of a least-squares fit.

For a residual function ``r(p)`` with minimum ``SSR_hat = |r(p_hat)|^2`` and a noise variance
estimate ``s2`` (per residual), the profile of parameter ``i`` is ``SSR_i(theta) = min |r(p)|^2``
over the other parameters with ``p_i = theta`` fixed. Its 95 % interval is where
``(SSR_i(theta) - SSR_hat) / s2 <= chi2_1(0.95) = 3.841`` (1 degree of freedom, the noise
variance taken as known, as the linearised interval takes it). For a linear model it equals the
Jacobian interval ``p_hat_i +- 1.96 sqrt(s2 [(J^T J)^-1]_ii)`` exactly; for a non-linear one it
follows the cost instead of its tangent. :func:`profile_bound` walks from ``p_hat`` in one
direction with doubling steps (warm-started refits) until the threshold is crossed, then
brackets the crossing by regula falsi on ``q = sqrt(delta SSR / s2)``, which is linear in
``theta`` for a linear model (one step is then exact). Where the profile stays under the
threshold up to the given physical ``limit`` the side is *open*: the data do not bound the
parameter there. Pure numpy/scipy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

CHI2_95_1DOF = 3.841458820694124     # 1.959964^2
Q95 = math.sqrt(CHI2_95_1DOF)


@dataclass(frozen=True)
class Bound:
    """One side of a profile interval: ``value`` (the crossing, or ``limit`` when ``open``),
    ``open`` (the profile stays under the threshold up to ``limit``), ``q_last`` (the
    profile's ``sqrt(delta SSR / s2)`` at the last point evaluated), ``refits``, and
    ``better`` (a refit found a lower cost than ``SSR_hat``: the fit was not at its minimum)."""

    value: float
    open: bool
    q_last: float
    refits: int
    better: bool


def profile_bound(resid, p_hat, i: int, s2: float, direction: int, limit: float,
                  step0: float, lo=None, hi=None, ssr_hat: float | None = None,
                  tol: float = 0.01, max_refits: int = 16, max_nfev: int = 60) -> Bound:
    """The bound of ``p[i]`` on side ``direction`` (+1 above, -1 below), within ``limit``.

    ``lo``, ``hi``: bounds of every parameter for the refits (``i``'s own are ignored);
    ``step0``: the first step (e.g. the Jacobian half-width); ``tol``: the bracket width at
    which the crossing is taken as found (in the units of ``p[i]``).
    """
    p_hat = np.asarray(p_hat, dtype=float)
    n = len(p_hat)
    free = np.array([j for j in range(n) if j != i])
    lo = np.full(n, -np.inf) if lo is None else np.asarray(lo, dtype=float)
    hi = np.full(n, np.inf) if hi is None else np.asarray(hi, dtype=float)
    base = float(np.sum(np.asarray(resid(p_hat)) ** 2)) if ssr_hat is None else ssr_hat
    theta0 = float(p_hat[i])
    span = abs(limit - theta0)
    if not span > 0.0:
        return Bound(float(limit), True, 0.0, 0, False)
    points = [(theta0, p_hat[free].copy())]
    state = {"refits": 0, "better": False}

    def q_of(theta):
        q0 = min(points, key=lambda pt: abs(pt[0] - theta))[1]
        q0 = np.clip(q0, lo[free] + 1e-12, hi[free] - 1e-12)

        def r(qf):
            p = np.empty(n)
            p[i], p[free] = theta, qf
            return resid(p)
        try:
            res = least_squares(r, q0, bounds=(lo[free], hi[free]), x_scale="jac",
                                max_nfev=max_nfev, diff_step=1e-6)
            ssr = float(np.sum(res.fun ** 2))
            qf = res.x
        except (ValueError, FloatingPointError, OverflowError):
            ssr, qf = math.inf, q0
        state["refits"] += 1
        if ssr < base:
            state["better"] = True
        points.append((theta, qf))
        return math.sqrt(max(ssr - base, 0.0) / s2) if math.isfinite(ssr) else math.inf

    # walk out: theta0 + direction * step0 * 2^k, the last step exactly at the limit
    step = min(max(step0, tol), span)
    inner, q_in, outer, q_out = theta0, 0.0, None, None
    while True:
        theta = theta0 + direction * step
        q = q_of(theta)
        if q >= Q95:
            outer, q_out = theta, q
            break
        inner, q_in = theta, q
        if step >= span or state["refits"] >= max_refits:
            return Bound(float(theta), True, q, state["refits"], state["better"])
        step = min(2.0 * step, span)
    # regula falsi (Illinois) on q(theta) - Q95 between inner (below) and outer (above);
    # bisection while the outer point's refit failed (q infinite)
    f_in, f_out, side = q_in - Q95, q_out - Q95, 0

    def guess():
        if not math.isfinite(f_out):
            return 0.5 * (inner + outer)
        return outer - f_out * (outer - inner) / (f_out - f_in)
    while abs(outer - inner) > tol and state["refits"] < max_refits:
        theta = guess()
        f = q_of(theta) - Q95
        if abs(f) < 1e-3:
            return Bound(float(theta), False, f + Q95, state["refits"], state["better"])
        if f > 0.0:
            outer, f_out = theta, f
            if side == 1:
                f_in *= 0.5
            side = 1
        else:
            inner, f_in = theta, f
            if side == -1:
                f_out *= 0.5
            side = -1
    return Bound(float(guess()), False, Q95, state["refits"], state["better"])

__all__ = ["Bound", "CHI2_95_1DOF", "Q95", "profile_bound"]

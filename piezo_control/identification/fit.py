"""Fit of eq. (2) with Bouc-Wen hysteresis to a sampled response ``(t, v, x)``.

Route: (1) for each ``beta`` of a grid, the hysteresis of eq. (2) with ``gamma = 0`` is ``a`` times
a known state ``H(u; beta)``, so a discrete-time linear prediction model
``x_{k+1} = th1 x_k + th2 x_{k-1} + th3 v_k + th4 H_k + th5`` is fitted by linear least squares
and the best ``beta`` gives a start for ``k, a, v_dc`` and the slow pole (hence ``b``); (2)
``scipy.optimize.least_squares`` refines ``m, b, k, a, beta, gamma, v_dc`` on the simulated
output (:func:`piezo_control.identification.model.simulate`) in the coordinates ``log m,
log b, log k, a, log beta, gamma/beta, v_dc``; (3) a noise model: the residuals of (2) give
the least-squares AR(``noise_order``) prediction-error filter :func:`whitening`, and (2) is
repeated on the residuals filtered by it (generalised least squares; a sample enters only when
the ``noise_order`` before it are valid too, so a gap restarts the filter). The disturbances
are coloured, large at low frequencies; filtered, they no longer set the noise level of the
high frequencies, where the mass and the damping show. Confidence intervals (95 %): for ``m``,
``b`` and ``k`` the profile likelihood (:func:`piezo_control.identification.profile.
profile_bound`: the parameter fixed, the others refitted, to ``chi2_1 = 3.84`` noise variances
above the minimum), for the others the Jacobian's; the noise variance is the filtered
residuals' inflated by their remaining correlation (``noise_order=0``: the raw residuals'
inflated by theirs, since coloured disturbances make ``N`` samples worth fewer). Each profile
runs within a
physical range (b, k: a factor 10 either way; m: up to 30 times the fit's value, and down to
the *mass floor* :func:`mass_floor`, the mass whose fast pole ``b/m`` is 10 times the sampling
rate, ``2 pi 10 fs``: a lighter stage's fast pole would lag the response by less than 1/60 of a
sample, which the sampled response does not show). A side where the profile stays under the
threshold is *open*: the data do not bound the parameter there, the interval ends at the range's
limit and the notes say so (for m below: the floor is then a stated assumption, not a
measurement). A parameter is *not determined* when its interval is open, or wider than +-50 %
(``a``, ``gamma``: wider than 0.5 in absolute value), or it ends at a bound; the mass is the
usual case, since at 2.5 kHz the fast pole of a stiff, well-damped stage lies far beyond the
sampling. Bad data raise :class:`IdentificationError` naming what is missing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from piezo_control.identification.model import NAMES, Model, Simulator
from piezo_control.identification.profile import profile_bound

MIN_SAMPLES = 500
MAX_NOISE_SHARE = 0.05      # residual RMS over the response's range, at most
REL_UNDETERMINED = 0.5
FLOOR_POLE_FS = 10.0        # the mass floor's fast pole, in sampling rates (times 2 pi)
NOISE_ORDER = 8             # order of the AR noise model the residuals are whitened with
PROFILED = {0: ("m", 30.0), 1: ("b", 10.0), 2: ("k", 10.0)}   # index: name, range factor


class IdentificationError(ValueError):
    """The data cannot give a model; the message says what is missing."""


@dataclass
class FitResult:
    """The identified model, its 95 % intervals and what the data did not determine."""

    model: Model
    low: dict
    high: dict
    determined: dict
    rms_residual_m: float
    noise_share: float
    correlation_inflation: float
    samples: int
    fs: float
    tau: float
    x_fit: np.ndarray
    notes: list = field(default_factory=list)
    open_low: dict = field(default_factory=dict)
    open_high: dict = field(default_factory=dict)
    method: dict = field(default_factory=dict)
    noise_filter: tuple = (1.0,)

    def summary(self) -> dict:
        out = {"samples": self.samples, "fs": self.fs, "amplifier_tau_s": self.tau,
               "rms_residual_m": self.rms_residual_m, "noise_share": self.noise_share,
               "correlation_inflation": self.correlation_inflation, "notes": list(self.notes),
               "noise_filter": list(self.noise_filter),
               "parameters": {}}
        for n in NAMES:
            out["parameters"][n] = {"value": getattr(self.model, n), "low": self.low[n],
                                    "high": self.high[n], "determined": self.determined[n],
                                    "open_low": self.open_low.get(n, False),
                                    "open_high": self.open_high.get(n, False),
                                    "interval": self.method.get(n, "jacobian")}
        return out


def hysteresis_state(u, beta: float) -> np.ndarray:
    """``H`` with ``dH/du = 1 - beta sgn(du) H``, ``H = 0`` at the start (``h = a H``)."""
    out = np.empty(len(u))
    H, prev = 0.0, 0.0
    for i, ui in enumerate(np.asarray(u, dtype=float).tolist()):
        d = ui - prev
        if d != 0.0:
            H = (1.0 / beta * (1 - math.exp(-beta * d)) + H * math.exp(-beta * d)) if d > 0 else \
                (-1.0 / beta * (1 - math.exp(beta * d)) + H * math.exp(beta * d))
        out[i] = H
        prev = ui
    return out


def _check_data(t, v, x):
    t, v, x = (np.asarray(a, dtype=float) for a in (t, v, x))
    if not (t.ndim == v.ndim == x.ndim == 1) or not len(t) == len(v) == len(x):
        raise IdentificationError("t, v and x must be 1-D arrays of the same length")
    if len(t) < MIN_SAMPLES:
        raise IdentificationError(f"response too short: {len(t)} samples, need >= {MIN_SAMPLES}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v)) and np.all(np.isfinite(x))):
        raise IdentificationError("t, v or x holds NaN or inf")
    dt = np.diff(t)
    T = float(np.median(dt))
    if not T > 0 or np.max(np.abs(dt - T)) > 0.01 * T:
        raise IdentificationError("samples are not evenly spaced (missing or repeated samples)")
    if np.ptp(v) <= 0:
        raise IdentificationError("the voltage never changes: nothing excites the stage")
    if np.ptp(x) <= 0:
        raise IdentificationError("the position never changes: no response was recorded")
    return t, v, x, T


def initial(v, x, T: float, betas=None) -> Model:
    """Start point from the linear prediction fit with the hysteresis state (module docstring)."""
    span = float(np.ptp(v))
    betas = betas if betas is not None else np.geomspace(0.05, 20.0, 25) / span
    best = None
    y1, y0, ym = x[2:], x[1:-1], x[:-2]
    for beta in betas:
        H = hysteresis_state(v, beta)
        A = np.column_stack([y0, ym, v[1:-1], H[1:-1], np.ones(len(y0))])
        th, *_ = np.linalg.lstsq(A, y1, rcond=None)
        r = float(np.sum((A @ th - y1) ** 2))
        if best is None or r < best[0]:
            best = (r, beta, th)
    _, beta, th = best
    if not th[2] > 0:
        raise IdentificationError("the response does not rise with the voltage (no positive "
                                  "static gain): is the position the stage's, and the sign right?")
    k = (1.0 - th[0] - th[1]) / th[2]
    a = min(max(-th[3] / th[2], 0.0), 0.9)
    v_dc = -th[4] / th[2]
    roots = np.roots([1.0, -th[0], -th[1]])
    real = [z.real for z in roots if abs(z.imag) < 1e-9 and 0 < z.real < 1]
    p_slow = -math.log(max(real)) / T if real else 1.0 / (4 * T)
    if not k > 0:
        raise IdentificationError("no positive stiffness fits the response")
    b = k / p_slow
    m = b / (40.0 * p_slow)
    return Model(m, b, k, a, float(beta), 0.0, v_dc)


def _to_p(mdl: Model) -> np.ndarray:
    return np.array([math.log(mdl.m), math.log(mdl.b), math.log(mdl.k), mdl.a,
                     math.log(mdl.beta), mdl.gamma / mdl.beta, mdl.v_dc])


def _from_p(p) -> Model:
    beta = math.exp(p[4])
    return Model(math.exp(p[0]), math.exp(p[1]), math.exp(p[2]), float(p[3]), beta,
                 float(p[5]) * beta, float(p[6]))


def mass_floor(b: float, fs: float) -> float:
    """The lightest mass the profile of m explores: fast pole ``b/m = 2 pi FLOOR_POLE_FS fs``."""
    return b / (2.0 * math.pi * FLOOR_POLE_FS * fs)


def _inflation(r: np.ndarray) -> float:
    """``1 + 2 sum rho_j`` over the lags before the autocorrelation first falls below 0.05."""
    r = r - r.mean()
    n = len(r)
    f = np.fft.rfft(r, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n]
    if ac[0] <= 0:
        return 1.0
    rho = ac / ac[0]
    s = 0.0
    for j in range(1, min(n // 4, 2000)):
        if rho[j] < 0.05:
            break
        s += rho[j]
    return max(1.0, 1.0 + 2.0 * s)


def _runs(valid: np.ndarray, order: int) -> np.ndarray:
    """Samples that are valid together with the ``order`` samples before them."""
    keep = np.asarray(valid, bool).copy()
    for j in range(1, order + 1):
        keep[j:] &= valid[:-j]
    keep[:order] = False
    return keep


def whitening(r, order: int, valid=None) -> np.ndarray:
    """``[1, -a_1 .. -a_order]``: the least-squares AR(order) prediction-error filter of the
    residuals ``r`` (mean removed), fitted on the samples whose ``order`` predecessors are
    ``valid`` too (all, by default)."""
    r = np.asarray(r, dtype=float)
    valid = np.ones(len(r), bool) if valid is None else np.asarray(valid, bool)
    r = np.where(valid, r - float(np.mean(r[valid])), 0.0)
    rows = np.flatnonzero(_runs(valid, order))
    A = np.column_stack([r[rows - j] for j in range(1, order + 1)])
    a, *_ = np.linalg.lstsq(A, r[rows], rcond=None)
    return np.concatenate([[1.0], -a])


def fit(t, v, x, tau: float = 0.0, valid=None, start: Model | None = None,
        max_nfev: int = 200, profile: bool = True,
        noise_order: int = NOISE_ORDER, commands=None) -> FitResult:
    """Identify eq. (2) + Bouc-Wen from commands ``v`` (held per sample) and positions ``x``.

    ``tau``: the amplifier's known time constant (0 = ideal). ``valid``: optional boolean mask of
    samples to fit (e.g. readings not clipped by the sensor). The stage must start at rest.
    ``profile=False``: Jacobian intervals for every parameter (quicker; for checks of the
    estimate only). ``noise_order``: the AR noise model's order (0: none, white noise).
    ``commands``: the commands at the instants they took effect
    (:class:`~piezo_control.identification.model.Commands`, as
    :func:`~piezo_control.identification.data.on_grid` gives them; None: ``v`` held from each
    sample), modelled exactly (:class:`~piezo_control.identification.model.Simulator`).
    """
    t, v, x, T = _check_data(t, v, x)
    mask = np.ones(len(t), bool) if valid is None else np.asarray(valid, bool)
    if mask.shape != t.shape or mask.sum() < MIN_SAMPLES:
        raise IdentificationError(f"fewer than {MIN_SAMPLES} valid samples")
    mdl0 = start or initial(v, x, T)
    scale = float(np.ptp(x[mask]))
    x0 = float(x[0])
    sim = Simulator(v, T, x0, tau, commands=commands)   # finite differences in m, b, k,
    #                                                     v_dc reuse its drive

    def resid(p):
        return (sim(_from_p(p))[mask] - x[mask]) / scale

    p0 = _to_p(mdl0)
    lo = np.array([-np.inf, -np.inf, -np.inf, 0.0, -np.inf, -1.0, -np.inf])
    hi = np.array([np.inf, np.inf, np.inf, 0.99, np.inf, 1.0, np.inf])
    p0 = np.clip(p0, lo + 1e-9, hi - 1e-9)

    def solve(fun, p_start, failure: str):
        try:
            res = least_squares(fun, p_start, bounds=(lo, hi), x_scale="jac",
                                max_nfev=max_nfev, diff_step=1e-6)
        except (ValueError, FloatingPointError, OverflowError) as exc:
            raise IdentificationError(f"fit failed numerically: {exc}") from None
        if res.status <= 0 or not np.all(np.isfinite(res.x)):
            raise IdentificationError(failure.format(res.message))
        return res

    res = solve(resid, p0, "fit did not converge ({}); a longer or richer excitation is needed")
    cost = resid          # the residuals the intervals are taken on
    wf = np.array([1.0])
    if noise_order > 0:
        idx = np.flatnonzero(mask)
        e0 = np.zeros(len(t))
        e0[idx] = res.fun
        wf = whitening(e0, noise_order, mask)
        keep = _runs(mask, noise_order)

        def whitened(p):
            e = np.zeros(len(t))
            e[idx] = resid(p)
            return lfilter(wf, [1.0], e)[keep]
        cost = whitened
        res = solve(cost, res.x, "fit with the noise model did not converge ({})")
    mdl = _from_p(res.x)
    x_fit = sim(mdl)
    rms = float(np.sqrt(np.mean((x_fit[mask] - x[mask]) ** 2)))
    r = res.fun * scale
    share = rms / scale
    if share > MAX_NOISE_SHARE:
        raise IdentificationError(
            f"response too noisy or not eq. (2): residual RMS {rms * 1e9:.1f} nm is "
            f"{share:.1%} of the response range (at most {MAX_NOISE_SHARE:.0%})")
    infl = _inflation(r)
    J = res.jac
    dof = max(1, len(r) - len(p0))
    s2 = float(np.sum(res.fun ** 2)) / dof * infl
    try:
        cov = np.linalg.pinv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        raise IdentificationError("the fit's Jacobian is singular: the excitation does not "
                                  "separate the parameters") from None
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    half = 1.96 * sd
    p = res.x
    ssr = float(np.sum(res.fun ** 2))
    floor = mass_floor(mdl.b, 1.0 / T)
    low, high, det, open_lo, open_hi, method = {}, {}, {}, {}, {}, {}
    at_bound = (np.abs(p - lo) < 1e-6) | (np.abs(p - hi) < 1e-6)
    logs = {0: "m", 1: "b", 2: "k", 4: "beta"}
    better = []
    for i, n in enumerate(NAMES):
        val = getattr(mdl, n)
        if profile and i in PROFILED:
            factor = PROFILED[i][1]
            lim_lo = min(math.log(floor) if n == "m" else p[i] - math.log(factor), p[i])
            sides = [profile_bound(cost, p, i, s2, d, lim, step0=max(half[i], 0.01), lo=lo,
                                   hi=hi, ssr_hat=ssr, tol=max(0.02 * half[i], 1e-4))
                     for d, lim in ((-1, lim_lo), (1, p[i] + math.log(factor)))]
            low[n], high[n] = math.exp(sides[0].value), math.exp(sides[1].value)
            open_lo[n], open_hi[n] = sides[0].open, sides[1].open
            method[n] = "profile"
            if any(side.better for side in sides):
                better.append(n)
            w = max(sides[1].value - p[i], p[i] - sides[0].value)
            det[n] = bool(not (open_lo[n] or open_hi[n] or at_bound[i])
                          and w < math.log1p(REL_UNDETERMINED))
        elif i in logs:
            low[n], high[n] = val * math.exp(-half[i]), val * math.exp(half[i])
            det[n] = bool(half[i] < math.log1p(REL_UNDETERMINED) and not at_bound[i])
        elif n == "gamma":
            low[n], high[n] = (p[5] - half[5]) * mdl.beta, (p[5] + half[5]) * mdl.beta
            det[n] = bool(half[5] < REL_UNDETERMINED and not at_bound[i])
        else:
            low[n], high[n] = val - half[i], val + half[i]
            det[n] = bool(half[i] < (REL_UNDETERMINED if n == "a" else
                                     REL_UNDETERMINED * max(abs(val), 1.0)) and not at_bound[i])
        method.setdefault(n, "jacobian")
    notes = _notes(low, high, det, open_lo, open_hi, floor)
    if better:
        notes.append(f"the profile of {', '.join(better)} found a lower cost than the fit: the "
                     "fit stopped short of its minimum, the intervals are approximate")
    return FitResult(mdl, low, high, det, rms, share, infl, len(t), 1.0 / T, tau,
                     x_fit, notes, open_lo, open_hi, method,
                     tuple(float(c) for c in wf))


def _notes(low, high, det, open_lo, open_hi, floor) -> list:
    """What the data did not determine, in words (the fit's ``notes``)."""
    notes = []
    for n in NAMES:
        if open_lo.get(n):
            notes.append(f"{n} is not bounded below by this data: the profile stays inside the "
                         f"95 % threshold down to {low[n]:.4g}" + (
                             " (the mass floor: fast pole at 10 x 2 pi fs); the tuning takes "
                             f"m >= {low[n]:.4g} as a stated assumption, not a measurement"
                             if n == "m" else ""))
        if open_hi.get(n):
            notes.append(f"{n} is not bounded above by this data: the profile stays inside the "
                         f"95 % threshold up to {high[n]:.4g}, the end of its range")
        if not det[n] and not (open_lo.get(n) or open_hi.get(n)):
            notes.append(f"{n} is not determined by this data: 95 % interval "
                         f"{low[n]:.4g} .. {high[n]:.4g}")
    if not det["m"]:
        notes.append("the mass only sets the fast pole, which at this sample rate barely shows "
                     "in the response: use the interval, not the value")
    return notes

__all__ = ["FitResult", "IdentificationError", "MAX_NOISE_SHARE", "MIN_SAMPLES", "fit",
           "hysteresis_state", "initial", "mass_floor"]

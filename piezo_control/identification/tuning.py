"""Gain tuning of the law (eq. 46) on an identified model: the bench's procedure, on the model.

The objective and constraints of ``bench/tune.py`` (the max |x - x_d| during motion of the
paper's Fig. 3 trajectory; stable by the bench's rule, no saturated sample, steady error <=
0.1 um, and every corner plant of the margin box stable, unsaturated and within 2x of the
nominal error) plus the proof's conditions (32), (34) and m* > 0 (``law.check_stability``) at
every corner of the identified intervals. Every candidate meets them by construction
(:meth:`Tuner.clip_round`): ``m_eq`` is searched below the mass's lower bound and ``alpha`` is
lowered under :func:`alpha_bound`, the bound (32a)/(34b) put on it at the interval's heaviest,
least damped, softest corner; an interval that is not finite is refused, not capped. The
search: the paper's gains, the bench's set tuned within (32)/(34) (:data:`START_PROOF`) and its
set tuned within them under the timing model (:data:`START_TIMED`), ``n_random`` candidates
drawn log-normally around :data:`START_PROOF` (geometric spread :data:`SPREAD`), all rounded
to 3 significant digits, then a coordinate search with shrinking factors from the ``n_starts`` best feasible (``n_starts=0``: none, the best feasible candidate
as it is). The margin box is the bench's +-30 % widened by the identification's uncertainty
(per parameter ``0.3 + the 95 % half-width (relative)``, at most 0.9); its stiff corners are
held to the stiffest plant the amplifier can drive to the trajectory's top
(:func:`drivable_k`), as a stiffer one saturates under any gains.
Closed-loop runs use :class:`~piezo_control.identification.model.ModelStage`; the budget of
``identify`` is :data:`BUDGET`.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from piezo_control.core.law import Gains, RobustAdaptiveController
from piezo_control.core.stability import check_stability
from piezo_control.core.metrics import tracking_metrics, windows_from_setpoints
from piezo_control.core.timebase import seconds
from piezo_control.core.trajectory import Trajectory
from piezo_control.identification import model_driver
from piezo_control.identification.drift import (DRIFT_CYCLES, DRIFT_RATIO, STEADY_MAX_M,
                                                cycle_errors, repeated)
from piezo_control.identification.model import Model, ModelStage
from piezo_control.realtime import timing
from piezo_control.realtime.starvation import SEEDS as STARVATION_SEEDS

MARGIN_RATIO = 2.0
MARGIN_SCALE = 0.3
MARGIN_CAP = 0.9
SAT_SHARE_MAX = 0.01
FINAL_WINDOW_S = 0.05
FINAL_ERROR_MAX_M = 1e-6
RESERVE = 0.95    # share of v_max a margin plant may need to hold the trajectory's top
ESTIMATORS = ("backward_difference", "filtered_difference")
SPACE = {"k_p": (1e3, 1e7), "k_v": (1.0, 1e4), "k_s": (1.0, 1e4),
         "K_inv0": (1e2, 1e10), "K_inv1": (1e2, 1e12), "K_inv2": (1e2, 1e15),
         "K_inv3": (1e3, 1e8), "alpha": (1e-3, 1e-1), "boundary_layer": (1e-3, 1.0),
         "m_eq": (0.01, 0.104), "d": (1.0, 100.0),
         "velocity_estimator": ESTIMATORS, "velocity_cutoff_hz": (50.0, 1250.0)}
_G = Gains()
START = {"k_p": _G.k_p, "k_v": _G.k_v, "k_s": _G.k_s, "K_inv0": _G.K_inv[0],
         "K_inv1": _G.K_inv[1], "K_inv2": _G.K_inv[2], "K_inv3": _G.K_inv[3], "alpha": _G.alpha,
         "boundary_layer": _G.boundary_layer, "m_eq": _G.m_eq, "d": _G.d,
         "velocity_estimator": _G.velocity_estimator, "velocity_cutoff_hz": _G.velocity_cutoff_hz}
# the bench's set tuned within (32)/(34) on the nominal simulated stage: a second start point
START_PROOF = {"k_p": 6.6e6, "k_v": 156.0, "k_s": 96.9, "K_inv0": 3.61e6, "K_inv1": 1.86e7,
               "K_inv2": 9.05e7, "K_inv3": 6.41e6, "alpha": 0.0055, "boundary_layer": 0.299,
               "m_eq": 0.0168, "d": 27.6, "velocity_estimator": "filtered_difference",
               "velocity_cutoff_hz": 59.5}
# the bench's set tuned under the timing model, within (32)/(34), on the nominal simulated
# stage (config/tuned_law_proof.yaml): a third, which a small budget needs on a stage near the
# nominal one, where the paper's gains drift in the long run and START_PROOF has no delay margin
START_TIMED = {"k_p": 1250.0, "k_v": 50.0, "k_s": 9.38, "K_inv0": 6.48e5, "K_inv1": 2.6e6,
               "K_inv2": 6.5e5, "K_inv3": 2.6e6, "alpha": 0.01, "boundary_layer": 1.0,
               "m_eq": 0.1, "d": 1.94, "velocity_estimator": "backward_difference",
               "velocity_cutoff_hz": 500.0}


def round_sig(v: float, sig: int = 3) -> float:
    return v if v == 0.0 or not math.isfinite(v) else float(f"{v:.{sig - 1}e}")


def round_down(v: float, sig: int = 3) -> float:
    """``v > 0`` rounded *down* to ``sig`` significant digits (a rounded bound stays a bound)."""
    r = round_sig(v, sig)
    if r > v:
        e = math.floor(math.log10(v)) - (sig - 1)
        r = round_sig(r - 10.0 ** e, sig)
    return r


def alpha_bound(k_p: float, k_v: float, m_eq: float, box: dict,
                epsilon: float = _G.epsilon) -> float:
    """The supremum of ``alpha`` for which (32a) and (34b) hold over the whole box of (m, b, k).

    (32a) ``k_p > 2 alpha^2 m*/epsilon^2 - k`` and (34b) ``k_v > alpha m*/|epsilon| - b``, with
    ``m* = m - m_eq``, are tightest at the box's heaviest, least damped, softest corner
    (``m_high``, ``b_low``, ``k_low``): ``alpha < |epsilon| sqrt((k_p + k_low) / (2 m*))`` and
    ``alpha < |epsilon| (k_v + b_low) / m*``. ``inf`` when ``m* <= 0`` there (no bound from
    them: m* > 0 is a separate condition), 0 when no ``alpha > 0`` meets them (an unbounded
    ``m_high`` included).
    """
    m_star = box["m"][1] - m_eq
    if not m_star > 0.0:
        return math.inf
    if not math.isfinite(m_star):
        return 0.0
    kk, bb = k_p + box["k"][0], k_v + box["b"][0]
    if kk <= 0.0 or bb <= 0.0:
        return 0.0
    return abs(epsilon) * min(math.sqrt(kk / (2.0 * m_star)), bb / m_star)


def to_gains(x: dict) -> Gains:
    return Gains(k_p=x["k_p"], k_v=x["k_v"], k_s=x["k_s"],
                 K_inv=(x["K_inv0"], x["K_inv1"], x["K_inv2"], x["K_inv3"]), alpha=x["alpha"],
                 boundary_layer=x["boundary_layer"], m_eq=x["m_eq"], d=x["d"],
                 delta_v_hd=max(0.0, x["d"] - _G.epsilon_robust),
                 velocity_estimator=x["velocity_estimator"],
                 velocity_cutoff_hz=x["velocity_cutoff_hz"])


class Reference:
    """A trajectory sampled on the grid of ``fs`` as :func:`closed_loop` runs it: the instants,
    ``(x_d, x_d_dot, x_d_ddot)`` at each, and the metrics' motion and steady windows
    (:func:`~piezo_control.core.metrics.windows_from_setpoints`), computed once for many runs."""

    def __init__(self, trajectory: Trajectory | None = None, fs: float = 2500.0):
        from piezo_control.core.timebase import period_ns
        traj = trajectory or Trajectory.paper()
        self.trajectory = traj
        self.fs = fs
        self.steps = int(round(traj.duration * fs)) + 1
        dt = period_ns(fs)
        self.t = [seconds(i * dt) for i in range(self.steps)]
        self.x_d, self.x_d_dot, self.x_d_ddot = map(list, zip(*(traj.sample(tk)
                                                                 for tk in self.t)))
        motion, steady = windows_from_setpoints(self.t, self.x_d_dot, self.x_d_ddot)
        self.motion, self.steady = motion.tolist(), steady.tolist()


def closed_loop(model: Model, gains: Gains, fs: float = 2500.0, tau: float = 0.0,
                trajectory: Trajectory | None = None, *, reference: Reference | None = None,
                motion_limit: float = math.inf, saturation_ends: bool = False,
                steady_limit: float = math.inf) -> dict:
    """One run of the law on the model: tracking metrics, ``stable`` (the bench's rule). The run
    is abandoned as soon as its outcome is known to be bad: at the first motion sample with
    ``|x - x_d| >= motion_limit``, the first saturated command (``saturation_ends``) or the
    first steady sample with ``|x - x_d| > steady_limit``; an abandoned run's dict has
    ``abandoned`` (``"motion"``, ``"saturated"`` or ``"steady"``) and ``abandoned_at`` (the
    sample), and its ``max_abs_error_motion_m`` and ``saturated_samples`` count the samples run
    so far only (lower bounds). ``reference``: ``trajectory`` sampled at ``fs``
    (:class:`Reference`, to share between runs)."""
    ref = reference if reference is not None and reference.fs == fs else Reference(trajectory,
                                                                                    fs)
    stage = ModelStage(model, fs, tau, gains.v_min, gains.v_max)
    ctrl = RobustAdaptiveController(gains)
    steps = ref.steps
    x, vin = np.empty(steps), np.empty(steps)
    T, R, RD, RDD, motion, steady = (ref.t, ref.x_d, ref.x_d_dot, ref.x_d_ddot, ref.motion,
                                     ref.steady)
    v_lo, v_hi = gains.v_min, gains.v_max
    update, step, measure = ctrl.update, stage.step, stage.measure
    worst, saturated, why, i = 0.0, 0, None, 0
    try:
        for i in range(steps):
            y = measure()
            r = R[i]
            v = update(T[i], y, r, RD[i], RDD[i])
            x[i], vin[i] = y, v
            if v >= v_hi or v <= v_lo:
                saturated += 1
                if saturation_ends:
                    why = "saturated"
                    break
            if motion[i]:
                e = abs(y - r)
                if e > worst:
                    worst = e
                if e >= motion_limit:
                    why = "motion"
                    break
            elif steady[i] and abs(y - r) > steady_limit:
                why = "steady"
                break
            step(v)
    except (ValueError, OverflowError):
        return {"stable": False, "max_abs_error_motion_m": math.inf,
                "max_abs_error_steady_m": math.inf, "saturated_samples": -1}
    if why is not None:
        return {"stable": False, "abandoned": why, "abandoned_at": i,
                "max_abs_error_motion_m": worst, "saturated_samples": saturated}
    m = tracking_metrics(T, x, R, RD, RDD, voltage=vin,
                         saturated=(vin >= gains.v_max) | (vin <= gains.v_min))
    n_final = max(1, int(round(FINAL_WINDOW_S * fs)))
    final = float(np.max(np.abs(x - R)[-n_final:]))
    m["stable"] = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(vin))
                       and m["saturated_samples"] / steps <= SAT_SHARE_MAX
                       and final <= FINAL_ERROR_MAX_M)
    return m


def drivable_k(model: Model, x_top: float, v_max: float, reserve: float = RESERVE) -> float:
    """The stiffest ``k`` at which ``model`` holds ``x_top`` at rest on the rising branch with
    ``reserve * v_max`` of stack voltage: ``u = k x_top + h(u) + v_dc``, with the Bouc-Wen rise
    from rest ``h(u) = a/c (1 - exp(-c u))``, ``c = beta + gamma`` (``a u`` when ``c = 0``)."""
    u = reserve * v_max
    c = model.beta + model.gamma
    h = model.a * u if c == 0.0 else model.a / c * (1.0 - math.exp(-c * u))
    return (u - h - model.v_dc) / x_top


def margin_models(model: Model, rel: dict, k_drivable: float = math.inf) -> list:
    """The 8 (m, b, k) corners, each at ``1 -+ min(0.3 + rel[n], 0.9)``; the stiff corners at
    most ``k_drivable`` (never below the model's own ``k``): a stiffer plant cannot reach the
    trajectory's top within the amplifier's range, so it saturates under any gains."""
    s = {n: min(MARGIN_SCALE + rel.get(n, 0.0), MARGIN_CAP) for n in ("m", "b", "k")}
    k_hi = max(model.k, min(model.k * (1 + s["k"]), k_drivable))
    return [replace(model, m=model.m * fm, b=model.b * fb, k=kk)
            for fm in (1 - s["m"], 1 + s["m"]) for fb in (1 - s["b"], 1 + s["b"])
            for kk in (model.k * (1 - s["k"]), k_hi)]


SAFETY = 0.99     # alpha at most this share of its (32)/(34) bound (alpha_bound)
SPREAD = 3.0      # geometric standard deviation of the random candidates around START_PROOF

# the budget of ``identify`` and ``bench.identify`` (both tunings of the comparison use it)
BUDGET = {"n_random": 30, "n_starts": 2, "factors": (4.0, 2.0, 1.41, 1.19), "max_sweeps": 2}


def uncertainty(fit) -> tuple:
    """``(box, rel)`` of an identification: the 95 % intervals of m, b, k (where the proof's
    conditions must hold) and their relative upper half-widths (which widen the margin box).
    A side the data leave open (``fit.open_low``/``open_high``): below, the interval's end is
    the fit's stated floor and is used as such; above, the box is unbounded (``inf``), which
    :class:`Tuner` refuses."""
    box = {n: (fit.low[n], math.inf if fit.open_high.get(n) else fit.high[n])
           for n in ("m", "b", "k")}
    rel = {n: fit.high[n] / getattr(fit.model, n) - 1 for n in ("m", "b", "k")}
    return box, rel


class Tuner:
    """The search of the module docstring on one model (``box``: (low, high) of m, b, k)."""

    def __init__(self, model: Model, box: dict, rel: dict, fs: float = 2500.0, tau: float = 0.0,
                 seed: int = 1, n_random: int = 1500, n_starts: int = 3,
                 factors=(4.0, 2.0, 1.41, 1.19, 1.09), max_sweeps: int = 3,
                 repair: bool = True, spread: float | None = SPREAD,
                 timing_model: timing.TimingModel | None = timing.DEFAULT,
                 seeds=timing.SEEDS, starvation: bool = True,
                 drift_cycles: int = DRIFT_CYCLES):
        self.model, self.fs, self.tau = model, fs, tau
        self.drift_cycles, self._long_ref = drift_cycles, None
        self.timing, self.seeds = timing_model, tuple(seeds)
        self.starvation = starvation and timing_model is not None
        self.repair, self.spread = repair, spread
        self.box = box
        self.space = dict(SPACE)
        for n in ("m", "b", "k"):
            if not all(math.isfinite(v) and v > 0.0 for v in box[n]):
                raise ValueError(f"the interval of {n} {box[n][0]:.3g} .. {box[n][1]:.3g} is not "
                                 "bounded: (32)/(34) cannot be guaranteed over it")
        m_eq_hi = 0.99 * box["m"][0]
        if not m_eq_hi > SPACE["m_eq"][0]:
            raise ValueError(f"the mass's lower bound {box['m'][0]:.3g} leaves no m_eq in "
                             f"[{SPACE['m_eq'][0]}, m_low): m* > 0 cannot be guaranteed")
        self.space["m_eq"] = (SPACE["m_eq"][0], m_eq_hi)
        self.names = list(self.space)
        traj = Trajectory.paper()
        x_top = max(traj.sample(i / fs)[0] for i in range(int(traj.duration * fs) + 1))
        self.reference = Reference(traj, fs)
        self.trajectory = traj
        self.driver = model_driver.factory(model, fs, tau, _G.v_min, _G.v_max)
        self.k_drivable = drivable_k(model, x_top, _G.v_max)
        self.margin = margin_models(model, rel, self.k_drivable)
        self.seed, self.n_random, self.n_starts = seed, n_random, n_starts
        self.factors, self.max_sweeps = tuple(factors), max_sweeps
        self.runs = 0
        self._nom, self._feas = {}, {}

    def clip_round(self, x):
        """``x`` clipped to the box, rounded to 3 significant digits, then repaired: ``alpha``
        lowered (rounded down) below :func:`alpha_bound`, so (32)/(34) hold by construction."""
        out = {}
        for n in self.names:
            if isinstance(self.space[n][0], str):
                out[n] = x[n]
            else:
                lo, hi = self.space[n]
                out[n] = min(max(round_sig(min(max(x[n], lo), hi)), lo), hi)
        if self.repair:
            cap = SAFETY * alpha_bound(out["k_p"], out["k_v"], out["m_eq"], self.box)
            if out["alpha"] >= cap:
                out["alpha"] = round_down(cap) if cap > 0.0 else 0.0
        return out

    def proof_holds(self, g: Gains) -> bool:
        (m0, m1), (b0, b1), (k0, k1) = self.box["m"], self.box["b"], self.box["k"]
        return all(check_stability(g, m, b, k).ok for m in (m0, m1) for b in (b0, b1)
                   for k in (k0, k1))

    def nominal(self, x, worse_than: float = math.inf):
        """``(J, metrics)`` of candidate ``x`` on the model: ``J`` the max motion error of a run
        that meets the constraints, ``inf`` for one that does not (or breaks (32)/(34)). Exact
        when ``J < worse_than``; otherwise only some value ``>= worse_than`` (the run is
        abandoned once its error reaches it: :func:`closed_loop`)."""
        key = tuple(x[n] for n in self.names)
        hit = self._nom.get(key)
        if hit is not None and (hit[2] or hit[0] >= worse_than):
            return hit[:2]
        try:
            g = to_gains(x)
        except ValueError:
            res = (math.inf, None, True)
        else:
            if not self.proof_holds(g):
                res = (math.inf, None, True)
            else:
                m = closed_loop(self.model, g, self.fs, self.tau, reference=self.reference,
                                motion_limit=worse_than, saturation_ends=True,
                                steady_limit=STEADY_MAX_M)
                self.runs += 1
                if m.get("abandoned") == "motion":
                    res = (m["max_abs_error_motion_m"], m, False)    # a lower bound
                else:
                    ok = (not m.get("abandoned") and m["stable"] and m["saturated_samples"] == 0
                          and m["max_abs_error_steady_m"] <= STEADY_MAX_M)
                    res = (m["max_abs_error_motion_m"] if ok else math.inf, m, True)
                    if ok and self.timing is not None:
                        res = self._timed(x, g, res[0], m, worse_than)
        self._nom[key] = res
        return res[:2]

    def controller_values(self, g: Gains) -> dict:
        """The controller node's parameters of gains ``g`` on this model: the schema's
        defaults at ``fs``, the file identify writes on top (the model's ``m_hat``, ``b_hat``,
        ``k_hat``, which the late-tick rules use, and the gains)."""
        from piezo_control.core.schemas import CONTROLLER
        mdl = self.model
        return CONTROLLER.validate({
            **CONTROLLER.defaults(), "fs": self.fs, "m_hat": mdl.m, "b_hat": mdl.b,
            "k_hat": mdl.k, "k_p": g.k_p, "k_v": g.k_v, "K_inv": list(g.K_inv),
            "alpha": g.alpha, "m_eq": g.m_eq, "boundary_layer": g.boundary_layer,
            "delta_v_hd": g.delta_v_hd, "d": g.d, "k_s": g.k_s,
            "velocity_estimator": g.velocity_estimator,
            "velocity_cutoff_hz": g.velocity_cutoff_hz})

    def _timed(self, x, g: Gains, J: float, m: dict, worse_than: float) -> tuple:
        """The timing constraint and objective: the real loop on the model (its driver,
        :mod:`~piezo_control.identification.model_driver`) under the timing model, once per
        seed; each run finite, unsaturated, steady error <= ``STEADY_MAX_M``, the last 50 ms
        within ``FINAL_ERROR_MAX_M``. ``(J, metrics, exact)``: ``J`` the largest motion error
        of the lockstep run and these, a lower bound (not exact) once a run passes
        ``worse_than``."""
        runs = timing.timed_runs(self.controller_values(g), self.trajectory, self.timing,
                                 self.seeds, factory=self.driver, stop_above=worse_than)
        self.runs += len(runs)
        J = max([J] + [r["max_abs_error_motion_m"] for r in runs])
        m = {**m, "timed": runs}
        if not J < worse_than:
            return (J, m, False)
        for r in runs:
            if (not r["finite"] or not r["final_error_m"] <= FINAL_ERROR_MAX_M
                    or r["saturated_samples"] != 0
                    or not r["max_abs_error_steady_m"] <= STEADY_MAX_M):
                return (math.inf, m, True)
        return (J, m, True)

    def feasible(self, x):
        key = tuple(x[n] for n in self.names)
        if key in self._feas:
            return self._feas[key]
        J, m = self.nominal(x)
        ok = math.isfinite(J)
        if ok:
            g = to_gains(x)
            J_lockstep = m["max_abs_error_motion_m"]
            # a margin run fails once its motion error exceeds MARGIN_RATIO times the nominal
            # lockstep error, or it saturates
            limit = math.nextafter(MARGIN_RATIO * J_lockstep, math.inf)
            for i, mdl in enumerate(self.margin):
                m = closed_loop(mdl, g, self.fs, self.tau, reference=self.reference,
                                motion_limit=limit, saturation_ends=True)
                self.runs += 1
                if (m.get("abandoned") or not m["stable"] or m["saturated_samples"] != 0
                        or m["max_abs_error_motion_m"] > MARGIN_RATIO * J_lockstep):
                    ok = False
                    self.margin.insert(0, self.margin.pop(i))   # the next check starts here
                    break
        if ok and self.drift_cycles > 1:
            ok = self._long_run(to_gains(x))
        if ok and self.timing is not None:
            d = timing.margin_delay_s(self.timing)
            (r,) = timing.timed_runs(self.controller_values(to_gains(x)), self.trajectory,
                                     timing.constant_delay(d), (1,), factory=self.driver)
            self.runs += 1
            ok = (r["finite"] and r["saturated_samples"] == 0
                  and r["max_abs_error_steady_m"] <= STEADY_MAX_M
                  and r["max_abs_error_motion_m"] <= MARGIN_RATIO * J_lockstep)
        if ok and self.starvation:
            cells = timing.starvation_cells(self.controller_values(to_gains(x)),
                                            self.trajectory, factory=self.driver,
                                            first_miss=True)
            self.runs += 1 + len(cells) * len(STARVATION_SEEDS)
            ok = all(c["met"] for c in cells)
        self._feas[key] = ok
        return ok

    def _long_run(self, g: Gains) -> bool:
        """The long-run constraint (:func:`cycle_errors`) on the model, in lockstep."""
        if self._long_ref is None:
            self._long_ref = Reference(repeated(self.trajectory, self.drift_cycles), self.fs)
        ref = self._long_ref
        stage = ModelStage(self.model, self.fs, self.tau, g.v_min, g.v_max)
        ctrl = RobustAdaptiveController(g)
        x = np.empty(ref.steps)
        try:
            for i in range(ref.steps):
                y = stage.measure()
                x[i] = y
                stage.step(ctrl.update(ref.t[i], y, ref.x_d[i], ref.x_d_dot[i],
                                       ref.x_d_ddot[i]))
        except (ValueError, OverflowError):
            return False
        self.runs += 1
        return cycle_errors(ref.t, x, ref.x_d, ref.x_d_dot, ref.x_d_ddot,
                            ref.trajectory)["ok"]

    def search(self) -> dict:
        rng = np.random.default_rng(self.seed)
        start = self.clip_round(START)
        pool = [start, self.clip_round(START_PROOF), self.clip_round(START_TIMED)]
        for _ in range(self.n_random):
            x = {}
            for n in self.names:
                sp = self.space[n]
                if isinstance(sp[0], str):
                    x[n] = sp[int(rng.integers(len(sp)))]
                elif self.spread is None:
                    x[n] = math.exp(rng.uniform(math.log(sp[0]), math.log(sp[1])))
                else:
                    x[n] = START_PROOF[n] * math.exp(rng.normal(0.0, math.log(self.spread)))
            pool.append(self.clip_round(x))
        scored = sorted(((self.nominal(x)[0], i, x) for i, x in enumerate(pool)),
                        key=lambda s: (s[0], s[1]))
        starts = []
        for J, _, x in scored:
            if not math.isfinite(J) or len(starts) >= max(self.n_starts, 1):
                break
            if self.feasible(x):
                starts.append((x, J))
        if not starts:
            return {"ok": False, "runs": self.runs,
                    "reason": "no candidate met the constraints on the model"}
        best, best_J = starts[0] if self.n_starts == 0 else (None, math.inf)
        for x0, J0 in starts if self.n_starts > 0 else ():
            x, J = self._coordinate(x0, J0)
            if J < best_J:
                best, best_J = x, J
        return {"ok": True, "x": best, "gains": to_gains(best), "objective_m": best_J,
                "runs": self.runs, "margin_models": len(self.margin)}

    def _coordinate(self, best, best_J):
        for f in self.factors:
            for _ in range(self.max_sweeps):
                improved = False
                for n in self.names:
                    sp = self.space[n]
                    moves = ([c for c in sp if c != best[n]] if isinstance(sp[0], str)
                             else [best[n] * f, best[n] / f])
                    for value in moves:
                        x = self.clip_round({**best, n: value})
                        if x == best:
                            continue
                        J = self.nominal(x, worse_than=best_J)[0]
                        if J < best_J and self.feasible(x):
                            best, best_J, improved = x, J, True
                            break
                if not improved:
                    break
        return best, best_J


__all__ = ["BUDGET", "DRIFT_CYCLES", "DRIFT_RATIO", "Reference", "Tuner", "closed_loop",
           "cycle_errors", "margin_models", "repeated", "to_gains", "uncertainty"]

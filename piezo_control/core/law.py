"""The robust adaptive motion-tracking law of the paper, eqs. (3)-(20), (45), (46).

``RobustAdaptiveController.update(t, x, x_d, x_d_dot, x_d_ddot)`` returns the voltage v_in of
eq. (46) (of eq. 18 with ``switching="sign"``) for one position sample, adapting phi_hat by
eq. (13); ``Gains`` holds and validates its settings, the paper's Section VI values by default.
The module also gives the paper's functions rho (3), s (4), varrho (5), s_dot (6), sigma (14),
x_eq_ddot (19) and sat (45) on their own. Beyond the paper, the output is clamped to
[v_min, v_max] with adaptation anti-windup and phi_hat is projected onto a box; both leave an
unsaturated, in-bounds run unchanged. The per-sample template (input checks, velocity
estimate, commit or undo) is the shared ``controller.Controller``; the stability conditions
(32)/(34) are in ``stability.py``. No ROS; Python floats and ``math`` only per sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from piezo_control.core.controller import Controller
from piezo_control.core.rules import (NONNEGATIVE, POSITIVE, ParamError, check_bounds, one_of,
                                      real, sequence)
from piezo_control.core.velocity import VELOCITY_ESTIMATORS, VelocitySettings, check_alpha_beta


# --------------------------------------------------------------------------------------------
# The special positive definite function and the switching function, eqs. (3)-(6), (14), (19)
# --------------------------------------------------------------------------------------------
# hypot() instead of sqrt(eps^2 + e^2): no overflow or underflow for any finite e_p.


def rho(e_p: float, epsilon: float) -> float:
    """Eq. (3): rho(e_p) = sqrt(eps^2 + e_p^2) - |eps| (positive definite, |eps| > 0).

    Evaluated as e_p^2 / (sqrt(eps^2 + e_p^2) + |eps|) (same value) to avoid the cancellation
    of the difference form when |e_p| << |eps|.
    """
    a = abs(e_p)
    return a * (a / (math.hypot(epsilon, e_p) + abs(epsilon)))


def s(e_p: float, epsilon: float) -> float:
    """Eq. (4): s(e_p) = d rho/d e_p = e_p / sqrt(eps^2 + e_p^2), a saturation in (-1, 1)."""
    return e_p / math.hypot(epsilon, e_p)


def varrho(e_p: float, epsilon: float) -> float:
    """Eq. (5): varrho(e_p) = d s/d e_p = eps^2 / (eps^2 + e_p^2)^(3/2) > 0."""
    h = math.hypot(epsilon, e_p)
    q = epsilon / h
    return q * q / h


def s_dot(e_p: float, e_p_dot: float, epsilon: float) -> float:
    """Eq. (6): s_dot = varrho(e_p) e_p_dot."""
    return varrho(e_p, epsilon) * e_p_dot


def sigma(e_p: float, e_p_dot: float, alpha: float, epsilon: float) -> float:
    """Eq. (14): sigma = e_p_dot + alpha s(e_p), the error / switching function."""
    return e_p_dot + alpha * s(e_p, epsilon)


def x_eq_ddot(x_d_ddot: float, e_p: float, e_p_dot: float, alpha: float,
              epsilon: float) -> float:
    """Eq. (19): x_eq_ddot = x_d_ddot - alpha s_dot(e_p)."""
    return x_d_ddot - alpha * s_dot(e_p, e_p_dot, epsilon)


def sat(z: float) -> float:
    """Eq. (45) with z = sigma/Delta: -1 for z < -1, z on [-1, 1], +1 for z > 1."""
    if z > 1.0:
        return 1.0
    if z < -1.0:
        return -1.0
    return z


def sign(z: float) -> float:
    """sigma/|sigma| of eq. (18), defined as 0 at sigma = 0 (the sentence under eq. 20)."""
    if z > 0.0:
        return 1.0
    if z < 0.0:
        return -1.0
    return 0.0


# --------------------------------------------------------------------------------------------
# Gains
# --------------------------------------------------------------------------------------------

SWITCHING = ("sat", "sign")

#: the single-value bound of each gain, written once: ``Gains`` checks it and the controller
#: node's schema declares it (``schemas.py``)
GAIN_BOUNDS = {name: POSITIVE for name in ("epsilon", "alpha", "m_eq", "boundary_layer",
                                           "epsilon_robust", "k_s", "velocity_cutoff_hz",
                                           "K_inv")}   # K_inv > 0: K positive definite, eq. 13
GAIN_BOUNDS["delta_v_hd"] = NONNEGATIVE   # a bound on |v_hd|, eq. 16
GAIN_BOUNDS["max_adaptation_step"] = NONNEGATIVE   # 0: no limit
GAIN_BOUNDS["sample_period"] = NONNEGATIVE         # 0: no late-tick rules
GAIN_BOUNDS["m_hat"] = GAIN_BOUNDS["k_hat"] = POSITIVE   # the nominal stage, eq. 2
GAIN_BOUNDS["b_hat"] = NONNEGATIVE

#: a sample more than this many periods after the one before it is a late tick
LATE_TICK_PERIODS = 1.5

_FLOAT_FIELDS = ("k_p", "k_v", "epsilon", "alpha", "m_eq", "boundary_layer", "delta_v_hd",
                 "epsilon_robust", "d", "k_s", "f_e", "v_min", "v_max", "velocity_cutoff_hz",
                 "max_adaptation_step", "sample_period", "m_hat", "b_hat", "k_hat")
_VECTOR_FIELDS = {"K_inv": 4, "phi_hat_0": 4, "phi_hat_min": 4, "phi_hat_max": 4}
_BOOL_FIELDS = ("anti_windup", "adaptation", "robust", "late_tick_rules")


@dataclass(frozen=True)
class Gains(VelocitySettings):
    """Control-law settings; the defaults are the paper's Section VI values.

    Ints are accepted where floats are expected (converted); the arrays accept tuples or lists
    and are stored as tuples of float. ``__post_init__`` validates everything and raises
    ``ParamError`` naming the parameter (and element index), value and rule:

    * every number finite;
    * the bounds of ``GAIN_BOUNDS``: ``alpha, epsilon, boundary_layer, m_eq, k_s,
      epsilon_robust, velocity_cutoff_hz > 0``, every ``K_inv`` entry > 0 (K positive definite,
      eq. 13), ``delta_v_hd >= 0`` (a bound on |v_hd|, eq. 16);
    * ``max_adaptation_step >= 0`` (0: no limit), ``sample_period >= 0`` (0: no late-tick
      rules); ``m_hat, k_hat > 0``, ``b_hat >= 0`` (the nominal stage);
    * ``d >= delta_v_hd + epsilon_robust`` (eq. 20);
    * ``v_min < v_max``; ``phi_hat_min <= phi_hat_max`` element-wise and ``phi_hat_0`` inside;
    * ``switching`` in ``("sat", "sign")``, ``velocity_estimator`` in ``VELOCITY_ESTIMATORS``;
    * ``alpha_beta`` stable for the tracker (``velocity.check_alpha_beta``);
    * ``anti_windup, adaptation, robust, late_tick_rules`` are bools.

    The gains k_p, k_v themselves are not restricted here; ``stability.check_stability`` tests
    (32), (34).
    """

    k_p: float = 5000.0           # V/m
    k_v: float = 200.0            # V s/m
    K_inv: tuple = (6.5e5,) * 4   # diag of K^-1, eq (13)
    epsilon: float = 1e-6         # epsilon (m), eq (3)
    alpha: float = 1e-2           # alpha (m/s), eq (14)
    m_eq: float = 0.1             # V s^2/m
    boundary_layer: float = 0.16  # Delta (m/s), eq (45)
    delta_v_hd: float = 30.0      # delta v_hd (V), eq (16)
    epsilon_robust: float = 1.0   # epsilon (V), eq (20)
    d: float = 31.0               # V, d >= delta_v_hd + epsilon_robust (20)
    k_s: float = 150.0            # V s/m
    f_e: float = 0.0              # V
    phi_hat_0: tuple = (0.0,) * 4  # phi_hat(0) = [m*, b, k, v_dc]
    switching: str = "sat"        # "sat" (eq 46) or "sign" (eq 18)
    v_min: float = -20.0          # output limits (V), amplifier range
    v_max: float = 120.0
    anti_windup: bool = True
    phi_hat_min: tuple = (-1e3, -1e6, -1e9, -1e3)  # projection bounds (wide: never active in
    phi_hat_max: tuple = (1e3, 1e6, 1e9, 1e3)      # the paper's run)
    adaptation: bool = True       # ablation switch: False == K^-1 = 0
    max_adaptation_step: float = 8e-4   # s: the longest step (13) integrates (2 samples of
                                        # 2.5 kHz); 0: any step (see RobustAdaptiveController)
    robust: bool = True           # ablation switch: False == d = 0
    # the nominal stage of eq. 2 (volt units): the (32)/(34) check and the late-tick course
    m_hat: float = 0.105          # V s^2/m
    b_hat: float = 3000.0         # V s/m
    k_hat: float = 2.0e6          # V/m
    late_tick_rules: bool = True  # False: every step as printed, however late (ablation)
    sample_period: float = 0.0    # s, 1/fs of the loop (schemas.gains_from); 0: no late ticks
    velocity_estimator: str = "backward_difference"
    velocity_cutoff_hz: float = 500.0               # for "filtered_difference"
    alpha_beta: tuple = (0.5, 0.1)                  # (alpha, beta) for "alpha_beta"

    def __post_init__(self):
        put = object.__setattr__   # frozen: normalise types in place once
        for name in _FLOAT_FIELDS:
            put(self, name, real(name, getattr(self, name)))
        for name, n in _VECTOR_FIELDS.items():
            put(self, name, sequence(name, getattr(self, name), n))
        put(self, "alpha_beta", check_alpha_beta("alpha_beta", self.alpha_beta))
        for name in _BOOL_FIELDS:
            value = getattr(self, name)
            if not isinstance(value, bool):
                raise ParamError(name, value, "must be a bool")
        for name, bound in GAIN_BOUNDS.items():
            value = getattr(self, name)
            if isinstance(value, tuple):
                for i, v in enumerate(value):
                    check_bounds(name, v, **bound, index=i)
            else:
                check_bounds(name, value, **bound)
        bound = self.delta_v_hd + self.epsilon_robust
        if not self.d >= bound:
            raise ParamError("d", self.d, f"must be >= delta_v_hd + epsilon_robust = {bound!r} "
                             "(eq. 20)")
        if not self.v_min < self.v_max:
            raise ParamError("v_min", self.v_min, f"must be < v_max = {self.v_max!r}")
        for i, (lo, hi) in enumerate(zip(self.phi_hat_min, self.phi_hat_max)):
            if not lo <= hi:
                raise ParamError("phi_hat_min", lo, f"must be <= phi_hat_max[{i}] = {hi!r}", i)
        for i, (v, lo, hi) in enumerate(zip(self.phi_hat_0, self.phi_hat_min, self.phi_hat_max)):
            if not lo <= v <= hi:
                raise ParamError("phi_hat_0", v, f"must be within [phi_hat_min[{i}], "
                                 f"phi_hat_max[{i}]] = [{lo!r}, {hi!r}]", i)
        one_of("switching", self.switching, SWITCHING)
        one_of("velocity_estimator", self.velocity_estimator, VELOCITY_ESTIMATORS)



GAIN_FIELDS = tuple(f.name for f in fields(Gains))
# --------------------------------------------------------------------------------------------
# The controller
# --------------------------------------------------------------------------------------------

# every term of an update: (name, meaning, unit); doc/nodes.md's ~/state table is made from it
TERM_DOCS = (
    ("e_p", "position error x - x_d", "m"),
    ("e_p_dot", "velocity error x_dot_hat - x_d_dot", "m/s"),
    ("x_dot_hat", "estimated velocity", "m/s"),
    ("sigma", "switching function, eq. 14", "m/s"),
    ("s", "s(e_p), eq. 4", "1"),
    ("s_dot", "time derivative of s, eq. 6", "1/s"),
    ("x_eq_ddot", "equivalent acceleration, eq. 19", "m/s^2"),
    ("phi_hat_m", "estimate of m* (phi_hat[0])", "V s^2/m"),
    ("phi_hat_b", "estimate of b (phi_hat[1])", "V s/m"),
    ("phi_hat_k", "estimate of k (phi_hat[2])", "V/m"),
    ("phi_hat_dc", "estimate of v_dc (phi_hat[3])", "V"),
    ("v_p", "proportional term -k_p e_p", "V"),
    ("v_v", "derivative term -k_v e_p_dot", "V"),
    ("v_hat_in", "adaptive feed-forward x_d^T phi_hat, eq. 15", "V"),
    ("v_f_e", "known-load term f_e", "V"),
    ("v_eq", "m_eq x_eq_ddot term", "V"),
    ("v_s", "-k_s sigma term", "V"),
    ("v_d", "robust term -d sat(sigma/Delta) (eq. 46) or -d sign(sigma) (eq. 18)", "V"),
    ("v_in_unsat", "the law's output before the limits", "V"),
    ("v_in", "published voltage (clamped, or the safe voltage)", "V"),
    ("saturated", "-1 at v_min, +1 at v_max, 0 inside", "1"),
)
TERM_NAMES = tuple(name for name, _, _ in TERM_DOCS)

# slot of each term, in TERM_NAMES order (terms() reads them; update() writes them)
_TERM_SLOTS = tuple("_T_" + n for n in TERM_NAMES)


class RobustAdaptiveController(Controller):
    """The paper's law (46) (or (18) with ``switching="sign"``) with adaptation (13), (15).

    ``update(t, x, x_d, x_d_dot, x_d_ddot)`` takes the sample instant ``t`` (s, from
    ``timebase.seconds``), the measured position ``x`` and the desired motion, and returns the
    clamped voltage ``v_in``. Per sample k (``dt_k = t_k - t_{k-1}``):

    1. ``x_dot_hat`` from the velocity estimator fed with ``(t, x)``;
       ``e_p = x - x_d``, ``e_p_dot = x_dot_hat - x_d_dot``; s, s_dot, sigma, x_eq_ddot (4)-(19);
    2. adaptation (13), rectangle rule with the values at the sample that ends the step:
       ``phi_hat_k = phi_hat_{k-1} - dt_k K^-1 x_d(t_k) sigma_k``, then projected element-wise
       onto ``[phi_hat_min, phi_hat_max]``. A step longer than ``Gains.max_adaptation_step``
       (samples missed: their stamps are further apart than the limit) integrates only that
       long, ``dt_k`` replaced by the limit: the adaptation is frozen over the rest of the gap,
       as during a hold, since sigma_k says nothing about the error while the output was
       held. Without the limit the rectangle rule extrapolates sigma_k over the whole gap:
       with the paper's gains and ``|e_p| >> epsilon`` (so ``|sigma| ~ alpha``) that moves
       phi_hat_dc by ``K^-1 alpha dt = 6500 V/s * dt``, 65 V after a 10 ms gap, in one
       sample. ``max_adaptation_step = 0`` removes the limit. Skipped (anti-windup,
       ``Gains.anti_windup``) when the output computed with ``phi_hat_{k-1}`` is beyond a limit
       and the update's contribution ``x_d^T (phi_hat_k - phi_hat_{k-1})`` has the sign of
       that saturation (it would deepen it); applied when it leads back inside. Unsaturated
       samples are never affected.
    3. ``v_hat_in = x_d^T phi_hat_k`` (15) and the output (46), clamped to ``[v_min, v_max]``.
    4. A late tick: ``dt_k > LATE_TICK_PERIODS * sample_period`` (samples missed: a starved host
       woke the loop late, or positions were lost), with ``late_tick_rules``. The law as
       printed is a continuous design run at ``T = sample_period``; its proportional action
       through sigma (``(k_s + d/Delta) alpha/epsilon``, 3.4e6 V/m with the paper's gains, above
       the stage's stiffness) and its integral action through (13) are stable because the
       stage moves only a quarter of the way to a new voltage in one period. Held for a longer
       interval, the same corrections overshoot, and a burst of late ticks becomes a growing
       oscillation. So on a late tick:

       * every error-driven term (``v_p, v_v, v_s, v_d`` and the ``alpha s_dot`` part of
         ``v_eq``) is scaled by ``T / dt_k``: held for ``dt_k`` it has the impulse of one tick
         on time;
       * (13) integrates over ``min(T, max_adaptation_step, epsilon k_hat / (alpha x_d^T K^-1
         x_d))``: at most one period, and at most the step whose integral action corrects a
         small error once on the nominal stiffness (a loop gain of one per tick when the stage
         settles between ticks);
       * phi_hat_dc takes the course: the nominal stage's voltage for the reference's change
         since the last sample, ``(m_hat - phi_hat_m - m_eq) dx_d_ddot + (b_hat - phi_hat_b)
         dx_d_dot + (k_hat - phi_hat_k) dx_d``, the part of the nominal model the law's own
         feed-forward does not carry (none at rest), so the output follows the reference
         whatever the timing and the law's next samples do not undo it (it is the law's state);
         not while disabled, and not into a saturation it would deepen (anti-windup).

       A tick on time (``dt_k`` within ``LATE_TICK_PERIODS`` periods) is the law as above,
       bit for bit.

    First call: no previous sample, so the velocity estimate is 0 and there is no adaptation.
    ``dt == 0``: nothing is updated and the last output is returned. ``dt < 0`` or a non-finite
    input (or a numerical overflow) raises ``ValueError`` with the state unchanged; the output is
    never NaN.

    ``adaptation=False`` freezes phi_hat at phi_hat(0) (the ablation K^-1 = 0, apart from the
    phi_hat_dc shifts of a bumpless transfer); ``robust=False`` removes the d term (d = 0).
    """

    GAINS = Gains
    TERM_NAMES = TERM_NAMES
    _TERM_SLOTS = _TERM_SLOTS

    __slots__ = (
        # constants from the gains (_precompute)
        "_kp", "_kv", "_eps", "_alpha", "_meq", "_inv_delta", "_d", "_ks", "_fe",
        "_K0", "_K1", "_K2", "_K3", "_lo0", "_lo1", "_lo2", "_lo3", "_hi0", "_hi1",
        "_hi2", "_hi3", "_adapt", "_aw", "_sign", "_max_step",
        "_T", "_late_dt", "_m_c", "_b_c", "_k_c", "_step_gain",
        # state: phi_hat
        "_p0", "_p1", "_p2", "_p3",
    ) + _TERM_SLOTS

    # ---- the hooks of Controller -------------------------------------------------------------

    def _precompute(self) -> None:
        """Per-gain constants of the hot path (called at init and by set_gains)."""
        g = self._gains
        self._kp, self._kv = g.k_p, g.k_v
        self._eps, self._alpha = g.epsilon, g.alpha
        self._meq, self._ks, self._fe = g.m_eq, g.k_s, g.f_e
        self._inv_delta = 1.0 / g.boundary_layer
        self._d = g.d if g.robust else 0.0
        self._sign = g.switching == "sign"
        self._vmin, self._vmax = g.v_min, g.v_max
        self._K0, self._K1, self._K2, self._K3 = g.K_inv
        self._lo0, self._lo1, self._lo2, self._lo3 = g.phi_hat_min
        self._hi0, self._hi1, self._hi2, self._hi3 = g.phi_hat_max
        self._adapt = g.adaptation
        self._max_step = g.max_adaptation_step or math.inf
        self._aw = g.anti_windup
        # late ticks (item 4 of the class docstring)
        self._T = g.sample_period
        self._late_dt = (LATE_TICK_PERIODS * g.sample_period
                         if g.late_tick_rules and g.sample_period > 0.0 else math.inf)
        self._m_c, self._b_c, self._k_c = g.m_hat - g.m_eq, g.b_hat, g.k_hat
        self._step_gain = g.alpha / (g.epsilon * g.k_hat)   # 1/s per unit of x_d^T K^-1 x_d

    def _project(self) -> None:
        """Clip phi_hat element-wise onto the projection box."""
        self._p0 = min(max(self._p0, self._lo0), self._hi0)
        self._p1 = min(max(self._p1, self._lo1), self._hi1)
        self._p2 = min(max(self._p2, self._lo2), self._hi2)
        self._p3 = min(max(self._p3, self._lo3), self._hi3)

    def _reset_state(self) -> None:
        """phi_hat back to phi_hat(0)."""
        self._p0, self._p1, self._p2, self._p3 = self._gains.phi_hat_0

    def _state_terms(self) -> None:
        self._T_phi_hat_m, self._T_phi_hat_b = self._p0, self._p1
        self._T_phi_hat_k, self._T_phi_hat_dc = self._p2, self._p3

    def _fit_state(self, fresh: bool) -> None:
        """New gains: before any update phi_hat becomes the new phi_hat(0); after one, phi_hat
        is kept, projected onto the new bounds."""
        if fresh:
            self._reset_state()
        else:
            self._project()

    def course_rate(self, x_d_dot: float, x_d_ddot: float) -> float:
        """The nominal stage's voltage rate for the reference's motion, ``k_hat x_d_dot +
        b_hat x_d_ddot`` (V/s): the course the output would take between samples (the late
        tick's course, item 4 of the class docstring, as a rate; the jerk's ``m_hat`` term is
        left out, 0.1 % of it on the paper's trajectory)."""
        return self._k_c * x_d_dot + self._b_c * x_d_ddot

    @property
    def phi_hat(self) -> tuple:
        """phi_hat = (m*_hat, b_hat, k_hat, v_dc_hat), eq. (12)."""
        return (self._p0, self._p1, self._p2, self._p3)

    # ---- per sample (the template: Controller.update) ----------------------------------------

    def _compute(self, x, x_d, x_d_dot, x_d_ddot, x_dot_hat, dt, target):
        """The law at one state; commits phi_hat and the terms and returns v_in, or returns
        None (committing nothing) if anything overflowed. ``dt > 0`` integrates (13);
        ``target`` (not None) shifts phi_hat_dc so that v_in_unsat == target (bumpless)."""
        e_p = x - x_d
        e_p_dot = x_dot_hat - x_d_dot
        eps = self._eps
        alpha = self._alpha
        h = math.hypot(eps, e_p)
        s_ = e_p / h                                  # (4)
        q = eps / h
        s_dot_ = (q * q / h) * e_p_dot                # (5), (6)
        sig = e_p_dot + alpha * s_                    # (14)
        xeq = x_d_ddot - alpha * s_dot_               # (19)
        v_p = -self._kp * e_p
        v_v = -self._kv * e_p_dot
        v_f_e = self._fe
        v_eq = self._meq * xeq
        v_s = -self._ks * sig
        if self._sign:                                # (18)
            z = 1.0 if sig > 0.0 else (-1.0 if sig < 0.0 else 0.0)
        else:                                         # (45)
            z = sig * self._inv_delta
            if z > 1.0:
                z = 1.0
            elif z < -1.0:
                z = -1.0
        v_d = -self._d * z
        p0, p1, p2, p3 = self._p0, self._p1, self._p2, self._p3
        vmin, vmax = self._vmin, self._vmax
        late = dt > self._late_dt
        if late:                  # a late tick: one on-time tick's impulse (class docstring)
            lam = self._T / dt
            v_p *= lam
            v_v *= lam
            v_s *= lam
            v_d *= lam
            v_eq = self._meq * (x_d_ddot + (xeq - x_d_ddot) * lam)
        if dt > 0.0 and self._adapt and self._enabled:
            # (13), rectangle rule at the end of the step: dphi = -dt K^-1 x_d(t_k) sigma_k,
            # over at most max_adaptation_step (missed samples are not integrated)
            if late:
                step = min(self._T, self._max_step, 1.0 / (self._step_gain * (
                    self._K0 * x_d_ddot * x_d_ddot + self._K1 * x_d_dot * x_d_dot
                    + self._K2 * x_d * x_d + self._K3)))
            else:
                step = dt if dt <= self._max_step else self._max_step
            g = step * sig
            d0 = -self._K0 * x_d_ddot * g
            d1 = -self._K1 * x_d_dot * g
            d2 = -self._K2 * x_d * g
            d3 = -self._K3 * g
            integrate = True
            if self._aw:
                v_old = v_p + v_v + (x_d_ddot * p0 + x_d_dot * p1 + x_d * p2 + p3) \
                    + v_f_e + v_eq + v_s + v_d
                if v_old > vmax or v_old < vmin:
                    contrib = x_d_ddot * d0 + x_d_dot * d1 + x_d * d2 + d3
                    if (contrib > 0.0) if v_old > vmax else (contrib < 0.0):
                        integrate = False     # the update would deepen the saturation
            if integrate:
                p0 += d0
                p1 += d1
                p2 += d2
                p3 += d3
                # projection onto the box (NaN passes through and is caught below)
                if p0 < self._lo0:
                    p0 = self._lo0
                elif p0 > self._hi0:
                    p0 = self._hi0
                if p1 < self._lo1:
                    p1 = self._lo1
                elif p1 > self._hi1:
                    p1 = self._hi1
                if p2 < self._lo2:
                    p2 = self._lo2
                elif p2 > self._hi2:
                    p2 = self._hi2
                if p3 < self._lo3:
                    p3 = self._lo3
                elif p3 > self._hi3:
                    p3 = self._hi3
        v_hat = x_d_ddot * p0 + x_d_dot * p1 + x_d * p2 + p3          # (15)
        v_unsat = v_p + v_v + v_hat + v_f_e + v_eq + v_s + v_d          # (46) / (18)
        if late and self._enabled:
            # the course: the nominal stage's voltage for the reference's change since the
            # last sample, beyond what phi_hat already feeds forward
            course = ((self._m_c - p0) * (x_d_ddot - self._xd_ddot)
                      + (self._b_c - p1) * (x_d_dot - self._xd_dot)
                      + (self._k_c - p2) * (x_d - self._xd))
            if not (self._aw and ((v_unsat > vmax and course > 0.0)
                                  or (v_unsat < vmin and course < 0.0))):
                p3 = min(max(p3 + course, self._lo3), self._hi3)
                v_hat = x_d_ddot * p0 + x_d_dot * p1 + x_d * p2 + p3
                v_unsat = v_p + v_v + v_hat + v_f_e + v_eq + v_s + v_d
        if target is not None:
            # bumpless transfer: move the constant-disturbance estimate by the output jump
            p3 = min(max(p3 + (target - v_unsat), self._lo3), self._hi3)
            v_hat = x_d_ddot * p0 + x_d_dot * p1 + x_d * p2 + p3
            v_unsat = v_p + v_v + v_hat + v_f_e + v_eq + v_s + v_d
        chk = v_unsat + sig + xeq + p0 + p1 + p2 + p3
        if chk - chk != 0.0:
            return None
        if not self._enabled:
            v, satd = self._safe, 0
        elif v_unsat > vmax:
            v, satd = vmax, 1
        elif v_unsat < vmin:
            v, satd = vmin, -1
        else:
            v, satd = v_unsat, 0
        self._p0, self._p1, self._p2, self._p3 = p0, p1, p2, p3
        self._T_e_p, self._T_e_p_dot, self._T_x_dot_hat = e_p, e_p_dot, x_dot_hat
        self._T_sigma, self._T_s, self._T_s_dot, self._T_x_eq_ddot = sig, s_, s_dot_, xeq
        self._T_phi_hat_m, self._T_phi_hat_b, self._T_phi_hat_k, self._T_phi_hat_dc = \
            p0, p1, p2, p3
        self._T_v_p, self._T_v_v, self._T_v_hat_in, self._T_v_f_e = v_p, v_v, v_hat, v_f_e
        self._T_v_eq, self._T_v_s, self._T_v_d = v_eq, v_s, v_d
        self._T_v_in_unsat, self._T_v_in, self._T_saturated = v_unsat, v, satd
        return v

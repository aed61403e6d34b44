"""The robust adaptive motion-tracking law of the paper, eqs. (3)-(20), (45), (46).

Notation follows the paper (symbols in the docstrings, ASCII names in the code):

* e_p = x - x_d, e_p_dot = x_dot_hat - x_d_dot (x_dot_hat from a ``velocity`` estimator);
* rho (3), s = d rho/d e_p (4), varrho = d s/d e_p (5), s_dot = varrho e_p_dot (6);
* sigma = e_p_dot + alpha s(e_p) (14), x_eq_ddot = x_d_ddot - alpha s_dot (19);
* x_d = [x_d_ddot, x_d_dot, x_d, 1]^T, phi_hat = [m*_hat, b_hat, k_hat, v_dc_hat]^T (12);
  adaptation d phi_hat/dt = -K^-1 x_d sigma (13); v_hat_in = x_d^T phi_hat (15);
* output (46): v_in = -k_p e_p - k_v e_p_dot + v_hat_in + f_e + m_eq x_eq_ddot - k_s sigma
  - d sat(sigma/Delta), with sat of (45); ``switching="sign"`` uses sigma/|sigma| instead (18).

Beyond the paper (which never saturates in its run): output limits with adaptation anti-windup
and a projection of phi_hat onto a box; both leave an unsaturated, in-bounds run unchanged.

No ROS import, no numpy in the per-sample path: Python floats and ``math`` only.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields
from typing import NamedTuple

from piezo_control.core.velocity import (VELOCITY_ESTIMATORS, estimator_settings,
                                    make_velocity_estimator)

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


class GainError(ValueError):
    """A bad gain: ``.name`` (the Gains field), ``.value`` (offending value), ``.rule``.

    ``.index`` is the element index for the array gains (else None). The message reads
    ``name=value: rule`` (``name[i]=value: rule`` for an element), e.g. ``alpha=-1.0: must be > 0``.
    """

    def __init__(self, name: str, value, rule: str, index: int | None = None):
        self.name = name
        self.value = value
        self.rule = rule
        self.index = index
        label = name if index is None else f"{name}[{index}]"
        super().__init__(f"{label}={value!r}: {rule}")


_FLOAT_FIELDS = ("k_p", "k_v", "epsilon", "alpha", "m_eq", "boundary_layer", "delta_v_hd",
                 "epsilon_robust", "d", "k_s", "f_e", "v_min", "v_max", "velocity_cutoff_hz")
_POSITIVE_FIELDS = ("epsilon", "alpha", "m_eq", "boundary_layer", "epsilon_robust", "k_s",
                    "velocity_cutoff_hz")
_VECTOR_FIELDS = {"K_inv": 4, "phi_hat_0": 4, "phi_hat_min": 4, "phi_hat_max": 4,
                  "alpha_beta": 2}
_BOOL_FIELDS = ("anti_windup", "adaptation", "robust")
SWITCHING = ("sat", "sign")


def _as_float(name: str, value, index: int | None = None) -> float:
    # bool is an int subclass but a bool where a number is expected is a configuration mistake.
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise GainError(name, value, "must be a number", index)
    v = float(value)
    if not math.isfinite(v):
        raise GainError(name, v, "must be finite", index)
    return v


@dataclass(frozen=True)
class Gains:
    """Control-law settings; the defaults are the paper's Section VI values.

    Ints are accepted where floats are expected (converted); the arrays accept tuples or lists
    and are stored as tuples of float. ``__post_init__`` validates everything and raises
    ``GainError`` naming the parameter, value and rule:

    * every number finite;
    * ``alpha, epsilon, boundary_layer, m_eq, k_s, epsilon_robust, velocity_cutoff_hz > 0``
      and every ``K_inv`` entry > 0 (K positive definite, eq. 13);
    * ``delta_v_hd >= 0`` (a bound on |v_hd|, eq. 16) and ``d >= delta_v_hd + epsilon_robust``
      (eq. 20);
    * ``v_min < v_max``; ``phi_hat_min <= phi_hat_max`` element-wise and ``phi_hat_0`` inside;
    * ``switching`` in ``("sat", "sign")``, ``velocity_estimator`` in ``VELOCITY_ESTIMATORS``;
    * ``alpha_beta = (a, b)`` with ``0 < a < 2``, ``0 < b < 4 - 2a`` (tracker stability);
    * ``anti_windup, adaptation, robust`` are bools.

    The gains k_p, k_v themselves are not restricted here; ``check_stability`` tests (32), (34).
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
    robust: bool = True           # ablation switch: False == d = 0
    velocity_estimator: str = "backward_difference"
    velocity_cutoff_hz: float = 500.0               # for "filtered_difference"
    alpha_beta: tuple = (0.5, 0.1)                  # (alpha, beta) for "alpha_beta"

    def __post_init__(self):
        put = object.__setattr__   # frozen: normalise types in place once
        for name in _FLOAT_FIELDS:
            put(self, name, _as_float(name, getattr(self, name)))
        for name, n in _VECTOR_FIELDS.items():
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
                raise GainError(name, value, f"must be a sequence of {n} numbers")
            if len(value) != n:
                raise GainError(name, value, f"must have {n} elements, got {len(value)}")
            put(self, name, tuple(_as_float(name, v, i) for i, v in enumerate(value)))
        for name in _BOOL_FIELDS:
            value = getattr(self, name)
            if not isinstance(value, bool):
                raise GainError(name, value, "must be a bool")
        for name in _POSITIVE_FIELDS:
            value = getattr(self, name)
            if not value > 0.0:
                raise GainError(name, value, "must be > 0")
        for i, v in enumerate(self.K_inv):
            if not v > 0.0:
                raise GainError("K_inv", v, "must be > 0 (K positive definite, eq. 13)", i)
        if not self.delta_v_hd >= 0.0:
            raise GainError("delta_v_hd", self.delta_v_hd, "must be >= 0 (bound on |v_hd|, eq. 16)")
        bound = self.delta_v_hd + self.epsilon_robust
        if not self.d >= bound:
            raise GainError("d", self.d, f"must be >= delta_v_hd + epsilon_robust = {bound!r} "
                            "(eq. 20)")
        if not self.v_min < self.v_max:
            raise GainError("v_min", self.v_min, f"must be < v_max = {self.v_max!r}")
        for i, (lo, hi) in enumerate(zip(self.phi_hat_min, self.phi_hat_max)):
            if not lo <= hi:
                raise GainError("phi_hat_min", lo, f"must be <= phi_hat_max[{i}] = {hi!r}", i)
        for i, (v, lo, hi) in enumerate(zip(self.phi_hat_0, self.phi_hat_min, self.phi_hat_max)):
            if not lo <= v <= hi:
                raise GainError("phi_hat_0", v, f"must be within [phi_hat_min[{i}], "
                                f"phi_hat_max[{i}]] = [{lo!r}, {hi!r}]", i)
        if self.switching not in SWITCHING:
            raise GainError("switching", self.switching, f"must be one of {SWITCHING}")
        if self.velocity_estimator not in VELOCITY_ESTIMATORS:
            raise GainError("velocity_estimator", self.velocity_estimator,
                            f"must be one of {VELOCITY_ESTIMATORS}")
        a, b = self.alpha_beta
        if not 0.0 < a < 2.0:
            raise GainError("alpha_beta", a, "must be in (0, 2) (alpha-beta stability)", 0)
        if not 0.0 < b < 4.0 - 2.0 * a:
            raise GainError("alpha_beta", b, f"must be in (0, 4 - 2*alpha_beta[0]) = "
                            f"(0, {4.0 - 2.0 * a!r}) (alpha-beta stability)", 1)

    def velocity_settings(self) -> tuple:
        """The settings that define the velocity estimator (a change means a new estimator)."""
        return estimator_settings(self.velocity_estimator, self.velocity_cutoff_hz,
                                  self.alpha_beta)

    def make_velocity_estimator(self):
        """A fresh velocity estimator as configured."""
        return make_velocity_estimator(self.velocity_estimator,
                                       cutoff_hz=self.velocity_cutoff_hz,
                                       alpha_beta=self.alpha_beta)


GAIN_FIELDS = tuple(f.name for f in fields(Gains))

# --------------------------------------------------------------------------------------------
# The controller
# --------------------------------------------------------------------------------------------

# every term of an update: (name, meaning, unit); the README's ~/state table is made from it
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


class ControllerOutput:
    """What the law and the PID baseline (``piezo_control.core.pid``) share: the disable/enable
    switch with its safe voltage and bumpless re-enable, and the accessors of the last sample.
    Subclasses hold the slots (``_enabled``, ``_bump``, ``_safe``, ``_vmin``, ``_vmax``,
    ``_gains``, ``_est`` and one ``_T_<name>`` per entry of ``TERM_NAMES``)."""

    __slots__ = ()
    TERM_NAMES: tuple = ()
    _TERM_SLOTS: tuple = ()

    def set_enabled(self, enabled: bool, safe_voltage: float = 0.0) -> None:
        """Disable (update() returns ``safe_voltage``; the integrating state -- the law's
        phi_hat, the PID's integral term -- frozen; estimator and terms still evaluated) or
        re-enable.

        Re-enabling is bumpless: at the first update after it, the integrating state (the
        law's phi_hat_dc, the PID's integral term) is shifted so that the output equals the
        last applied output (the safe voltage), and the controller continues from there.
        """
        if enabled:
            if not self._enabled:
                self._enabled = True
                self._bump = True
            return
        if isinstance(safe_voltage, bool) or not isinstance(safe_voltage, numbers.Real):
            raise ValueError(f"safe_voltage={safe_voltage!r}: must be a number")
        sv = float(safe_voltage)
        if not (math.isfinite(sv) and self._vmin <= sv <= self._vmax):
            raise ValueError(f"safe_voltage={sv!r}: must be finite and within [v_min, v_max] = "
                             f"[{self._vmin!r}, {self._vmax!r}]")
        self._enabled = False
        self._bump = False
        self._safe = sv
        self._T_v_in = sv
        self._T_saturated = 0

    @property
    def gains(self):
        return self._gains

    @property
    def last_output(self) -> float:
        """The last returned (applied) voltage."""
        return self._T_v_in

    @property
    def enabled(self) -> bool:
        return self._enabled

    @property
    def velocity_estimator(self):
        return self._est

    def terms(self) -> dict:
        """Every term of the last update, in ``TERM_NAMES`` order (built on request).

        ``v_in_unsat`` is the controller's value before the limits, ``v_in`` the returned
        voltage (the clamped value, or the safe voltage while disabled), ``saturated`` -1/0/+1
        for clamped at v_min / not clamped / clamped at v_max. While disabled the other terms
        are still evaluated (the integrating state frozen).
        """
        return {name: getattr(self, slot) for name, slot in zip(self.TERM_NAMES,
                                                                self._TERM_SLOTS)}


class RobustAdaptiveController(ControllerOutput):
    """The paper's law (46) (or (18) with ``switching="sign"``) with adaptation (13), (15).

    ``update(t, x, x_d, x_d_dot, x_d_ddot)`` takes the sample instant ``t`` (s, from
    ``timebase.seconds``), the measured position ``x`` and the desired motion, and returns the
    clamped voltage ``v_in``. Per sample k (``dt_k = t_k - t_{k-1}``):

    1. ``x_dot_hat`` from the velocity estimator fed with ``(t, x)``;
       ``e_p = x - x_d``, ``e_p_dot = x_dot_hat - x_d_dot``; s, s_dot, sigma, x_eq_ddot (4)-(19);
    2. adaptation (13), rectangle rule with the values at the sample that ends the step:
       ``phi_hat_k = phi_hat_{k-1} - dt_k K^-1 x_d(t_k) sigma_k``, then projected element-wise
       onto ``[phi_hat_min, phi_hat_max]``. Skipped (anti-windup, ``Gains.anti_windup``) when
       the output computed with ``phi_hat_{k-1}`` is beyond a limit and the update's contribution
       ``x_d^T (phi_hat_k - phi_hat_{k-1})`` has the sign of that saturation (it would deepen
       it); applied when it leads back inside. Unsaturated samples are never affected.
    3. ``v_hat_in = x_d^T phi_hat_k`` (15) and the output (46), clamped to ``[v_min, v_max]``.

    First call: no previous sample, so the velocity estimate is 0 and there is no adaptation.
    ``dt == 0``: nothing is updated and the last output is returned. ``dt < 0`` or a non-finite
    input (or a numerical overflow) raises ``ValueError`` with the state unchanged; the output is
    never NaN.

    ``adaptation=False`` freezes phi_hat at phi_hat(0) (the ablation K^-1 = 0, apart from the
    phi_hat_dc shifts of a bumpless transfer); ``robust=False`` removes the d term (d = 0).
    """

    TERM_NAMES = TERM_NAMES
    _TERM_SLOTS = _TERM_SLOTS

    __slots__ = (
        "_gains", "_est", "_est_settings",
        # constants from the gains (_precompute)
        "_kp", "_kv", "_eps", "_alpha", "_meq", "_inv_delta", "_d", "_ks", "_fe", "_vmin",
        "_vmax", "_K0", "_K1", "_K2", "_K3", "_lo0", "_lo1", "_lo2", "_lo3", "_hi0", "_hi1",
        "_hi2", "_hi3", "_adapt", "_aw", "_sign",
        # state
        "_t", "_p0", "_p1", "_p2", "_p3", "_enabled", "_safe", "_bump",
        "_x", "_xd", "_xd_dot", "_xd_ddot",
    ) + _TERM_SLOTS

    def __init__(self, gains: Gains = Gains()):
        if not isinstance(gains, Gains):
            raise TypeError(f"gains must be a Gains, got {type(gains).__name__}")
        self._gains = gains
        self._precompute()
        self._est = gains.make_velocity_estimator()
        self._est_settings = gains.velocity_settings()
        self._enabled = True
        self._safe = 0.0
        self.reset()

    # ---- configuration ---------------------------------------------------------------------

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
        self._aw = g.anti_windup

    def _project(self) -> None:
        """Clip phi_hat element-wise onto the projection box."""
        self._p0 = min(max(self._p0, self._lo0), self._hi0)
        self._p1 = min(max(self._p1, self._lo1), self._hi1)
        self._p2 = min(max(self._p2, self._lo2), self._hi2)
        self._p3 = min(max(self._p3, self._lo3), self._hi3)

    def reset(self) -> None:
        """phi_hat back to phi_hat(0); estimator and history cleared (next update is a first).

        The enabled/disabled mode is kept. The last output becomes 0 V clamped into the limits
        (the safe voltage while disabled); every term is 0.
        """
        self._p0, self._p1, self._p2, self._p3 = self._gains.phi_hat_0
        self._est.reset()
        self._t = None
        self._bump = False
        self._x = self._xd = self._xd_dot = self._xd_ddot = 0.0
        for name in _TERM_SLOTS:
            setattr(self, name, 0.0)
        self._T_saturated = 0
        self._store_phi_terms()
        self._T_v_in = self._safe if not self._enabled else min(max(0.0, self._vmin), self._vmax)

    def _store_phi_terms(self) -> None:
        self._T_phi_hat_m, self._T_phi_hat_b = self._p0, self._p1
        self._T_phi_hat_k, self._T_phi_hat_dc = self._p2, self._p3

    def set_gains(self, gains: Gains, bumpless: bool = True) -> None:
        """Replace the gains.

        The velocity estimator is re-created only if its settings changed (primed with the last
        sample and velocity estimate, so the next estimate is not a first-call 0). phi_hat is
        kept (projected onto the new bounds; before any update it becomes the new phi_hat(0)).
        After a first update the terms are re-evaluated at the last state with the new gains;
        with ``bumpless`` phi_hat_dc is shifted so that this output equals the last applied
        output (clamped into the new limits) -- exact unless the projection bounds of phi_hat_dc
        stop the shift.
        """
        if not isinstance(gains, Gains):
            raise TypeError(f"gains must be a Gains, got {type(gains).__name__}")
        settings = gains.velocity_settings()
        if settings != self._est_settings:
            est = gains.make_velocity_estimator()
            if self._t is not None:
                est.prime(self._t, self._x, self._T_x_dot_hat)
            self._est = est
            self._est_settings = settings
        self._gains = gains
        self._precompute()
        if self._t is None:
            self._p0, self._p1, self._p2, self._p3 = gains.phi_hat_0
            self._store_phi_terms()
            if self._enabled:
                self._T_v_in = min(max(self._T_v_in, self._vmin), self._vmax)
            return
        self._project()
        target = None
        if bumpless and self._enabled:
            target = min(max(self._T_v_in, self._vmin), self._vmax)
        v = self._compute(self._x, self._xd, self._xd_dot, self._xd_ddot, self._T_x_dot_hat,
                          0.0, target)
        if v is None:
            raise ValueError("set_gains: the new gains overflow at the last state")

    # ---- accessors (the rest: ControllerOutput) ------------------------------------------

    @property
    def phi_hat(self) -> tuple:
        """phi_hat = (m*_hat, b_hat, k_hat, v_dc_hat), eq. (12)."""
        return (self._p0, self._p1, self._p2, self._p3)

    # ---- per sample ------------------------------------------------------------------------

    def update(self, t: float, x: float, x_d: float, x_d_dot: float, x_d_ddot: float) -> float:
        """One sample of the law; returns v_in (V), clamped to [v_min, v_max]. See the class."""
        c = t + x + x_d + x_d_dot + x_d_ddot
        if c - c != 0.0:           # a NaN or inf somewhere (or an overflowing sum)
            _check_finite(t=t, x=x, x_d=x_d, x_d_dot=x_d_dot, x_d_ddot=x_d_ddot)
        t_prev = self._t
        if t_prev is None:
            dt = 0.0               # first call: no step to integrate over
        else:
            dt = t - t_prev
            if not dt > 0.0:
                if dt == 0.0:
                    return self._T_v_in
                raise ValueError(f"t={t!r}: must be >= previous sample time {t_prev!r} "
                                 f"(dt={dt!r} < 0); state unchanged")
        est = self._est
        x_dot_hat = est.update(t, x)
        v = self._compute(x, x_d, x_d_dot, x_d_ddot, x_dot_hat, dt,
                          self._T_v_in if self._bump else None)
        if v is None:
            est.undo()
            raise ValueError(f"update(t={t!r}, x={x!r}, x_d={x_d!r}, x_d_dot={x_d_dot!r}, "
                             f"x_d_ddot={x_d_ddot!r}): numerical overflow; state unchanged")
        self._t = t
        self._bump = False
        self._x, self._xd, self._xd_dot, self._xd_ddot = x, x_d, x_d_dot, x_d_ddot
        return v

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
        if dt > 0.0 and self._adapt and self._enabled:
            # (13), rectangle rule at the end of the step: dphi = -dt K^-1 x_d(t_k) sigma_k
            g = dt * sig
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


def _check_finite(**values) -> None:
    """Raise ValueError naming the first non-finite input (slow path only)."""
    for name, v in values.items():
        if not math.isfinite(v):
            raise ValueError(f"{name}={v!r}: must be finite; state unchanged")


# --------------------------------------------------------------------------------------------
# Stability conditions (32), (34) and the Lyapunov functions (31)/(28), (35), (39)
# --------------------------------------------------------------------------------------------


class Condition(NamedTuple):
    """One inequality ``lhs > rhs``; ``margin = lhs - rhs``."""
    label: str
    lhs: float
    rhs: float
    margin: float
    ok: bool


@dataclass
class StabilityReport:
    """Result of ``check_stability``: ``ok`` iff every condition holds."""
    ok: bool
    conditions: list = field(default_factory=list)

    def failures(self) -> list:
        """The conditions that do not hold."""
        return [c for c in self.conditions if not c.ok]

    def __str__(self) -> str:
        lines = ["stability conditions (32), (34): " + ("all hold" if self.ok else
                 f"{len(self.failures())} FAIL")]
        for c in self.conditions:
            lines.append(f"  [{'ok' if c.ok else 'FAIL'}] {c.label}: {c.lhs:.6g} > {c.rhs:.6g} "
                         f"(margin {c.margin:+.6g})")
        return "\n".join(lines)


def check_stability(gains: Gains, m_hat: float, b_hat: float, k_hat: float) -> StabilityReport:
    """The proof's gain conditions for a plant estimate (m_hat, b_hat, k_hat), m* = m_hat - m_eq:

    * (32a) ``k_p > 2 alpha^2 m* / epsilon^2 - k``, (32b) ``k_v > -b`` (u1 of (31) pos. definite);
    * (34a) ``k_p > -k``, (34b) ``k_v > alpha m* / |epsilon| - b`` (w of (33) pos. definite);
    * ``m* > 0``: u1 (31) is positive definite only then (its [e_p_dot + 2 alpha s]^2 term).
    """
    m_hat = _as_float("m_hat", m_hat)
    b_hat = _as_float("b_hat", b_hat)
    k_hat = _as_float("k_hat", k_hat)
    g = gains
    m_star = m_hat - g.m_eq
    rows = [
        ("(32a) k_p > 2 alpha^2 m*/epsilon^2 - k", g.k_p,
         2.0 * g.alpha ** 2 * m_star / g.epsilon ** 2 - k_hat),
        ("(32b) k_v > -b", g.k_v, 0.0 - b_hat),
        ("(34a) k_p > -k", g.k_p, 0.0 - k_hat),
        ("(34b) k_v > alpha m*/|epsilon| - b", g.k_v, g.alpha * m_star / abs(g.epsilon) - b_hat),
        ("m* = m - m_eq > 0", m_star, 0.0),
    ]
    conditions = [Condition(label, lhs, rhs, lhs - rhs, lhs > rhs) for label, lhs, rhs in rows]
    return StabilityReport(all(c.ok for c in conditions), conditions)


def lyapunov(e_p, e_p_dot, sigma_, phi_hat, phi_true, gains: Gains, m, b, k) -> tuple:
    """(u1, u2, u3) of the proof for a state and a true plant (m, b, k), m* = m - m_eq:

    * u1, eq. (31), evaluated in its equal form (28):
      ``u1 = 1/2 m* e_p_dot^2 + alpha (b + k_v) rho(e_p) + 1/2 (k + k_p) e_p^2
      + alpha m* s(e_p) e_p_dot``;
    * u2, eq. (35): ``1/2 dphi^T K dphi``, ``dphi = phi_hat - phi_true``, ``K = diag(1/K_inv)``;
    * u3, eq. (39): ``1/2 m_eq sigma^2``.
    """
    g = gains
    m_star = m - g.m_eq
    u1 = (0.5 * m_star * e_p_dot ** 2 + g.alpha * (b + g.k_v) * rho(e_p, g.epsilon)
          + 0.5 * (k + g.k_p) * e_p ** 2 + g.alpha * m_star * s(e_p, g.epsilon) * e_p_dot)
    u2 = 0.5 * sum((ph - pt) ** 2 / ki for ph, pt, ki in zip(phi_hat, phi_true, g.K_inv))
    u3 = 0.5 * g.m_eq * sigma_ ** 2
    return (u1, u2, u3)

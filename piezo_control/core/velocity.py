"""Velocity estimators: x_dot_hat from sampled positions (t, x), for e_p_dot of eq. (14).

The stage only measures position and the paper does not say how its "estimated velocities" were
obtained, so these are the choices on offer (``Gains.velocity_estimator``). Every estimator has
one contract, kept by the shared template ``_Estimator.update``: ``update(t, x)`` takes the
sample instant (s) and the measured position (m) and returns the estimate (m/s); the first
update returns 0.0; ``dt == 0`` changes nothing and returns the last estimate; ``dt < 0`` or a
non-finite input or result raises ``ValueError`` with the state unchanged; ``reset()`` forgets
the history, ``undo()`` reverts the last state-changing update (one level), ``prime(t, x, v)``
sets the state as if the last sample had been ``(t, x)`` with estimate ``v``; ``delay_s(fs)``
is the steady delay behind the true velocity of a uniformly accelerating position. Each
estimator supplies only its ``_step``. Pure Python floats: this runs once per sample.
"""

from __future__ import annotations

import math

from piezo_control.core.rules import ParamError, positive, real, sequence

VELOCITY_ESTIMATORS = ("backward_difference", "filtered_difference", "alpha_beta")

_TWO_PI = 2.0 * math.pi


def check_alpha_beta(name: str, value) -> tuple:
    """``(alpha, beta)`` as floats if the tracker is stable (``0 < alpha < 2``,
    ``0 < beta < 4 - 2 alpha``), else ParamError naming ``name`` and the element."""
    a, b = sequence(name, value, 2)
    if not 0.0 < a < 2.0:
        raise ParamError(name, a, "must be in (0, 2) (alpha-beta stability)", 0)
    if not 0.0 < b < 4.0 - 2.0 * a:
        raise ParamError(name, b, f"must be in (0, 4 - 2*{name}[0]) = (0, {4.0 - 2.0 * a!r}) "
                         "(alpha-beta stability)", 1)
    return a, b


class _Estimator:
    """The (t, x, v) history of an estimator, one level of undo, and the ``update`` template.

    A subclass defines ``_step(dt, x) -> (x_state, v)``: the position state to keep (the sample
    itself, or the alpha-beta tracker's ``x_hat``) and the estimate, for a step ``dt > 0``.
    ``prime(t, x, v)`` sets the state as if the last sample had been ``(t, x)`` with estimate
    ``v`` (for the alpha-beta tracker: ``x_hat = x``, ``v_hat = v``)."""

    __slots__ = ("_t", "_x", "_v", "_ot", "_ox", "_ov")

    def reset(self) -> None:
        """Forget all history: the next update is a first update (returns 0)."""
        self._t = None
        self._x = 0.0
        self._v = 0.0
        self._ot = None
        self._ox = 0.0
        self._ov = 0.0

    def prime(self, t: float, x: float, v: float = 0.0) -> None:
        """Set the state as if the last sample had been ``(t, x)`` with estimate ``v``."""
        self._t, self._x, self._v = float(t), float(x), float(v)

    def undo(self) -> None:
        """Revert the last state-changing update (one level)."""
        self._t, self._x, self._v = self._ot, self._ox, self._ov

    def _nonfinite(self, t: float, x: float) -> ValueError:
        return ValueError(f"{type(self).__name__}.update(t={t!r}, x={x!r}): inputs must be "
                          "finite (or the estimate overflowed); state unchanged")

    def update(self, t: float, x: float) -> float:
        """Velocity estimate at ``t`` (m/s); first call and dt rules: see the module docstring."""
        t_prev = self._t
        if t_prev is None:
            if not (math.isfinite(t) and math.isfinite(x)):
                raise self._nonfinite(t, x)
            self._ot, self._ox, self._ov = t_prev, self._x, self._v
            self._t, self._x, self._v = t, x, 0.0
            return 0.0
        dt = t - t_prev
        if not dt > 0.0:
            if dt == 0.0:
                return self._v
            if dt < 0.0:
                raise ValueError(f"t={t!r}: must be >= previous sample time {t_prev!r} "
                                 f"(dt={dt!r} < 0)")
            raise self._nonfinite(t, x)
        x_new, v = self._step(dt, x)
        c = v + x_new + dt
        if c - c != 0.0:            # NaN or inf (non-finite t or x, or overflow)
            raise self._nonfinite(t, x)
        self._ot, self._ox, self._ov = t_prev, self._x, self._v
        self._t, self._x, self._v = t, x_new, v
        return v


class BackwardDifference(_Estimator):
    """Backward difference ``v_k = (x_k - x_{k-1}) / dt_k``.

    Delay: half a sample. ``v_k`` is the mean velocity over ``[t_{k-1}, t_k]``, which for a
    uniformly accelerating position equals the true velocity at ``t_k - dt/2`` exactly; on a
    ramp (constant velocity) it is exact. Noise: a white position noise of std ``s`` gives a
    velocity noise of std ``sqrt(2) s / dt`` (at 2.5 kHz and 2 nm: 7 um/s).
    """

    __slots__ = ()

    def __init__(self) -> None:
        self.reset()

    def _step(self, dt: float, x: float) -> tuple:
        return x, (x - self._x) / dt

    def delay_s(self, fs: float) -> float:
        """Steady delay behind the true velocity at sample rate ``fs``: ``1 / (2 fs)``."""
        return 0.5 / fs


class FilteredDifference(_Estimator):
    """Backward difference through a first-order low-pass of cut-off ``cutoff_hz``.

    ``u_k = (x_k - x_{k-1}) / dt_k`` (mean velocity over the step) drives the low-pass
    ``tau dv/dt = u - v`` (``tau = 1/(2 pi f_c)``), discretised exactly for the actual step with
    ``u`` constant over it (zero-order hold, which is exact for a position linear between
    samples): ``v_k = a v_{k-1} + (1 - a) u_k``, ``a = exp(-dt_k 2 pi f_c)``. The filter starts
    from the first update's estimate 0, so on a ramp of slope c it rises as
    ``c (1 - a^n)`` after n differences, and it is exact in steady state (zero lag on a ramp).

    Delay: for a uniformly accelerating position at sample period ``T = 1/fs`` the steady delay
    is exactly ``T/2 + T a / (1 - a)`` (``a = exp(-T 2 pi f_c)``), which equals
    ``1/(2 pi f_c) + (2 pi f_c) T^2 / 12 + ...``: the half-sample delay of the difference is
    absorbed by the hold-equivalent filter, so the total is about ``1/(2 pi f_c)``, not
    ``T/2 + 1/(2 pi f_c)``. At 2.5 kHz and 500 Hz: 0.359 ms (0.9 sample).
    """

    __slots__ = ("cutoff_hz", "_w", "_dt_a", "_a")

    def __init__(self, cutoff_hz: float = 500.0) -> None:
        cutoff_hz = positive("cutoff_hz", real("cutoff_hz", cutoff_hz))
        self.cutoff_hz = cutoff_hz
        self._w = _TWO_PI * cutoff_hz
        self._dt_a = None          # cache of a = exp(-dt w) for the last dt (dt is ~constant)
        self._a = 0.0
        self.reset()

    def _step(self, dt: float, x: float) -> tuple:
        if dt != self._dt_a:       # exp only when the step changes
            self._a = math.exp(-dt * self._w)
            self._dt_a = dt
        a = self._a
        return x, a * self._v + (1.0 - a) * ((x - self._x) / dt)

    def delay_s(self, fs: float) -> float:
        """Steady delay at sample rate ``fs``: ``T/2 + T a/(1-a)``, ``a = exp(-2 pi f_c T)``."""
        T = 1.0 / fs
        a = math.exp(-T * self._w)
        return 0.5 * T + T * a / (1.0 - a)


class AlphaBeta(_Estimator):
    """Alpha-beta tracker with gains ``(alpha, beta)``.

    Per sample (``dt`` the actual step): predict ``x_p = x_hat + dt v_hat``, residual
    ``r = x - x_p``, correct ``x_hat = x_p + alpha r``, ``v_hat = v_hat + (beta/dt) r``. The first
    update sets ``x_hat = x``, ``v_hat = 0``. Stable for ``0 < alpha < 2`` and
    ``0 < beta < 4 - 2 alpha``.

    Delay: it is a type-2 tracker, so after convergence the velocity of a ramp (constant velocity)
    is estimated with zero lag and zero error. On a uniformly accelerating position (acceleration
    A, period T) the steady residual is ``A T^2 / beta`` and the velocity estimate lags by
    ``A T (alpha - beta/2) / beta``, i.e. a delay of ``T (alpha - beta/2) / beta`` (default
    (0.5, 0.1): 4.5 samples = 1.8 ms at 2.5 kHz). The price of that lag is a much lower noise gain:
    a white position noise of std ``s`` gives a steady velocity noise of std
    ``(s/T) sqrt(2 beta^2 / (alpha (4 - 2 alpha - beta)))`` (default: 0.117 s/T, against
    1.41 s/T for the backward difference).
    """

    __slots__ = ("alpha", "beta")   # (t, x_hat, v_hat) history: _Estimator

    def __init__(self, alpha: float = 0.5, beta: float = 0.1) -> None:
        alpha, beta = check_alpha_beta("alpha_beta", (alpha, beta))
        self.alpha = alpha
        self.beta = beta
        self.reset()

    def _step(self, dt: float, x: float) -> tuple:
        x_p = self._x + dt * self._v
        r = x - x_p
        return x_p + self.alpha * r, self._v + (self.beta / dt) * r

    def delay_s(self, fs: float) -> float:
        """Steady delay for constant acceleration at ``fs``: ``(alpha - beta/2) / (beta fs)``.

        (Zero for constant velocity.)
        """
        return (self.alpha - 0.5 * self.beta) / (self.beta * fs)


def estimator_settings(kind: str, cutoff_hz: float, alpha_beta) -> tuple:
    """The settings that define an estimator of ``kind`` (a change of them means a new one)."""
    if kind == "filtered_difference":
        return (kind, cutoff_hz)
    if kind == "alpha_beta":
        return (kind, tuple(alpha_beta))
    return (kind,)


def make_velocity_estimator(name: str, *, cutoff_hz: float = 500.0,
                            alpha_beta: tuple = (0.5, 0.1)):
    """The estimator called ``name`` (one of ``VELOCITY_ESTIMATORS``) with its settings."""
    if name == "backward_difference":
        return BackwardDifference()
    if name == "filtered_difference":
        return FilteredDifference(cutoff_hz)
    if name == "alpha_beta":
        a, b = alpha_beta
        return AlphaBeta(a, b)
    raise ParamError("velocity_estimator", name, f"must be one of {VELOCITY_ESTIMATORS}")


class VelocitySettings:
    """The velocity-estimator part of a controller's settings (the law's ``Gains`` and the
    PID's ``PidGains``): fields ``velocity_estimator``, ``velocity_cutoff_hz``, ``alpha_beta``."""

    __slots__ = ()

    def velocity_settings(self) -> tuple:
        """The settings that define the velocity estimator (a change means a new estimator)."""
        return estimator_settings(self.velocity_estimator, self.velocity_cutoff_hz,
                                  self.alpha_beta)

    def make_velocity_estimator(self):
        """A fresh velocity estimator as configured."""
        return make_velocity_estimator(self.velocity_estimator,
                                       cutoff_hz=self.velocity_cutoff_hz,
                                       alpha_beta=self.alpha_beta)

"""The controller base: what the paper's law and the PID baseline share, one sample's template.

:class:`Controller` runs a sample the same way for every controller: ``update(t, x, x_d,
x_d_dot, x_d_ddot)`` refuses non-finite inputs and a time going back, returns the last output
for a repeated instant, feeds ``(t, x)`` to the velocity estimator and hands the state to the
subclass's ``_compute``, which commits its integrating state and terms and returns the output,
or returns None (committing nothing) on a numerical overflow, in which case the estimator is
undone and ``ValueError`` leaves the state unchanged. The base also owns the disable switch
with its safe voltage and bumpless re-enable, the replacement of the gains, ``reset`` and the
accessors of the last sample (``terms()`` over the subclass's ``TERM_NAMES``). A subclass
supplies ``GAINS`` (its gains class), ``TERM_NAMES``, ``_precompute``, ``_reset_state``,
``_state_terms``, ``_fit_state`` and ``_compute``. No ROS; Python floats only per sample.
"""

from __future__ import annotations

import math
import numbers


def _check_finite(**values) -> None:
    """Raise ValueError naming the first non-finite input (slow path only)."""
    for name, v in values.items():
        if not math.isfinite(v):
            raise ValueError(f"{name}={v!r}: must be finite; state unchanged")


class Controller:
    """Base of ``RobustAdaptiveController`` and ``Pid``; see the module docstring.

    Subclasses hold the slots of their constants, their integrating state and one
    ``_T_<name>`` per entry of ``TERM_NAMES`` (``_TERM_SLOTS``).
    """

    __slots__ = ("_gains", "_est", "_est_settings", "_vmin", "_vmax",
                 "_t", "_enabled", "_safe", "_bump", "_x", "_xd", "_xd_dot", "_xd_ddot")
    GAINS: type = type(None)
    TERM_NAMES: tuple = ()
    _TERM_SLOTS: tuple = ()

    def __init__(self, gains=None):
        if gains is None:
            gains = self.GAINS()
        self._check_gains(gains)
        self._gains = gains
        self._precompute()
        self._est = gains.make_velocity_estimator()
        self._est_settings = gains.velocity_settings()
        self._enabled = True
        self._safe = 0.0
        self.reset()

    def _check_gains(self, gains) -> None:
        if not isinstance(gains, self.GAINS):
            raise TypeError(f"gains must be a {self.GAINS.__name__}, got {type(gains).__name__}")

    # ---- hooks of the subclass -------------------------------------------------------------

    def _precompute(self) -> None:
        """Per-gain constants of the hot path, ``_vmin`` and ``_vmax`` among them."""
        raise NotImplementedError

    def _reset_state(self) -> None:
        """The integrating state back to its initial value."""
        raise NotImplementedError

    def _state_terms(self) -> None:
        """Copy the integrating state into its terms (before any update)."""
        raise NotImplementedError

    def _fit_state(self, fresh: bool) -> None:
        """Fit the integrating state to new gains (``fresh``: no update yet)."""
        raise NotImplementedError

    def _compute(self, x, x_d, x_d_dot, x_d_ddot, x_dot_hat, dt, target):
        """The controller at one state: commit and return the output, or None on overflow.

        ``dt > 0`` integrates; ``target`` (not None) shifts the integrating state so that the
        unclamped output equals it (bumpless transfer)."""
        raise NotImplementedError

    # ---- state -----------------------------------------------------------------------------

    def reset(self) -> None:
        """Integrating state to its initial value, estimator and history cleared (the next
        update is a first update). The enabled/disabled mode is kept; the last output becomes
        0 V clamped into the limits (the safe voltage while disabled); every term is 0."""
        self._reset_state()
        self._est.reset()
        self._t = None
        self._bump = False
        self._x = self._xd = self._xd_dot = self._xd_ddot = 0.0
        for name in self._TERM_SLOTS:
            setattr(self, name, 0.0)
        self._T_saturated = 0
        self._state_terms()
        self._T_v_in = self._safe if not self._enabled else min(max(0.0, self._vmin), self._vmax)

    def set_gains(self, gains, bumpless: bool = True) -> None:
        """Replace the gains.

        The velocity estimator is re-created only if its settings changed (primed with the last
        sample and velocity estimate, so the next estimate is not a first-call 0). The
        integrating state is fitted to the new gains (``_fit_state``). After a first update the
        terms are re-evaluated at the last state with the new gains; with ``bumpless`` the
        integrating state is shifted so that this output equals the last applied output
        (clamped into the new limits) -- exact unless its bounds stop the shift. An overflow at
        the last state raises ``ValueError``.
        """
        self._check_gains(gains)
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
            self._fit_state(True)
            self._state_terms()
            if self._enabled:
                self._T_v_in = min(max(self._T_v_in, self._vmin), self._vmax)
            return
        self._fit_state(False)
        target = None
        if bumpless and self._enabled:
            target = min(max(self._T_v_in, self._vmin), self._vmax)
        v = self._compute(self._x, self._xd, self._xd_dot, self._xd_ddot, self._T_x_dot_hat,
                          0.0, target)
        if v is None:
            raise ValueError("set_gains: the new gains overflow at the last state")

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

    # ---- accessors -------------------------------------------------------------------------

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

    def course_rate(self, x_d_dot: float, x_d_ddot: float) -> float:
        """The rate (V/s) at which the output would move to follow the reference's motion on
        the controller's own model (none here: 0; the law's, its nominal stage)."""
        return 0.0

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

    # ---- per sample ------------------------------------------------------------------------

    def update(self, t: float, x: float, x_d: float, x_d_dot: float, x_d_ddot: float) -> float:
        """One sample: the output v_in (V), clamped to [v_min, v_max] (see the module docstring).

        First call: velocity estimate 0 and no integration. ``dt == 0``: the last output,
        nothing updated. ``dt < 0``, a non-finite input or an overflow: ``ValueError``, state
        unchanged. The output is never NaN.
        """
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
        self._x = x                # one assignment each: no tuple built per sample
        self._xd = x_d
        self._xd_dot = x_d_dot
        self._xd_ddot = x_d_ddot
        return v

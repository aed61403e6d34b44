"""A PID baseline with the semantics of ros-controls/control_toolbox, for the benchmarks.

The paper's law is compared with what a ROS user would otherwise use: a PID as
``control_toolbox::Pid`` defines it (error ``x_d - x``, integral clamp, back-calculation or
conditional anti-windup, optional velocity/acceleration feed-forward). ``Pid`` is a
``controller.Controller`` like ``RobustAdaptiveController``, with the same interface and the
same per-sample rules, so the in-process loop and the controller node run either and a bag of
either is analysed the same way; ``PidGains`` holds and validates its settings and
``pid_params()`` declares them as controller-node parameters. The equations are in the ``Pid``
docstring. No ROS import; per-sample code uses Python floats only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from piezo_control.core.controller import Controller
from piezo_control.core.rules import (NONNEGATIVE, POSITIVE, ParamError, check_bounds, one_of,
                                      real)
from piezo_control.core.velocity import VELOCITY_ESTIMATORS, VelocitySettings, check_alpha_beta

ANTI_WINDUP = ("back_calculation", "conditional", "none")


_FLOATS = ("p", "i", "d", "v_min", "v_max", "tracking_time_constant", "i_clamp_min",
           "i_clamp_max", "ff_velocity", "ff_acceleration", "velocity_cutoff_hz")
#: the single-value bound of each setting, written once: ``PidGains`` checks it and
#: ``pid_params()`` declares it
PID_BOUNDS = {"p": NONNEGATIVE, "i": NONNEGATIVE, "d": NONNEGATIVE,
              "tracking_time_constant": NONNEGATIVE, "velocity_cutoff_hz": POSITIVE}


@dataclass(frozen=True)
class PidGains(VelocitySettings):
    """PID settings (control_toolbox semantics). Validation raises ``ParamError``:

    * every number finite; the bounds of ``PID_BOUNDS`` (``p, i, d, tracking_time_constant
      >= 0``, ``velocity_cutoff_hz > 0``);
    * ``v_min < v_max``; ``i_clamp_min <= i_clamp_max``;
    * ``anti_windup`` in ``ANTI_WINDUP``; ``velocity_estimator`` in ``VELOCITY_ESTIMATORS``;
      ``alpha_beta`` stable for the tracker (``velocity.check_alpha_beta``).

    The defaults are a safe, untuned starting point (tuned values: ``config/tuned_pid.yaml``).
    """

    p: float = 0.0                 # V/m    (proportional, on error = x_d - x)
    i: float = 1.0e8               # V/(m s) (integral)
    d: float = 0.0                 # V s/m  (derivative, on x_d_dot - x_dot_hat)
    v_min: float = -20.0           # V, output clamp (amplifier range)
    v_max: float = 120.0
    anti_windup: str = "conditional"
    tracking_time_constant: float = 0.0   # s, back_calculation only; 0 = sqrt(d/i) or p/i
    i_clamp_min: float = -20.0     # V, bounds of the integral term itself
    i_clamp_max: float = 120.0
    ff_velocity: float = 0.0       # V s/m,   feed-forward of x_d_dot (off)
    ff_acceleration: float = 0.0   # V s^2/m, feed-forward of x_d_ddot (off)
    velocity_estimator: str = "filtered_difference"
    velocity_cutoff_hz: float = 500.0
    alpha_beta: tuple = (0.5, 0.1)

    def __post_init__(self):
        put = object.__setattr__
        for name in _FLOATS:
            put(self, name, real(name, getattr(self, name)))
        put(self, "alpha_beta", check_alpha_beta("alpha_beta", self.alpha_beta))
        for name, bound in PID_BOUNDS.items():
            check_bounds(name, getattr(self, name), **bound)
        if not self.v_min < self.v_max:
            raise ParamError("v_min", self.v_min, f"must be < v_max = {self.v_max!r}")
        if not self.i_clamp_min <= self.i_clamp_max:
            raise ParamError("i_clamp_min", self.i_clamp_min,
                             f"must be <= i_clamp_max = {self.i_clamp_max!r}")
        one_of("anti_windup", self.anti_windup, ANTI_WINDUP)
        one_of("velocity_estimator", self.velocity_estimator, VELOCITY_ESTIMATORS)

    def effective_tracking_time_constant(self) -> float:
        """The back-calculation time constant used (s); ``inf`` when there is no integrator."""
        if self.i == 0.0:
            return math.inf
        if self.tracking_time_constant > 0.0:
            return self.tracking_time_constant
        if self.d > 0.0:
            return math.sqrt(self.d / self.i)          # control_toolbox's default
        if self.p > 0.0:
            return self.p / self.i
        return math.inf



PID_GAIN_FIELDS = tuple(f.name for f in fields(PidGains))

# ROS parameter names of the controller node (prefix ``pid_``; the output limits are the node's
# shared ``v_min``/``v_max``). See ``pid_params()`` and ``pid_gains_from``.
PID_PARAM_NAMES = {f"pid_{n}": n for n in PID_GAIN_FIELDS if n not in ("v_min", "v_max")}


def pid_gains_from(values) -> PidGains:
    """``PidGains`` from a mapping of controller-node parameters (``pid_*`` plus ``v_min``,
    ``v_max``); missing names take the ``PidGains`` defaults. A bad value raises
    ``ParamError`` named by its *parameter* (``pid_i_clamp_min=...``), not the field."""
    kw = {field: values[name] for name, field in PID_PARAM_NAMES.items() if name in values}
    for name in ("v_min", "v_max"):
        if name in values:
            kw[name] = values[name]
    try:
        return PidGains(**kw)
    except ParamError as exc:
        name = exc.name if exc.name in ("v_min", "v_max") else f"pid_{exc.name}"
        raise ParamError(name, exc.value, exc.rule, exc.index) from None


def pid_params() -> list:
    """The controller-node parameter declarations of the PID (``piezo_control.core.params.Param``),
    for the lead to append to the CONTROLLER schema (with ``controller_type``)."""
    from piezo_control.core.params import Param   # plain Python; imported lazily (not hot path)
    g = PidGains()
    b = PID_BOUNDS
    return [
        Param("pid_p", g.p, "PID proportional gain on error = x_d - x", "V/m", **b["p"]),
        Param("pid_i", g.i, "PID integral gain (i_term += dt * pid_i * error)", "V/(m s)",
              **b["i"]),
        Param("pid_d", g.d, "PID derivative gain on x_d_dot - x_dot_hat", "V s/m", **b["d"]),
        Param("pid_anti_windup", g.anti_windup, "PID anti-windup strategy",
              choices=ANTI_WINDUP),
        Param("pid_tracking_time_constant", g.tracking_time_constant, "back_calculation "
              "tracking time constant; 0 = sqrt(pid_d/pid_i) (pid_p/pid_i if pid_d = 0)", "s",
              **b["tracking_time_constant"]),
        Param("pid_i_clamp_min", g.i_clamp_min, "lower bound of the integral term "
              "(<= pid_i_clamp_max)", "V"),
        Param("pid_i_clamp_max", g.i_clamp_max, "upper bound of the integral term", "V"),
        Param("pid_ff_velocity", g.ff_velocity, "feed-forward gain of x_d_dot (0 = off)",
              "V s/m"),
        Param("pid_ff_acceleration", g.ff_acceleration, "feed-forward gain of x_d_ddot "
              "(0 = off)", "V s^2/m"),
        Param("pid_velocity_estimator", g.velocity_estimator, "velocity estimator of the "
              "derivative term", choices=VELOCITY_ESTIMATORS),
        Param("pid_velocity_cutoff_hz", g.velocity_cutoff_hz, "cut-off of "
              "'filtered_difference' for the derivative", "Hz", **b["velocity_cutoff_hz"]),
        Param("pid_alpha_beta", g.alpha_beta, "(alpha, beta) of the 'alpha_beta' estimator",
              length=2, **NONNEGATIVE),
    ]


# every term of an update: (name, meaning, unit); e_p, e_p_dot in the law's convention
TERM_DOCS = (
    ("e_p", "position error x - x_d (the PID's own error is -e_p)", "m"),
    ("e_p_dot", "velocity error x_dot_hat - x_d_dot", "m/s"),
    ("x_dot_hat", "estimated velocity (pid_velocity_estimator)", "m/s"),
    ("v_p", "proportional term pid_p (x_d - x)", "V"),
    ("v_i", "integral term (after anti-windup and clamp)", "V"),
    ("v_d", "derivative term pid_d (x_d_dot - x_dot_hat)", "V"),
    ("v_ff", "velocity + acceleration feed-forward", "V"),
    ("v_in_unsat", "the PID's output before the limits", "V"),
    ("v_in", "published voltage (clamped, or the safe voltage)", "V"),
    ("saturated", "-1 at v_min, +1 at v_max, 0 inside", "1"),
)
TERM_NAMES = tuple(name for name, _, _ in TERM_DOCS)
_TERM_SLOTS = tuple("_T_" + n for n in TERM_NAMES)


class Pid(Controller):
    """The control_toolbox-style PID, with ``RobustAdaptiveController``'s interface.

    Per sample k (``dt_k = t_k - t_{k-1}``), with the control_toolbox sign convention
    ``error = x_d - x`` (so all gains are >= 0 for this stage)::

        x_dot_hat = estimator(t, x)                          (velocity.py, default filtered)
        error     = x_d - x,   error_dot = x_d_dot - x_dot_hat
        i_term_k  = clamp(i_term_{k-1} + dt_k * i * error_k, i_clamp_min, i_clamp_max)
        v_unsat   = p * error + i_term_k + d * error_dot + ff_velocity * x_d_dot
                    + ff_acceleration * x_d_ddot
        v_in      = clamp(v_unsat, v_min, v_max)

    * The integral is the rectangle rule with the error at the end of the step (the law's
      adaptation uses the same rule), so the command of sample k already holds sample k's error.
    * The derivative acts on ``x_d_dot - x_dot_hat``: the setpoint's own derivative (known
      exactly from the trajectory) minus a *filtered* velocity estimate, never a difference of
      the raw error -- no derivative kick on setpoint steps and no amplified sensor noise.
    * Anti-windup (``anti_windup``):
      ``"back_calculation"``: after clamping, ``i_term += dt_k (v_in - v_unsat) / T_t`` with
      ``T_t = tracking_time_constant`` (control_toolbox's rule; it takes effect from the next
      sample), with ``dt_k / T_t`` capped at 1 so that one sample never removes more than the
      whole excess (a discrete-time safeguard for ``T_t`` shorter than a sample).
      ``tracking_time_constant = 0`` picks control_toolbox's default ``sqrt(d/i)`` (``p/i`` if
      ``d = 0``).
      ``"conditional"``: the step's integration is skipped when the output computed with it is
      beyond a limit and the increment has the sign of that saturation (it would deepen it); an
      increment leading back inside is kept. (control_toolbox writes the condition as
      ``error * command <= 0``, which assumes limits symmetric about 0; the amplifier's -20..120 V
      is not, so the direction is taken from the limit that is hit.)
      ``"none"``: only the clamps.
    * Feed-forward of the desired velocity/acceleration is available and off (0) by default.

    Same dt semantics as the law: first call -- velocity estimate 0, no integration; ``dt == 0``
    returns the last output and changes nothing; ``dt < 0`` or a non-finite input raises
    ``ValueError`` with the state unchanged. The output is never NaN.

    Without feed-forward of position, the voltage that holds the stage against its stiffness can
    only come from the integrator, which is why ``i`` is essential here.

    Terms (``terms()``, names in ``TERM_NAMES``): ``e_p = x - x_d`` and
    ``e_p_dot = x_dot_hat - x_d_dot`` in the *law's* convention (so plots of both controllers
    compare directly; the PID's own error is ``-e_p``), ``x_dot_hat``, the parts ``v_p, v_i``
    (= the integral term), ``v_d, v_ff`` (velocity + acceleration feed-forward), ``v_in_unsat``,
    ``v_in`` and ``saturated`` (-1/0/+1).
    """

    GAINS = PidGains
    TERM_NAMES = TERM_NAMES
    _TERM_SLOTS = _TERM_SLOTS

    __slots__ = ("_p", "_i", "_d", "_ffv", "_ffa", "_imin", "_imax", "_aw", "_inv_tt",
                 "_iterm") + _TERM_SLOTS

    # ---- the hooks of Controller -------------------------------------------------------------

    def _precompute(self) -> None:
        g = self._gains
        self._p, self._i, self._d = g.p, g.i, g.d
        self._ffv, self._ffa = g.ff_velocity, g.ff_acceleration
        self._vmin, self._vmax = g.v_min, g.v_max
        self._imin, self._imax = g.i_clamp_min, g.i_clamp_max
        self._aw = ANTI_WINDUP.index(g.anti_windup)    # 0 back-calc, 1 conditional, 2 none
        tt = g.effective_tracking_time_constant()
        # 1/T_t; an underflowed T_t (tiny d/i) acts as "remove the whole excess" (see below)
        self._inv_tt = 0.0 if math.isinf(tt) else (1.0 / tt if tt > 0.0 else math.inf)

    def _reset_state(self) -> None:
        """Integral term 0 (clamped into its bounds)."""
        self._iterm = min(max(0.0, self._imin), self._imax)

    def _state_terms(self) -> None:
        self._T_v_i = self._iterm

    def _fit_state(self, fresh: bool) -> None:
        """New gains: the integral term is kept, clamped into the new bounds."""
        self._iterm = min(max(self._iterm, self._imin), self._imax)

    @property
    def i_term(self) -> float:
        """The integral term (V)."""
        return self._iterm

    # ---- per sample (the template: Controller.update) ----------------------------------------

    def _compute(self, x, x_d, x_d_dot, x_d_ddot, x_dot_hat, dt, target):
        """The PID at one state; commits the integral term and the terms and returns v_in, or
        None (nothing committed) on overflow. ``dt > 0`` integrates; ``target`` shifts the
        integral term so that v_in_unsat == target (bumpless)."""
        err = x_d - x
        err_dot = x_d_dot - x_dot_hat
        v_p = self._p * err
        v_d = self._d * err_dot
        v_ff = self._ffv * x_d_dot + self._ffa * x_d_ddot
        rest = v_p + v_d + v_ff
        vmin, vmax = self._vmin, self._vmax
        imin, imax = self._imin, self._imax
        it = self._iterm
        if dt > 0.0 and self._enabled:
            inc = dt * self._i * err
            new = min(max(it + inc, imin), imax)
            if self._aw == 1:                         # conditional integration
                v_try = rest + new
                if not ((v_try > vmax and new > it) or (v_try < vmin and new < it)):
                    it = new
            else:
                it = new
        if target is not None:
            it = min(max(target - rest, imin), imax)
        v_unsat = rest + it
        if v_unsat - v_unsat != 0.0:
            return None
        if not self._enabled:
            v, satd = self._safe, 0
        elif v_unsat > vmax:
            v, satd = vmax, 1
        elif v_unsat < vmin:
            v, satd = vmin, -1
        else:
            v, satd = v_unsat, 0
        self._T_v_i = it                              # the integral term in this output
        if satd and self._aw == 0 and dt > 0.0:       # back-calculation, for the next sample
            # dt/T_t capped at 1: one sample never removes more than the whole excess
            it = min(max(it + min(dt * self._inv_tt, 1.0) * (v - v_unsat), imin), imax)
        self._iterm = it
        self._T_e_p, self._T_e_p_dot, self._T_x_dot_hat = -err, -err_dot, x_dot_hat
        self._T_v_p, self._T_v_d, self._T_v_ff = v_p, v_d, v_ff
        self._T_v_in_unsat, self._T_v_in, self._T_saturated = v_unsat, v, satd
        return v

"""One control sample and its safety rules, the same on every path: no ROS, no clock of its own.

:class:`ControlCycle` holds the controller (the paper's law or the PID, ``make_controller``),
the reference in force (:class:`~piezo_control.core.joint_trajectory.Reference`, joint_
trajectory_controller's rules) and the rules around them; the controller node (topics, in
lockstep or real time) and the real-time loop (:mod:`piezo_control.realtime.loop`) both call it,
so a sample is computed by one function whichever way it came:

* :meth:`ControlCycle.compute` -- one good sample ``(t_ns, x)``: the reference at ``t_ns``
  (before any trajectory: the safe voltage), held at its last position with zero velocity and
  acceleration when the setpoints stopped in the middle of a motion for ``setpoint_timeout``
  (real time), then the controller's ``update``; a sample the controller refuses (overflow)
  holds its last output. The controller's time is ``t_ns - origin_ns`` in seconds, so a wall
  clock's 1.7e9 s epoch costs no precision in its ``dt``.
* :meth:`ControlCycle.arrived` / :meth:`ControlCycle.watch` -- the sensor-gap rules, on the
  caller's gap clock: no good sample for ``sensor_timeout`` holds the output with the law
  disabled at it (adaptation and integration frozen); for ``safe_timeout`` the output ramps to
  ``safe_voltage`` at ``safe_ramp_rate`` (the safe state); the first good sample after either is
  computed frozen and the law continues after it, bumplessly. These are the rules of a caller
  that watched (ticked) and saw no sample; a sample that comes after the caller itself was
  stalled is fresh, and the law computes it by its late-tick rules (``Gains.late_tick_rules``:
  samples missed, whoever missed them), unless the stall outlasted ``safe_timeout``.
* :meth:`ControlCycle.fault` -- a stage driver's error: the safe state at once.

Logging goes through the ``log(level, text)`` the caller gives (the node's logger; the
real-time loop's queue, drained off its thread), at transitions only. Per sample: Python
floats and ints, no allocation but the controller's.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

from piezo_control.core.joint_trajectory import AT_GOAL, MOVING, NONE, Reference, Refused
from piezo_control.core.params import ParamError
from piezo_control.core.schemas import controller_gains_from, gain_names, make_controller
from piezo_control.core.timebase import seconds, to_ns

LAW_ERROR_LOG_NS = 1_000_000_000     # the law's refusals: one log line a second at most
HOLD_LOG_NS = 1_000_000_000          # short gaps (holds): one log line a second at most


def _no_log(level: str, text: str) -> None:
    return None


def slew(v: float, target: float, rate: float, dt_ns: int) -> float:
    """``v`` moved towards ``target`` at ``rate`` (V/s) for ``dt_ns``, never past it: the
    ramp to the safe voltage, wherever a loop needs one."""
    step = rate * dt_ns * 1e-9
    return min(v + step, target) if v < target else max(v - step, target)


def check_gains_transfer(ctrl, old: dict, values: dict) -> None:
    """New gains must go through the bumpless transfer at the controller's last sample
    (``set_gains`` re-evaluates it there); gains that overflow it are refused, so the
    parameters never say what the controller does not run. Tried on a copy."""
    gains = controller_gains_from(values)
    if ctrl is None or gains == ctrl.gains:
        return
    try:
        copy.copy(ctrl).set_gains(gains, bumpless=True)
    except (ValueError, ArithmeticError) as exc:
        changed = [n for n in gain_names(values) if values[n] != old.get(n)] or ["(gains)"]
        raise ParamError(changed[0], values.get(changed[0]),
                         f"the law cannot take it at its last sample ({exc})") from None


@dataclass(frozen=True)
class CycleStatus:
    """What a report needs of a :class:`ControlCycle`, copied at one instant (it crosses a
    thread or a process: the real-time loop's)."""

    samples: int
    saturated: int
    enabled: bool
    user_enabled: bool
    safe_state: bool
    safe_entries: int
    hold: bool
    hold_episodes: int
    update_errors: int
    stale_samples: int
    no_setpoint: int
    setpoint_stale: bool
    has_samples: bool
    trajectories: int
    reference_empty: bool
    status: str
    integrator: tuple          # the law's phi_hat, or the PID's (i_term,)


class ControlCycle:
    """The per-sample computation of the controller (see the module docstring).

    ``values``: a validated set of the controller node's parameters (``schemas.CONTROLLER``).
    ``origin_ns``: the instant the controller's time counts from (None: the first sample's).
    """

    def __init__(self, values: dict, origin_ns: int | None = 0, log=_no_log, joint: str = ""):
        self.joint = joint           # its name in messages (a controller of several joints)
        self.ctrl = make_controller(values)
        self.ref = Reference()
        self.log = log
        self.origin_ns = origin_ns
        self._user_enabled = True
        self.configure(values)
        # the last sample
        self.last_t_ns = None        # stamp of the last sample computed
        self.last_x = None           # the last measured position (a first trajectory's start)
        self.x_d = self.x_d_dot = self.x_d_ddot = 0.0
        self.status = NONE           # of the last sample's reference
        self.setpoint_stale = False
        # gaps, on the caller's gap clock
        self.last_good_ns = None     # gap-clock instant of the last good sample
        self.hold = False            # gap > sensor_timeout: output held, frozen
        self.safe_state = False      # gap > safe_timeout (or a driver fault): ramping
        self._thaw = False           # the first sample after a gap: computed frozen
        self._ramp_v = 0.0
        self._ramp_t = 0
        self._law_log_ns = self._hold_log_ns = None
        self._outside_ns = None      # gap clock: since when the position is beyond the limits
        self.travel_fault = False    # latched until reset: a position beyond the limits
        # counters
        self.samples = self.update_errors = self.stale_samples = self.saturated = 0
        self.no_setpoint = self.safe_entries = self.hold_episodes = 0

    # -- configuration ------------------------------------------------------------------------
    def configure(self, values: dict) -> None:
        """The rules' parameters (at start, and after a validated parameter change)."""
        self.safe_voltage = float(values["safe_voltage"])
        self.safe_ramp_rate = float(values["safe_ramp_rate"])
        self.sensor_timeout_ns = to_ns(values["sensor_timeout"])
        self.safe_timeout_ns = max(to_ns(values["safe_timeout"]), self.sensor_timeout_ns)
        self.setpoint_timeout_ns = to_ns(values["setpoint_timeout"])
        self.v_min, self.v_max = values["v_min"], values["v_max"]
        self.position_min, self.position_max = values["position_min"], values["position_max"]
        self.position_limit_timeout_ns = to_ns(values["position_limit_timeout"])

    def set_gains(self, values: dict) -> None:
        """New gains, bumpless at the last sample (validated by the caller, e.g. on a copy)."""
        self.ctrl.set_gains(controller_gains_from(values), bumpless=True)

    def start_from_safe_voltage(self) -> None:
        """bumpless_start: as if leaving the safe state, the first output is the safe voltage
        (which a plant whose commands stopped has ramped to) and the controller continues from
        there."""
        self.ctrl.set_enabled(False, self.safe_voltage)
        self.ctrl.set_enabled(True)

    def set_enabled(self, enabled: bool) -> str:
        """The user's switch (``~/enable``); returns what it did, in one line."""
        self._user_enabled = bool(enabled)
        if self._user_enabled:
            if not self.hold:
                self.ctrl.set_enabled(True)
            return "enabled (bumpless)" + ("; still holding until positions return"
                                          if self.hold else "")
        self.ctrl.set_enabled(False, self.safe_voltage)
        return f"disabled: publishing {self.safe_voltage:g} V"

    @property
    def user_enabled(self) -> bool:
        return self._user_enabled

    def reset(self) -> str:
        self.ctrl.reset()
        text = "phi_hat back to phi_hat_0; velocity estimator and history cleared"
        if self.travel_fault:
            self.travel_fault = False
            self._outside_ns = None
            text += "; travel-limit fault cleared (the safe state is left at the next sample)"
        return text

    def apply(self, values: dict, changed: dict, gains_changed: bool, start_pending: bool) -> None:
        """A validated parameter change: the rules' values, the gains (bumpless), the safe
        voltage while disabled, a bumpless start not yet made from the new safe voltage."""
        self.configure(values)
        if gains_changed:
            self.set_gains(values)
        if ("safe_voltage" in changed or gains_changed) and not self.ctrl.enabled:
            self.ctrl.set_enabled(False, values["safe_voltage"])
        elif ("safe_voltage" in changed and start_pending and self.samples == 0
              and self.ctrl.enabled):
            self.start_from_safe_voltage()

    def check_gains(self, old: dict, values: dict) -> None:
        """:func:`check_gains_transfer` at this cycle's last sample (``ParamError``)."""
        check_gains_transfer(self.ctrl, old, values)

    def snapshot(self) -> CycleStatus:
        ctrl = self.ctrl
        ph = getattr(ctrl, "phi_hat", None)
        return CycleStatus(
            self.samples, self.saturated, ctrl.enabled, self._user_enabled, self.safe_state,
            self.safe_entries, self.hold, self.hold_episodes, self.update_errors,
            self.stale_samples, self.no_setpoint, self.setpoint_stale,
            self.last_good_ns is not None, self.ref.accepted, self.ref.empty, self.status,
            tuple(ph) if ph is not None else (ctrl.i_term,))

    def accept(self, traj) -> None:
        """A trajectory, spliced in at the last sample (``Refused`` leaves the reference); one
        with a point beyond the travel limits is refused whole."""
        self.check_limits(traj)
        now = 0 if self.last_t_ns is None else self.last_t_ns
        current = None if self.last_x is None else (self.last_x, 0.0, 0.0)
        self.ref.accept(traj, now, current)

    def check_limits(self, traj) -> None:
        """``Refused`` naming the first point of ``traj`` beyond ``[position_min,
        position_max]``, its joint, its value and the limit."""
        lo, hi = self.position_min, self.position_max
        for k, p in enumerate(traj.points):
            if not lo <= p.x <= hi:
                side, limit = ("below position_min", lo) if p.x < lo else ("above position_max",
                                                                           hi)
                who = f"joint {self.joint!r} " if self.joint else ""
                raise Refused("beyond the travel limits",
                              f"{who}point {k}: x = {p.x:.9g} m {side} = {limit:.9g} m")

    # -- one sample ---------------------------------------------------------------------------
    def compute(self, t_ns: int, x: float, realtime: bool = True) -> float:
        """The output for the good sample ``(t_ns, x)`` (see the module docstring)."""
        self.last_x = x
        x_d, x_d_dot, x_d_ddot, status = self.ref.sample(t_ns)
        if status is AT_GOAL and t_ns == self.ref.last_point_ns:
            status = MOVING            # on its last point (a stream of points): following it
        self.status = status
        self.last_t_ns = t_ns
        if status is NONE:
            self.no_setpoint += 1
            return self.safe_voltage
        if status is AT_GOAL and realtime:
            stale = ((x_d_dot != 0.0 or x_d_ddot != 0.0)
                     and t_ns - self.ref.last_point_ns > self.setpoint_timeout_ns)
            if stale:
                self.stale_samples += 1
                if not self.setpoint_stale:
                    self.log("warning",
                             f"no setpoint for more than {self.setpoint_timeout_ns * 1e-9:g} s "
                             f"in the middle of a motion: holding x_d = {x_d:.6g} m with zero "
                             "velocity and acceleration")
                x_d_dot = x_d_ddot = 0.0
            self.setpoint_stale = stale
        else:
            self.setpoint_stale = False
        self.x_d = x_d
        self.x_d_dot = x_d_dot
        self.x_d_ddot = x_d_ddot
        ctrl = self.ctrl
        if self.origin_ns is None:
            self.origin_ns = t_ns
        try:
            v = ctrl.update(seconds(t_ns - self.origin_ns), x, x_d, x_d_dot, x_d_ddot)
        except (ValueError, ArithmeticError) as exc:   # no voltage would stall the loop
            self.update_errors += 1
            v = ctrl.last_output
            if self._law_log_ns is None or t_ns - self._law_log_ns >= LAW_ERROR_LOG_NS:
                self._law_log_ns = t_ns
                self.log("error", f"law refused the sample ({self.update_errors} so far), "
                                  f"holding {v:g} V: {exc}")
        if self._thaw:      # the sample after a gap was computed frozen: continue bumplessly
            self._thaw = False
            if self._user_enabled:
                ctrl.set_enabled(True)
        self.samples += 1
        if ctrl.enabled and (v >= self.v_max or v <= self.v_min):
            self.saturated += 1
        return v

    def course_rate(self) -> float:
        """The rate (V/s) at which the output would move on its own course from the last
        sample: the controller's ``course_rate`` for the reference in force, 0 while no law
        runs (disabled, holding, in the safe state, no setpoint)."""
        if self.hold or self.safe_state or self.status is NONE or not self.ctrl.enabled:
            return 0.0
        return self.ctrl.course_rate(self.x_d_dot, self.x_d_ddot)

    # -- gaps ---------------------------------------------------------------------------------
    def arrived(self, now_ns: int, x: float | None = None) -> int | None:
        """A good sample at gap-clock ``now_ns`` (its position ``x``): leaves a hold or the
        safe state (that sample is computed frozen). A gap that :meth:`watch` did not see (the
        caller itself was stalled: a starved host) is no hold: the sample is fresh, and the
        law's late-tick rules compute it; only one longer than ``safe_timeout`` is entered first
        (the stage was unattended that long: the safe state, left the same way). A position
        beyond the travel limits for ``position_limit_timeout`` is a fault: the safe state,
        latched until :meth:`reset` (the caller ramps instead of computing while
        ``safe_state``). Returns the gap since the last good sample (None for the first)."""
        last = self.last_good_ns
        if last is not None and now_ns - last > self.safe_timeout_ns and not self.hold:
            self.watch(now_ns)       # a caller stalled past safe_timeout: that fault
        self.last_good_ns = now_ns
        if x is not None and not self.position_min <= x <= self.position_max:
            self._beyond_limits(now_ns, x)
        elif self._outside_ns is not None:
            self._outside_ns = None
        if self.travel_fault:
            return None if last is None else now_ns - last
        if self.hold:
            gap = (now_ns - last) * 1e-9 if last is not None else 0.0
            if self.safe_state:
                self.log("info", f"position samples are back after {gap:.3f} s: leaving safe "
                                 f"state {self.safe_entries} bumplessly from {self._ramp_v:g} V")
            elif self._hold_log_ns is None or now_ns - self._hold_log_ns >= HOLD_LOG_NS:
                self._hold_log_ns = now_ns
                self.log("warning", f"position gap of {gap * 1e3:.1f} ms: held "
                                    f"{self.ctrl.last_output:g} V with adaptation frozen "
                                    f"(hold {self.hold_episodes})")
            self.hold = self.safe_state = False
            self._thaw = True
        return None if last is None else now_ns - last

    def watch(self, now_ns: int) -> float | None:
        """No good sample since ``last_good_ns``, at gap-clock ``now_ns``: enter a hold or the
        safe state when their timeouts have passed; the voltage to write while ramping to the
        safe voltage (None: nothing to write, the output stays where it is)."""
        if self.safe_state:
            return self.ramp(now_ns)    # on to the safe voltage; keeps a (re)started plant there
        last = self.last_good_ns
        if last is None:
            return None
        gap = now_ns - last
        if gap > self.safe_timeout_ns:
            self._enter_safe_state(now_ns, f"no position for {gap * 1e-9:.3f} s")
            return self.ramp(now_ns)
        if gap > self.sensor_timeout_ns and not self.hold:
            self.hold = True            # the output stays where it is (the stage holds it)
            self.hold_episodes += 1
            self.ctrl.set_enabled(False, self.ctrl.last_output)
        return None

    def fault(self, now_ns: int, reason: str) -> float:
        """A stage driver's error: the safe state at once; the voltage to write."""
        if not self.safe_state:
            self._enter_safe_state(now_ns, reason)
        return self.ramp(now_ns)

    def begin_stop(self, now_ns: int) -> None:
        """The loop is ending: ramp to the safe voltage from here (not a safe-state entry)."""
        self._ramp_v, self._ramp_t = self.ctrl.last_output, now_ns
        self.ctrl.set_enabled(False, self._ramp_v)

    def _beyond_limits(self, now_ns: int, x: float) -> None:
        if self._outside_ns is None:
            self._outside_ns = now_ns
        elif (not self.travel_fault
              and now_ns - self._outside_ns > self.position_limit_timeout_ns):
            self.travel_fault = True
            limit = self.position_min if x < self.position_min else self.position_max
            who = f"joint {self.joint!r}: " if self.joint else ""
            reason = (f"{who}position {x:.9g} m beyond the travel limit {limit:.9g} m for "
                      f"{(now_ns - self._outside_ns) * 1e-9:.4f} s (latched until ~/reset)")
            if self.safe_state:
                self.log("error", reason)
            else:
                self._enter_safe_state(now_ns, reason)

    def _enter_safe_state(self, now_ns: int, reason: str) -> None:
        self.hold = self.safe_state = True
        self.safe_entries += 1
        self._ramp_v, self._ramp_t = self.ctrl.last_output, now_ns
        self.ctrl.set_enabled(False, self._ramp_v)
        self.log("error", f"{reason}: safe state {self.safe_entries}, ramping from "
                          f"{self._ramp_v:g} V to {self.safe_voltage:g} V at "
                          f"{self.safe_ramp_rate:g} V/s, adaptation frozen "
                          f"({self.hold_episodes} holds so far)")

    def ramp(self, now_ns: int) -> float:
        """Safe state: the output moved towards safe_voltage at safe_ramp_rate."""
        v = slew(self._ramp_v, self.safe_voltage, self.safe_ramp_rate, now_ns - self._ramp_t)
        self._ramp_v, self._ramp_t = v, now_ns
        self.ctrl.set_enabled(False, v)
        return v

    @property
    def ramp_voltage(self) -> float:
        return self._ramp_v


__all__ = ["ControlCycle", "CycleStatus", "check_gains_transfer", "slew"]

"""``robust_adaptive_controller``: the paper's law (eq. 46) as a ROS 2 node.

    ros2 run piezo_control robust_adaptive_controller --ros-args --params-file config/paper.yaml
    python -m piezo_control.nodes.controller --ros-args --params-file config/paper.yaml

A thin shell around :class:`piezo_control.core.law.RobustAdaptiveController` -- or, with
``controller_type: pid``, the baseline :class:`piezo_control.core.pid.Pid` (same topics and safety
rules; ``~/state`` then carries the PID's terms, ``Pid.TERM_NAMES``, before the same extras): it
converts messages, owns the parameters (``schemas.CONTROLLER``), the timing and the safety
rules; no control mathematics lives here.

Timing. The law runs on each ``position`` message (no timer: chained timers add latency), at the
measurement's stamp ``t_k``, with the reference *for that stamp*:

* lockstep / sim time (``use_sim_time: true``): the setpoint whose stamp equals ``t_k``.
  Setpoints are buffered by stamp; a position that arrives before its setpoint is kept pending
  and computed when the setpoint arrives, so the arrival order of the two topics cannot change
  the result. Exactly one ``voltage`` is published per accepted ``position`` (the plant pairs
  them by count); a copy of the last answered sample (the plant sends sample 0 again when its
  answer did not come) is answered again with the same voltage, without a new update. If the
  matching setpoint never comes (a bag without it), the pending sample is computed as in real
  time as soon as a later setpoint or position shows it will not. Every point of a message
  counts (point ``i`` is for ``header.stamp + time_from_start``), so a trajectory publisher may
  send its points ahead of the clock (``lead_samples``) and several in one message
  (``points_per_message``); the reader keeps :data:`SETPOINT_READER_DEPTH` messages.
  ``clock_from_position``: the node clock follows the stamps of the accepted samples instead
  of ``/clock`` (see the parameter).
* real time: the newest setpoint point with time <= ``t_k`` (of all the points received; a
  message whose first point is earlier than the last one held is refused, one at the same
  time replaces it), extrapolated to ``t_k`` with its velocity and acceleration
  (``x + v dt + a dt^2/2``) over at most two sample periods; an older one is held (its
  position, zero velocity and acceleration). Older than ``setpoint_timeout``: the same hold,
  reported as WARN. Before the first setpoint the safe voltage is published and the law
  is not run.

Safety (issue 5). Bad ``position`` (non-finite, empty, several joints, another or no joint name)
and bad ``setpoint`` messages (non-finite, no point, no position, joint mismatch, points not
in time order; missing
velocities/accelerations are taken as 0) are ignored, counted and warned about at most once a
second per reason; a measurement stamp that repeats or goes back is ignored and counted (the law
never sees ``dt <= 0``). A ``ValueError`` of the law (it refuses non-finite values or an
overflow), or any arithmetic error, is counted and the last output is published again. No
``position`` for ``sensor_timeout`` (node clock, i.e. simulated time in lockstep): safe state --
the safe voltage is published, adaptation frozen, ERROR on ``/diagnostics`` -- left bumplessly
when samples return. In real time the controller also *starts* that way (``bumpless_start``):
its first output is ``safe_voltage``, the voltage a plant whose commands stopped ramps to, so a
controller restarted after a crash takes over without a jump.

Topics: subscribes ``position`` (sensor_msgs/JointState), ``setpoint``
(trajectory_msgs/JointTrajectory); publishes ``voltage`` (std_msgs/Float64), ``~/state``
(sensor_msgs/JointState, a stamped named vector), ``/diagnostics``. Services: ``~/reset``
(std_srvs/Trigger: phi_hat back to phi_hat(0), velocity estimator and history cleared),
``~/enable`` (std_srvs/SetBool: disabled publishes ``safe_voltage`` and freezes adaptation;
enabling is bumpless). Parameter changes are validated (refused with the reason; gains that the
law's bumpless transfer cannot take at its last sample are refused too), applied with
``set_gains(bumpless=True)``; a change of a gain or of ``m_hat``/``b_hat``/``k_hat`` re-runs the
(32)/(34) check and logs a warning when it fails or cannot be evaluated (at start too).

``~/state`` (one message per computed sample, ``header.stamp`` = the measurement's stamp;
``name[i]`` labels ``position[i]``): the controller's ``TERM_DOCS`` (``law.py`` or ``pid.py``),
then ``schemas.STATE_EXTRA_DOCS``; the README tables them.
"""

from __future__ import annotations

import copy
from array import array
from collections import deque

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory

from piezo_control.core.law import RobustAdaptiveController
from piezo_control.core.stability import check_stability
from piezo_control.interfaces.messages import BadInput, parse_position, parse_setpoints
from piezo_control.core.params import ParamError
from piezo_control.ros.support import (ERROR, OK, WARN, Diagnostics, RateMeter, Rejects,
                                       SchemaParameters, SimClockFeed, guarded, loop_qos,
                                       main as run_main, observe_qos, OBSERVE_DEPTH)
from piezo_control.core.schemas import (CONTROLLER, GAIN_NAMES, PID_GAIN_NAMES, STATE_EXTRA_DOCS,
                                   TRAJECTORY, controller_gains_from, make_controller)
from piezo_control.core.timebase import period_ns, seconds, to_ns
from piezo_control.core.trajectory import reference_at

NODE_NAME = "robust_adaptive_controller"
STATE_EXTRA = tuple(name for name, _, _ in STATE_EXTRA_DOCS)
NOMINAL_NAMES = ("m_hat", "b_hat", "k_hat")
SETPOINT_BUFFER = 10000   # sync mode: setpoints kept for samples not yet measured
# sync mode: room for two of the largest bursts of a publisher that sends each point of its
# window (lead_samples + 1, and the same again on a repeated tick) as a message of its own
SETPOINT_READER_DEPTH = 2 * (int(TRAJECTORY.by_name["lead_samples"].high) + 1)


def _check_safe_voltage(values: dict) -> None:
    """Node-level rule: the safe voltage must be one the law may output."""
    sv, lo, hi = values["safe_voltage"], values["v_min"], values["v_max"]
    if not lo <= sv <= hi:
        raise ParamError("safe_voltage", sv, f"must be within [v_min, v_max] = [{lo:g}, {hi:g}]")


def gain_names(values: dict) -> tuple:
    """The parameters that are gains of the controller ``controller_type`` selects."""
    return PID_GAIN_NAMES if values["controller_type"] == "pid" else GAIN_NAMES


def check_gains_transfer(ctrl, old: dict, values: dict) -> None:
    """Node-level rule at run time: new gains must go through the bumpless transfer at the
    controller's last sample (``set_gains`` re-evaluates it there); gains that overflow it are
    refused, so the parameters never say what the controller does not run. Tried on a copy."""
    gains = controller_gains_from(values)
    if ctrl is None or gains == ctrl.gains:
        return
    try:
        copy.copy(ctrl).set_gains(gains, bumpless=True)
    except (ValueError, ArithmeticError) as exc:
        changed = [n for n in gain_names(values) if values[n] != old.get(n)] or ["(gains)"]
        raise ParamError(changed[0], values.get(changed[0]),
                         f"the law cannot take it at its last sample ({exc})") from None


class ControllerNode(Node):
    """The controller node (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.ctrl = None
        self.params = SchemaParameters(self, CONTROLLER, apply=self._apply, check=self._check)
        v = self.params.values
        self.joint = v["joint_name"]
        self.period_ns = period_ns(v["fs"])
        self.horizon_ns = 2 * self.period_ns
        self._setpoint_timeout_ns = to_ns(v["setpoint_timeout"])   # read per sample
        self.ctrl = make_controller(v)
        self.is_law = isinstance(self.ctrl, RobustAdaptiveController)
        self._gain_names = gain_names(v)
        self._report_stability(v)
        self.sync = bool(self.get_parameter("use_sim_time").value)
        if v["bumpless_start"] and not self.sync:
            self._start_from_safe_voltage(v["safe_voltage"])

        # input state
        self._last_t_ns = None          # stamp of the last sample answered
        self._pending = None            # sync mode: (t_ns, x, stamp msg) waiting for its setpoint
        # sync mode: stamp -> setpoint, oldest first (a dict keeps the order stamps came in;
        # a stamp sent again keeps its place)
        self._sp_buf: dict = {}
        self._sp_recent: deque = deque(maxlen=SETPOINT_BUFFER)   # real time: by stamp
        self._last_rx_ns = None         # node-clock time of the last good position
        self._user_enabled = True
        self._safe_state = False
        self._setpoint_stale = False
        self._waiting_setpoint = True
        # counters
        self.samples = 0
        self.update_errors = 0
        self.unmatched = 0
        self.stale_samples = 0
        self.saturated = 0
        self.no_setpoint = 0
        self.safe_entries = 0
        self.duplicates = 0
        self._last_answer = 0.0
        self.bad_position = Rejects(self, "position")
        self.bad_setpoint = Rejects(self, "setpoint")
        self._rate = RateMeter(seconds(self.period_ns))

        qos = loop_qos(v["qos_reliability"], v["qos_depth"])
        out = loop_qos(v["qos_reliability"], v["qos_depth"], durable=self.sync)
        self.pub_voltage = self.create_publisher(Float64, "voltage", out)
        self.pub_state = self.create_publisher(
            JointState, "~/state", observe_qos(max(OBSERVE_DEPTH, v["qos_depth"]), self.sync))
        self._vmsg = Float64()
        self._smsg = JointState()
        self._smsg.name = list(self.ctrl.TERM_NAMES) + list(STATE_EXTRA)
        self.create_subscription(JointState, "position", guarded(self, self._on_position), qos)
        # sync mode: points sent ahead of the clock arrive in bursts; none may be dropped
        sp_qos = loop_qos(v["qos_reliability"], max(v["qos_depth"], SETPOINT_READER_DEPTH)) \
            if self.sync else qos
        self.create_subscription(JointTrajectory, "setpoint", guarded(self, self._on_setpoint),
                                 sp_qos)
        # clock_from_position: the samples' stamps are the time; rclpy's /clock reader goes
        self._sim_clock = SimClockFeed(self, active=self.sync and v["clock_from_position"])
        self.create_service(Trigger, "~/reset", guarded(self, self._srv_reset))
        self.create_service(SetBool, "~/enable", guarded(self, self._srv_enable))
        self._watchdog = None
        self._make_watchdog(v["sensor_timeout"])
        self.diagnostics = Diagnostics(self, v["diagnostics_period"], self.joint, self._report)
        mode = "sim time (stamp-matched setpoints)" if self.sync else "real time"
        self.get_logger().info(f"ready: joint '{self.joint}', {mode}, "
                               f"QoS {v['qos_reliability']} depth {v['qos_depth']}")

    # -- parameters ---------------------------------------------------------------------------
    def _check(self, values: dict) -> None:
        _check_safe_voltage(values)
        if self.ctrl is not None:    # at run time (at start there is no state to transfer)
            check_gains_transfer(self.ctrl, self.params.values, values)

    def _report_stability(self, values: dict) -> None:
        if not self.is_law:    # (32)/(34) are the law's conditions
            return None
        try:
            rep = check_stability(self.ctrl.gains, values["m_hat"], values["b_hat"],
                                  values["k_hat"])
        except ArithmeticError as exc:   # e.g. epsilon**2 underflowing to 0 for epsilon < 1e-162
            self.get_logger().warning(f"stability conditions (32)/(34) could not be evaluated: "
                                      f"{type(exc).__name__}: {exc}")
            return None
        if not rep.ok:
            fails = "; ".join(f"{c.label}: {c.lhs:.6g} > {c.rhs:.6g} fails" for c in rep.failures())
            self.get_logger().warning(f"stability conditions (32)/(34) not met: {fails}")
        return rep

    def _apply(self, values: dict, changed: dict) -> None:
        gains_changed = any(n in self._gain_names for n in changed)
        if gains_changed:
            self.ctrl.set_gains(controller_gains_from(values), bumpless=True)
        if gains_changed or any(n in NOMINAL_NAMES for n in changed):
            self._report_stability(values)
        if ("safe_voltage" in changed or gains_changed) and not self.ctrl.enabled:
            self.ctrl.set_enabled(False, values["safe_voltage"])
        elif "safe_voltage" in changed and self._bumpless_start_pending():
            self._start_from_safe_voltage(values["safe_voltage"])   # the new one is published
        if "sensor_timeout" in changed:
            self._make_watchdog(values["sensor_timeout"])
        if "setpoint_timeout" in changed:
            self._setpoint_timeout_ns = to_ns(values["setpoint_timeout"])
        self.get_logger().info("parameters applied: " + ", ".join(
            f"{k}={v!r}" for k, v in changed.items()))

    def _start_from_safe_voltage(self, safe: float) -> None:
        """bumpless_start: as if leaving the safe state, the first output is the safe voltage
        (which a plant whose commands stopped has ramped to) and the controller continues from
        there."""
        self.ctrl.set_enabled(False, safe)
        self.ctrl.set_enabled(True)

    def _bumpless_start_pending(self) -> bool:
        return (self.params["bumpless_start"] and not self.sync and self.samples == 0
                and self.ctrl.enabled)

    def _make_watchdog(self, timeout_s: float) -> None:
        if self._watchdog is not None:
            self.destroy_timer(self._watchdog)
        self._sensor_timeout_ns = to_ns(timeout_s)
        # node clock: simulated time in lockstep, so a loop waiting for its plant is not stale
        self._watchdog = self.create_timer(max(timeout_s / 2.0, 1e-4),
                                           guarded(self, self._on_watchdog))

    # -- inputs -------------------------------------------------------------------------------
    def _on_position(self, msg) -> None:
        try:
            t_ns, x = parse_position(msg, self.joint)
        except BadInput as exc:
            self.bad_position(exc.reason, exc.detail)
            return
        pend = self._pending
        if pend is not None:
            if t_ns == pend[0]:                # a copy of the sample waiting for its setpoint
                self.duplicates += 1
                return
            if t_ns > pend[0]:                 # its setpoint will not come: do not stall
                self._compute_pending_fallback()
        last = self._last_t_ns
        if last is not None and t_ns <= last:
            if self.sync and t_ns == last:
                # lockstep: the plant sends sample 0 again when its answer may have been lost
                # (an endpoint that matched late); answer it again, without a new update
                self.duplicates += 1
                self._vmsg.data = self._last_answer
                self.pub_voltage.publish(self._vmsg)
                return
            self.bad_position("stamp not increasing", f"{t_ns} ns <= {last} ns")
            return
        self._sim_clock.set(t_ns)
        # fed from the samples, the node clock is t_ns now: no clock read per sample
        self._last_rx_ns = (t_ns if self._sim_clock.active
                            else self.get_clock().now().nanoseconds)
        if self._safe_state:
            self._leave_safe_state()
        if self.sync:
            sp = self._sp_buf.get(t_ns)
            if sp is None:
                self._pending = (t_ns, x, msg.header.stamp)
                return
            self._compute(t_ns, x, msg.header.stamp, (sp[1], sp[2], sp[3]))
            return
        ref = self._reference_realtime(t_ns)
        if ref is None:
            self.no_setpoint += 1
            self._publish_safe()
            self._last_t_ns = t_ns
            return
        self._compute(t_ns, x, msg.header.stamp, ref)

    def _on_setpoint(self, msg) -> None:
        try:
            points = parse_setpoints(msg, self.joint)
        except BadInput as exc:
            self.bad_setpoint(exc.reason, exc.detail)
            return
        self._waiting_setpoint = False
        if self.sync:
            buf = self._sp_buf
            for sp in points:
                buf[sp[0]] = sp
            while len(buf) > SETPOINT_BUFFER:      # the oldest go first
                del buf[next(iter(buf))]
            pend = self._pending
            if pend is not None:
                sp = buf.get(pend[0])
                if sp is not None:
                    self._pending = None
                    self._compute(pend[0], pend[1], pend[2], (sp[1], sp[2], sp[3]))
                elif points[-1][0] > pend[0]:
                    self._compute_pending_fallback()
            return
        recent = self._sp_recent
        first = points[0][0]
        if recent and first <= recent[-1][0]:
            if first != recent[-1][0]:
                self.bad_setpoint("stamp not increasing", f"{first} ns <= {recent[-1][0]} ns")
                return
            recent.pop()                     # the same instant again: the newer one counts
        recent.extend(points)

    def _reference_realtime(self, t_ns: int):
        recent = self._sp_recent
        if not recent:
            return None
        while len(recent) > 1 and recent[1][0] <= t_ns:   # the newest at or before t_k stays
            recent.popleft()
        best = recent[0]
        stale = t_ns - best[0] > self._setpoint_timeout_ns
        if stale:
            self.stale_samples += 1
            if not self._setpoint_stale:
                self.get_logger().warning(
                    f"no setpoint for more than {self.params['setpoint_timeout']:g} s: holding "
                    f"x_d = {best[1]:.6g} m with zero velocity and acceleration")
        self._setpoint_stale = stale
        return reference_at(best, t_ns, self.horizon_ns)

    def _compute_pending_fallback(self) -> None:
        """Sync mode: the pending sample's own setpoint did not come; use the nearest one."""
        pend, self._pending = self._pending, None
        t_ns = pend[0]
        buf = self._sp_buf
        best = next((buf[t] for t in reversed(buf) if t <= t_ns), None)
        if best is None and buf:
            best = buf[next(iter(buf))]
        self.unmatched += 1
        if best is None:
            self.no_setpoint += 1
            self._publish_safe()
            self._last_t_ns = t_ns
            return
        self._compute(t_ns, pend[1], pend[2], reference_at(best, t_ns, self.horizon_ns))

    # -- the law --------------------------------------------------------------------------------
    def _compute(self, t_ns: int, x: float, stamp, ref: tuple) -> None:
        x_d, x_d_dot, x_d_ddot = ref
        try:
            v = self.ctrl.update(seconds(t_ns), x, x_d, x_d_dot, x_d_ddot)
        except (ValueError, ArithmeticError) as exc:   # no voltage would stall the loop
            self.update_errors += 1
            if self.update_errors <= 3 or self.update_errors % 1000 == 0:
                self.get_logger().error(f"law refused the sample ({self.update_errors} so far), "
                                        f"holding {self.ctrl.last_output:g} V: {exc}")
            v = self.ctrl.last_output
        self._last_t_ns = t_ns
        if self.sync:   # setpoints for this stamp and before are used up
            buf = self._sp_buf
            while buf and (t := next(iter(buf))) <= t_ns:
                del buf[t]
        self._vmsg.data = v
        self._last_answer = v
        self.pub_voltage.publish(self._vmsg)
        self.samples += 1
        self._rate.tick()
        terms = self.ctrl.terms()
        if terms["saturated"]:
            self.saturated += 1
        s = self._smsg
        s.header.stamp = stamp
        vals = array("d", terms.values())
        vals.extend((x, x_d, x_d_dot, x_d_ddot, 1.0 if self.ctrl.enabled else 0.0,
                     1.0 if self._safe_state else 0.0))
        s.position = vals
        self.pub_state.publish(s)

    def _publish_safe(self) -> None:
        self._vmsg.data = float(self.params["safe_voltage"])
        self.pub_voltage.publish(self._vmsg)

    # -- safe state -----------------------------------------------------------------------------
    def _on_watchdog(self) -> None:
        if self._last_rx_ns is None:
            return
        if self._safe_state:
            self._publish_safe()   # keep a (re)started plant at the safe voltage
            return
        now = self.get_clock().now().nanoseconds
        if now - self._last_rx_ns > self._sensor_timeout_ns:
            self._safe_state = True
            self.safe_entries += 1
            self.ctrl.set_enabled(False, self.params["safe_voltage"])
            self._publish_safe()
            self.get_logger().error(
                f"no position for {self.params['sensor_timeout']:g} s: safe state, publishing "
                f"{self.params['safe_voltage']:g} V, adaptation frozen")

    def _leave_safe_state(self) -> None:
        self._safe_state = False
        if self._user_enabled:
            self.ctrl.set_enabled(True)
        self.get_logger().info("position samples are back: leaving the safe state (bumpless)")

    # -- services -------------------------------------------------------------------------------
    def _srv_reset(self, request, response):
        self.ctrl.reset()
        response.success = True
        response.message = "phi_hat back to phi_hat_0; velocity estimator and history cleared"
        self.get_logger().info("reset: " + response.message)
        return response

    def _srv_enable(self, request, response):
        self._user_enabled = bool(request.data)
        if self._user_enabled:
            if not self._safe_state:
                self.ctrl.set_enabled(True)
            response.message = "enabled (bumpless)" + (
                "; still in the safe state until positions return" if self._safe_state else "")
        else:
            self.ctrl.set_enabled(False, self.params["safe_voltage"])
            response.message = f"disabled: publishing {self.params['safe_voltage']:g} V"
        response.success = True
        self.get_logger().info(response.message)
        return response

    # -- diagnostics ----------------------------------------------------------------------------
    def _report(self):
        rate = self._rate.rate()
        if self._safe_state:
            level, message = ERROR, "safe state: no position samples"
        elif not self._user_enabled:
            level, message = WARN, "disabled: publishing the safe voltage"
        elif self._setpoint_stale:
            level, message = WARN, "setpoint stale: holding the last position"
        elif self._last_rx_ns is None:
            level, message = OK, "waiting for position samples"
        elif self._waiting_setpoint:
            level, message = WARN, "no setpoint received yet"
        else:
            level, message = OK, "running"
        if self.is_law:
            ph = self.ctrl.phi_hat
            state = ("phi_hat", f"[{ph[0]:.6g}, {ph[1]:.6g}, {ph[2]:.6g}, {ph[3]:.6g}]")
        else:
            state = ("i_term", f"{self.ctrl.i_term:.6g}")
        return level, message, [
            ("controller_type", self.params["controller_type"]),
            ("rate_hz", rate), ("samples", self.samples), ("saturated_samples", self.saturated),
            ("enabled", self.ctrl.enabled), ("safe_state", self._safe_state),
            ("safe_state_entries", self.safe_entries),
            ("bad_position", self.bad_position.total), ("bad_setpoint", self.bad_setpoint.total),
            ("rejects", dict(self.bad_position.counts, **{
                "setpoint " + k: n for k, n in self.bad_setpoint.counts.items()})),
            ("law_errors", self.update_errors), ("unmatched_setpoints", self.unmatched),
            ("repeated_samples", self.duplicates),
            ("stale_setpoint_samples", self.stale_samples),
            ("no_setpoint_samples", self.no_setpoint), ("callback_errors", self.callback_errors),
            state,
            ("max_interval_s", self._rate.max_interval), ("late_samples", self._rate.late),
        ]


def main(args=None) -> int:
    """Entry point of ``robust_adaptive_controller``."""
    return run_main(ControllerNode, NODE_NAME, args)


if __name__ == "__main__":
    import sys
    sys.exit(main())

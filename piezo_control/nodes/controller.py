"""``robust_adaptive_controller``: the paper's law (eq. 46) as a ROS 2 node.

    ros2 run piezo_control robust_adaptive_controller --ros-args --params-file config/paper.yaml
    python -m piezo_control.nodes.controller --ros-args --params-file config/paper.yaml

A thin shell around :class:`piezo_control.core.law.RobustAdaptiveController` -- or, with
``controller_type: pid``, the baseline :class:`piezo_control.core.pid.Pid` (same topics and safety
rules; ``~/state`` then carries the PID's terms, ``Pid.TERM_NAMES``, before the same extras): it
converts messages, owns the parameters (``schemas.CONTROLLER``), the timing and the safety
rules; no control mathematics lives here.

Timing. The law runs on each ``position`` message (no timer: chained timers add latency), at the
measurement's stamp ``t_k``, with the reference *for that stamp*: every ``setpoint`` message is
decoded for this node's joint (``interfaces.messages.parse_trajectory``: other joints are
ignored) and given to a :class:`piezo_control.core.joint_trajectory.Reference`, which applies
joint_trajectory_controller's rules (stamp 0 = start now, a future stamp holds the reference in
force until then, the first segment starts from the reference in force, linear / cubic /
quintic by what the points carry, points in the past dropped, the last point held; the README
tables them). The reference is ``Reference.sample(t_k)``; no trajectory mathematics lives here.

"Now" (for points in the past) is the last sample's stamp, the time base of the reference.

* lockstep / sim time (``use_sim_time: true``): a position
  waits (kept pending, computed when the setpoint comes, so the arrival order of the two topics
  cannot change the result) while no trajectory has come, and, for a stream of per-sample
  stamped points (its last two points one sample apart, or a first single point at stamp 0),
  while its stamp is after the last point. Exactly one ``voltage`` is published per accepted
  ``position`` (the plant pairs them by count); a copy of the last answered sample (the plant
  sends sample 0 again when its answer did not come) is answered again with the same voltage,
  without a new update. A pending sample is computed with the reference in force when a later
  position shows its point will not come. ``clock_from_position``: the node clock follows the
  stamps of the accepted samples instead of ``/clock`` (see the parameter).
* real time: before the first trajectory the safe voltage is published and the law is not run.
  With no reference in force a trajectory starts from the measured position at rest. After the
  last point: "at goal" (OK). A last point with a velocity or an acceleration older than
  ``setpoint_timeout`` is a stream stopped mid-motion: its position is held with zero velocity
  and acceleration, reported as WARN.

Safety. Bad ``position`` (non-finite, empty, names and positions of different lengths, its
joint not among the names) and bad ``setpoint`` messages (non-finite, no point, arrays whose
lengths do not match ``joint_names``, its joint missing, points not in time order, wholly in
the past) are refused whole, counted and warned about at most once a second per reason; the
reference in force stays. When most positions of a diagnostics period are refused,
``/diagnostics`` is WARN with the reason. A measurement stamp that repeats or goes back is
ignored and counted (the law never sees ``dt <= 0``). A ``ValueError`` of the law (it refuses non-finite values or an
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

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory

from piezo_control.core.joint_trajectory import (AT_GOAL, MOVING, NONE, WAITING, Reference,
                                                 Refused)
from piezo_control.core.law import RobustAdaptiveController, check_stability
from piezo_control.interfaces.messages import BadInput, parse_position, parse_trajectory
from piezo_control.core.params import ParamError
from piezo_control.ros.support import (ERROR, OK, WARN, Diagnostics, RateMeter, Rejects,
                                       SchemaParameters, SimClockFeed, guarded, loop_qos,
                                       main as run_main, observe_qos, OBSERVE_DEPTH)
from piezo_control.core.schemas import (CONTROLLER, GAIN_NAMES, PID_GAIN_NAMES, STATE_EXTRA_DOCS,
                                   TRAJECTORY, controller_gains_from, make_controller)
from piezo_control.core.timebase import period_ns, seconds, to_ns

NODE_NAME = "robust_adaptive_controller"
STATE_EXTRA = tuple(name for name, _, _ in STATE_EXTRA_DOCS)
NOMINAL_NAMES = ("m_hat", "b_hat", "k_hat")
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
        self.ref = Reference()          # the reference in force (JTC's rules)
        self._stream = False            # sync mode: the last trajectory is a per-sample stream
        self._last_x = None             # the last measured position (a first trajectory's start)
        self._status = NONE             # of the last sample's reference
        self._period_good = 0           # positions taken / refused since the last diagnostics
        self._period_bad = 0
        self._period_reason = ""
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
        # points sent ahead of the clock arrive in bursts, a planner's trajectory in one
        # message: none may be dropped
        sp_qos = loop_qos(v["qos_reliability"], max(v["qos_depth"], SETPOINT_READER_DEPTH))
        self.create_subscription(JointTrajectory, "setpoint", guarded(self, self._on_setpoint),
                                 sp_qos)
        # clock_from_position: the samples' stamps are the time; rclpy's /clock reader goes
        self._sim_clock = SimClockFeed(self, active=self.sync and v["clock_from_position"])
        self.create_service(Trigger, "~/reset", guarded(self, self._srv_reset))
        self.create_service(SetBool, "~/enable", guarded(self, self._srv_enable))
        self._watchdog = None
        self._make_watchdog(v["sensor_timeout"])
        self.diagnostics = Diagnostics(self, v["diagnostics_period"], self.joint, self._report)
        mode = "sim time" if self.sync else "real time"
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
            self._refuse_position(exc.reason, exc.detail)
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
            self._refuse_position("stamp not increasing", f"{t_ns} ns <= {last} ns")
            return
        self._period_good += 1
        self._last_x = x
        self._sim_clock.set(t_ns)
        # fed from the samples, the node clock is t_ns now: no clock read per sample
        self._last_rx_ns = (t_ns if self._sim_clock.active
                            else self.get_clock().now().nanoseconds)
        if self._safe_state:
            self._leave_safe_state()
        if self.sync and self._must_wait(t_ns):
            self._pending = (t_ns, x, msg.header.stamp)
            return
        self._compute_at(t_ns, x, msg.header.stamp)

    def _refuse_position(self, reason: str, detail: str) -> None:
        self._period_bad += 1
        self._period_reason = reason
        self.bad_position(reason, detail)

    def _must_wait(self, t_ns: int) -> bool:
        """Sync mode: the sample's reference may still come (see the module docstring)."""
        ref = self.ref
        if ref.empty:
            return True
        return self._stream and ref.last_point_ns is not None and t_ns > ref.last_point_ns

    def _now_ns(self) -> int:
        """"Now" for a trajectory: the last sample's stamp, in the time base the reference is
        evaluated in (simulated time in lockstep, the stage's clock in real time)."""
        return 0 if self._last_t_ns is None else self._last_t_ns

    def _on_setpoint(self, msg) -> None:
        try:
            traj = parse_trajectory(msg, self.joint)
            current = None if self._last_x is None else (self._last_x, 0.0, 0.0)
            self.ref.accept(traj, self._now_ns(), current)
        except Refused as exc:           # BadInput too: refused whole, the reference stays
            self.bad_setpoint(exc.reason, exc.detail)
            return
        pts = traj.points
        gap = self.ref.last_gap_ns
        # a stream of per-sample points: its last two points one sample apart (in one message
        # or across), or a first single point at stamp 0 (a lockstep stream's first tick)
        self._stream = (gap == self.period_ns) if gap is not None else (
            len(pts) == 1 and pts[0].t_ns == 0 and traj.start_ns == 0)
        self._waiting_setpoint = False
        pend = self._pending
        if self.sync and pend is not None and not self._must_wait(pend[0]):
            self._pending = None
            self._compute_at(pend[0], pend[1], pend[2])

    def _compute_at(self, t_ns: int, x: float, stamp) -> None:
        """The law at ``t_ns`` with the reference in force then (safe voltage before any)."""
        x_d, x_d_dot, x_d_ddot, status = self.ref.sample(t_ns)
        if status is AT_GOAL and t_ns == self.ref.last_point_ns:
            status = MOVING            # on its last point (a stream of points): following it
        self._status = status
        if status is NONE:
            self.no_setpoint += 1
            self._publish_safe()
            self._last_t_ns = t_ns
            return
        if status is AT_GOAL and not self.sync:
            stale = ((x_d_dot != 0.0 or x_d_ddot != 0.0)
                     and t_ns - self.ref.last_point_ns > self._setpoint_timeout_ns)
            if stale:
                self.stale_samples += 1
                if not self._setpoint_stale:
                    self.get_logger().warning(
                        f"no setpoint for more than {self.params['setpoint_timeout']:g} s in the "
                        f"middle of a motion: holding x_d = {x_d:.6g} m with zero velocity and "
                        "acceleration")
                x_d_dot = x_d_ddot = 0.0
            self._setpoint_stale = stale
        else:
            self._setpoint_stale = False
        self._compute(t_ns, x, stamp, (x_d, x_d_dot, x_d_ddot))

    def _compute_pending_fallback(self) -> None:
        """Sync mode: the pending sample's own setpoint did not come; use the reference in
        force."""
        pend, self._pending = self._pending, None
        self.unmatched += 1
        self._compute_at(pend[0], pend[1], pend[2])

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
        good, bad, self._period_good, self._period_bad = (self._period_good, self._period_bad,
                                                          0, 0)
        if self._safe_state:
            level, message = ERROR, "safe state: no position samples"
        elif bad > good:      # never OK while blind
            level, message = WARN, (f"most position samples refused ({bad} of {bad + good}): "
                                    f"{self._period_reason}")
        elif not self._user_enabled:
            level, message = WARN, "disabled: publishing the safe voltage"
        elif self._setpoint_stale:
            level, message = WARN, "setpoint stale: holding the last position"
        elif self._last_rx_ns is None:
            level, message = OK, "waiting for position samples"
        elif self._waiting_setpoint:
            level, message = WARN, "no setpoint received yet"
        elif self._status is AT_GOAL:
            level, message = OK, "at goal"
        elif self._status is WAITING:
            level, message = OK, "waiting for the trajectory's start"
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
            ("trajectories", self.ref.accepted), ("reference", self._status),
            state,
            ("max_interval_s", self._rate.max_interval), ("late_samples", self._rate.late),
        ]


def main(args=None) -> int:
    """Entry point of ``robust_adaptive_controller``."""
    return run_main(ControllerNode, NODE_NAME, args)


if __name__ == "__main__":
    import sys
    sys.exit(main())

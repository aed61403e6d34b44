"""``robust_adaptive_controller``: the paper's law (eq. 46), or the PID baseline, as a ROS 2 node.

    ros2 run piezo_control robust_adaptive_controller --ros-args --params-file config/paper.yaml
    ros2 run piezo_control robust_adaptive_controller --ros-args --params-file config/paper.yaml \\
        -p stage_driver:=sim                      # the real-time loop in this process

The node holds the computation as a member, :class:`piezo_control.core.cycle.ControlCycle`
(the reference in force under joint_trajectory_controller's rules, the law or the PID, the
sensor-gap and setpoint-timeout rules), and closes the loop one of two ways:

* **over topics** (``stage_driver`` empty): each ``position`` sample is one call of
  :meth:`ControllerNode._on_position` -- parse, order, gap rules, the cycle, one ``voltage``
  and, at ``state_publish_rate``, ``~/state``. Lockstep (``use_sim_time``) answers every sample
  exactly once, matched by stamp, a sample waiting for its setpoint; real time answers what
  arrives, a watchdog timer holding and ramping when samples stop;
* **in a real-time thread** (``stage_driver`` set): the node holds a
  :class:`piezo_control.nodes.loop_shell.RealtimeShell`, whose loop reads the stage driver,
  calls the same cycle and writes the driver at ``fs``; the node's callbacks post setpoints,
  gains, enable and reset into the loop, which applies them between two ticks.

It owns the parameters (``schemas.CONTROLLER``), the services and ``/diagnostics``; bad input
is refused whole and counted. ``doc/nodes.md`` states the message semantics and the ``~/state``
vector, ``doc/faults.md`` the fault behaviour, ``doc/realtime.md`` the loop; no control
mathematics lives here.
"""

from __future__ import annotations

from array import array

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger

from piezo_control.core.joints import cycle_for
from piezo_control.core.joint_trajectory import AT_GOAL, NONE, WAITING, Refused
from piezo_control.core.law import RobustAdaptiveController
from piezo_control.core.params import ParamError
from piezo_control.core.schemas import (CONTROLLER, STATE_EXTRA_DOCS, controller_gains_from,
                                        gain_names)
from piezo_control.core.stability import check_stability
from piezo_control.core.timebase import period_ns, seconds
from piezo_control.drivers.daqmx import DAQMX
from piezo_control.interfaces.messages import BadInput, parse_position
from piezo_control.nodes.setpoints import SetpointReader
from piezo_control.ros.clock import SimClockFeed
from piezo_control.ros.diagnostics import (ERROR, OK, WARN, Diagnostics, LatencyHistogram,
                                           RateMeter, Rejects, guarded, guarded_service,
                                           log_at, merge_summary)
from piezo_control.ros.parameters import SchemaParameters, StartupError
from piezo_control.ros.process import main as run_main
from piezo_control.ros.qos import OBSERVE_DEPTH, loop_qos, observe_qos
from piezo_control.ros.realtime import apply_realtime

NODE_NAME = "robust_adaptive_controller"
STATE_EXTRA = tuple(name for name, _, _ in STATE_EXTRA_DOCS)
NAN = float("nan")
NOMINAL_NAMES = ("m_hat", "b_hat", "k_hat")


def _check_safe_voltage(values: dict) -> None:
    """Node-level rule: the safe voltage must be one the law may output."""
    sv, lo, hi = values["safe_voltage"], values["v_min"], values["v_max"]
    if not lo <= sv <= hi:
        raise ParamError("safe_voltage", sv, f"must be within [v_min, v_max] = [{lo:g}, {hi:g}]")


class ControllerNode(Node):
    """The controller node (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.cycle = None
        self.rt = None                  # the real-time loop's shell, with a stage_driver
        self.companions = []            # nodes of this process beside it (a driver's)
        self.params = SchemaParameters(self, CONTROLLER, apply=self._apply, check=self._check)
        v = self.params.values
        self.joint = v["joint_name"]
        self.joints = CONTROLLER.joints(v)
        self.period_ns = period_ns(v["fs"])
        self.lockstep = bool(self.get_parameter("use_sim_time").value)
        in_thread = bool(v["stage_driver"])
        if in_thread and self.lockstep:
            raise StartupError("stage_driver runs the loop in real time: use_sim_time must be "
                               "false (lockstep closes the loop over the topics)")
        # over topics the law's time is the stamp; the loop's counts from its first sample
        self.cycle = cycle_for(v, origin_ns=None if in_thread else 0, log=self._log)
        self.is_law = isinstance(self.cycle.ctrl, RobustAdaptiveController)
        self._gain_names = gain_names(v)
        self._report_stability(v)
        if v["bumpless_start"] and not self.lockstep:
            self.cycle.start_from_safe_voltage()

        # the topic path's input state
        self._pending = None            # lockstep: (t_ns, x, stamp msg) waiting for its setpoint
        self._stream = False            # lockstep: the last trajectory is a per-sample stream
        self._period_good = 0           # positions taken / refused since the last diagnostics
        self._period_bad = 0
        self._period_reason = ""
        self.gaps = LatencyHistogram()  # real time: intervals between good positions
        self._state_every = 1 if self.lockstep else max(1, round(v["fs"] / v["state_publish_rate"]))
        self.unmatched = 0
        self.duplicates = 0
        self._last_answer = 0.0
        self.bad_position = Rejects(self, "position")
        self.bad_setpoint = Rejects(self, "setpoint")
        self._rate = RateMeter(seconds(self.period_ns))

        self.setpoints = SetpointReader(self, v, guarded(self, self._on_trajectory),
                                        self.bad_setpoint)
        self.create_service(Trigger, "~/reset", guarded_service(self, self._srv_reset))
        self.create_service(SetBool, "~/enable", guarded_service(self, self._srv_enable))
        if in_thread:
            from piezo_control.nodes.loop_shell import RealtimeShell   # rclpy-free loop inside
            self.rt = RealtimeShell(self, v, self.cycle)
            self.companions = self.rt.companions
            mode = f"real-time loop, stage driver '{v['stage_driver']}'"
        else:
            self._make_topic_path(v)
            mode = "lockstep" if self.lockstep else "real time"
        self.diagnostics = Diagnostics(self, v["diagnostics_period"], self.joint, self._report)
        which = (f"joint '{self.joint}'" if len(self.joints) == 1
                 else f"joints {list(self.joints)}")
        self.get_logger().info(f"ready: {which}, {mode}, "
                               f"QoS {v['qos_reliability']} depth {v['qos_depth']}")

    def _make_topic_path(self, v: dict) -> None:
        qos = loop_qos(v["qos_reliability"], v["qos_depth"])
        out = loop_qos(v["qos_reliability"], v["qos_depth"], durable=self.lockstep)
        self.pub_voltage = self.create_publisher(Float64, "voltage", out)
        self.pub_state = self.create_publisher(
            JointState, "~/state", observe_qos(max(OBSERVE_DEPTH, v["qos_depth"]), self.lockstep))
        self._vmsg = Float64()
        self._smsg = JointState()
        self._smsg.name = self.state_names()
        self.create_subscription(JointState, "position", guarded(self, self._on_position), qos)
        # clock_from_position: the samples' stamps are the time; rclpy's /clock reader goes
        self._sim_clock = SimClockFeed(self, active=self.lockstep and v["clock_from_position"])
        self._watchdog = None
        self._make_watchdog(v["sensor_timeout"])
        if not self.lockstep:
            apply_realtime(self.get_logger(), v["thread_priority"], v["cpu_affinity"])

    def state_names(self) -> list:
        """The names of ``~/state``'s values: the controller's terms, then ``STATE_EXTRA``."""
        return list(self.cycle.ctrl.TERM_NAMES) + list(STATE_EXTRA)

    @property
    def ctrl(self):
        return self.cycle.ctrl

    def _log(self, level: str, text: str) -> None:
        log_at(self.get_logger(), level, text)

    def _in_loop(self, method: str, *args):
        """``cycle.<method>(*args)``: in the real-time loop between two ticks when it runs one
        (waited for; in its thread or its process), here otherwise."""
        if self.rt is not None:
            return self.rt.loop.request("call", (method, args))
        return getattr(self.cycle, method)(*args)

    # -- parameters ---------------------------------------------------------------------------
    def _check(self, values: dict) -> None:
        _check_safe_voltage(values)
        if self.cycle is not None:    # at run time (at start there is no state to transfer)
            self._in_loop("check_gains", self.params.values, values)

    def _report_stability(self, values: dict):
        if not self.is_law:    # (32)/(34) are the law's conditions
            return None
        rep = None
        for j in self.joints:
            vj = CONTROLLER.values_for(values, j)
            who = f"joint {j!r}: " if len(self.joints) > 1 else ""
            try:
                rep = check_stability(controller_gains_from(vj), vj["m_hat"], vj["b_hat"],
                                      vj["k_hat"])
            except ArithmeticError as exc:   # e.g. epsilon**2 underflowing for eps < 1e-162
                self.get_logger().warning(f"{who}stability conditions (32)/(34) could not be "
                                          f"evaluated: {type(exc).__name__}: {exc}")
                continue
            if not rep.ok:
                fails = "; ".join(f"{c.label}: {c.lhs:.6g} > {c.rhs:.6g} fails"
                                  for c in rep.failures())
                self.get_logger().warning(f"{who}stability conditions (32)/(34) not met: "
                                          f"{fails}")
        return rep

    def _apply(self, values: dict, changed: dict) -> None:
        gains_changed = any(n.rpartition(".")[2] in self._gain_names and
                            not n.startswith("limits.") for n in changed)   # gains.<joint>.*
        self._in_loop("apply", values, changed, gains_changed,
                      self.params["bumpless_start"] and not self.lockstep)
        if gains_changed or any(n in NOMINAL_NAMES for n in changed):
            self._report_stability(values)
        if "sensor_timeout" in changed or "safe_timeout" in changed:
            if self.rt is None:
                self._make_watchdog(values["sensor_timeout"])
        self.get_logger().info("parameters applied: " + ", ".join(
            f"{k}={v!r}" for k, v in changed.items()))

    def _make_watchdog(self, timeout_s: float) -> None:
        if self._watchdog is not None:
            self.destroy_timer(self._watchdog)
        # node clock: simulated time in lockstep, so a loop waiting for its plant is not stale
        self._watchdog = self.create_timer(max(timeout_s / 2.0, 1e-4),
                                           guarded(self, self._on_watchdog))

    # -- the topic path: one position sample ----------------------------------------------------
    def _on_position(self, msg) -> None:
        """One ``position`` sample: parse, order, gap rules, then :meth:`_sample`."""
        try:
            t_ns, x = parse_position(msg, self.joint)
        except BadInput as exc:
            self._refuse_position(exc.reason, exc.detail)
            return
        if not self._in_order(t_ns):
            return
        self._period_good += 1
        self.cycle.last_x = x          # a trajectory that comes while it waits starts here
        self._sim_clock.set(t_ns)
        # fed from the samples, the node clock is t_ns now: no clock read per sample
        rx = t_ns if self._sim_clock.active else self.get_clock().now().nanoseconds
        gap = self.cycle.arrived(rx, x)
        if gap is not None and not self.lockstep:
            self.gaps.add(gap)
        if self.lockstep and self._must_wait(t_ns):
            self._pending = (t_ns, x, msg.header.stamp)
            return
        self._sample(t_ns, x, msg.header.stamp)

    def _sample(self, t_ns: int, x: float, stamp) -> None:
        """update -> write: the cycle's output for the sample, published with its state."""
        cycle = self.cycle
        if cycle.safe_state:               # a latched fault (beyond the travel limits): ramp
            v = cycle.ramp(self.get_clock().now().nanoseconds)
        else:
            v = cycle.compute(t_ns, x, realtime=not self.lockstep)
        self._vmsg.data = self._last_answer = v
        self.pub_voltage.publish(self._vmsg)
        if cycle.status is NONE:           # the safe voltage: no sample of the law
            return
        self._rate.tick()
        if cycle.samples % self._state_every:   # ~/state thinned: no terms() dict
            return
        s = self._smsg
        s.header.stamp = stamp
        vals = array("d", cycle.ctrl.terms().values())
        vals.extend((x, cycle.x_d, cycle.x_d_dot, cycle.x_d_ddot,
                     1.0 if cycle.ctrl.enabled else 0.0, 1.0 if cycle.safe_state else 0.0,
                     NAN))                 # tick_late: no loop tick over topics
        s.position = vals
        self.pub_state.publish(s)

    def _in_order(self, t_ns: int) -> bool:
        """Whether the sample is the next one; repeats and stale stamps are answered here."""
        pend = self._pending
        if pend is not None:
            if t_ns == pend[0]:                # a copy of the sample waiting for its setpoint
                self.duplicates += 1
                return False
            if t_ns > pend[0]:                 # its setpoint will not come: do not stall
                self._pending = None
                self.unmatched += 1
                self._sample(*pend)
        last = self.cycle.last_t_ns
        if last is not None and t_ns <= last:
            if self.lockstep and t_ns == last:
                # lockstep: the plant sends sample 0 again when its answer may have been lost
                # (an endpoint that matched late); answer it again, without a new update
                self.duplicates += 1
                self._vmsg.data = self._last_answer
                self.pub_voltage.publish(self._vmsg)
                return False
            self._refuse_position("stamp not increasing", f"{t_ns} ns <= {last} ns")
            return False
        return True

    def _must_wait(self, t_ns: int) -> bool:
        """Lockstep: the sample's reference may still come (no trajectory yet, or a per-sample
        stream whose next point has not come), so the arrival order of the two topics never
        changes the result."""
        ref = self.cycle.ref
        if ref.empty:
            return True
        return self._stream and ref.last_point_ns is not None and t_ns > ref.last_point_ns

    def _refuse_position(self, reason: str, detail: str) -> None:
        self._period_bad += 1
        self._period_reason = reason
        self.bad_position(reason, detail)

    def _on_watchdog(self) -> None:
        """Real time over topics: no position for a while holds, then ramps (``cycle.watch``)."""
        v = self.cycle.watch(self.get_clock().now().nanoseconds)
        if v is not None:
            self._vmsg.data = v
            self.pub_voltage.publish(self._vmsg)

    # -- setpoints ------------------------------------------------------------------------------
    def _on_trajectory(self, traj) -> None:
        """A decoded trajectory for this joint: into the loop, or spliced in here."""
        if self.rt is not None:
            self.rt.loop.post(("setpoint", traj))
            return
        try:
            self.cycle.accept(traj)
        except Refused as exc:           # refused whole, the reference stays
            self.bad_setpoint(exc.reason, exc.detail)
            return
        pts = traj.points
        gap = self.cycle.ref.last_gap_ns
        # a stream of per-sample points: its last two points one sample apart (in one message
        # or across), or a first single point at stamp 0 (a lockstep stream's first tick)
        self._stream = (gap == self.period_ns) if gap is not None else (
            len(pts) == 1 and pts[0].t_ns == 0 and traj.start_ns == 0)
        pend = self._pending
        if self.lockstep and pend is not None and not self._must_wait(pend[0]):
            self._pending = None
            self._sample(*pend)

    # -- services -------------------------------------------------------------------------------
    def _srv_reset(self, request, response):
        response.message = self._in_loop("reset")
        if self.rt is not None:           # and the latched stalls, as PR2's reset_motors
            response.message += "; " + self.rt.health.reset()
        response.success = True
        self.get_logger().info("reset: " + response.message)
        return response

    def _srv_enable(self, request, response):
        response.message = self._in_loop("set_enabled", bool(request.data))
        response.success = True
        self.get_logger().info(response.message)
        return response

    # -- diagnostics and the end ------------------------------------------------------------------
    def _report(self):
        rt = self.rt
        st = (rt.loop.status() if rt is not None else None) or self.cycle.snapshot()
        per_joint = st if isinstance(st, tuple) else None
        if per_joint is not None:           # several joints: the report of the worst
            st = _worst(per_joint)
        good, bad, self._period_good, self._period_bad = (self._period_good, self._period_bad,
                                                          0, 0)
        if rt is not None:
            self._last_rate_ticks, prev = rt.loop.ticks, getattr(self, "_last_rate_ticks", 0)
            rate = (rt.loop.ticks - prev) / self.params["diagnostics_period"]
        else:
            rate = self._rate.rate()
        if rt is not None and rt.loop.finished.is_set():
            level, message = ERROR, f"real-time loop not running: {rt.loop.error or 'stopped'}"
        elif st.safe_state:
            level, message = ERROR, (f"safe state: {rt.loop.error}, ramping to the safe voltage"
                                     if rt is not None and rt.loop.error else
                                     "safe state: no position samples, ramping to the safe "
                                     "voltage")
        elif st.hold:
            level, message = WARN, "hold: position gap, last output held, adaptation frozen"
        elif bad > good:      # never OK while blind
            level, message = WARN, (f"most position samples refused ({bad} of {bad + good}): "
                                    f"{self._period_reason}")
        elif not st.user_enabled:
            level, message = WARN, "disabled: publishing the safe voltage"
        elif st.setpoint_stale:
            level, message = WARN, "setpoint stale: holding the last position"
        elif not st.has_samples:
            level, message = OK, "waiting for position samples"
        elif st.reference_empty:
            level, message = WARN, "no setpoint received yet"
        elif st.status is AT_GOAL or st.status == AT_GOAL:
            level, message = OK, "at goal"
        elif st.status == WAITING:
            level, message = OK, "waiting for the trajectory's start"
        else:
            level, message = OK, "running"
        if rt is not None:                # the loop's timing: latched stalls, a starving host
            level, message = merge_summary(level, message, *rt.health.summary())
        ph = st.integrator
        state = (("phi_hat", f"[{ph[0]:.6g}, {ph[1]:.6g}, {ph[2]:.6g}, {ph[3]:.6g}]")
                 if self.is_law else ("i_term", f"{ph[0]:.6g}"))
        values = [
            ("controller_type", self.params["controller_type"]),
            ("rate_hz", rate), ("samples", st.samples), ("saturated_samples", st.saturated),
            ("enabled", st.enabled), ("safe_state", st.safe_state),
            ("safe_state_entries", st.safe_entries), ("hold", st.hold),
            ("hold_episodes", st.hold_episodes),
            ("position_gap_p99_us", self.gaps.percentile_us(99)),
            ("position_gap_max_us", self.gaps.max_ns / 1000.0),
            ("bad_position", self.bad_position.total), ("bad_setpoint", self.bad_setpoint.total),
            ("rejects", dict(self.bad_position.counts, **{
                "setpoint " + k: n for k, n in self.bad_setpoint.counts.items()})),
            ("law_errors", st.update_errors), ("unmatched_setpoints", self.unmatched),
            ("repeated_samples", self.duplicates),
            ("stale_setpoint_samples", st.stale_samples),
            ("no_setpoint_samples", st.no_setpoint), ("callback_errors", self.callback_errors),
            ("trajectories", st.trajectories), ("reference", st.status),
            state,
            ("max_interval_s", self._rate.max_interval), ("late_samples", self._rate.late),
        ]
        if per_joint is not None:
            if level is not OK or message not in ("running", "at goal"):
                message = f"joint {self.joints[per_joint.index(st)]!r}: {message}"
            for j, s in zip(self.joints, per_joint):
                values += [(f"{j}.samples", s.samples), (f"{j}.safe_state", s.safe_state),
                           (f"{j}.hold", s.hold), (f"{j}.reference", s.status),
                           (f"{j}.integrator", "[" + ", ".join(f"{v:.6g}" for v in
                                                              s.integrator) + "]")]
        if rt is not None:
            values += rt.report_values()
        return level, message, values

    def destroy_node(self):
        if self.rt is not None:   # the loop first: it ramps the stage to the safe voltage
            self.rt.close()
        return super().destroy_node()


def _worst(statuses):
    """Of several joints' statuses, the one the report is about: the first in the safe state,
    else in a hold, else disabled, else stale, else the first."""
    for test in (lambda s: s.safe_state, lambda s: s.hold, lambda s: not s.user_enabled,
                 lambda s: s.setpoint_stale, lambda s: s.reference_empty):
        for s in statuses:
            if test(s):
                return s
    return statuses[0]


def build(**kwargs) -> list:
    """The controller and the nodes its stage driver holds parameters on (none over topics)."""
    node = ControllerNode(**kwargs)
    return [node] + node.companions


def main(args=None) -> int:
    """Entry point of ``robust_adaptive_controller``."""
    return run_main(build, NODE_NAME, args, schemas=[CONTROLLER, DAQMX])


if __name__ == "__main__":
    import sys
    sys.exit(main())

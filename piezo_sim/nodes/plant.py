"""``piezo_plant``: the simulated stage (:class:`piezo_sim.core.plant.Stage`) as a ROS 2 node.

    ros2 run piezo_control piezo_plant --ros-args --params-file config/paper.yaml

Publishes ``position`` (one joint, ``joint_name``), ``~/ground_truth`` (the true state as a
named vector), ``~/done`` (latched, true once ``steps`` samples were made), ``/clock`` (lockstep)
and ``/diagnostics``; subscribes ``voltage``; ``~/reset`` puts the stage back to rest. In real
time a steady timer samples on a grid of the node clock and every command takes effect at the
instant it arrived (a piecewise zero-order hold); commands missing for ``command_timeout * fs``
published samples ramp the stage to ``safe_voltage``. In lockstep the plant is the clock: it
publishes sample ``k`` and steps only once the controller's one answer has come, so the run
is the in-process loop float for float. Bad commands are ignored or clamped and counted.
``doc/nodes.md`` ("piezo_plant") states the protocol and its guarantees; the physics is all in
``Stage``.
"""

from __future__ import annotations

import math
import time
from collections import deque

from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64
from std_srvs.srv import Trigger

from piezo_control.ros.clock import SimClockFeed, steady_clock
from piezo_control.ros.diagnostics import (ERROR, OK, WARN, Diagnostics, LatencyHistogram,
                                           RateMeter, Rejects, guarded, guarded_service)
from piezo_control.ros.parameters import SchemaParameters, StartupError
from piezo_control.ros.process import TEARDOWN_S, main as run_main
from piezo_control.ros.qos import OBSERVE_DEPTH, latched_qos, loop_qos, observe_qos
from piezo_control.core.timebase import seconds, set_stamp
from piezo_control.ros.realtime import apply_realtime
from piezo_sim.core.hold import CommandDelay
from piezo_sim.core.plant import Stage
from piezo_sim.core.schema import GROUND_TRUTH_NAMES, PLANT, STAGE_NAMES, stage_from

NODE_NAME = "piezo_plant"
LOCKSTEP_SETTLE_S = 0.5      # after the loop is connected, before sample 0 (endpoint matching)
GATE_PERIOD_S = 0.02
RESEND_S = 1.0               # lockstep: sample 0 unanswered this long -> /clock and position again
EXIT_DELAY_S = 0.5           # exit_when_done: ~/done and the last report leave before the exit
QUIET_S = 1.0                # after a resend: answers to the duplicates are let pass this long


class PlantNode(Node):
    """The simulated stage node (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.params = SchemaParameters(self, PLANT, apply=self._apply)
        v = self.params.values
        self.joint = v["joint_name"]
        self.stage = Stage(stage_from(v))
        self.period_ns = self.stage.period_ns
        self.T = seconds(self.period_ns)
        self.lockstep = v["lockstep"]
        self.steps = v["steps"]
        self.exit_when_done = v["exit_when_done"]
        self._delay = CommandDelay(v["command_delay_samples"], self.T)
        self._pending_stage = None
        self._reset_requested = False
        self._offset_ns = 0            # stamps keep increasing across ~/reset
        self.samples = 0               # samples published since start (and since a reset: k)
        self._k = 0
        self._v_hold = 0.0             # last finite command
        self._applied = 0.0            # real time: what the stage gets (ramps on timeout)
        self._cmd_rx = None            # real time: a command has been received (node clock)
        self._arrivals = deque()       # real time: (arrival ns, value) not yet integrated
        self._unanswered = 0           # samples published since the last command
        self._timeout_samples = max(1, math.ceil(v["command_timeout"] * v["fs"] - 1e-9))
        self._timed_out = False
        self._episode_samples = 0
        self.timeouts = 0
        self._truth_every = 1 if self.lockstep else max(
            1, round(v["fs"] / v["ground_truth_publish_rate"]))
        self.commands = 0
        self.clamped = 0
        self.unexpected = 0
        self.bad_command = Rejects(self, "voltage")
        self._phase = "gate" if self.lockstep else "run"
        self._sent_at = None
        self._waiting_error = False
        self.lockstep_errors = 0
        self._gate_since = None
        self._first_pending = self.lockstep   # sample 0 of the run not answered yet
        self.resends = 0
        self._quiet_timer = None
        self._run_start = None         # wall time of sample 0 (lockstep) / the first tick
        self._run_end = None
        self._rate = RateMeter(self.T)
        self._grid_ns = 0              # real time: stamp of sample 0 (node clock)
        self._stage_k = 0              # real time: samples since then (grid index)
        self.missed_ticks = 0
        # real time: arrival of the first command after each sample, minus the sample's stamp
        self.latency = LatencyHistogram()
        self.missed_commands = 0      # samples after which no command came before the next
        self._awaiting = None         # when the sample still waiting for a command went out

        qos = loop_qos(v["qos_reliability"], v["qos_depth"])
        self.pub_position = self.create_publisher(
            JointState, "position", loop_qos(v["qos_reliability"], v["qos_depth"], self.lockstep))
        self.pub_truth = self.create_publisher(
            JointState, "~/ground_truth",
            observe_qos(max(OBSERVE_DEPTH, v["qos_depth"]), self.lockstep))
        self.pub_done = self.create_publisher(Bool, "~/done", latched_qos())
        self.pub_clock = (self.create_publisher(Clock, "/clock", loop_qos("reliable", 10))
                          if self.lockstep else None)
        self._sim_clock = SimClockFeed(self, active=self.lockstep)   # lockstep: we are the clock
        self._pmsg = JointState()
        self._pmsg.name = [self.joint]
        self._gmsg = JointState()
        self._gmsg.name = list(GROUND_TRUTH_NAMES)
        self._cmsg = Clock()
        self.sub_voltage = self.create_subscription(Float64, "voltage",
                                                    guarded(self, self._on_voltage), qos)
        self.create_service(Trigger, "~/reset", guarded_service(self, self._srv_reset))
        self._observer_ready = not (self.lockstep and v["lockstep_wait_for"])
        if not self._observer_ready:   # lockstep_wait_for: its latched Bool opens the gate
            try:
                self.create_subscription(Bool, v["lockstep_wait_for"], self._on_observer,
                                         latched_qos())
            except Exception as exc:  # rclpy raises several types for an invalid name
                raise StartupError(f"invalid parameter lockstep_wait_for="
                                   f"{v['lockstep_wait_for']!r}: "
                                   f"{str(exc).splitlines()[0].rstrip(':')}") from None
        self.pub_done.publish(Bool(data=False))
        if self.lockstep:
            self._timer = self.create_timer(GATE_PERIOD_S, guarded(self, self._on_gate),
                                            clock=steady_clock())
            self._watch = self.create_timer(0.1, guarded(self, self._on_lockstep_watch),
                                            clock=steady_clock())
        else:
            self._timer = self.create_timer(self.T, guarded(self, self._on_tick),
                                            clock=steady_clock())
        self.diagnostics = Diagnostics(self, v["diagnostics_period"], self.joint, self._report)
        if not self.lockstep:
            apply_realtime(self.get_logger(), v["thread_priority"], v["cpu_affinity"])
        self.get_logger().info(
            f"ready: joint '{self.joint}', {'lockstep' if self.lockstep else 'real time'} at "
            f"{v['fs']:g} Hz" + (f", {self.steps} steps" if self.steps else ""))

    # -- parameters ---------------------------------------------------------------------------
    def _apply(self, values: dict, changed: dict) -> None:
        if any(n in STAGE_NAMES for n in changed):
            self._pending_stage = stage_from(values)
            self.get_logger().info(
                "stage parameters accepted: they take effect at the next ~/reset ("
                + ", ".join(f"{k}={v!r}" for k, v in changed.items() if k in STAGE_NAMES) + ")")

    # -- publishing ---------------------------------------------------------------------------
    def _publish_sample(self, t_ns: int, now_ns: int = 0) -> None:
        """Measure the stage and publish the sample (then, in lockstep, /clock), then the
        ground truth: the controller's input first, the rest while it computes."""
        stage = self.stage
        clock = self.pub_clock
        if clock is not None:
            self._sim_clock.set(t_ns)      # this node's own clock, without a /clock round trip
            set_stamp(self._cmsg.clock, t_ns)
        y = stage.measure()
        p = self._pmsg
        set_stamp(p.header.stamp, t_ns)
        p.position = [y]
        if not self.lockstep:
            if self._awaiting is not None:    # no command came between the last sample and this
                self.missed_commands += 1
                self._unanswered += 1
            self._awaiting = now_ns           # the acquisition instant
        self.pub_position.publish(p)
        if clock is not None:
            clock.publish(self._cmsg)
        if self._k % self._truth_every == 0:
            g = self._gmsg
            g.header.stamp = p.header.stamp
            g.position = stage.ground_truth_values(y)
            self.pub_truth.publish(g)
        self.samples += 1
        self._k += 1
        self._rate.tick()

    def _finish(self) -> None:
        self._phase = "done"
        self._run_end = time.monotonic()
        self.pub_done.publish(Bool(data=True))
        wall = self._run_end - (self._run_start or self._run_end)
        self.get_logger().info(
            f"{self.samples} samples done (steps={self.steps}) in {wall:.3f} s wall"
            + (f", {self.samples / wall:.0f} samples/s" if wall > 0 else ""))
        self.diagnostics.publish()
        if self.exit_when_done:   # a finite run is over: so is the process, with code 0
            self._exit_timer = self.create_timer(
                EXIT_DELAY_S, guarded(self, self._end_process), clock=steady_clock())

    def _end_process(self) -> None:
        self._exit_timer.cancel()
        self.get_logger().info("exit_when_done: ending the process")
        self.context.try_shutdown()

    # -- commands -----------------------------------------------------------------------------
    def _command(self, value: float) -> float:
        """A received command as the value to use (non-finite -> previous; counted)."""
        self.commands += 1
        if not math.isfinite(value):
            self.bad_command("non-finite voltage", repr(value))
            return self._v_hold
        if not self.stage.params.amp_v_min <= value <= self.stage.params.amp_v_max:
            self.clamped += 1
        self._v_hold = value
        return value

    def _on_voltage(self, msg) -> None:
        v = self._command(float(msg.data))
        if not self.lockstep:
            now = self.get_clock().now().nanoseconds
            self._arrivals.append((now, v))   # takes effect at this instant (next tick)
            self._cmd_rx = now
            self._unanswered = 0
            if self._awaiting is not None:
                # the first command since the last sample: taken as its answer (see the docstring)
                self.latency.add(now - self._awaiting)
                self._awaiting = None
            return
        if self._phase != "wait":
            self.unexpected += 1
            return
        if self._waiting_error:
            self._waiting_error = False
            self.get_logger().info("lockstep: the command arrived, continuing")
        if self._first_pending:
            self._first_pending = False
            if self.resends:
                # the controller answers each copy of sample 0: let the extra answers pass by
                # before sample 1 goes out, so that none of them is taken for its answer
                self._phase = "quiet"
                self._quiet_timer = self.create_timer(
                    QUIET_S, guarded(self, lambda: self._end_quiet(v)), clock=steady_clock())
                return
        self._phase = "step"
        self._advance(v)

    def _end_quiet(self, v: float) -> None:
        self.destroy_timer(self._quiet_timer)
        self._quiet_timer = None
        self._phase = "step"
        self._advance(v)

    def _advance(self, v: float) -> None:
        """Lockstep: the answer to the last sample is here; step and publish the next one."""
        if self._reset_requested:
            self._do_reset()
        else:
            self._delay.step(self.stage, v)
        if self.steps and self.samples >= self.steps:
            self._finish()
            return
        self._send_lockstep()

    def _send_lockstep(self) -> None:
        self._phase = "wait"
        self._sent_at = time.monotonic()
        if self._run_start is None:
            self._run_start = self._sent_at
        self._publish_sample(self._offset_ns + self.stage.t_ns)

    # -- lockstep start and watch -------------------------------------------------------------
    def _on_observer(self, msg) -> None:
        self._observer_ready = self._observer_ready or bool(msg.data)

    def _loop_connected(self) -> bool:
        if not self._observer_ready:
            return False
        if self.pub_position.get_subscription_count() < 1:
            return False
        if self.sub_voltage.get_publisher_count() < 1:
            return False
        if self.count_publishers("setpoint") < 1 or self.count_subscribers("setpoint") < 1:
            return False
        me = (self.get_name(), self.get_namespace())
        others = [i for i in self.get_subscriptions_info_by_topic(self.pub_clock.topic_name)
                  if (i.node_name, i.node_namespace) != me]
        return len(others) >= 1

    def _on_gate(self) -> None:
        if self._phase != "gate":
            return
        now = time.monotonic()
        if not self._loop_connected():
            self._gate_since = None
            return
        if self._gate_since is None:
            self._gate_since = now
            return
        if now - self._gate_since < LOCKSTEP_SETTLE_S:
            return
        self.destroy_timer(self._timer)
        self._timer = None
        self.get_logger().info("lockstep: loop connected, starting")
        if self.steps and self.samples >= self.steps:
            self._finish()
            return
        self._send_lockstep()

    def _on_lockstep_watch(self) -> None:
        if self._phase != "wait" or self._sent_at is None:
            return
        waited = time.monotonic() - self._sent_at
        if self._first_pending and waited > RESEND_S * (self.resends + 1):
            # an endpoint that matched late missed sample 0 (discovery can lag by seconds):
            # send /clock and position again; the controller answers a repeated stamp again
            self.resends += 1
            self.get_logger().warning(
                f"lockstep: sample 0 unanswered after {waited:.1f} s: sending it again")
            if self.pub_clock is not None:
                self.pub_clock.publish(self._cmsg)
            self.pub_position.publish(self._pmsg)
        if waited > self.params["lockstep_timeout"] and not self._waiting_error:
            self._waiting_error = True
            self.lockstep_errors += 1
            self.get_logger().error(
                f"lockstep: no command for sample {self._k - 1} "
                f"(t = {seconds(self._offset_ns + self.stage.t_ns):.6f} s) after {waited:.1f} s; "
                "still waiting")
            self.diagnostics.publish()

    # -- real time ----------------------------------------------------------------------------
    def _on_tick(self) -> None:
        if self._phase == "done":
            return
        if self._run_start is None:
            self._run_start = time.monotonic()
        now = self.get_clock().now().nanoseconds
        if self._reset_requested:
            self._do_reset()
        if self._k == 0:
            self._grid_ns = now            # sample instants: grid_ns + k T (a DAQ's clock)
            n = 0
        else:
            # the sample due now on the grid; ticks the timer missed are integrated with the
            # command held (ZOH), so the stage's time and the stamps stay T apart
            n = max(1, (now - self._grid_ns) // self.period_ns - self._stage_k)
            if n > 1:
                self.missed_ticks += n - 1
        start = self._grid_ns + self._stage_k * self.period_ns
        for _ in range(n):
            self._step_interval(start, start + self.period_ns)
            start += self.period_ns
        self._stage_k += n
        self._publish_sample(start, now)
        if self.steps and self.samples >= self.steps:
            self._finish()

    def _step_interval(self, start: int, end: int) -> None:
        """Real time: ``[start, end)`` with each command from its arrival on, or a ramp."""
        arr = self._arrivals
        if arr and arr[0][0] < end:
            switches = []
            while arr and arr[0][0] < end:
                a, v = arr.popleft()
                switches.append((seconds(a - start) if a > start else 0.0, v))
            self.stage.step_piecewise(self._applied, switches)
            self._applied = switches[-1][1]
            if self._timed_out:
                self._timed_out = False
                if self._episode_samples:     # an episode that began after a command
                    self.get_logger().info(
                        f"commands are back after {self._episode_samples} samples without "
                        f"one: following them again (command timeout {self.timeouts})")
                self._episode_samples = 0
            return
        if self._unanswered >= self._timeout_samples or self._cmd_rx is None:
            if not self._timed_out:
                self._timed_out = True
                if self._cmd_rx is not None:
                    self._episode_samples = self._unanswered
                    self.timeouts += 1
                    self.get_logger().warning(
                        f"command timeout {self.timeouts}: no command for {self._unanswered} "
                        f"samples published: ramping to {self.params['safe_voltage']:g} V at "
                        f"{self.params['safe_ramp_rate']:g} V/s")
            a, s = self._applied, self.params["safe_voltage"]
            step = self.params["safe_ramp_rate"] * self.T
            self._applied = min(a + step, s) if a < s else max(a - step, s)
            self._episode_samples = self._unanswered if self._episode_samples else 0
        self.stage.step(self._applied)

    # -- reset --------------------------------------------------------------------------------
    def _do_reset(self) -> None:
        self._reset_requested = False
        self._awaiting = None
        self._offset_ns += self.stage.t_ns + self.period_ns
        if self._pending_stage is not None:
            self.stage = Stage(self._pending_stage)
            self._pending_stage = None
        else:
            self.stage.reset()
        self._k = 0
        self._stage_k = 0
        self._delay = CommandDelay(self.params["command_delay_samples"], self.T)
        self._applied = 0.0
        self._arrivals.clear()

    def _srv_reset(self, request, response):
        if self.lockstep and self._phase == "wait":
            self._reset_requested = True    # at the next answer: the sample in flight is kept
            response.message = "reset at the next sample"
        elif self.lockstep:
            self._do_reset()
            response.message = "reset"
        else:
            self._reset_requested = True    # at the next tick
            response.message = "reset at the next tick"
        response.success = True
        self.get_logger().info("~/reset: " + response.message)
        return response

    # -- diagnostics --------------------------------------------------------------------------
    def _report(self):
        rate = self._rate.rate()
        waiting = (time.monotonic() - self._sent_at
                   if self.lockstep and self._phase == "wait" and self._sent_at else 0.0)
        if self._waiting_error:
            level, message = ERROR, f"lockstep: no command for {waiting:.1f} s"
        elif self._timed_out and self._cmd_rx is not None:
            level, message = WARN, "command timeout: ramping to the safe voltage"
        elif self._phase == "gate":
            level, message = OK, "lockstep: waiting for the loop to connect"
        elif self._phase == "done":
            level, message = OK, f"done: {self.samples} samples"
        elif not self.lockstep and self._cmd_rx is None:
            level, message = WARN, "no command received yet"
        else:
            level, message = OK, "running"
        run = ((self._run_end or time.monotonic()) - self._run_start) if self._run_start else 0.0
        return level, message, [
            ("mode", "lockstep" if self.lockstep else "real time"),
            ("run_wall_s", run), ("samples_per_second", self.samples / run if run > 0 else 0.0),
            ("rate_hz", rate), ("samples", self.samples),
            ("t_s", seconds(self._offset_ns + self.stage.t_ns)),
            ("deadline_misses", self._rate.late), ("max_interval_s", self._rate.max_interval),
            ("missed_ticks", self.missed_ticks),
            ("commands", self.commands), ("bad_commands", self.bad_command.total),
            ("clamped_commands", self.clamped), ("unexpected_commands", self.unexpected),
            ("command_timeouts", self.timeouts), ("lockstep_wait_s", waiting),
            ("unanswered_samples", self._unanswered),
            ("command_timeout_samples", self._timeout_samples),
            ("commands_before_next_sample", self.latency.n),
            ("samples_without_command", self.missed_commands),
            ("command_latency_p50_us", self.latency.percentile_us(50)),
            ("command_latency_p99_us", self.latency.percentile_us(99)),
            ("command_latency_max_us", self.latency.max_ns / 1000.0),
            ("lockstep_errors", self.lockstep_errors), ("sample0_resends", self.resends),
            ("callback_errors", self.callback_errors),
            ("applied_voltage", self._applied if not self.lockstep else self._v_hold),
        ]

    def exit_report(self) -> str | None:
        """One line for the exit: the real-time timer's statistics."""
        if self.lockstep or self._rate.count < 2:
            return None
        return (f"timer: {self._rate.count} ticks, {self._rate.late} late (> 1.5 periods, "
                f"{100.0 * self._rate.late / (self._rate.count - 1):.1f} %), max interval "
                f"{self._rate.max_interval * 1e3:.2f} ms, {self.missed_ticks} sample periods "
                "integrated without a tick")


def main(args=None) -> int:
    """Entry point of ``piezo_plant``."""
    return run_main(PlantNode, NODE_NAME, args, schemas=[PLANT], teardown_timeout=TEARDOWN_S)


if __name__ == "__main__":
    import sys
    sys.exit(main())

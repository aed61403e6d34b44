"""``trajectory_publisher``: streams the quintic trajectory's setpoints, a point per sample.

    ros2 run piezo_control trajectory_publisher --ros-args --params-file config/paper.yaml
    python -m piezo_control.nodes.trajectory --ros-args --params-file config/paper.yaml

Publishes ``setpoint`` (trajectory_msgs/JointTrajectory; each point's ``positions``,
``velocities``, ``accelerations`` = x_d, x_d_dot, x_d_ddot, for the time ``header.stamp +
time_from_start``: one point with ``time_from_start`` 0 in real time, several in lockstep when
they are sent ahead) and ``/diagnostics``. The values come from
:meth:`piezo_control.core.trajectory.Trajectory.sample`; no trajectory mathematics lives here.

* Real time (``use_sim_time: false``): a timer at ``fs`` publishes ``sample(now - origin)``
  stamped ``now``; ``origin`` is the node's start (or the last ``~/restart``).
* Lockstep (``use_sim_time: true``): on each ``/clock`` message (its own reliable subscription,
  not the time source's best-effort one, which is detached: this one sets the node clock) the
  point for that time is published, stamped with it;
  ``origin`` is 0 so the point for ``t_k`` is ``sample(seconds(t_k))``, bit for bit the value the
  in-process loop uses. With ``lead_samples = L`` > 0 the points for ``t_k + T .. t_k + L T``
  (``T = 1/fs``) are out too: on the first tick all of them, then on ticks of the ``T`` grid
  the new ones, ``points_per_message = N`` at a time in one message (every ``N`` ticks; N = 1:
  the one point ``t_k + L T`` on each tick). The controller then holds sample ``k``'s setpoint
  before the sample comes, the step is only the plant-controller round trip, and with ``N``
  > 1 the controller takes a setpoint message only every ``N`` samples (BENCHMARKS.md, "What
  that buys"). A tick off that grid, repeated (the plant's resent sample 0: a late reader may
  have missed the points) or going back publishes its own point and the next ``L`` again, in
  one message (``timebase.lead_stamps``). The last points of a run (``L`` to ``L - N + 1``,
  ``timebase.lead_points_out``) are for samples that never come.
* ``~/restart`` (std_srvs/Trigger): the trajectory starts again from the current time (lockstep
  with a lead: from the first point not yet published; those already out stay).
* ``~/origin`` (builtin_interfaces/Time, latched): the time origin of the trajectory in force,
  published at start and on every ``~/restart`` (the Trigger reply's text is for people).
* Parameter changes are validated like every node's; a new trajectory takes effect at the next
  ``~/restart`` (switching in the middle of a move would make the setpoint jump).
"""

from __future__ import annotations

from builtin_interfaces.msg import Time
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from piezo_control.ros.support import (OK, WARN, Diagnostics, RateMeter, SchemaParameters,
                                       SimClockFeed, guarded, latched_qos, loop_qos,
                                       main as run_main, steady_clock)
from piezo_control.core.schemas import TRAJECTORY, TRAJECTORY_NAMES
from piezo_control.core.timebase import lead_stamps, period_ns, seconds, set_stamp, stamp_ns

NODE_NAME = "trajectory_publisher"


class TrajectoryNode(Node):
    """The trajectory publisher (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.params = SchemaParameters(self, TRAJECTORY, apply=self._apply)
        v = self.params.values
        self.joint = v["joint_name"]
        self.traj = TRAJECTORY.build(v)
        self._next_traj = None
        self.sync = bool(self.get_parameter("use_sim_time").value)
        self.period_ns = period_ns(v["fs"])
        self._rate = RateMeter(seconds(self.period_ns))
        self.published = 0             # points
        self.messages = 0
        self._last_clock_ns = None
        self.lead = v["lead_samples"]
        self.batch = v["points_per_message"]
        self._next_ns = None           # lockstep: stamp of the first point not yet published

        self.pub = self.create_publisher(
            JointTrajectory, "setpoint",
            loop_qos(v["qos_reliability"], v["qos_depth"], durable=self.sync,
                     samples_per_message=self.batch))
        self._msg = JointTrajectory()          # one point (real time, and single points)
        self._msg.joint_names = [self.joint]
        self._point = JointTrajectoryPoint()
        self._msg.points = [self._point]
        self._batch_msg = JointTrajectory()    # several points sent ahead (lockstep)
        self._batch_msg.joint_names = [self.joint]
        if self.sync:
            self.origin_ns = 0
            clock_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                                   reliability=ReliabilityPolicy.RELIABLE,
                                   durability=DurabilityPolicy.VOLATILE)
            self.create_subscription(Clock, "/clock", guarded(self, self._on_clock), clock_qos)
            # this subscription moves the node clock too: rclpy's time source would take every
            # /clock a second time (best effort, another callback per step)
            self._sim_clock = SimClockFeed(self)
            self._timer = None
        else:
            self.origin_ns = self.get_clock().now().nanoseconds
            # steady timer: ticks even if a user sets use_sim_time later; stamps use the clock
            self._timer = self.create_timer(seconds(self.period_ns), guarded(self, self._on_tick),
                                            clock=steady_clock())
        self.create_service(Trigger, "~/restart", guarded(self, self._srv_restart))
        self.pub_origin = self.create_publisher(Time, "~/origin", latched_qos())
        self._publish_origin()
        self.diagnostics = Diagnostics(self, v["diagnostics_period"], self.joint, self._report)
        mode = "on /clock" if self.sync else f"{v['fs']:g} Hz timer"
        self.get_logger().info(
            f"ready: joint '{self.joint}', {self.traj.duration:g} s trajectory, {mode}")

    def _apply(self, values: dict, changed: dict) -> None:
        if any(n in TRAJECTORY_NAMES for n in changed):
            self._next_traj = TRAJECTORY.build(values)
            self.get_logger().info("new trajectory accepted: it takes effect at ~/restart")

    def _fill(self, p, t_ns: int) -> None:
        """Point ``p`` = the trajectory at ``t_ns`` (trajectory time ``t_ns - origin``)."""
        x, v, a = self.traj.sample(seconds(t_ns - self.origin_ns))
        p.positions = [x]
        p.velocities = [v]
        p.accelerations = [a]

    def publish_at(self, t_ns: int) -> None:
        """Publish the point for ``t_ns``, stamped ``t_ns`` (one message, one point, reused)."""
        set_stamp(self._msg.header.stamp, t_ns)
        self._fill(self._point, t_ns)
        self._send(self._msg, 1)

    def publish_points(self, stamps: list) -> None:
        """Publish the points for ``stamps`` in one message, stamped with the first: point ``i``
        has ``time_from_start = stamps[i] - stamps[0]``."""
        if len(stamps) == 1:
            self.publish_at(stamps[0])
            return
        m, t0 = self._batch_msg, stamps[0]
        set_stamp(m.header.stamp, t0)
        points = [JointTrajectoryPoint() for _ in stamps]
        for p, t in zip(points, stamps):
            self._fill(p, t)
            set_stamp(p.time_from_start, t - t0)
        m.points = points
        self._send(m, len(points))

    def _send(self, msg, n: int) -> None:
        self.pub.publish(msg)
        self.published += n
        self.messages += 1
        self._rate.tick()

    def _on_clock(self, msg) -> None:
        t_ns = stamp_ns(msg.clock)
        self._sim_clock.set(t_ns)
        stamps, self._next_ns = lead_stamps(t_ns, self._last_clock_ns, self._next_ns,
                                            self.period_ns, self.lead, self.batch)
        self._last_clock_ns = t_ns
        if stamps:
            self.publish_points(stamps)

    def _on_tick(self) -> None:
        self.publish_at(self.get_clock().now().nanoseconds)

    def _srv_restart(self, request, response):
        if self._next_traj is not None:
            self.traj, self._next_traj = self._next_traj, None
        if self.sync:   # points already out for later ticks stay: start after them
            now = 0 if self._next_ns is None else self._next_ns - self.period_ns
        else:
            now = self.get_clock().now().nanoseconds
        self.origin_ns = now
        self._publish_origin()
        response.success = True
        response.message = f"restarted at t = {seconds(now):.9f} s ({self.traj.duration:g} s)"
        self.get_logger().info(response.message)
        return response

    def _publish_origin(self) -> None:
        """``~/origin`` (latched): the time origin of the trajectory in force."""
        msg = Time()
        set_stamp(msg, self.origin_ns)
        self.pub_origin.publish(msg)

    def _report(self):
        rate = self._rate.rate()
        level, message = OK, "publishing"
        if self.published == 0:
            level, message = (OK, "waiting for /clock") if self.sync else (WARN, "not publishing")
        return level, message, [
            ("rate_hz", rate), ("published", self.published),
            ("max_interval_s", self._rate.max_interval), ("late_ticks", self._rate.late),
            ("pending_new_trajectory", self._next_traj is not None),
            ("messages", self.messages), ("lead_samples", self.lead),
            ("points_per_message", self.batch),
            ("callback_errors", self.callback_errors),
        ]


def main(args=None) -> int:
    """Entry point of ``trajectory_publisher``."""
    return run_main(TrajectoryNode, NODE_NAME, args)


if __name__ == "__main__":
    import sys
    sys.exit(main())

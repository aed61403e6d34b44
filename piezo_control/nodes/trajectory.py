"""``trajectory_publisher``: sends the quintic trajectory as a planner does, as its knots.

    ros2 run piezo_control trajectory_publisher --ros-args --params-file config/paper.yaml

Publishes ``setpoint`` (trajectory_msgs/JointTrajectory), the latched ``~/origin``
(builtin_interfaces/Time: the origin of the trajectory in force) and ``/diagnostics``; the values
come from :class:`piezo_control.core.trajectory.Trajectory`. In real time it sends the
trajectory's knots, stamped with its origin, once (or in blocks of cycles, one block ahead),
from when its first reader matches (``autostart: false``: from its first ``~/restart``),
latched, and again whenever a new reader matches (rclpy's publisher ``matched`` event): the
controller's reader is volatile (joint_trajectory_controller's QoS, so that planners with
rclpy's default QoS match it without a warning) and gets no history, and the same message again
changes nothing in the reference in force (its points are spliced where they already are); in
lockstep it sends on each ``/clock`` the stamped point for that sample (and ``lead_samples``
ahead), the dense case of the same rules. ``~/restart`` starts the trajectory again; a new
trajectory set by parameters takes effect there. With ``joints`` (a controller of several
joints) every message names them all, each with the same points. ``doc/setpoints.md`` states
the rules.
"""

from __future__ import annotations

from collections import deque

from builtin_interfaces.msg import Time
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from piezo_control.core.joint_trajectory import KnotBlocks
from piezo_control.core.schemas import TRAJECTORY, TRAJECTORY_NAMES
from piezo_control.core.timebase import lead_stamps, period_ns, seconds, set_stamp, stamp_ns
from piezo_control.interfaces import names
from piezo_control.ros.clock import SimClockFeed, steady_clock
from piezo_control.ros.diagnostics import (OK, WARN, Diagnostics, RateMeter, guarded,
                                           guarded_service)
from piezo_control.ros.parameters import SchemaParameters
from piezo_control.ros.process import TEARDOWN_S, main as run_main
from piezo_control.ros.qos import latched_qos, loop_qos

NODE_NAME = "trajectory_publisher"
MAX_POINTS = 1000        # real time: points in one message (the whole run, or a block of cycles)
POLL_S = 0.02            # real time: how often the next block and the first subscriber are seen
BLOCKS_PER_POLL = 2      # real time: bounded work per poll (cycles shorter than it fall behind)


class TrajectoryNode(Node):
    """The trajectory publisher (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.params = SchemaParameters(self, TRAJECTORY, apply=self._apply)
        v = self.params.values
        self.joint = v["joint_name"]
        # the joints of one message: each the same points (a controller of several joints)
        self.joints = list(TRAJECTORY.joints(v))
        self.traj = TRAJECTORY.build(v)
        self._next_traj = None
        self.lockstep = bool(self.get_parameter("use_sim_time").value)
        self.period_ns = period_ns(v["fs"])
        self._rate = RateMeter(seconds(self.period_ns))
        self.published = 0             # points
        self.messages = 0
        self.resent = 0                # real time: times the knots in force went out again
        self._last_clock_ns = None
        self.lead = v["lead_samples"]
        self.batch = v["points_per_message"]
        self._next_ns = None           # lockstep: stamp of the first point not yet published
        self._blocks = None            # real time: the knots not sent yet (KnotBlocks)
        # real time: the first reader starts the run, or (autostart false) only ~/restart does
        self._waiting_subscriber = not self.lockstep and v["autostart"]
        self._in_force = deque(maxlen=2)   # real time: the last knot messages sent (stamp, points)
        self._readers = 0                  # real time: readers matched when they were sent

        # real time: the knots go out once (or a block ahead), so they are latched: a
        # transient-local reader that joins later (a recorder) gets the trajectory in force from
        # the history, a volatile one (a controller) when it is sent again at its match
        self.pub = self.create_publisher(
            JointTrajectory, names.SETPOINT,
            loop_qos(v["qos_reliability"], v["qos_depth"], durable=True,
                     samples_per_message=self.batch) if self.lockstep
            else latched_qos(max(2, v["qos_depth"])),
            event_callbacks=None if self.lockstep else PublisherEventCallbacks(
                matched=guarded(self, self._on_matched)))
        self.pub_origin = self.create_publisher(Time, names.private(names.ORIGIN), latched_qos())
        self._msg = JointTrajectory()          # one point (lockstep, single points)
        self._msg.joint_names = list(self.joints)
        self._point = JointTrajectoryPoint()
        self._msg.points = [self._point]
        self._batch_msg = JointTrajectory()    # several points in one message
        self._batch_msg.joint_names = list(self.joints)
        if self.lockstep:
            self.origin_ns = 0
            clock_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                                   reliability=ReliabilityPolicy.RELIABLE,
                                   durability=DurabilityPolicy.VOLATILE)
            self.create_subscription(Clock, names.CLOCK, guarded(self, self._on_clock),
                                     clock_qos)
            # this subscription moves the node clock too: rclpy's time source would take every
            # /clock a second time (best effort, another callback per step)
            self._sim_clock = SimClockFeed(self)
            self._timer = None
            self._publish_origin()
        else:
            self.origin_ns = None      # set when the first subscriber is there
            # steady timer: ticks even if a user sets use_sim_time later; stamps use the clock
            self._timer = self.create_timer(POLL_S, guarded(self, self._on_poll),
                                            clock=steady_clock())
        self.create_service(Trigger, names.private(names.RESTART),
                            guarded_service(self, self._srv_restart))
        self.diagnostics = Diagnostics(self, v["diagnostics_period"], self.joint, self._report)
        mode = "on /clock" if self.lockstep else "knots"
        self.get_logger().info(
            f"ready: {self._joints_text()}, {self.traj.duration:g} s trajectory, {mode}")

    def _joints_text(self) -> str:
        return (f"joint '{self.joint}'" if len(self.joints) == 1
                else f"joints {self.joints}, each the same points")

    def _apply(self, values: dict, changed: dict) -> None:
        if any(n in TRAJECTORY_NAMES for n in changed):
            self._next_traj = TRAJECTORY.build(values)
            self.get_logger().info("new trajectory accepted: it takes effect at ~/restart")

    def _publish_origin(self) -> None:
        t = Time()
        set_stamp(t, self.origin_ns)
        self.pub_origin.publish(t)

    # -- real time: the knots -------------------------------------------------------------------
    def _start_knots(self, now_ns: int) -> None:
        """The run as messages of whole cycles: all in one if it has at most MAX_POINTS knots,
        else blocks, each built when it is sent (a run of a million cycles costs one block)."""
        self._blocks = KnotBlocks(self.traj, MAX_POINTS, BLOCKS_PER_POLL)
        self._in_force.clear()
        self._readers = self.pub.get_subscription_count()
        self.origin_ns = now_ns
        self._publish_origin()
        start, points = self._blocks.first()
        self._send_knots(now_ns + start, points)
        self._send_due(now_ns)

    def _send_due(self, now_ns: int) -> None:
        for start, points in self._blocks.due(now_ns - self.origin_ns):
            self._send_knots(self.origin_ns + start, points)

    def _on_matched(self, info) -> None:
        """A reader more than when the knots went out: the messages in force again (the
        newest two: the block running and the one sent ahead of it)."""
        more = info.current_count > self._readers
        self._readers = info.current_count
        if more and self._blocks is not None:
            self.resent += 1
            for stamp_ns_, points in list(self._in_force):
                self._send_knots(stamp_ns_, points)

    def _send_knots(self, stamp_ns_: int, points) -> None:
        self._in_force.append((stamp_ns_, points))
        m = self._batch_msg
        set_stamp(m.header.stamp, stamp_ns_)
        msg_points = []
        n = len(self.joints)
        for p in points:
            q = JointTrajectoryPoint()
            q.positions = [p.x] * n
            q.velocities = [p.v] * n
            q.accelerations = [p.a] * n
            set_stamp(q.time_from_start, p.t_ns)
            msg_points.append(q)
        m.points = msg_points
        self._send(m, len(msg_points))

    def _on_poll(self) -> None:
        now = self.get_clock().now().nanoseconds
        if self._waiting_subscriber:
            if self.pub.get_subscription_count() == 0:
                return
            self._waiting_subscriber = False
            self._start_knots(now)
            return
        if self._blocks is not None and not self._blocks.done:
            self._send_due(now)

    # -- lockstep: the dense stamped points -----------------------------------------------------
    def _fill(self, p, t_ns: int) -> None:
        """Point ``p`` = the trajectory at ``t_ns`` (trajectory time ``t_ns - origin``)."""
        x, v, a = self.traj.sample(seconds(t_ns - self.origin_ns))
        n = len(self.joints)
        p.positions = [x] * n
        p.velocities = [v] * n
        p.accelerations = [a] * n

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

    def _srv_restart(self, request, response):
        if self._next_traj is not None:
            self.traj, self._next_traj = self._next_traj, None
        if self.lockstep:   # points already out for later ticks stay: start after them
            now = 0 if self._next_ns is None else self._next_ns - self.period_ns
            self.origin_ns = now
            self._publish_origin()
        else:
            now = self.get_clock().now().nanoseconds
            self._waiting_subscriber = False
            self._start_knots(now)
        response.success = True
        response.message = (f"restarted at t = {seconds(self.origin_ns):.9f} s "
                            f"({self.traj.duration:g} s)")
        self.get_logger().info(response.message)
        return response

    def _report(self):
        rate = self._rate.rate()
        level, message = OK, "publishing"
        if self.published == 0:
            level, message = (OK, "waiting for /clock" if self.lockstep else
                              "waiting for a subscriber" if self._waiting_subscriber else
                              "waiting for ~/restart (autostart false)")
        elif self._blocks is not None and self._blocks.late:
            level, message = WARN, (f"knots sent late ({self._blocks.late} blocks after their "
                                    "start): cycles too short for the poll")
        elif self._blocks is not None and self._blocks.done:
            message = "trajectory sent"
        return level, message, [
            ("rate_hz", rate), ("published", self.published),
            ("max_interval_s", self._rate.max_interval), ("late_ticks", self._rate.late),
            ("pending_new_trajectory", self._next_traj is not None),
            ("messages", self.messages), ("resent_to_new_readers", self.resent),
            ("lead_samples", self.lead),
            ("points_per_message", self.batch),
            ("late_blocks", 0 if self._blocks is None else self._blocks.late),
            ("callback_errors", self.callback_errors),
        ]


def main(args=None) -> int:
    """Entry point of ``trajectory_publisher``."""
    return run_main(TrajectoryNode, NODE_NAME, args, schemas=[TRAJECTORY],
                    teardown_timeout=TEARDOWN_S)


if __name__ == "__main__":
    import sys
    sys.exit(main())

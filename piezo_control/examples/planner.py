"""``xyz_planner``: a planner stand-in that sends one three-joint JointTrajectory, as MoveIt would.

    ros2 run piezo_control xyz_planner
    python -m piezo_control.examples.planner --ros-args -p start_delay:=0.2

The path (joints ``x``, ``y``, ``z``, metres): a dwell at the start (``SETTLE_S``: the stage
settles on the first point, as in the paper's first dwell), a Z approach, a square in XY, a Z retract, each
leg rest to rest with positions and velocities (cubic segments under
joint_trajectory_controller's rules). :func:`square_path` gives its points; the node publishes
them once on each topic of ``topics`` (default ``/x/setpoint``, ``/y/setpoint``,
``/z/setpoint``: one controller per axis, each taking its own joint) when every topic has
``min_subscribers`` subscribers (a recorder counts: it may match before the controller), stamped ``now + start_delay`` (``start_delay`` 0: stamp 0, "start now", which in
lockstep is the first sample of every axis), then publishes ``~/done`` (std_msgs/Bool, latched).
"""

from __future__ import annotations

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Bool
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from piezo_control.core.timebase import set_stamp, to_ns
from piezo_control.ros.process import main as run_main

NODE_NAME = "xyz_planner"
JOINTS = ("x", "y", "z")
LEG_S = 0.05                 # each leg (s)
SETTLE_S = 0.1               # the dwell at the first point (s)
LOW, HIGH = 5e-6, 25e-6      # square corners in XY (m)
Z_UP, Z_DOWN = 5e-6, 15e-6   # Z retracted / approached (m)


def square_path() -> list:
    """``[(time_from_start s, (x, y, z))]``: the dwell, approach, the square, retract, all legs
    of LEG_S."""
    corners = [(LOW, LOW, Z_UP), (LOW, LOW, Z_DOWN), (HIGH, LOW, Z_DOWN), (HIGH, HIGH, Z_DOWN),
               (LOW, HIGH, Z_DOWN), (LOW, LOW, Z_DOWN), (LOW, LOW, Z_UP)]
    return [(0.0, corners[0])] + [(SETTLE_S + i * LEG_S, c) for i, c in enumerate(corners)]


def trajectory_message(stamp_ns: int, joints=JOINTS) -> JointTrajectory:
    """The path as one JointTrajectory: positions and velocities (0 at each corner)."""
    m = JointTrajectory()
    set_stamp(m.header.stamp, stamp_ns)
    m.joint_names = list(joints)
    for t, pos in square_path():
        p = JointTrajectoryPoint()
        p.positions = [float(v) for v in pos]
        p.velocities = [0.0] * len(pos)
        set_stamp(p.time_from_start, to_ns(t))
        m.points.append(p)
    return m


class PlannerNode(Node):
    """The planner stand-in (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        topics = self.declare_parameter("topics", ["/x/setpoint", "/y/setpoint",
                                                    "/z/setpoint"]).value
        self.start_delay = float(self.declare_parameter("start_delay", 0.0).value)
        self.min_subscribers = int(self.declare_parameter("min_subscribers", 1).value)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self.pubs = [self.create_publisher(JointTrajectory, t, qos) for t in topics]
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_done = self.create_publisher(Bool, "~/done", latched)
        self.sent = False
        self.timer = self.create_timer(0.05, self._on_timer)
        self.get_logger().info(f"ready: {len(square_path())} points on {list(topics)}")

    def _on_timer(self) -> None:
        if self.sent or any(p.get_subscription_count() < self.min_subscribers
                            for p in self.pubs):
            return
        stamp = 0 if self.start_delay <= 0.0 else (
            self.get_clock().now().nanoseconds + to_ns(self.start_delay))
        msg = trajectory_message(stamp)
        for p in self.pubs:
            p.publish(msg)
        self.sent = True
        self.pub_done.publish(Bool(data=True))
        self.get_logger().info(f"sent the path ({len(msg.points)} points, stamp {stamp} ns)")


def main(args=None) -> int:
    """Entry point of ``xyz_planner``."""
    return run_main(PlannerNode, NODE_NAME, args)


if __name__ == "__main__":
    import sys
    sys.exit(main())

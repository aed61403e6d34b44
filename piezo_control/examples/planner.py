"""``xyz_planner``: a planner stand-in that sends one three-joint JointTrajectory, as MoveIt would.

    ros2 run piezo_control xyz_planner
    python -m piezo_control.examples.planner --ros-args -p start_delay:=0.2

The path (joints ``x``, ``y``, ``z``, metres): a dwell at the start (``SETTLE_S``: the stage
settles on the first point, as in the paper's first dwell), a Z approach, a square in XY, a Z retract
(``cycles`` times: the path ends where it started), each
leg rest to rest with positions and velocities (cubic segments under
joint_trajectory_controller's rules). :func:`piezo_control.examples.path.square_path` gives its
points and :data:`~piezo_control.examples.path.PLANNER` the parameters; the node publishes
them once on each topic of ``topics`` (default ``/x/setpoint``, ``/y/setpoint``,
``/z/setpoint``: one controller per axis, each taking its own joint; ``['/setpoint']`` for one
controller of the three joints, as ``piezo_xyz --realtime`` runs it) when every topic has
``min_subscribers`` subscribers (a recorder counts: it may match before the controller), stamped ``now + start_delay`` (``start_delay`` 0: stamp 0, "start now", which in
lockstep is the first sample of every axis), then publishes ``~/done`` (std_msgs/Bool, latched).
"""

from __future__ import annotations

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Bool
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from piezo_control.core.timebase import set_stamp, to_ns
from piezo_control.examples.path import JOINTS, NODE_NAME, PLANNER, square_path
from piezo_control.ros.parameters import SchemaParameters
from piezo_control.ros.process import main as run_main

def trajectory_message(stamp_ns: int, joints=JOINTS, cycles: int = 1) -> JointTrajectory:
    """The path (``cycles`` of it after the dwell) as one JointTrajectory: positions and
    velocities (0 at each corner)."""
    m = JointTrajectory()
    set_stamp(m.header.stamp, stamp_ns)
    m.joint_names = list(joints)
    for t, pos in square_path(cycles):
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
        v = SchemaParameters(self, PLANNER).values
        topics, self.start_delay, self.min_subscribers = (v["topics"], v["start_delay"],
                                                          v["min_subscribers"])
        self.cycles = v["cycles"]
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
        self.get_logger().info(f"ready: {len(square_path(self.cycles))} points on "
                               f"{list(topics)}")

    def _on_timer(self) -> None:
        if self.sent or any(p.get_subscription_count() < self.min_subscribers
                            for p in self.pubs):
            return
        stamp = 0 if self.start_delay <= 0.0 else (
            self.get_clock().now().nanoseconds + to_ns(self.start_delay))
        msg = trajectory_message(stamp, cycles=self.cycles)
        for p in self.pubs:
            p.publish(msg)
        self.sent = True
        self.pub_done.publish(Bool(data=True))
        self.get_logger().info(f"sent the path ({len(msg.points)} points, stamp {stamp} ns)")


def main(args=None) -> int:
    """Entry point of ``xyz_planner``."""
    return run_main(PlannerNode, NODE_NAME, args, schemas=[PLANNER])


if __name__ == "__main__":
    import sys
    sys.exit(main())

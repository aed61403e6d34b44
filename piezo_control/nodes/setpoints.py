"""The controller node's setpoint input: ``setpoint`` messages decoded for the node's joints.

:class:`SetpointReader` (a member of :class:`piezo_control.nodes.controller.ControllerNode`)
subscribes to ``setpoint``, decodes each message for the node's joint
(``interfaces.messages.parse_trajectory``), or, with several joints, as a goal for all of them
(``parse_goal``: joint_trajectory_controller's rules, ``allow_partial_joints_goal``); a message
refused whole is counted by reason, and the node gets the trajectory (or ``{joint: trajectory}``)
hands the trajectory to the node, which applies joint_trajectory_controller's rules (its
``ControlCycle``'s ``Reference``). The one reader is volatile and, by default
(``qos_reliability``), reliable, as joint_trajectory_controller's (SystemDefaultsQoS): it
matches reliable writers, volatile or transient local, without an incompatible-QoS warning, and
loses nothing a writer sent after it matched (even sent at the writer's match, before the
reader's side of discovery finished). A best-effort writer needs ``qos_reliability:
best_effort``. A writer that latches its trajectory sends it again when a reader matches (the
trajectory node does): a volatile reader gets nothing published before it matched.
"""

from __future__ import annotations

from trajectory_msgs.msg import JointTrajectory

from piezo_control.core.joint_trajectory import Refused
from piezo_control.core.schemas import CONTROLLER, TRAJECTORY
from piezo_control.interfaces.messages import parse_goal, parse_trajectory
from piezo_control.ros.diagnostics import guarded
from piezo_control.ros.qos import loop_qos

# room for two of the largest bursts of a publisher that sends each point of its window
# (lead_samples + 1, and the same again on a repeated tick) as a message of its own
SETPOINT_READER_DEPTH = 2 * (int(TRAJECTORY.by_name["lead_samples"].high) + 1)


class SetpointReader:
    """The setpoint subscription of the controller (see the module docstring):
    ``on_trajectory(traj)`` gets every trajectory taken, ``rejects(reason, detail)`` every
    message refused."""

    def __init__(self, node, values: dict, on_trajectory, rejects):
        self.joint = values["joint_name"]
        joints = CONTROLLER.joints(values)
        # several joints: joint_trajectory_controller's goal rules, a {joint: trajectory} each
        self.joints = joints if len(joints) > 1 else None
        self.allow_partial = values["allow_partial_joints_goal"]
        self.on_trajectory = on_trajectory
        self.rejects = rejects
        # points sent ahead of the clock arrive in bursts, a planner's trajectory in one
        # message: none may be dropped
        qos = loop_qos(values["qos_reliability"], max(values["qos_depth"], SETPOINT_READER_DEPTH))
        node.create_subscription(JointTrajectory, "setpoint", guarded(node, self._take), qos)

    def _take(self, msg) -> None:
        try:
            traj = (parse_trajectory(msg, self.joint) if self.joints is None
                    else parse_goal(msg, self.joints, self.allow_partial))
        except Refused as exc:           # BadInput too: refused whole
            self.rejects(exc.reason, exc.detail)
            return
        self.on_trajectory(traj)


__all__ = ["SETPOINT_READER_DEPTH", "SetpointReader"]

"""The loop's messages as numbers: ``position`` and ``setpoint`` decoded and checked.

One set of rules for everything that reads them -- the controller node, the graph runner's
collector and the bag analysis -- so that what the analysis counts as a sample or a setpoint is
what the controller took. A JointState or JointTrajectory may carry several joints: the reader
takes its own by name (as robot_state_publisher and joint_trajectory_controller do) and ignores
the rest. Duck-typed: rclpy messages and the rosbags library's deserialised ones have the same
fields. No rclpy import.
"""

from __future__ import annotations

import math

from piezo_control.core.joint_trajectory import JointTrajectory, Point, Refused
from piezo_control.core.timebase import stamp_ns


class BadInput(Refused):
    """A message that is ignored: ``reason`` (the counter key) and ``detail``."""


def parse_position(msg, joint: str | None) -> tuple:
    """``(t_ns, x)`` of a ``position`` sensor_msgs/JointState, or :class:`BadInput`.

    The position of the joint named ``joint`` among the message's names (one value per name);
    ``joint=None``: the message must hold exactly one joint, whatever its name."""
    pos = msg.position
    names = msg.name
    if len(pos) == 0:
        raise BadInput("empty position array")
    if len(names) == 0:
        raise BadInput("missing joint name", f"expected '{joint}'")
    if len(pos) != len(names):
        raise BadInput("several joints" if joint is None else "length mismatch",
                       f"names={list(names)}, {len(pos)} positions")
    if joint is None:
        if len(names) > 1:
            raise BadInput("several joints", f"names={list(names)}, {len(pos)} positions")
        i = 0
    elif len(names) == 1:
        if names[0] != joint:
            raise BadInput("another joint", f"'{names[0]}' (expected '{joint}')")
        i = 0
    else:
        try:
            i = list(names).index(joint)
        except ValueError:
            raise BadInput("another joint", f"{list(names)} (expected '{joint}')") from None
    x = float(pos[i])
    if not math.isfinite(x):
        raise BadInput("non-finite position", repr(x))
    return stamp_ns(msg.header.stamp), x


def _joint_index(names, joint):
    if joint is None:
        if len(names) != 1:
            raise BadInput("joint mismatch", f"joint_names={list(names)} (expected one joint)")
        return 0
    try:
        return list(names).index(joint)
    except ValueError:
        raise BadInput("joint mismatch",
                       f"joint_names={list(names)} (no '{joint}')") from None


def _checked_points(msg) -> list:
    """The points of a trajectory_msgs/JointTrajectory, each value checked (see
    :func:`parse_trajectory`)."""
    n = len(msg.joint_names)
    for k, p in enumerate(msg.points):
        pos, vel, acc = p.positions, p.velocities, p.accelerations
        if len(pos) != n:
            raise BadInput("positions must hold one value per joint",
                           f"point {k}: {len(pos)} values for {n} joints")
        for field, seq in (("velocities", vel), ("accelerations", acc)):
            if len(seq) not in (0, n):
                raise BadInput(f"{field} must be empty or one per joint",
                               f"point {k}: {len(seq)} values for {n} joints")
        for seq in (pos, vel, acc):
            for val in seq:
                if not math.isfinite(val):
                    raise BadInput("non-finite setpoint",
                                   f"point {k}: {list(pos)}, {list(vel)}, {list(acc)}")
    return msg.points


def _trajectory_of(msg, points, i: int) -> JointTrajectory:
    out = [Point(stamp_ns(p.time_from_start), float(p.positions[i]),
                 float(p.velocities[i]) if len(p.velocities) else None,
                 float(p.accelerations[i]) if len(p.accelerations) else None) for p in points]
    try:
        return JointTrajectory(stamp_ns(msg.header.stamp), out)
    except Refused as exc:
        raise BadInput(exc.reason, exc.detail) from None


def parse_trajectory(msg, joint: str | None) -> JointTrajectory:
    """The :class:`~piezo_control.core.joint_trajectory.JointTrajectory` of joint ``joint`` in a
    ``setpoint`` trajectory_msgs/JointTrajectory, or :class:`BadInput` (the whole message is
    refused): ``joint`` among ``joint_names`` (``None``: exactly one joint), at least one point,
    per point ``positions`` as long as ``joint_names`` and ``velocities``/``accelerations``
    empty or as long, times from start >= 0 and strictly increasing, every value finite. A
    velocity or acceleration not given is ``None`` (it selects the interpolation). The other
    joints of the message are passed over (a one-joint controller takes its own)."""
    i = _joint_index(msg.joint_names, joint)
    return _trajectory_of(msg, _checked_points(msg), i)


def parse_goal(msg, joints, allow_partial: bool = False) -> dict:
    """``{joint: JointTrajectory}`` of a ``setpoint`` for a controller of several ``joints``,
    by joint_trajectory_controller's rules, or :class:`BadInput` (refused whole): the message's
    ``joint_names`` in any order, each at most once and each one of ``joints`` (a joint the
    controller does not own refuses the goal), all of ``joints`` unless ``allow_partial``
    (``allow_partial_joints_goal``); every point as :func:`parse_trajectory` checks it."""
    names = list(msg.joint_names)
    if not names:
        raise BadInput("joint mismatch", f"joint_names=[] (expected {list(joints)})")
    if len(set(names)) != len(names):
        raise BadInput("duplicate joint names", f"joint_names={names}")
    foreign = [n for n in names if n not in joints]
    if foreign:
        raise BadInput("joints not owned", f"{foreign} (this controller's joints: "
                                           f"{list(joints)})")
    missing = [j for j in joints if j not in names]
    if missing and not allow_partial:
        raise BadInput("partial goal", f"no points for {missing} (allow_partial_joints_goal "
                                       "is false)")
    points = _checked_points(msg)
    return {j: _trajectory_of(msg, points, names.index(j)) for j in joints if j in names}


def parse_setpoints(msg, joint: str | None) -> list:
    """``[(t_ns, x_d, x_d_dot, x_d_ddot), ...]`` of a ``setpoint`` message, one per point:
    :func:`parse_trajectory`'s rules, point ``i`` at ``header.stamp +
    points[i].time_from_start`` (the stamp as it is: 0 is not resolved to a time here),
    velocities and accelerations not given as 0."""
    return setpoints_of(parse_trajectory(msg, joint))


def setpoints_of(traj) -> list:
    """:func:`parse_setpoints` of an already parsed trajectory."""
    t0 = traj.start_ns
    return [(t0 + p.t_ns, p.x, 0.0 if p.v is None else p.v, 0.0 if p.a is None else p.a)
            for p in traj.points]


def recorded_counts(msg) -> dict:
    """``{topic: messages written}`` of the recorder's ``~/recorded`` std_msgs/UInt64MultiArray,
    or :class:`BadInput`.

    ``layout.dim[i].label`` is the recorded topic's name relative to the recorder's namespace
    (``position``, ``robust_adaptive_controller/state``; a topic outside it keeps its absolute
    name, ``/diagnostics`` under ``/x``), ``layout.dim[i].size`` is 1 and ``data[i]`` its count.
    """
    dims = msg.layout.dim
    data = msg.data
    if len(dims) != len(data) or any(d.size != 1 for d in dims):
        raise BadInput("recorded counts layout",
                       f"{len(dims)} labels of sizes {[d.size for d in dims]}, {len(data)} counts")
    return {d.label: int(n) for d, n in zip(dims, data)}


def sample_rows(msg):
    """The rows of one ``~/samples`` std_msgs/Float64MultiArray of the real-time loop, as a
    numpy array (one row per sample, columns named by ``layout.dim[1].label``, comma-separated:
    ``piezo_control.realtime.handover.SAMPLE_FIELDS``), or :class:`BadInput`.

    ``layout.dim[0]`` is ``samples`` (size: the rows), ``layout.dim[1]`` the columns; ``data`` is
    row-major. A reader takes columns by name, so a later column appended changes no reader."""
    import numpy as np
    dims = msg.layout.dim
    if len(dims) != 2 or dims[0].size * dims[1].size != len(msg.data):
        raise BadInput("samples layout", f"{[(d.label, d.size) for d in dims]} for "
                                         f"{len(msg.data)} values")
    return np.asarray(msg.data, dtype=float).reshape(dims[0].size, dims[1].size)


def sample_columns(msg) -> tuple:
    """The column names of a ``~/samples`` message."""
    return tuple(msg.layout.dim[1].label.split(","))

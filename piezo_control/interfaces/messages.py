"""The loop's messages as numbers: ``position`` and ``setpoint`` decoded and checked (issue 5).

One set of rules for everything that reads them -- the controller node, the graph runner's
collector and the bag analysis -- so that what the analysis counts as a sample or a setpoint is
what the controller took. Duck-typed: rclpy messages and the rosbags library's deserialised
ones have the same fields. No rclpy import.
"""

from __future__ import annotations

import math

from piezo_control.core.timebase import stamp_ns


class BadInput(ValueError):
    """A message that is ignored: ``reason`` (the counter key) and ``detail``."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


def parse_position(msg, joint: str | None) -> tuple:
    """``(t_ns, x)`` of a ``position`` sensor_msgs/JointState, or :class:`BadInput`.

    One joint, named ``joint`` (``None``: any one name), one finite position."""
    pos = msg.position
    names = msg.name
    if len(pos) == 0:
        raise BadInput("empty position array")
    if len(pos) > 1 or len(names) > 1:
        raise BadInput("several joints", f"names={list(names)}, {len(pos)} positions")
    if len(names) == 0:
        raise BadInput("missing joint name", f"expected '{joint}'")
    if joint is not None and names[0] != joint:
        raise BadInput("another joint", f"'{names[0]}' (expected '{joint}')")
    x = float(pos[0])
    if not math.isfinite(x):
        raise BadInput("non-finite position", repr(x))
    return stamp_ns(msg.header.stamp), x


def parse_setpoints(msg, joint: str | None) -> list:
    """``[(t_ns, x_d, x_d_dot, x_d_ddot), ...]`` of a ``setpoint`` trajectory_msgs/JointTrajectory,
    one per point, or :class:`BadInput` (the whole message is refused).

    Point ``i`` is for ``header.stamp + points[i].time_from_start``, strictly later than point
    ``i - 1``; one joint, named ``joint`` (``None``: any one name); missing
    velocities/accelerations are 0; all values finite.
    """
    names = msg.joint_names
    if len(names) != 1 or (joint is not None and names[0] != joint):
        raise BadInput("joint mismatch", f"joint_names={list(names)} (expected ['{joint}'])")
    if len(msg.points) == 0:
        raise BadInput("no points")
    t0 = stamp_ns(msg.header.stamp)
    out = []
    for i, p in enumerate(msg.points):
        if len(p.positions) != 1:
            raise BadInput("positions must hold one value", f"point {i}: {len(p.positions)} values")
        x = float(p.positions[0])
        v = float(p.velocities[0]) if len(p.velocities) else 0.0
        a = float(p.accelerations[0]) if len(p.accelerations) else 0.0
        if not (math.isfinite(x) and math.isfinite(v) and math.isfinite(a)):
            raise BadInput("non-finite setpoint", f"point {i}: ({x!r}, {v!r}, {a!r})")
        t_ns = t0 + stamp_ns(p.time_from_start)
        if out and t_ns <= out[-1][0]:
            raise BadInput("points not in time order",
                           f"point {i} at {t_ns} ns <= point {i - 1} at {out[-1][0]} ns")
        out.append((t_ns, x, v, a))
    return out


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

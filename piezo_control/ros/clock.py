"""Clocks of the nodes: a steady clock for timers that must run while sim time stands still,
and :class:`SimClockFeed`, which lets a ``use_sim_time`` node that handles every ``/clock``
itself set its clock directly instead of through rclpy's time source (one Python callback per
step less in lockstep).
"""

from __future__ import annotations

from rclpy.clock import Clock, ClockType
from rclpy.time import Time

from piezo_control.ros import compat


def steady_clock() -> Clock:
    """A steady (wall, monotonic) clock for timers that must run while sim time stands still."""
    return Clock(clock_type=ClockType.STEADY_TIME)


class SimClockFeed:
    """``SimClockFeed(node, active)``: when ``use_sim_time`` is true and ``active`` (the node
    really is fed every ``/clock``), detach rclpy's time source (the clock stays in ROS time)
    and move the clock with ``set(t_ns)``; otherwise ``set`` does nothing."""

    def __init__(self, node, active: bool = True):
        self.clock = None
        if active and bool(node.get_parameter("use_sim_time").value):
            try:
                compat.detach_time_source(node)
            except compat.CompatError:   # pragma: no cover - checked by test_compat
                return
            self.clock = node.get_clock()

    @property
    def active(self) -> bool:
        """True when this feed, not rclpy's time source, moves the node clock."""
        return self.clock is not None

    def set(self, t_ns: int) -> None:
        if self.clock is not None:
            self.clock.set_ros_time_override(Time(nanoseconds=t_ns))

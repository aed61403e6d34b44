"""Every use of rclpy's private API in the package, in one place: each function states what it
relies on and fails loudly (:class:`CompatError`) when the installed rclpy no longer provides
it; ``test/test_compat.py`` checks each one against the installed rclpy.
"""

from __future__ import annotations

from typing import Any, Mapping


class CompatError(RuntimeError):
    """The installed rclpy no longer has what this module relies on."""


def parameter_overrides(node) -> Mapping[str, Any]:
    """Name -> ``rclpy.parameter.Parameter`` that rcl gives ``node`` at start (params files and
    ``-p``, merged by rcl): ``Node._parameter_overrides``, filled by ``Node.__init__``."""
    try:
        overrides = node._parameter_overrides
    except AttributeError:
        raise CompatError("rclpy.node.Node has no _parameter_overrides") from None
    if not isinstance(overrides, Mapping):
        raise CompatError(f"Node._parameter_overrides is a {type(overrides).__name__}")
    return overrides


def detach_time_source(node) -> None:
    """Stop rclpy's time source from moving ``node``'s clock from ``/clock`` (its own
    subscription with a Python callback per message); the caller then sets the clock itself
    with ``Clock.set_ros_time_override``. Relies on ``Node._time_source.detach_node()``."""
    ts = getattr(node, "_time_source", None)
    if ts is None or not hasattr(ts, "detach_node"):
        raise CompatError("rclpy.node.Node has no _time_source with detach_node()")
    ts.detach_node()


def take_serialized(subscription) -> tuple | None:
    """One queued message of a raw subscription as ``(bytes, message info dict)``, or None
    when its queue is empty, without an executor: ``Subscription.handle.take_message(type,
    raw=True)`` of rclpy's C extension, called with the handle held."""
    handle = getattr(subscription, "handle", None)
    take = getattr(handle, "take_message", None)
    if take is None or not hasattr(handle, "__enter__"):
        raise CompatError("rclpy subscription has no handle with take_message")
    with handle:
        return take(subscription.msg_type, True)

"""Optional real-time scheduling of a node's process: SCHED_FIFO priority and a CPU set.

``apply_realtime(logger, priority, cpus)`` does what ros2_control's controller_manager offers
with its ``thread_priority`` and ``cpu_affinity`` parameters: ``priority`` 1..99 switches every
thread of the process (the middleware's too) to ``SCHED_FIFO`` at that priority (0: leave the scheduler alone), ``cpus`` pins it to
those CPUs (empty: all). Where the system does not permit it (no ``CAP_SYS_NICE``, an
rtprio limit of 0, a CPU outside the process's set) the request is refused with one clear log
line and the node runs on as before. No rclpy import: it takes the node's logger.
"""

from __future__ import annotations

import os


def _threads() -> list:
    """Every thread of this process (the middleware's receive threads too), or [0]."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def apply_realtime(logger, priority: int, cpus) -> list:
    """Apply what is asked and possible; returns the log lines written (for tests)."""
    lines = []
    if isinstance(cpus, str):
        try:
            cpus = [int(c) for c in cpus.replace(" ", "").split(",") if c]
        except ValueError:
            lines.append(("warning", f"cpu_affinity {cpus!r} is not a comma-separated list of "
                                     "CPU numbers; running on every CPU"))
            cpus = []
    cpus = [int(c) for c in cpus]
    if cpus:
        try:
            for tid in _threads():
                os.sched_setaffinity(tid, cpus)
            lines.append(("info", f"CPU affinity set to {sorted(set(cpus))}"))
        except (OSError, ValueError, AttributeError) as exc:
            lines.append(("warning", f"cpu_affinity {cpus} refused by the system ({exc}); "
                                     "running on every CPU"))
    if priority > 0:
        try:
            for tid in _threads():     # the middleware's threads deliver the samples
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(priority)))
            lines.append(("info", f"scheduling SCHED_FIFO at priority {priority}"))
        except (OSError, ValueError, AttributeError) as exc:
            lines.append(("warning", f"thread_priority {priority} (SCHED_FIFO) refused by the "
                                     f"system ({exc}); running with the default scheduler "
                                     "(grant CAP_SYS_NICE or an rtprio limit to allow it)"))
    for level, text in lines:
        getattr(logger, level)(text)
    return lines


__all__ = ["apply_realtime"]

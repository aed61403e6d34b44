"""The simulated stage on its own grid in physical time, driven by commands at their instants.

:class:`ClockedStage` puts a :class:`~piezo_sim.core.plant.Stage` on the grid ``t0 + k T`` of
a clock: ``advance_to(t_ns)`` integrates every whole sample interval that has ended by
``t_ns``, each with the commands written in it from their own instants (a piecewise zero-order
hold, :meth:`~piezo_sim.core.hold.PiecewiseHold.step_piecewise`; a command written at or
before an interval's start is that interval's whole hold, :meth:`~piezo_sim.core.plant.
Stage.step`, exactly); ``write(t_ns, v)`` is a command taking effect at ``t_ns``. A stage
nobody writes to holds its last command, as a real amplifier does, or, given a ``rate`` with
it, follows that course until the next write. Written on the grid
(every command at a sample instant) it is the in-process loop's zero-order hold, bit for bit.
No rclpy, no clock of its own.
"""

from __future__ import annotations

from collections import deque

from piezo_control.core.timebase import seconds


class ClockedStage:
    """A stage on the grid ``t0_ns + k period`` (see the module docstring)."""

    def __init__(self, stage, t0_ns: int = 0):
        self.stage = stage
        self.t0_ns = int(t0_ns)
        self.applied = 0.0            # the command held at the start of the next interval
        self._writes = deque()        # (t_ns, v) not yet integrated
        self._course = None           # (t_ns, v, V/s) of the last write that gave a rate

    @property
    def t_ns(self) -> int:
        """The grid instant the stage's state is at."""
        return self.t0_ns + self.stage.t_ns

    def write(self, t_ns: int, v: float, rate: float = 0.0, horizon_ns: int = 0) -> None:
        """``v`` from ``t_ns`` on; with a ``rate`` (V/s), an interval that starts with no write
        since holds ``v + rate (start - t_ns)`` instead, for at most ``horizon_ns`` (then the
        last of it): the stage's output follows the course it was given until the next write,
        as a buffered, hardware-timed output does with the samples written ahead."""
        self._writes.append((t_ns, v))
        self._course = (t_ns, v, rate, t_ns + horizon_ns) if rate and horizon_ns > 0 else None

    def advance_to(self, t_ns: int) -> int:
        """Integrate the intervals ended by ``t_ns``; the number of samples advanced."""
        stage, T = self.stage, self.stage.period_ns
        writes = self._writes
        n = 0
        start = self.t0_ns + stage.t_ns
        while start + T <= t_ns:
            applied = self.applied
            switches = None
            if writes and writes[0][0] < start + T:
                while writes and writes[0][0] < start + T:
                    w, v = writes.popleft()
                    if w <= start:
                        applied = v
                    else:
                        if switches is None:
                            switches = []
                        switches.append((seconds(w - start), v))
            elif self._course is not None:      # no write for this interval: the course
                w, v, rate, end = self._course
                applied = v + rate * ((min(start, end) - w) * 1e-9)
            if switches is None:
                stage.step(applied)
                self.applied = applied
            else:
                stage.step_piecewise(applied, switches)
                self.applied = switches[-1][1]
            start += T
            n += 1
        return n


__all__ = ["ClockedStage"]

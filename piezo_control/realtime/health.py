"""The real-time loop's timing health, judged on the ROS side from the loop's counters.

The loop only counts (:class:`~piezo_control.realtime.loop.RealtimeLoop`: ``ticks``,
``late_ticks`` woken more than a period after their deadline, ``skipped`` deadlines slept
through, ``stalls`` later than ``late_tick_error``); :class:`TimingHealth` turns successive
readings of those counters into what an operator reads, as ros2_control's controller_manager
and PR2's EtherCAT driver do for their loops:

* **rates** -- late ticks and skipped deadlines per second over the last
  :data:`WINDOW_S` of the loop's grid. The time base is the grid itself: after a tick the
  loop's deadline index is ``ticks + skipped``, so the loop time between two readings is
  ``(d ticks + d skipped) * T``, exact and free of the ROS side's own scheduling;
* **starving** (WARN, with one log line as it starts and one as it ends) -- the host is
  starving the loop while the late-tick rate over a whole window is above ``warn_rate``; it
  ends when that rate has fallen to half of it (hysteresis: a rate hovering at the threshold
  makes one episode, not a line per tick or per reading);
* **stalls** (ERROR, latched) -- a tick later than ``late_tick_error`` makes ERROR, which
  stays until :meth:`TimingHealth.reset` (the controller's ``~/reset``), as PR2's driver
  latches its late cycles: a stall the operator did not see is still reported. One log line
  when it latches.

Pure arithmetic on integers the loop already keeps: nothing here runs in or waits for the
loop's thread. No rclpy.
"""

from __future__ import annotations

import math
from collections import deque

WINDOW_S = 1.0          # the rates and the starving verdict are over this much of the grid
END_SHARE = 0.5         # starving ends when the late-tick rate falls to this share of warn_rate
OK, WARN, ERROR = 0, 1, 2   # diagnostic_msgs/DiagnosticStatus levels


class TimingHealth:
    """See the module docstring. ``period_ns``: the loop's period; ``warn_rate``: late ticks
    per second above which the host starves the loop; ``stall_ns``: the lateness of a stall
    (for the messages; the loop counts them)."""

    def __init__(self, period_ns: int, warn_rate: float, stall_ns: int,
                 window_s: float = WINDOW_S):
        self.period_ns = int(period_ns)
        self.warn_rate = float(warn_rate)
        self.stall_ns = int(stall_ns)
        self.window_ns = int(window_s * 1e9)
        self._hist: deque = deque()   # readings in the window: (grid ns, late, skipped, worst)
        self.late_rate = self.skip_rate = math.nan
        self.starving = False
        self.episodes = 0
        self._episode = None          # (grid ns, late_ticks, skipped) at its start
        self._worst_ns = 0            # worst lateness seen (rows) in the starving episode
        self.stalls = 0               # the loop's count, as last read
        self._stalls_at_reset = 0
        self._worst_since_reset = 0   # worst lateness seen (rows) since the reset

    @property
    def stalls_since_reset(self) -> int:
        return self.stalls - self._stalls_at_reset

    def update(self, ticks: int, late_ticks: int, skipped: int, stalls: int,
               worst_late_ns: int = 0) -> list:
        """Take a reading of the loop's counters (``worst_late_ns``: the largest lateness of
        the rows read since the last call, for the messages). Returns the log lines it
        causes, ``[(level, text)]`` with level "warning", "info" or "error"."""
        logs = []
        if self.starving and worst_late_ns > self._worst_ns:
            self._worst_ns = worst_late_ns
        if worst_late_ns > self._worst_since_reset:
            # with stalls latched this is the worst of them (the rows may come before the
            # counters that count them, or after)
            self._worst_since_reset = worst_late_ns
        if stalls > self.stalls:
            if self.stalls_since_reset == 0:
                logs.append(("error", f"real-time loop stalled: a tick woke more than "
                             f"{_ms(self.stall_ns)} after its deadline (late_tick_error); "
                             "ERROR on /diagnostics until ~/reset"))
            self.stalls = stalls
        now = (ticks + skipped) * self.period_ns
        hist = self._hist
        if hist and now <= hist[-1][0]:
            if worst_late_ns > hist[-1][3]:  # rows come between the counters' readings
                hist[-1] = hist[-1][:3] + (worst_late_ns,)
            return logs                    # no tick since the last reading
        hist.append((now, late_ticks, skipped, worst_late_ns))
        while len(hist) > 1 and hist[1][0] <= now - self.window_ns:
            hist.popleft()
        t0, late0, skip0, _ = hist[0]
        span = now - t0
        if span <= 0:
            return logs
        self.late_rate = (late_ticks - late0) * 1e9 / span
        self.skip_rate = (skipped - skip0) * 1e9 / span
        if span < self.window_ns:
            return logs                    # judged over whole windows only
        if not self.starving and self.late_rate > self.warn_rate:
            self.starving = True
            self.episodes += 1
            self._episode = (now - span, late0, skip0)     # from the window that showed it
            self._worst_ns = max(h[3] for h in hist)
            logs.append(("warning", f"host starving the real-time loop: {self._rates()} "
                         f"(late_tick_warn_rate {self.warn_rate:g}/s)"))
        elif self.starving and self.late_rate <= END_SHARE * self.warn_rate:
            self.starving = False
            t_start, late_start, skip_start = self._episode
            logs.append(("info", f"host no longer starving the real-time loop after "
                         f"{(now - t_start) * 1e-9:.1f} s: {late_ticks - late_start} late ticks, "
                         f"{skipped - skip_start} deadlines skipped, worst "
                         f"{_ms(self._worst_ns)} late"))
        return logs

    def reset(self) -> str:
        """Clear the latched stalls (``~/reset``); what was cleared, as text."""
        n = self.stalls_since_reset
        self._stalls_at_reset = self.stalls
        self._worst_since_reset = 0
        return f"{n} stalls cleared" if n else "no stall to clear"

    def summary(self) -> tuple:
        """``(level, message)`` for ``/diagnostics``: ERROR while stalls are latched, WARN while
        starving, else OK (both: the messages joined)."""
        parts, level = [], OK
        n = self.stalls_since_reset
        if n:
            level = ERROR
            worst = self._worst_since_reset
            worst = f", worst {_ms(worst)}" if worst > self.stall_ns else ""
            parts.append(f"{n} stalls since the last ~/reset (ticks more than "
                         f"{_ms(self.stall_ns)} late{worst}; ~/reset clears)")
        if self.starving:
            level = max(level, WARN)
            parts.append(f"host starving the real-time loop: {self._rates()}")
        return level, "; ".join(parts)

    def values(self) -> list:
        """The key/values for ``/diagnostics``."""
        return [("late_ticks_per_s", self.late_rate),
                ("skipped_deadlines_per_s", self.skip_rate),
                ("host_starving", self.starving), ("starving_episodes", self.episodes),
                ("stalls", self.stalls), ("stalls_since_reset", self.stalls_since_reset)]

    def _rates(self) -> str:
        return (f"{self.late_rate:.1f} ticks/s more than a period late, "
                f"{self.skip_rate:.1f} deadlines/s skipped over the last {self.window_ns * 1e-9:g} s")


def _ms(ns: int) -> str:
    return f"{ns * 1e-6:.3g} ms"


__all__ = ["END_SHARE", "TimingHealth", "WINDOW_S"]

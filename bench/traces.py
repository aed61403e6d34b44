"""A process's trace as ``bench.realtime_topics.CpuWatch`` samples it, ``(t, cpu s, rss bytes)``
points: its CPU per period over a window, two processes' traces as one, and its RSS growth after
a settling time (the figures ``bench.realtime`` reports beside each run). No ROS import.
"""

from __future__ import annotations

import math

MIB = 1024 * 1024
SETTLE_S = 60.0           # the memory goal counts the RSS growth after the first minute


def process_cpu_us(trace: list, t_from: float, t_to: float, per_s: float) -> float:
    """CPU us per period of a process from its ``(t, cpu s, rss)`` trace between ``t_from``
    and ``t_to`` (the run's samples: no start-up, no stop), ``per_s`` periods a second."""
    win = [p for p in trace if t_from <= p[0] <= t_to]
    if len(win) < 2 or win[-1][0] <= win[0][0]:
        return math.nan
    return (win[-1][1] - win[0][1]) / (win[-1][0] - win[0][0]) / per_s * 1e6


def summed(a: list, b: list) -> list:
    """Two processes' ``(t, cpu s, rss)`` traces as one, at the instants of the first (the
    second's latest point before each; a process without a trace adds nothing)."""
    if not b:
        return a
    out, j, last = [], 0, (0.0, 0.0, 0)
    for t, cpu, rss in a:
        while j < len(b) and b[j][0] <= t:
            last = b[j]
            j += 1
        out.append((t, cpu + last[1], rss + last[2]))
    return out


def rss_growth(trace: list, settle_s: float = SETTLE_S) -> dict:
    """RSS growth of a process from its ``(t, cpu s, rss bytes)`` trace: at ``settle_s`` after
    its first point, at the end, the largest after it, and the growth (largest - at settle)."""
    if not trace:
        return {"ok": False, "reason": "no RSS sample of the process"}
    t0 = trace[0][0]
    after = [p for p in trace if p[0] - t0 >= settle_s]
    if len(after) < 2:
        return {"ok": False, "reason": f"the process ran less than {settle_s:g} s plus one "
                                       "sample"}
    base = after[0][2]
    return {"ok": True, "settle_s": settle_s, "rss_at_settle_mib": base / MIB,
            "rss_end_mib": after[-1][2] / MIB, "rss_max_mib": max(p[2] for p in after) / MIB,
            "growth_mib": (max(p[2] for p in after) - base) / MIB,
            "span_s": after[-1][0] - t0,
            "series": [[round(p[0] - t0, 2), round(p[2] / MIB, 3)] for p in trace]}

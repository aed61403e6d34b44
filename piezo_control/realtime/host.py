"""What the host did while the loop ran: CPU steal, other work and load, and the kernel's
real-time facts. One reader for the preflight (:mod:`piezo_control.realtime.check`) and the
benchmarks, so a figure means the same in both.

* :func:`parse_stat` / :func:`read_stat` -- the aggregate ``cpu`` line of ``/proc/stat``
  (jiffies since boot, summed over the CPUs). ``guest`` and ``guest_nice`` are already counted
  in ``user`` and ``nice`` and are left out of the total;
* :func:`snapshot` -- the monotonic time, that line, the 1-min load average and the CPU
  seconds of the caller's own work (a figure the caller passes: its process, its processes);
* :func:`between` -- two snapshots as figures: ``steal`` (the share of the CPUs' time the
  hypervisor gave to others: stolen / all jiffies), ``busy_cores`` (CPUs' worth of user, nice,
  system, irq and softirq time), ``other_cores`` (``busy_cores`` less the caller's own),
  ``idle_share`` (idle and iowait over all jiffies: near 0, the CPUs had more work than they
  could take, and ``other_cores`` no longer tells how much), ``load`` (the 1-min load average
  at each end). None where a figure cannot be known (no
  ``/proc/stat``: not Linux, or a container that hides it; a kernel too old to count steal);
* :func:`condition` -- a run's host as the project's goals name it: ``quiet``, ``steal``,
  ``hog`` or ``loaded`` (thresholds :data:`STEAL_QUIET`, :data:`OTHER_QUIET`, :data:`OTHER_HOG`,
  :data:`IDLE_LOADED`);
* :func:`kernel` -- PREEMPT_RT (``/sys/kernel/realtime``, else ``PREEMPT_RT`` in ``uname -v``),
  the CPUs isolated from the scheduler (``/sys/devices/system/cpu/isolated``: ``isolcpus=``),
  and the CPUs this process may run on.

No rclpy; nothing here needs root.
"""

from __future__ import annotations

import os
import time
from typing import NamedTuple

STAT = "/proc/stat"
REALTIME = "/sys/kernel/realtime"
ISOLATED = "/sys/devices/system/cpu/isolated"
#: a host is quiet below this steal ...
STEAL_QUIET = 0.02
#: ... and with less than this many CPUs' worth of other work
OTHER_QUIET = 0.5
#: the hog mode's host: the one busy process (about one CPU) and at most this much in all
OTHER_HOG = 1.5
#: below this share of idle CPU time the host is loaded whatever else (demand beyond the CPUs)
IDLE_LOADED = 0.05

_FIELDS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")
_BUSY = ("user", "nice", "system", "irq", "softirq")


class CpuTimes(NamedTuple):
    """The aggregate ``cpu`` line of ``/proc/stat`` (jiffies); ``steal`` None where the kernel
    does not count it."""

    user: int
    nice: int
    system: int
    idle: int
    iowait: int
    irq: int
    softirq: int
    steal: int | None

    @property
    def total(self) -> int:
        return sum(getattr(self, f) or 0 for f in _FIELDS)

    @property
    def busy(self) -> int:
        return sum(getattr(self, f) for f in _BUSY)

    @property
    def idle_all(self) -> int:
        return self.idle + self.iowait


def parse_stat(text: str) -> CpuTimes | None:
    """The aggregate line of ``/proc/stat`` text, or None if it has none (or a malformed one)."""
    for line in text.splitlines():
        parts = line.split()
        if parts and parts[0] == "cpu":
            try:
                nums = [int(p) for p in parts[1:9]]
            except ValueError:
                return None
            if len(nums) < 7:
                return None
            return CpuTimes(*nums[:7], nums[7] if len(nums) > 7 else None)
    return None


def read_stat(path: str = STAT) -> CpuTimes | None:
    """:func:`parse_stat` of ``path``; None where it cannot be read."""
    try:
        with open(path, encoding="ascii") as fh:
            return parse_stat(fh.read())
    except (OSError, UnicodeDecodeError):
        return None


def load_1m() -> float | None:
    try:
        return os.getloadavg()[0]
    except (OSError, AttributeError):
        return None


class Snapshot(NamedTuple):
    t: float                      # time.monotonic(), s
    stat: CpuTimes | None
    load: float | None            # the 1-min load average
    own_cpu_s: float | None       # the caller's own CPU seconds at that instant


def snapshot(own_cpu_s: float | None = None, path: str = STAT) -> Snapshot:
    return Snapshot(time.monotonic(), read_stat(path), load_1m(), own_cpu_s)


def process_cpu_s() -> float:
    """This process's CPU seconds, all its threads (user + system)."""
    t = os.times()
    return t.user + t.system


def between(a: Snapshot, b: Snapshot, cores: int | None = None) -> dict:
    """The host's figures from ``a`` to ``b`` (see the module docstring); ``cores``: the CPUs
    ``/proc/stat`` sums over (default ``os.cpu_count()``)."""
    cores = cores or os.cpu_count() or 1
    out = {"seconds": b.t - a.t, "steal": None, "busy_cores": None, "own_cores": None,
           "other_cores": None, "idle_share": None, "load": [a.load, b.load]}
    if b.t > a.t and a.own_cpu_s is not None and b.own_cpu_s is not None:
        out["own_cores"] = max(0.0, (b.own_cpu_s - a.own_cpu_s) / (b.t - a.t))
    if a.stat is None or b.stat is None:
        return out
    total = b.stat.total - a.stat.total
    if total <= 0:
        return out
    if a.stat.steal is not None and b.stat.steal is not None:
        out["steal"] = max(0.0, (b.stat.steal - a.stat.steal) / total)
    out["busy_cores"] = max(0.0, (b.stat.busy - a.stat.busy) / total * cores)
    out["idle_share"] = max(0.0, (b.stat.idle_all - a.stat.idle_all) / total)
    if out["own_cores"] is not None:
        out["other_cores"] = max(0.0, out["busy_cores"] - out["own_cores"])
    return out


def condition(figures: dict | None, hog: bool = False) -> str:
    """The host of a run (``between``'s figures) as the goals name it: ``quiet`` (steal below
    :data:`STEAL_QUIET`, other work below :data:`OTHER_QUIET` CPUs), ``steal`` (steal at or
    above it, other work as quiet), ``hog`` (``hog``: the run beside one busy process, other
    work in all below :data:`OTHER_HOG`, no steal), ``loaded`` (more other work than that, or
    the CPUs idle less than :data:`IDLE_LOADED` of the time: no goal is set for it) or
    ``unknown`` (a figure missing)."""
    if not figures or figures.get("steal") is None or figures.get("other_cores") is None:
        return "unknown"
    steal, other = figures["steal"], figures["other_cores"]
    idle = figures.get("idle_share")
    if other >= (OTHER_HOG if hog else OTHER_QUIET) or (idle is not None and idle < IDLE_LOADED):
        return "loaded"
    if steal >= STEAL_QUIET:
        return "steal"
    return "hog" if hog else "quiet"


def _read(path: str) -> str | None:
    try:
        with open(path, encoding="ascii") as fh:
            return fh.read().strip()
    except (OSError, UnicodeDecodeError):
        return None


def kernel(realtime: str = REALTIME, isolated: str = ISOLATED) -> dict:
    """``preempt_rt`` (bool), ``version`` (``uname -v``), ``isolated`` (the kernel's list,
    ``""``: none, None: unknown), ``allowed`` (the CPUs this process may run on)."""
    try:
        version = os.uname().version
    except AttributeError:
        version = ""
    rt = _read(realtime)
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        allowed = list(range(os.cpu_count() or 1))
    return {"preempt_rt": rt == "1" or "PREEMPT_RT" in version, "version": version,
            "isolated": _read(isolated), "allowed": allowed}


def describe(figures: dict) -> str:
    """One line: steal, other work, load (``unknown`` where not known)."""
    def pct(v):
        return "unknown" if v is None else f"{100 * v:.1f} %"

    def cores(v):
        return "unknown" if v is None else f"{v:.2f} CPUs"
    lo = [f"{v:.1f}" if v is not None else "unknown" for v in figures.get("load", [None, None])]
    return (f"steal {pct(figures.get('steal'))}, other work {cores(figures.get('other_cores'))}, "
            f"load average {lo[0]} -> {lo[-1]}")


__all__ = ["CpuTimes", "IDLE_LOADED", "OTHER_HOG", "OTHER_QUIET", "STEAL_QUIET", "Snapshot",
           "between", "condition", "describe", "kernel", "load_1m", "parse_stat", "process_cpu_s",
           "read_stat", "snapshot"]

"""What the loop gets on this host, measured as cyclictest measures it, and the error that adds.

The preflight's measurement (:mod:`piezo_control.realtime.check` judges it):

* :func:`measure` -- the loop's own thread (:class:`~piezo_control.realtime.loop.RealtimeLoop`
  on the monotonic clock, with the scheduling requests of
  :func:`~piezo_control.realtime.sched.make_thread_realtime`), the stage driver found by its
  entry point, the paper's law on the paper's pattern (the schemas' defaults) at ``fs``, for
  ``seconds``: every tick's row, what the system granted the running thread (asked of the
  kernel: its policy, its CPU set, ``VmLck`` of the process), the loop's counters and log
  lines, and the host over the run (:mod:`~piezo_control.realtime.host`). The main thread takes
  the ring's rows every :data:`DRAIN_S`, as the loop process's pipe threads wake; mlockall is
  undone at the end, so what follows allocates freely;
* :func:`lateness` -- p50 / p99 / p99.9 / max of the rows' lateness, the ticks more than one
  period late, the share within a period, the deadlines skipped, the loop's work;
* :func:`errors` -- the largest ``|x_true - x_d|`` in motion and at rest
  (:mod:`piezo_control.core.metrics`' windows);
* :func:`model` -- the starvation model (:mod:`~piezo_control.realtime.starvation`): the same
  loop under the ideal clock, on time and with every tick late by a draw from a measured
  lateness (seeds :data:`SEEDS`), over whole cycles of the pattern.

No rclpy; the driver comes by its entry point (no simulator import).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import os

import numpy as np

from piezo_control.core.cycle import ControlCycle
from piezo_control.core.joint_trajectory import JointTrajectory, knots_of
from piezo_control.core.metrics import windows_from_setpoints
from piezo_control.core.schemas import CONTROLLER, TRAJECTORY
from piezo_control.realtime import driver as drivers
from piezo_control.realtime import host
from piezo_control.realtime import starvation as sv
from piezo_control.realtime.clock import MonotonicClock
from piezo_control.realtime.handover import SAMPLE_FIELDS, SampleRing
from piezo_control.realtime.loop import RealtimeLoop
from piezo_control.realtime.sched import parse_cpus

SEEDS = (1, 2, 3)
DRAIN_S = 0.25            # the main thread takes the ring's rows this often
RING_S = 4.0              # the ring holds this many seconds of rows
_COL = {n: i for i, n in enumerate(SAMPLE_FIELDS)}
_KEEP = ("t", "x_d", "x_d_dot", "x_d_ddot", "x_true", "late_us", "work_us")


def setup(fs: float, cycles: int, driver: str = "sim") -> tuple:
    """``(controller values, trajectory, driver factory, driver values)`` at ``fs``: the
    schemas' defaults (the paper's gains and Fig. 3 pattern), ``cycles`` of the pattern."""
    cv = CONTROLLER.validate({"fs": fs})
    tr = TRAJECTORY.build(TRAJECTORY.validate({"fs": fs, "cycles": int(cycles)}))
    factory = drivers.load(driver)
    schema = getattr(factory, "SCHEMA", None)
    dv = {} if schema is None else schema.validate({"fs": fs} if "fs" in schema else {})
    return cv, tr, factory, dv


def _cycles(seconds: float, fs: float) -> int:
    one = TRAJECTORY.build(TRAJECTORY.validate({"fs": fs, "cycles": 1})).duration
    return max(1, math.ceil(seconds / one))


def _status(tid: int | None, sched: dict) -> dict:
    """What the system granted the running thread ``tid`` (each None: cannot be asked; all
    None without a thread)."""
    out = {"fifo": {"asked": sched["priority"], "granted": None},
           "affinity": {"asked": parse_cpus(sched["cpus"]) if sched["cpus"] else [],
                        "granted": None},
           "memory_lock": {"asked": sched["lock_memory"], "granted": None}}
    if tid is None:
        return out
    try:
        out["fifo"]["granted"] = os.sched_getscheduler(tid) == os.SCHED_FIFO
        got = sorted(os.sched_getaffinity(tid))
        out["affinity"]["cpus"] = got
        out["affinity"]["granted"] = got == sorted(set(out["affinity"]["asked"]))
    except (AttributeError, OSError, ValueError):
        pass
    locked = _vm_locked_kb()
    if locked is not None:
        out["memory_lock"]["granted"] = locked > 0
    return out


def _vm_locked_kb() -> int | None:
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmLck:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return None


def _unlock() -> None:
    """Undo mlockall once measured: the model after it allocates freely (a memlock limit)."""
    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").munlockall()
    except (OSError, AttributeError):
        pass


def measure(fs: float, seconds: float, sched: dict, *, spin_ns: int = 0, driver: str = "sim",
            say=None) -> dict:
    """The loop's thread on the monotonic clock for ``seconds``: its rows (``_KEEP``), the
    scheduling granted, the loop's counters and log, and the host's figures."""
    say = say or (lambda line: None)
    cv, tr, factory, dv = setup(fs, _cycles(seconds + 1.0, fs), driver)
    period_ns = round(1e9 / fs)
    ticks = max(1, round(seconds * fs))
    clock = MonotonicClock(spin_ns)
    try:
        drv = factory(dv, clock)
    except Exception as exc:    # a lab's driver that cannot be built: one line
        raise drivers.DriverError(f"stage driver {driver!r} could not be built: "
                                  f"{type(exc).__name__}: {exc}") from None
    drivers.check_limits(drv, cv["v_min"], cv["v_max"])
    cycle = ControlCycle(cv, origin_ns=None)
    ring = SampleRing(max(1024, math.ceil(RING_S * fs)))
    loop = RealtimeLoop(drv, cycle, period_ns, clock, ring=ring, sched=sched, max_ticks=ticks)
    # "start now": at the first tick, whenever the thread's start (mlockall of a large process
    # takes a while on a busy host) lets it come, so every run covers the pattern from its start
    loop.post(("setpoint", JointTrajectory(0, knots_of(tr))))
    cols = [_COL[n] for n in _KEEP]
    parts, since, lost, status, logs = [], 0, 0, None, []
    before = host.snapshot(host.process_cpu_s())
    loop.start()
    try:
        while True:
            done = loop.finished.wait(DRAIN_S)
            rows, since, n_lost = ring.read(since)
            parts.append(rows[:, cols])
            lost += n_lost
            while len(loop.logs):
                level, text = loop.logs.take()
                logs.append((level, text))
                if level != "info":
                    say(text)                       # a refusal: one line, and on we run
            if status is None and loop.running:
                status = _status(loop._thread.native_id, sched)
            if done:
                break
    finally:
        loop.stop()
        _unlock()
    after = host.snapshot(host.process_cpu_s())
    if status is None:                              # ended before it was asked (tiny runs)
        status = _status(None, sched)
    for level, text in logs:
        for key, words in (("fifo", "SCHED_FIFO"), ("affinity", "cpu_affinity"),
                           ("memory_lock", "lock_memory")):
            if level != "info" and words in text:
                status[key]["detail"] = text
    status["timer_slack"] = {"granted": not any("timer slack" in t for _, t in logs)}
    data = np.concatenate(parts) if parts else np.zeros((0, len(cols)))
    figures = host.between(before, after)
    figures["condition"] = host.condition(figures)
    return {"rows": {n: data[:, i] for i, n in enumerate(_KEEP)}, "scheduling": status,
            "loop": {"ticks": loop.ticks, "late_ticks": loop.late_ticks,
                     "skipped": loop.skipped, "max_late_ns": loop.max_late_ns,
                     "cpu_per_tick_us": loop.cpu_per_tick_us, "lost_rows": lost,
                     "error": loop.error},
            "logs": [list(x) for x in logs], "host": figures, "trajectory_s": tr.duration}


def lateness(rows: dict, loop: dict, fs: float) -> dict:
    """The lateness figures of a run's rows (us) and the loop's counters."""
    late = rows["late_us"]
    work = rows["work_us"]
    period_us = 1e6 / fs
    n = len(late)

    def pct(q, a=late):
        return float(np.percentile(a, q)) if len(a) else math.nan
    over = int(np.count_nonzero(late > period_us))
    ticks, skipped = loop["ticks"], loop["skipped"]
    return {"ticks": n, "p50_us": pct(50), "p99_us": pct(99), "p999_us": pct(99.9),
            "max_us": float(late.max()) if n else math.nan, "over_period": over,
            "over_period_share": over / n if n else math.nan,
            "within_share": 1.0 - over / n if n else math.nan,
            "skipped": skipped, "grid_share": ticks / (ticks + skipped) if ticks else math.nan,
            "work_p50_us": pct(50, work), "work_p99_us": pct(99, work),
            "cpu_per_tick_us": loop["cpu_per_tick_us"], "lost_rows": loop["lost_rows"]}


def errors(t, x_true, x_d, x_d_dot, x_d_ddot, t_end: float) -> dict:
    """Largest ``|x_true - x_d|`` in motion and at rest (``piezo_control.core.metrics``'
    windows) over the samples with ``0 <= t <= t_end`` (the trajectory's time) and a truth."""
    t = np.asarray(t, dtype=float)
    keep = np.isfinite(t) & (t >= 0.0) & (t <= t_end) & np.isfinite(x_true)
    t, e = t[keep], np.abs(np.asarray(x_true)[keep] - np.asarray(x_d)[keep])
    if not len(t):
        return {"motion_m": math.nan, "rest_m": math.nan, "samples": 0}
    motion, steady = windows_from_setpoints(t, np.asarray(x_d_dot)[keep],
                                            np.asarray(x_d_ddot)[keep])

    def mx(mask):
        return float(e[mask].max()) if mask.any() else math.nan
    return {"motion_m": mx(motion), "rest_m": mx(steady), "samples": int(len(t))}


def _run_errors(run: sv.Run, t_end: float) -> dict:
    r = run.rows
    return errors(r[:, _COL["t"]], r[:, _COL["x_true"]], r[:, _COL["x_d"]],
                  r[:, _COL["x_d_dot"]], r[:, _COL["x_d_ddot"]], t_end)


def model(fs: float, late_ns, seconds: float, seeds=SEEDS, driver: str = "sim") -> dict:
    """The starvation model: the loop under the ideal clock over whole cycles of the pattern
    covering ``seconds``, on time and with every tick late by a draw from ``late_ns`` (each
    seed); the errors of each and the worst seed's."""
    cv, tr, factory, dv = setup(fs, _cycles(seconds, fs), driver)
    t_end = tr.duration - 1.0 / fs        # before the stop ramp
    on_time = _run_errors(sv.run(cv, tr, driver_values=dv, factory=factory), t_end)
    draws = [max(0, int(v)) for v in late_ns]
    each = [_run_errors(sv.run(cv, tr, driver_values=dv, factory=factory,
                               lateness=sv.Lateness(draws=draws, seed=s)), t_end)
            for s in seeds]
    return {"seconds": tr.duration, "seeds": list(seeds), "on_time": on_time, "each": each,
            "motion_m": max(e["motion_m"] for e in each),
            "rest_m": max(e["rest_m"] for e in each)}


__all__ = ["DRAIN_S", "SEEDS", "errors", "lateness", "measure", "model", "setup"]

"""The preflight: can this PC run the loop? ``python -m piezo_control.realtime.check``.

    python -m piezo_control.realtime.check [--fs 2500] [--seconds 30] [--json]

It measures (:mod:`~piezo_control.realtime.measure`) what the loop will get, as cyclictest
does for C: the loop's own thread (:class:`~piezo_control.realtime.loop.RealtimeLoop` on the
monotonic clock) with the scheduling requests the controller makes
(:func:`~piezo_control.realtime.sched.make_thread_realtime`: SCHED_FIFO ``--priority``,
``--cpus``, 1 ns timer slack, mlockall), the ``sim`` stage driver (found by its entry point)
and the paper's law on the paper's pattern, for ``--seconds``. It reports:

* whether FIFO, the CPU affinity and the memory lock were granted (asked of the system for the
  running thread, not read from the log);
* the lateness of every tick (its wake-up after its deadline): p50 / p99 / p99.9 / max, the
  ticks more than one period late, the deadlines skipped, the loop's work per tick;
* the host during the run (:mod:`~piezo_control.realtime.host`): CPU steal, the other work on
  the CPUs, the load average; "unknown" where there is no ``/proc/stat``;
* the error the measured lateness adds: the starvation model
  (:mod:`~piezo_control.realtime.starvation`: the same loop under the ideal clock, every tick
  late by an amount drawn from this run's lateness, three seeds, ``--model-seconds`` of
  the pattern, the worst seed) against the same run on time; and this run's own error (the sim
  stage on the real clock);
* one verdict at this ``fs`` and the one change most likely to help (:func:`advice`).

The verdict (:func:`verdict`) judges the worse of the predicted error and this run's own, and
the share of ticks within one period, against the project's real-time goals:

* **ready** (exit 0): motion max <= 1 um, rest max <= 0.06 um, >= 99.8 % of ticks within a
  period (the goals of a quiet host);
* **marginal** (exit 1): motion max <= 1.5 um, rest max <= 0.1 um, >= 98 % within a period (the
  goals under steal or beside one CPU hog);
* **not ready** (exit 2): anything worse.

A refused request costs one line and the check runs on. Bad arguments: one line, exit 2. No
rclpy, no simulator import (the driver comes by its entry point).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

from piezo_control.core.rules import ParamError
from piezo_control.core.schemas import CONTROLLER
from piezo_control.realtime import driver as drivers
from piezo_control.realtime import host
from piezo_control.realtime.measure import errors, lateness, measure, model
from piezo_control.realtime.sched import parse_cpus

READY, MARGINAL, NOT_READY = "ready", "marginal", "not ready"
EXIT = {READY: 0, MARGINAL: 1, NOT_READY: 2}
#: verdict -> (motion max m, rest max m, share of ticks within one period): at most, at most,
#: at least. Ready: the quiet-host goals; marginal: the goals under steal or one CPU hog.
THRESHOLDS = {READY: (1.0e-6, 0.06e-6, 0.998), MARGINAL: (1.5e-6, 0.1e-6, 0.98)}
PRIORITY = 50             # what `--realtime` and the launch file ask: ros2_control's default
MODEL_MAX_S = 30.0        # the model's default length: the run's, at most this
MAX_SECONDS = 3600.0


# --- the verdict and the advice (pure: hand-checked in the tests) ------------------------------

def verdict(within: float, motion_m: float, rest_m: float) -> tuple:
    """``(verdict, misses)``: the best verdict whose thresholds all hold, and the figures that
    keep it from the next better one (NaN meets nothing)."""
    figures = (("motion max", motion_m, False), ("rest max", rest_m, False),
               ("ticks within a period", within, True))
    misses = []
    for name in (READY, MARGINAL):
        lim = THRESHOLDS[name]
        failed = [f"{label} {_fmt(label, v)} {'<' if at_least else '>'} {_fmt(label, limit)}"
                  for (label, v, at_least), limit in zip(figures, lim)
                  if not (v >= limit if at_least else v <= limit)]
        if not failed:
            return name, misses
        misses = misses or failed
    return NOT_READY, misses


def _fmt(label: str, v: float) -> str:
    if not isinstance(v, (int, float)) or not math.isfinite(v):
        return "unknown"
    return f"{100 * v:.2f} %" if "within" in label else f"{v * 1e6:.3g} um"


def advice(doc: dict) -> str | None:
    """The one change most likely to help, from a check's figures (None when ready). In order:
    FIFO asked and refused; the loop's work near its period (a lower ``fs``); CPU steal (a host
    that does not steal); other work on the CPUs and none isolated (isolcpus); no PREEMPT_RT
    kernel; no CPU isolated for the loop; else a lower ``fs``."""
    if doc["verdict"] == READY:
        return None
    s, lt, h, k = doc["scheduling"], doc["lateness"], doc["host"], doc["kernel"]
    period_us = 1e6 / doc["fs"]
    if s["fifo"]["asked"] and s["fifo"]["granted"] is False:
        return ("let the loop run at SCHED_FIFO: the system refused it; run as a user with an "
                "rtprio limit (/etc/security/limits.conf: '@realtime - rtprio 99', or "
                "'ulimit -r 99') or with CAP_SYS_NICE")
    if lt["work_p50_us"] > 0.5 * period_us:
        return (f"a lower fs: the loop's work takes {lt['work_p50_us']:.0f} us of its "
                f"{period_us:.0f} us period (median); a slower or busier CPU cannot keep up")
    if h.get("steal") is not None and h["steal"] >= host.STEAL_QUIET:
        return (f"a host that does not steal: the hypervisor took {100 * h['steal']:.1f} % of "
                "the CPUs during the run (bare metal, or a VM with dedicated vCPUs)")
    cpu = k["allowed"][-1] if k["allowed"] else 1
    isolate = (f"isolate a CPU for the loop: boot with isolcpus={cpu} nohz_full={cpu} and set "
               f"cpu_affinity: '{cpu}'")
    isolated = _isolated_cpus(k.get("isolated"))
    pinned = set(s["affinity"]["asked"] or ())
    on_isolated = bool(isolated) and bool(pinned) and pinned <= isolated
    other = h.get("other_cores")
    if other is not None and other >= host.OTHER_QUIET and not on_isolated:
        return (f"{isolate} (other work kept {other:.1f} CPUs busy during the run), or stop "
                "that work")
    if not k["preempt_rt"]:
        return f"a PREEMPT_RT kernel (this one: '{k['version']}')"
    if not on_isolated:
        return isolate
    return f"a lower fs (this one: {doc['fs']:g} Hz)"


def _isolated_cpus(text) -> set:
    """The kernel's CPU list (``"2-3,5"``) as a set; empty or unknown: empty."""
    out = set()
    for part in (text or "").split(","):
        part = part.strip()
        if not part:
            continue
        lo, _, hi = part.partition("-")
        try:
            out.update(range(int(lo), int(hi or lo) + 1))
        except ValueError:
            return set()
    return out


def check(fs: float, seconds: float, sched: dict, *, spin_ns: int = 0,
          model_seconds: float | None = None, driver: str = "sim", say=None) -> dict:
    """The whole preflight: measure, model, judge (see the module docstring)."""
    m = measure(fs, seconds, sched, spin_ns=spin_ns, driver=driver, say=say)
    if not m["loop"]["ticks"]:
        raise drivers.DriverError(m["loop"]["error"] or "the loop made no tick")
    rows = m["rows"]
    lt = lateness(rows, m["loop"], fs)
    # this run's own error: the trajectory's time from its start, before the run's end
    run_t = rows["t"]
    end = min(m["trajectory_s"], float(np.nanmax(run_t)) if len(run_t) and
              np.isfinite(run_t).any() else 0.0)
    own = errors(run_t, rows["x_true"], rows["x_d"], rows["x_d_dot"], rows["x_d_ddot"], end)
    ms = model_seconds if model_seconds is not None else min(seconds, MODEL_MAX_S)
    pred = model(fs, np.rint(rows["late_us"] * 1e3), ms, driver=driver)
    judged = {"motion_m": _worst(pred["motion_m"], own["motion_m"]),
              "rest_m": _worst(pred["rest_m"], own["rest_m"]), "within": lt["within_share"]}
    v, misses = verdict(judged["within"], judged["motion_m"], judged["rest_m"])
    doc = {"fs": fs, "seconds": seconds, "driver": driver, "scheduling": m["scheduling"],
           "lateness": lt, "host": m["host"], "kernel": host.kernel(),
           "cores": os.cpu_count(), "logs": m["logs"],
           "error": {"on_time": pred["on_time"], "predicted": pred, "this_run": own},
           "judged": judged, "verdict": v, "misses": misses,
           "thresholds": {k: {"motion_max_m": a, "rest_max_m": b, "within_share": c}
                          for k, (a, b, c) in THRESHOLDS.items()},
           "loop_error": m["loop"]["error"]}
    doc["change"] = advice(doc)
    return doc


def _worst(a: float, b: float) -> float:
    """The larger, NaN where either is (a figure that could not be measured meets nothing)."""
    return max(a, b) if math.isfinite(a) and math.isfinite(b) else math.nan


# --- the report --------------------------------------------------------------------------------

def _granted(entry: dict, asked_text: str) -> str:
    g = entry.get("granted")
    word = "granted" if g else "unknown" if g is None else "REFUSED"
    detail = entry.get("detail")
    return f"  {asked_text:<24} {word}" + (f" ({detail})" if detail and not g else "")


def _um(v: float, digits: int = 3) -> str:
    return "-" if not math.isfinite(v) else f"{v * 1e6:.{digits}f}"


def text(doc: dict) -> str:
    """The report, as printed."""
    s, lt, h, k = doc["scheduling"], doc["lateness"], doc["host"], doc["kernel"]
    iso = k["isolated"]
    out = [f"preflight: {doc['seconds']:g} s at {doc['fs']:g} Hz (period "
           f"{1e6 / doc['fs']:.0f} us), stage driver {doc['driver']}, {doc['cores']} CPUs, "
           f"kernel '{k['version']}' ({'' if k['preempt_rt'] else 'not '}PREEMPT_RT), "
           f"isolated CPUs: {iso or ('none' if iso is not None else 'unknown')}",
           "scheduling of the loop thread:"]
    f = s["fifo"]
    out.append(_granted(f, f"SCHED_FIFO {f['asked']}") if f["asked"] else
               "  SCHED_FIFO               not asked (--priority 0)")
    a = s["affinity"]
    out.append(_granted(a, f"CPU affinity {a['asked']}") if a["asked"] else
               "  CPU affinity             not asked (--cpus)")
    ml = s["memory_lock"]
    out.append(_granted(ml, "memory lock (mlockall)") if ml["asked"] else
               "  memory lock (mlockall)   not asked")
    out.append("  timer slack 1 ns         " + ("granted" if s["timer_slack"]["granted"]
                                               else "REFUSED"))
    out += [f"lateness of {lt['ticks']} ticks (us): p50 {lt['p50_us']:.0f}, p99 "
            f"{lt['p99_us']:.0f}, p99.9 {lt['p999_us']:.0f}, max {lt['max_us']:.0f}",
            f"  more than one period late: {lt['over_period']} ticks "
            f"({100 * lt['over_period_share']:.2f} %; within a period "
            f"{100 * lt['within_share']:.2f} %), deadlines skipped: {lt['skipped']}",
            f"  the loop's work p50 / p99: {lt['work_p50_us']:.0f} / {lt['work_p99_us']:.0f} "
            f"us, CPU per tick {lt['cpu_per_tick_us']:.0f} us"
            + (f"; {lt['lost_rows']} rows lost to the reader" if lt["lost_rows"] else ""),
            f"host during the run: {host.describe(h)} ({h['condition']})"]
    e = doc["error"]
    p = e["predicted"]
    out += ["error, |true - desired| (um; the sim stage, the paper's gains and pattern):",
            "                                   motion max   rest max",
            f"  on time (ideal clock)             {_um(e['on_time']['motion_m']):>10}"
            f"   {_um(e['on_time']['rest_m'], 4):>8}",
            f"  with the measured lateness        {_um(p['motion_m']):>10}"
            f"   {_um(p['rest_m'], 4):>8}   (model: {len(p['seeds'])} seeds x "
            f"{p['seconds']:.1f} s, the worst)",
            f"  this run (the real clock)         {_um(e['this_run']['motion_m']):>10}"
            f"   {_um(e['this_run']['rest_m'], 4):>8}"]
    r, mg = THRESHOLDS[READY], THRESHOLDS[MARGINAL]
    v = doc["verdict"]
    out.append(f"verdict at {doc['fs']:g} Hz: {v.upper()} (exit {EXIT[v]}; judged: the worse "
               f"error, ready: motion <= {r[0] * 1e6:g} um, rest <= {r[1] * 1e6:g} um, >= "
               f"{100 * r[2]:g} % within a period; marginal: {mg[0] * 1e6:g} um, "
               f"{mg[1] * 1e6:g} um, {100 * mg[2]:g} %)")
    if doc["misses"]:
        out.append("  short of ready: " + "; ".join(doc["misses"]))
    if doc["change"]:
        out.append("  the change most likely to help: " + doc["change"])
    if h["condition"] not in ("quiet", "unknown"):
        out.append(f"  this host was not quiet during the run ({h['condition']}): the figures "
                   "are this moment's; run it again when the PC is as it will be in use")
    return "\n".join(out)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m piezo_control.realtime.check",
        description="Can this PC run the loop? Measures the loop thread's lateness with the "
                    "sim stage driver, predicts the error it adds and says ready (exit 0), "
                    "marginal (1) or not ready (2).",
        epilog="Thresholds: ready when motion max <= 1 um, rest max <= 0.06 um and >= 99.8 %% "
               "of ticks within a period; marginal at 1.5 um, 0.1 um, 98 %%. doc/realtime.md, "
               "'Is my PC ready?'.")
    ap.add_argument("--fs", type=float, default=2500.0, help="the loop's rate, Hz (2500)")
    ap.add_argument("--seconds", type=float, default=30.0, help="seconds to measure (30)")
    ap.add_argument("--priority", type=int, default=PRIORITY,
                    help=f"SCHED_FIFO priority of the loop thread, 0: not asked ({PRIORITY}, "
                         "as thread_priority)")
    ap.add_argument("--cpus", default="", help="CPUs to pin the loop thread to, e.g. '1' "
                                               "(as cpu_affinity; default: not asked)")
    ap.add_argument("--no-lock-memory", action="store_true",
                    help="do not ask for mlockall (lock_memory)")
    ap.add_argument("--spin", type=float, default=0.0,
                    help="seconds the thread spins before each deadline (spin_before_deadline)")
    ap.add_argument("--model-seconds", type=float, default=None,
                    help=f"seconds of the pattern the model runs per seed (the run's, at most "
                         f"{MODEL_MAX_S:g})")
    ap.add_argument("--driver", default="sim", help="the stage driver (an entry point; sim)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    a = ap.parse_args(argv)
    if not 0.0 < a.seconds <= MAX_SECONDS:
        ap.error(f"--seconds: more than 0, at most {MAX_SECONDS:g}")
    if a.model_seconds is not None and not 0.0 < a.model_seconds <= MAX_SECONDS:
        ap.error(f"--model-seconds: more than 0, at most {MAX_SECONDS:g}")
    if not 0 <= a.priority <= 99:
        ap.error("--priority: 0 .. 99")
    if not 0.0 <= a.spin < 1.0 / max(a.fs, 1e-9):
        ap.error("--spin: 0 or more, less than a period")
    try:
        parse_cpus(a.cpus)
        CONTROLLER.validate({"fs": a.fs})
    except ParamError as exc:
        ap.error(str(exc))
    except ValueError:
        ap.error(f"--cpus {a.cpus!r}: a comma-separated list of CPU numbers")
    sched = {"priority": a.priority, "cpus": a.cpus, "lock_memory": not a.no_lock_memory}

    def say(line):
        print(f"check: {line}", file=sys.stderr, flush=True)
    try:
        drivers.load(a.driver)
    except drivers.DriverError as exc:
        say(str(exc))
        return 2
    say(f"measuring {a.seconds:g} s at {a.fs:g} Hz with the {a.driver} stage driver ...")
    try:
        doc = check(a.fs, a.seconds, sched, spin_ns=int(a.spin * 1e9),
                    model_seconds=a.model_seconds, driver=a.driver, say=say)
    except (drivers.DriverError, ParamError) as exc:
        print(f"check: {exc}", file=sys.stderr)
        return 2
    if doc["loop_error"]:
        say(f"the loop: {doc['loop_error']}")
    print(json.dumps(_jsonable(doc), indent=1) if a.json else text(doc))
    return EXIT[doc["verdict"]]


if __name__ == "__main__":
    sys.exit(main())

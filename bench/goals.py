"""The goal verdicts of BENCHMARKS.md: each goal of the benchmarks with the numbers measured
for it and whether it was met, computed from the bench's result dict."""

from __future__ import annotations

import math

import numpy as np

from bench.common import TUNED_LAW_PROOF, um
from bench.text import PAPER_LAW, TUNED_LAW, TUNED_PID, num, pct


def goals(res: dict) -> list:
    """The goals, each with the measured numbers and met / not met."""
    S = res["sections"]
    ros = S.get("ros", {})
    return (_tracking(S.get("tracking", {}))
            + _robustness(S.get("robustness", {}).get("controllers", {}))
            + _lockstep(ros) + _composed(ros) + _recording(ros))


def _tracking(tr: dict) -> list:
    """The tuned law against the tuned PID on the nominal plant."""
    out = []
    if TUNED_LAW in tr and TUNED_PID in tr:
        a = tr[TUNED_LAW]["max_abs_error_motion_m"]
        b = tr[TUNED_PID]["max_abs_error_motion_m"]
        out.append({"goal": "nominal plant: tuned law's max error during motion <= tuned PID's",
                    "met": bool(a <= b),
                    "detail": f"tuned law {um(a, 4)} um vs tuned PID {um(b, 4)} um"})
    return out


def _robustness(rob: dict) -> list:
    """Each law's p95 error of the sweep against a fifth of the tuned PID's."""
    out = []
    if TUNED_PID in rob:
        pid_p95 = rob[TUNED_PID]["max_error_motion_m"]["p95"]
        for name in (PAPER_LAW, TUNED_LAW, TUNED_LAW_PROOF):
            if name in rob:
                p95 = rob[name]["max_error_motion_m"]["p95"]
                out.append({"goal": f"robustness sweep: {name}'s p95 max error during motion "
                                    "<= 1/5 of the tuned PID's",
                            "met": bool(p95 <= pid_p95 / 5.0),
                            "detail": f"{um(p95)} um vs tuned PID {um(pid_p95)} um "
                                      f"(ratio {num(p95 / pid_p95 if pid_p95 else math.nan)})"})
    return out


def _lockstep(ros: dict) -> list:
    """The lockstep graph: 1x real time, and 0.6 of the ping-pong."""
    ls = ros.get("lockstep", {})
    out = []
    if ls.get("ok"):
        real_time, pingpong = lockstep_goals_met(ls)
        out.append({"goal": "lockstep graph >= 1x real time at 2.5 kHz",
                    "met": real_time,
                    "detail": f"{ls['steps_per_s']:.0f} steps/s "
                              f"({ls['real_time_factor_2500hz']:.2f}x)"})
        if "ratio_to_pingpong_events" in ls:
            near = ls.get("beside", {})
            out.append({"goal": "lockstep graph >= 0.6 of the bare rclpy ping-pong (same "
                                "executor as the nodes: EventsExecutor)",
                        "met": pingpong,
                        "detail": (f"median ratio {num(near.get('median_ratio'), '{:.2f}')} over "
                                   f"{len(near.get('ratios', []))} run(s), each with a ping-pong "
                                   "right after it ("
                                   + ", ".join(f"{r:.2f}" for r in near.get("ratios", []))
                                   + "); against the ping-pong at the start: "
                                   f"{ls['ratio_to_pingpong_events']:.2f} (SingleThreadedExecutor: "
                                   f"{num(ls.get('ratio_to_pingpong_single'), '{:.2f}')})")})
    else:
        out.append({"goal": "lockstep graph >= 1x real time and >= 0.6 of ping-pong",
                    "met": False, "detail": "not measured: " + str(ls.get("reason", "skipped"))})
    return out


def _composed(ros: dict) -> list:
    """The composed graph: 1x real time, and 0.6 of the two-process ping-pong."""
    cp = ros.get("composed", {})
    out = []
    if cp.get("ok"):
        out.append({"goal": "composed lockstep graph (the three nodes in one process, "
                            "piezo_loop) >= 1x real time at 2.5 kHz",
                    "met": bool(cp["median_steps_per_s"] >= 2500.0),
                    "detail": f"median {cp['median_steps_per_s']:.0f} steps/s "
                              f"({cp['real_time_factor_2500hz']:.2f}x) over "
                              f"{len(cp['runs'])} run(s)"})
        r2 = cp.get("median_ratio_to_pingpong_two_processes")
        out.append({"goal": "composed lockstep graph >= 0.6 of the bare rclpy ping-pong "
                            "between two processes",
                    "met": bool(r2 is not None and r2 >= 0.6),
                    "detail": f"median ratio {num(r2, '{:.2f}')}; it does not cross processes, "
                              "so against a ping-pong between two nodes of one process (its "
                              "own limit) it is "
                              f"{num(cp.get('median_ratio_to_pingpong_one_process'), '{:.2f}')}"})
    return out


def _recording(ros: dict) -> list:
    """Recording costs the lockstep loop at most 10 %."""
    rc = ros.get("recording", {})
    out = []
    if rc.get("ok"):
        out.append({"goal": "recording slows the lockstep loop by <= 10 %",
                    "met": bool(rc["cost"] <= 0.10),
                    "detail": f"{pct(rc['cost'])} (median of {rc['pairs']} alternating "
                              f"pair(s), ratios {', '.join(f'{r:.2f}' for r in rc['ratios'])}); "
                              "subscribers that take nothing alone cost "
                              f"{pct(rc['null_cost'])}"})
    elif ros and not ros.get("lockstep", {}).get("skipped"):
        out.append({"goal": "recording slows the lockstep loop by <= 10 %",
                    "met": False, "detail": "not measured: " + str(rc.get("reason", "skipped"))})
    return out


def lockstep_goals_met(ls: dict) -> tuple:
    """(>= 1x real time at 2.5 kHz, >= 0.6 of the EventsExecutor ping-pong) of a lockstep run:
    the ratio is the median over the runs each measured next to a ping-pong (``beside``), as
    this machine's speed changes within minutes; the ratio to the ping-pong at the start only
    where there is none."""
    ratio = ls.get("beside", {}).get("median_ratio")
    if ratio is None:
        ratio = ls.get("ratio_to_pingpong_events", 0.0)
    return bool(ls["steps_per_s"] >= 2500.0), bool(ratio >= 0.6)


# --- the real-time loop (bench.realtime) ------------------------------------------------------------
# A goal is set for a host: "quiet" (the goals of a quiet host), "steal" or "hog" (under CPU
# steal of 2 % and more, or beside one CPU hog), named for each run from the steal and the other
# work measured beside it (piezo_control.realtime.host.condition). Runs on a loaded host (other
# work beside the bench's own) or an unknown one are reported and judged against nothing. A goal
# holds when the worst of its runs meets it; the median is given beside the worst.

def _f(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _within(r) -> float:
    return 1.0 - _f(r["timing"]["late_over_period"])


HOG_MODES = ("hog", "xyz_hog")     # the modes run beside one busy process
XYZ_MODES = ("xyz", "xyz_hog")     # one controller, one loop for the joints x, y, z
BUFFERED_HORIZON_S = 0.01          # the buffered mode: the sim driver's course_horizon


def condition(r: dict) -> str:
    """The host of a run of ``bench.realtime``: quiet, steal, hog, loaded or unknown."""
    from piezo_control.realtime.host import condition as of
    return of(r.get("host"), hog=r.get("mode") in HOG_MODES)


def _host(key):
    return lambda r: (r.get("host") or {}).get(key)


def _xy(key):
    return lambda r: (r.get("xy") or {}).get(key)     # a run of one joint has no XY path


#: a run's figures: name -> (label, of a run, True: more is better, format)
FIGURES = {
    "within": ("ticks within a period", _within, True, "{:.2%}"),
    "late_p999_us": ("lateness p99.9", lambda r: r["timing"]["late_p999_us"], False,
                     "{:.0f} us"),
    "late_max_us": ("lateness max", lambda r: r["timing"]["late_max_us"], False, "{:.0f} us"),
    "max_motion_um": ("max error in motion", lambda r: r["errors"]["max_motion_um"], False,
                      "{:.3f} um"),
    "p999_motion_um": ("p99.9 error in motion", lambda r: r["errors"]["p999_motion_um"],
                       False, "{:.3f} um"),
    "rms_motion_um": ("RMS error in motion", lambda r: r["errors"]["rms_motion_um"], False,
                      "{:.3f} um"),
    "max_rest_um": ("max error at rest", lambda r: r["errors"]["max_rest_um"], False,
                    "{:.4f} um"),
    "p999_rest_um": ("p99.9 error at rest", lambda r: r["errors"]["p999_rest_um"], False,
                     "{:.4f} um"),
    "safe_state_entries": ("safe-state entries", lambda r: r["safe_state_entries"], False,
                           "{:.0f}"),
    "work_p50_us": ("loop work (median)", lambda r: r["timing"]["work_p50_us"], False,
                    "{:.1f} us"),
    "xy_max_um": ("XY path max error", _xy("max_xy_error_um"), False, "{:.3f} um"),
    "xy_rms_um": ("XY path RMS error", _xy("rms_xy_error_um"), False, "{:.3f} um"),
    "cpu_loop_thread_us": ("loop CPU per tick", lambda r: r.get("cpu_loop_thread_us"), False,
                           "{:.1f} us"),
    "steal": ("steal", _host("steal"), False, "{:.1%}"),
    "other_cores": ("other work", _host("other_cores"), False, "{:.2f} CPUs"),
}

PAPER_MODES = ("quiet", "no_recorder")     # the paper's gains at FIFO, recorded or not
QUIET = ("quiet",)
STRESSED = ("steal", "hog")
#: the host conditions a goal group is judged on, and what the text calls them
GROUPS = {"quiet host": QUIET, "steal >= 2 % or one CPU hog": STRESSED,
          "5-minute run": ("quiet", "steal"), "in process": ()}

# (goal, group, modes, figure, limit): at least ``limit`` where more is better, else at most
LOOP_GOALS = (
    ("quiet host: ticks within one period >= 99.8 %", "quiet host", PAPER_MODES, "within",
     0.998),
    ("quiet host: max error in motion <= 1 um", "quiet host", PAPER_MODES, "max_motion_um",
     1.0),
    ("quiet host: p99.9 error in motion <= 0.5 um", "quiet host", PAPER_MODES,
     "p999_motion_um", 0.5),
    ("quiet host: RMS error in motion <= 0.3 um", "quiet host", PAPER_MODES, "rms_motion_um",
     0.30),
    ("quiet host: max error at rest <= 0.06 um", "quiet host", PAPER_MODES, "max_rest_um",
     0.06),
    ("quiet host: p99.9 error at rest <= 0.03 um", "quiet host", PAPER_MODES, "p999_rest_um",
     0.03),
    ("quiet host: 0 safe-state entries", "quiet host", PAPER_MODES, "safe_state_entries", 0),
    ("quiet host: loop work <= 40 us per sample (median)", "quiet host", PAPER_MODES,
     "work_p50_us", 40.0),
    ("steal >= 2 % or one CPU hog: max error in motion <= 1.5 um",
     "steal >= 2 % or one CPU hog", PAPER_MODES + ("hog",), "max_motion_um", 1.5),
    ("steal >= 2 % or one CPU hog: max error at rest <= 0.1 um",
     "steal >= 2 % or one CPU hog", PAPER_MODES + ("hog",), "max_rest_um", 0.1),
    ("quiet host, FIFO not asked for (thread_priority 0): ticks within one period >= 98 %",
     "quiet host", ("no_fifo",), "within", 0.98),
    ("quiet host, stretch, config/tuned_law.yaml: RMS error in motion <= 0.05 um",
     "quiet host", ("tuned",), "rms_motion_um", 0.05),
    ("quiet host, stretch, config/tuned_law.yaml: p99.9 error in motion <= 0.2 um",
     "quiet host", ("tuned",), "p999_motion_um", 0.2),
    # the design beyond a held output: the stage's D/A follows the law's course while a tick
    # is late (a buffered, hardware-timed output; bench.realtime's buffered mode)
    *((f"quiet host, buffered output (course_horizon {BUFFERED_HORIZON_S * 1e3:g} ms): "
       f"{what}", "quiet host", ("buffered",), figure, limit)
      for what, figure, limit in (("max error in motion <= 1 um", "max_motion_um", 1.0),
                                  ("p99.9 error in motion <= 0.5 um", "p999_motion_um", 0.5),
                                  ("max error at rest <= 0.06 um", "max_rest_um", 0.06))),
    # the whole stage: one controller, one loop for x, y, z (each axis: the worst of the three)
    ("quiet host, 3 joints in one loop: XY path max error <= 1 um", "quiet host", ("xyz",),
     "xy_max_um", 1.0),
    ("quiet host, 3 joints in one loop: XY path RMS error <= 0.3 um", "quiet host", ("xyz",),
     "xy_rms_um", 0.3),
    ("quiet host, 3 joints in one loop: each axis's max error in motion <= 1 um", "quiet host",
     ("xyz",), "max_motion_um", 1.0),
    ("quiet host, 3 joints in one loop: each axis's max error at rest <= 0.06 um",
     "quiet host", ("xyz",), "max_rest_um", 0.06),
    ("quiet host, 3 joints in one loop: ticks within one period >= 99.8 %", "quiet host",
     ("xyz",), "within", 0.998),
    ("steal >= 2 % or one CPU hog, 3 joints in one loop: each axis's max error in motion "
     "<= 1.5 um", "steal >= 2 % or one CPU hog", XYZ_MODES, "max_motion_um", 1.5),
    ("steal >= 2 % or one CPU hog, 3 joints in one loop: each axis's max error at rest "
     "<= 0.1 um", "steal >= 2 % or one CPU hog", XYZ_MODES, "max_rest_um", 0.1),
)
CPU_RATIO = 2.0     # the loop's CPU per tick with 3 joints at most this many times one joint's
CPU_GOAL = ("quiet host, 3 joints in one loop: loop CPU per tick <= 2 x one joint's (the "
            "quiet run of the same round)")
TRAVEL_GOAL = ("in process: out-of-travel setpoints (100 um, 30 m, -50 um) refused, 0 um "
               "moved")
LONG_S = 300.0
LONG_GOALS = (
    ("5-minute run: max error in motion <= 2 um", "max_motion_um", 2.0),
    ("5-minute run: max error at rest <= 0.1 um", "max_rest_um", 0.1),
    ("5-minute run: 0 safe-state entries", "safe_state_entries", 0),
)


def _meets(v: float, limit: float, at_least: bool) -> bool:
    return v >= limit if at_least else v <= limit        # NaN meets nothing


def median_worst(runs: list, figure: str) -> tuple:
    """``(median, worst)`` of a figure over runs (worst: the least where more is better; NaN
    when a run lacks the figure, which meets no goal)."""
    _, of, at_least, _ = FIGURES[figure]
    vals = [_f(of(r)) for r in runs]
    finite = [v for v in vals if math.isfinite(v)]
    if not finite:
        return math.nan, math.nan
    worst = (min if at_least else max)(finite) if len(finite) == len(vals) else math.nan
    return float(np.median(finite)), worst


def _judge(goal: str, group: str, runs: list, figure: str, limit: float, others: list) -> dict:
    """One goal over ``runs`` (its group's); ``others``: the same modes' runs on other hosts."""
    label, of, at_least, fmt = FIGURES[figure]
    skipped = ""
    if others:
        counts = {}
        for r in others:
            counts[condition(r)] = counts.get(condition(r), 0) + 1
        skipped = "; not judged: " + ", ".join(f"{n} run(s) with host {c}" for c, n in
                                               sorted(counts.items()))
    if not runs:
        return {"goal": goal, "group": group, "met": None, "runs": 0,
                "detail": "not measured" + skipped}
    med, worst = median_worst(runs, figure)

    def show(v):
        return fmt.format(v) if math.isfinite(v) else "-"
    return {"goal": goal, "group": group, "runs": len(runs),
            "met": bool(all(_meets(_f(of(r)), limit, at_least) for r in runs)),
            "detail": f"median {show(med)}, worst {show(worst)} ({len(runs)} run(s)){skipped}"}


def realtime_loop(doc: dict) -> list:
    """The loop's goals judged from ``bench/results/realtime_loop.json`` (``bench.realtime``):
    each over the runs of its modes on its group's hosts (see above); ``met`` None where no
    run was made on such a host."""
    runs = [r for r in doc.get("runs", []) if r.get("ok")]
    out = []
    for goal, group, modes, figure, limit in LOOP_GOALS:
        mine = [r for r in runs if r["mode"] in modes]
        judged = [r for r in mine if condition(r) in GROUPS[group]]
        out.append(_judge(goal, group, judged, figure, limit,
                          [r for r in mine if r not in judged]))
    out.append(cpu_goal(doc))
    long = doc.get("long")
    for goal, figure, limit in LONG_GOALS:
        ok = [long] if long and long.get("ok") and _f(long["duration_s"]) >= LONG_S else []
        judged = [r for r in ok if condition(r) in GROUPS["5-minute run"]]
        g = _judge(goal, "5-minute run", judged, figure, limit,
                   [r for r in ok if r not in judged])
        if not ok:
            g["detail"] = "not measured" + (
                " (python -m bench.realtime --long)" if not long else
                f" ({long.get('reason')})" if not long.get("ok") else
                f" (the run was {_f(long['duration_s']):g} s)")
        out.append(g)
    fifo = [r for r in runs if r["mode"] != "over_topics" and _f(r["thread_priority"]) > 0]
    if fifo:
        counts = [len(r["fifo_threads"]) for r in fifo]
        out.append({"goal": "thread_priority > 0: the loop's thread alone at SCHED_FIFO",
                    "group": "any host", "met": all(c == 1 for c in counts),
                    "runs": len(fifo),
                    "detail": "threads of the controller at FIFO: "
                              + ", ".join(str(c) for c in counts) + f" ({len(fifo)} run(s))"})
    mem = doc.get("memory")
    goal = "10-minute run: RSS grows by <= 4 MiB after the first minute"
    if mem and mem.get("ok") and mem.get("rss", {}).get("ok"):
        m = mem["rss"]
        out.append({"goal": goal, "group": "any host", "met": bool(_f(m["growth_mib"]) <= 4.0),
                    "runs": 1,
                    "detail": f"{_f(m['growth_mib']):.2f} MiB over {_f(m['span_s']):.0f} s "
                              f"(from {_f(m['settle_s']):g} s on)"})
    else:
        out.append({"goal": goal, "group": "any host", "met": None, "runs": 0,
                    "detail": "not measured" + (
                        f": {mem.get('reason') or mem.get('rss', {}).get('reason')}" if mem
                        else " (python -m bench.realtime --memory)")})
    return out + travel(doc)


def cpu_pairs(doc: dict) -> list:
    """Each ``xyz`` run beside the one-joint ``quiet`` run of the same round of the same bench
    command (``batch``, ``round``: the same minutes): ``{"round", "three_us", "one_us",
    "ratio", "hosts": (the xyz run's, the quiet run's)}``, the loop thread's CPU per tick
    (``cpu_loop_thread_us``) of each."""
    runs = [r for r in doc.get("runs", []) if r.get("ok") and r.get("round") is not None]
    one = {(r.get("batch"), r["round"]): r for r in runs if r["mode"] == "quiet"}
    out = []
    for r in runs:
        q = one.get((r.get("batch"), r["round"])) if r["mode"] == "xyz" else None
        if q is None:
            continue
        a, b = _f(r.get("cpu_loop_thread_us")), _f(q.get("cpu_loop_thread_us"))
        out.append({"round": r["round"], "three_us": a, "one_us": b,
                    "ratio": a / b if b > 0 else math.nan,
                    "hosts": (condition(r), condition(q))})
    return out


def cpu_goal(doc: dict) -> dict:
    """:data:`CPU_GOAL` over the pairs of :func:`cpu_pairs` whose two runs had a quiet host,
    by the largest ratio (the median beside); the others' ratios said, not judged."""
    pairs = cpu_pairs(doc)
    judged = [p for p in pairs if p["hosts"] == ("quiet", "quiet")]
    others = [p for p in pairs if p not in judged]
    skipped = ("; not judged: " + ", ".join(f"{p['ratio']:.2f} (hosts {p['hosts'][0]} / "
                                            f"{p['hosts'][1]})" for p in others)
               if others else "")
    if not judged:
        return {"goal": CPU_GOAL, "group": "quiet host", "met": None, "runs": 0,
                "detail": "not measured" + ("" if pairs else " (an xyz run is set against the "
                                            "quiet run of its round: run both)") + skipped}
    ratios = [p["ratio"] for p in judged]
    worst = max(ratios) if all(math.isfinite(v) for v in ratios) else math.nan
    each = ", ".join(f"{p['three_us']:.0f} / {p['one_us']:.0f} us" for p in judged)
    return {"goal": CPU_GOAL, "group": "quiet host", "runs": len(judged),
            "met": bool(all(_meets(v, CPU_RATIO, False) for v in ratios)),
            "detail": f"median {np.median(ratios):.2f}, worst {worst:.2f} ({len(judged)} "
                      f"pair(s), 3 joints / 1 joint: {each})" + skipped}


def travel(doc: dict) -> list:
    """:data:`TRAVEL_GOAL` from the JSON's ``travel`` (``bench.realtime_xyz.travel_check``)."""
    t = doc.get("travel")
    if not t:
        return [{"goal": TRAVEL_GOAL, "group": "in process", "met": None, "runs": 0,
                 "detail": "not measured (python -m bench.realtime runs it)"}]
    moved = max(t["moved_um"].values())
    hold = max(t["hold_range_um"].values())
    said = "; ".join(f"{g['setpoint']}: " + (r["detail"] if r else "taken")
                     for g, r in zip(t["goals"], t["refused"] + [None] * len(t["goals"])))
    return [{"goal": TRAVEL_GOAL, "group": "in process", "met": bool(t["met"]), "runs": 1,
             "detail": f"{len(t['refused'])} of {len(t['goals'])} refused ({said}); the stage "
                       f"moved {moved:g} um for them (the largest difference of any joint's "
                       "true position from the same run without them"
                       + (", bit for bit the same" if t["met"] else "") + f"; the hold itself "
                       f"spans {hold:.4f} um); the loop of x, y, z under the ideal clock, "
                       "test/test_joints.py tests the limits at their boundary +- 1 nm"}]


def holds(judged: list) -> dict:
    """Group -> ``{"met": [...], "not met": [...], "not measured": [...]}`` of goal names
    (without the group's prefix), for the plain statement of which goals hold where."""
    out = {}
    for g in judged:
        verdict = {True: "met", False: "not met", None: "not measured"}[g["met"]]
        name = g["goal"]
        for prefix in (g["group"] + ": ", g["group"] + ", "):
            if name.startswith(prefix):
                name = name[len(prefix):]
        out.setdefault(g["group"], {"met": [], "not met": [], "not measured": []})[
            verdict].append(name)
    return out


def summary(doc: dict) -> list:
    """The median and the worst of every figure per (mode, host condition) of the loop's runs:
    ``[{"mode", "condition", "runs", "figures": {name: (median, worst)}}]``."""
    groups = {}
    for r in doc.get("runs", []):
        if r.get("ok") and r["mode"] != "over_topics":
            groups.setdefault((r["mode"], condition(r)), []).append(r)
    order = {m: i for i, m in enumerate(("quiet", "no_recorder", "hog", "no_fifo", "tuned",
                                         "xyz", "xyz_hog"))}
    return [{"mode": m, "condition": c, "runs": len(rs),
             "figures": {f: median_worst(rs, f) for f in FIGURES}}
            for (m, c), rs in sorted(groups.items(), key=lambda kv: (order.get(kv[0][0], 9),
                                                                      kv[0][1]))]


# --- the starvation table (bench.starvation): the in-process goal of a starved host ------------

def starvation(doc: dict) -> list:
    """Per set of gains (the late-tick rules on, the default, with the output held as an
    on-demand DAQ holds it): both bursts in motion and at rest against their goals (motion <=
    max(1 um, 1.2 x the oracle), rest <= 0.1 um)."""
    out = []
    for t in doc.get("tables", []):
        if not t.get("late_tick_rules") or t.get("course_horizon_s"):
            continue
        rows = t["rows"]
        parts = [f"{r['where']} {r['burst']}: {_f(r['loop_m']) * 1e6:.3f} um (goal "
                 f"{_f(r['goal_m']) * 1e6:.2f}, oracle {_f(r['oracle_m']) * 1e6:.2f})"
                 for r in rows]
        out.append({"goal": f"starvation in process, {t['gains']} gains"
                            + (f" ({t['file']})" if t.get("file") else "")
                            + ": motion <= max(1 um, 1.2 x the oracle), rest <= 0.1 um",
                    "group": "in process", "runs": len(doc.get("seeds", [])),
                    "met": bool(rows) and all(bool(r["met"]) for r in rows),
                    "detail": "; ".join(parts) + f" (worst of seeds "
                              f"{', '.join(map(str, doc.get('seeds', [])))})"})
    return out

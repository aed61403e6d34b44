"""The Markdown of ``bench.realtime``'s results (``bench/results/realtime_loop.md``, and the
tables of its BENCHMARKS.md section through ``bench.report``): the loop's goals judged by host,
which of them hold on a quiet host and which under steal, the median and the worst of each
figure, every run's figures with the host beside them, the three processes, the 5-minute and the
memory runs, from the JSON alone. :func:`starvation_goals`: the in-process goal of a starved
host from ``bench/results/starvation.json``."""

from __future__ import annotations

import math

from bench.goals import XYZ_MODES


def _f(v, fmt="{:.3f}") -> str:
    try:
        return "-" if v is None or not math.isfinite(float(v)) else fmt.format(float(v))
    except (TypeError, ValueError):
        return "-"


def _load(r) -> str:
    return f"{r['load_before'][0]:.1f} / {r['load_after'][0]:.1f}"


def _host(r) -> str:
    """Steal / other work / the run's condition."""
    from bench.goals import condition
    h = r.get("host") or {}
    steal = h.get("steal")
    return (f"{_f(None if steal is None else 100 * steal, '{:.1f} %')} | "
            f"{_f(h.get('other_cores'), '{:.2f}')} | {condition(r)}")


VERDICT = {True: "met", False: "**NOT MET**", None: "not measured"}


def _goal_rows(judged: list) -> list:
    out = ["| goal | measured | verdict |", "|---|---|---|"]
    for g in judged:
        out.append(f"| {g['goal']} | {g['detail']} | {VERDICT[g['met']]} |")
    return out


def plainly(judged: list) -> list:
    """Which goals hold on a quiet host, and which under steal or beside a hog: one line each."""
    from bench.goals import GROUPS, holds
    h = holds(judged)
    out = []
    for group in GROUPS:
        if group not in h:
            continue
        parts = h[group]
        said = [f"{k}: {'; '.join(parts[k])}" for k in ("met", "not met", "not measured")
                if parts[k]]
        out.append(f"- **{group}**: " + ". ".join(said) + ".")
    return out


def _loaded_line(doc: dict) -> list:
    """How many runs had a host no goal is set for."""
    from bench.goals import condition
    runs = [r for r in doc.get("runs", []) if r.get("ok")]
    off = [r for r in runs if condition(r) in ("loaded", "unknown")]
    if not off:
        return []
    hs = [r.get("host") or {} for r in off]
    steal = [h["steal"] for h in hs if h.get("steal") is not None]
    other = [h["other_cores"] for h in hs if h.get("other_cores") is not None]
    load = [v for r in off for v in (r.get("load_before", [None])[0],
                                      r.get("load_after", [None])[0]) if v is not None]
    span = [f"steal {100 * min(steal):.1f}-{100 * max(steal):.1f} %" if steal else "",
            f"other work {min(other):.2f}-{max(other):.2f} CPUs" if other else "",
            f"load average {min(load):.1f}-{max(load):.1f}" if load else ""]
    return [f"- **loaded or unknown host** ({len(off)} of {len(runs)} runs; "
            + ", ".join(x for x in span if x) + "): no goal is set for it; the figures of "
            "these runs are in the tables below, judged against nothing."]


def _summary_rows(doc: dict) -> list:
    from bench.goals import FIGURES, summary
    names = ("within", "late_p999_us", "max_motion_um", "p999_motion_um", "rms_motion_um",
             "max_rest_um", "p999_rest_um", "safe_state_entries", "steal", "other_cores")
    out = ["| mode | host | runs | " + " | ".join(FIGURES[n][0] for n in names) + " |",
           "|" + "---|" * (3 + len(names))]
    for g in summary(doc):
        cells = []
        for n in names:
            fmt = FIGURES[n][3]
            med, worst = g["figures"][n]
            cells.append(f"{_f(med, fmt)} / {_f(worst, fmt)}")
        out.append(f"| {g['mode']} | {g['condition']} | {g['runs']} | " + " | ".join(cells)
                   + " |")
    return out


def _xyz_rows(doc: dict) -> list:
    """The runs of the stage of three joints (``xyz``, ``xyz_hog``), each joint's figures and
    the loop's CPU per tick against the quiet run of the same round."""
    from bench.goals import cpu_pairs
    runs = [r for r in doc.get("runs", []) if r["mode"] in XYZ_MODES]
    if not runs:
        return []
    pairs = {p["round"]: p for p in cpu_pairs(doc)}
    out = ["", "The whole stage, one controller and one loop for x, y and z (`xyz`: "
           "`python -m piezo_sim.examples.xyz --realtime`'s stage, the planner's XY square, "
           "its approach, square and retract repeated for the run; `xyz_hog` beside the hog), "
           "analysed per joint from the bag and as the XY path (from the end of the first "
           "dwell); the loop thread's CPU per tick against the one-joint `quiet` run of the "
           "same round:", "",
           "| run | s | load | steal | other work (CPUs) | host | XY path max / RMS (um) | "
           "motion max x / y / z (um) | rest max x / y / z (um) | ticks within one period | "
           "grid sampled | deadlines skipped | loop CPU us/tick: 3 joints / 1 joint (ratio) | "
           "safe-state entries |", "|" + "---|" * 14]
    for r in runs:
        if not r.get("ok"):
            out.append(f"| {r['mode']} | {r['duration_s']:g} | {_load(r)} | {_host(r)} | "
                       f"failed: {r['reason'][:200]} |" + " |" * 7)
            continue
        tm, je, xy = r["timing"], r["joint_errors"], r["xy"]
        p = pairs.get(r.get("round")) if r["mode"] == "xyz" else None
        cpu = _f(r["cpu_loop_thread_us"], "{:.0f}") + (
            f" / {_f(p['one_us'], '{:.0f}')} ({_f(p['ratio'], '{:.2f}')})" if p else " / -")
        out.append(
            f"| {r['mode']} | {r['errors']['samples'] / 2500.0:.0f} | {_load(r)} | {_host(r)} | "
            f"{_f(xy['max_xy_error_um'])} / {_f(xy['rms_xy_error_um'])} | "
            + " / ".join(_f(je[j]["max_motion_um"]) for j in r["joints"]) + " | "
            + " / ".join(_f(je[j]["max_rest_um"], "{:.4f}") for j in r["joints"]) + " | "
            f"{_f(100 * (1 - tm['late_over_period']), '{:.2f}')} % | "
            f"{_f(100 * tm['grid_sampled'], '{:.2f}')} % | "
            f"{_f(r['skipped_deadlines'], '{:.0f}')} | {cpu} | "
            f"{_f(r['safe_state_entries'], '{:.0f}')} |")
    return out


def starvation_goals(doc: dict) -> str:
    """The in-process goal of a starved host, per set of gains, from ``bench.starvation``'s
    JSON (section 12 has the table)."""
    from bench.goals import starvation
    return "\n".join(_goal_rows(starvation(doc))) + "\n"


def markdown(doc: dict) -> str:
    """``realtime_loop.md``: the goals, each run's figures, the three processes, memory."""
    from bench.goals import realtime_loop
    made = {}
    for r in doc.get("runs", []):
        made.setdefault(r.get("command", doc.get("command", "?")), r.get("date", "?"))
    out = ["## Real time in the controller's process (`python -m bench.realtime`)", "",
           f"{doc.get('cores', '?')} cores ({doc.get('cpu') or 'unknown CPU'}); the runs by "
           + "; ".join(f"`{c}` from {d}" for c, d in made.items()) + ". "
           "The controller with the `sim` stage driver (the loop thread at SCHED_FIFO "
           f"{doc.get('fifo_priority', '?')} unless said), the trajectory publisher and the recorder, the "
           "paper pattern repeated, analysed from the bag's `~/samples` (the true position at "
           "every sample); `no_recorder` from the runner's collection of the same topic. Beside "
           "each run its host over the run: CPU steal, the other work on the CPUs (busy CPUs "
           "less the bench's own processes; the hog counts) and the load average (1 min) before "
           "/ after; a run's host is *quiet* below 2 % steal and 0.5 CPUs of other work, "
           "*steal* at 2 % and more, *hog* beside the hog (below 1.5 CPUs in all), *loaded* "
           "beyond, or when the CPUs were idle less than 5 % of the run "
           "(`piezo_control.realtime.host.condition`). A goal is judged on the runs of "
           "its host, by the worst of them.", ""]
    judged = realtime_loop(doc)
    out += _goal_rows(judged)
    out += ["", "Which goals hold:", ""] + plainly(judged) + _loaded_line(doc)
    out += ["", "The median / the worst of each figure, by mode and host:", ""]
    out += _summary_rows(doc)
    out += ["", "| run | s | load | steal | other work (CPUs) | host | FIFO threads | lateness "
                "p50 / p99 / p99.9 / max (us) | ticks > 1 period late | grid sampled | "
                "deadlines skipped | CPU us/sample: loop thread / process | error in motion max "
                "/ p99.9 / RMS (um) | at rest max / p99.9 (um) | safe-state entries |",
            "|" + "---|" * 15]
    long = doc.get("long")
    for r in doc.get("runs", []) + ([long] if long else []):
        if r["mode"] == "over_topics" or r["mode"] in XYZ_MODES:
            continue
        if not r.get("ok"):
            out.append(f"| {r['mode']} | {r['duration_s']:g} | {_load(r)} | {_host(r)} | "
                       f"failed: {r['reason'][:200]} |" + " |" * 8)
            continue
        tm, e = r["timing"], r["errors"]
        out.append(
            f"| {r['mode']} | {e['samples'] / 2500.0:.0f} | {_load(r)} | {_host(r)} | "
            f"{len(r['fifo_threads'])} | {_f(tm['late_p50_us'], '{:.0f}')} / "
            f"{_f(tm['late_p99_us'], '{:.0f}')} / {_f(tm['late_p999_us'], '{:.0f}')} / "
            f"{_f(tm['late_max_us'], '{:.0f}')} | {_f(100 * tm['late_over_period'], '{:.2f}')} % "
            f"| {_f(100 * tm['grid_sampled'], '{:.2f}')} % | {_f(r['skipped_deadlines'], '{:.0f}')}"
            f" | {_f(r['cpu_loop_thread_us'], '{:.0f}')} / {_f(r['cpu_process_us'], '{:.0f}')} | "
            f"{_f(e['max_motion_um'])} / {_f(e['p999_motion_um'])} / {_f(e['rms_motion_um'])} | "
            f"{_f(e['max_rest_um'], '{:.4f}')} / {_f(e['p999_rest_um'], '{:.4f}')} | "
            f"{_f(r['safe_state_entries'], '{:.0f}')} |")
    bags = [r for r in doc.get("runs", []) if r.get("ok") and r.get("source") == "bag"
            and "bag" in r]         # (an xyz run's bag starts with the loop: record_one_loop)
    if bags:
        out += ["", "s: the samples analysed, in seconds at fs. The bags (recorded runs in order) "
                "start " + ", ".join(_f(r["bag"]["starts_after_runner_s"], "{:.1f}")
                                     for r in bags)
                + " s after the runner's first sample and lack "
                + ", ".join(str(r["bag"]["runner_samples_missing"]) for r in bags)
                + " of the runner's samples after their own first."]
    out += _xyz_rows(doc)
    three = [r for r in doc.get("runs", []) if r["mode"] == "over_topics"]
    if three:
        out += ["", "The three-process real time beside them (`bench.realtime_topics`: plant, "
                "controller and trajectory over the topics, the error of the measured "
                "position; not at FIFO):", "",
                "| run | s | load | steal | other work (CPUs) | host | grid sampled | answered "
                "before next | safe entries | max / RMS error in motion (um) | max at rest (um) "
                "| CPU us/sample: plant, controller |", "|" + "---|" * 12]
        for r in three:
            if not r.get("ok"):
                out.append(f"| over_topics | {r['duration_s']:g} | {_load(r)} | {_host(r)} | "
                           f"failed: {r['reason'][:200]} |" + " |" * 5)
                continue
            t = r["three_processes"]
            c = t["cpu_us_per_sample"]
            out.append(
                f"| over_topics | {r['duration_s']:g} | {_load(r)} | {_host(r)} | "
                f"{_f(100 * t['grid_share'], '{:.1f}')} % | "
                f"{_f(100 * t['answered_before_next_share'], '{:.1f}')} % | "
                f"{_f(t['safe_state_entries'], '{:.0f}')} | {_f(t['max_error_motion_um'])} / "
                f"{_f(t['rms_error_motion_um'])} | {_f(t['max_error_rest_um'])} | "
                f"{_f(c.get('plant'), '{:.0f}')}, {_f(c.get('controller'), '{:.0f}')} |")
    mem = doc.get("memory")
    if mem:
        out += [""]
        if mem.get("ok") and mem["rss"].get("ok"):
            m = mem["rss"]
            out.append(
                f"Memory (`{mem['command']}`, {mem['date']}, {mem['duration_s']:g} s, no "
                f"recorder, load {_load(mem)}, host {_host(mem).replace(' | ', ' / ')}): the "
                f"controller's RSS every "
                f"{mem['rss_every_s']:g} s, {m['rss_at_settle_mib']:.1f} MiB at "
                f"{m['settle_s']:g} s, {m['rss_end_mib']:.1f} MiB at the end, "
                f"{m['rss_max_mib']:.1f} MiB at most after {m['settle_s']:g} s: grew by "
                f"{m['growth_mib']:.2f} MiB.")
        else:
            out.append("Memory: not measured: " + str(mem.get("reason")
                                                      or mem.get("rss", {}).get("reason")))
    return "\n".join(out) + "\n"

"""The tuned law against the paper's gains in real time, in alternating pairs:
``python -m bench.realtime_tuned``.

    python -m bench.realtime_tuned [--pairs 3] [--duration 60] [--tuned config/tuned_law.yaml]
                                   [--ros-domain-id N] [--out bench/results] [--smoke]
                                   [--keep DIR]

Each pair is two runs of ``python -m piezo_sim.graph --realtime --record`` (as
:func:`bench.realtime.loop_run` makes them: the controller with the ``sim`` stage driver, its
loop thread at SCHED_FIFO :data:`bench.realtime.FIFO_PRIORITY`, the trajectory publisher, the
recorder), the paper pattern repeated to cover ``--duration`` wall seconds, one with
config/paper.yaml's gains and one with ``--tuned`` on top; the order alternates from pair to
pair (paper first in the even pairs, tuned first in the odd ones), so a drift of the host's
load hits both. Every run is analysed from its bag's ``~/samples`` (:func:`bench.realtime.
from_bag`: the true position at every tick) and carries the host's CPU steal over it (the
``steal`` share of ``/proc/stat``'s ``cpu`` line between the run's start and end, proc(5)) and
the load average before and after. Figures: max / p99.9 / RMS of the error in motion, max at
rest, the ticks more than a period late. Goals (issue "tuned law in real time"): in each pair
the tuned max in motion <= the paper's, and the tuned RMS in motion <= 0.1 um (stretch 0.05).
Writes ``OUT/realtime_tuned.json`` and ``OUT/realtime_tuned.md``; ``--smoke`` is one pair of
3 s runs (the harness only; no figure is a requirement).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time

import yaml

from bench import realtime as rt
from bench import realtime_topics
from bench.common import REPO, write_results

RESULTS = os.path.join(REPO, "bench", "results")
TUNED = os.path.join(REPO, "config", "tuned_law.yaml")
RMS_GOAL_UM, RMS_STRETCH_UM = 0.1, 0.05
SMOKE = {"pairs": 1, "duration": 3.0}


def cpu_times() -> list:
    """The ``cpu`` line of ``/proc/stat``: user nice system idle iowait irq softirq steal ..
    (clock ticks), or [] where there is none."""
    try:
        with open("/proc/stat", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("cpu "):
                    return [int(v) for v in line.split()[1:]]
    except OSError:
        pass
    return []


def steal_share(before: list, after: list) -> float:
    """The share of all CPU time stolen between two :func:`cpu_times` (field 8, ``steal``;
    ``guest`` time is already in ``user``, so the first 8 fields are the total)."""
    if len(before) < 8 or len(after) < 8:
        return float("nan")
    d = [a - b for a, b in zip(after[:8], before[:8])]
    total = sum(d)
    return d[7] / total if total > 0 else float("nan")


def params_of(path: str | None) -> dict:
    """The controller's parameters of a tuned file (``{}`` for the paper's gains)."""
    if path is None:
        return {}
    with open(path, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    return dict(doc[f"/**/{rt.CONTROLLER}"]["ros__parameters"])


def one_run(label: str, params: dict, duration: float, tmp: str, tag: str) -> dict:
    """One recorded real-time run of the paper pattern with ``params`` over config/paper.yaml;
    its figures (``bench.realtime.from_bag``), the steal over it and the load around it."""
    from piezo_sim.core.loop import Config
    from piezo_sim.graph.runner import Axis, run_graph
    ctrl = {"thread_priority": rt.FIFO_PRIORITY, **params}
    cfg_path = realtime_topics._config(tmp, duration, {rt.CONTROLLER: ctrl})
    cfg = Config.from_yaml(cfg_path)
    record = os.path.join(tmp, f"rec_{tag}")
    out = {"gains": label, "duration_s": duration, "load_before": os.getloadavg(),
           "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    c0, t0 = cpu_times(), time.monotonic()
    try:
        r = run_graph(cfg_path, [Axis()], lockstep=False, duration=duration, record=record,
                      progress=False, env=dict(os.environ), loop=True,
                      log_dir=os.path.join(tmp, f"log_{tag}"))[0]
    except Exception as exc:  # noqa: BLE001 - one failed run is a result, not the end
        return dict(out, ok=False, reason=f"{type(exc).__name__}: {exc}"[:2000],
                    steal=steal_share(c0, cpu_times()), load_after=os.getloadavg())
    out.update(wall_s=time.monotonic() - t0, steal=steal_share(c0, cpu_times()),
               load_after=os.getloadavg(), exit_codes=r.exit_codes)
    try:
        out.update(rt.from_bag(os.path.join(record, "bag"), cfg, r))
    except Exception as exc:  # noqa: BLE001 - a bag that cannot be read is a result
        return dict(out, ok=False, reason=f"the bag: {type(exc).__name__}: {exc}"[:2000])
    ctrl_diag = r.diagnostics.get(rt.CONTROLLER, {})
    out.update(ok=True, safe_state_entries=rt._num(ctrl_diag, "safe_state_entries"),
               late_ticks=rt._num(ctrl_diag, "late_ticks"))
    return out


def judge(pairs: list) -> list:
    """Per pair: the tuned max in motion <= the paper's, the tuned RMS <= 0.1 um (and 0.05)."""
    out = []
    for p in pairs:
        a, b = p.get("paper", {}), p.get("tuned", {})
        if not (a.get("ok") and b.get("ok")):
            out.append({"pair": p["pair"], "ok": False})
            continue
        ea, eb = a["errors"], b["errors"]
        out.append({"pair": p["pair"], "ok": True,
                    "max_no_worse": eb["max_motion_um"] <= ea["max_motion_um"],
                    "rms_goal": eb["rms_motion_um"] <= RMS_GOAL_UM,
                    "rms_stretch": eb["rms_motion_um"] <= RMS_STRETCH_UM})
    return out


def _f(v, fmt="{:.3f}") -> str:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "-"
    return "-" if v != v else fmt.format(v)


def markdown(doc: dict) -> str:
    """The table of every run and the verdict of every pair."""
    lines = ["## The tuned law against the paper's gains in real time "
             "(`python -m bench.realtime_tuned`)", "",
             f"`{doc['command']}`, {doc['date']}, {doc.get('cores', '?')} cores; tuned: "
             f"`{doc['tuned']}`. Each run {doc['duration_s']:g} s of the paper pattern, "
             "analysed from its bag's `~/samples` (true position at every tick); steal: "
             "`/proc/stat` over the run; load: 1-minute average before / after.", "",
             "| pair | gains | steal | load | ticks > 1 period late | motion max / p99.9 / "
             "RMS (um) | rest max (um) | safe-state entries |", "|---|---|---|---|---|---|---|---|"]
    for p in doc["pairs"]:
        for label in p["order"]:
            r = p[label]
            load = f"{r['load_before'][0]:.1f} / {r.get('load_after', [float('nan')])[0]:.1f}"
            if not r.get("ok"):
                lines.append(f"| {p['pair']} | {label} | {_f(100 * r.get('steal'), '{:.1f}')} % "
                             f"| {load} | failed: {r['reason'][:200]} | | | |")
                continue
            e, tm = r["errors"], r["timing"]
            lines.append(
                f"| {p['pair']} | {label} | {_f(100 * r['steal'], '{:.1f}')} % | {load} | "
                f"{_f(100 * tm['late_over_period'], '{:.2f}')} % | {_f(e['max_motion_um'])} / "
                f"{_f(e['p999_motion_um'])} / {_f(e['rms_motion_um'])} | "
                f"{_f(e['max_rest_um'], '{:.4f}')} | {_f(r['safe_state_entries'], '{:.0f}')} |")
    lines += ["", "| pair | tuned max <= paper's | tuned RMS <= 0.1 um | <= 0.05 um |",
              "|---|---|---|---|"]
    for v in doc["verdicts"]:
        if not v["ok"]:
            lines.append(f"| {v['pair']} | a run failed | | |")
            continue
        yes = {True: "yes", False: "**no**"}
        lines.append(f"| {v['pair']} | {yes[v['max_no_worse']]} | {yes[v['rms_goal']]} | "
                     f"{yes[v['rms_stretch']]} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.realtime_tuned",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=60.0, help="wall seconds per run")
    ap.add_argument("--tuned", default=TUNED, help="the tuned parameter file")
    ap.add_argument("--ros-domain-id", type=int, default=None)
    ap.add_argument("--out", default=RESULTS)
    ap.add_argument("--smoke", action="store_true", help="one pair of 3 s runs")
    ap.add_argument("--keep", default=None, metavar="DIR",
                    help="keep the bags and logs in DIR (default: a temporary folder)")
    a = ap.parse_args(argv)
    if a.smoke:
        a.pairs, a.duration = SMOKE["pairs"], SMOKE["duration"]
    if a.pairs < 1 or a.duration < 1.0:
        ap.error("--pairs >= 1, --duration >= 1 s")
    try:
        tuned = params_of(a.tuned)
    except (OSError, KeyError, TypeError, yaml.YAMLError) as exc:
        ap.error(f"--tuned {a.tuned}: not a parameter file of {rt.CONTROLLER} ({exc})")
    if a.ros_domain_id is not None:
        os.environ["ROS_DOMAIN_ID"] = str(a.ros_domain_id)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ["PIEZO_FORK_NODES"] = "0"      # real interpreters, as bench.realtime
    from bench.common import machine
    m = machine()
    argv_s = argv if argv is not None else sys.argv[1:]
    doc = {"command": "python -m bench.realtime_tuned" + "".join(" " + s for s in argv_s),
           "date": m["date"], "cores": m["cores"], "cpu": m["cpu"],
           "tuned": os.path.relpath(os.path.abspath(a.tuned), REPO), "duration_s": a.duration,
           "pairs": []}
    if a.keep:
        os.makedirs(a.keep, exist_ok=True)
    with (contextlib.nullcontext(a.keep) if a.keep else
          tempfile.TemporaryDirectory(prefix="piezo_rttuned_")) as tmp:
        for i in range(a.pairs):
            order = ("paper", "tuned") if i % 2 == 0 else ("tuned", "paper")
            pair = {"pair": i + 1, "order": list(order)}
            for label in order:
                print(f"[realtime_tuned] pair {i + 1}: {label}, {a.duration:g} s ...",
                      file=sys.stderr, flush=True)
                pair[label] = one_run(label, tuned if label == "tuned" else {}, a.duration,
                                      tmp, f"{i}_{label}")
                r = pair[label]
                print(f"[realtime_tuned] pair {i + 1}: {label}: " + (
                    f"max {r['errors']['max_motion_um']:.3f} um, RMS "
                    f"{r['errors']['rms_motion_um']:.3f} um, rest {r['errors']['max_rest_um']:.4f}"
                    f" um, steal {100 * r['steal']:.1f} %" if r.get("ok") else
                    "FAILED: " + r.get("reason", "")), file=sys.stderr, flush=True)
            doc["pairs"].append(pair)
    doc["verdicts"] = judge(doc["pairs"])
    os.makedirs(a.out, exist_ok=True)
    write_results(doc, os.path.join(a.out, "realtime_tuned.json"),
                  os.path.join(a.out, "realtime_tuned.md"), markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())

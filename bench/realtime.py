"""The real-time loop's benchmark: ``python -m bench.realtime``.

Runs the controller with the ``sim`` stage driver (read -> update -> write in one thread of its
process, ``piezo_sim.graph.runner.run_graph(..., lockstep=False, loop=True)``, as
``python -m piezo_sim.graph --realtime`` does) on the paper pattern repeated (the trajectory's
``cycles`` raised to cover ``--duration`` wall seconds, 60 by default), recorded by the recorder
and analysed from the bag: the loop's ``~/samples`` (every tick, with the true position the
``sim`` driver knows, ``piezo_control.analysis.samples``) from the start of the trajectory the
run followed. Modes (:data:`MODES`), ``--runs`` each (5), interleaved (quiet, hog, ...,
quiet, hog, ...: a change of the host's load falls on every mode alike):

* ``quiet``: the loop thread at SCHED_FIFO (``thread_priority`` :data:`FIFO_PRIORITY`);
* ``hog``: the same beside one busy process (``python -c 'while True: pass'`` with an end of
  its own, :data:`HOG`, killed with the run);
* ``no_recorder``: no recorder; the figures then come from the runner's own collection of
  ``~/samples`` (the same rows, ``piezo_sim.graph.results.loop_result``);
* ``no_fifo``: ``thread_priority: 0`` (the default scheduler), reported apart;
* ``tuned``: ``quiet`` with ``config/tuned_law.yaml`` (the stretch goal);
* ``buffered``: ``quiet`` with the sim driver's D/A a buffered, hardware-timed output
  (``course_horizon`` :data:`bench.goals.BUFFERED_HORIZON_S`: while a tick is late the output
  follows the law's course, ``write_course``), what a DAQ with samples written ahead gives;
* ``xyz``: the whole stage, one controller of the joints ``x``, ``y``, ``z`` with one loop
  (``python -m piezo_sim.examples.xyz --realtime``'s stage, :func:`piezo_sim.examples.xyz.
  record_one_loop`: the planner's XY square, its approach, square and retract repeated to cover
  ``--duration``, sent as one three-joint JointTrajectory), recorded and analysed per joint
  from the bag (:func:`bench.realtime_xyz.xyz_figures`);
* ``xyz_hog``: ``xyz`` beside the hog;
* ``over_topics``: the three-process real time beside them (``bench.realtime_topics``).

Figures of a run: tick lateness p50 / p99 / p99.9 / max and the share of ticks more than one
period late (the rows' ``late_us``), the share of the grid sampled, deadlines skipped (the
controller's ``/diagnostics``), the CPU per sample of the loop thread (its
``loop_cpu_per_tick_us``: the thread's CPU time over its ticks) and of the controller's
processes (its own and, with ``loop_process``, the loop's: utime + stime from ``/proc`` between
the run's first and last sample, per period), the threads at SCHED_FIFO seen in them, the
error of the true position at
every sample -- max, p99.9 and RMS in motion, max and p99.9 at rest (motion and rest, "steady",
as ``piezo_control.core.metrics`` defines them; p99.9 of |error| over that window's samples) --
and safe-state entries; the load average before and after. A run of ``xyz`` has the same
figures, each the worst of the three joints (``errors``; each joint's in ``joint_errors``),
the XY path's max and RMS error (``xy``: ``piezo_control.analysis.xy.xy_path`` from the end of
the first dwell on) and the ticks of the path (from its start to its end and tail,
``piezo_sim.examples.xyz.path_end_ns``); its loop CPU per tick is set against the ``quiet`` run
of the same round (:func:`bench.goals.cpu_pairs`, each run's ``batch`` and ``round``). Beside
every run, the host over
the same window (``host``: ``piezo_control.realtime.host``, the reader the preflight uses):
CPU steal, the other work on the CPUs (the host's busy CPUs less this bench's process and its
nodes; the hog is other work) and the 1-min load average; :func:`bench.goals.condition` names
the host of a run from them (quiet, steal, hog, loaded). ``--memory``: one run (600 s by
default, no recorder) sampling the controller's RSS (with the loop's process) every
``--rss-every`` s; its growth after the first ``--settle`` s is the memory goal. ``--long``:
one recorded run of ``quiet`` for ``--duration`` (300 s by default), the 5-minute goal. The
goals of the loop (:func:`bench.goals.realtime_loop`: the median and the worst of each figure
over the runs of a host condition) are judged in the output. Every command also runs
:func:`bench.realtime_xyz.travel_check` (in process, the ideal clock: out-of-travel setpoints
sent to the loop of three joints; ``travel`` in the JSON).

Writes ``OUT/realtime_loop.json`` and ``OUT/realtime_loop.md`` (the tables of BENCHMARKS.md's
section, rendered by :func:`bench.realtime_md.markdown`). A run of some parts (``--only MODE``,
``--memory``, ``--long``) replaces those parts and keeps the others the JSON holds. ``--smoke``: two 3 s runs (``quiet``
and ``no_recorder``), the test suite's check of the harness; no timing is a requirement.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import yaml

from bench import realtime_topics
from bench.common import REPO, jsonable
from bench.goals import BUFFERED_HORIZON_S, HOG_MODES, XYZ_MODES
from bench.realtime_md import markdown
from bench.traces import MIB, SETTLE_S, process_cpu_us, rss_growth, summed

RESULTS = os.path.join(REPO, "bench", "results")
TUNED_LAW = os.path.join(REPO, "config", "tuned_law.yaml")
CONTROLLER = "robust_adaptive_controller"
FIFO_PRIORITY = 50         # ros2_control's controller_manager default thread_priority
PAPER = os.path.join(REPO, "config", "paper.yaml")
# xyz right after quiet: the three joints' CPU per tick is set against the one joint's run
# of the same minutes
MODES = ("quiet", "xyz", "hog", "xyz_hog", "no_recorder", "no_fifo", "tuned", "buffered",
         "over_topics")
PLANT = "piezo_plant"
JOINTS = ("x", "y", "z")
RUNS = 5                   # runs of each mode
SMOKE = {"duration": 3.0, "modes": ("quiet", "no_recorder"), "runs": 1}
LONG_S = 300.0             # --long: the 5-minute run
RSS_EVERY_S = 5.0
MEMORY_S = 600.0
# one busy process, as `python -c 'while True: pass'`, with an end of its own
HOG = "import time\nend = time.monotonic() + {limit}\nwhile time.monotonic() < end: pass"


# --- figures ------------------------------------------------------------------------------------

def errors(t, x, x_d, x_d_dot, x_d_ddot) -> dict:
    """The error figures (um) of a run's samples: max / p99.9 / RMS in motion, max / p99.9 at
    rest (``steady``), the windows and max / RMS of ``tracking_metrics``."""
    from piezo_control.core.metrics import tracking_metrics, windows_from_setpoints
    m = tracking_metrics(t, x, x_d, x_d_dot, x_d_ddot)
    motion, steady = windows_from_setpoints(t, x_d_dot, x_d_ddot)
    e = np.abs(np.asarray(x, dtype=float) - np.asarray(x_d, dtype=float))

    def p999(mask):
        return float(np.percentile(e[mask], 99.9)) * 1e6 if mask.any() else math.nan
    return {"max_motion_um": m["max_abs_error_motion_m"] * 1e6, "p999_motion_um": p999(motion),
            "rms_motion_um": m["rms_error_motion_m"] * 1e6,
            "max_rest_um": m["max_abs_error_steady_m"] * 1e6, "p999_rest_um": p999(steady),
            "samples": m["samples"], "motion_samples": m["motion_samples"],
            "rest_samples": m["steady_samples"]}


def safe_entries(flags) -> int:
    """Safe-state entries in a run of rows' ``flags``: its rises (one at the first row if set)."""
    from piezo_control.realtime.handover import SAFE_STATE
    on = (np.asarray(flags, dtype=np.int64) & SAFE_STATE) != 0
    return int(np.count_nonzero(on[1:] & ~on[:-1]) + (1 if len(on) and on[0] else 0))


def _window(data, start_ns: int):
    """A ``BagData`` from ``start_ns`` on."""
    keep = data.t_ns >= start_ns

    def kept(a):
        return None if a is None else a[keep]
    return dataclasses.replace(
        data, t_ns=data.t_ns[keep], t=data.t[keep], x=data.x[keep], x_d=data.x_d[keep],
        x_d_dot=data.x_d_dot[keep], x_d_ddot=data.x_d_ddot[keep],
        x_measured=kept(data.x_measured), x_true=kept(data.x_true),
        x_dot_true=kept(data.x_dot_true), voltage=kept(data.voltage),
        terms={k: v[keep] for k, v in data.terms.items()})


def from_bag(bag: str, cfg, runner) -> dict:
    """The figures of a recorded run from its bag: every tick of ``~/samples`` from the start
    of the run its setpoints make (:func:`bench.replay.run_start_ns`: the last trajectory, and
    the blocks before it that it continues, from the trajectory's last ``~/origin`` on), and
    how much of the runner's own collection (``runner``, an ``AxisResult``) the bag holds."""
    from rosbags.rosbag2 import Reader

    from bench.replay import last_origin_ns, run_start_ns, setpoint_trajectories
    from piezo_control.analysis import analyze, samples
    from piezo_sim.graph.results import loop_timing
    data = analyze.load_bag(bag)          # the analysis's samples: every tick with a sample
    with Reader(bag) as reader:
        topic = samples.samples_topic({c.topic: c.msgtype for c in reader.connections})
        rows, columns = samples.read_rows(reader, topic)
    col = {n: i for i, n in enumerate(columns)}
    trajs = setpoint_trajectories(bag)
    start = run_start_ns(trajs, last_origin_ns(bag)) if trajs else int(data.t_ns[0])
    win = _window(data, start)
    if not len(win.t_ns):
        raise ValueError(f"{bag}: no sample after the trajectory's start")
    ticks = rows[samples.stamps(rows, col) >= start]
    out = {"source": "bag", "errors": errors(win.t, win.x, win.x_d, win.x_d_dot, win.x_d_ddot),
           "x_source": win.x_source, "timing": loop_timing(ticks, col, win.t_ns, cfg),
           "safe_entries_in_rows": safe_entries(ticks[:, col["flags"]])}
    # the recorder joins the loop when discovery lets it: the bag may start after the runner
    have = set(win.t_ns.tolist())
    theirs = runner.t_ns[runner.t_ns >= win.t_ns[0]]
    out["bag"] = {"span_s": float(win.t_ns[-1] - win.t_ns[0]) * 1e-9,
                  "runner_span_s": float(runner.t_ns[-1] - runner.t_ns[0]) * 1e-9,
                  "starts_after_runner_s": float(win.t_ns[0] - runner.t_ns[0]) * 1e-9,
                  "runner_samples_missing": int(sum(1 for k in theirs.tolist()
                                                    if k not in have))}
    return out


def from_runner(r) -> dict:
    """The figures of a run without a bag: the runner's collection of ``~/samples``."""
    m = r.metrics
    timing = {k: m[k] for k in ("ticks", "grid_sampled", "late_p50_us", "late_p99_us",
                                "late_p999_us", "late_max_us", "late_over_period",
                                "work_p50_us", "work_p99_us")}
    return {"source": "runner", "errors": errors(r.t, r.x_true, r.x_d, r.x_d_dot, r.x_d_ddot),
            "x_source": m["x_source"], "timing": timing}


# --- one run ------------------------------------------------------------------------------------

def _num(values: dict, key: str) -> float:
    try:
        return float(values.get(key, math.nan))
    except (TypeError, ValueError):
        return math.nan


def overrides_of(mode: str) -> dict:
    """Node -> parameters of a loop mode over ``config/paper.yaml``."""
    ctrl = {"thread_priority": 0 if mode == "no_fifo" else FIFO_PRIORITY}
    if mode == "tuned":
        with open(TUNED_LAW, encoding="utf-8") as fh:
            ctrl.update(yaml.safe_load(fh)[f"/**/{CONTROLLER}"]["ros__parameters"])
    if mode == "buffered":      # the stage's output follows the law's course while a tick is late
        return {CONTROLLER: ctrl, PLANT: {"course_horizon": BUFFERED_HORIZON_S}}
    return {CONTROLLER: ctrl}


def loop_run(mode: str, duration: float, tmp: str, index: int = 0,
             rss_every: float = 0.25) -> dict:
    """One run of the loop in ``mode`` (not ``over_topics``); its figures (see the module
    docstring), or ``ok: False`` with the reason."""
    from piezo_sim.core.loop import Config
    from piezo_sim.graph.runner import Axis, run_graph
    tag = f"{mode}_{index}"
    cfg_path = realtime_topics._config(tmp, duration, overrides_of(mode))
    cfg = Config.from_yaml(cfg_path)
    record = None if mode in ("no_recorder", "memory") else os.path.join(tmp, f"rec_{tag}")
    out = {"mode": mode, "duration_s": duration, "load_before": os.getloadavg(),
           "thread_priority": overrides_of(mode)[CONTROLLER]["thread_priority"],
           "recorded": record is not None}
    hog = _hog(duration) if mode in HOG_MODES else None
    watch = realtime_topics.CpuWatch(every=rss_every)
    watch.start()
    t0 = time.monotonic()
    try:
        r = run_graph(cfg_path, [Axis()], lockstep=False, duration=duration, record=record,
                      progress=False, env=dict(os.environ), loop=True,
                      log_dir=os.path.join(tmp, f"log_{tag}"))[0]
    except Exception as exc:  # noqa: BLE001 - one failed run is a result, not the end
        return dict(out, ok=False, reason=f"{type(exc).__name__}: {exc}"[:2000],
                    load_after=os.getloadavg(), host=watch.host_figures())
    finally:
        _end(watch, hog)
    out["wall_s"] = time.monotonic() - t0
    out["load_after"] = os.getloadavg()
    out["exit_codes"] = r.exit_codes
    if record is not None:
        try:
            out.update(from_bag(os.path.join(record, "bag"), cfg, r))
        except Exception as exc:  # noqa: BLE001 - a bag that cannot be read is a result
            return dict(out, ok=False, reason=f"the bag: {type(exc).__name__}: {exc}"[:2000])
    else:
        out.update(from_runner(r))
    out.update(_loop_figures(watch, r.diagnostics.get(CONTROLLER, {}), cfg.stage.fs,
                             (r.t_ns[0], r.t_ns[-1])))
    if mode == "memory":
        out["trace"] = summed(watch.trace.get("controller", []), watch.trace.get("loop", []))
    return out


def _hog(duration: float):
    """One busy process: killed with the run; ends by itself should the bench be killed."""
    return subprocess.Popen([sys.executable, "-c", HOG.format(limit=120 + 4 * duration)])


def _end(watch, hog) -> None:
    watch.stop()
    if hog is not None:
        hog.kill()
        hog.wait()


def _loop_figures(watch, ctrl: dict, fs: float, span_ns) -> dict:
    """A run's loop and host figures: the controller's last ``/diagnostics`` (``ctrl``), the
    CPU of its processes and the host over the run's samples (``span_ns``: the first and last,
    ROS time)."""
    # the controller's process and, with loop_process (the default), the loop's own
    trace = summed(watch.trace.get("controller", []), watch.trace.get("loop", []))
    # the run: the samples' instants (ROS time: the system clock) on the watch's clock
    t_from, t_to = (float(k) * 1e-9 - watch.wall_offset for k in span_ns)
    return {
        "ok": True,
        "host": watch.host_figures(t_from, t_to),
        "safe_state_entries": _num(ctrl, "safe_state_entries"),
        "hold_episodes": _num(ctrl, "hold_episodes"),
        "loop_ticks": _num(ctrl, "ticks"), "late_ticks": _num(ctrl, "late_ticks"),
        "skipped_deadlines": _num(ctrl, "skipped_deadlines"),
        "samples_lost_to_ros_side": _num(ctrl, "samples_lost_to_ros_side"),
        "cpu_loop_thread_us": _num(ctrl, "loop_cpu_per_tick_us"),
        "cpu_process_us": process_cpu_us(trace, t_from, t_to, fs),
        "cpu_loop_process_us": process_cpu_us(watch.trace.get("loop", []), t_from, t_to, fs),
        "cpu_other_us": {node: process_cpu_us(tr, t_from, t_to, fs)
                         for node, tr in watch.trace.items() if node not in ("controller", "loop")},
        "fifo_threads": [p for _, p in watch.fifo.get("controller", [])
                         + watch.fifo.get("loop", [])],
        "rss_mib": trace[-1][2] / MIB if trace else math.nan,
    }


def xyz_run(mode: str, duration: float, tmp: str, index: int = 0) -> dict:
    """One run of the stage of three joints (``xyz``, ``xyz_hog``): the XYZ example's one
    loop, the planner's path repeated to cover ``duration``; its figures (the module
    docstring), or ``ok: False`` with the reason."""
    from piezo_control.examples.path import cycle_s
    from piezo_sim.core.loop import Config
    from piezo_sim.examples import xyz
    from piezo_sim.graph.commands import LOOP_PRIORITY
    tag = f"{mode}_{index}"
    cycles = max(1, math.ceil(duration / cycle_s()))
    cfg = Config.from_yaml(PAPER)
    out = {"mode": mode, "duration_s": duration, "cycles": cycles, "load_before": os.getloadavg(),
           "thread_priority": LOOP_PRIORITY, "recorded": True}
    hog = _hog(duration) if mode in HOG_MODES else None
    watch = realtime_topics.CpuWatch()
    watch.start()
    t0 = time.monotonic()
    try:
        rec = xyz.record_one_loop(PAPER, os.path.join(tmp, f"rec_{tag}"),
                                  timeout=120.0 + 3 * duration, cycles=cycles,
                                  logs=os.path.join(tmp, f"log_{tag}"))
    except Exception as exc:  # noqa: BLE001 - one failed run is a result, not the end
        return dict(out, ok=False, reason=f"{type(exc).__name__}: {exc}"[:2000],
                    load_after=os.getloadavg(), host=watch.host_figures())
    finally:
        _end(watch, hog)
    out["wall_s"] = time.monotonic() - t0
    out["load_after"] = os.getloadavg()
    out["exit_codes"] = {k.strip("/"): v for k, v in rec["codes"].items()}
    try:
        from bench.realtime_xyz import xyz_from_bag
        out.update(xyz_from_bag(rec["bag"], cfg, cycles))
    except Exception as exc:  # noqa: BLE001 - a bag that cannot be read is a result
        return dict(out, ok=False, reason=f"the bag: {type(exc).__name__}: {exc}"[:2000])
    out.update(_loop_figures(watch, rec["loop"], cfg.stage.fs, out["span_ns"]))
    return out


def topics_run(duration: float, tmp: str, index: int = 0) -> dict:
    """The three-process real time (``bench.realtime_topics``), as its ``plain`` mode."""
    out = {"mode": "over_topics", "duration_s": duration, "load_before": os.getloadavg()}
    folder = os.path.join(tmp, f"over_topics_{index}")    # a bag of its own each run
    try:
        os.makedirs(folder, exist_ok=True)
        r = realtime_topics.run_once("plain", duration, folder)
    except Exception as exc:  # noqa: BLE001
        return dict(out, ok=False, reason=f"{type(exc).__name__}: {exc}"[:2000],
                    load_after=os.getloadavg())
    return dict(out, ok=True, load_after=os.getloadavg(), host=r.get("host"),
                three_processes=r)


def memory_run(duration: float, tmp: str, every: float, settle: float) -> dict:
    """The controller's RSS over one long ``quiet`` run without the recorder."""
    r = loop_run("memory", duration, tmp, rss_every=every)
    trace = r.pop("trace", [])
    if not r.get("ok"):
        return r
    return dict(r, rss=rss_growth(trace, settle), rss_every_s=every)


# --- command ------------------------------------------------------------------------------------

def _merge(old: dict, new: dict, modes, memory: bool, all_modes: bool,
           long: bool = False) -> dict:
    """The JSON to write: the parts measured now, the others kept from ``old``."""
    doc = dict(new)
    kept = [r for r in old.get("runs", []) if not all_modes and r["mode"] not in modes]
    doc["runs"] = kept + new.get("runs", []) if modes else old.get("runs", [])
    for part, now in (("memory", memory), ("long", long)):
        if not now and part in old:
            doc[part] = old[part]
    return doc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.realtime",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=None,
                    help="wall seconds per run (default 60; --memory: 600; --long: 300)")
    ap.add_argument("--runs", type=int, default=RUNS,
                    help=f"runs of each mode, interleaved ({RUNS})")
    ap.add_argument("--only", action="append", choices=MODES, default=None, metavar="MODE",
                    help="run this mode only (repeatable): " + ", ".join(MODES))
    ap.add_argument("--memory", action="store_true",
                    help="only the memory run: the controller's RSS over --duration (600 s)")
    ap.add_argument("--rss-every", type=float, default=RSS_EVERY_S,
                    help="--memory: seconds between RSS samples")
    ap.add_argument("--long", action="store_true",
                    help="only the 5-minute run: one recorded quiet run of --duration (300 s)")
    ap.add_argument("--settle", type=float, default=SETTLE_S,
                    help="--memory: the growth counts from this many seconds on")
    ap.add_argument("--smoke", action="store_true",
                    help="two 3 s runs (quiet, no_recorder): checks the harness only")
    ap.add_argument("--ros-domain-id", type=int, default=None,
                    help="ROS_DOMAIN_ID of the runs (default: the environment's)")
    ap.add_argument("--out", default=RESULTS, help="folder of realtime_loop.json and .md")
    ap.add_argument("--keep", action="store_true", help="keep the bags and logs in OUT/runs")
    args = ap.parse_args(argv)
    if args.duration is not None and args.duration < 1.0:
        ap.error("--duration: at least 1 s")
    if args.runs < 1:
        ap.error("--runs: at least 1")
    if (args.memory and args.long) or ((args.memory or args.long) and (args.only or args.smoke)):
        ap.error("--memory and --long run alone (no --only, --smoke, not both)")
    if args.ros_domain_id is not None:
        os.environ["ROS_DOMAIN_ID"] = str(args.ros_domain_id)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    # real interpreters, as a user starts them: /proc names each node's process by its command
    # (a node forked from the test suite's fork server has the server's), and its memory is its own
    os.environ["PIEZO_FORK_NODES"] = "0"
    from bench.common import machine
    m = machine()
    argv_s = argv if argv is not None else sys.argv[1:]
    new = {"command": "python -m bench.realtime" + "".join(" " + a for a in argv_s),
           "date": m["date"], "cores": m["cores"], "cpu": m["cpu"], "fifo_priority":
           FIFO_PRIORITY}
    alone = args.memory or args.long
    modes = [] if alone else list(SMOKE["modes"] if args.smoke else args.only or MODES)
    duration = args.duration or (SMOKE["duration"] if args.smoke else MEMORY_S if args.memory
                                 else LONG_S if args.long else 60.0)
    runs = SMOKE["runs"] if args.smoke else args.runs
    os.makedirs(args.out, exist_ok=True)
    keep = os.path.join(args.out, "runs") if args.keep else None
    if keep:
        os.makedirs(keep, exist_ok=True)
    with (contextlib.nullcontext(keep) if keep else
          tempfile.TemporaryDirectory(prefix="piezo_rtloop_")) as tmp:
        if args.memory:
            print(f"[realtime] memory: {duration:g} s ...", file=sys.stderr, flush=True)
            new["memory"] = dict(memory_run(duration, tmp, args.rss_every, args.settle),
                                 command=new["command"], date=m["date"])
        if args.long:
            print(f"[realtime] long: {duration:g} s ...", file=sys.stderr, flush=True)
            new["long"] = dict(loop_run("long", duration, tmp), command=new["command"],
                               date=m["date"])
        done = []
        for i in range(runs):      # the modes interleaved: a change of load hits each
            for mode in modes:
                print(f"[realtime] {mode} {i + 1}: {duration:g} s ...", file=sys.stderr,
                      flush=True)
                started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
                r = (topics_run(duration, tmp, i) if mode == "over_topics" else
                     xyz_run(mode, duration, tmp, i) if mode in XYZ_MODES else
                     loop_run(mode, duration, tmp, i))
                # batch and round: which runs were made in the same minutes (bench.goals)
                done.append(dict(r, command=new["command"], date=started, batch=m["date"],
                                 round=i))
                print(f"[realtime] {mode} {i + 1}: " + ("ok" if r.get("ok") else
                      "FAILED: " + r.get("reason", "")), file=sys.stderr, flush=True)
        if modes:
            new["runs"] = done
    from bench.realtime_xyz import travel_check
    new["travel"] = travel_check()      # in process: a fraction of a second
    path = os.path.join(args.out, "realtime_loop.json")
    old = {}
    if os.path.exists(path) and not args.smoke:
        with open(path, encoding="utf-8") as fh:
            old = json.load(fh)
    doc = _merge(old, new, modes, args.memory, all_modes=not args.only, long=args.long)
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(jsonable(doc), fh, indent=1)
        fh.write("\n")
    md = markdown(json.loads(json.dumps(jsonable(doc))))   # as the report renders the JSON
    with open(os.path.join(args.out, "realtime_loop.md"), "w", encoding="utf-8") as fh:
        fh.write(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())

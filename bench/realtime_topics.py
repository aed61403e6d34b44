"""The three-process real time, tracking and timing: ``python -m bench.realtime_topics``.

Runs the paper pattern repeated (the trajectory's ``cycles`` raised to cover ``--duration``
wall seconds) as the user would, ``piezo_sim.graph.runner.run_graph(..., lockstep=False,
record=...)``: plant, trajectory publisher and controller as three processes (or one,
``composed``), recorded by the recorder, and analysed from the bag
(``piezo_control.analysis.analyze``). It reports the share of the 2.5 kHz grid sampled, the
share of samples answered before the next one (the plant's ``commands_before_next_sample``),
safe-state entries and hold episodes (the controller's ``/diagnostics``), max and RMS error
during motion and at rest, and the CPU per sample of every node process (utime + stime of
all its threads from ``/proc/<pid>/stat`` over the run after start-up, divided by the samples
the plant published in that time). The error is the analysis's: of the measured position at
every sample when ``~/ground_truth`` is thinned (``ground_truth_publish_rate`` < fs, the
default), the true position's at the samples that have it beside (``true_um``). Three ways:
as is, beside one busy process (``python -c 'while True: pass'``, bounded by the run), and
composed. Also the error against
a fixed command delay of 0..2 samples, in process (``command_delay_samples``), as a PNG.
Writes ``bench/results/realtime.json`` and ``bench/results/realtime.md`` (the tables of
BENCHMARKS.md section 6). ``python -m bench.realtime`` (the real-time loop in the controller's
process) runs :func:`run_once` beside its own runs; :class:`CpuWatch` is its CPU and memory
watch too.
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
import threading
import time

import yaml

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results")
CONFIG = os.path.join(ROOT, "config", "paper.yaml")
MODES = ("plain", "hog", "composed")
NODE_KEYS = (("piezo_sim.nodes.composed", "composed"), ("piezo_sim.nodes.plant", "plant"),
             ("piezo_control.nodes.controller", "controller"),
             ("piezo_control.nodes.trajectory", "trajectory"),
             ("piezo_control.nodes.recorder", "recorder"),
             ("piezo_control.examples.planner", "planner"))       # bench.realtime's xyz
STARTUP_S = 4.0        # CPU of the first seconds (imports, discovery) is not per-sample cost
DELAYS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)


# --- CPU, memory and scheduling of the node processes ------------------------------------------

PAGE = os.sysconf("SC_PAGE_SIZE")
SCHED_FIFO = 1     # the policy field of /proc/<pid>/stat


def _stat(pid: int, task: str = ""):
    """The fields of ``/proc/<pid>[/task/<tid>]/stat`` after the command (field 3 on), or
    None when it is gone."""
    try:
        with open(f"/proc/{pid}{task}/stat", encoding="ascii") as fh:
            return fh.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


LOOP_PROCESS = "piezo_rt_loop"   # piezo_control.realtime.process.PROCESS_NAME (its comm)


def _node_of(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            cmd = fh.read().replace(b"\0", b" ").decode(errors="replace")
        with open(f"/proc/{pid}/comm", encoding="utf-8", errors="replace") as fh:
            comm = fh.read().strip()
    except OSError:
        return None
    if comm == LOOP_PROCESS:         # the controller's real-time loop in its own process
        return "loop"
    for module, key in NODE_KEYS:
        if module in cmd:
            return key
    return None


def fifo_threads(pid: int) -> list:
    """``[(tid, rt_priority)]`` of the threads of a process at SCHED_FIFO (proc(5): fields 40
    and 41 of each task's stat)."""
    out = []
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        st = _stat(pid, f"/task/{tid}")
        if st is not None and len(st) > 38 and int(st[38]) == SCHED_FIFO:
            out.append((int(tid), int(st[37])))
    return sorted(out)


class CpuWatch(threading.Thread):
    """Every ``every`` s, the CPU seconds (utime + stime of all its threads) and the resident
    memory of each node process under this one, and its threads at SCHED_FIFO; and the host's
    CPU times and load (``piezo_control.realtime.host``), the run's own CPU being this process
    and its nodes (what else runs, a hog too, is other work)."""

    def __init__(self, every: float = 0.25):
        super().__init__(daemon=True)
        self.every = every
        self.trace = {}          # node -> [(monotonic s, cpu s, rss bytes)]
        self.fifo = {}           # node -> the most threads at SCHED_FIFO seen at once
        self.pids = {}           # node -> pid
        self.host = []           # host.Snapshot s, own_cpu_s: this process and its nodes
        self._node_cpu = {}      # pid -> its last CPU seconds (a node gone keeps its count)
        self.wall_offset = time.time() - time.monotonic()   # wall = monotonic + this
        self._halt = threading.Event()

    def run(self):
        from piezo_control.realtime import host
        me = os.getpid()
        tck = os.sysconf("SC_CLK_TCK")
        while not self._halt.wait(self.every):
            now = time.monotonic()
            for name in os.listdir("/proc"):
                if not name.isdigit():
                    continue
                pid = int(name)
                st = _stat(pid)
                if st is None or not self._descends(int(st[1]), me):
                    continue
                node = _node_of(pid)
                if not node:
                    continue
                self.pids[node] = pid
                cpu = (int(st[11]) + int(st[12])) / tck
                self._node_cpu[pid] = cpu
                self.trace.setdefault(node, []).append((now, cpu, int(st[21]) * PAGE))
                fifo = fifo_threads(pid)
                if len(fifo) > len(self.fifo.get(node, ())):
                    self.fifo[node] = fifo
            own = host.process_cpu_s() + sum(self._node_cpu.values())
            self.host.append(host.Snapshot(now, host.read_stat(), host.load_1m(), own))

    @staticmethod
    def _descends(ppid, me) -> bool:
        for _ in range(6):
            if ppid == me:
                return True
            st = _stat(ppid)
            if st is None or ppid <= 1:
                return False
            ppid = int(st[1])
        return False

    def stop(self):
        self._halt.set()
        self.join(2.0)

    def host_figures(self, t_from: float | None = None, t_to: float | None = None) -> dict:
        """The host's figures (``piezo_control.realtime.host.between``) from the first
        snapshot at or after ``t_from`` to the last at or before ``t_to`` (monotonic s;
        default: all), and the most and least 1-min load average seen there."""
        from piezo_control.realtime import host
        win = [s for s in self.host if (t_from is None or s.t >= t_from)
               and (t_to is None or s.t <= t_to)]
        if len(win) < 2:
            return {"steal": None, "other_cores": None, "load": [None, None],
                    "reason": "fewer than two snapshots of the host in the run"}
        out = host.between(win[0], win[-1])
        loads = [s.load for s in win if s.load is not None]
        out["load_range"] = [min(loads), max(loads)] if loads else [None, None]
        return out

    def share(self, skip_s: float = STARTUP_S) -> dict:
        """Node -> CPU seconds per wall second after its first ``skip_s`` seconds."""
        out = {}
        for node, tr in self.trace.items():
            t0 = tr[0][0] + skip_s
            win = [p for p in tr if p[0] >= t0]
            if len(win) >= 2 and win[-1][0] > win[0][0]:
                out[node] = (win[-1][1] - win[0][1]) / (win[-1][0] - win[0][0])
        return out


# --- one real-time run -------------------------------------------------------------------------

def _config(tmp: str, duration: float, overrides: dict | None = None) -> str:
    """config/paper.yaml with the trajectory repeated to cover ``duration`` (and overrides:
    node -> {parameter: value})."""
    from piezo_sim.core.loop import Config
    one = Config.from_yaml(CONFIG).trajectory.duration
    with open(CONFIG, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    doc["/**/trajectory_publisher"]["ros__parameters"]["cycles"] = int(duration / one) + 3
    for node, values in (overrides or {}).items():
        doc[f"/**/{node}"]["ros__parameters"].update(values)
    path = os.path.join(tmp, "realtime.yaml")
    with open(path, "w", encoding="utf-8") as fh:
        yaml.safe_dump(doc, fh)
    return path


def _diag(diagnostics: dict, node: str) -> dict:
    for name, values in diagnostics.items():
        if node in name:
            return values
    return {}


def _num(values: dict, key: str, default=math.nan) -> float:
    try:
        return float(values.get(key, default))
    except (TypeError, ValueError):
        return default


def run_once(mode: str, duration: float, tmp: str, overrides: dict | None = None) -> dict:
    """One real-time run (``mode`` in MODES); its tracking, timing and CPU figures."""
    from piezo_control.analysis import analyze
    from piezo_sim.graph.runner import Axis, run_graph
    cfg = _config(tmp, duration, overrides)
    record = os.path.join(tmp, f"rec_{mode}")
    hog = None
    if mode == "hog":
        hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    watch = CpuWatch()
    watch.start()
    t0 = time.monotonic()
    try:
        res = run_graph(cfg, [Axis()], lockstep=False, duration=duration, record=record,
                        progress=False, env=dict(os.environ), composed=(mode == "composed"),
                        loop=False,   # the three processes over the topics, not the loop
                        log_dir=os.path.join(tmp, f"log_{mode}"))[0]
    finally:
        watch.stop()
        if hog is not None:
            hog.kill()
            hog.wait()
    wall = time.monotonic() - t0
    bag = os.path.join(record, "bag")
    data = analyze.load_bag(bag)
    m_all = analyze.compute_metrics(data)
    # the analysis's error (its reference is the controller's: the setpoint messages applied
    # in order) from the start of the trajectory the run followed: the runner restarts it, so
    # the bag holds two with origins about a second apart, and before the last one's start
    # the controller may not run yet
    from bench.replay import setpoint_trajectories
    trajs = setpoint_trajectories(bag)
    keep = data.t_ns >= (trajs[-1].start_ns if trajs else 0)

    def kept(a):
        return None if a is None else a[keep]
    window = dataclasses.replace(
        data, t_ns=data.t_ns[keep], t=data.t[keep], x=data.x[keep], x_d=data.x_d[keep],
        x_d_dot=data.x_d_dot[keep], x_d_ddot=data.x_d_ddot[keep],
        x_measured=kept(data.x_measured), x_true=kept(data.x_true),
        x_dot_true=kept(data.x_dot_true), voltage=kept(data.voltage),
        terms={k: v[keep] for k, v in data.terms.items()})
    m = analyze.compute_metrics(window)
    measured = m if m["x_source"] == "measured" else _measured_metrics(window)
    fs = 2500.0
    period = round(1e9 / fs)
    stamps = sorted(set(int(t) for t in data.t_ns))
    grid = (stamps[-1] - stamps[0]) // period + 1 if stamps else 0
    plant = _diag(res.diagnostics, "piezo_plant")
    ctrl = _diag(res.diagnostics, "robust_adaptive_controller")
    published = _num(plant, "samples")
    answered = _num(plant, "commands_before_next_sample")
    missed = _num(plant, "missed_ticks", 0.0)
    rate = fs * (published / (published + missed) if published else 0.0)
    cpu = {node: share * 1e6 / rate if rate else math.nan
           for node, share in watch.share().items()}
    return {
        "mode": mode, "duration_s": duration, "wall_s": wall,
        "samples_in_bag": len(stamps), "bag_grid_samples": int(grid),
        "bag_grid_share": len(stamps) / grid if grid else 0.0,
        # the plant's counters: samples published / sample periods integrated (whole run)
        "grid_share": published / (published + missed) if published else 0.0,
        "samples_published": published,
        "answered_before_next_share": answered / published if published else math.nan,
        "safe_state_entries": _num(ctrl, "safe_state_entries"),
        "hold_episodes": _num(ctrl, "hold_episodes"),
        "position_gap_p99_us": _num(ctrl, "position_gap_p99_us"),
        "position_gap_max_us": _num(ctrl, "position_gap_max_us"),
        "plant_command_timeouts": _num(plant, "command_timeouts"),
        "missed_ticks": _num(plant, "missed_ticks"),
        "command_latency_p50_us": _num(plant, "command_latency_p50_us"),
        "command_latency_p99_us": _num(plant, "command_latency_p99_us"),
        # the error of x_source: the true position when ~/ground_truth is at every sample, else
        # (ground_truth_publish_rate < fs, the default) the measured one at every sample
        "x_source": m["x_source"],
        "max_error_motion_um": m["max_abs_error_motion_m"] * 1e6,
        "rms_error_motion_um": m["rms_error_motion_m"] * 1e6,
        "max_error_rest_um": m["max_abs_error_steady_m"] * 1e6,
        "rms_error_rest_um": m["rms_error_steady_m"] * 1e6,
        # the analysis over the whole bag, the first trajectory's samples too
        "analysis_whole_bag_um": {
            "max_motion": m_all["max_abs_error_motion_m"] * 1e6,
            "rms_motion": m_all["rms_error_motion_m"] * 1e6,
            "max_rest": m_all["max_abs_error_steady_m"] * 1e6,
            "rms_rest": m_all["rms_error_steady_m"] * 1e6},
        # the true position's error at the samples that have it (thinned ~/ground_truth)
        "true_um": {k: m.get(f"{v}_true_m", math.nan) * 1e6 for k, v in (
            ("max_motion", "max_abs_error_motion"), ("rms_motion", "rms_error_motion"),
            ("max_rest", "max_abs_error_steady"), ("rms_rest", "rms_error_steady"))},
        "true_samples": m.get("true_samples", m["samples"]),
        # of the measured position (2 nm noise) at every sample that has one
        "measured_um": {k: measured[v] * 1e6 for k, v in (
            ("max_motion", "max_abs_error_motion_m"), ("rms_motion", "rms_error_motion_m"),
            ("max_rest", "max_abs_error_steady_m"), ("rms_rest", "rms_error_steady_m"))},
        "setpoint_messages": _count_setpoints(bag),
        "load_average": os.getloadavg(),
        # steal and other work after start-up, as the CPU figures are taken
        "host": watch.host_figures(watch.host[0].t + STARTUP_S if watch.host else None),
        "cpu_us_per_sample": cpu,
        "exit_codes": res.exit_codes,
        "overrides": overrides or {},
    }


def _measured_metrics(data) -> dict:
    """Tracking metrics of the measured position of ``data`` (a ``BagData`` whose samples are
    the ground truth's) at the samples that have one."""
    import numpy as np

    from piezo_control.core.metrics import tracking_metrics
    if data.x_measured is None:
        return {k: math.nan for k in ("max_abs_error_motion_m", "rms_error_motion_m",
                                      "max_abs_error_steady_m", "rms_error_steady_m")}
    have = np.isfinite(data.x_measured)
    return tracking_metrics(data.t[have], data.x_measured[have], data.x_d[have],
                            data.x_d_dot[have], data.x_d_ddot[have])


def _count_setpoints(bag: str) -> int:
    from rosbags.rosbag2 import Reader
    with Reader(bag) as reader:
        return sum(c.msgcount for c in reader.connections if c.topic.endswith("setpoint"))


# --- error against a fixed command delay (in process) -------------------------------------------

def delay_sweep(delays=DELAYS, png: str | None = None) -> list:
    from piezo_sim.core.loop import Config, run
    base = Config.from_yaml(CONFIG)
    rows = []
    for d in delays:
        m = run(dataclasses.replace(base, command_delay_samples=float(d))).metrics
        rows.append({"delay_samples": d, "max_error_motion_um": m["max_abs_error_motion_m"] * 1e6,
                     "max_error_rest_um": m["max_abs_error_steady_m"] * 1e6,
                     "rms_error_motion_um": m["rms_error_motion_m"] * 1e6})
    if png:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(6, 3.6))
        x = [r["delay_samples"] for r in rows]
        ax.plot(x, [r["max_error_motion_um"] for r in rows], "o-", label="max, motion")
        ax.plot(x, [r["rms_error_motion_um"] for r in rows], "s-", label="RMS, motion")
        ax.plot(x, [r["max_error_rest_um"] for r in rows], "^-", label="max, at rest")
        ax.set_xlabel("command delay (samples of 0.4 ms)")
        ax.set_ylabel("tracking error (um)")
        ax.set_title("paper pattern, in process: error against command delay")
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(png, dpi=110)
    return rows


# --- report ------------------------------------------------------------------------------------

def markdown(runs: list, sweep: list) -> str:
    out = ["## Real time: tracking at 2.5 kHz (`python -m bench.realtime_topics`)", "",
           "Three processes (or `--composed`: one) and the recorder, the paper pattern "
           "repeated, analysed from the bag. Goals: >= 99 % of the grid, >= 95 % answered "
           "before the next sample, 0 safe-state entries, <= 1.0 / 0.05 um.", "",
           "| run | grid sampled | answered before next | safe entries | holds | max / RMS "
           "error in motion (um) | max / RMS at rest (um) | CPU us/sample: plant, controller, "
           "trajectory, recorder (composed) |",
           "|---|---|---|---|---|---|---|---|"]
    for r in runs:
        c = r["cpu_us_per_sample"]
        cpu = ", ".join(f"{c[k]:.0f}" if k in c else "-" for k in
                        ("plant", "controller", "trajectory", "recorder"))
        if "composed" in c:
            cpu += f" ({c['composed']:.0f})"
        out.append(f"| {r['mode']} | {100 * r['grid_share']:.1f} % | "
                   f"{100 * r['answered_before_next_share']:.1f} % | "
                   f"{r['safe_state_entries']:.0f} | {r['hold_episodes']:.0f} | "
                   f"{r['max_error_motion_um']:.3f} / {r['rms_error_motion_um']:.3f} | "
                   f"{r['max_error_rest_um']:.3f} / {r['rms_error_rest_um']:.3f} | {cpu} |")
    out += ["", "Error of: " + "; ".join(
        f"{r['mode']} the {'true' if r['x_source'] == 'ground_truth' else 'measured'} position"
        + ("" if r["x_source"] == "ground_truth" else
           f" (true position at {r['true_samples']} samples: max {r['true_um']['max_motion']:.3f}"
           f" um in motion, {r['true_um']['max_rest']:.3f} um at rest)") for r in runs),
        "", "Controller position gaps (p99 / max, us): " + "; ".join(
        f"{r['mode']} {r['position_gap_p99_us']:.0f} / {r['position_gap_max_us']:.0f}"
        for r in runs), "",
        "Error against a fixed command delay, in process (`command_delay_samples`; "
        "`bench/results/realtime_delay.png`):", "",
        "| delay (samples) | max error in motion (um) | RMS in motion (um) | max at rest (um) |",
        "|---|---|---|---|"]
    for s in sweep:
        out.append(f"| {s['delay_samples']:g} | {s['max_error_motion_um']:.3f} | "
                   f"{s['rms_error_motion_um']:.3f} | {s['max_error_rest_um']:.3f} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.realtime_topics", description=__doc__.split(
        "\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="wall seconds per run")
    ap.add_argument("--modes", default=",".join(MODES), help="comma-separated: " + ", ".join(MODES))
    ap.add_argument("--no-sweep", action="store_true", help="skip the delay sweep")
    ap.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE",
                    help="override a parameter for the runs (YAML value), e.g. "
                         "robust_adaptive_controller.state_publish_rate=100")
    ap.add_argument("--out", default=RESULTS, help="folder for realtime.json/.md/_delay.png")
    ap.add_argument("--keep", action="store_true",
                    help="keep the runs' bags and logs in OUT/runs (for bench.replay, which "
                         "needs ~/state at every sample: add --set "
                         "robust_adaptive_controller.state_publish_rate=2500)")
    args = ap.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        node, _, param = key.partition(".")
        overrides.setdefault(node, {})[param] = yaml.safe_load(value)
    os.makedirs(args.out, exist_ok=True)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    runs = []
    keep = os.path.join(args.out, "runs") if args.keep else None
    if keep:
        os.makedirs(keep, exist_ok=True)
    with (contextlib.nullcontext(keep) if keep else
          tempfile.TemporaryDirectory(prefix="piezo_rt_")) as tmp:
        for mode in [m for m in args.modes.split(",") if m]:
            if mode not in MODES:
                ap.error(f"--modes: {mode!r} is not one of {MODES}")
            print(f"[realtime] {mode}: {args.duration:g} s ...", file=sys.stderr, flush=True)
            r = run_once(mode, args.duration, tmp, overrides)
            runs.append(r)
            print(json.dumps(r, default=float), file=sys.stderr, flush=True)
    sweep = [] if args.no_sweep else delay_sweep(
        png=os.path.join(args.out, "realtime_delay.png"))
    doc = {"runs": runs, "delay_sweep": sweep, "load_average": os.getloadavg(),
           "cpus": os.cpu_count()}
    with open(os.path.join(args.out, "realtime.json"), "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=2, default=float)
        fh.write("\n")
    md = markdown(runs, sweep)
    with open(os.path.join(args.out, "realtime.md"), "w", encoding="utf-8") as fh:
        fh.write(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())

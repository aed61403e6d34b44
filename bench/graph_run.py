"""One run of the loop's graph for the benchmarks, and what it measured.

:func:`run_graph` starts the monitor (``python -m bench.ros_loop monitor``) and the three node
executables (or ``piezo_loop``, the three in one process; optionally the recorder, or
subscribers that take nothing) in a domain of their own, in real time or in lockstep exactly as
``piezo_sim.graph.runner`` starts them (forked from a preloaded interpreter with
``PIEZO_FORK_NODES=1``, as the runner does), each once the last is up (real time) or all gated
by the monitor (lockstep), polls each process's CPU time, stops them and returns the monitor's
record. :func:`analyse_realtime` and :func:`analyse_lockstep` turn a record into
rates, latencies, deadline misses and CPU shares (the definitions are in their docstrings).
"""

from __future__ import annotations

import json
import os
import time

from bench.common import REPO
from bench.pingpong import null_types
from bench.procs import PY, cpu_seconds, ros_env, start, stop
from piezo_control.interfaces import names
from piezo_sim.graph.commands import (COMPOSED_MODULE, NODES, RECORDER_MODULE, lockstep_params,
                                      node_command, params_file as params_file_of)

# the bench's short names for the graph's nodes (piezo_sim.graph.commands.NODES: name, module)
NODE_NAMES = {"plant": names.PLANT, "trajectory": names.TRAJECTORY,
              "controller": names.CONTROLLER}
NODE_MODULES = dict({short: dict(NODES)[name] for short, name in NODE_NAMES.items()},
                    recorder=RECORDER_MODULE)


def nodes_available() -> tuple:
    """(True, "") when the three node modules exist, else (False, what is missing)."""
    files = [os.path.join(*module.split(".")) + ".py" for module in NODE_MODULES.values()]
    missing = [f for f in files if not os.path.exists(os.path.join(REPO, f))]
    return (not missing, ", ".join(missing))


def _wait_for(predicate, proc, timeout: float = 60.0) -> None:
    """Poll ``predicate`` until true, ``proc`` has ended or ``timeout`` seconds passed."""
    deadline = time.monotonic() + timeout
    while not predicate() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)


def _count(path: str) -> int:
    """The number in the file ``path`` (the monitor's ``--writers-file``), 0 if none yet."""
    try:
        with open(path, encoding="utf-8") as fh:
            return int(fh.read())
    except (OSError, ValueError):
        return 0


def _pctl(values, q):
    import numpy as np
    return float(np.percentile(values, q)) if len(values) else float("nan")


def run_graph(tmp: str, domain: int, mode: str, duration: float = 10.0, steps: int = 0,
              params_file: str | None = None, record: str | None = None,
              sent_ahead: bool = True, null_subs: bool = False,
              composed: bool = False) -> dict:
    """Start monitor + the three nodes (+ ``piezo_control.nodes.recorder`` writing the bag
    ``record``, lockstep only); return the monitor's record and CPU per node. Lockstep with
    ``piezo_sim.graph.commands.lockstep_params`` (``sent_ahead=False``: its plain design).
    ``null_subs``: :func:`null_subscribers` to the recorder's topics in a process of their own
    (lockstep). ``composed``: the three nodes in one process (``piezo_sim.nodes.composed``, as
    ``piezo_sim.graph.runner --composed`` starts it: their parameters in a file, a section each)."""
    params_file = params_file or os.path.join(REPO, "config", "paper.yaml")
    env = ros_env(domain)
    rec = os.path.join(tmp, f"monitor_{mode}.json")
    lock = mode == "lockstep"
    nodes = (("composed",) if composed else ("plant", "trajectory", "controller")) \
        + (("recorder",) if record else ())
    # each node's parameters besides the config file's and use_sim_time
    extra = {short: (dict(lockstep_params(steps, sent_ahead=sent_ahead)[name]) if lock else {})
             for short, name in NODE_NAMES.items()}   # exactly as piezo_sim.graph.runner runs it
    extra["trajectory"]["cycles"] = 1000
    gate = "/bench_monitor/go"
    if lock:   # reports often: a short run that goes fast still spans several to time
        extra["plant"]["diagnostics_period"] = 0.25 if steps >= 20000 else 0.05
        extra["plant"]["lockstep_wait_for"] = gate   # the monitor hears every report
    else:      # the latency of every output is measured from ~/state: publish each one; a
        # short run must still span several plant reports
        extra["controller"]["state_publish_rate"] = 2500.0
        extra["plant"]["diagnostics_period"] = 1.0 if duration >= 10.0 else 0.2
    extra["recorder"] = {"output": record, "nice_middleware": True}   # as piezo_sim.graph.runner
    procs = {}
    ready = os.path.join(tmp, f"monitor_{mode}.ready")
    matched = os.path.join(tmp, f"null_subscribers_{mode}.matched")
    writers = os.path.join(tmp, f"monitor_{mode}.writers")
    for f in (ready, matched, writers):
        if os.path.exists(f):
            os.remove(f)
    mon_cmd = [PY, "-m", "bench.ros_loop", "monitor", "--out", rec,
               "--duration", str(0 if lock else duration),
               "--topics", "diagnostics,done" if lock else "state,diagnostics",
               "--wait-recorded", str(steps if (lock and record) else 0),
               *(("--gate", gate, "--gate-nodes", "3", "--steps", str(steps)) if lock else
                 ("--writers-file", writers)),
               *(("--gate-recorder",) if lock and record else ()),
               *(("--gate-file", matched) if lock and null_subs else ()),
               "--ready", ready]
    mon_log = os.path.join(tmp, f"monitor_{mode}.log")
    procs["monitor"] = start(mon_cmd, env, mon_log)
    # a loaded machine can take seconds to start the monitor: a short lockstep run would be
    # over before it listens
    _wait_for(lambda: os.path.exists(ready), procs["monitor"])
    if null_subs:   # the monitor's gate opens once they are matched (--gate-file)
        procs["null_subscribers"] = start(
            [PY, "-m", "bench.ros_loop", "null-subscribers", "--topics",
             ",".join(null_types()), "--matched", matched], env)
    cmds = {}
    if record:
        cmds["recorder"] = node_command(RECORDER_MODULE, [params_file], "", True,
                                        extra["recorder"])
    if composed:   # one process: each node's parameters in a file section, as the graph does
        own = params_file_of({NODE_NAMES[k]: extra[k] for k in NODE_NAMES},
                             os.path.join(tmp, f"{mode}_composed.yaml"))
        cmds["composed"] = node_command(COMPOSED_MODULE, [params_file, own], "", lock)
    else:   # the plant last: it starts sampling at once; the others must be listening
        for short in ("controller", "trajectory", "plant"):
            cmds[short] = node_command(NODE_MODULES[short], [params_file], "", lock,
                                       extra[short])
    up = 0
    for name, cmd in cmds.items():
        procs[name] = start(cmd, env, os.path.join(tmp, f"{mode}_{name}.log"))
        if name not in ("plant", "composed") and not lock:   # real time: the plant samples
            up += 1    # at once (in lockstep it waits): on once the monitor hears this node
            _wait_for(lambda: _count(writers) >= up, procs[name])
    t0 = time.perf_counter()
    timeout = (duration + 60.0) if not lock else max(60.0, steps / 200.0)
    cpu_trace = []          # (wall ns, {node: cpu s}) every 0.1 s, for the measurement window
    while procs["monitor"].poll() is None and time.perf_counter() - t0 < timeout:
        cpu_trace.append((time.time_ns(), {n: cpu_seconds(procs[n].pid) for n in nodes}))
        time.sleep(0.1)
    cpu_trace.append((time.time_ns(), {n: cpu_seconds(procs[n].pid) for n in nodes}))
    wall = time.perf_counter() - t0
    alive = {n: p.poll() is None for n, p in procs.items()}
    codes = stop(procs)
    res = {"mode": mode, "domain": domain, "wall_s": wall, "exit_codes": codes,
           "alive_at_end": alive, "cpu_trace": cpu_trace}
    if not os.path.exists(rec):
        res["ok"] = False
        with open(mon_log, encoding="utf-8") as fh:
            res["reason"] = f"monitor wrote nothing (exit {codes['monitor']}): {fh.read()[-600:]}"
        return res
    with open(rec, encoding="utf-8") as fh:
        res["record"] = json.load(fh)
    r_ = res["record"]
    res["ok"] = (len(r_["state_stamp"]) > 10) if not lock else bool(r_["diagnostics"])
    if not res["ok"]:
        tails = {}
        for name in ("composed",) if composed else ("plant", "trajectory", "controller"):
            try:
                with open(os.path.join(tmp, f"{mode}_{name}.log"), encoding="utf-8") as fh:
                    tails[name] = fh.read()[-600:]
            except OSError:
                pass
        res["reason"] = f"too few observations; node logs: {tails}"
    return res


def cpu_over(trace: list, w0_ns: int, w1_ns: int) -> dict:
    """CPU share (of one core) of each node between two wall instants, from the 0.1 s trace."""
    inside = [(t, c) for t, c in trace if w0_ns <= t <= w1_ns]
    if len(inside) < 2:
        return {}
    (ta, ca), (tb, cb) = inside[0], inside[-1]
    return {n: ((cb[n] - ca[n]) / ((tb - ta) * 1e-9) if ca.get(n) is not None
                and cb.get(n) is not None else None) for n in ca}


def _node_history(rec: dict, key: str) -> list:
    return next((v for k, v in rec.get("diagnostics", {}).items() if key in k), [])


def analyse_realtime(res: dict, fs: float = 2500.0) -> dict:
    """Rate, latency and deadline misses of a real-time run.

    The window is the span of the plant's diagnostics reports; its samples and late ticks are
    the differences of the plant's counters over it. Each controller output (``~/state``) whose
    stamp falls inside is counted on time when it arrived within one period of its stamp;
    ``missed`` = 1 - on-time outputs / plant samples (never computed, or late)."""
    import numpy as np
    rec = res["record"]
    period_ns = int(round(1e9 / fs))
    plant = [h for h in _node_history(rec, names.PLANT) if "samples" in h["values"]]
    ctrl = _node_history(rec, names.CONTROLLER)
    if len(plant) < 2:
        return {"ok": False, "reason": "fewer than two plant diagnostics reports"}
    a, b = plant[0], plant[-1]
    w0, w1 = a["arrival"], b["arrival"]
    span = (w1 - w0) * 1e-9
    n_samples = float(b["values"]["samples"]) - float(a["values"]["samples"])
    late = float(b["values"].get("deadline_misses", "nan")) - \
        float(a["values"].get("deadline_misses", "nan"))
    ss = np.asarray(rec["state_stamp"], dtype=np.int64)
    sa = np.asarray(rec["state_arrival"], dtype=np.int64)
    inside = (ss >= w0) & (ss < w1)
    lat = (sa[inside] - ss[inside]) * 1e-9
    _, first_idx = np.unique(ss[inside], return_index=True)
    lat_first = lat[first_idx]
    on_time = int(np.count_nonzero(lat_first <= period_ns * 1e-9))
    out = {"ok": True, "span_s": span, "samples": int(n_samples),
           "achieved_rate_hz": n_samples / span if span > 0 else float("nan"),
           "target_rate_hz": fs,
           "late_ticks_share": late / n_samples if n_samples else float("nan"),
           "plant_max_interval_s": float(b["values"].get("max_interval_s", "nan")),
           "outputs_in_window": int(len(lat_first)),
           "controller_computed_share": len(lat_first) / n_samples if n_samples else float("nan"),
           "latency_median_s": _pctl(lat_first, 50), "latency_p99_s": _pctl(lat_first, 99),
           "latency_max_s": float(lat_first.max()) if len(lat_first) else float("nan"),
           "missed_share": 1.0 - on_time / n_samples if n_samples else float("nan"),
           "plant_diagnostics": b["values"],
           "controller_diagnostics": ctrl[-1]["values"] if ctrl else {},
           "cpu_share": cpu_over(res["cpu_trace"], w0, w1)}
    return out


def analyse_lockstep(res: dict, steps: int) -> dict:
    """Steps per second from the plant's diagnostics (sample counter over wall time) while it
    was stepping; the monitor subscribes to nothing of the loop, so it cannot slow it down."""
    rec = res["record"]
    plant = [h for h in _node_history(rec, names.PLANT) if "samples" in h["values"]]
    running = [h for h in plant if 0 < float(h["values"]["samples"]) < steps]
    if len(running) < 2:
        return {"ok": False, "reason": f"fewer than two plant diagnostics reports while "
                f"stepping ({len(running)}); run more steps"}
    a, b = running[0], running[-1]
    w0, w1 = a["arrival"], b["arrival"]
    span = (w1 - w0) * 1e-9
    n = float(b["values"]["samples"]) - float(a["values"]["samples"])
    sps = n / span
    return {"ok": True, "samples": int(n), "span_s": span, "steps_per_s": sps,
            "real_time_factor_2500hz": sps / 2500.0, "finished": bool(rec.get("done")),
            "cpu_share": cpu_over(res["cpu_trace"], w0, w1)}


def bag_count(bag: str, topic: str) -> int | None:
    """Messages of ``topic`` in the bag ``bag`` (None if it cannot be read)."""
    try:
        from rosbags.rosbag2 import Reader
        with Reader(bag) as r:
            return sum(c.msgcount for c in r.connections if c.topic == topic)
    except Exception:  # noqa: BLE001 - reported as missing, the bench goes on
        return None

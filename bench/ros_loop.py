"""The ROS loop's timing: real time at 2.5 kHz, lockstep throughput, and the middleware's limit.

:func:`bench` runs every ROS measurement of BENCHMARKS.md, each in its own ``ROS_DOMAIN_ID``
(``domain_base`` + 0..3) with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: the ping-pongs
(``bench.pingpong``), the graph in real time and in lockstep (``bench.graph_run``), and in
lockstep the cost of recording, the gain of sending setpoints ahead and the three nodes in one
process, in alternating rounds so that a change of the machine's load hits every variant. The
:func:`monitor` process records what the graph publishes and never publishes itself;
``python -m bench.ros_loop <subcommand>`` is the entry of every helper process. Graph parts
are skipped, with the reason, when the node executables are not there.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

# run_graph, analyse_*, cpu_over, ros_env, cpu_seconds: also the API of other benchmarks
from bench.graph_run import (NODE_MODULES, NODE_NAMES, analyse_lockstep,  # noqa: F401
                             analyse_realtime, bag_count, cpu_over, nodes_available, run_graph)
from bench.pingpong import (make_executor, null_subscribers, pingpong, pingpong_beside,
                            pingpong_drive, pingpong_echo, pingpong_inprocess,
                            pingpong_one_process)
from bench.procs import cpu_seconds, ros_env  # noqa: F401
from piezo_control.core.timebase import stamp_ns
from piezo_control.interfaces import messages, names
from piezo_sim.graph import forked

DOMAIN_BASE = 121      # this bench's ROS_DOMAIN_IDs: base + 0..3
DOMAINS = {"pingpong_single": 0, "pingpong_events": 1, "realtime": 2, "lockstep": 3}
# rclpy's SingleThreadedExecutor and its EventsExecutor (the nodes' default, see
# piezo_control.ros.process.make_executor): the graph is compared with the same executor.
PINGPONG_EXECUTORS = ("single", "events")


def monitor(duration: float, out_path: str, max_samples: int = 0, idle_timeout: float = 10.0,
            executor: str = "events", topics: str = "state,diagnostics",
            wait_recorded: int = 0, ready: str = "", gate: str = "", gate_nodes: int = 0,
            gate_recorder: bool = False, gate_file: str = "", steps: int = 0,
            writers_file: str = "") -> int:
    """Record arrival times of ``position`` and ``robust_adaptive_controller/state``, and the
    last ``/diagnostics`` status of every node. Reader queues are deep (KEEP_LAST 1000) so the
    monitor does not drop what it falls behind on; it never publishes. ``wait_recorded``: at
    the end, wait (at most 30 s) until the recorder reports that many positions, so that the
    writers are not stopped before it holds them (as ``piezo_sim.graph --record`` waits).
    ``ready``: a file written once the subscriptions exist (the graph starts after it).
    ``gate``: a latched Bool the monitor publishes once ``gate_nodes`` writers of
    ``/diagnostics`` have matched its reader (and, with ``gate_recorder``, the recorder's
    ``~/ready`` came, and with ``gate_file`` that file exists): a lockstep plant waiting for it
    (``lockstep_wait_for``) steps only when every report it makes will be heard, however slowly
    discovery goes. With ``duration`` it records that long from the first ``~/state`` (and
    until two plant reports came), then until the plant's next report and 0.3 s (at most
    1.2 s); after ``~/done``, until the plant's report of ``steps`` samples came (at most 5 s).
    ``writers_file``: rewritten with the number of ``/diagnostics`` writers matched whenever it
    changes (the starter waits on it for a node to be up)."""
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.task import Future
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    rclpy.init()
    node = rclpy.create_node("bench_monitor")
    deep = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE)
    pos_stamp, pos_arrival, st_stamp, st_arrival = [], [], [], []
    diags = {}

    def on_pos(msg):
        pos_arrival.append(time.time_ns())
        pos_stamp.append(stamp_ns(msg.header.stamp))

    def on_state(msg):
        st_arrival.append(time.time_ns())
        st_stamp.append(stamp_ns(msg.header.stamp))

    def on_diag(msg):
        t = time.time_ns()
        for st in msg.status:
            diags.setdefault(st.name, []).append(
                {"arrival": t, "level": int.from_bytes(st.level, "little")
                 if isinstance(st.level, bytes) else int(st.level), "message": st.message,
                 "values": {kv.key: kv.value for kv in st.values}})

    wanted = set(topics.split(","))
    done = []
    if "position" in wanted:
        node.create_subscription(JointState, names.POSITION, on_pos, deep)
    if "state" in wanted:
        node.create_subscription(JointState, f"{names.CONTROLLER}/{names.STATE}", on_state, deep)
    diag_sub = node.create_subscription(DiagnosticArray, names.DIAGNOSTICS, on_diag, 100)
    from rclpy.qos import DurabilityPolicy
    from std_msgs.msg import Bool
    latched = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    recorder_ready = []
    if gate_recorder:
        node.create_subscription(Bool, f"{names.RECORDER}/{names.READY}",
                                 lambda m: recorder_ready.append(m.data), latched)
    gate_pub = node.create_publisher(Bool, gate, latched) if gate else None
    if "done" in wanted:
        node.create_subscription(Bool, f"{names.PLANT}/{names.DONE}",
                                 lambda m: done.append(time.time_ns()) if m.data else None,
                                 latched)
    counts = []   # the recorder's ~/recorded messages
    if wait_recorded:
        from std_msgs.msg import UInt64MultiArray
        node.create_subscription(UInt64MultiArray, f"{names.RECORDER}/{names.RECORDED_COUNTS}",
                                 counts.append, latched)
    ex = make_executor(executor)
    ex.add_node(node)
    if ready:
        with open(ready, "w", encoding="utf-8") as fh:
            fh.write("ready\n")
    never = Future()
    if gate_pub is not None:
        t_end = time.monotonic() + 120.0
        while time.monotonic() < t_end and not (
                diag_sub.get_publisher_count() >= gate_nodes
                and (recorder_ready or not gate_recorder)
                and (not gate_file or os.path.exists(gate_file))):
            ex.spin_until_future_complete(never, timeout_sec=0.05)
        gate_pub.publish(Bool(data=True))    # after 120 s anyway: the run then reports it
    t_start = time.monotonic()
    first = None
    last_n, last_change = 0, time.monotonic()
    def progress():
        n = len(pos_arrival) + len(st_arrival)
        for h in diags.values():
            n += len(h)
        return n

    writers = -1

    def plant_reports() -> list:
        return [h for k, v in diags.items() if names.PLANT in k for h in v
                if "samples" in h["values"]]

    def note_writers():
        nonlocal writers
        n = diag_sub.get_publisher_count()
        if writers_file and n != writers:
            writers = n
            with open(writers_file + ".tmp", "w", encoding="utf-8") as fh:
                fh.write(f"{n}\n")
            os.replace(writers_file + ".tmp", writers_file)

    while rclpy.ok():
        note_writers()
        ex.spin_until_future_complete(never, timeout_sec=0.1)
        now = time.monotonic()
        if (pos_arrival or st_arrival) and first is None:
            first = now
        n = progress()
        if n != last_n:
            last_n, last_change = n, now
        if first is not None and duration > 0 and now - first >= duration \
                and len(plant_reports()) >= 2:   # a plant heard late: its reports span the run
            break
        if max_samples and len(st_arrival) >= max_samples:
            break
        if done:
            break
        # idle: nothing new for idle_timeout once the loop ran (a loaded machine can take
        # tens of seconds to start the nodes: before the first message, a minute)
        if now - last_change > (idle_timeout if last_n else max(idle_timeout, 60.0)):
            break
        if now - t_start > 600.0:
            break
    def plant_finished() -> bool:   # its report at the finish: every earlier one came before
        return any(float(h["values"]["samples"]) >= steps for h in plant_reports())
    if done and steps:
        t_end = time.monotonic() + 5.0
        while not plant_finished() and time.monotonic() < t_end:
            ex.spin_until_future_complete(never, timeout_sec=0.05)
    else:   # a last look at /diagnostics: until the plant's next report, and 0.3 s for the
        # outputs stamped before it; at most 1.2 s (the nodes publish about once a second)
        n0, seen = len(plant_reports()), None
        t_end = time.monotonic() + 1.2
        while time.monotonic() < min(t_end, seen + 0.3 if seen else t_end):
            ex.spin_until_future_complete(never, timeout_sec=0.05)
            if seen is None and len(plant_reports()) > n0:
                seen = time.monotonic()

    def recorded() -> int:
        return messages.recorded_counts(counts[-1]).get(names.POSITION, 0) if counts else 0
    t_end = time.monotonic() + 30.0
    while wait_recorded and recorded() < wait_recorded and time.monotonic() < t_end:
        ex.spin_until_future_complete(never, timeout_sec=0.1)
    with open(out_path, "w", encoding="utf-8") as fh:
        json.dump({"pos_stamp": pos_stamp, "pos_arrival": pos_arrival, "state_stamp": st_stamp,
                   "state_arrival": st_arrival, "diagnostics": diags, "done": done}, fh)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def alternating(tmp: str, domain: int, steps: int, first: dict, pairs: int, variants: dict,
                log=None, beside=None) -> dict:
    """Lockstep steps/s of the graph as ``python -m piezo_sim.graph`` runs it and of each
    variant (label -> ``variant(i)`` = ``run_graph`` keyword arguments of pair ``i``), in
    alternating rounds so that a change of the machine's load hits every run of a round; the
    first plain run is ``first`` (the lockstep measurement itself). ``ratios`` = variant /
    plain per round. ``beside()`` (if given) runs after each new plain run; ``beside`` holds
    ``(plain steps/s, its result)`` pairs."""
    import statistics
    log = log or (lambda s: None)
    plain, other, last, near = [], {k: [] for k in variants}, {}, []
    for i in range(pairs):
        if i == 0:
            p = first
        else:
            log(f"[ros] lockstep, round {i + 1}/{pairs}: as piezo_sim.graph.runner runs it")
            r = run_graph(tmp, domain, "lockstep", steps=steps)
            p = analyse_lockstep(r, steps) if r["ok"] else r
            if beside is not None and p.get("ok"):
                near.append((p["steps_per_s"], beside()))
        if not p.get("ok"):
            return {"ok": False, "reason": p.get("reason")}
        plain.append(p["steps_per_s"])
        for label, variant in variants.items():
            log(f"[ros] lockstep, round {i + 1}/{pairs}: {label}")
            r = run_graph(tmp, domain, "lockstep", steps=steps, **variant(i))
            q = dict(analyse_lockstep(r, steps), exit_codes=r["exit_codes"]) if r["ok"] else r
            if not q.get("ok"):
                return {"ok": False, "reason": q.get("reason")}
            other[label].append(q["steps_per_s"])
            last[label] = q
    out = {"ok": True, "pairs": pairs, "steps": steps, "plain_steps_per_s": plain,
           "beside": near, "variants": {}}
    for label, v in other.items():
        ratios = [b / a for a, b in zip(plain, v)]
        out["variants"][label] = {"steps_per_s": v, "ratios": ratios,
                                  "median_ratio": statistics.median(ratios),
                                  "last": last[label]}
    return out


def recording_cost(tmp: str, domain: int, steps: int, plain_first: dict, pairs: int,
                   log=None, beside=None) -> dict:
    """Lockstep steps/s without and with the recorder (its default topics, its own process,
    ``nice_middleware`` on as ``piezo_sim.graph.runner --record`` starts it in lockstep) and with
    :func:`null_subscribers` instead (the middleware's share), in :func:`alternating` rounds.
    Cost = 1 - median(with / without) over the rounds. The bags are read back: recorded
    position messages must equal the steps."""
    bags = [os.path.join(tmp, f"recording_{i}", "bag") for i in range(pairs)]
    res = alternating(tmp, domain, steps, plain_first, pairs,
                      {"with the recorder": lambda i: {"record": bags[i]},
                       "with subscribers that take nothing": lambda i: {"null_subs": True}},
                      log, beside)
    if not res["ok"]:
        return res
    rec = res["variants"].pop("with the recorder")
    null = res.pop("variants").pop("with subscribers that take nothing")
    res.update(recorded_steps_per_s=rec["steps_per_s"], ratios=rec["ratios"],
               median_ratio=rec["median_ratio"], cost=1.0 - rec["median_ratio"],
               null_steps_per_s=null["steps_per_s"], null_ratios=null["ratios"],
               null_cost=1.0 - null["median_ratio"],
               recorded_positions=[bag_count(b, names.topic("", names.POSITION)) for b in bags],
               recorder_cpu_share=rec["last"]["cpu_share"].get("recorder"))
    return res


def sent_ahead_gain(tmp: str, domain: int, steps: int, first: dict, pairs: int,
                    log=None, beside=None) -> dict:
    """What sending the setpoints ahead buys: lockstep steps/s as ``piezo_sim.graph.runner`` runs it
    and without ``lead_samples``/``points_per_message``/``clock_from_position``, in
    :func:`alternating` pairs. ``speedup`` = 1 / median(plain design / as run)."""
    label = "setpoints on each /clock, controller reading /clock"
    res = alternating(tmp, domain, steps, first, pairs, {label: lambda i: {"sent_ahead": False}},
                      log, beside)
    if not res["ok"]:
        return res
    v = res.pop("variants")[label]
    res.update(without_steps_per_s=v["steps_per_s"], ratios=v["ratios"],
               median_ratio=v["median_ratio"], speedup=1.0 / v["median_ratio"],
               without_cpu_share=v["last"]["cpu_share"])
    return res


def composed_lockstep(tmp: str, domain: int, pp_domain: int, steps: int, pairs: int,
                      log=None, n_pingpong: int = 5000) -> dict:
    """The lockstep graph with its three nodes in one process (``piezo_sim.nodes.composed``),
    ``pairs`` runs, each followed by the two-process and the in-process ping-pong."""
    import statistics
    log = log or (lambda s: None)
    runs = []
    for i in range(pairs):
        log(f"[ros] lockstep, composed, run {i + 1}/{pairs}: the three nodes in one process")
        r = run_graph(tmp, domain, "lockstep", steps=steps, composed=True)
        q = dict(analyse_lockstep(r, steps), exit_codes=r["exit_codes"]) if r["ok"] else r
        if not q.get("ok"):
            return {"ok": False, "reason": q.get("reason")}
        log("[ros] ping-pong beside it: two processes, then one")
        two = pingpong_beside(tmp, pp_domain, n_pingpong)
        one = pingpong_one_process(n_pingpong, tmp, pp_domain)
        runs.append({"steps_per_s": q["steps_per_s"], "pingpong_two_processes": two,
                     "pingpong_one_process": one.get("round_trips_per_s"),
                     "cpu_share": q["cpu_share"].get("composed"),
                     "exit_codes": q["exit_codes"]})
    sps = [r["steps_per_s"] for r in runs]
    r2 = [r["steps_per_s"] / r["pingpong_two_processes"] for r in runs
          if r["pingpong_two_processes"]]
    r1 = [r["steps_per_s"] / r["pingpong_one_process"] for r in runs
          if r["pingpong_one_process"]]
    return {"ok": True, "steps": steps, "runs": runs,
            "median_steps_per_s": statistics.median(sps),
            "real_time_factor_2500hz": statistics.median(sps) / 2500.0,
            "ratios_to_pingpong_two_processes": r2,
            "median_ratio_to_pingpong_two_processes": statistics.median(r2) if r2 else None,
            "ratios_to_pingpong_one_process": r1,
            "median_ratio_to_pingpong_one_process": statistics.median(r1) if r1 else None}


# each mode's sizes: ping-pong round trips, seconds of real time, lockstep steps, alternating
# pairs, steps of the composed graph (a fast one must still span two plant reports), round trips
# of a ping-pong beside a lockstep run
SIZES = {
    "full": {"pingpong": 20000, "realtime_s": 20.0, "steps": 30000, "pairs": 3,
             "composed_steps": 30000, "beside": 5000, "composed_beside": 5000},
    "quick": {"pingpong": 2000, "realtime_s": 4.0, "steps": 5000, "pairs": 1,
              "composed_steps": 20000, "beside": 2000, "composed_beside": 5000},
    "smoke": {"pingpong": 100, "realtime_s": 0.5, "steps": 400, "pairs": 1,
              "composed_steps": 1000, "beside": 100, "composed_beside": 100},
}


def _measured(run: dict, analysis) -> dict:
    """``analysis(run)`` with the run's exit codes, or the failed run without its raw record."""
    if not run["ok"]:
        return {k: v for k, v in run.items() if k not in ("record", "cpu_trace")}
    return dict(analysis(run), exit_codes=run["exit_codes"])


def _realtime(tmp: str, domain: int, seconds: float, log) -> dict:
    """The graph in real time at 2.5 kHz: three processes, then the three nodes in one."""
    out = {}
    for key, composed, what in (("realtime", False, ""),
                                ("realtime_composed", True, ", the three nodes in one process")):
        log(f"[ros] real time at 2.5 kHz for {seconds:g} s{what}")
        out[key] = _measured(run_graph(tmp, domain, "realtime", duration=seconds,
                                       composed=composed), analyse_realtime)
    return out


def _lockstep(tmp: str, dom: dict, size: dict, log) -> dict:
    """The lockstep graph, then its variants (recording, plain design, composed) beside it."""
    steps, pairs = size["steps"], size["pairs"]
    log(f"[ros] lockstep, {steps} steps")
    lso = _measured(run_graph(tmp, dom["lockstep"], "lockstep", steps=steps),
                    lambda r: analyse_lockstep(r, steps))
    out = {"lockstep": lso}

    def beside():
        log(f"[ros] ping-pong (events executor) beside it, {size['beside']} round trips")
        return pingpong_beside(tmp, dom["pingpong_events"], size["beside"])
    near = [(lso["steps_per_s"], beside())] if lso.get("ok") else []
    out["recording"] = recording_cost(tmp, dom["lockstep"], steps, lso, pairs=pairs, log=log,
                                      beside=beside)
    out["sent_ahead"] = sent_ahead_gain(tmp, dom["lockstep"], steps, lso, pairs=pairs, log=log,
                                        beside=beside)
    out["composed"] = composed_lockstep(tmp, dom["lockstep"], dom["pingpong_events"],
                                        size["composed_steps"], pairs=pairs, log=log,
                                        n_pingpong=size["composed_beside"])
    if out["composed"].get("ok") and lso.get("ok"):
        out["composed"]["ratio_to_three_processes"] = (out["composed"]["median_steps_per_s"]
                                                       / lso["steps_per_s"])
    if lso.get("ok"):
        lso["beside"] = pingpong_pairs(
            near + [x for k in ("recording", "sent_ahead") for x in out[k].get("beside", [])])
    return out


def bench(tmp: str, mode: str = "quick", log=None, domain_base: int = DOMAIN_BASE) -> dict:
    """Everything of the module docstring at the sizes of ``mode`` (:data:`SIZES`); graph parts
    skipped when the nodes are missing."""
    log = log or (lambda s: None)
    size = SIZES[mode]
    dom = {k: domain_base + v for k, v in DOMAINS.items()}
    out = {"forked_processes": forked.enabled(os.environ)}   # see bench.procs.start
    for ex in PINGPONG_EXECUTORS:
        log(f"[ros] ping-pong ({ex} executor), {size['pingpong']} round trips")
        out[f"pingpong_{ex}"] = pingpong(size["pingpong"], tmp, executor=ex,
                                         domain=dom[f"pingpong_{ex}"])
    ok, missing = nodes_available()
    if not ok:
        reason = f"SKIPPED: node executables not available ({missing})"
        out["realtime"] = {"ok": False, "skipped": True, "reason": reason}
        out["lockstep"] = {"ok": False, "skipped": True, "reason": reason}
        log(f"[ros] {reason}")
        return out
    out.update(_realtime(tmp, dom["realtime"], size["realtime_s"], log))
    out.update(_lockstep(tmp, dom, size, log))
    lso = out["lockstep"]
    for ex in PINGPONG_EXECUTORS:
        pp = out[f"pingpong_{ex}"]
        if lso.get("ok") and pp.get("ok"):
            lso[f"ratio_to_pingpong_{ex}"] = lso["steps_per_s"] / pp["round_trips_per_s"]
    return out


def pingpong_pairs(runs: list) -> dict:
    """``(lockstep steps/s, round trips/s of the ping-pong right after it or None)`` pairs: the
    ratios, and their median."""
    import statistics
    pairs = [(a, b) for a, b in runs if b]
    ratios = [a / b for a, b in pairs]
    return {"lockstep_steps_per_s": [a for a, _ in pairs],
            "pingpong_round_trips_per_s": [b for _, b in pairs], "ratios": ratios,
            "median_ratio": statistics.median(ratios) if ratios else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="bench.ros_loop helper processes")
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("pingpong-echo")
    e.add_argument("--executor", default="single", choices=("single", "events"))
    d = sub.add_parser("pingpong-drive")
    d.add_argument("--n", type=int, default=10000)
    d.add_argument("--out", required=True)
    d.add_argument("--executor", default="single", choices=("single", "events"))
    m = sub.add_parser("monitor")
    m.add_argument("--out", required=True)
    m.add_argument("--duration", type=float, default=10.0)
    m.add_argument("--max-samples", type=int, default=0)
    m.add_argument("--topics", default="state,diagnostics")
    m.add_argument("--wait-recorded", type=int, default=0)
    m.add_argument("--ready", default="")
    m.add_argument("--gate", default="")
    m.add_argument("--gate-nodes", type=int, default=0)
    m.add_argument("--gate-recorder", action="store_true")
    m.add_argument("--gate-file", default="")
    m.add_argument("--steps", type=int, default=0)
    m.add_argument("--writers-file", default="")
    z = sub.add_parser("null-subscribers")
    z.add_argument("--topics", required=True)
    z.add_argument("--matched", default="")
    q = sub.add_parser("pingpong-inprocess")
    q.add_argument("--n", type=int, default=10000)
    q.add_argument("--out", required=True)
    c = sub.add_parser("pingpong", help="a ping-pong between two processes: round trips/s and "
                       "the CPU of each side per round trip (the floor of a loop node's budget)")
    c.add_argument("--n", type=int, default=5000)
    c.add_argument("--executor", default="events", choices=("single", "events"))
    c.add_argument("--domain", type=int, default=DOMAIN_BASE)
    c.add_argument("--runs", type=int, default=3)
    args = ap.parse_args(argv)
    if args.cmd == "pingpong":
        import tempfile
        keys = ("round_trips_per_s", "drive_cpu_us_per_round_trip", "echo_cpu_us_per_round_trip")
        with tempfile.TemporaryDirectory(prefix="bench_pp_") as tmp:
            for i in range(args.runs):
                r = pingpong(args.n, tmp, args.domain, executor=args.executor)
                print(json.dumps({k: round(r[k], 1) for k in keys if k in r} if r.get("ok")
                                 else r) + f"  load {os.getloadavg()[0]:.1f}", flush=True)
        return 0
    if args.cmd == "pingpong-inprocess":
        return pingpong_inprocess(args.n, args.out)
    if args.cmd == "null-subscribers":
        return null_subscribers(args.topics, args.matched)
    if args.cmd == "pingpong-echo":
        return pingpong_echo(args.executor)
    if args.cmd == "pingpong-drive":
        return pingpong_drive(args.n, args.out, args.executor)
    return monitor(args.duration, args.out, args.max_samples, topics=args.topics,
                   wait_recorded=args.wait_recorded, ready=args.ready, gate=args.gate,
                   gate_nodes=args.gate_nodes, gate_recorder=args.gate_recorder,
                   gate_file=args.gate_file, steps=args.steps, writers_file=args.writers_file)


if __name__ == "__main__":
    sys.exit(main())

"""An XYZ stage in one command: three axes, a planner's three-joint trajectory, the XY path.

    python -m piezo_sim.examples.xyz --config config/paper.yaml --out runs/xyz
    python -m piezo_sim.examples.xyz --config config/paper.yaml --out runs/xyz-rt --realtime
    python -m piezo_sim.examples.xyz --config config/paper.yaml --out runs/xyz-ns --realtime \
        --namespaces

``--realtime``: the stage as it runs on hardware, ONE controller process with one real-time
loop for the joints ``x``, ``y``, ``z`` (``stage_driver`` ``sim`` with ``joints`` x, y, z: the
simulated stage gets an axis each, one read of every channel, every joint's cycle, one write
per tick), one recorder and one bag (``OUT/bag``: the loop's ``~/samples`` of every joint), and
one ``xyz_planner`` (:mod:`piezo_control.examples.planner`) sending one three-joint
JointTrajectory to that controller's ``setpoint``, stamped 0.2 s ahead. The bag is analysed per
joint with the XY path (:func:`piezo_control.analysis.analyze.analyze_joints`: ``OUT/analysis/
<joint>/`` and ``OUT/analysis/xy_path.png``).

Lockstep (the default) and ``--realtime --namespaces`` run one plant, controller (``joint_name``
= the axis) and recorder per axis, in namespaces ``x``, ``y``, ``z``, the planner sending the
same trajectory to the three ``setpoint`` topics; each controller follows its own joint.
Lockstep stays in that form: it is the topic path (each plant steps on its controller's answer
and is that axis's clock), and a controller of several joints runs only the real-time loop
(over topics a controller drives one joint). The planner's stamp 0 starts every axis at its
first sample. The bags are analysed per axis (``OUT/<axis>_analysis``) and ``OUT/xy_path.png``
draws the XY path, desired against actual.

The XY path's numbers are from the end of the path's first dwell (``SETTLE_S`` after its
start) on. ``--cycles N``: the approach, square and retract N times (``bench.realtime``'s
``xyz`` mode runs a minute of it; :func:`record_one_loop` is ``--realtime`` without the
analysis). Exit code 0 when every node exited 0 and the analysis ran.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

from piezo_control.examples.path import JOINTS, LEG_S, SETTLE_S, square_path
from piezo_control.examples.path import NODE_NAME as PLANNER_NAME
from piezo_control.interfaces import names
from piezo_sim.graph.children import Child, stop_all
from piezo_sim.graph.commands import (child_env, loop_params, loop_record_topics, node_command,
                                      quoted_list)

PLANT, CONTROLLER = "piezo_sim.nodes.plant", "piezo_control.nodes.controller"
RECORDER, PLANNER = "piezo_control.nodes.recorder", "piezo_control.examples.planner"
TAIL_S = 0.05          # run on past the path's end (the axes at goal)
START_DELAY_S = 0.2    # real time: the planner stamps its path this far ahead


def _duration(cycles: int = 1) -> float:
    return square_path(cycles)[-1][0] + TAIL_S


def run(config: str, out: str, realtime: bool = False, timeout: float = 600.0,
        figures: bool = True, namespaces: bool = False, cycles: int = 1) -> dict:
    """Run the example; return ``{"codes": {node: exit code}, "metrics": {axis: ...}, "xy":
    the XY path's numbers, "xy_png": path, "loop": the controller's last timing figures (one
    loop) or {}}`` (``figures=False``: the analysis without its per-axis PNGs, the XY path
    still drawn). ``realtime`` without ``namespaces``: one controller and one loop for the
    three joints; else one plant, controller and recorder per axis. ``cycles``: the planner's
    (the approach, square and retract that many times)."""
    if realtime and not namespaces:
        return _run_one_loop(config, out, timeout, figures, cycles)
    from piezo_control.analysis import analyze, xy
    from piezo_sim.core.loop import Config

    cfg = Config.from_yaml(config)
    steps = int(round(_duration(cycles) * cfg.stage.fs)) + 1
    lockstep = not realtime
    env = child_env()
    logs = tempfile.mkdtemp(prefix="piezo_xyz_")
    os.makedirs(out, exist_ok=True)
    children = []
    files = [os.path.abspath(config)]
    for a in JOINTS:
        ns = f"/{a}"
        remaps = [("/clock", f"{ns}/clock")] if lockstep else []
        bag = os.path.join(out, a)
        joint = {"joint_name": f"'{a}'"}       # quoted: YAML reads y as true
        children.append(Child(f"{ns}/recorder", node_command(
            RECORDER, [], ns, lockstep, {"output": bag, "nice_middleware": lockstep}, remaps),
            env, logs))
        children.append(Child(f"{ns}/controller", node_command(
            CONTROLLER, files, ns, lockstep,
            dict(joint, **({"clock_from_position": True} if lockstep else {})),
            remaps), env, logs))
        children.append(Child(f"{ns}/plant", node_command(
            PLANT, files, ns, lockstep,
            dict(joint, **({"lockstep": True, "steps": steps} if lockstep else {})),
            remaps), env, logs))
    children.append(Child("/planner", node_command(
        PLANNER, [], "", False, {"start_delay": 0.0 if lockstep else START_DELAY_S,
                                 "min_subscribers": 2, "cycles": cycles}), env, logs))
    codes = {}                                          # (2 subscribers: controller, recorder)
    try:
        _wait_done(children, lockstep, steps, timeout,
                   recorders=[f"/{a}/{names.RECORDER}" for a in JOINTS],
                   duration=_duration(cycles))
    finally:
        stop_all(children, codes)
    metrics, data = {}, {}
    for a in JOINTS:
        d = analyze.load_bag(os.path.join(out, a), joint=a)
        m = analyze.compute_metrics(d)
        analyze.write_outputs(d, m, os.path.join(out, f"{a}_analysis"), figures=figures)
        data[a], metrics[a] = d, m
    png = os.path.join(out, "xy_path.png")
    path = xy.xy_path(data["x"], data["y"], _xy_start(data["x"], data["y"]))
    xy.xy_figure(path, png)
    return {"codes": codes, "metrics": metrics, "xy": dict(xy.numbers(path), leg_s=LEG_S),
            "xy_png": png, "logs": logs, "loop": {}}


def _xy_start(dx, dy) -> int:
    """The end of the path's first dwell: ``SETTLE_S`` after the later first sample of X and
    Y (lockstep: the path's stamp 0; one loop: its first sample following the path)."""
    return int(max(dx.t_ns[0], dy.t_ns[0])) + int(SETTLE_S * 1e9)


def load_path(bag: str, cycles: int = 1) -> dict:
    """Joint -> ``BagData`` of a one-loop bag of x, y and z, cut at the end of ``cycles`` of
    the path and its tail, as lockstep runs it (the bag goes on while the nodes stop);
    ``RuntimeError`` naming the bag when it lacks a joint or begins after the path."""
    from piezo_control.analysis import analyze
    from piezo_control.analysis.joints import until
    datas = analyze.load_joints(bag)
    if set(datas) != set(JOINTS):
        raise RuntimeError(f"{bag}: expected the joints {list(JOINTS)} in the loop's "
                           f"~/samples, found {sorted(map(str, datas))}")
    late = [n for d in datas.values() for n in d.notes if n.startswith("the bag begins")]
    if late:
        raise RuntimeError(f"{bag}: {late[0]}")
    end = path_end_ns(datas, cycles)
    return {j: until(datas[j], end) for j in JOINTS}


def _run_one_loop(config: str, out: str, timeout: float, figures: bool,
                  cycles: int = 1) -> dict:
    """``--realtime``: one controller process, one loop for x, y, z, one recorder, one bag."""
    from piezo_control.analysis import analyze, xy

    run_ = record_one_loop(config, out, timeout, cycles)
    bag = run_["bag"]
    datas = load_path(bag, cycles)
    res = analyze.analyze_joints(datas, os.path.join(out, "analysis"), xy_pair=("x", "y"),
                                 figures=figures,
                                 xy_start_ns=_xy_start(datas["x"], datas["y"]))
    path = res["xy"]
    return {"codes": run_["codes"], "metrics": res["joints"],
            "xy": dict(xy.numbers(path), leg_s=LEG_S), "xy_png": res["paths"]["xy"],
            "logs": run_["logs"], "loop": dict(run_["loop"], **timing(datas)),
            "host": run_["host"]}


def path_end_ns(datas: dict, cycles: int = 1) -> int:
    """The end of the path and its tail in a one-loop bag's joints (``load_joints``): the
    path's duration after the first sample of the trajectory."""
    return min(int(d.t_ns[0]) for d in datas.values()) + int(round(_duration(cycles) * 1e9))


def record_one_loop(config: str, out: str, timeout: float = 600.0, cycles: int = 1,
                    logs: str | None = None) -> dict:
    """The stage of ``--realtime`` without its analysis: one controller process with the loop
    for x, y, z, one recorder (``OUT/bag``) and the planner sending ``cycles`` of the path
    (the nodes' logs in ``logs``, default a new temporary folder); ``{"bag", "codes", "loop":
    the controller's last /diagnostics values, "host", "logs"}``."""
    env = child_env()
    logs = logs or tempfile.mkdtemp(prefix="piezo_xyz_")
    os.makedirs(logs, exist_ok=True)
    os.makedirs(out, exist_ok=True)
    files = [os.path.abspath(config)]
    bag = os.path.join(out, "bag")
    params = loop_params(joints=JOINTS)[names.CONTROLLER]
    children = [
        Child(f"/{names.RECORDER}", node_command(
            RECORDER, [], "", False, {"output": bag, "topics": loop_record_topics()}), env,
            logs),
        Child(f"/{names.CONTROLLER}", node_command(CONTROLLER, files, "", False, params), env,
              logs)]

    def start_planner():
        children.append(Child("/planner", node_command(
            PLANNER, [], "", False, {"start_delay": START_DELAY_S, "min_subscribers": 2,
                                     "cycles": cycles,
                                     "topics": quoted_list([names.topic("", names.SETPOINT)])}),
            env, logs))                                        # controller, recorder
    codes = {}
    before = host_counters()
    try:
        # the path once the bag holds the loop's samples (the recorder's ~/recorded counts):
        # else discovery under load lets the recorder in after the path has started
        loop = _wait_done(children, False, 0, timeout, recorders=[f"/{names.RECORDER}"],
                          diagnostics=names.CONTROLLER,
                          gate=(f"{names.CONTROLLER}/{names.SAMPLES}", start_planner),
                          duration=_duration(cycles))
    finally:
        host = host_load(before, host_counters())
        stop_all(children, codes)
    return {"bag": bag, "codes": codes, "loop": loop, "host": host, "logs": logs}


def host_counters() -> tuple:
    """``(the cpu line of /proc/stat as numbers, the 1-minute load average)``, or ``((), nan)``
    where there is no /proc."""
    try:
        with open("/proc/stat", encoding="ascii") as fh:
            cpu = tuple(int(v) for v in fh.readline().split()[1:])
        with open("/proc/loadavg", encoding="ascii") as fh:
            load = float(fh.read().split()[0])
    except (OSError, ValueError, IndexError):
        return (), float("nan")
    return cpu, load


def host_load(before: tuple, after: tuple) -> dict:
    """What the host did during the run, from two :func:`host_counters`: the shares of CPU time
    stolen by the hypervisor (``steal``, the 8th field of /proc/stat's cpu line) and idle (the
    4th), and the 1-minute load average at the end: the label of every real-time figure."""
    (c0, _), (c1, load) = before, after
    if len(c0) < 8 or len(c1) < 8:
        return {"steal_share": None, "idle_share": None, "load_1m": load}
    d = [b - a for a, b in zip(c0, c1)]
    total = sum(d[:8]) or 1           # guest time is counted in user already
    return {"steal_share": d[7] / total, "idle_share": d[3] / total, "load_1m": load}


def timing(datas: dict) -> dict:
    """The loop's timing over the analysed samples (one loop: the same ticks for every joint):
    ``ticks``, ``late_ticks`` (more than a period late), ``ticks_within_period`` (their
    complement's share) and ``grid_sampled`` (the share of the period grid with a sample: a
    late tick skips the deadlines it slept through)."""
    import numpy as np
    d = next(iter(datas.values()))
    period = int(np.median(np.diff(d.t_ns)))
    late = 0 if d.late_tick_ns is None else int(len(d.late_tick_ns))
    span = int(d.t_ns[-1] - d.t_ns[0]) // period + 1
    return {"ticks": int(len(d.t_ns)), "late_ticks": late,
            "ticks_within_period": 1.0 - late / len(d.t_ns),
            "grid_sampled": len(np.unique(d.t_ns)) / span}


def _wait_done(children, lockstep: bool, steps: int, timeout: float, recorders=(),
               diagnostics: str = "", gate=None, duration: float | None = None) -> dict:
    """Lockstep: until every plant's latched ``~/done`` and every recorder's (``recorders``:
    their node names) ``~/recorded`` counts hold the ``steps`` positions and commands of its
    axis; real time: the path's duration after the planner has sent it (its ``~/done``), plus
    a margin, and a second for the recorders (their counts cannot be checked against a number
    of samples there). ``gate``: ``(topic, start)``: first wait until the first recorder has
    written messages of ``topic``, then call ``start()`` (which starts the planner).
    ``duration``: the path's (default one cycle's). Returns
    the last ``/diagnostics`` values of the status named ``diagnostics`` ({} without)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Bool, UInt64MultiArray

    from piezo_control.interfaces import messages

    rclpy.init()
    node = rclpy.create_node("xyz_example")
    latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    done, counts, report = set(), {}, {}
    topics = ([f"/{a}/{names.PLANT}/{names.DONE}" for a in JOINTS] if lockstep
              else [f"/{PLANNER_NAME}/{names.DONE}"])
    for t in topics:
        node.create_subscription(Bool, t, lambda m, t=t: m.data and done.add(t), latched)
    for r in recorders:
        node.create_subscription(
            UInt64MultiArray, f"{r}/{names.RECORDED_COUNTS}",
            lambda m, r=r: counts.__setitem__(r, messages.recorded_counts(m)), latched)

    def on_diagnostics(msg):
        for st in msg.status:
            if st.name == diagnostics:
                report.update({kv.key: kv.value for kv in st.values})
    if diagnostics:
        node.create_subscription(DiagnosticArray, names.DIAGNOSTICS, on_diagnostics, 10)

    def recorded() -> bool:
        return all(min(counts.get(r, {}).get(t, 0) for t in (names.POSITION, names.VOLTAGE))
                   >= steps for r in recorders)
    end = time.monotonic() + timeout
    try:
        def spin_until(condition, what):
            while not condition():
                if time.monotonic() > end or any(not c.alive() for c in children):
                    raise RuntimeError(f"the run did not finish ({what}; done: {sorted(done)}, "
                                       f"recorded: {counts}); logs: {children[0].err_path}")
                rclpy.spin_once(node, timeout_sec=0.1)
        if gate is not None:
            spin_until(lambda: counts.get(recorders[0], {}).get(gate[0], 0) > 0,
                       f"waiting for the recorder to write {gate[0]}")
            gate[1]()
        spin_until(lambda: len(done) == len(topics), "waiting for ~/done")
        if lockstep:
            spin_until(recorded, "waiting for the recorders")
        else:
            t_end = time.monotonic() + (duration or _duration()) + 0.5
            spin_until(lambda: time.monotonic() > t_end, "running")
            t_end = time.monotonic() + 1.0      # the recorders' tail
            spin_until(lambda: time.monotonic() > t_end, "running")
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return report


def _number(value):
    """A /diagnostics value (a string) as a number where it is one."""
    try:
        return float(value) if isinstance(value, str) else value
    except ValueError:
        return value


def main(argv=None) -> int:
    """Entry point of ``piezo_xyz``."""
    ap = argparse.ArgumentParser(prog="piezo_xyz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="config/paper.yaml")
    ap.add_argument("--out", default="runs/xyz")
    ap.add_argument("--realtime", action="store_true",
                    help="real time: one controller and one loop for x, y, z (instead of "
                         "lockstep, three axes over topics)")
    ap.add_argument("--namespaces", action="store_true",
                    help="with --realtime: three namespaces x, y, z instead, a plant, "
                         "controller and recorder each")
    ap.add_argument("--cycles", type=int, default=1,
                    help="the approach, square and retract this many times (1..2000)")
    ap.add_argument("--timeout", type=float, default=600.0, help="wall seconds at most")
    args = ap.parse_args(argv)
    if not 1 <= args.cycles <= 2000:
        print(f"piezo_xyz: --cycles {args.cycles}: 1 to 2000", file=sys.stderr)
        return 2
    if args.namespaces and not args.realtime:
        print("piezo_xyz: --namespaces is a form of --realtime (lockstep always runs three "
              "namespaces)", file=sys.stderr)
        return 2
    try:
        res = run(args.config, args.out, args.realtime, args.timeout,
                  namespaces=args.namespaces, cycles=args.cycles)
    except (RuntimeError, OSError) as exc:
        print(f"piezo_xyz: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:          # analyze's AnalysisError: the bag cannot be analysed
        print(f"piezo_xyz: the analysis failed: {exc}", file=sys.stderr)
        return 1
    summary = {"xy": res["xy"], "xy_png": res["xy_png"], "exit_codes": res["codes"],
               "axes": {a: {k: res["metrics"][a].get(k) for k in
                            ("max_abs_error_motion_m", "max_abs_error_steady_m", "samples")
                            if k in res["metrics"][a]} for a in JOINTS}}
    if res["loop"]:
        summary["loop"] = {k: _number(res["loop"].get(k)) for k in (
            "ticks", "late_ticks", "ticks_within_period", "grid_sampled",
            "loop_cpu_per_tick_us", "skipped_deadlines", "samples_lost_to_ros_side")}
        summary["host"] = res["host"]
    print(json.dumps(summary, indent=2, default=str))
    return 0 if all(c == 0 for c in res["codes"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())

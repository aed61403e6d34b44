"""Run the ROS graph -- plant, trajectory publisher, controller as separate processes -- and
print the results table: the pip-world stand-in for ``ros2 launch piezo_control
closed_loop.launch.py`` (launch is not installable here).

    python -m piezo_sim.graph --config config/paper.yaml                 # lockstep, paper scenario
    python -m piezo_sim.graph --config config/paper.yaml --namespace x --namespace y --namespace z
    python -m piezo_sim.graph --config config/paper.yaml --realtime --duration 1.0
    python -m piezo_sim.graph --config config/paper.yaml --realtime --over-topics
    python -m piezo_sim.graph --config config/paper.yaml --json --record runs/paper
    python -m piezo_sim.graph --config config/paper.yaml --composed      # 3 nodes, 1 process

The nodes are started as :mod:`piezo_sim.graph.commands` says: in real time, the controller
runs the loop in a real-time thread with the ``sim`` stage driver, beside the trajectory
publisher (``--over-topics``: plant, controller and trajectory close the loop over the topics
as in lockstep; ``--composed``: those three nodes in one ``piezo_loop`` process per axis); in lockstep a namespaced axis gets its own clock (``-r
/clock:=/NS/clock``), as three plants ticking one ``/clock`` would drive each other's
trajectories. The runner collects every sample of every axis (:mod:`piezo_sim.graph.collector`),
waits for the plant's latched ``~/done`` (lockstep: ``steps`` samples, default the whole
trajectory) or ``--duration`` wall seconds (real time: counted from a ``~/restart`` of the
trajectory once the runner sees the whole loop, the samples kept from the ``~/origin`` it then
publishes), shows a progress bar on stderr (:mod:`piezo_sim.graph.progress`), computes the
metrics (:mod:`piezo_sim.graph.results`) and stops the nodes with SIGINT, checking that each
exits 0. The lockstep speed is the plant's own count (its final ``/diagnostics``). ``--record
DIR`` also starts ``python -m piezo_control.nodes.recorder`` per axis (``DIR`` for one axis,
``DIR/NS`` for several), whose ``~/ready`` each lockstep plant waits for (``lockstep_wait_for``),
and stops the writers only once its ``~/recorded`` counts hold every message.

Exit code: 0 when the run completed and every node exited 0, 1 otherwise, 2 for a bad config.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from typing import Mapping, Sequence

from piezo_control.core.metrics import format_table
from piezo_control.core.params import ParamError
from piezo_control.interfaces import names
from piezo_sim.graph.children import Child, stop_all, tail
from piezo_sim.graph.collector import Collector, unrecorded
from piezo_sim.graph.commands import (COMPOSED_MODULE, LOOP_NODES, NODES, RECORDER_MODULE, Axis,
                                      axis_config, axis_file, bag_dir, child_env, lockstep_params,
                                      loop_params, loop_record_topics, node_command,
                                      overrides_file, params_file)
from piezo_sim.graph.progress import Progress
from piezo_sim.graph.results import GraphError, lockstep_result, loop_result, realtime_result

#: real time: the run's knots start this long after the runner's ~/restart (the trajectory's
#: start_time), above the 16-30 ms the knots took here to reach the controller after it
START_LEAD_S = 0.25
RECORD_SETTLE_S = 30.0   # lockstep --record: how long the recorder may take to hold every message


def run_graph(config: str, axes: Sequence[Axis] = (Axis(),), lockstep: bool = True,
              steps: int | None = None, duration: float | None = None,
              record: str | None = None, timeout: float | None = None, progress: bool = True,
              log_dir: str | None = None, env: Mapping[str, str] | None = None,
              qos_depth: int = 100_000, composed: bool = False, loop: bool = True) -> list:
    """Start the graph for ``axes``, run it to completion, stop it; one
    :class:`~piezo_sim.graph.results.AxisResult` per axis (``exit_codes`` filled). Raises
    :class:`GraphError` when the run cannot complete. ``composed``: each axis's three nodes in
    one process (``piezo_sim.nodes.composed``). ``loop`` (real time): the controller runs the
    loop in a real-time thread with the ``sim`` driver; false: over the topics."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future

    from piezo_control.ros.process import make_executor

    axes = list(axes)
    if len({a.ns for a in axes}) != len(axes):
        raise GraphError("every axis needs its own namespace")
    configs = [axis_config(config, a) for a in axes]   # validates (ParamError) before starting
    loop = loop and not lockstep and not composed
    if any(len(a.joints) > 1 for a in axes) and not loop:
        raise GraphError("several joints need the real-time loop (--realtime, not "
                         "--over-topics or --composed)")
    if lockstep:
        if steps is None:
            steps = (max(int(round(duration * c.stage.fs)) + 1 for c in configs)
                     if duration is not None else max(c.default_steps() for c in configs))
        if steps < 1:
            raise GraphError(f"steps={steps}: must be >= 1")
        if timeout is None:
            timeout = 60.0 + steps * len(axes) / 100.0
    else:
        if duration is None:
            duration = max(c.trajectory.duration for c in configs) + 0.1 + START_LEAD_S
        if timeout is None:
            timeout = 60.0 + duration * 3
    env = child_env(env)
    own_log = log_dir is None
    log_dir = log_dir or tempfile.mkdtemp(prefix="piezo_graph_")
    os.makedirs(log_dir, exist_ok=True)
    ctx = Context()
    domain = env.get("ROS_DOMAIN_ID", "").strip()
    rclpy.init(context=ctx, domain_id=int(domain) if domain else None,
               signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("graph_runner", context=ctx)
    executor = make_executor(context=ctx)
    executor.add_node(node)
    collectors = [Collector(node, a.ns, qos_depth, lockstep, record=bool(record), loop=loop,
                            joints=a.joints) for a in axes]
    diagnostics: dict = {}     # status name -> (level, message, {key: value})

    def on_diagnostics(msg):
        for st in msg.status:
            diagnostics[st.name] = (st.level, st.message, {kv.key: kv.value for kv in st.values})

    node.create_subscription(DiagnosticArray, names.DIAGNOSTICS, on_diagnostics, 100)
    children: list = []
    codes: dict = {}
    never = Future()
    deadline = time.monotonic() + timeout
    bar = None
    state = "failed"
    try:
        for a, c in zip(axes, configs):
            children += _start_axis(a, config, log_dir, env, lockstep, steps, record, len(axes),
                                    composed, loop, c.trajectory.start_time)
        if not lockstep:   # start the trajectory once this runner sees the whole loop
            _restart_when_connected(node, executor, never, collectors, children, deadline)
        if progress:
            bar = (Progress("lockstep" + (f" ({len(axes)} axes)" if len(axes) > 1 else ""),
                            steps * len(axes), "sample") if lockstep
                   else Progress("real time", duration, "s"))

        def finished() -> bool:
            if lockstep:
                return all(c.complete(steps) for c in collectors)
            return all(time.monotonic() - c.restart_wall >= duration for c in collectors)

        while not finished():
            executor.spin_until_future_complete(never, timeout_sec=0.05)
            _check(children)
            if time.monotonic() > deadline:
                raise GraphError(f"timed out after {timeout:g} s; collected "
                                 + "; ".join(f"{c.ns or '/'}: {c.counts()}, done={c.done}"
                                             for c in collectors))
            if bar is not None:
                bar.update(sum(len(c.truth) for c in collectors) if lockstep else
                           round(min(time.monotonic() - c.restart_wall for c in collectors), 2))
        if bar is not None:
            bar.update(bar.total)
        if lockstep:   # the plant's final /diagnostics (its timing) may still be on its way,
            # and a short run can end before a node's first report (one per diagnostics period)
            grace = time.monotonic() + 2.0
            while time.monotonic() < grace and not all(
                    int(_plant_report(diagnostics, a).get("samples", 0)) >= steps
                    and _every_node_reported(diagnostics, a) for a in axes):
                executor.spin_until_future_complete(never, timeout_sec=0.05)
        if lockstep and record:
            # The loop idles now, but a recorder may still be behind or waiting for a reliable
            # repair of what it missed: stopping the writers now would lose that tail for good
            # (seen under load: the last 312 of 5000 samples). Wait until it holds all of it.
            settle = time.monotonic() + RECORD_SETTLE_S
            short = {}
            while time.monotonic() < settle:
                short = {c.ns or "/": m for c in collectors if (m := unrecorded(c, steps))}
                if not short:
                    break
                executor.spin_until_future_complete(never, timeout_sec=0.1)
            if short:
                print(f"[graph] after {RECORD_SETTLE_S:g} s the recorder still lacks "
                      f"messages (topic: recorded / expected): {short}", file=sys.stderr)
        else:
            executor.spin_until_future_complete(never, timeout_sec=0.05)
        state = "done"
    except KeyboardInterrupt:
        state = "interrupted"
        raise
    finally:
        if bar is not None:
            bar.close(state)
        stop_all(children, codes)
        executor.shutdown(timeout_sec=1.0) if hasattr(executor, "shutdown") else None
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        if state != "done" and own_log:
            print(f"[graph] node logs kept in {log_dir}", file=sys.stderr)
    results = []
    for a, c, cfg in zip(axes, collectors, configs):
        # a loop of several joints: a result per joint
        for r in ([lockstep_result(c, a, cfg, steps)] if lockstep else
                  [loop_result(c, a, cfg, j) for j in (a.joints if len(a.joints) > 1
                                                       else (None,))] if loop
                  else [realtime_result(c, a, cfg)]):
            r.exit_codes = {k.rsplit("/", 1)[-1]: v for k, v in codes.items()
                            if k.rsplit("/", 1)[0] == a.ns}
            prefix = a.ns.strip("/") + "/" if a.ns else ""
            r.diagnostics = {name: values for st_name, (_, _, values) in diagnostics.items()
                             for name in [st_name[len(prefix):]]
                             if st_name.startswith(prefix) and "/" not in name}
            plant = r.diagnostics.get(names.PLANT, {})
            if lockstep and "samples_per_second" in plant:
                r.metrics["steps_per_second"] = float(plant["samples_per_second"])
                r.metrics["wall_time_s"] = r.wall_time_s = float(plant["run_wall_s"])
            ctrl = r.diagnostics.get(names.CONTROLLER, {})
            if loop and "loop_cpu_per_tick_us" in ctrl:   # its last report before the stop
                r.metrics["loop_cpu_per_tick_us"] = float(ctrl["loop_cpu_per_tick_us"])
            results.append(r)
    for ch in children:
        if ch.returncode:
            print(f"[graph] {ch.name} exited {ch.returncode}:\n{tail(ch.stderr())}",
                  file=sys.stderr)
    return results


def _start_axis(a: Axis, config: str, log_dir: str, env: dict, lockstep: bool, steps,
                record, n_axes: int, composed: bool, loop: bool = False,
                start_time: float = 0.0) -> list:
    """Start one axis's processes (recorder first); returns their :class:`Child` objects
    (``start_time``: the axis's trajectory's, from its config).

    All at once: discovery may lag by seconds, but in lockstep the plant resends an unanswered
    sample 0 and every writer is transient-local, so neither the loop nor this runner can miss a
    sample (see the plant node and the QoS helpers)."""
    files = [os.path.abspath(config)]
    extra = overrides_file(a, log_dir)
    if extra:
        files.append(extra)
    remaps = [(names.CLOCK, names.topic(a.ns, "clock"))] if (lockstep and a.ns) else []
    started = []
    if record:
        # lockstep writers keep a deep history: the recorder's receive threads may yield
        rec = {"output": bag_dir(record, a.ns, n_axes), "nice_middleware": bool(lockstep)}
        if loop:    # the loop's record of every sample too
            rec["topics"] = loop_record_topics()
        started.append(Child(f"{a.ns}/{names.RECORDER}", node_command(
            RECORDER_MODULE, [], a.ns, lockstep, rec, remaps), env, log_dir))
    # lockstep --record: the plant waits for its recorder's ~/ready, so the bag (and the
    # recorder's sim-time clock, which follows /clock) starts at sample 0
    wait_for = f"{names.RECORDER}/{names.READY}" if record else ""
    # real time: the trajectory waits for this runner's ~/restart (autostart false), so the
    # run starts once everything is connected and its reference never jumps to a restart; its
    # knots are stamped START_LEAD_S ahead, so they reach the controller before their first
    # point (one that arrives after it starts with a ramp from the controller's hold instead)
    start = {names.TRAJECTORY: {"autostart": False,
                                "start_time": round(start_time + START_LEAD_S, 9)}}
    if composed:   # one process: each node's own parameters in a file section
        # (rcl matches a -p node:name:=value rule only in the root namespace)
        own = files + [params_file(lockstep_params(steps, wait_for=wait_for), axis_file(
            a, log_dir, "lockstep")) if lockstep else params_file(start, axis_file(
                a, log_dir, "start"))]
        started.append(Child(f"{a.ns}/{names.COMPOSED}", node_command(
            COMPOSED_MODULE, own, a.ns, lockstep, {}, remaps), env, log_dir))
    elif loop:      # the stage is in the controller's process
        for name, module in LOOP_NODES:
            started.append(Child(f"{a.ns}/{name}", node_command(
                module, files, a.ns, False, dict(loop_params(joints=a.joints)[name],
                                                 **start.get(name, {})), remaps), env,
                log_dir))
    else:
        for name, module in NODES:
            params = (lockstep_params(steps, wait_for=wait_for) if lockstep else start).get(
                name, {})
            started.append(Child(f"{a.ns}/{name}", node_command(
                module, files, a.ns, lockstep, params, remaps), env, log_dir))
    return started


def _check(children: list) -> None:
    """:class:`GraphError` when a node died."""
    for ch in children:
        if not ch.alive():
            raise GraphError(f"{ch.name} exited early with code {ch.proc.returncode}:\n"
                             + tail(ch.stderr()))


def _plant_report(diagnostics: Mapping, axis: Axis) -> dict:
    """The values of the axis's plant's last ``/diagnostics`` status (``{}`` before one)."""
    prefix = axis.ns.strip("/") + "/" if axis.ns else ""
    return diagnostics.get(prefix + names.PLANT, (0, "", {}))[2]


def _every_node_reported(diagnostics: Mapping, axis: Axis) -> bool:
    """Whether each loop node of the axis has sent a ``/diagnostics`` status."""
    prefix = axis.ns.strip("/") + "/" if axis.ns else ""
    return all(prefix + name in diagnostics for name, _ in NODES)


def _restart_when_connected(node, executor, never, collectors, children, deadline) -> None:
    """Real time: the trajectory waits for its ``~/restart`` (``autostart: false``); wait for
    every topic of every axis and, with ``--record``, the recorder's ``~/ready`` (else the bag
    starts whenever discovery lets the recorder in: seconds into the run on a loaded machine),
    then ``~/restart`` each trajectory and keep the samples from the origin it publishes then
    on (``restart_ns``). The run's first start is that restart: its reference starts from the
    controller's hold, as in lockstep, never jumps from a trajectory already under way."""
    from std_srvs.srv import Trigger

    def spin_until(predicate, what: str) -> None:
        while not predicate():
            executor.spin_until_future_complete(never, timeout_sec=0.02)
            _check(children)
            if time.monotonic() > deadline:
                raise GraphError(f"timed out waiting for {what}")

    for c in collectors:
        spin_until(lambda: c.matched(names.GROUND_TRUTH, names.POSITION, names.SETPOINT,
                                     names.VOLTAGE) and c.voltage,
                   "the real-time loop to connect")
        spin_until(lambda: c.recorder_ready, "the recorder's ~/ready")
        client = node.create_client(
            Trigger, names.node_topic(c.ns, names.TRAJECTORY, names.RESTART))
        spin_until(client.service_is_ready, "the trajectory's ~/restart")
        before = c.origins
        future = client.call_async(Trigger.Request())
        spin_until(future.done, "the answer of ~/restart")
        spin_until(lambda: c.origins > before, "the trajectory's new ~/origin")
        c.restart_ns = c.origin_ns
        c.restart_wall = time.monotonic()
        node.destroy_client(client)


def _analyse(record: str, results) -> int:
    """Analyse each recorded bag (``piezo_control.analysis.analyze``) into ``.../analysis``: the
    metrics the user's files hold, figures and metrics.json. Returns the worst exit code."""
    from piezo_control.analysis import analyze

    worst = 0
    axes = list(dict.fromkeys(r.namespace for r in results))   # a bag per axis, of every joint
    for ns in axes:
        bag = bag_dir(record, ns if ns != "/" else "", len(axes))
        out = os.path.join(os.path.dirname(bag), "analysis")
        print(f"\nanalysis of the recorded bag {bag}:", flush=True)
        code = analyze.main([bag, "--out", out])
        worst = max(worst, code)
    print(f"\noutput folder: {os.path.abspath(record)} (bag/: rosbag2 MCAP; analysis/: "
          f"metrics.json and the paper's Figs. 3-6 as PNG)")
    return worst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m piezo_sim.graph", description=__doc__.split(
        "\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="config/paper.yaml", help="ROS parameter file")
    ap.add_argument("--namespace", action="append", default=None,
                    help="run one axis in this namespace (repeat for several axes)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                      help="deterministic, as fast as the graph allows (default)")
    mode.add_argument("--realtime", dest="lockstep", action="store_false",
                      help="real time: the controller runs read -> update -> write in a "
                           "real-time thread with the simulated stage in its process")
    ap.add_argument("--over-topics", action="store_true",
                    help="real time over the topics instead: plant, controller and trajectory "
                         "as three processes, the plant on a wall-clock timer")
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated (lockstep) or wall (real time) seconds; default: the "
                         "trajectory")
    ap.add_argument("--steps", type=int, default=None, help="lockstep: number of samples")
    ap.add_argument("--json", action="store_true", help="print the metrics as JSON")
    ap.add_argument("--record", metavar="DIR", default=None,
                    help="also record each axis with piezo_control.nodes.recorder into DIR/bag "
                         "(DIR/<ns>/bag with several axes) and analyse it into DIR/analysis")
    ap.add_argument("--timeout", type=float, default=None, help="give up after this many s")
    ap.add_argument("--joints", default=None, metavar="J1,J2,...",
                    help="real-time loop: one controller and one loop for these joints (e.g. "
                         "x,y,z: the sim stage gets an axis each, the trajectory the same "
                         "points on each), one bag, analysed per joint")
    ap.add_argument("--composed", action="store_true",
                    help="run each axis's three nodes in one process (piezo_loop, "
                         "piezo_sim.nodes.composed) instead of one process each")
    args = ap.parse_args(argv)
    joints = tuple(j.strip() for j in args.joints.split(",")) if args.joints else ()
    if args.joints is not None and (len(joints) < 2 or len(set(joints)) != len(joints)
                                    or not all(joints)):
        print(f"graph: --joints {args.joints}: two or more distinct names, comma-separated "
              "(one joint: the params file's joint_name)", file=sys.stderr)
        return 2
    if joints and (args.lockstep or args.over_topics or args.composed):
        print("graph: --joints: several joints need the real-time loop (--realtime, not "
              "--over-topics or --composed)", file=sys.stderr)
        return 2
    axes = [Axis(ns, joints=joints) for ns in (args.namespace or [""])]
    if args.record and os.path.exists(args.record):
        print(f"graph: --record {args.record}: already exists; choose a new folder "
              f"(a recording is never overwritten)", file=sys.stderr)
        return 2
    try:
        results = run_graph(args.config, axes, lockstep=args.lockstep, steps=args.steps,
                            duration=args.duration, record=args.record, timeout=args.timeout,
                            progress=not args.json or sys.stderr.isatty(),
                            composed=args.composed, loop=not args.over_topics)
    except (ParamError, OSError) as exc:
        print(f"graph: invalid config: {exc}", file=sys.stderr)
        return 2
    except GraphError as exc:
        print(f"graph: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("graph: interrupted", file=sys.stderr)
        return 1
    codes_ok = all(v == 0 for r in results for v in r.exit_codes.values())
    if args.json:
        print(json.dumps({r.label: {"metrics": r.metrics, "counts": r.counts,
                                    "exit_codes": r.exit_codes} for r in results},
                         indent=2, default=float))
    else:
        for r in results:
            mode_s = ("lockstep" if args.lockstep else "real time over topics"
                      if args.over_topics or args.composed else "real-time loop")
            print(f"axis {r.label} ({mode_s}, {r.metrics['samples']} samples"
                  + (f", {r.metrics['steps_per_second']:.0f} steps/s" if args.lockstep else "")
                  + (", ~/ground_truth thinned: error of the measured position"
                     if r.metrics.get("x_source") == "measured" else "") + ")")
            print(format_table(r.metrics))
            print(f"node exit codes: {r.exit_codes}")
    if args.record and not args.json:
        if _analyse(args.record, results) != 0:
            return 1
    return 0 if codes_ok else 1


if __name__ == "__main__":
    sys.exit(main())

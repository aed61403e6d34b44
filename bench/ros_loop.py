"""The ROS loop's timing: real time at 2.5 kHz, lockstep throughput, and the middleware's limit.

Every ROS process here runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a
``ROS_DOMAIN_ID`` of the bench's own (121-140), each measurement in its own domain.

* **Ping-pong** (the middleware's limit on this machine): two processes, ``pingpong-drive``
  publishes a ``sensor_msgs/JointState`` on ``ping`` (the loop's ``position`` type) and waits;
  ``pingpong-echo`` answers each with a ``std_msgs/Float64`` on ``pong`` (the loop's ``voltage``
  type); one message in flight, the same QoS as the loop (reliable, KEEP_LAST 1). Round trips per
  second = the fastest a lockstep plant <-> controller exchange can go.
* **Real time**: the three node executables (``python -m piezo_sim.nodes.plant``,
  ``python -m piezo_control.nodes.trajectory``, ``python -m piezo_control.nodes.controller``) with
  ``config/paper.yaml`` at 2.5 kHz, plus a ``monitor`` process that records the arrival (wall
  clock) of every controller ``~/state`` message (stamped with its sample's stamp, published
  right after the command) and the nodes' ``/diagnostics``. Achieved rate and late ticks come
  from the plant's own counters; latency = arrival of the controller's output minus the sample's
  stamp (in real time the plant stamps with the system clock, the monitor's clock); a sample
  *missed* its deadline unless an output for it arrived within one period of its stamp (see
  :func:`analyse_realtime`). CPU per node from ``/proc/<pid>/stat`` (utime + stime over the
  window, polled every 0.1 s).
* **Lockstep**: the same graph with ``lockstep: true`` / ``use_sim_time: true``; steps per second
  from the plant's sample counter in its diagnostics (the monitor subscribes to nothing of the
  loop, so it cannot slow it down), until the plant's latched ``~/done``.

If the node executables are not there (yet), the graph parts are skipped with the reason.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time

from bench.common import REPO
from piezo_control.core.timebase import set_stamp, stamp_ns
from piezo_control.interfaces import messages, names
from piezo_sim.graph.commands import (COMPOSED_MODULE, NODES, RECORDER_MODULE, lockstep_params,
                                      node_command, params_file as params_file_of)

PY = sys.executable
# the bench's short names for the graph's nodes (piezo_sim.graph.commands.NODES: name, module)
NODE_NAMES = {"plant": names.PLANT, "trajectory": names.TRAJECTORY,
              "controller": names.CONTROLLER}
NODE_MODULES = dict({short: dict(NODES)[name] for short, name in NODE_NAMES.items()},
                    recorder=RECORDER_MODULE)
DOMAIN_BASE = 121      # this bench's ROS_DOMAIN_IDs: base + 0..3 (121-124; the test uses 131-134)
DOMAINS = {"pingpong_single": 0, "pingpong_events": 1, "realtime": 2, "lockstep": 3}
# rclpy's SingleThreadedExecutor and its EventsExecutor (the nodes' default, see
# piezo_control.ros.process.make_executor): the graph is compared with the same executor.
PINGPONG_EXECUTORS = ("single", "events")
CLK_TCK = os.sysconf("SC_CLK_TCK")


def ros_env(domain: int) -> dict:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain)
    env.pop("ROS_STATIC_PEERS", None)
    env["PYTHONPATH"] = REPO + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def nodes_available() -> tuple:
    """(True, "") when the three node modules exist, else (False, what is missing)."""
    files = [os.path.join(*module.split(".")) + ".py" for module in NODE_MODULES.values()]
    missing = [f for f in files if not os.path.exists(os.path.join(REPO, f))]
    return (not missing, ", ".join(missing))


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of a process from /proc/<pid>/stat (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK   # fields 14, 15 of stat(5)
    except (OSError, IndexError, ValueError):
        return None


def _stop(procs, timeout=5.0) -> dict:
    """SIGINT every process we started, then SIGKILL stragglers; return exit codes."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    codes = {}
    t_end = time.monotonic() + timeout
    for name, p in procs.items():
        try:
            codes[name] = p.wait(max(0.1, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            codes[name] = p.wait()
    return codes


def _pctl(values, q):
    import numpy as np
    return float(np.percentile(values, q)) if len(values) else float("nan")


# =============================================================================================
# ping-pong
# =============================================================================================

def _qos():
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE)


def _executor(kind: str):
    """rclpy's SingleThreadedExecutor ("single") or the EventsExecutor ("events")."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor()


def pingpong_echo(executor: str = "single") -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.task import Future
    from std_msgs.msg import Float64
    from sensor_msgs.msg import JointState
    rclpy.init()
    node = rclpy.create_node("bench_pong")
    pub = node.create_publisher(Float64, "pong", _qos())
    out = Float64()

    def on_ping(msg):
        out.data = msg.position[0] if msg.position else 0.0
        pub.publish(out)

    node.create_subscription(JointState, "ping", on_ping, _qos())
    ex = _executor(executor)
    ex.add_node(node)
    never = Future()
    try:
        # spun in slices, as the nodes do (piezo_control.ros.process.spin): signals between
        while rclpy.ok():
            ex.spin_until_future_complete(never, timeout_sec=0.2)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


class _PingDriver:
    """The driving side of a ping-pong: one ``ping`` in flight, the next sent on each ``pong``;
    ``warmup`` round trips first, then ``n`` timed ones (``done`` completes)."""

    def __init__(self, pub, n: int, warmup: int):
        from rclpy.task import Future
        from sensor_msgs.msg import JointState
        self.pub, self.n, self.warmup = pub, n, warmup
        self.msg = JointState(name=["piezo"], position=[0.0])
        self.k, self.t0, self.t_end = 0, None, None
        self.done = Future()

    def send(self):
        set_stamp(self.msg.header.stamp, time.time_ns())
        self.msg.position[0] = float(self.k)
        self.pub.publish(self.msg)

    def on_pong(self, _msg):
        self.k += 1
        if self.k == self.warmup:
            self.t0 = time.perf_counter()
        if self.k >= self.n + self.warmup:
            if self.t_end is None:
                self.t_end = time.perf_counter()
                self.done.set_result(True)
            return
        self.send()

    def result(self, **extra) -> dict:
        res = dict({"round_trips": self.n, "ok": self.t_end is not None}, **extra)
        if res["ok"]:
            dt = self.t_end - self.t0
            res.update({"seconds": dt, "round_trips_per_s": self.n / dt,
                        "us_per_round_trip": 1e6 * dt / self.n})
        return res


def pingpong_drive(n: int, out_path: str, executor: str = "single", warmup: int = 200,
                   timeout: float = 30.0) -> int:
    import rclpy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    rclpy.init()
    node = rclpy.create_node("bench_ping")
    driver = _PingDriver(node.create_publisher(JointState, "ping", _qos()), n, warmup)
    node.create_subscription(Float64, "pong", driver.on_pong, _qos())
    ex = _executor(executor)
    ex.add_node(node)
    # wait until the echo is matched both ways, then start
    t_start = time.monotonic()
    while driver.pub.get_subscription_count() < 1 or node.count_publishers("pong") < 1:
        time.sleep(0.05)
        if time.monotonic() - t_start > timeout:
            break
    time.sleep(0.5)
    driver.send()
    ex.spin_until_future_complete(driver.done, timeout_sec=timeout)
    res = driver.result(executor=executor)
    with open(out_path, "w", encoding="utf-8") as fh:
        json.dump(res, fh)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0 if res["ok"] else 1


def pingpong_inprocess(n: int, out_path: str, warmup: int = 200, timeout: float = 60.0) -> int:
    """The same ping-pong between two nodes of one process on one EventsExecutor (as
    ``piezo_sim.nodes.composed`` runs the loop): the reference for the composed lockstep graph."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    rclpy.init()
    ping, pong = rclpy.create_node("bench_ping"), rclpy.create_node("bench_pong")
    driver = _PingDriver(ping.create_publisher(JointState, "ping", _qos()), n, warmup)
    pub_pong = pong.create_publisher(Float64, "pong", _qos())
    out = Float64()

    def on_ping(m):
        out.data = m.position[0]
        pub_pong.publish(out)

    pong.create_subscription(JointState, "ping", on_ping, _qos())
    ping.create_subscription(Float64, "pong", driver.on_pong, _qos())
    ex = EventsExecutor()
    ex.add_node(ping)
    ex.add_node(pong)
    t_start = time.monotonic()
    while (driver.pub.get_subscription_count() < 1 or pub_pong.get_subscription_count() < 1) \
            and time.monotonic() - t_start < timeout:
        ex.spin_once(timeout_sec=0.05)
    driver.send()
    ex.spin_until_future_complete(driver.done, timeout_sec=timeout)
    res = driver.result(executor="events", in_process=True)
    with open(out_path, "w", encoding="utf-8") as fh:
        json.dump(res, fh)
    sys.stdout.flush()
    os._exit(0 if res["ok"] else 1)   # the EventsExecutor's teardown


def pingpong_one_process(n: int, tmp: str, domain: int) -> dict:
    """:func:`pingpong_inprocess` in a process of its own; its result."""
    out = os.path.join(tmp, "pingpong_inprocess.json")
    r = subprocess.run([PY, "-m", "bench.ros_loop", "pingpong-inprocess", "--n", str(n),
                        "--out", out], cwd=REPO, env=ros_env(domain), capture_output=True,
                       text=True, timeout=180)
    if r.returncode != 0 or not os.path.exists(out):
        return {"ok": False, "reason": f"in-process ping-pong failed (rc {r.returncode}): "
                f"{r.stderr[-400:]}"}
    with open(out, encoding="utf-8") as fh:
        return dict(json.load(fh), domain=domain)


def pingpong(n: int, tmp: str, executor: str = "single", domain: int = DOMAIN_BASE) -> dict:
    """Round trips per second between two processes (see the module docstring)."""
    env = ros_env(domain)
    out = os.path.join(tmp, f"pingpong_{executor}.json")
    echo = subprocess.Popen([PY, "-m", "bench.ros_loop", "pingpong-echo", "--executor",
                             executor], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.perf_counter()
    c0 = cpu_seconds(echo.pid)
    try:
        drive = subprocess.run([PY, "-m", "bench.ros_loop", "pingpong-drive", "--n", str(n),
                                "--out", out, "--executor", executor], cwd=REPO, env=env,
                               capture_output=True, text=True, timeout=120)
        c1 = cpu_seconds(echo.pid)
    finally:
        codes = _stop({"echo": echo})
    wall = time.perf_counter() - t0
    if drive.returncode != 0 or not os.path.exists(out):
        return {"ok": False, "executor": executor, "reason": f"ping-pong failed (rc "
                f"{drive.returncode}): {drive.stderr[-400:]}"}
    with open(out, encoding="utf-8") as fh:
        res = json.load(fh)
    res["echo_exit_code"] = codes["echo"]
    res["domain"] = domain
    if c0 is not None and c1 is not None:
        res["echo_cpu_share"] = (c1 - c0) / wall
    return res


def null_subscribers(topics: str) -> int:
    """Subscriptions to ``topics`` (the recorder's defaults and ``/clock``) that are matched and
    never taken: no executor, KEEP_LAST 1, raw. What the loop pays for delivering its messages
    to one more process, whatever that process then does with them (the floor of any
    recorder's cost)."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    rclpy.init()
    node = rclpy.create_node("bench_null_subscribers")
    qos = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    types = _null_types()
    subs = [node.create_subscription(types[t], t, lambda _m: None, qos, raw=True)
            for t in topics.split(",")]
    try:
        while rclpy.ok():
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        del subs
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _null_types() -> dict:
    """Topic -> message class: the recorder's default topics (at the root) and ``/clock``."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    from trajectory_msgs.msg import JointTrajectory
    from piezo_control.nodes.recorder import DEFAULT_TOPICS
    by_last = {names.POSITION: JointState, names.SETPOINT: JointTrajectory,
               names.VOLTAGE: Float64, names.STATE: JointState, names.GROUND_TRUTH: JointState,
               names.DIAGNOSTICS.lstrip("/"): DiagnosticArray}
    out = {"/" + t.lstrip("/"): by_last[t.rsplit("/", 1)[-1]] for t in DEFAULT_TOPICS}
    out[names.CLOCK] = Clock
    return out


# =============================================================================================
# the graph: monitor process + the three nodes
# =============================================================================================

def monitor(duration: float, out_path: str, max_samples: int = 0, idle_timeout: float = 10.0,
            executor: str = "events", topics: str = "state,diagnostics",
            wait_recorded: int = 0) -> int:
    """Record arrival times of ``position`` and ``robust_adaptive_controller/state``, and the
    last ``/diagnostics`` status of every node. Reader queues are deep (KEEP_LAST 1000) so the
    monitor does not drop what it falls behind on; it never publishes. ``wait_recorded``: at
    the end, wait (at most 30 s) until the recorder reports that many positions, so that the
    writers are not stopped before it holds them (as ``piezo_sim.graph --record`` waits)."""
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
    node.create_subscription(DiagnosticArray, names.DIAGNOSTICS, on_diag, 100)
    from rclpy.qos import DurabilityPolicy
    latched = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    if "done" in wanted:
        from std_msgs.msg import Bool
        node.create_subscription(Bool, f"{names.PLANT}/{names.DONE}",
                                 lambda m: done.append(time.time_ns()) if m.data else None,
                                 latched)
    counts = []   # the recorder's ~/recorded messages
    if wait_recorded:
        from std_msgs.msg import UInt64MultiArray
        node.create_subscription(UInt64MultiArray, f"{names.RECORDER}/{names.RECORDED_COUNTS}",
                                 counts.append, latched)
    ex = _executor(executor)
    ex.add_node(node)
    never = Future()
    t_start = time.monotonic()
    first = None
    last_n, last_change = 0, time.monotonic()
    def progress():
        n = len(pos_arrival) + len(st_arrival)
        for h in diags.values():
            n += len(h)
        return n

    while rclpy.ok():
        ex.spin_until_future_complete(never, timeout_sec=0.1)
        now = time.monotonic()
        if (pos_arrival or st_arrival) and first is None:
            first = now
        n = progress()
        if n != last_n:
            last_n, last_change = n, now
        if first is not None and duration > 0 and now - first >= duration:
            break
        if max_samples and len(st_arrival) >= max_samples:
            break
        if done:
            break
        if now - last_change > idle_timeout:
            break
        if now - t_start > 600.0:
            break
    # a last look at /diagnostics (the nodes publish about once a second)
    t_end = time.monotonic() + 1.2
    while time.monotonic() < t_end:
        ex.spin_until_future_complete(never, timeout_sec=0.1)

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
    if lock:   # reports 4x a second: a short (--quick) run that goes fast still has two to time
        extra["plant"]["diagnostics_period"] = 0.25
    extra["recorder"] = {"output": record, "nice_middleware": True}   # as piezo_sim.graph.runner
    logs = {}
    procs = {}
    mon_cmd = [PY, "-m", "bench.ros_loop", "monitor", "--out", rec,
               "--duration", str(0 if lock else duration),
               "--topics", "diagnostics,done" if lock else "state,diagnostics",
               "--wait-recorded", str(steps if (lock and record) else 0)]
    procs["monitor"] = subprocess.Popen(mon_cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL)
    if null_subs:
        procs["null_subscribers"] = subprocess.Popen(
            [PY, "-m", "bench.ros_loop", "null-subscribers", "--topics",
             ",".join(_null_types())], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
    time.sleep(1.0)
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
    for name, cmd in cmds.items():
        logs[name] = open(os.path.join(tmp, f"{mode}_{name}.log"), "w", encoding="utf-8")
        procs[name] = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=logs[name],
                                       stderr=subprocess.STDOUT)
        if name not in ("plant", "composed"):   # the loop starts sampling at once
            time.sleep(1.5)
    t0 = time.perf_counter()
    timeout = (duration + 60.0) if not lock else max(60.0, steps / 200.0)
    cpu_trace = []          # (wall ns, {node: cpu s}) every 0.1 s, for the measurement window
    while procs["monitor"].poll() is None and time.perf_counter() - t0 < timeout:
        cpu_trace.append((time.time_ns(), {n: cpu_seconds(procs[n].pid) for n in nodes}))
        time.sleep(0.1)
    cpu_trace.append((time.time_ns(), {n: cpu_seconds(procs[n].pid) for n in nodes}))
    wall = time.perf_counter() - t0
    alive = {n: p.poll() is None for n, p in procs.items()}
    codes = _stop(procs)
    for fh in logs.values():
        fh.close()
    res = {"mode": mode, "domain": domain, "wall_s": wall, "exit_codes": codes,
           "alive_at_end": alive, "cpu_trace": cpu_trace}
    if not os.path.exists(rec):
        res["ok"] = False
        res["reason"] = "monitor wrote nothing"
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


def _diag_rate(history: list, key_samples: str = "samples") -> float:
    """Samples per second between the first and the last diagnostics report of a node."""
    pts = [(h["arrival"], float(h["values"][key_samples])) for h in history
           if key_samples in h["values"]]
    if len(pts) < 2 or pts[-1][0] == pts[0][0]:
        return float("nan")
    return (pts[-1][1] - pts[0][1]) / ((pts[-1][0] - pts[0][0]) * 1e-9)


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


def pingpong_beside(tmp: str, domain: int, n: int = 5000) -> float | None:
    """EventsExecutor ping-pong round trips/s, measured next to a lockstep run (the
    middleware's limit at that moment: the load of this machine changes within minutes)."""
    pp = pingpong(n, tmp, executor="events", domain=domain)
    return pp["round_trips_per_s"] if pp.get("ok") else None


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
               recorded_positions=[_bag_count(b, names.topic("", names.POSITION)) for b in bags],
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
                      log=None) -> dict:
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
        two = pingpong_beside(tmp, pp_domain)
        one = pingpong_one_process(5000, tmp, pp_domain)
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


def _bag_count(bag: str, topic: str) -> int | None:
    try:
        from rosbags.rosbag2 import Reader
        with Reader(bag) as r:
            return sum(c.msgcount for c in r.connections if c.topic == topic)
    except Exception:  # noqa: BLE001 - reported as missing, the bench goes on
        return None


def bench(tmp: str, quick: bool, log=None, domain_base: int = DOMAIN_BASE) -> dict:
    """Everything of the module docstring; graph parts skipped when the nodes are missing."""
    log = log or (lambda s: None)
    dom = {k: domain_base + v for k, v in DOMAINS.items()}
    out = {}
    n_pp = 2000 if quick else 20000
    for ex in PINGPONG_EXECUTORS:
        log(f"[ros] ping-pong ({ex} executor), {n_pp} round trips")
        out[f"pingpong_{ex}"] = pingpong(n_pp, tmp, executor=ex, domain=dom[f"pingpong_{ex}"])
    ok, missing = nodes_available()
    if not ok:
        reason = f"SKIPPED: node executables not available ({missing})"
        out["realtime"] = {"ok": False, "skipped": True, "reason": reason}
        out["lockstep"] = {"ok": False, "skipped": True, "reason": reason}
        log(f"[ros] {reason}")
        return out
    dur = 4.0 if quick else 20.0
    log(f"[ros] real time at 2.5 kHz for {dur:g} s")
    rt = run_graph(tmp, dom["realtime"], "realtime", duration=dur)
    out["realtime"] = dict(analyse_realtime(rt), exit_codes=rt["exit_codes"]) if rt["ok"] \
        else {k: v for k, v in rt.items() if k not in ("record", "cpu_trace")}
    log(f"[ros] real time at 2.5 kHz for {dur:g} s, the three nodes in one process")
    rc = run_graph(tmp, dom["realtime"], "realtime", duration=dur, composed=True)
    out["realtime_composed"] = dict(analyse_realtime(rc), exit_codes=rc["exit_codes"]) \
        if rc["ok"] else {k: v for k, v in rc.items() if k not in ("record", "cpu_trace")}
    steps = 5000 if quick else 30000
    log(f"[ros] lockstep, {steps} steps")
    ls = run_graph(tmp, dom["lockstep"], "lockstep", steps=steps)
    out["lockstep"] = dict(analyse_lockstep(ls, steps), exit_codes=ls["exit_codes"]) if ls["ok"] \
        else {k: v for k, v in ls.items() if k not in ("record", "cpu_trace")}
    lso = out["lockstep"]
    n_near = 2000 if quick else 5000

    def beside():
        log(f"[ros] ping-pong (events executor) beside it, {n_near} round trips")
        return pingpong_beside(tmp, dom["pingpong_events"], n_near)
    near = [(lso["steps_per_s"], beside())] if lso.get("ok") else []
    out["recording"] = recording_cost(tmp, dom["lockstep"], steps, lso,
                                      pairs=1 if quick else 3, log=log, beside=beside)
    out["sent_ahead"] = sent_ahead_gain(tmp, dom["lockstep"], steps, lso,
                                        pairs=1 if quick else 3, log=log, beside=beside)
    # at least 20000 steps: a quick run at 5000 steps/s must still span two plant reports
    out["composed"] = composed_lockstep(tmp, dom["lockstep"], dom["pingpong_events"],
                                        max(steps, 20000), pairs=1 if quick else 3, log=log)
    if out["composed"].get("ok") and lso.get("ok"):
        out["composed"]["ratio_to_three_processes"] = (out["composed"]["median_steps_per_s"]
                                                       / lso["steps_per_s"])
    for ex in PINGPONG_EXECUTORS:
        pp = out[f"pingpong_{ex}"]
        if lso.get("ok") and pp.get("ok"):
            lso[f"ratio_to_pingpong_{ex}"] = lso["steps_per_s"] / pp["round_trips_per_s"]
    if lso.get("ok"):
        lso["beside"] = pingpong_pairs(
            near + [x for k in ("recording", "sent_ahead") for x in out[k].get("beside", [])])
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
    z = sub.add_parser("null-subscribers")
    z.add_argument("--topics", required=True)
    q = sub.add_parser("pingpong-inprocess")
    q.add_argument("--n", type=int, default=10000)
    q.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if args.cmd == "pingpong-inprocess":
        return pingpong_inprocess(args.n, args.out)
    if args.cmd == "null-subscribers":
        return null_subscribers(args.topics)
    if args.cmd == "pingpong-echo":
        return pingpong_echo(args.executor)
    if args.cmd == "pingpong-drive":
        return pingpong_drive(args.n, args.out, args.executor)
    return monitor(args.duration, args.out, args.max_samples, topics=args.topics,
                   wait_recorded=args.wait_recorded)


if __name__ == "__main__":
    sys.exit(main())

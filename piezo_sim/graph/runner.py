"""Run the ROS graph -- plant, trajectory publisher, controller as separate processes -- and
print the results table: the pip-world stand-in for ``ros2 launch piezo_control
closed_loop.launch.py`` (launch is not installable here).

    python -m piezo_sim.graph --config config/paper.yaml                 # lockstep, paper scenario
    python -m piezo_sim.graph --config config/paper.yaml --namespace x --namespace y --namespace z
    python -m piezo_sim.graph --config config/paper.yaml --realtime --duration 1.0
    python -m piezo_sim.graph --config config/paper.yaml --json --record runs/paper
    python -m piezo_sim.graph --config config/paper.yaml --composed      # 3 nodes, 1 process

Each node is started as ``sys.executable -m <module> --ros-args --params-file CONFIG -r
__ns:=NS -p use_sim_time:=...`` and, in lockstep, the parameters of :func:`lockstep_params`
(plant ``lockstep:=true steps:=N``, trajectory ``lead_samples:=16 points_per_message:=8``,
controller ``clock_from_position:=true``), with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the environment says otherwise.
``--composed`` starts one ``python -m piezo_sim.nodes.composed`` process per axis instead, holding
the three nodes, with the same files and the lockstep parameters in a generated params file
(a section per node). In lockstep a
namespaced axis gets its own clock (``-r /clock:=/NS/clock``): ``/clock`` is one global topic, and
three plants ticking it would drive each other's trajectories.

The runner subscribes itself to ``~/ground_truth``, ``position``, ``setpoint``, ``voltage`` and
the controller's ``~/state`` of every axis (reliable, deep history, transient-local in lockstep:
nothing may be lost however late discovery matches it), waits for the plant's latched ``~/done``
(lockstep: ``steps`` samples, default the whole trajectory) or ``--duration`` wall seconds (real
time: counted from a ``~/restart`` of the trajectory once the runner sees the whole loop),
shows progress on stderr, computes :func:`piezo_control.core.metrics.tracking_metrics` and stops the
nodes with SIGINT, checking that each exits 0. Samples are keyed by stamp; ``v_in`` comes from
``~/state`` (stamped), and the ``voltage`` topic is checked against it, the repeated answers to
a resent sample 0 aside (see ``plant_node``). The lockstep speed is the plant's own count (its
final ``/diagnostics``). ``--record DIR`` also starts ``python -m piezo_control.nodes.recorder`` per axis
(``DIR`` for one axis, ``DIR/NS`` for several).

Exit code: 0 when the run completed and every node exited 0, 1 otherwise, 2 for a bad config.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import yaml

import piezo_sim
from piezo_control.core.metrics import format_table, tracking_metrics
from piezo_control.core.params import ParamError
from piezo_control.core.schemas import CONTROLLER, TRAJECTORY
from piezo_control.interfaces.messages import BadInput, parse_position, parse_setpoints
from piezo_control.core.timebase import lead_points_out, seconds, stamp_ns
from piezo_sim.core.loop import Config
from piezo_sim.core.schema import PLANT

NODES = (
    ("piezo_plant", "piezo_sim.nodes.plant"),
    ("robust_adaptive_controller", "piezo_control.nodes.controller"),
    ("trajectory_publisher", "piezo_control.nodes.trajectory"),
)
RECORDER_MODULE = "piezo_control.nodes.recorder"
COMPOSED_MODULE, COMPOSED_NAME = "piezo_sim.nodes.composed", "piezo_loop"   # --composed: NODES in one
SCHEMAS = {"piezo_plant": PLANT, "trajectory_publisher": TRAJECTORY,
           "robust_adaptive_controller": CONTROLLER}
RECORD_SETTLE_S = 30.0   # lockstep --record: how long the recorder may take to hold every message
STOP_TIMEOUT_S = 10.0   # generous: a node exits in ~0.2 s, but a loaded machine can starve it


class GraphError(RuntimeError):
    """The graph run failed (a node died, timed out, lost messages, ...)."""


@dataclass
class Axis:
    """One stage: its namespace and per-node parameter overrides over the config file."""

    namespace: str = ""
    overrides: dict = field(default_factory=dict)   # node name -> {parameter: value}

    @property
    def ns(self) -> str:
        """``/x`` style namespace, ``""`` for the root."""
        n = self.namespace.strip("/")
        return "/" + n if n else ""


@dataclass
class AxisResult:
    """What the runner collected for one axis, sample by sample, and its metrics."""

    namespace: str
    t_ns: np.ndarray
    t: np.ndarray
    x_true: np.ndarray
    x_dot_true: np.ndarray
    x_measured: np.ndarray
    x_d: np.ndarray
    x_d_dot: np.ndarray
    x_d_ddot: np.ndarray
    v_in: np.ndarray
    metrics: dict
    counts: dict
    exit_codes: dict = field(default_factory=dict)
    wall_time_s: float = math.nan
    diagnostics: dict = field(default_factory=dict)   # node -> last /diagnostics values


def axis_config(config_path: str, axis: Axis = Axis()) -> Config:
    """The in-process ``Config`` equal to what the axis' nodes run with."""
    with open(config_path, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh) or {}
    values = {}
    for node, schema in SCHEMAS.items():
        v = schema.section_of(doc)
        v.update(axis.overrides.get(node, {}))
        values[node] = v
    return Config.from_values(values["piezo_plant"], values["robust_adaptive_controller"],
                              values["trajectory_publisher"])


def params_file(params: Mapping[str, Mapping], path: str) -> str:
    """A ROS params file giving each node (in any namespace) its own parameters (a process
    holding several nodes: ``-p`` would reach all of them)."""
    doc = {f"/**/{node}": {"ros__parameters": {k: list(v) if isinstance(v, tuple) else v
                                               for k, v in values.items()}}
           for node, values in params.items() if values}
    with open(path, "w", encoding="utf-8") as fh:
        yaml.safe_dump(doc, fh)
    return path


def _axis_file(axis: Axis, directory: str, what: str) -> str:
    return os.path.join(directory, f"{what}{axis.ns.replace('/', '_') or '_root'}.yaml")


def _overrides_file(axis: Axis, directory: str) -> str | None:
    if not axis.overrides:
        return None
    return params_file(axis.overrides, _axis_file(axis, directory, "overrides"))


LOCKSTEP_LEAD = 16   # lockstep: trajectory points sent ahead of the clock (lead_samples)
LOCKSTEP_BATCH = 8   # ... in messages of this many (points_per_message): at least 9 ahead


def lockstep_setpoints(steps: int) -> tuple:
    """``(messages, points)`` the trajectory publisher of a lockstep run of ``steps`` samples
    sends (``timebase.lead_points_out``); the points beyond ``steps`` have no sample."""
    return lead_points_out(steps, LOCKSTEP_LEAD, LOCKSTEP_BATCH)


def lockstep_params(steps: int = 0, sent_ahead: bool = True) -> dict:
    """Node name -> the parameters, besides ``use_sim_time: true``, of a lockstep loop: the plant
    steps on each answer (``steps`` samples, 0 = forever) and is the clock; the trajectory sends
    its points :data:`LOCKSTEP_LEAD` samples ahead, :data:`LOCKSTEP_BATCH` to a message, and the
    controller takes the time from the samples, so that a step is only the plant-controller
    round trip and the controller takes a setpoint message every LOCKSTEP_BATCH steps
    (BENCHMARKS.md).
    ``sent_ahead=False``: the plain design the bench compares with (a setpoint published on
    each ``/clock``, the controller reading ``/clock``; the nodes' defaults)."""
    return {"piezo_plant": {"lockstep": True, "steps": int(steps)},
            "trajectory_publisher": ({"lead_samples": LOCKSTEP_LEAD,
                                      "points_per_message": LOCKSTEP_BATCH}
                                     if sent_ahead else {}),
            "robust_adaptive_controller": ({"clock_from_position": True} if sent_ahead else {})}


def node_command(module: str, params_files: Sequence[str], namespace: str, use_sim_time: bool,
                 params: Mapping[str, Any] | None = None,
                 remaps: Sequence[tuple] = ()) -> list:
    """The command line of one node process."""
    cmd = [sys.executable, "-m", module, "--ros-args"]
    for f in params_files:
        cmd += ["--params-file", f]
    if namespace:
        cmd += ["-r", f"__ns:={namespace}"]
    for a, b in remaps:
        cmd += ["-r", f"{a}:={b}"]
    for a in param_assignments(dict({"use_sim_time": use_sim_time}, **(params or {}))):
        cmd += ["-p", a]
    return cmd


def param_assignments(params: Mapping[str, Any]) -> list:
    """``name:=value`` for each parameter, as ``-p`` takes it (booleans as true/false)."""
    return [f"{k}:={('true' if v else 'false') if isinstance(v, bool) else v}"
            for k, v in params.items()]


def child_env(base: Mapping[str, str] | None = None) -> dict:
    """Environment of the node processes: LOCALHOST discovery unless set, package importable."""
    env = dict(os.environ if base is None else base)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["PYTHONUNBUFFERED"] = "1"
    root = os.path.dirname(os.path.dirname(os.path.abspath(piezo_sim.__file__)))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


class Child:
    """One started process, its output in files."""

    def __init__(self, name: str, cmd: list, env: dict, log_dir: str, cwd: str | None = None):
        self.name = name
        self.cmd = cmd
        safe = name.strip("/").replace("/", "_") or "root"
        self.out_path = os.path.join(log_dir, f"{safe}.out")
        self.err_path = os.path.join(log_dir, f"{safe}.err")
        self._out = open(self.out_path, "wb")
        self._err = open(self.err_path, "wb")
        self.proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=self._out, stderr=self._err,
                                     stdin=subprocess.DEVNULL)
        self.returncode = None
        self.stop_seconds = math.nan
        self._waiter = None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stderr(self) -> str:
        if not self._err.closed:
            self._err.flush()
        with open(self.err_path, encoding="utf-8", errors="replace") as fh:
            return fh.read()

    def stdout(self) -> str:
        with open(self.out_path, encoding="utf-8", errors="replace") as fh:
            return fh.read()

    def send_signal(self, sig=signal.SIGINT) -> None:
        """Send ``sig``. A thread notes when the process ends, so that waiting for several
        children one after the other does not add one's exit time to the next's."""
        self._stop_t0 = time.monotonic()
        self._t_end = None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            self._waiter = threading.Thread(target=self._note_end, daemon=True)
            self._waiter.start()
        else:
            self._t_end = self._stop_t0

    def _note_end(self) -> None:
        self.proc.wait()
        self._t_end = time.monotonic()

    def wait(self, timeout: float = STOP_TIMEOUT_S) -> int:
        """Wait for the exit after :meth:`send_signal` (killed after ``timeout``: code < 0);
        ``stop_seconds`` is the time from the signal to the exit."""
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGUSR1)   # the nodes dump their stacks (faulthandler)
            time.sleep(0.5)
            self.proc.kill()
            self.proc.wait()
        if self._waiter is not None:
            self._waiter.join()
        t0 = getattr(self, "_stop_t0", None)
        if t0 is not None:
            self.stop_seconds = (getattr(self, "_t_end", None) or time.monotonic()) - t0
        self.returncode = self.proc.returncode
        self._out.close()
        self._err.close()
        return self.returncode

    def stop(self, sig=signal.SIGINT, timeout: float = STOP_TIMEOUT_S) -> tuple:
        """Signal, wait: ``(exit code, seconds from the signal to the exit)``."""
        self.send_signal(sig)
        return self.wait(timeout), self.stop_seconds


class _Collector:
    """The runner's subscriptions for one axis."""

    def __init__(self, node, ns: str, depth: int, durable: bool):
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, Float64
        from trajectory_msgs.msg import JointTrajectory

        from piezo_control.ros.support import latched_qos
        # lockstep writers are transient-local (see ros_support): ask for their history, so a
        # reader that matched late still gets every sample
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if durable
                         else DurabilityPolicy.VOLATILE)
        self.ns = ns
        # by stamp: in lockstep the plant may send sample 0 again (see plant_node), the
        # trajectory then publishes its point again and the controller answers it again
        self.truth: list = []      # (t_ns, [x, x_dot, ...])
        self.position: dict = {}   # t_ns -> y
        self.setpoint: dict = {}   # t_ns -> (x, v, a)
        self.state: dict = {}      # t_ns -> v_in of the controller's ~/state
        self.voltage: list = []    # in order of arrival (no stamp)
        self._v_in_index = None
        self.done = False
        self.truth_names: tuple = ()
        self.first_wall = None
        self.done_wall = None
        self.restart_ns = 0        # real time: samples before the trajectory's restart are dropped
        self.restart_wall = None
        self.subs = {
            "ground_truth": node.create_subscription(
                JointState, f"{ns}/piezo_plant/ground_truth", self._on_truth, qos),
            "position": node.create_subscription(JointState, f"{ns}/position",
                                                 self._on_position, qos),
            "setpoint": node.create_subscription(JointTrajectory, f"{ns}/setpoint",
                                                 self._on_setpoint, qos),
            "voltage": node.create_subscription(Float64, f"{ns}/voltage", self._on_voltage, qos),
            "state": node.create_subscription(
                JointState, f"{ns}/robust_adaptive_controller/state", self._on_state, qos),
            "done": node.create_subscription(Bool, f"{ns}/piezo_plant/done", self._on_done,
                                             latched_qos()),
        }

    def matched(self, *names) -> bool:
        """Every named subscription has matched a publisher."""
        return all(self.subs[n].get_publisher_count() >= 1 for n in names)

    def _on_truth(self, msg):
        if self.first_wall is None:
            self.first_wall = time.monotonic()
            self.truth_names = tuple(msg.name)
        self.truth.append((stamp_ns(msg.header.stamp), msg.position.tolist()))

    def _on_position(self, msg):
        try:     # the controller's rules: what it ignores is no sample here either
            t_ns, x = parse_position(msg, None)
        except BadInput:
            return
        self.position.setdefault(t_ns, x)

    def _on_setpoint(self, msg):
        try:
            points = parse_setpoints(msg, None)
        except BadInput:
            return
        for t_ns, x, v, a in points:
            self.setpoint.setdefault(t_ns, (x, v, a))

    def _on_state(self, msg):
        if self._v_in_index is None:
            self._v_in_index = list(msg.name).index("v_in")
        self.state.setdefault(stamp_ns(msg.header.stamp), float(msg.position[self._v_in_index]))

    def _on_voltage(self, msg):
        self.voltage.append(float(msg.data))

    def _on_done(self, msg):
        if msg.data and not self.done:
            self.done = True
            self.done_wall = time.monotonic()

    def complete(self, steps: int) -> bool:
        return (self.done and len(self.truth) >= steps and len(self.position) >= steps
                and len(self.setpoint) >= lockstep_setpoints(steps)[1] and len(self.state) >= steps
                and len(self.voltage) >= steps)

    def counts(self) -> dict:
        """Samples per topic (distinct stamps; voltage: messages)."""
        return {"ground_truth": len(self.truth), "position": len(self.position),
                "setpoint": len(self.setpoint), "state": len(self.state),
                "voltage": len(self.voltage)}

    def last_t(self) -> float:
        return seconds(self.truth[-1][0]) if self.truth else 0.0


def _lockstep_result(c: _Collector, axis: Axis, cfg: Config, steps: int) -> AxisResult:
    name = axis.ns or "/"
    counts = c.counts()
    extra = counts.pop("voltage") - steps    # answers to sample 0 sent again (plant_node)
    # the trajectory's last points are for samples that never come
    expected = dict({k: steps for k in counts}, setpoint=lockstep_setpoints(steps)[1])
    if counts != expected or extra < 0:
        raise GraphError(f"axis '{name}': expected {expected} distinct stamps per topic, got "
                         f"{c.counts()} (lost or extra messages)")
    t_ns = np.array([k for k, _ in c.truth], dtype=np.int64)
    stamps = t_ns.tolist()
    if not (stamps == sorted(c.position) == sorted(c.setpoint)[:steps] == sorted(c.state)):
        raise GraphError(f"axis '{name}': ground_truth, position, setpoint and state stamps "
                         "differ")
    names = c.truth_names
    truth = np.array([row for _, row in c.truth])
    ix, ixd = names.index("x"), names.index("x_dot")
    sp = np.array([c.setpoint[k] for k in stamps])
    v = np.array([c.state[k] for k in stamps])
    # the voltage topic must say the same, the repeated answers to sample 0 aside
    sent = c.voltage[:1] + c.voltage[1 + extra:]
    if set(c.voltage[1:1 + extra]) - {c.voltage[0]} or not np.array_equal(sent, v):
        raise GraphError(f"axis '{name}': the voltage topic differs from the v_in of ~/state")
    t = np.array([seconds(int(k)) for k in t_ns])
    g = cfg.gains
    m = tracking_metrics(t, truth[:, ix], sp[:, 0], sp[:, 1], sp[:, 2], voltage=v,
                         saturated=(v >= g.v_max) | (v <= g.v_min))
    wall = (c.done_wall - c.first_wall) if c.done_wall and c.first_wall else math.nan
    m["steps"] = steps
    m["wall_time_s"] = wall
    m["steps_per_second"] = steps / wall if wall and wall > 0 else math.nan
    return AxisResult(name, t_ns, t, truth[:, ix], truth[:, ixd],
                      np.array([c.position[k] for k in stamps]), sp[:, 0], sp[:, 1], sp[:, 2],
                      v, m, c.counts(), wall_time_s=wall)


def _realtime_result(c: _Collector, axis: Axis, cfg: Config) -> AxisResult:
    from piezo_control.core.joint_trajectory import reference_of_points
    if not c.truth or not c.setpoint:
        raise GraphError(f"axis '{axis.ns or '/'}': no samples collected ({c.counts()})")
    sps = sorted((k,) + v for k, v in c.setpoint.items() if k >= c.restart_ns)
    ref = reference_of_points(sps)     # the knots (or points) as the controller follows them
    pos = c.position
    rows = []
    for k, row in c.truth:
        if not sps or k < sps[0][0]:
            continue            # before the (re)start of the trajectory
        rows.append((k, row, ref.sample(k)[:3], pos.get(k, math.nan)))
    names = c.truth_names
    ix, ixd = names.index("x"), names.index("x_dot")
    t_ns = np.array([r[0] for r in rows], dtype=np.int64)
    t = (t_ns - t_ns[0]) * 1e-9
    x = np.array([r[1][ix] for r in rows])
    ref = np.array([r[2] for r in rows])
    v = np.array(c.voltage)
    g = cfg.gains
    m = tracking_metrics(t, x, ref[:, 0], ref[:, 1], ref[:, 2], voltage=v,
                         saturated=(v >= g.v_max) | (v <= g.v_min))
    return AxisResult(axis.ns or "/", t_ns, t, x, np.array([r[1][ixd] for r in rows]),
                      np.array([r[3] for r in rows]), ref[:, 0], ref[:, 1], ref[:, 2], v, m,
                      c.counts())


def run_graph(config: str, axes: Sequence[Axis] = (Axis(),), lockstep: bool = True,
              steps: int | None = None, duration: float | None = None,
              record: str | None = None, timeout: float | None = None, progress: bool = True,
              log_dir: str | None = None, env: Mapping[str, str] | None = None,
              qos_depth: int = 100_000, composed: bool = False) -> list:
    """Start the graph for ``axes``, run it to completion, stop it; one :class:`AxisResult` per
    axis (``exit_codes`` filled). Raises :class:`GraphError` when the run cannot complete.
    ``composed``: each axis's three nodes in one process (``piezo_sim.nodes.composed``)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from rclpy.task import Future

    from piezo_control.ros.support import make_executor

    axes = list(axes)
    if len({a.ns for a in axes}) != len(axes):
        raise GraphError("every axis needs its own namespace")
    configs = [axis_config(config, a) for a in axes]   # validates (ParamError) before starting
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
            duration = max(c.trajectory.duration for c in configs) + 0.1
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
    collectors = [_Collector(node, a.ns, qos_depth, lockstep) for a in axes]
    diagnostics: dict = {}     # status name -> (level, message, {key: value})

    def on_diagnostics(msg):
        for st in msg.status:
            diagnostics[st.name] = (st.level, st.message, {kv.key: kv.value for kv in st.values})

    from diagnostic_msgs.msg import DiagnosticArray
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 100)
    children: list = []
    codes: dict = {}
    never = Future()
    t_start = time.monotonic()
    deadline = t_start + timeout
    ok = False
    try:
        for a, c in zip(axes, collectors):
            files = [os.path.abspath(config)]
            extra = _overrides_file(a, log_dir)
            if extra:
                files.append(extra)
            remaps = [("/clock", f"{a.ns}/clock")] if (lockstep and a.ns) else []
            if record:
                out = bag_dir(record, a.ns, len(axes))
                # lockstep writers keep 10000 samples: the recorder's receive threads may yield
                rec = {"output": out, "nice_middleware": bool(lockstep)}
                children.append(Child(f"{a.ns}/recorder", node_command(
                    RECORDER_MODULE, [], a.ns, lockstep, rec, remaps), env, log_dir))
            # All at once: discovery may lag by seconds, but in lockstep the plant resends an
            # unanswered sample 0 and every writer is transient-local, so neither the loop nor
            # this runner can miss a sample (see plant_node and ros_support).
            if composed:   # one process: each node's own parameters in a file section
                # (rcl matches a -p node:name:=value rule only in the root namespace)
                own = files + ([params_file(lockstep_params(steps),
                                            _axis_file(a, log_dir, "lockstep"))]
                               if lockstep else [])
                children.append(Child(f"{a.ns}/{COMPOSED_NAME}", node_command(
                    COMPOSED_MODULE, own, a.ns, lockstep, {}, remaps), env, log_dir))
            else:
                for name, module in NODES:
                    params = lockstep_params(steps)[name] if lockstep else {}
                    children.append(Child(f"{a.ns}/{name}", node_command(
                        module, files, a.ns, lockstep, params, remaps), env, log_dir))
        last_progress = 0.0
        if not lockstep:   # start the trajectory once this runner sees the whole loop
            _restart_when_connected(node, executor, never, collectors, children, deadline)

        def finished() -> bool:
            if lockstep:
                return all(c.complete(steps) for c in collectors)
            return all(time.monotonic() - c.restart_wall >= duration for c in collectors)

        while not finished():
            executor.spin_until_future_complete(never, timeout_sec=0.05)
            now = time.monotonic()
            for ch in children:
                if not ch.alive():
                    raise GraphError(f"{ch.name} exited early with code {ch.proc.returncode}:\n"
                                     + _tail(ch.stderr()))
            if now > deadline:
                raise GraphError(f"timed out after {timeout:g} s; collected "
                                 + "; ".join(f"{c.ns or '/'}: {c.counts()}, done={c.done}"
                                             for c in collectors))
            if progress and now - last_progress > 0.5:
                last_progress = now
                total = (steps - 1) / configs[0].stage.fs if lockstep else duration
                shown = ", ".join(
                    f"{c.ns or '/'} {c.last_t() if lockstep else _since(c.restart_wall):.3f}"
                    for c in collectors)
                label = "simulated s" if lockstep else "real-time s"
                print(f"\r[graph] {label} of {total:.3f}: {shown}   ", end="",
                      file=sys.stderr, flush=True)
        if lockstep:   # the plant's final /diagnostics (its timing) may still be on its way
            grace = time.monotonic() + 2.0
            while time.monotonic() < grace and not all(
                    diagnostics.get(f"{a.ns.strip('/') + '/' if a.ns else ''}piezo_plant",
                                    (0, ""))[1].startswith("done") for a in axes):
                executor.spin_until_future_complete(never, timeout_sec=0.05)
        if lockstep and record:
            # The loop idles now, but a recorder may still be behind or waiting for a reliable
            # repair of what it missed: stopping the writers now would lose that tail for good
            # (seen under load: the last 312 of 5000 samples). Wait until it holds all of it.
            settle = time.monotonic() + RECORD_SETTLE_S
            short = {}
            while time.monotonic() < settle:
                short = {a.ns or "/": m for a, c in zip(axes, collectors)
                         if (m := _unrecorded(c, a, steps, diagnostics))}
                if not short:
                    break
                executor.spin_until_future_complete(never, timeout_sec=0.1)
            if short:
                print(f"[graph] after {RECORD_SETTLE_S:g} s the recorder still lacks "
                      f"messages (topic: recorded / expected): {short}", file=sys.stderr)
        else:
            executor.spin_until_future_complete(never, timeout_sec=0.05)
        if progress:
            print("", file=sys.stderr)
        ok = True
    finally:
        # loop nodes first (reverse start order), the recorders last so they see everything
        loop = [ch for ch in children if not ch.name.endswith("/recorder")]
        recorders = [ch for ch in children if ch.name.endswith("/recorder")]
        for group, limit in ((loop, STOP_TIMEOUT_S), (recorders, 30.0)):
            for ch in group:
                ch.send_signal(signal.SIGINT)
            for ch in group:
                codes[ch.name] = ch.wait(limit)
        executor.shutdown(timeout_sec=1.0) if hasattr(executor, "shutdown") else None
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        if not ok and own_log:
            print(f"[graph] node logs kept in {log_dir}", file=sys.stderr)
    results = []
    for a, c, cfg in zip(axes, collectors, configs):
        r = _lockstep_result(c, a, cfg, steps) if lockstep else _realtime_result(c, a, cfg)
        r.exit_codes = {k.rsplit("/", 1)[-1]: v for k, v in codes.items()
                        if k.rsplit("/", 1)[0] == a.ns}
        prefix = a.ns.strip("/") + "/" if a.ns else ""
        r.diagnostics = {name: values for st_name, (_, _, values) in diagnostics.items()
                         for name in [st_name[len(prefix):]]
                         if st_name.startswith(prefix) and "/" not in name}
        plant = r.diagnostics.get("piezo_plant", {})
        if lockstep and "samples_per_second" in plant:
            r.metrics["steps_per_second"] = float(plant["samples_per_second"])
            r.metrics["wall_time_s"] = r.wall_time_s = float(plant["run_wall_s"])
        results.append(r)
    bad = {k: v for k, v in codes.items() if v != 0}
    if bad:
        for ch in children:
            if ch.returncode:
                print(f"[graph] {ch.name} exited {ch.returncode}:\n{_tail(ch.stderr())}",
                      file=sys.stderr)
    return results


def recorded_counts(statuses: Mapping, ns: str = "") -> dict:
    """Topic (relative to namespace ``ns``, ``/x`` style) -> messages the recorder of that
    namespace has recorded, from its last ``/diagnostics`` status (``statuses``: status name ->
    ``(level, message, {key: value})``, the recorder's named ``<ns>/recorder: <task>``);
    ``{}`` before its first report."""
    name = f"{ns.strip('/')}/recorder" if ns.strip("/") else "recorder"
    values = next((v for st, (_, _, v) in statuses.items()
                   if st == name or st.startswith(name + ":")), {})
    prefix = f"count {ns.rstrip('/')}/"
    return {k[len(prefix):]: int(v) for k, v in values.items() if k.startswith(prefix)}


def _unrecorded(c: _Collector, axis: Axis, steps: int, diagnostics: Mapping) -> dict:
    """Topic -> (recorded, expected) of what the axis's recorder (its last ``/diagnostics``)
    does not hold yet of what this runner received; ``{}`` when it holds everything."""
    expected = {"position": len(c.position), "voltage": len(c.voltage),
                "robust_adaptive_controller/state": len(c.state),
                "piezo_plant/ground_truth": len(c.truth),
                "setpoint": lockstep_setpoints(steps)[0]}   # messages, several points each
    got = recorded_counts(diagnostics, axis.ns)
    return {t: (got.get(t, 0), n) for t, n in expected.items() if got.get(t, 0) < n}


def _restart_when_connected(node, executor, never, collectors, children, deadline) -> None:
    """Real time: the trajectory runs from its node's start, maybe before the loop (and this
    runner) is connected; wait for every topic of every axis, then ``~/restart`` each
    trajectory and keep the samples from the restart time on (``restart_ns``)."""
    from std_srvs.srv import Trigger

    def check():
        for ch in children:
            if not ch.alive():
                raise GraphError(f"{ch.name} exited early with code {ch.proc.returncode}:\n"
                                 + _tail(ch.stderr()))
        if time.monotonic() > deadline:
            raise GraphError("timed out waiting for the real-time loop to connect")

    for c in collectors:
        while not (c.matched("ground_truth", "position", "setpoint", "voltage") and c.voltage):
            executor.spin_until_future_complete(never, timeout_sec=0.02)
            check()
        client = node.create_client(Trigger, f"{c.ns}/trajectory_publisher/restart")
        while not client.service_is_ready():
            executor.spin_until_future_complete(never, timeout_sec=0.02)
            check()
        future = client.call_async(Trigger.Request())
        while not future.done():
            executor.spin_until_future_complete(never, timeout_sec=0.02)
            check()
        # "restarted at t = <seconds> s (...)": the trajectory's new origin
        c.restart_ns = int(round(float(future.result().message.split("=")[1].split()[0]) * 1e9))
        c.restart_wall = time.monotonic()
        node.destroy_client(client)


def _since(t0):
    return time.monotonic() - t0 if t0 is not None else 0.0


def _tail(text: str, n: int = 20) -> str:
    return "\n".join(text.rstrip().splitlines()[-n:])


def bag_dir(record: str, ns: str, n_axes: int) -> str:
    """Where ``--record DIR`` puts an axis's bag: ``DIR/bag`` (one axis) or ``DIR/<ns>/bag``."""
    return os.path.join(record, "bag") if n_axes == 1 else os.path.join(record, ns.strip("/"),
                                                                         "bag")


def _analyse(record: str, results) -> int:
    """Analyse each recorded bag (``piezo_control.analysis.analyze``) into ``.../analysis``: the metrics
    the user's files hold, figures and metrics.json. Returns the worst exit code."""
    from piezo_control.analysis import analyze

    worst = 0
    for r in results:
        bag = bag_dir(record, r.namespace if r.namespace != "/" else "", len(results))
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
                      help="plant on a wall-clock timer")
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated (lockstep) or wall (real time) seconds; default: the "
                         "trajectory")
    ap.add_argument("--steps", type=int, default=None, help="lockstep: number of samples")
    ap.add_argument("--json", action="store_true", help="print the metrics as JSON")
    ap.add_argument("--record", metavar="DIR", default=None,
                    help="also record each axis with piezo_control.nodes.recorder into DIR/bag "
                         "(DIR/<ns>/bag with several axes) and analyse it into DIR/analysis")
    ap.add_argument("--timeout", type=float, default=None, help="give up after this many s")
    ap.add_argument("--composed", action="store_true",
                    help="run each axis's three nodes in one process (piezo_loop, "
                         "piezo_sim.nodes.composed) instead of one process each")
    args = ap.parse_args(argv)
    axes = [Axis(ns) for ns in (args.namespace or [""])]
    if args.record and os.path.exists(args.record):
        print(f"graph: --record {args.record}: already exists; choose a new folder "
              f"(a recording is never overwritten)", file=sys.stderr)
        return 2
    try:
        results = run_graph(args.config, axes, lockstep=args.lockstep, steps=args.steps,
                            duration=args.duration, record=args.record, timeout=args.timeout,
                            progress=not args.json or sys.stderr.isatty(),
                            composed=args.composed)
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
        print(json.dumps({r.namespace: {"metrics": r.metrics, "counts": r.counts,
                                        "exit_codes": r.exit_codes} for r in results},
                         indent=2, default=float))
    else:
        for r in results:
            mode_s = "lockstep" if args.lockstep else "real time"
            print(f"axis {r.namespace} ({mode_s}, {r.metrics['samples']} samples"
                  + (f", {r.metrics['steps_per_second']:.0f} steps/s" if args.lockstep else "")
                  + ")")
            print(format_table(r.metrics))
            print(f"node exit codes: {r.exit_codes}")
    if args.record and not args.json:
        if _analyse(args.record, results) != 0:
            return 1
    return 0 if codes_ok else 1


if __name__ == "__main__":
    sys.exit(main())

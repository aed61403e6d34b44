"""How the graph runner and the launch file start the nodes: modules, command lines, params
files and the lockstep parameters.

Each node runs as ``sys.executable -m <module> --ros-args --params-file CONFIG -r __ns:=NS -p
use_sim_time:=...`` plus, in lockstep, the parameters of :func:`lockstep_params`; a process
holding several nodes (``piezo_loop``) gets its per-node values in a generated params file
(:func:`params_file`), as ``-p`` would reach all of them. :func:`child_env` is the node
processes' environment (LOCALHOST discovery unless set, the package importable). No rclpy.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import yaml

import piezo_sim
from piezo_control.core.schemas import CONTROLLER, TRAJECTORY
from piezo_control.core.timebase import lead_points_out
from piezo_control.core.rules import ParamError
from piezo_control.interfaces import names, params_files
from piezo_control.recording.schema import DEFAULT_TOPICS
from piezo_sim.core.loop import Config
from piezo_sim.core.schema import PLANT

NODES = (   # (node name = executable, module), in the order the runner starts them
    (names.PLANT, "piezo_sim.nodes.plant"),
    (names.CONTROLLER, "piezo_control.nodes.controller"),
    (names.TRAJECTORY, "piezo_control.nodes.trajectory"),
)
# the real-time loop (the controller with a stage driver, which holds the stage) and its planner
LOOP_NODES = ((names.CONTROLLER, "piezo_control.nodes.controller"),
              (names.TRAJECTORY, "piezo_control.nodes.trajectory"))
RECORDER_MODULE = "piezo_control.nodes.recorder"
COMPOSED_MODULE = "piezo_sim.nodes.composed"   # names.COMPOSED: the NODES in one process
SCHEMAS = {names.PLANT: PLANT, names.TRAJECTORY: TRAJECTORY, names.CONTROLLER: CONTROLLER}

LOCKSTEP_LEAD = 16   # lockstep: trajectory points sent ahead of the clock (lead_samples)
LOCKSTEP_BATCH = 8   # ... in messages of this many (points_per_message): at least 9 ahead


@dataclass
class Axis:
    """One stage: its namespace, per-node parameter overrides over the config file and, for
    the real-time loop, its joints (several: one controller and one loop drive them all, the
    trajectory the same points on each; empty: the one joint of the config)."""

    namespace: str = ""
    overrides: dict = field(default_factory=dict)   # node name -> {parameter: value}
    joints: tuple = ()

    @property
    def ns(self) -> str:
        """``/x`` style namespace, ``""`` for the root."""
        n = self.namespace.strip("/")
        return "/" + n if n else ""


def axis_config(config_path: str, axis: Axis = Axis()) -> Config:
    """The in-process ``Config`` equal to what the axis' nodes run with."""
    try:
        doc = params_files.read(config_path)
    except params_files.ParamsFileError as exc:
        raise ParamError("params_file", config_path,
                         str(exc).removeprefix(f"{config_path}: ")) from None
    values = {}
    for node, schema in SCHEMAS.items():
        v = params_files.node_params(schema, [doc], params_files.node_fqn(axis.ns, node))
        v.update(axis.overrides.get(node, {}))
        values[node] = v
    return Config.from_values(values[names.PLANT], values[names.CONTROLLER],
                              values[names.TRAJECTORY])


def params_file(params: Mapping[str, Mapping], path: str) -> str:
    """A ROS params file giving each node (in any namespace) its own parameters (a process
    holding several nodes: ``-p`` would reach all of them)."""
    doc = {f"/**/{node}": {"ros__parameters": {k: list(v) if isinstance(v, tuple) else v
                                               for k, v in values.items()}}
           for node, values in params.items() if values}
    with open(path, "w", encoding="utf-8") as fh:
        yaml.safe_dump(doc, fh)
    return path


def axis_file(axis: Axis, directory: str, what: str) -> str:
    """``directory/<what>_<ns>.yaml``: a generated file of one axis."""
    return os.path.join(directory, f"{what}{axis.ns.replace('/', '_') or '_root'}.yaml")


def overrides_file(axis: Axis, directory: str) -> str | None:
    """The axis's overrides as a params file in ``directory`` (``None`` without overrides)."""
    if not axis.overrides:
        return None
    return params_file(axis.overrides, axis_file(axis, directory, "overrides"))


def lockstep_setpoints(steps: int) -> tuple:
    """``(messages, points)`` the trajectory publisher of a lockstep run of ``steps`` samples
    sends (``timebase.lead_points_out``); the points beyond ``steps`` have no sample."""
    return lead_points_out(steps, LOCKSTEP_LEAD, LOCKSTEP_BATCH)


def lockstep_params(steps: int = 0, sent_ahead: bool = True, wait_for: str = "") -> dict:
    """Node name -> the parameters, besides ``use_sim_time: true``, of a lockstep loop: the plant
    steps on each answer (``steps`` samples, 0 = forever) and is the clock; the trajectory sends
    its points :data:`LOCKSTEP_LEAD` samples ahead, :data:`LOCKSTEP_BATCH` to a message, and the
    controller takes the time from the samples, so that a step is only the plant-controller
    round trip and the controller takes a setpoint message every LOCKSTEP_BATCH steps
    (BENCHMARKS.md).
    ``sent_ahead=False``: the plain design the bench compares with (a setpoint published on
    each ``/clock``, the controller reading ``/clock``; the nodes' defaults).
    ``wait_for``: the plant's ``lockstep_wait_for`` (a latched Bool that opens its gate)."""
    plant = {"lockstep": True, "steps": int(steps)}
    if wait_for:
        plant["lockstep_wait_for"] = wait_for
    return {names.PLANT: plant,
            names.TRAJECTORY: ({"lead_samples": LOCKSTEP_LEAD,
                                "points_per_message": LOCKSTEP_BATCH} if sent_ahead else {}),
            names.CONTROLLER: ({"clock_from_position": True} if sent_ahead else {})}


LOOP_PRIORITY = 50   # SCHED_FIFO of the loop's thread, ros2_control's thread_priority default


def loop_params(driver: str = "sim", joints: Sequence[str] = ()) -> dict:
    """Node name -> the parameters of the real-time loop: the controller runs it in a thread
    with ``driver`` (the ``sim`` driver's stage takes the params file's plant section), at
    SCHED_FIFO :data:`LOOP_PRIORITY` where the system permits it (one log line where not).
    Several ``joints``: the controller's ``joints`` (a ``-p`` reaches the driver's parameter
    node in its process too: the sim stage gets one axis each) and the trajectory's."""
    own = {"joints": quoted_list(joints)} if len(joints) > 1 else {}
    return {names.CONTROLLER: dict({"stage_driver": driver, "thread_priority": LOOP_PRIORITY},
                                   **own),
            names.TRAJECTORY: own}


def quoted_list(items: Sequence[str]) -> str:
    """A list of names (joints, topics) as ``-p`` and a params file take it, each quoted (YAML
    reads an unquoted y as true)."""
    return "[" + ", ".join(f"'{j}'" for j in items) + "]"


def joints_file(joints: Sequence[str], path: str) -> str:
    """A ROS params file giving every node (any name, any namespace) ``joints``, each name
    quoted (``yaml.safe_dump`` writes ``y`` bare, which rcl reads as the boolean true)."""
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(f"/**:\n  ros__parameters:\n    joints: {quoted_list(joints)}\n")
    return path


def loop_record_topics() -> str:
    """The recorder's ``topics`` for the real-time loop: its defaults, the loop's record of
    every sample (``~/samples``) and the trajectory's ``~/origin`` (where the run the analysis
    takes starts, for a loop of several joints)."""
    return "[" + ", ".join(DEFAULT_TOPICS + (f"{names.CONTROLLER}/{names.SAMPLES}",
                                             f"{names.TRAJECTORY}/{names.ORIGIN}")) + "]"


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


def bag_dir(record: str, ns: str, n_axes: int) -> str:
    """Where ``--record DIR`` puts an axis's bag: ``DIR/bag`` (one axis) or ``DIR/<ns>/bag``."""
    return os.path.join(record, "bag") if n_axes == 1 else os.path.join(record, ns.strip("/"),
                                                                         "bag")

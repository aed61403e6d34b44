"""The ROS graph: the three executables as separate processes, each test in its own domain.

Lockstep graph == in-process loop bit for bit; the paper's figures through the graph; three axes
side by side; parameters refused at run time and at start; SIGINT/SIGTERM; the services; a few of
the bad-input and stale-input rules (the exhaustive fault tests live elsewhere).
"""

from __future__ import annotations

import os
import py_compile
import signal

import numpy as np
import pytest
import yaml

pytest.importorskip("rclpy")

from piezo_control.core.metrics import meets_paper  # noqa: E402
from piezo_control.core.schemas import CONTROLLER, TRAJECTORY, make_controller  # noqa: E402
from piezo_control.core.timebase import seconds  # noqa: E402
from piezo_control.interfaces import names  # noqa: E402
from piezo_control.interfaces.messages import recorded_counts  # noqa: E402
from piezo_control.interfaces.params_files import load_schema_values  # noqa: E402
from piezo_sim.graph.commands import Axis, axis_config  # noqa: E402
from piezo_sim.graph.runner import run_graph  # noqa: E402
from piezo_sim.core.loop import run  # noqa: E402
from piezo_sim.core.schema import PLANT  # noqa: E402

from conftest import ROOT, node_env  # noqa: E402

CONTROLLER_MOD = "piezo_control.nodes.controller"
TRAJECTORY_MOD = "piezo_control.nodes.trajectory"
PLANT_MOD = "piezo_sim.nodes.plant"
COMPOSED_MOD = "piezo_sim.nodes.composed"
CTRL = "/" + names.CONTROLLER
RESTART = names.node_topic("", names.TRAJECTORY, names.RESTART)
SETPOINT = names.topic("", names.SETPOINT)
PERIOD_NS = 400_000   # 2.5 kHz


@pytest.fixture(scope="module")
def config(tmp_path_factory) -> str:
    """config/paper.yaml, or the same generated from the schemas if it is not there yet."""
    path = os.path.join(ROOT, "config", "paper.yaml")
    if os.path.exists(path):
        return path
    tmp = tmp_path_factory.mktemp("config") / "paper.yaml"
    tmp.write_text("\n".join(s.yaml_text() for s in (PLANT, TRAJECTORY, CONTROLLER)))
    return str(tmp)


def ros_args(config, *params, sim=False):
    args = ["--ros-args", "--params-file", config, "-p", f"use_sim_time:={str(sim).lower()}"]
    for p in params:
        args += ["-p", p]
    return args


# --- lockstep: the graph is the in-process loop ---------------------------------------------

@pytest.fixture(scope="module")
def paper_run(config, domain_allocator, tmp_path_factory):
    """The full paper scenario (1506 samples) through the lockstep graph, and in process."""
    env = node_env(domain_allocator())
    result = run_graph(config, [Axis()], lockstep=True, progress=False, env=env,
                       log_dir=str(tmp_path_factory.mktemp("paper_logs")))[0]
    return result, run(axis_config(config))


def test_lockstep_graph_reproduces_the_in_process_loop_exactly(paper_run):
    graph, loop = paper_run
    assert graph.metrics["samples"] == loop.steps == 1506   # round(0.602 s * 2500 Hz) + 1
    for name in ("t", "x_true", "x_measured", "v_in", "x_d", "x_d_dot", "x_d_ddot"):
        a, b = getattr(graph, name), getattr(loop, name)
        assert np.max(np.abs(a - b)) <= 1e-12, name     # the bound ...
        assert np.array_equal(a, b), name               # ... and in fact bit for bit


def test_graph_meets_the_paper_figures_and_every_node_exits_0(paper_run):
    graph, loop = paper_run
    assert meets_paper(graph.metrics), graph.metrics
    counts = dict(graph.counts)
    assert counts.pop("voltage") >= 1506     # more only if the plant had to resend sample 0
    # the trajectory sends its points ahead (16, in messages of 8): 17 + 8 * (1505 // 8) = 1521
    # points, the last 15 for samples that never come
    assert counts == {"ground_truth": 1506, "position": 1506, "setpoint": 1521, "state": 1506}
    assert graph.exit_codes == {"piezo_plant": 0, "trajectory_publisher": 0,
                                "robust_adaptive_controller": 0}
    print(f"lockstep: {graph.metrics['steps_per_second']:.0f} steps/s")


def test_the_pid_baseline_runs_in_the_same_node_and_graph_exactly_as_in_process(
        config, ros_domain, tmp_path):
    # controller_type: pid (config/tuned_pid.yaml) in the controller node: the lockstep graph is
    # the in-process PID loop bit for bit, and its ~/state carries the PID's terms
    with open(os.path.join(ROOT, "config", "tuned_pid.yaml"), encoding="utf-8") as fh:
        pid = yaml.safe_load(fh)["/**/robust_adaptive_controller"]["ros__parameters"]
    assert pid["controller_type"] == "pid"
    axis = Axis("", {"robust_adaptive_controller": pid})
    steps = 600   # the first dwell and the whole first move
    r = run_graph(config, [axis], lockstep=True, steps=steps, progress=False,
                  env=node_env(ros_domain), log_dir=str(tmp_path))[0]
    cfg = axis_config(config, axis)
    assert type(make_controller(cfg.controller_values)).__name__ == "Pid"
    loop = run(cfg, steps)
    for name in ("x_true", "x_measured", "v_in", "x_d"):
        assert np.array_equal(getattr(r, name), getattr(loop, name)), name
    paper = run(axis_config(config), steps)      # and it is not the law under another name
    assert not np.array_equal(r.v_in, paper.v_in)
    assert r.exit_codes["robust_adaptive_controller"] == 0


@pytest.mark.parametrize("composed", [False, True], ids=["processes", "composed"])
def test_three_axes_in_one_domain_without_cross_talk(config, ros_domain, tmp_path, composed):
    # Different seeds and strokes per axis: a message of one axis reaching another would make
    # that axis differ from its own in-process run. Composed: each axis's three nodes share a
    # process (piezo_loop), the remapped clock and the namespace apply to all three.
    axes = [Axis(ns, {"piezo_plant": {"seed": seed},
                      "trajectory_publisher": {"waypoints": [5e-6, top, 5e-6]}})
            for ns, seed, top in (("x", 1, 35e-6), ("y", 2, 30e-6), ("z", 3, 25e-6))]
    axes[2].overrides["piezo_plant"]["command_delay_samples"] = 1   # the delayed loop too
    steps = 400   # 0.16 s: the first dwell and the start of the first move
    results = run_graph(config, axes, lockstep=True, steps=steps, progress=False,
                        env=node_env(ros_domain), log_dir=str(tmp_path), composed=composed)
    for axis, r in zip(axes, results):
        loop = run(axis_config(config, axis), steps)
        assert np.array_equal(r.x_true, loop.x_true), axis.ns
        assert np.array_equal(r.v_in, loop.v_in), axis.ns
        assert set(r.exit_codes.values()) == {0}, (axis.ns, r.exit_codes)
        assert list(r.exit_codes) == (["piezo_loop"] if composed else
                                      ["piezo_plant", "robust_adaptive_controller",
                                       "trajectory_publisher"]), r.exit_codes
    assert not np.array_equal(results[0].x_true, results[1].x_true)
    assert not np.array_equal(results[1].v_in, results[2].v_in)


def test_the_composed_lockstep_graph_is_the_in_process_loop_exactly(config, ros_domain,
                                                                   tmp_path):
    # piezo_loop: the same three nodes in one process, on one executor
    r = run_graph(config, [Axis()], lockstep=True, progress=False, env=node_env(ros_domain),
                  log_dir=str(tmp_path), composed=True)[0]
    loop = run(axis_config(config))
    assert r.metrics["samples"] == loop.steps == 1506
    for name in ("t", "x_true", "x_measured", "v_in", "x_d", "x_d_dot", "x_d_ddot"):
        assert np.array_equal(getattr(r, name), getattr(loop, name)), name
    assert r.exit_codes == {"piezo_loop": 0}
    # each node still reports under its own name
    assert {"piezo_plant", "robust_adaptive_controller", "trajectory_publisher"} <= set(
        r.diagnostics)


def _recorded_msg(counts: dict):
    """A std_msgs/UInt64MultiArray as the recorder's ~/recorded carries ``counts``."""
    from std_msgs.msg import MultiArrayDimension, MultiArrayLayout, UInt64MultiArray
    return UInt64MultiArray(layout=MultiArrayLayout(dim=[MultiArrayDimension(label=t, size=1)
                                                         for t in counts]),
                            data=list(counts.values()))


def test_the_runners_progress_in_a_log_prints_the_final_line_once(config, ros_domain, tmp_path,
                                                                  monkeypatch, capfd):
    from piezo_sim.graph import progress
    monkeypatch.setattr(progress, "LOG_INTERVAL_S", 0.0)   # a line at every update
    steps = 200
    run_graph(config, [Axis()], lockstep=True, steps=steps, progress=True,
              env=node_env(ros_domain), log_dir=str(tmp_path))
    lines = [line for line in capfd.readouterr().err.splitlines()
             if line.startswith("lockstep:")]
    assert len(lines) >= 2, lines
    final = [line for line in lines if f" {steps}/{steps} " in line]
    assert final == [lines[-1]] and final[0].endswith(", done]"), lines[-5:]


def test_the_runner_waits_for_a_recorder_that_does_not_hold_every_message_yet():
    # python -m piezo_sim.graph --record stops the writers only once unrecorded(...) is empty
    from types import SimpleNamespace
    from piezo_sim.graph.collector import unrecorded
    from piezo_sim.graph.commands import lockstep_setpoints
    steps = 400
    c = SimpleNamespace(position=dict.fromkeys(range(steps)), voltage=[0.0] * (steps + 1),
                        state=dict.fromkeys(range(steps)), truth=[None] * steps, recorded=None)
    counts = {"position": steps, "voltage": steps + 1, "robust_adaptive_controller/state": steps,
              "piezo_plant/ground_truth": steps, "setpoint": lockstep_setpoints(steps)[0]}
    assert counts["setpoint"] == 50      # timebase: 400 steps in messages of 8 points
    assert len(unrecorded(c, steps)) == 5          # no ~/recorded yet: everything is missing
    c.recorded = _recorded_msg(counts)
    assert recorded_counts(c.recorded) == counts
    assert unrecorded(c, steps) == {}
    c.recorded = _recorded_msg(dict(counts, **{"piezo_plant/ground_truth": 88}))
    assert unrecorded(c, steps) == {"piezo_plant/ground_truth": (88, 400)}
    c.recorded = _recorded_msg(dict(counts, voltage=399))
    assert unrecorded(c, steps) == {"voltage": (399, 401)}


# --- parameters --------------------------------------------------------------------------------

def test_bad_parameters_are_refused_and_the_node_keeps_running(config, node_procs, ros_probe):
    ctrl = node_procs(CONTROLLER_MOD, *ros_args(config), name="controller")
    ros_probe.wait_for_node("robust_adaptive_controller")
    refused = {
        "epsilon": -1.0,            # eq. 3: epsilon > 0
        "d": 10.0,                  # eq. 20: d >= delta_v_hd + epsilon_robust = 31
        "K_inv": [1.0, 2.0, 3.0],   # four entries
        "switching": "tanh",        # sat or sign
        "k_p": "abc",               # type: rclpy refuses before the schema
        "fs": 5000.0,               # read-only
        "safe_voltage": 500.0,      # outside [-20, 120]
    }
    results = ros_probe.set_parameters(CTRL, refused)
    for (name, value), res in zip(refused.items(), results):
        assert not res.successful, name
        assert res.reason, name
    assert "epsilon" in results[0].reason and "must be > 0" in results[0].reason
    assert "eq. 20" in results[1].reason
    assert "read-only" in results[5].reason
    # old values kept; rclpy's own parameter and a good value are accepted
    accepted = ros_probe.set_parameters(CTRL, {"use_sim_time": False, "k_p": 6000.0})
    assert [r.successful for r in accepted] == [True, True]
    got = ros_probe.get_parameters(CTRL, ["epsilon", "d", "K_inv", "fs", "k_p", "switching"])
    assert got["epsilon"] == 1e-6 and got["d"] == 31.0 and got["fs"] == 2500.0
    assert list(got["K_inv"]) == [6.5e5] * 4 and got["switching"] == "sat"
    assert got["k_p"] == 6000.0
    assert ctrl.alive()
    code, _ = ctrl.stop()
    assert code == 0
    assert "Traceback" not in ctrl.stderr()


def test_a_failed_stability_check_is_a_warning_at_run_time(config, node_procs, ros_probe):
    ctrl = node_procs(CONTROLLER_MOD, *ros_args(config), name="controller")
    ros_probe.wait_for_node("robust_adaptive_controller")
    # m_hat = 0.05 < m_eq = 0.1: m* < 0, the proof's u1 is not positive definite
    assert ros_probe.set_parameters(CTRL, {"m_hat": 0.05})[0].successful
    assert ctrl.stop()[0] == 0
    err = ctrl.stderr()
    assert "stability conditions (32)/(34) not met" in err and "m* = m - m_eq > 0" in err


def test_an_integer_for_a_float_parameter_is_taken_at_start(config, node_procs, ros_probe):
    node_procs(CONTROLLER_MOD, *ros_args(config, "k_p:=5500"), name="controller")
    ros_probe.wait_for_node("robust_adaptive_controller")
    assert ros_probe.get_parameters(CTRL, ["k_p"]) == {"k_p": 5500.0}


# --- signals -----------------------------------------------------------------------------------

@pytest.mark.real_processes
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_every_executable_exits_0_within_2_s_of_the_signal(config, node_procs, ros_probe, sig):
    procs = [node_procs(CONTROLLER_MOD, *ros_args(config), name="controller"),
             node_procs(TRAJECTORY_MOD, *ros_args(config), name="trajectory"),
             node_procs(PLANT_MOD, *ros_args(config), name="plant")]   # real time: timers run
    for name in ("robust_adaptive_controller", "trajectory_publisher", "piezo_plant"):
        ros_probe.wait_for_node(name)
        # answering a service means it is spinning: the 2 s are the exit's, not a slow start's
        ros_probe.get_parameters(f"/{name}", ["use_sim_time"])
    for p in procs:
        p.send(sig)
    for p in procs:
        code, seconds = p.wait_stopped()
        assert code == 0, (p.name, p.stderr())
        assert seconds <= 2.0, (p.name, seconds)
        assert "Traceback" not in p.stderr(), p.name


@pytest.mark.real_processes
def test_the_composed_process_exits_0_within_2_s_of_the_signal(config, node_procs, ros_probe):
    p = node_procs(COMPOSED_MOD, *ros_args(config), name="piezo_loop")   # real time: timers run
    for name in ("robust_adaptive_controller", "trajectory_publisher", "piezo_plant"):
        ros_probe.wait_for_node(name)
        ros_probe.get_parameters(f"/{name}", ["use_sim_time"])
    p.send(signal.SIGINT)
    code, seconds = p.wait_stopped()
    assert code == 0, p.stderr()
    assert seconds <= 2.0, seconds
    assert "Traceback" not in p.stderr()
    # the plant's exit report under its own name: the process holds three nodes
    assert "[piezo_plant]: timer:" in p.stderr()


def test_the_launch_file_compiles(tmp_path):
    py_compile.compile(os.path.join(ROOT, "launch", "closed_loop.launch.py"),
                       cfile=str(tmp_path / "launch.pyc"), doraise=True)


def _launch(monkeypatch, **arguments):
    """``(declared arguments, actions)`` closed_loop.launch.py makes for ``arguments``, with
    stand-ins for the launch packages (not installable here): each action is the dict of its
    keyword arguments and its type (``"action"``), a substitution default is performed."""
    import importlib.util
    import sys
    import types
    fake = {m: types.ModuleType(m) for m in (
        "launch", "launch.actions", "launch.event_handlers", "launch.substitutions",
        "launch_ros", "launch_ros.actions", "ament_index_python", "ament_index_python.packages")}

    def action(kind):
        return lambda **kw: dict(kw, action=kind)
    fake["launch"].LaunchDescription = list
    fake["launch.actions"].DeclareLaunchArgument = lambda name, **kw: (name, kw)
    fake["launch.actions"].OpaqueFunction = lambda function: function
    fake["launch.actions"].Shutdown = action("Shutdown")
    fake["launch.actions"].RegisterEventHandler = lambda handler: dict(
        handler, action="RegisterEventHandler")
    fake["launch.event_handlers"].OnShutdown = action("OnShutdown")
    fake["launch.substitutions"].LaunchConfiguration = lambda name: types.SimpleNamespace(
        perform=lambda context: context[name])
    fake["launch_ros.actions"].Node = action("Node")
    fake["ament_index_python.packages"].get_package_share_directory = lambda pkg: ROOT
    for name, mod in fake.items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location(
        "closed_loop_launch", os.path.join(ROOT, "launch", "closed_loop.launch.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    declared = mod.generate_launch_description()
    context = dict(arguments)
    for name, kw in declared[:-1]:   # in order, as launch does: a default may name another
        default = kw["default_value"]
        value = context.setdefault(
            name, default.perform(context) if hasattr(default, "perform") else default)
        assert kw.get("choices") is None or value in kw["choices"], (name, value)
    return dict(declared[:-1]), declared[-1](context)


def _launch_nodes(monkeypatch, **arguments):
    return [a for a in _launch(monkeypatch, **arguments)[1] if a["action"] == "Node"]


def test_the_launch_file_starts_the_three_nodes_or_one_composed_process(monkeypatch):
    from piezo_sim.graph.commands import lockstep_params
    nodes = _launch_nodes(monkeypatch, namespace="x", lockstep="true", steps="1506")
    assert [n["executable"] for n in nodes] == [names.PLANT, names.TRAJECTORY, names.CONTROLLER]
    lp = lockstep_params(1506)
    lp[names.PLANT]["exit_when_done"] = True      # a finite run ends by itself
    for n in nodes:
        assert n["namespace"] == "x" and n["remappings"] == [(names.CLOCK, "/x/clock")]
        assert n["parameters"][1] == dict({"use_sim_time": True}, **lp[n["executable"]])
    (one,) = _launch_nodes(monkeypatch, namespace="x", lockstep="true", steps="1506",
                           composed="true")
    assert one["executable"] == names.COMPOSED
    assert one["remappings"] == [(names.CLOCK, "/x/clock")]
    params_file, own, common = one["parameters"]
    assert common == {"use_sim_time": True}
    with open(own, encoding="utf-8") as fh:   # each node's own section
        assert yaml.safe_load(fh) == {f"/**/{name}": {"ros__parameters": values}
                                      for name, values in lp.items()}
    os.unlink(own)


def test_the_launch_ends_when_the_plant_ends(monkeypatch):
    # steps > 0: the plant ends when done (exit_when_done), and its exit shuts the launch down;
    # steps = 0 runs until Ctrl-C; the other nodes' exits do not end the launch
    for composed in ("false", "true"):
        nodes = _launch_nodes(monkeypatch, lockstep="true", steps="1506", composed=composed)
        assert nodes[0]["on_exit"]["action"] == "Shutdown"
        assert all("on_exit" not in n for n in nodes[1:])
        if composed == "true":
            os.unlink(nodes[0]["parameters"][1])
    for lockstep in ("true", "false"):
        for steps, ends in (("1506", True), ("0", False)):
            plant = _launch_nodes(monkeypatch, lockstep=lockstep, steps=steps)[0]
            assert plant["parameters"][1]["exit_when_done"] is ends
            assert plant["parameters"][1]["steps"] == int(steps)


def test_the_launch_arguments_declare_their_choices(monkeypatch):
    declared, _ = _launch(monkeypatch)
    for flag in ("lockstep", "use_sim_time", "composed"):
        assert declared[flag]["choices"] == ["true", "false"], flag
    for lockstep in ("true", "false"):   # use_sim_time follows lockstep unless given
        (plant, *_) = _launch_nodes(monkeypatch, lockstep=lockstep)
        assert plant["parameters"][1]["use_sim_time"] is (lockstep == "true")
    plant = _launch_nodes(monkeypatch, lockstep="false", use_sim_time="true")[0]
    assert plant["parameters"][1]["use_sim_time"] is True
    with pytest.raises(AssertionError):   # launch refuses a value outside the choices
        _launch(monkeypatch, lockstep="yes")


def test_the_composed_launch_removes_its_params_file_on_shutdown(monkeypatch):
    _, actions = _launch(monkeypatch, lockstep="true", steps="10", composed="true")
    (node,) = [a for a in actions if a["action"] == "Node"]
    (handler,) = [a for a in actions if a["action"] == "RegisterEventHandler"]
    own = node["parameters"][1]
    assert os.path.exists(own) and os.path.basename(own).startswith("piezo_loop_")
    for fn in handler["on_shutdown"]:     # OpaqueFunction stand-in: the function itself
        fn({})
    assert not os.path.exists(own)
    for fn in handler["on_shutdown"]:     # a second shutdown event is no error
        fn({})


def test_trajectory_restart_starts_again_from_the_current_time(config, node_procs, ros_probe):
    from rosgraph_msgs.msg import Clock
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory
    node_procs(TRAJECTORY_MOD, *ros_args(config, sim=True), name="trajectory")
    got = []
    sub = ros_probe.node.create_subscription(JointTrajectory, SETPOINT, got.append, 10)
    pub = ros_probe.node.create_publisher(Clock, names.CLOCK, 10)
    ros_probe.spin_until(lambda: sub.get_publisher_count() >= 1
                         and pub.get_subscription_count() >= 1,   # its own (time source detached)
                         what="the trajectory publisher")

    def tick(t_ns):
        m = Clock()
        m.clock.sec, m.clock.nanosec = divmod(t_ns, 1_000_000_000)

        def answered():   # the same tick again until its point is here (matching may lag)
            pub.publish(m)
            ros_probe.spin_for(0.05)
            return any((p.header.stamp.sec, p.header.stamp.nanosec) == divmod(t_ns, 10**9)
                       for p in got)
        ros_probe.spin_until(answered, what=f"the setpoint for {t_ns} ns")
        return got[-1].points[0].positions[0], got[-1].points[0].velocities[0]

    # Fig. 3: dwell 0.1 s at 5 um, 51 ms up, dwell 0.2 s at 35 um (0.151 .. 0.351 s)
    assert tick(300_000_000) == (35e-6, 0.0)
    assert ros_probe.call(Trigger, RESTART, Trigger.Request()).success
    assert tick(300_400_000) == (5e-6, 0.0)           # 0.4 ms into the restarted trajectory
    stamp = got[-1].header.stamp
    assert (stamp.sec, stamp.nanosec) == (0, 300_400_000)   # stamped with the clock


class ClockDriver:
    """Drives a sim-time trajectory publisher: publishes /clock, collects its setpoint
    messages (``got``)."""

    def __init__(self, probe):
        from rosgraph_msgs.msg import Clock
        from trajectory_msgs.msg import JointTrajectory
        self.probe, self.Clock, self.got = probe, Clock, []
        sub = probe.node.create_subscription(JointTrajectory, SETPOINT, self.got.append, 100)
        self.pub = probe.node.create_publisher(Clock, names.CLOCK, 10)
        probe.spin_until(lambda: sub.get_publisher_count() >= 1
                         and self.pub.get_subscription_count() >= 1,
                         what="the trajectory publisher")

    def clock(self, t_ns):
        m = self.Clock()
        m.clock.sec, m.clock.nanosec = divmod(t_ns, 1_000_000_000)
        self.pub.publish(m)

    @staticmethod
    def points(msgs):
        """(time, point) of every point: header.stamp + time_from_start."""
        def ns(t):
            return t.sec * 1_000_000_000 + t.nanosec
        return [(ns(m.header.stamp) + ns(p.time_from_start), p) for m in msgs for p in m.points]

    def first_window(self, t0):
        """/clock = t0 until a window came (the first tick may be lost while the reader
        matches: sent again, it is a repeated tick, which sends the same window); then the
        windows of ticks still in flight."""
        def came():
            self.clock(t0)
            self.probe.spin_for(0.5)
            return len(self.got) >= 1
        self.probe.spin_until(came, what="the first window")
        self.probe.spin_for(0.5)

    def after(self, t_ns, n):
        """/clock = t_ns; the times and points of the one message it sends (n points)."""
        got, start = self.got, len(self.got)
        self.clock(t_ns)
        self.probe.spin_until(lambda: len(got) >= start + 1, timeout=5.0,
                              what=f"the message after /clock = {t_ns} ns")
        self.probe.spin_for(0.1)
        assert len(got) == start + 1 and len(got[start].points) == n
        return [t for t, _ in self.points(got[start:])], got[start].points


def test_trajectory_lead_samples_sends_the_points_ahead_of_the_clock(config, node_procs,
                                                                   ros_probe):
    """lead_samples = 3: the first tick sends its point and the next three, in one message; a
    tick on the 1/fs grid sends the one new point; a repeated tick (the plant's resent sample 0)
    sends the window again; an off-grid tick its own point and a new window; ~/restart starts
    the new trajectory at the first point not yet out. Each point is Trajectory.sample at its
    time (header.stamp + time_from_start)."""
    from std_srvs.srv import Trigger
    node_procs(TRAJECTORY_MOD, *ros_args(config, "lead_samples:=3", sim=True), name="trajectory")
    drv = ClockDriver(ros_probe)
    traj = TRAJECTORY.build(load_schema_values(TRAJECTORY, config))
    T = PERIOD_NS
    t0 = 120_000_000      # in the first move (0.1 .. 0.151 s): every point differs
    drv.first_window(t0)
    assert all([t for t, _ in drv.points([m])] == [t0, t0 + T, t0 + 2 * T, t0 + 3 * T]
               for m in drv.got)
    assert drv.after(t0 + T, 1)[0] == [t0 + 4 * T]               # on the grid: one new point
    assert drv.after(t0 + T, 4)[0] == [t0 + T + j * T for j in range(4)]      # repeated
    off = t0 + 2 * T + 123
    assert drv.after(off, 4)[0] == [off + j * T for j in range(4)]            # off the grid
    for t, pt in drv.points(drv.got):
        assert (pt.positions[0], pt.velocities[0], pt.accelerations[0]) == \
            traj.sample(seconds(t))
    # ~/restart: the points already out stay; the new trajectory starts at the first one not
    # out yet (off + 4T), so that point is sample(0) and the next one sample(T)
    assert ros_probe.call(Trigger, RESTART, Trigger.Request()).success
    stamps, new = drv.after(off + T, 1)
    assert stamps == [off + 4 * T]
    assert new[0].positions[0] == traj.sample(seconds(T))[0] == 5e-6


def test_trajectory_points_per_message_sends_the_lead_in_batches(config, node_procs,
                                                                  ros_probe):
    """lead_samples = 4, points_per_message = 3: the first tick's five points in one message;
    then nothing for two ticks and the three new points on the third (timebase.lead_stamps)."""
    node_procs(TRAJECTORY_MOD, *ros_args(config, "lead_samples:=4", "points_per_message:=3",
                                         sim=True), name="trajectory")
    drv = ClockDriver(ros_probe)
    T = PERIOD_NS
    t0 = 120_000_000
    drv.first_window(t0)
    assert all([t for t, _ in drv.points([m])] == [t0 + j * T for j in range(5)]
               for m in drv.got)
    n = len(drv.got)
    for k in (1, 2):
        drv.clock(t0 + k * T)
    ros_probe.spin_for(0.3)
    assert len(drv.got) == n                           # two ticks: only 5 T, 6 T owed
    assert drv.after(t0 + 3 * T, 3)[0] == [t0 + 5 * T, t0 + 6 * T, t0 + 7 * T]


def test_a_lockstep_plant_waits_for_its_lockstep_wait_for_topic(config, node_procs, ros_probe):
    """The probe plays controller and trajectory for a lockstep plant told to wait for
    /observer/ready: with the loop connected and the flag false, no sample goes out; once the
    flag is true the run goes from sample 0."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Bool, Float64
    from trajectory_msgs.msg import JointTrajectory
    from piezo_control.ros.qos import latched_qos
    steps = 5
    node = ros_probe.node
    ready = node.create_publisher(Bool, "/observer/ready", latched_qos())
    ready.publish(Bool(data=False))
    plant = node_procs(PLANT_MOD, *ros_args(config, "lockstep:=true", f"steps:={steps}",
                                            "lockstep_wait_for:=observer/ready", sim=True),
                       name="plant")
    durable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    seen, done = [], []
    pub_v = node.create_publisher(Float64, names.topic("", names.VOLTAGE), 10)

    def on_position(m):     # the controller: one answer per sample
        seen.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec) // PERIOD_NS)
        pub_v.publish(Float64(data=10.0))
    sub = node.create_subscription(JointState, names.topic("", names.POSITION), on_position,
                                   durable)
    node.create_subscription(Bool, names.node_topic("", names.PLANT, names.DONE),
                             lambda m: done.append(m.data), latched_qos())
    node.create_subscription(Clock, names.CLOCK, lambda m: None, 10)
    node.create_subscription(JointTrajectory, SETPOINT, lambda m: None, 10)
    node.create_publisher(JointTrajectory, SETPOINT, 10)   # the loop must look complete
    ros_probe.spin_until(lambda: sub.get_publisher_count() >= 1
                         and pub_v.get_subscription_count() >= 1
                         and ready.get_subscription_count() >= 1, what="the plant", timeout=30)
    ros_probe.spin_for(1.5)   # 3x the plant's own settle time (0.5 s once the loop is connected)
    assert seen == [] and done == [False], (seen, done)
    ready.publish(Bool(data=True))
    ros_probe.spin_until(lambda: True in done, timeout=60, what="the plant's run to finish")
    assert sorted(set(seen)) == list(range(steps))
    assert plant.alive()
    code, _ = plant.stop()
    assert code == 0 and "Traceback" not in plant.stderr(), plant.stderr()


def test_a_bad_lockstep_wait_for_is_one_line_and_exit_2(config, node_procs):
    plant = node_procs(PLANT_MOD, *ros_args(config, "lockstep:=true",
                                            "lockstep_wait_for:=9 not a topic", sim=True),
                       name="plant")
    assert plant.wait_exit(30) == 2
    lines = plant.stderr().strip().splitlines()
    assert "Traceback" not in plant.stderr()
    assert len(lines) == 1 and "invalid parameter lockstep_wait_for='9 not a topic'" in lines[0]


def test_plant_reset_goes_back_to_rest(config, node_procs, ros_probe):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    from std_srvs.srv import Trigger
    # real time at 50 Hz: the one sample at rest must not be lost, and ~/ground_truth keeps
    # 100 samples (2 s here) for a reader that a busy machine stalls
    node_procs(PLANT_MOD, *ros_args(config, "fs:=50.0"), name="plant")
    truth = []
    sub = ros_probe.node.create_subscription(
        JointState, names.node_topic("", names.PLANT, names.GROUND_TRUTH),
        lambda m: truth.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                                dict(zip(m.name, m.position)))), 1000)
    pub = ros_probe.node.create_publisher(Float64, names.topic("", names.VOLTAGE), 10)
    ros_probe.spin_until(lambda: sub.get_publisher_count() >= 1
                         and pub.get_subscription_count() >= 1, what="the plant")

    def drive_until(pred, what):
        def ok():
            pub.publish(Float64(data=60.0))
            return bool(truth) and pred(truth[-1][1])
        ros_probe.spin_until(ok, what=what)

    drive_until(lambda g: g["x"] > 10e-6, "the stage to move")     # 60 V ~ 25 um
    n = len(truth)
    reset = names.node_topic("", names.PLANT, names.RESET)
    assert ros_probe.call(Trigger, reset, Trigger.Request()).success
    ros_probe.spin_until(lambda: len(truth) > n + 10, what="samples after the reset")
    after = [g for _, g in truth[n:]]
    rest = [g for g in after if g["x"] == 0.0 and g["x_dot"] == 0.0 and g["v_amp"] == 0.0
            and g["v_h"] == 0.0]
    assert rest, "no sample at rest after ~/reset"
    stamps = [t for t, _ in truth]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))   # time goes on


def test_the_plant_times_the_commands_that_answer_its_samples(config, node_procs, ros_probe):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    node_procs(PLANT_MOD, *ros_args(config, "fs:=100.0", "command_timeout:=60.0",
                                    "diagnostics_period:=0.1"), name="plant")
    diag = {}

    def on_diag(m):
        for st_ in m.status:
            if st_.name.startswith("piezo_plant"):
                diag.update({kv.key: kv.value for kv in st_.values})
    ros_probe.node.create_subscription(DiagnosticArray, names.DIAGNOSTICS, on_diag, 100)
    pub = ros_probe.node.create_publisher(Float64, names.topic("", names.VOLTAGE), 10)
    answer = [True]
    got = []

    def on_position(m):
        got.append(m)
        if answer[0]:
            pub.publish(Float64(data=10.0))      # the answer, at once
    sub = ros_probe.node.create_subscription(JointState, names.topic("", names.POSITION),
                                             on_position, 100)
    ros_probe.spin_until(lambda: sub.get_publisher_count() >= 1
                         and pub.get_subscription_count() >= 1, what="the plant")
    ros_probe.spin_until(lambda: int(diag.get("commands_before_next_sample", 0)) >= 30,
                         what="30 answered samples")
    p50, p99, top = (float(diag[f"command_latency_{k}_us"]) for k in ("p50", "p99", "max"))
    # (percentiles are the upper edges of 10 us bins: within one bin above the maximum)
    assert 0.0 < p50 <= p99 <= top + 10.0 and top > 0.0
    print(f"plant-side command latency at 100 Hz: p50 {p50:.0f} us, p99 {p99:.0f} us, "
          f"max {top:.0f} us")
    missed = int(diag["samples_without_command"])
    answer[0] = False                            # 20 samples nobody answers
    n = len(got)
    ros_probe.spin_until(lambda: len(got) >= n + 20, what="20 unanswered samples")
    ros_probe.spin_until(lambda: int(diag["samples_without_command"]) >= missed + 19,
                         what="the unanswered samples counted")


def test_a_command_timeout_ramps_the_plant_to_the_safe_voltage(config, node_procs, ros_probe):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    # command_timeout 20 ms, 1000 V/s; 250 Hz so that the probe sees every sample
    node_procs(PLANT_MOD, *ros_args(config, "fs:=250.0", "ground_truth_publish_rate:=250.0"),
               name="plant")
    truth = []
    sub = ros_probe.node.create_subscription(
        JointState, names.node_topic("", names.PLANT, names.GROUND_TRUTH),
        lambda m: truth.append(dict(zip(m.name, m.position),
                                    t=m.header.stamp.sec + m.header.stamp.nanosec * 1e-9)), 1000)
    pub = ros_probe.node.create_publisher(Float64, names.topic("", names.VOLTAGE), 10)
    ros_probe.spin_until(lambda: sub.get_publisher_count() >= 1
                         and pub.get_subscription_count() >= 1, what="the plant")

    def commanded():
        pub.publish(Float64(data=60.0))
        return bool(truth) and abs(truth[-1]["v_cmd"] - 60.0) < 0.01
    ros_probe.spin_until(commanded, what="60 V applied")
    n = len(truth)                                       # the "controller" dies here
    ros_probe.spin_until(lambda: len(truth) > n and abs(truth[-1]["v_cmd"]) < 0.01,
                         what="the ramp down to 0 V")
    g = truth[n - 1:]
    lsb = 140.0 / 65535
    # a ramp of 1000 V/s (4 V per 4 ms sample, plus one D/A step), never a jump; samples lie
    # whole periods apart (a tick the timer missed is integrated, not skipped)
    for a, b in zip(g, g[1:]):
        periods = round((b["t"] - a["t"]) / 4e-3)
        assert periods >= 1
        assert a["v_cmd"] - b["v_cmd"] <= periods * 4.0 + lsb + 1e-9
    assert g[-1]["t"] - g[0]["t"] >= 0.06 - 1e-6         # 60 V at 1000 V/s: 60 ms at least


# --- real time ---------------------------------------------------------------------------------

def test_the_real_time_loop_runs_in_the_controllers_process_and_every_node_exits_0(
        config, ros_domain, tmp_path):
    r = run_graph(config, [Axis()], lockstep=False, duration=1.0, progress=False,
                  env=node_env(ros_domain), log_dir=str(tmp_path))[0]
    assert r.exit_codes == {"trajectory_publisher": 0, "robust_adaptive_controller": 0}
    # every sample from the loop's ~/samples, the true position at each (the sim driver's)
    assert len(r.x_true) >= 100 and np.all(np.isfinite(r.x_true))
    assert np.all(np.diff(r.t_ns) > 0) and np.all((r.t_ns - r.t_ns[0]) % 400_000 == 0)
    assert np.all(np.isfinite(r.v_in)) and np.all(r.v_in <= 120.0) and np.all(r.v_in >= -20.0)
    # the run starts at its first knot, as lockstep's (x_d 5 um, at rest): the knots reached the
    # controller before it, not a ramp from the controller's hold after it
    assert (r.x_d[0], r.x_d_dot[0]) == (5e-6, 0.0)
    m = r.metrics
    assert m["x_source"] == "ground_truth" and 0.0 < m["grid_sampled"] <= 1.0
    assert m["ticks"] >= len(r.x_true) and m["late_p50_us"] <= m["late_max_us"]
    ctrl = r.diagnostics["robust_adaptive_controller"]
    assert ctrl["stage_driver"] == "sim" and ctrl["driver_errors"] == "0"


@pytest.mark.parametrize("argv, says", [
    (["--realtime", "--joints", "x"], "two or more distinct names"),
    (["--realtime", "--joints", "x,x"], "two or more distinct names"),
    (["--joints", "x,y"], "several joints need the real-time loop"),
    (["--realtime", "--over-topics", "--joints", "x,y"], "several joints need the real-time loop"),
])
def test_joints_that_cannot_run_are_one_line_and_exit_2(argv, says, capsys):
    from piezo_sim.graph.runner import main
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert says in err and err.count("\n") == 1, err


def test_one_loop_of_three_joints_records_every_sample_of_every_joint_in_one_bag(
        config, ros_domain, tmp_path):
    # --realtime --joints x,y,z --record: one controller, one loop, one recorder, one bag
    from piezo_control.analysis import analyze
    from piezo_sim.graph.runner import _analyse
    rec = str(tmp_path / "rec")
    results = run_graph(config, [Axis(joints=("x", "y", "z"))], lockstep=False, duration=0.8,
                        record=rec, progress=False, env=node_env(ros_domain),
                        log_dir=str(tmp_path / "logs"))
    assert [r.joint for r in results] == ["x", "y", "z"]
    for r in results:
        assert r.exit_codes == {"trajectory_publisher": 0, "robust_adaptive_controller": 0,
                                "recorder": 0}, r.exit_codes
    # one loop: the same ticks for every joint, each with its true position
    assert all(np.array_equal(r.t_ns, results[0].t_ns) for r in results)
    assert len(results[0].t_ns) >= 100 and np.all(np.isfinite(
        np.concatenate([r.x_true for r in results])))
    # every sample the runner took from ~/samples is in the bag, the same, for every joint: the
    # bag's analysis starts where the runner's does (the restart's ~/origin)
    datas = analyze.load_joints(os.path.join(rec, "bag"))
    assert list(datas) == ["x", "y", "z"]
    for r in results:
        d = datas[r.joint]
        n = len(r.t_ns)
        assert np.array_equal(d.t_ns[:n], r.t_ns), r.joint
        assert np.array_equal(d.x[:n], r.x_true) and np.array_equal(d.x_d[:n], r.x_d)
    # the runner's ~/restart was the run's only start (autostart false): every setpoint message
    # of the bag is the one trajectory from the one origin (its knots START_LEAD_S after it,
    # so that they reach the controller before their first point), no jump to a restarted run
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from bench.replay import last_origin_ns
    from piezo_control.core.timebase import stamp_ns
    from piezo_sim.graph.runner import START_LEAD_S
    bag = os.path.join(rec, "bag")
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == "/setpoint"]
        starts = {stamp_ns(store.deserialize_cdr(raw, c.msgtype).header.stamp)
                  for c, _, raw in reader.messages(connections=conns)}
    assert starts == {last_origin_ns(bag) + round(START_LEAD_S * 1e9)}
    assert _analyse(rec, results) == 0
    doc = yaml.safe_load(open(os.path.join(rec, "analysis", "metrics.json")))
    assert sorted(doc["joints"]) == ["x", "y", "z"] and doc["xy"]["samples"] > 0
    assert os.path.isfile(os.path.join(rec, "analysis", "y", "metrics.json"))


def test_the_real_time_graph_over_topics_runs_and_every_node_exits_0(config, ros_domain,
                                                                     tmp_path):
    r = run_graph(config, [Axis()], lockstep=False, duration=1.0, progress=False,
                  env=node_env(ros_domain), log_dir=str(tmp_path), loop=False)[0]
    assert r.exit_codes == {"piezo_plant": 0, "trajectory_publisher": 0,
                            "robust_adaptive_controller": 0}
    assert len(r.x_true) >= 100     # ~2500 in 1 s at 2.5 kHz; a loaded machine stalls the timer
    assert np.all(np.isfinite(r.v_in)) and np.all(r.v_in <= 120.0) and np.all(r.v_in >= -20.0)
    plant = r.diagnostics.get("piezo_plant", {})
    print("real-time plant timer:", {k: plant.get(k) for k in
                                     ("rate_hz", "samples", "deadline_misses", "max_interval_s")},
          "max error in motion (um):", r.metrics["max_abs_error_motion_m"] * 1e6)


HUNG_TEARDOWN = """
import sys, threading, time
from rclpy.node import Node
from piezo_control.ros.process import main

class Stuck(Node):
    def __init__(self, **kw):
        super().__init__("stuck_node", **kw)
        self.create_timer(0.05, lambda: None)
    def destroy_node(self):          # the middleware's teardown that never returns
        time.sleep(60)

sys.exit(main(Stuck, "stuck_node", ["stuck_node"], teardown_timeout=0.5,
              until=lambda node: True))
"""


def test_a_teardown_that_hangs_ends_with_the_nodes_code_and_one_line(ros_domain):
    # Fast DDS has blocked a node's destroy_node() for over 10 s at exit (a service's
    # destruction), and the graph runner then killed it (-9): a node with nothing to save
    # (teardown_timeout) exits with its own code after the timeout instead
    import subprocess
    import sys
    import time
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-c", HUNG_TEARDOWN], env=node_env(ros_domain),
                       capture_output=True, text=True, timeout=60)
    took = time.monotonic() - t0
    assert p.returncode == 0, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if "teardown did not return" in ln]
    assert lines == ["stuck_node: the middleware's teardown did not return within 0.5 s; "
                     "exiting without it (the node's work is done)"], p.stderr
    assert took < 30.0, took                 # not the 60 s of the stuck teardown


def test_the_nodes_with_nothing_to_save_guard_their_teardown_and_the_others_do_not():
    # the controller (a stage to leave safe), the recorder (a bag to close) and identify (a
    # file to write) must finish their teardown, however long it takes
    import inspect

    from piezo_control.nodes import controller, identify, recorder, trajectory
    from piezo_sim.nodes import composed, plant
    for mod in (trajectory, plant):
        assert "teardown_timeout=TEARDOWN_S" in inspect.getsource(mod.main), mod.__name__
    for mod in (controller, identify, recorder, composed):
        assert "teardown_timeout" not in inspect.getsource(mod.main), mod.__name__

"""``ros2 launch`` of the package's launch files through a colcon install space and the real
Jazzy CLI: every argument of every launch file, a finite run ending by itself, Ctrl-C in a
terminal, and (``test/launch/closed_loop_cli.launch.py``, a launch_testing test run by
``launch_test``) ``ros2 node``/``topic``/``param``/``service`` against the running loop.

Lockstep and ``ros2 topic echo --once /ns/position`` (no type): it failed 1 in 5 with "does not
appear to be published yet", and ``ros2 topic info`` once said "Unknown topic" of a listed
topic. That is ros2cli's: without a daemon (or with one that has just started) its node
looks at the graph after ``--spin-time`` (0.5 s), and discovery of a new participant is slow
when the cores are busy: measured here (a new rclpy node until ``/ns/position`` is in its
graph, 10 tries each), real time max 0.38 s, lockstep max 2.1 s (2 of 10 over 0.5 s), and real
time beside three CPU-bound processes max 2.2 s (3 of 10): the loop's CPU, not its QoS. A type
on the command line (``ros2 topic echo --once /ns/position sensor_msgs/msg/JointState``), a
longer ``--spin-time`` or a running daemon avoids it.
"""

import os
import re
import signal
import subprocess
import time

import pytest

from conftest import NO_ROS2, ROOT, ROS2, allocate_domain

pytestmark = pytest.mark.skipif(ROS2 is None, reason=NO_ROS2)
LAUNCH_TEST = os.path.join(os.path.dirname(ROS2 or ""), "launch_test")
CLI_TEST = os.path.join(ROOT, "test", "launch", "closed_loop_cli.launch.py")
NODES = ("piezo_plant", "trajectory_publisher", "robust_adaptive_controller")
# the arguments each run below gives closed_loop.launch.py (every declared one must be here)
CLI_RUN = {"namespace": "cli", "params_file": None}       # the launch_testing test
FINITE_RUNS = ({"namespace": "a", "lockstep": "true", "steps": "300", "enclaves": "true"},
               {"composed": "true", "lockstep": "true", "use_sim_time": "true", "steps": "300"})
# the real-time loop, Ctrl-C'd: one joint, and one controller and one loop for x, y, z
LOOP_RUNS = ({"stage_driver": "sim", "namespace": "rt"},
             {"stage_driver": "sim", "namespace": "rt3", "joints": "x,y,z"})


@pytest.fixture(scope="module")
def slow_params(tmp_path_factory):
    """config/paper.yaml at 100 Hz: a real-time loop that leaves the CLI's commands some CPU
    (the parameters tied to the rate follow it)."""
    text = open(os.path.join(ROOT, "config", "paper.yaml"), encoding="utf-8").read()
    for old, new in (("fs: 2500.0", "fs: 100.0"), ("max_adaptation_step: 0.0008",
                                                   "max_adaptation_step: 0.0"),
                     ("sensor_timeout: 0.004", "sensor_timeout: 0.05")):
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path_factory.mktemp("params") / "slow.yaml"
    path.write_text(text)
    return str(path)


def _ended(p, head: list) -> str:
    """What a ``ros2 launch`` that was told to stop printed, once it has ended (killed, with an
    AssertionError, if it does not within 60 s)."""
    try:
        return "".join(head) + p.communicate(timeout=60)[0]
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        raise AssertionError("ros2 launch did not end:\n" + "".join(head) +
                             p.communicate()[0]) from None


def _args(run: dict) -> list:
    return [f"{k}:={v}" for k, v in run.items()]


def test_the_loop_through_ros2_node_topic_param_and_service(colcon_workspace, ros_domain,
                                                            slow_params):
    run = dict(CLI_RUN, params_file=slow_params)
    done = subprocess.run([LAUNCH_TEST, CLI_TEST, *_args(run)],
                          env=colcon_workspace.ros_env(ros_domain), capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-6000:]


def test_every_launch_argument_is_run_and_a_finite_run_ends_by_itself(colcon_workspace,
                                                                      ros_domain):
    env = colcon_workspace.ros_env(ros_domain)
    shown = subprocess.run([ROS2, "launch", "piezo_control", "closed_loop.launch.py",
                            "--show-args"], env=env, capture_output=True, text=True,
                           timeout=60).stdout
    declared = set(re.findall(r"^    '(\w+)':", shown, re.M))
    assert "namespace" in declared, shown
    assert declared == set(CLI_RUN).union(*FINITE_RUNS, *LOOP_RUNS), (
        "a launch argument no test runs (or one that is gone):", declared)
    runs = [subprocess.Popen([ROS2, "launch", "piezo_control", "closed_loop.launch.py",
                              *_args(run)], env=colcon_workspace.ros_env(domain),
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            for run, domain in zip(FINITE_RUNS, (ros_domain, allocate_domain()))]
    for run, p in zip(FINITE_RUNS, runs):
        out = p.communicate(timeout=180)[0]
        assert p.returncode == 0, (run, out)
        assert "300 samples done" in out, (run, out)
        assert "process has died" not in out, (run, out)


def test_ctrl_c_in_a_terminal_ends_every_node_with_0_and_they_leave_the_graph(
        colcon_workspace, ros_domain, slow_params):
    # a terminal's Ctrl-C: SIGINT to the whole process group, then launch's own SIGINT to each
    # node; a second Ctrl-C and a SIGTERM to each node on top, 30 ms apart, inside the window
    # where a second signal (10-100 ms after the first) killed a node with -2: all three
    # nodes of each of 4 tries like this before the fix, 4 of 8 plain Ctrl-Cs in the issue.
    # Waiting for the "ready" lines is not enough: a SIGINT right after them still found
    # ros2 launch itself busy (a KeyboardInterrupt traceback in launch, which then hung, 1 of
    # 6 tries): launch's, so the test waits as a user reading the lines does
    env = colcon_workspace.ros_env(ros_domain)
    p = subprocess.Popen([ROS2, "launch", "piezo_control", "closed_loop.launch.py",
                          f"params_file:={slow_params}"], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        head, ready = [], 0
        for line in p.stdout:
            head.append(line)
            ready += "]: ready:" in line
            if ready == len(NODES):
                break
        assert ready == len(NODES), "".join(head)
        pids = [int(x) for x in re.findall(r"process started with pid \[(\d+)\]", "".join(head))]
        time.sleep(1.0)     # a user reads the lines first
        os.killpg(p.pid, signal.SIGINT)
        for then in ("group", "nodes"):
            time.sleep(0.03)
            try:
                if then == "group":
                    os.killpg(p.pid, signal.SIGINT)
                else:
                    for pid in pids:
                        os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        out = _ended(p, head)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 0, out
    assert "process has died" not in out, out
    assert out.count("process has finished cleanly") == len(NODES), out
    listed = subprocess.run([ROS2, "node", "list", "--no-daemon", "--spin-time", "1"], env=env,
                            capture_output=True, text=True, timeout=60).stdout
    assert not [n for n in NODES if n in listed], listed


@pytest.mark.parametrize("run", LOOP_RUNS, ids=("one joint", "x,y,z"))
def test_the_real_time_loop_launched_and_ctrl_c_leaves_the_stage_at_the_safe_voltage(
        colcon_workspace, ros_domain, run):
    # stage_driver: the controller runs the loop (in a process of its own, in the launch's
    # process group: the terminal's SIGINT reaches it too, and it must leave the stopping to
    # the controller), beside the trajectory publisher; no plant node
    env = colcon_workspace.ros_env(ros_domain)
    many = "joints" in run
    p = subprocess.Popen([ROS2, "launch", "piezo_control", "closed_loop.launch.py",
                          *_args(run)], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        head = []
        ready = ("ready: joints ['x', 'y', 'z'], real-time loop" if many else
                 "ready: joint 'piezo', real-time loop, stage driver 'sim'")
        for line in p.stdout:
            head.append(line)
            if ready in line:
                break
        echo = subprocess.run([ROS2, "topic", "echo", "--once", f"/{run['namespace']}/position",
                               "sensor_msgs/msg/JointState"], env=env, capture_output=True,
                              text=True, timeout=60)
        assert "position:" in echo.stdout, echo.stdout + echo.stderr + "".join(head)
        if many:    # one JointState of the three joints, from the one loop
            assert "- x\n- y\n- z" in echo.stdout, echo.stdout
        time.sleep(1.0)
        os.killpg(p.pid, signal.SIGINT)
        out = _ended(p, head)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 0, out
    assert "process has died" not in out and "Traceback" not in out, out
    assert out.count("process has finished cleanly") == 2, out
    assert ("stage left at x 0 V, y 0 V, z 0 V" if many else "stage left at 0 V") in out, out

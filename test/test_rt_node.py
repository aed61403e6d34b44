"""The real-time loop in the controller node (``stage_driver``): a lab's driver found by its
entry-point name (the one ``doc/realtime.md`` shows, loaded as written there), a driver that
fails leading to the safe state with the process alive and ``/diagnostics`` at ERROR, the ROS
side's setpoints, gains and enable reaching the loop, the sim driver's parameters from the
params file's plant section, and SIGINT leaving the stage at the safe voltage. Behaviour only:
nothing here is timed."""

import os
import re
import signal
import textwrap

import pytest

from conftest import ROOT, Diagnostics
from test_safety import CTRL, assert_clean_exit, controller

DOC = os.path.join(ROOT, "doc", "realtime.md")
LOOP_MOD = "piezo_control.nodes.controller"


def lab_driver_source() -> str:
    text = open(DOC, encoding="utf-8").read()
    block = re.search(r"<!-- lab-driver -->\n```python\n(.*?)```\n<!-- /lab-driver -->", text,
                      re.S)
    assert block, "doc/realtime.md lost its lab-driver example"
    return block.group(1)


def install_lab_package(tmp_path, source: str, name: str = "my_daq") -> str:
    """A package outside this one, as ``pip install`` leaves it: ``my_lab/daq.py`` and a
    dist-info whose entry point names it in ``piezo_control.stage_drivers``."""
    site = tmp_path / "site"
    (site / "my_lab").mkdir(parents=True)
    (site / "my_lab" / "__init__.py").write_text("")
    (site / "my_lab" / "daq.py").write_text(source)
    info = site / "my_lab-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-lab\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        f"[piezo_control.stage_drivers]\n{name} = my_lab.daq:Driver\n")
    return str(site)


@pytest.fixture
def lab_path(tmp_path, monkeypatch):
    def put(source, name="my_daq"):
        site = install_lab_package(tmp_path, source, name)
        monkeypatch.setenv("PYTHONPATH", site + os.pathsep + os.environ.get("PYTHONPATH", ""))
        return site
    return put


def loop_node(node_procs, *params):
    return controller(node_procs, "state_publish_rate:=50.0", *params, sim=False)


@pytest.mark.real_processes
def test_the_docs_lab_driver_is_found_by_its_entry_point_name_and_runs_the_loop(
        node_procs, ros_probe, lab_path):
    lab_path(lab_driver_source())
    diag = Diagnostics(ros_probe)
    ctrl = loop_node(node_procs, "stage_driver:=my_daq")
    _, _, v = diag.wait(CTRL, lambda lv, m, v: int(v.get("ticks", 0)) > 200, "ticks")
    assert v["stage_driver"] == "my_daq" and v["driver_errors"] == "0"
    assert v["loop_running"] == "True"
    assert_clean_exit(ctrl)
    err = ctrl.stderr()
    assert "real-time loop stopped" in err and "stage left at 0 V" in err


FAILING = textwrap.dedent('''
    class Driver:
        limits = (-20.0, 120.0)

        def __init__(self, values, clock):
            self.clock, self.n = clock, 0

        def start(self, now_ns):
            pass

        def read(self):
            self.n += 1
            if self.n > 500:
                raise OSError(5, "Input/output error")
            return self.clock.now_ns(), 1e-6

        def write(self, v):
            assert v == v

        def stop(self):
            pass
''')


@pytest.mark.real_processes
def test_a_driver_that_fails_is_the_safe_state_error_on_diagnostics_and_the_process_lives(
        node_procs, ros_probe, lab_path):
    lab_path(FAILING, "failing")
    diag = Diagnostics(ros_probe)
    ctrl = loop_node(node_procs, "stage_driver:=failing")
    # (a stall of the loop on a busy host is an ERROR too: wait for the driver's)
    level, message, v = diag.wait(CTRL, lambda lv, m, v: lv == 2 and "stage driver" in m,
                                  "ERROR")
    assert "stage driver read failed: OSError" in message, message
    assert v["safe_state"] == "True" and int(v["driver_errors"]) > 0
    assert ctrl.alive()
    assert_clean_exit(ctrl)
    assert ctrl.stderr().count("stage driver read failed") == 1    # one line, not one per tick


@pytest.mark.real_processes
def test_an_unknown_driver_is_one_line_and_exit_2(node_procs):
    ctrl = loop_node(node_procs, "stage_driver:=nope")
    assert ctrl.wait_exit() == 2
    err = ctrl.stderr()
    assert "no stage driver named 'nope'" in err and "Traceback" not in err


@pytest.mark.parametrize("process", [True, False], ids=["loop_process", "loop_thread"])
def test_the_sim_driver_takes_the_plant_section_and_ros_reaches_the_loop(node_procs, ros_probe,
                                                                       tmp_path, process):
    import yaml
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    from std_srvs.srv import SetBool
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    params = tmp_path / "stage.yaml"
    params.write_text(yaml.safe_dump({"/**/piezo_plant": {"ros__parameters": {"k": 1.5e6}}}))
    diag = Diagnostics(ros_probe)
    ctrl = node_procs(LOOP_MOD, "--ros-args", "--params-file", os.path.join(ROOT, "config",
                                                                            "paper.yaml"),
                      "--params-file", str(params), "-p", "stage_driver:=sim",
                      "-p", f"loop_process:={str(process).lower()}",
                      "-p", "diagnostics_period:=0.05", name="loop")
    ros_probe.wait_for_node("piezo_plant")
    assert ros_probe.get_parameters("/piezo_plant", ["k"])["k"] == 1.5e6
    positions, voltages = [], []
    node = ros_probe.node
    node.create_subscription(JointState, "/position", lambda m: positions.append(m), 10)
    node.create_subscription(Float64, "/voltage", lambda m: voltages.append(m.data), 10)
    ros_probe.spin_until(lambda: len(positions) > 3, what="position, the live view")
    # a setpoint: hold 10 um, from now
    pub = node.create_publisher(JointTrajectory, "/setpoint", 10)
    msg = JointTrajectory(joint_names=["piezo"])
    msg.points = [JointTrajectoryPoint(positions=[10e-6], velocities=[0.0])]
    msg.points[0].time_from_start.nanosec = 100_000_000
    ros_probe.spin_until(lambda: pub.get_subscription_count() > 0, what="the setpoint reader")
    pub.publish(msg)
    ros_probe.spin_until(lambda: positions and abs(positions[-1].position[0] - 10e-6) < 0.2e-6,
                         timeout=30, what="the stage at 10 um")
    # gains: accepted bumplessly, and a refusal says why
    ok = ros_probe.set_parameters(f"/{CTRL}", {"k_p": 6000.0})
    assert ok[0].successful, ok[0].reason
    bad = ros_probe.set_parameters(f"/{CTRL}", {"epsilon": 0.0})
    assert not bad[0].successful and "epsilon" in bad[0].reason
    assert ros_probe.get_parameters(f"/{CTRL}", ["k_p"])["k_p"] == 6000.0
    # disable: the loop writes the safe voltage from its next tick on
    resp = ros_probe.call(SetBool, f"/{CTRL}/enable", SetBool.Request(data=False))
    assert resp.success and resp.message == "disabled: publishing 0 V"
    n = len(voltages)
    ros_probe.spin_until(lambda: len(voltages) > n + 2, what="voltages after disable")
    assert voltages[-1] == 0.0
    resp = ros_probe.call(SetBool, f"/{CTRL}/enable", SetBool.Request(data=True))
    assert resp.success and resp.message.startswith("enabled")
    level, message, v = diag.wait(CTRL, lambda lv, m, v: v.get("enabled") == "True",
                                  "enabled again")
    assert v["safe_state_entries"] == "0"
    ctrl.send(signal.SIGINT)
    code, _ = ctrl.wait_stopped()
    assert code == 0 and "stage left at 0 V" in ctrl.stderr()


def _children(pid: int) -> list:
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as fh:
            out += [int(c) for c in fh.read().split()]
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_the_loops_process_stops_when_the_controller_is_killed(node_procs, ros_probe):
    diag = Diagnostics(ros_probe)
    ctrl = loop_node(node_procs, "stage_driver:=sim")
    diag.wait(CTRL, lambda lv, m, v: int(v.get("ticks", 0)) > 100, "ticks")
    children = _children(ctrl.proc.pid)
    assert len(children) >= 1            # the loop's process (and multiprocessing's tracker)
    ctrl.proc.kill()
    ctrl.proc.wait()
    # its pipe closed, the loop ramps the stage to the safe voltage and ends
    ros_probe.spin_until(lambda: not any(_alive(c) for c in children), timeout=30,
                         what="the loop's process to end after its parent")

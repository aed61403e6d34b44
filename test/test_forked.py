"""A node forked from the preloaded interpreter (``piezo_sim.graph.forked``, how the suite starts
its nodes) is the node its console script starts: the same output and exit code for help and
for a bad parameter, its own environment and directory, exit 0 on SIGINT, and a kill seen as
Popen shows it."""

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import ROOT, node_env
from piezo_sim.graph import forked
from piezo_sim.graph.children import Child

PLANT = "piezo_sim.nodes.plant"


def _both(tmp_path, domain, *args):
    """(forked, real): (exit code, stdout, stderr) of ``python -m PLANT args`` each way."""
    out = []
    for flag in ("1", "0"):
        env = dict(node_env(domain), PIEZO_FORK_NODES=flag)
        c = Child(f"plant_{flag}", [sys.executable, "-m", PLANT, *args], env,
                  str(tmp_path), cwd=ROOT)
        assert isinstance(c.proc, forked.ForkedProcess) == (flag == "1")
        code = c.wait(60.0)
        out.append((code, c.stdout(), c.stderr()))
    return out


def test_which_commands_are_forked():
    on = {"PIEZO_FORK_NODES": "1"}
    assert forked.wanted([sys.executable, "-m", PLANT, "--ros-args"], on)
    assert forked.wanted([sys.executable, "-m", "piezo_control.nodes.recorder"], on)
    assert not forked.wanted([sys.executable, "-m", PLANT], {"PIEZO_FORK_NODES": "0"})
    assert not forked.wanted([sys.executable, "-m", PLANT], {})
    assert not forked.wanted([sys.executable, "-m", "bench"], on)          # not a node of ours
    assert not forked.wanted(["/usr/bin/python3", "-m", PLANT], on)         # another interpreter
    assert not forked.wanted([sys.executable, "-c", "pass"], on)


def test_help_is_the_same_forked_and_real(tmp_path, ros_domain):
    fork, real = _both(tmp_path, ros_domain, "--help")
    assert fork[0] == real[0] == 0
    assert fork[1] == real[1] and "lockstep" in fork[1]


def test_a_bad_parameter_is_the_same_line_and_exit_2_forked_and_real(tmp_path, ros_domain):
    fork, real = _both(tmp_path, ros_domain, "--ros-args", "-p", "fs:=-5.0")
    assert fork[0] == real[0] == 2
    assert fork[2] == real[2] and len(fork[2].strip().splitlines()) == 1 and "fs" in fork[2]


def test_a_forked_node_runs_in_its_environment_and_stops_on_sigint(tmp_path, ros_domain,
                                                                 ros_probe):
    env = dict(node_env(ros_domain), PIEZO_FORK_NODES="1")
    c = Child("plant", [sys.executable, "-m", PLANT, "--ros-args", "-r", "__ns:=/fk"], env,
              str(tmp_path), cwd=str(tmp_path))
    assert isinstance(c.proc, forked.ForkedProcess)
    # heard on this test's domain: the child took ROS_DOMAIN_ID from its env, not the server's
    ros_probe.wait_for_node("piezo_plant", "/fk")
    assert c.alive() and c.proc.poll() is None
    assert os.readlink(f"/proc/{c.proc.pid}/cwd") == str(tmp_path)
    code, seconds = c.stop(signal.SIGINT)
    assert code == 0, c.stderr()
    assert "Traceback" not in c.stderr() and "[fk.piezo_plant]: ready" in c.stderr()


def test_a_killed_forked_node_has_the_signal_as_its_code(tmp_path, ros_domain):
    env = dict(node_env(ros_domain), PIEZO_FORK_NODES="1")
    p = forked.ForkedProcess([sys.executable, "-m", PLANT], env, ROOT,
                             str(tmp_path / "o"), str(tmp_path / "e"))
    with pytest.raises(subprocess.TimeoutExpired):
        p.wait(0.01)
    time.sleep(0.2)
    p.kill()
    assert p.wait(30.0) == -signal.SIGKILL == p.returncode
    p.kill()                                        # after the end: nothing, no error

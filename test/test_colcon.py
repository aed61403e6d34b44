"""The package builds with colcon as a ROS 2 ament_python package and its executables start.

colcon-common-extensions comes from the package index (test extra); the build goes into a
temporary directory so the work tree stays clean.
"""

import os
import re
import shutil
import signal
import subprocess
import sys
import threading

import pytest

from conftest import COLCON_IGNORE

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)
COLCON = shutil.which("colcon", path=BIN) or shutil.which("colcon")
# every console script of setup.py (its entry_points are the one list of executables)
EXECUTABLES = tuple(re.findall(r'"(\w+) = [\w.]+:main"', open(
    os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "setup.py"),
    encoding="utf-8").read()))

_IGNORE = COLCON_IGNORE
pytestmark = pytest.mark.skipif(COLCON is None, reason="colcon-common-extensions not installed")


@pytest.fixture(scope="module")
def workspace(colcon_workspace):
    """The worker's one colcon build (conftest), and an environment that has not sourced it."""
    return colcon_workspace.path, dict(os.environ,
                                       PATH=BIN + os.pathsep + os.environ.get("PATH", ""))


def test_colcon_lists_an_ament_python_package(workspace):
    ws, env = workspace
    out = subprocess.run([COLCON, "list"], cwd=ws, env=env, capture_output=True, text=True,
                         check=True).stdout
    name, _, build_type = out.split()[:3]
    assert (name, build_type) == ("piezo_control", "(ros.ament_python)")


def test_install_layout(workspace):
    ws, _ = workspace
    assert {"piezo_plant", "trajectory_publisher", "robust_adaptive_controller",
            "piezo_loop"} <= set(EXECUTABLES)
    lib = ws / "install" / "piezo_control" / "lib" / "piezo_control"
    for exe in EXECUTABLES:
        assert os.access(lib / exe, os.X_OK), f"{exe} missing from {lib}"
    share = ws / "install" / "piezo_control" / "share" / "piezo_control"
    assert (share / "package.xml").is_file()
    assert (share / "config" / "paper.yaml").is_file()
    assert (share / "config" / "sros2" / "policy.xml").is_file()
    assert (share / "config" / "sros2" / "profiles" / "controller.xml").is_file()
    assert (share / "launch" / "closed_loop.launch.py").is_file()
    marker = ws / "install" / "piezo_control" / "share" / "ament_index" / "resource_index" / \
        "packages" / "piezo_control"
    assert marker.is_file()


def test_symlink_install_keeps_the_ros2_run_layout(tmp_path):
    # `colcon build --symlink-install` goes through setup.py develop: setup.cfg's script_dir
    ws = tmp_path / "ws"
    shutil.copytree(ROOT, ws / "src" / "piezo_control", ignore=_IGNORE)
    env = dict(os.environ, PATH=BIN + os.pathsep + os.environ.get("PATH", ""))
    build = subprocess.run([COLCON, "build", "--symlink-install", "--packages-select",
                            "piezo_control"], cwd=ws, env=env, capture_output=True, text=True,
                           timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    lib = ws / "install" / "piezo_control" / "lib" / "piezo_control"
    for exe in EXECUTABLES:
        assert os.access(lib / exe, os.X_OK), f"{exe} missing from {lib}"


def test_pip_editable_install_puts_the_executables_on_path(tmp_path):
    # a venv that already has `wheel`: the case where setup.cfg's [develop] script_dir used to
    # send the scripts to venv/lib/piezo_control, off PATH
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q"]
    subprocess.run(pip + ["wheel"], check=True, capture_output=True, timeout=300)
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=_IGNORE)
    out = subprocess.run(pip + ["--no-deps", "-e", str(src)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    for exe in EXECUTABLES:
        assert os.access(venv / "bin" / exe, os.X_OK), f"{exe} not in {venv / 'bin'}"
    assert not (venv / "lib" / "piezo_control").exists()


def test_installed_executable_starts_after_sourcing_setup(workspace, ros_env):
    ws, env = workspace
    env = dict(env, **ros_env)
    # what `ros2 run piezo_control robust_adaptive_controller` runs, after sourcing the overlay
    script = (f"source {ws}/install/setup.bash && "
              f"exec {ws}/install/piezo_control/lib/piezo_control/robust_adaptive_controller "
              f"--ros-args --params-file {ws}/install/piezo_control/share/piezo_control/config/"
              f"paper.yaml")
    proc = subprocess.Popen(["bash", "-c", script], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    # up when it says so (a fixed wait interrupted a start still importing on a loaded machine)
    head = []
    guard = threading.Timer(120.0, proc.kill)   # a start that hangs silently fails, not hangs
    guard.start()
    for line in proc.stdout:
        head.append(line)
        if "]: ready:" in line:
            break
    guard.cancel()
    assert proc.poll() is None, "".join(head) + proc.communicate()[0]
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=10)
    out = "".join(head) + out
    assert proc.returncode == 0, out
    assert "Traceback" not in out


def test_package_xml_is_valid_for_catkin_pkg():
    # the parser colcon and rosdep use; validate() checks the maintainer email among others
    catkin_pkg = pytest.importorskip("catkin_pkg.package")
    package = catkin_pkg.parse_package(ROOT)
    package.validate()
    assert package.name == "piezo_control" and package.package_format == 3

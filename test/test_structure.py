"""The package's shape: one direction of dependency, no ROS in the algorithm modules."""

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ALGORITHM_MODULES = ["piezo_control/law.py", "piezo_control/velocity.py",
                     "piezo_control/trajectory.py", "piezo_control/params.py",
                     "piezo_control/schemas.py", "piezo_control/metrics.py",
                     "piezo_control/timebase.py", "piezo_control/pid.py",
                     "piezo_sim/plant.py", "piezo_sim/schema.py", "piezo_sim/loop.py",
                     "piezo_sim/simulate.py", "piezo_sim/config.py"]


def _imports(path):
    tree = ast.parse(open(os.path.join(ROOT, path), encoding="utf-8").read())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            yield node.module


@pytest.mark.parametrize("path", ALGORITHM_MODULES)
def test_algorithm_modules_import_no_ros(path):
    if not os.path.exists(os.path.join(ROOT, path)):
        pytest.fail(f"{path} is listed as an algorithm module but does not exist")
    ros = [m for m in _imports(path) if m.split(".")[0] in
           ("rclpy", "std_msgs", "sensor_msgs", "trajectory_msgs", "rosgraph_msgs",
            "diagnostic_msgs", "std_srvs", "rcl_interfaces", "builtin_interfaces")]
    assert ros == [], f"{path} imports {ros}"


def test_piezo_control_never_imports_piezo_sim():
    # piezo_control must run against real hardware, without the simulator
    folder = os.path.join(ROOT, "piezo_control")
    offenders = []
    for name in sorted(os.listdir(folder)):
        if name.endswith(".py"):
            rel = f"piezo_control/{name}"
            if any(m.split(".")[0] == "piezo_sim" for m in _imports(rel)):
                offenders.append(rel)
    assert offenders == []


def test_setup_cfg_uses_underscore_spellings():
    # the dash spellings (script-dir) break `ros2 run`
    text = open(os.path.join(ROOT, "setup.cfg"), encoding="utf-8").read()
    assert "script_dir=$base/lib/piezo_control" in text
    assert "install_scripts=$base/lib/piezo_control" in text


def test_package_xml_declares_the_runtime_dependencies():
    import xml.etree.ElementTree as ET
    root = ET.parse(os.path.join(ROOT, "package.xml")).getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "piezo_control"
    assert root.find("export/build_type").text == "ament_python"
    deps = {e.text for e in root.findall("exec_depend")}
    assert {"rclpy", "std_msgs", "sensor_msgs", "trajectory_msgs", "rosgraph_msgs", "std_srvs",
            "diagnostic_msgs", "python3-numpy"} <= deps
    assert "python3-pytest" in {e.text for e in root.findall("test_depend")}
    email = root.find("maintainer").get("email")
    assert "@" in email and "." in email.split("@")[1]


def test_ci_runs_the_readmes_test_command_verbatim():
    readme = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    block = readme.split("<!-- test-command -->", 1)[1].split("<!-- /test-command -->", 1)[0]
    command = [ln for ln in block.splitlines() if ln.strip() and not ln.startswith("```")]
    assert len(command) == 1
    ci = open(os.path.join(ROOT, ".ci", "run"), encoding="utf-8").read().splitlines()
    assert command[0] in ci

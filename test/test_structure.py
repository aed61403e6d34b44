"""The package's shape: one direction of dependency, no ROS in the algorithm modules."""

import ast
import functools
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROS_PACKAGES = ("rclpy", "std_msgs", "sensor_msgs", "trajectory_msgs", "rosgraph_msgs",
                "diagnostic_msgs", "std_srvs", "rcl_interfaces", "builtin_interfaces")
MAX_LINES = 500


def _modules(folder):
    """Every .py file under ``folder`` (relative to the repository), sorted."""
    out = []
    for dirpath, _, names in os.walk(os.path.join(ROOT, folder)):
        out += [os.path.relpath(os.path.join(dirpath, n), ROOT) for n in names if n.endswith(".py")]
    return sorted(out)


def _imports(path):
    tree = ast.parse(open(os.path.join(ROOT, path), encoding="utf-8").read())
    package = os.path.dirname(path).replace(os.sep, ".")
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:          # relative: resolve against the module's package
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            yield base
            yield from (f"{base}.{a.name}" for a in node.names)


def _offenders(folder, rule):
    return {path: bad for path in _modules(folder)
            if (bad := sorted({m for m in _imports(path) if rule(m)}))}


def _top(m):
    return m.split(".")[0]


# Each rule: (folder, what it must not import, why)
RULES = [
    ("piezo_control/core", lambda m: _top(m) in ROS_PACKAGES or
     (_top(m) in ("piezo_control", "piezo_sim") and not m.startswith("piezo_control.core")),
     "the algorithms: no ROS, nothing of the package outside core"),
    ("piezo_control/interfaces", lambda m: _top(m) in ROS_PACKAGES or _top(m) == "piezo_sim" or
     (_top(m) == "piezo_control" and not m.startswith(("piezo_control.core",
                                                        "piezo_control.interfaces"))),
     "names and decoding of the messages: plain Python, shared by nodes and analysis"),
    ("piezo_control", lambda m: _top(m) == "piezo_sim",
     "the controller side runs against a real stage, without the simulator"),
    ("piezo_control/nodes", lambda m: m.startswith("piezo_control.analysis"),
     "a node never pulls in the offline analysis (matplotlib, bag reading)"),
    ("piezo_control/ros", lambda m: m.startswith(("piezo_control.nodes",
                                                  "piezo_control.analysis")),
     "the ROS plumbing serves the nodes, it does not know them"),
    ("piezo_control/analysis", lambda m: _top(m) in ROS_PACKAGES or
     m.startswith(("piezo_control.nodes", "piezo_control.ros")),
     "analysis reads bags offline, with no ROS installation"),
    ("piezo_control/recording", lambda m: _top(m) in ROS_PACKAGES or
     m.startswith(("piezo_control.nodes", "piezo_control.ros", "piezo_control.analysis")),
     "bag writing: rosbags only, usable without rclpy"),
    ("piezo_control/drivers", lambda m: _top(m) in ROS_PACKAGES or
     m.startswith(("piezo_control.nodes", "piezo_control.ros", "piezo_control.analysis")),
     "a stage driver runs in the loop's thread and process: no ROS"),
    ("piezo_sim/core", lambda m: _top(m) in ROS_PACKAGES or
     m.startswith(("piezo_sim.nodes", "piezo_sim.graph", "piezo_control.nodes",
                   "piezo_control.ros", "piezo_control.analysis")),
     "the stage and the in-process loop: no ROS"),
]


@pytest.mark.parametrize("folder,rule,why", RULES, ids=[r[0] for r in RULES])
def test_import_rules(folder, rule, why):
    assert _modules(folder), f"{folder} has no modules"
    assert _offenders(folder, rule) == {}, why


def test_the_rules_catch_an_offender(tmp_path, monkeypatch):
    # the checker itself: a core module that imports rclpy is reported
    folder = tmp_path / "piezo_control" / "core"
    folder.mkdir(parents=True)
    (folder / "bad.py").write_text("import math\nfrom rclpy.node import Node\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", str(tmp_path))
    assert _offenders("piezo_control/core", RULES[0][1]) == {
        "piezo_control/core/bad.py": ["rclpy.node", "rclpy.node.Node"]}


OWN = ("piezo_control", "piezo_sim", "bench")


def _module_file(dotted):
    """The file of an own module ``a.b.c`` (``a/b/c.py`` or ``a/b/c/__init__.py``), or None."""
    base = os.path.join(ROOT, *dotted.split("."))
    return next((f for f in (base + ".py", os.path.join(base, "__init__.py"))
                 if os.path.exists(f)), None)


@functools.lru_cache(maxsize=None)
def _defined(path):
    """The top-level names a module defines (functions, classes, assignments, imports)."""
    names = set()
    for node in ast.parse(open(path, encoding="utf-8").read()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for t in (node.targets if isinstance(node, ast.Assign) else [node.target]):
                names |= {n.id for n in ast.walk(t) if isinstance(n, ast.Name)}
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


def _unresolved(path):
    """``from own.module import name`` / ``import own.module`` in ``path`` that name a module
    or a top-level name that does not exist: an import that fails when the line runs."""
    tree = ast.parse(open(os.path.join(ROOT, path), encoding="utf-8").read())
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            bad += [a.name for a in node.names
                    if _top(a.name) in OWN and _module_file(a.name) is None]
        elif isinstance(node, ast.ImportFrom) and not node.level and \
                _top(node.module or "") in OWN:
            where = _module_file(node.module)
            if where is None:
                bad.append(node.module)
                continue
            bad += [f"{node.module}.{a.name}" for a in node.names
                    if a.name not in _defined(where)
                    and _module_file(f"{node.module}.{a.name}") is None]
    return bad


@pytest.mark.parametrize("path", _modules("piezo_control") + _modules("piezo_sim") +
                         _modules("bench") + _modules("test"))
def test_every_import_of_the_package_resolves(path):
    # also the imports inside functions, which only run on some paths (an example, a CLI)
    assert _unresolved(path) == []


def test_the_import_check_catches_a_moved_module(tmp_path, monkeypatch):
    (tmp_path / "piezo_control" / "ros").mkdir(parents=True)
    (tmp_path / "piezo_control" / "ros" / "process.py").write_text("def main():\n    pass\n")
    (tmp_path / "bad.py").write_text(
        "def f():\n    from piezo_control.ros.support import main\n"
        "from piezo_control.ros.process import main, missing\nimport piezo_sim.gone\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", str(tmp_path))
    assert sorted(_unresolved("bad.py")) == ["piezo_control.ros.process.missing",
                                             "piezo_control.ros.support", "piezo_sim.gone"]


@pytest.mark.parametrize("path", _modules("piezo_control") + _modules("piezo_sim") +
                         _modules("bench"))
def test_no_module_is_over_500_lines(path):
    with open(os.path.join(ROOT, path), encoding="utf-8") as fh:
        n = sum(1 for _ in fh)
    assert n <= MAX_LINES, f"{path}: {n} lines; split it by job"


def test_every_folder_is_an_installed_package():
    import setuptools
    found = set(setuptools.find_packages(ROOT, include=["piezo_control*", "piezo_sim*"]))
    folders = {os.path.dirname(p).replace(os.sep, ".") for p in
               _modules("piezo_control") + _modules("piezo_sim")}
    assert folders <= found, f"folders without __init__.py: {sorted(folders - found)}"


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
    # the real ros2 CLI of the test_cli_* tests goes into the venv before the command runs
    install = [i for i, ln in enumerate(ci) if ln.strip() == "../shared/ros2-cli/install.sh .venv"]
    assert install and install[0] < ci.index(command[0])

"""Shared fixtures and stand-ins of the ROS tests. Each test gets a ``ROS_DOMAIN_ID`` no other
test of the run uses at the same time (``ros_domain``; each pytest-xdist worker owns a block of
the range ``PIEZO_TEST_DOMAINS=lo-hi``, default ``150-229``, away from the low domains other ROS
work tends to use; Fast DDS allows up to 232), always with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``. ``node_procs`` starts node executables in it and
stops them (exit code, output, time to exit; leftovers of ours are killed), ``ros_probe`` is an
rclpy node of the test on that domain, ``FakeLoop`` stands in for the plant and the trajectory
of a controller under test, and ``Diagnostics`` follows every node's ``/diagnostics``. Node
processes are forked from a preloaded interpreter (``PIEZO_FORK_NODES``, default 1), except in
tests marked ``real_processes``.
"""

from __future__ import annotations

import ast
import itertools
import os
import shutil
import sys
import tempfile
import time

# One BLAS thread in the tests and their processes (set before numpy loads): with workers on two
# cores, OpenBLAS's second thread spins beside the other worker (BENCHMARKS.md section 8).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest  # noqa: E402

from piezo_control.core.timebase import set_stamp, stamp_ns  # noqa: E402
from piezo_control.interfaces import names  # noqa: E402
from piezo_sim.graph.children import Child  # noqa: E402
from piezo_sim.graph.commands import lockstep_params, param_assignments  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
if os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] != "LOCALHOST":  # never reach beyond this host
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

# The suite starts a few hundred Python processes (nodes, graphs, the bench). Where the
# environment forbids writing bytecode (PYTHONDONTWRITEBYTECODE), each of them compiled every
# module it imports from source again (~0.1 s of CPU per node start); they keep their bytecode
# in a cache outside the work tree instead (PYTHONPYCACHEPREFIX), so the tree stays as clean.
if os.environ.get("PYTHONDONTWRITEBYTECODE") and not os.environ.get("PYTHONPYCACHEPREFIX"):
    del os.environ["PYTHONDONTWRITEBYTECODE"]
    os.environ["PYTHONPYCACHEPREFIX"] = os.path.join(tempfile.gettempdir(),
                                                     f"piezo_control_pycache_{os.getuid()}")

# The nodes of the tests are forked from a preloaded interpreter (piezo_sim.graph.forked): a
# start then skips the imports, and the suite starts a few hundred (BENCHMARKS.md section 8).
# Tests of how a real executable starts and exits are marked ``real_processes``;
# PIEZO_FORK_NODES=0 runs every test on real processes.
os.environ.setdefault("PIEZO_FORK_NODES", "1")

_counter = itertools.count()
# away from the low domains other ROS work on a machine tends to use; Fast DDS allows 0..232
DEFAULT_DOMAINS = "150-229"


def _domain_range() -> tuple:
    text = os.environ.get("PIEZO_TEST_DOMAINS", DEFAULT_DOMAINS)
    lo, _, hi = text.partition("-")
    lo, hi = int(lo), int(hi or lo)
    if not 0 <= lo <= hi <= 232:
        raise ValueError(f"PIEZO_TEST_DOMAINS={text!r}: must be lo-hi within 0..232")
    return lo, hi


def _block() -> tuple:
    """(first domain, size) of this pytest-xdist worker's block of the range."""
    lo, hi = _domain_range()
    workers = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1))
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    index = int(worker[2:]) if worker.startswith("gw") and worker[2:].isdigit() else 0
    size = max(1, (hi - lo + 1) // workers)
    return lo + (index % workers) * size, size


def allocate_domain() -> int:
    """A domain id for one test: this worker's block of the range, round robin."""
    first, size = _block()
    return first + next(_counter) % size


def allocate_domains(n: int) -> int:
    """The first of ``n`` consecutive domain ids of this worker's block, for a program that
    numbers its own domains from a base (``python -m bench --ros-domain-base``)."""
    first, size = _block()
    if n > size:
        raise ValueError(f"PIEZO_TEST_DOMAINS gives each worker {size} domains, {n} needed")
    k = next(_counter) % size
    if k + n > size:                 # would run past the block: start again at its first
        k = 0
    for _ in range(n - 1):
        next(_counter)
    return first + k


# The longest tests first (measured: CPU and wall of each test of the suite), the
# rest in file order. pytest-xdist's worksteal scheduler (the README's test command) hands
# each worker a share of this order and lets an idle one take the tail of another's queue: the
# workers then end together among short tests, instead of one of them starting a long test
# last. A module whose module-scoped fixture is expensive is listed whole, so its tests stay
# together (and the fixture runs once) at the head of a queue, where no steal splits it.
RUN_FIRST = (
    "test_bench.py",            # the bench smoke run (module fixture)
    "test_safety.py::test_three_axes_and_recorders_in_lockstep_lose_nothing_and_stay_flat",
    "test_safety.py::test_every_invalid_start_parameter_ends_the_node_with_one_line",
    "test_safety.py::test_a_start_error_ends_a_real_interpreter_with_one_line",
    "test_identify_node.py::test_identify_node_lockstep_writes_bag_and_yaml",
    "test_examples.py::test_the_xyz_example",
    "test_safety.py::test_a_killed_controller_makes_the_plant_ramp_to_safe_and_a_restarted_one",
    "test_colcon.py",           # colcon build (module fixture), pip install into a venv
    "test_graph.py",            # the paper run through the graph (module fixture)
    "test_security.py",         # every node started and read from the graph (module fixture)
    "test_recorder.py",         # graph runs (module fixtures)
    "test_runtime.py::test_start_stop_cycles_end_cleanly",
    "test_plant.py::test_matches_solve_ivp",
    "test_plant.py::test_a_command_switching_inside_the_interval_matches_solve_ivp",
    "test_loop.py",             # module fixtures
    "test_identification.py",   # module fixture
    "test_planner.py",
    "test_analyze.py",          # module fixtures
)


@pytest.hookimpl(trylast=True)
def pytest_configure(config):
    """pytest-rerunfailures asks its status server (the xdist controller) about every test over
    a TCP socket, a small write then a read: with Nagle's algorithm each of those waits for the
    server's delayed ACK, ~40 ms a test (about 20 s of the suite's wall time here). The worker's
    socket sends at once with TCP_NODELAY; the answers are the same."""
    import socket
    sock = getattr(getattr(config, "failures_db", None), "sock", None)
    if isinstance(sock, socket.socket) and sock.family == socket.AF_INET:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


def pytest_sessionfinish(session, exitstatus):
    """Stop the ros2 daemons that the CLI tests' ``ros2`` commands started in this worker's
    domains: ros2cli leaves one running per domain, and they outlived the suite
    (``python -m bench.suite`` names such processes)."""
    import signal
    first, size = _block()
    mine = {str(d) for d in range(first, first + size)}
    for pid in (p for p in os.listdir("/proc") if p.isdigit()) if os.path.isdir("/proc") else ():
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                args = fh.read().decode(errors="replace").split("\0")
        except OSError:
            continue
        if any("ros2cli.daemon.daemonize" in a for a in args) and "--ros-domain-id" in args:
            k = args.index("--ros-domain-id") + 1
            if k < len(args) and args[k] in mine:
                try:
                    os.kill(int(pid), signal.SIGTERM)
                except OSError:
                    pass


def pytest_collection_modifyitems(config, items):
    def rank(item):
        nodeid = item.nodeid.split("/")[-1]
        return next((i for i, p in enumerate(RUN_FIRST) if nodeid.startswith(p)), len(RUN_FIRST))
    items.sort(key=rank)        # stable: file order within a rank


@pytest.fixture(scope="session")
def domain_allocator():
    """``allocate_domain`` for module-scoped fixtures."""
    return allocate_domain


@pytest.fixture
def ros_domain(monkeypatch, request) -> int:
    domain = allocate_domain()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if request.node.get_closest_marker("real_processes"):
        monkeypatch.setenv("PIEZO_FORK_NODES", "0")
    return domain


@pytest.fixture
def ros_env(ros_domain) -> dict:
    """The variables a process of this test needs: its domain and LOCALHOST discovery."""
    return {"ROS_DOMAIN_ID": str(ros_domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}


def node_env(domain: int) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def lockstep_args(node_name: str, steps: int = 0) -> list:
    """``-p`` values (``name:=value``) that put one node of the loop into lockstep, exactly as
    ``piezo_sim.graph`` starts it (``commands.lockstep_params``); ``use_sim_time`` not included."""
    return param_assignments(lockstep_params(steps)[node_name])


class NodeProcess(Child):
    """One started node process (``piezo_sim.graph.children.Child``, run from the repository root
    in this test's domain); ``stop()`` -> (exit code, seconds the exit took)."""

    def __init__(self, module: str, args: list, domain: int, log_dir, name: str):
        super().__init__(name, [sys.executable, "-m", module, *args], node_env(domain),
                         str(log_dir), cwd=ROOT)

    def wait_exit(self, timeout: float = 20.0) -> int:
        """Wait for the process to end by itself (e.g. a start-up error)."""
        return self.wait(timeout)

    def send(self, sig) -> None:
        self.send_signal(sig)

    def wait_stopped(self, timeout: float = 10.0) -> tuple:
        return self.wait(timeout), self.stop_seconds

    def _close(self):
        for fh in (self._out, self._err):
            fh.close()


@pytest.fixture
def node_procs(ros_domain, tmp_path):
    """``start(module, *ros_args, name=...)`` -> NodeProcess in this test's domain."""
    started = []

    def start(module: str, *args: str, name: str | None = None) -> NodeProcess:
        p = NodeProcess(module, list(args), ros_domain, tmp_path,
                        name or f"{module.rsplit('.', 1)[-1]}_{len(started)}")
        started.append(p)
        return p

    yield start
    for p in started:
        if p.alive():
            p.proc.kill()
            p.proc.wait()
        p._close()


class Probe:
    """An rclpy node of the test, in its own context on the test's domain."""

    def __init__(self, domain: int, name: str = "test_probe"):
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        from piezo_control.ros.process import make_executor

        self.rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        # the nodes' executor (EventsExecutor): a message taken costs a fifth of what the
        # SingleThreadedExecutor's does, so a probe keeps up with a 2.5 kHz topic
        self.executor = make_executor(context=self.context)
        self.executor.add_node(self.node)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def spin_until(self, predicate, timeout: float = 20.0, what: str = "condition") -> None:
        """Spin until ``predicate()``; a timeout fails the test with ``what``."""
        end = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > end:
                raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.01)

    def wait_for_node(self, name: str, namespace: str = "/", timeout: float = 30.0) -> None:
        self.spin_until(lambda: (name, namespace) in self.node.get_node_names_and_namespaces(),
                        timeout, f"node {namespace.rstrip('/')}/{name}")

    def call(self, srv_type, service: str, request, timeout: float = 20.0,
             idempotent: bool = False):
        """Call ``service``. A client is "ready" once it matched the server's request reader,
        which can be before the server's response writer matched the client: that first
        answer is lost. ``idempotent`` requests are sent again every 5 s until one is answered
        (within ``timeout``); others are sent once."""
        client = self.node.create_client(srv_type, service)
        try:
            self.spin_until(client.service_is_ready, timeout, f"service {service}")
            end = time.monotonic() + timeout
            while True:
                future = client.call_async(request)
                wait = min(5.0, end - time.monotonic()) if idempotent else timeout
                try:
                    self.spin_until(future.done, max(wait, 0.0), f"answer of {service}")
                    return future.result()
                except AssertionError:
                    client.remove_pending_request(future)
                    if not idempotent or time.monotonic() >= end:
                        raise
        finally:
            self.node.destroy_client(client)

    def set_parameters(self, node_name: str, values: dict, timeout: float = 20.0) -> list:
        """SetParameters on ``node_name`` (one result per parameter, in order)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        req = SetParameters.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        return list(self.call(SetParameters, f"{node_name}/set_parameters", req,
                              timeout, idempotent=True).results)

    def get_parameters(self, node_name: str, names: list, timeout: float = 20.0) -> dict:
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python
        req = GetParameters.Request(names=list(names))
        res = self.call(GetParameters, f"{node_name}/get_parameters", req, timeout,
                        idempotent=True)
        return {n: parameter_value_to_python(v) for n, v in zip(names, res.values)}

    def close(self) -> None:
        try:
            self.executor.shutdown(timeout_sec=1.0)
        finally:
            self.node.destroy_node()
            self.rclpy.try_shutdown(context=self.context)


@pytest.fixture
def ros_probe(ros_domain):
    pytest.importorskip("rclpy")
    probe = Probe(ros_domain)
    yield probe
    probe.close()


# --- the test in place of the plant and the trajectory, and a /diagnostics listener -----------

PERIOD_NS = 400_000                 # 2.5 kHz: sample k is stamped k * PERIOD_NS


class FakeLoop:
    """Stands in for the plant and the trajectory of one controller (namespace ``ns``):
    publishes ``position`` and ``setpoint`` messages of any shape for sample k (stamped
    ``k * PERIOD_NS``) and collects the controller's ``voltage`` values and its ``~/state``
    messages, as dicts of their terms with ``t_ns`` (the sample they answer)."""

    def __init__(self, probe, sim: bool = True, ns: str = ""):
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
        self.probe = probe
        self.ns = ns
        self.JointState, self.JointTrajectory = JointState, JointTrajectory
        self.Point = JointTrajectoryPoint
        node = probe.node
        # sim time: the controller's writers are transient-local (a reader of ours that matched
        # a little late still gets everything); real time: volatile, as the reader must be
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if sim
                         else DurabilityPolicy.VOLATILE)
        self.pub_pos = node.create_publisher(JointState, names.topic(ns, names.POSITION), 10)
        self.pub_sp = node.create_publisher(JointTrajectory, names.topic(ns, names.SETPOINT), 10)
        self.voltages: list = []
        self.states: list = []
        self.sub_v = node.create_subscription(Float64, names.topic(ns, names.VOLTAGE),
                                              lambda m: self.voltages.append(m.data), qos)
        self.sub_s = node.create_subscription(
            JointState, names.node_topic(ns, names.CONTROLLER, names.STATE), self._on_state, qos)

    def _on_state(self, m):
        d = dict(zip(m.name, m.position))
        d["t_ns"] = stamp_ns(m.header.stamp)
        self.states.append(d)

    def connect(self):
        self.probe.spin_until(lambda: self.pub_pos.get_subscription_count() >= 1
                              and self.pub_sp.get_subscription_count() >= 1
                              and self.sub_v.get_publisher_count() >= 1
                              and self.sub_s.get_publisher_count() >= 1,
                              what="the controller's topics")

    def position(self, k, positions=(5e-6,), names=("piezo",)):
        """A ``position`` message for sample k (``positions``: one value or a sequence)."""
        values = [positions] if isinstance(positions, (int, float)) else list(positions)
        m = self.JointState(name=list(names), position=[float(p) for p in values])
        set_stamp(m.header.stamp, k * PERIOD_NS)
        self.pub_pos.publish(m)

    def setpoint(self, k, positions=(6e-6,), velocities=(0.0,), accelerations=(0.0,),
                 names=("piezo",), points=True):
        """A ``setpoint`` message for sample k with one point (or none: ``points=False``)."""
        def seq(v):
            return [float(v)] if isinstance(v, (int, float)) else [float(x) for x in v]
        m = self.JointTrajectory(joint_names=list(names))
        set_stamp(m.header.stamp, k * PERIOD_NS)
        if points:
            m.points = [self.Point(positions=seq(positions), velocities=seq(velocities),
                                   accelerations=seq(accelerations))]
        self.pub_sp.publish(m)

    def setpoints(self, k, xs):
        """One message: a point at rest for each of samples k, k + 1, ... at x_d = xs[i]."""
        m = self.JointTrajectory(joint_names=["piezo"])
        set_stamp(m.header.stamp, k * PERIOD_NS)
        for i, x_d in enumerate(xs):
            p = self.Point(positions=[x_d], velocities=[0.0], accelerations=[0.0])
            p.time_from_start.nanosec = i * PERIOD_NS
            m.points.append(p)
        self.pub_sp.publish(m)

    def wait_state(self, k):
        """The ~/state of the sample stamped k (it answers that sample)."""
        t = k * PERIOD_NS
        self.probe.spin_until(lambda: any(s["t_ns"] == t for s in self.states[-3:]),
                              what=f"the answer to sample {k}")
        return next(s for s in self.states if s["t_ns"] == t)

    def sample(self, k, x=5e-6, x_d=6e-6, v=0.0, a=0.0) -> dict:
        """Setpoint and position for stamp k; the ~/state that answered them."""
        self.setpoint(k, (x_d,), (v,), (a,))
        self.position(k, (x,))
        return self.wait_state(k)

    def start_realtime(self, k=0, x=5e-6, x_d=6e-6) -> int:
        """Real time: until a setpoint is there the controller answers with the safe voltage
        and publishes no state; send pairs until a state comes. Its writers are volatile and
        may match our readers a little after ours matched them, so the first states can be
        lost: once one has come, ``~/reset`` the law and answer one more pair, so that
        :meth:`fresh_states` start from a fresh law. Returns the next free k."""
        while not self.states:
            nv = len(self.voltages)
            self.setpoint(k, (x_d,))
            self.position(k, (x,))
            self.probe.spin_until(lambda: len(self.voltages) > nv,
                                  what=f"an answer to sample {k}")
            k += 1
        self.reset_law()
        self.sample(k, x, x_d)
        return k + 1

    def reset_law(self):
        """``~/reset`` the controller's law once a state has come (so our state reader is
        matched at both ends); :meth:`fresh_states` are those computed after it."""
        from std_srvs.srv import Trigger
        self.probe.spin_for(0.2)    # a state still on its way arrives
        service = names.node_topic(self.ns, names.CONTROLLER, names.RESET)
        assert self.probe.call(Trigger, service, Trigger.Request()).success
        self.first = len(self.states)

    def fresh_states(self) -> list:
        """The states since :meth:`start_realtime`'s reset (all of them in sim time)."""
        return self.states[getattr(self, "first", 0):]


class Diagnostics:
    """The latest ``/diagnostics`` status of every node, by status name (e.g.
    ``robust_adaptive_controller`` or ``x/piezo_plant``), and every (level, message) seen."""

    def __init__(self, probe):
        from diagnostic_msgs.msg import DiagnosticArray
        self.probe = probe
        self.latest: dict = {}      # name -> (level, message, {key: value})
        self.levels: dict = {}      # name -> every (level, message) seen, in order
        probe.node.create_subscription(DiagnosticArray, names.DIAGNOSTICS, self._on, 100)

    def _on(self, msg):
        for s in msg.status:
            level = s.level[0] if isinstance(s.level, bytes) else int(s.level)  # a byte field
            self.latest[s.name] = (level, s.message, {kv.key: kv.value for kv in s.values})
            self.levels.setdefault(s.name, []).append((level, s.message))

    def get(self, name):
        return self.latest.get(name)

    def value(self, name, key, default=None):
        st_ = self.latest.get(name)
        return st_[2].get(key, default) if st_ else default

    def wait(self, name, pred, what, timeout=20.0):
        """Spin until ``pred(level, message, values)`` holds for ``name``'s latest status."""
        self.probe.spin_until(lambda: name in self.latest and pred(*self.latest[name]),
                              timeout, f"{what} (last /diagnostics of {name}: "
                              f"{self.latest.get(name)})")
        return self.latest[name]

    def wait_count(self, name, key, n, timeout=20.0):
        return self.wait(name, lambda lv, m, v: v.get(key) == str(n), f"{key} == {n}", timeout)

    def rejects(self, name) -> dict:
        return ast.literal_eval(self.value(name, "rejects", "{}"))

    def fresh_report(self, name, timeout=20.0) -> dict:
        """The values of a report of ``name`` made after this call (the second to arrive: the
        first may have been on its way)."""
        n = len(self.levels.get(name, ()))
        self.probe.spin_until(lambda: len(self.levels.get(name, ())) > n + 1, timeout,
                              f"a new report of {name}")
        return self.latest[name][2]


# --- the real ros2 command line through a colcon install space --------------------------------

BIN = os.path.dirname(sys.executable)
# the Jazzy CLI, where ../shared/ros2-cli/install.sh put it into this venv (.ci/run does)
ROS2 = shutil.which("ros2", path=BIN)
NO_ROS2 = ("the ros2 command line is not in this venv (../shared/ros2-cli/install.sh .venv "
           "installs it; .ci/run does where ../shared/ros2-cli exists)")
# a copy, not a link: a build must see exactly the files a user's checkout has
COLCON_IGNORE = shutil.ignore_patterns(".git", ".venv", "build", "install", "log",
                                       "__pycache__", "*.egg-info", ".hypothesis",
                                       ".pytest_cache", "runs")


class ColconWorkspace:
    """A workspace whose ``src/`` holds a copy of this tree, colcon-built: ``path``, and
    ``env``, the environment of a shell that sourced its ``install/setup.bash``."""

    def __init__(self, path, env: dict):
        self.path, self.env = path, env

    def ros_env(self, domain: int, **extra) -> dict:
        return dict(self.env, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                    PYTHONUNBUFFERED="1", **extra)


@pytest.fixture(scope="session")
def colcon_workspace(tmp_path_factory) -> ColconWorkspace:
    """One ``colcon build`` per test run, shared by every test (and pytest-xdist worker) that
    needs an install space (``ros2 run``/``ros2 launch`` look there): the first worker builds
    it under a lock in the run's common temporary folder, the others wait and reuse it."""
    import fcntl
    import subprocess
    colcon = shutil.which("colcon", path=BIN) or shutil.which("colcon")
    if colcon is None:
        pytest.skip("colcon-common-extensions not installed")
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent              # the workers' common folder of this run
    ws = root / "colcon_ws"
    env = dict(os.environ, PATH=BIN + os.pathsep + os.environ.get("PATH", ""))
    with open(root / "colcon_ws.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (ws / "install" / "setup.bash").is_file():
            shutil.rmtree(ws, ignore_errors=True)
            shutil.copytree(ROOT, ws / "src" / "piezo_control", ignore=COLCON_IGNORE)
            build = subprocess.run([colcon, "build", "--packages-select", "piezo_control"],
                                   cwd=ws, env=env, capture_output=True, text=True, timeout=300)
            assert build.returncode == 0, build.stdout + build.stderr
    out = subprocess.run(["bash", "-c", f"source {ws}/install/setup.bash && env -0"], env=env,
                         capture_output=True, check=True, timeout=60).stdout
    sourced = dict(item.split("=", 1) for item in out.decode().split("\0") if "=" in item)
    return ColconWorkspace(ws, sourced)

"""The plain runtime: every executable ends cleanly on SIGINT and SIGTERM (exit code 0, no
traceback, no hang) over consecutive start/stop cycles, leaves the ROS graph, and prints help
without ROS. ``PIEZO_LONG_TESTS=1`` runs 200 cycles per executable instead of 2 (one ended by
SIGINT, the next by SIGTERM; ``PIEZO_CYCLES=N``: N); ``PIEZO_CYCLE_LOG=FILE`` appends each
executable's exit times to FILE as one JSON line."""

import collections
import json
import math
import os
import shutil
import signal
import statistics
import subprocess
import sys
import time

import pytest

from conftest import ROOT, node_env

LONG = os.environ.get("PIEZO_LONG_TESTS") == "1"
CYCLES = int(os.environ.get("PIEZO_CYCLES", "0") or 0) or (200 if LONG else 2)
CYCLE_LOG = os.environ.get("PIEZO_CYCLE_LOG", "")
READY_TIMEOUT_S = 30.0   # generous: a loaded machine; not a speed assertion
EXIT_TIMEOUT_S = 20.0
# PIEZO_SLOW_EXIT_DUMP=S: an exit slower than S seconds gets its Python stacks written beside its
# stderr: slow_exit_pyspy.txt (py-spy dump, if on PATH: a pause of milliseconds), else
# slow_exit_gdb.txt (native and Python stacks; gdb attached in batch mode, which pauses it)
SLOW_EXIT_DUMP_S = float(os.environ.get("PIEZO_SLOW_EXIT_DUMP", "0") or 0)
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")

EXECUTABLES = {
    "plant": ("piezo_sim.nodes.plant", []),
    "controller": ("piezo_control.nodes.controller", []),
    "trajectory": ("piezo_control.nodes.trajectory", []),
    "recorder": ("piezo_control.nodes.recorder", ["-p", "output:=bag"]),
    "composed": ("piezo_sim.nodes.composed", []),
    "identify": ("piezo_control.nodes.identify", ["-p", "output:=bag"]),
    "planner": ("piezo_control.examples.planner", []),
}
READY_TEXT = {"plant": "piezo_plant", "controller": "ready", "trajectory": "trajectory",
              "recorder": "recorder", "composed": "piezo_plant", "identify": "exciting",
              "planner": "ready"}
# identify stopped before its excitation ends has no parameters to write: exit 2, one line
STOPPED_CODE = {"identify": 2}
STOPPED_LINE = {"identify": "identify: interrupted; no parameters written"}


def _wait_for_text(path, text, proc, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        with open(path, encoding="utf-8", errors="replace") as fh:
            if text in fh.read():
                return True
        time.sleep(0.05)
    return False


def cycle(key, domain, workdir, sig):
    """One start/stop of an executable; ``(exit code, seconds from the signal, stderr)``."""
    module, extra = EXECUTABLES[key]
    os.makedirs(workdir, exist_ok=True)
    err_path = os.path.join(workdir, "stderr.txt")
    with open(err_path, "w") as err, open(os.path.join(workdir, "stdout.txt"), "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", module, "--ros-args", *extra],
                                stdout=out, stderr=err, cwd=workdir, env=node_env(domain))
    try:
        if not _wait_for_text(err_path, READY_TEXT[key], proc, READY_TIMEOUT_S):
            time.sleep(1.0)   # no start line seen: stop it anyway, the exit is what is tested
        cpu0, queued0 = _cpu_s(proc.pid), _queued_s(proc.pid)
        t0 = time.monotonic()
        proc.send_signal(sig)
        code, cpu, queued = _wait_measured(proc, t0, workdir)
        took = time.monotonic() - t0
        # what the exit did: CPU it used, and time its threads waited for a CPU (a loaded
        # machine), as against time it spent blocked
        use = {"cpu_s": cpu - cpu0, "queued_s": queued - queued0}
    except subprocess.TimeoutExpired:   # a hang: every thread's stack (faulthandler), then kill
        proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        proc.kill()
        proc.wait()
        code, took, use = "hang", math.inf, {}
    with open(err_path, encoding="utf-8", errors="replace") as fh:
        return code, took, fh.read(), use


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of the process so far (all threads)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) * TICK_S
    except (OSError, IndexError, ValueError):
        return 0.0


def _queued_s(pid: int) -> float:
    """Seconds the process's threads have waited on a run queue so far (schedstat)."""
    total = 0
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            try:
                with open(f"/proc/{pid}/task/{task}/schedstat") as fh:
                    total += int(fh.read().split()[1])
            except (OSError, IndexError, ValueError):
                pass
    except OSError:
        pass
    return total * 1e-9


def _wait_measured(proc, t0: float, workdir: str) -> tuple:
    """Wait for the exit (``TimeoutExpired`` after EXIT_TIMEOUT_S): ``(exit code, CPU seconds
    of the whole run from its rusage, run-queue seconds last read before the exit)``. A stack
    dump of a slow exit runs beside this loop, so that the exit is still timed when it ends."""
    queued, dump = 0.0, None
    try:
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                proc.returncode = os.waitstatus_to_exitcode(status)
                return proc.returncode, usage.ru_utime + usage.ru_stime, queued
            queued = max(queued, _queued_s(proc.pid))
            elapsed = time.monotonic() - t0
            if elapsed > EXIT_TIMEOUT_S:
                raise subprocess.TimeoutExpired(proc.args, EXIT_TIMEOUT_S)
            if SLOW_EXIT_DUMP_S > 0 and elapsed > SLOW_EXIT_DUMP_S and dump is None:
                dump = _native_stacks(proc.pid, os.path.join(workdir, "slow_exit_gdb.txt"))
            time.sleep(0.02)
    finally:
        if dump is not None:
            try:
                dump.wait(60)
            except subprocess.TimeoutExpired:
                dump.kill()
                dump.wait()


def _native_stacks(pid: int, path: str) -> subprocess.Popen:
    """Start a dump of the stacks of ``pid`` into ``path`` (or ``..._pyspy.txt``)."""
    pyspy = shutil.which("py-spy") or shutil.which("py-spy", path=os.path.dirname(sys.executable))
    if pyspy:
        cmd, path = [pyspy, "dump", "--pid", str(pid)], path.replace("_gdb", "_pyspy")
    else:
        cmd = ["gdb", "-p", str(pid), "-batch", "-iex", "set auto-load safe-path /",
               "-ex", "thread apply all bt", "-ex", "thread apply all py-bt"]
    with open(path, "w") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)


@pytest.mark.parametrize("key", sorted(EXECUTABLES))
def test_start_stop_cycles_end_cleanly(key, ros_domain, tmp_path):
    times, failures, codes, uses = [], [], collections.Counter(), []
    for i in range(CYCLES):
        sig = signal.SIGINT if i % 2 == 0 else signal.SIGTERM
        code, took, err, use = cycle(key, ros_domain, str(tmp_path / f"c{i}"), sig)
        times.append(took)
        uses.append(use)
        codes[code] += 1
        if code != STOPPED_CODE.get(key, 0) or "Traceback" in err or \
                STOPPED_LINE.get(key, "\n") not in err + "\n":
            failures.append((i, sig.name, code, err[-4000:]))
    ordered = sorted(times)
    p99 = ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)]
    load = os.getloadavg()
    if CYCLE_LOG:
        with open(CYCLE_LOG, "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"key": key, "times": times, "codes": dict(codes),
                                 "load": load, "uses": uses}) + "\n")
    print(f"{key}: {CYCLES} cycles, exit codes {dict(codes)}, exit after the signal: "
          f"median {statistics.median(times):.3f} s, p99 {p99:.3f} s, max {max(times):.3f} s, "
          f"over 2 s {sum(t > 2.0 for t in times)}, failures {len(failures)}, "
          f"load average {load[0]:.1f}")
    for i, t in enumerate(times):
        if t > 2.0:
            print(f"  cycle {i}: {t:.2f} s, of which CPU {uses[i].get('cpu_s', math.nan):.2f} s, "
                  f"waiting for a CPU {uses[i].get('queued_s', math.nan):.2f} s")
    assert failures == []


@pytest.mark.real_processes
def test_a_stopped_node_leaves_the_graph(node_procs, ros_probe):
    p = node_procs("piezo_sim.nodes.plant", "--ros-args", name="plant")
    ros_probe.wait_for_node("piezo_plant")
    p.send(signal.SIGINT)
    assert p.wait_stopped()[0] == 0
    # destroy_node() announces the leave: gone long before a DDS lease (~20 s) would expire
    ros_probe.spin_until(lambda: ("piezo_plant", "/") not in
                         ros_probe.node.get_node_names_and_namespaces(),
                         timeout=10.0, what="piezo_plant to leave the graph")


@pytest.mark.parametrize("key", sorted(EXECUTABLES))
def test_help_prints_the_parameters_and_exits_0_without_ros(key, tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID="0", PYTHONPATH=ROOT)
    r = subprocess.run([sys.executable, "-m", EXECUTABLES[key][0], "--help"], capture_output=True,
                       text=True, timeout=60, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: ") and "--ros-args" in r.stdout
    assert "parameters of " in r.stdout and r.stderr == ""   # no node started, nothing logged
    assert list(tmp_path.iterdir()) == []                    # nor a bag or file created
    if key == "identify":   # the offline form too, and every parameter of its schema
        from piezo_control.identification.schema import IDENTIFY
        assert "\n   or: identify [-h] --bag BAG" in r.stdout
        table = r.stdout.split("parameters of identify", 1)[1].split("\n\n", 1)[0]
        listed = {ln.split()[0] for ln in table.splitlines()[1:] if ln.startswith("  ")}
        assert listed == {p.name for p in IDENTIFY} | {f"{m.prefix}.<joint>.<name>"
                                                       for m in IDENTIFY.maps.values()}

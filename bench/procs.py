"""Process plumbing of the ROS benchmarks: the environment of a measurement's processes (its own
``ROS_DOMAIN_ID``, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, this repository on the path),
starting one (:func:`start`: a new interpreter, or with ``PIEZO_FORK_NODES=1`` in the bench's
environment a child of the fork server ``piezo_sim.graph.forked``, as the tests start nodes), a
process's CPU time from ``/proc``, and stopping what the bench started (SIGINT, then SIGKILL)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from bench.common import REPO
from piezo_sim.graph import forked

PY = sys.executable
CLK_TCK = os.sysconf("SC_CLK_TCK")


def ros_env(domain: int) -> dict:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain)
    env.pop("ROS_STATIC_PEERS", None)
    env["PYTHONPATH"] = REPO + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def start(cmd: list, env: dict, log_path: str | None = None, cwd: str = REPO):
    """Start ``cmd`` (``PY -m module ...``), its stdout and stderr to ``log_path`` (or nowhere):
    forked from the preloaded fork server with ``PIEZO_FORK_NODES=1`` in ``env``
    (``piezo_sim.graph.forked.wanted``; the bench's own helpers too), else a new interpreter.
    Either has ``pid`` (the process itself: ``/proc`` gives its CPU), ``poll``, ``wait``,
    ``send_signal`` and ``kill``."""
    path = log_path or os.devnull
    if forked.wanted(cmd, env, packages=("bench", *forked.PACKAGES)):
        if log_path:
            open(log_path, "w", encoding="utf-8").close()   # the child appends to it
        return forked.ForkedProcess(cmd, env, cwd, path, path)
    with open(path, "w", encoding="utf-8") as fh:   # the child holds its own descriptor
        return subprocess.Popen(cmd, cwd=cwd, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of a process from /proc/<pid>/stat (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK   # fields 14, 15 of stat(5)
    except (OSError, IndexError, ValueError):
        return None


def stop(procs, timeout=5.0) -> dict:
    """SIGINT every process we started, then SIGKILL stragglers; return exit codes."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    codes = {}
    t_end = time.monotonic() + timeout
    for name, p in procs.items():
        try:
            codes[name] = p.wait(max(0.1, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            codes[name] = p.wait()
    return codes

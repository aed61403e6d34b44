"""Process plumbing of the ROS benchmarks: the environment of a measurement's processes (its own
``ROS_DOMAIN_ID``, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, this repository on the path), a
process's CPU time from ``/proc``, and stopping what the bench started (SIGINT, then SIGKILL)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from bench.common import REPO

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

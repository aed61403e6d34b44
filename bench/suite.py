"""The test suite's wall time and CPU time, all of its processes counted: ``python -m bench.suite
[PYTEST ARGS]`` runs the README's ``python -m pytest -q -n 3 ... test`` (or the given arguments)
and prints one line. The CPU is read from a cgroup-v1 ``cpuacct`` group of its own when the machine lets this
process make one (root), which counts every descendant, also the forked nodes that outlive
their parent's wait; otherwise from ``RUSAGE_CHILDREN``, which misses those (said in the line).
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import time

CPUACCT = "/sys/fs/cgroup/cpuacct"
# the README's test command's options
DEFAULT_ARGS = ["-q", "-n", "3", "--dist", "worksteal", "--reruns", "2", "--reruns-delay", "1",
                "test"]


def main(argv=None) -> int:
    args = list(sys.argv[1:] if argv is None else argv) or DEFAULT_ARGS
    group = os.path.join(CPUACCT, f"piezo_suite_{os.getpid()}")
    try:
        os.makedirs(group)
        with open(os.path.join(group, "cgroup.procs"), "w") as fh:
            fh.write(str(os.getpid()))
    except OSError:
        group = ""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    t0 = time.monotonic()
    code = subprocess.call([sys.executable, "-m", "pytest", *args], env=env)
    wall = time.monotonic() - t0
    stragglers = _wait_empty(group) if group else {}
    if group:
        with open(os.path.join(group, "cpuacct.usage")) as fh:
            cpu, how = int(fh.read()) * 1e-9, "cgroup cpuacct, every process"
        with open(os.path.join(CPUACCT, "cgroup.procs"), "w") as fh:   # leave, then remove it
            fh.write(str(os.getpid()))
        try:
            os.rmdir(group)
        except OSError:              # a straggler still in it (named below): leave the group
            print(f"suite: {group} left behind: processes still in it")
    else:
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu, how = ru.ru_utime + ru.ru_stime, "RUSAGE_CHILDREN: forked nodes not counted"
    load = os.getloadavg()[0]
    print(f"suite: exit {code}, wall {wall:.1f} s, CPU {cpu:.1f} s ({how}), "
          f"{cpu / wall:.2f} cores on average, load average {load:.1f} at the end")
    if stragglers:
        print("suite: processes that outlived pytest (seconds after its exit, command): "
              + "; ".join(f"{t:.1f} s {c}" for c, t in stragglers.items()))
    return code


def _wait_empty(group: str, timeout: float = 30.0) -> dict:
    """Wait until only this process is left in ``group``; ``{command: seconds it outlived
    pytest}`` of the others (a process a test left behind)."""
    me, seen, t0 = str(os.getpid()), {}, time.monotonic()
    while time.monotonic() - t0 < timeout:
        with open(os.path.join(group, "cgroup.procs")) as fh:
            others = [p for p in fh.read().split() if p != me]
        if not others:
            break
        for pid in others:
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as fh:
                    cmd = fh.read().replace(b"\0", b" ").decode(errors="replace").strip()
            except OSError:
                continue
            seen[cmd[:160]] = time.monotonic() - t0
        time.sleep(0.05)
    return seen


if __name__ == "__main__":
    sys.exit(main())

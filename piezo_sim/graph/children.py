"""One node process started by the graph runner (or a test): its output in files, its stop by a
signal timed from the signal to the exit.

:meth:`Child.stop` sends SIGINT (or another signal) and waits; a process still running after the
timeout gets SIGUSR1 (the nodes dump their stacks) and is killed, its code then < 0.
:func:`stop_all` stops a graph's children, its recorders last.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import threading
import time

from piezo_control.interfaces import names
from piezo_sim.graph import forked

STOP_TIMEOUT_S = 10.0   # generous: a node exits in ~0.2 s, but a loaded machine can starve it
RECORDER_STOP_S = 30.0   # the recorders' exit: they write what they hold first


class Child:
    """One started process, its output in files."""

    def __init__(self, name: str, cmd: list, env: dict, log_dir: str, cwd: str | None = None):
        self.name = name
        self.cmd = cmd
        safe = name.strip("/").replace("/", "_") or "root"
        self.out_path = os.path.join(log_dir, f"{safe}.out")
        self.err_path = os.path.join(log_dir, f"{safe}.err")
        self._out = open(self.out_path, "wb")
        self._err = open(self.err_path, "wb")
        if forked.wanted(cmd, env):     # PIEZO_FORK_NODES=1: from a preloaded interpreter
            self.proc = forked.ForkedProcess(cmd, env, cwd, self.out_path, self.err_path)
        else:
            self.proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=self._out,
                                         stderr=self._err, stdin=subprocess.DEVNULL)
        self.returncode = None
        self.stop_seconds = math.nan
        self._waiter = None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stderr(self) -> str:
        if not self._err.closed:
            self._err.flush()
        with open(self.err_path, encoding="utf-8", errors="replace") as fh:
            return fh.read()

    def stdout(self) -> str:
        with open(self.out_path, encoding="utf-8", errors="replace") as fh:
            return fh.read()

    def send_signal(self, sig=signal.SIGINT) -> None:
        """Send ``sig``. A thread notes when the process ends, so that waiting for several
        children one after the other does not add one's exit time to the next's."""
        self._stop_t0 = time.monotonic()
        self._t_end = None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            self._waiter = threading.Thread(target=self._note_end, daemon=True)
            self._waiter.start()
        else:
            self._t_end = self._stop_t0

    def _note_end(self) -> None:
        self.proc.wait()
        self._t_end = time.monotonic()

    def wait(self, timeout: float = STOP_TIMEOUT_S) -> int:
        """Wait for the exit after :meth:`send_signal` (killed after ``timeout``: code < 0);
        ``stop_seconds`` is the time from the signal to the exit."""
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGUSR1)   # the nodes dump their stacks (faulthandler)
            time.sleep(0.5)
            self.proc.kill()
            self.proc.wait()
        if self._waiter is not None:
            self._waiter.join()
        t0 = getattr(self, "_stop_t0", None)
        if t0 is not None:
            self.stop_seconds = (getattr(self, "_t_end", None) or time.monotonic()) - t0
        self.returncode = self.proc.returncode
        self._out.close()
        self._err.close()
        return self.returncode

    def stop(self, sig=signal.SIGINT, timeout: float = STOP_TIMEOUT_S) -> tuple:
        """Signal, wait: ``(exit code, seconds from the signal to the exit)``."""
        self.send_signal(sig)
        return self.wait(timeout), self.stop_seconds


def stop_all(children, codes: dict) -> None:
    """SIGINT the loop's nodes first, the recorders (names ending in ``/recorder``) last so that
    they see everything; each one's exit code into ``codes``."""
    recorders = [ch for ch in children if ch.name.endswith("/" + names.RECORDER)]
    loop = [ch for ch in children if ch not in recorders]
    for group, limit in ((loop, STOP_TIMEOUT_S), (recorders, RECORDER_STOP_S)):
        for ch in group:
            ch.send_signal(signal.SIGINT)
        for ch in group:
            codes[ch.name] = ch.wait(limit)


def tail(text: str, n: int = 20) -> str:
    """The last ``n`` lines of ``text`` (a node's stderr in an error message)."""
    return "\n".join(text.rstrip().splitlines()[-n:])

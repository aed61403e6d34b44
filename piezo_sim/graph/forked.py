"""Node processes forked from a preloaded interpreter, for runs that start many nodes (the test
suite). With ``PIEZO_FORK_NODES=1`` in its environment, a ``sys.executable -m <module>`` command
of the package is started by a fork server (``python -m piezo_sim.graph.forked REQ_FD REP_FD``:
a JSON line per command in, ``start ID PID`` and ``exit PID CODE`` lines out) that imported
rclpy, numpy, the message packages and the node modules once. The child then does what
``python -m`` does: ``sys.argv`` set, ``sys.exit(<module>.main())`` in the command's
environment, directory and output files; the same node, output, exit code and signal
handling. It ends with ``os._exit`` once ``main()`` has returned and the output is flushed, as
multiprocessing's children do: the interpreter's finalisation, and a real executable's start
and exit times, are tested on real processes. :class:`ForkedProcess` has the part of
``subprocess.Popen`` that :class:`~piezo_sim.graph.children.Child` uses. The server starts on
first use, one per process, and ends with that process (its request pipe closes).
"""

from __future__ import annotations

import atexit
import ctypes
import importlib
import json
import os
import select
import signal
import subprocess
import sys
import threading
import traceback

from piezo_sim.graph.commands import child_env

ENV_FLAG = "PIEZO_FORK_NODES"

# What the nodes import; a module missing here is imported by the child instead (slower only).
PRELOAD = (
    "numpy", "rclpy", "rclpy.node", "rclpy.executors", "rclpy.experimental",
    "piezo_sim.nodes.plant", "piezo_sim.nodes.composed", "piezo_control.nodes.controller",
    "piezo_control.nodes.trajectory", "piezo_control.nodes.recorder",
    "piezo_control.examples.planner", "piezo_control.nodes.identify",
)
_server_lock = threading.Lock()
_server = None      # this process's fork server (a helper process), started on first use


PACKAGES = ("piezo_sim", "piezo_control")


def enabled(env) -> bool:
    """``PIEZO_FORK_NODES=1`` in ``env``."""
    return str((env or {}).get(ENV_FLAG, "")).strip() == "1"


def wanted(cmd, env, packages=PACKAGES) -> bool:
    """A command to fork: ``sys.executable -m <module of packages>`` with
    ``PIEZO_FORK_NODES=1`` in ``env``."""
    return (enabled(env) and len(cmd) >= 3 and cmd[0] == sys.executable and cmd[1] == "-m"
            and str(cmd[2]).split(".", 1)[0] in packages)


class ForkedProcess:
    """``cmd`` (``sys.executable -m module args...``) run as a child of the fork server, its
    stdout and stderr appended to ``out_path`` and ``err_path``; ``returncode`` as Popen's (the
    exit code, or minus the signal that killed it)."""

    def __init__(self, cmd, env, cwd, out_path: str, err_path: str):
        self.args = list(cmd)
        self.returncode = None
        self._ended = threading.Event()
        self.pid = _get_server().start(self, {
            "module": str(cmd[2]), "args": [str(a) for a in cmd[3:]], "env": dict(env),
            "cwd": cwd, "out": out_path, "err": err_path})

    def _set_exit(self, code: int) -> None:
        self.returncode = code
        self._ended.set()

    def poll(self):
        return self.returncode if self._ended.is_set() else None

    def wait(self, timeout: float | None = None) -> int:
        if not self._ended.wait(timeout):
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode

    def send_signal(self, sig) -> None:
        if not self._ended.is_set():
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:   # ended between the check and the signal
                pass

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class _Server:
    """The client's end: requests written under a lock, replies read by one thread."""

    def __init__(self):
        req_r, self._req_w = os.pipe()
        self._rep_r, rep_w = os.pipe()
        self.proc = subprocess.Popen([sys.executable, "-m", __name__, str(req_r), str(rep_w)],
                                     pass_fds=(req_r, rep_w), env=child_env(),
                                     stdin=subprocess.DEVNULL)
        os.close(req_r)
        os.close(rep_w)
        self._lock = threading.Lock()
        self._next = 0
        self._starting: dict = {}    # request id -> [event, pid]
        self._running: dict = {}     # pid -> ForkedProcess
        self._early: dict = {}       # pid -> exit code heard before its start reply was taken
        self._alive = True
        threading.Thread(target=self._read, name="fork-server-replies", daemon=True).start()

    def close(self, timeout: float = 5.0) -> None:
        """End the server (its request pipe closed) and reap it, so that it does not outlive
        the client."""
        with self._lock:               # no request after this; the fd closed once (its
            self._alive = False        # number may name another file afterwards)
            fd, self._req_w = self._req_w, None
        if fd is not None:
            os.close(fd)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def start(self, process: ForkedProcess, spec: dict) -> int:
        with self._lock:
            if not self._alive:
                raise OSError("the fork server has ended")
            self._next += 1
            rid = self._next
            slot = [threading.Event(), None]
            self._starting[rid] = slot
            os.write(self._req_w, (json.dumps(dict(spec, id=rid)) + "\n").encode())
        if not slot[0].wait(60.0) or slot[1] is None:
            raise OSError("the fork server did not start the process")
        pid = slot[1]
        with self._lock:
            if pid in self._early:
                process._set_exit(self._early.pop(pid))
            else:
                self._running[pid] = process
        return pid

    def _read(self) -> None:
        buf = b""
        while True:
            data = os.read(self._rep_r, 65536)
            if not data:
                break
            buf += data
            *lines, buf = buf.split(b"\n")
            for line in lines:
                kind, a, b = line.decode().split()
                with self._lock:
                    if kind == "start":
                        slot = self._starting.pop(int(a))
                        slot[1] = int(b)
                        slot[0].set()
                    else:
                        p = self._running.pop(int(a), None)
                        if p is None:
                            self._early[int(a)] = int(b)
                        else:
                            p._set_exit(int(b))
        with self._lock:   # the server died: no exit status will come (255, as multiprocessing)
            self._alive = False
            for slot in self._starting.values():
                slot[0].set()
            for p in self._running.values():
                p._set_exit(255)
            self._running.clear()


def _get_server() -> _Server:
    global _server
    with _server_lock:
        if _server is None or not _server._alive:
            _server = _Server()
            atexit.register(_server.close)
        return _server


def shutdown(timeout: float = 5.0) -> None:
    """End this process's fork server, if it started one, and reap it (its CPU, and that of the
    children it reaped, then counts among this process's children)."""
    global _server
    with _server_lock:
        server, _server = _server, None
    if server is not None:
        server.close(timeout)


def serve(req_fd: int, rep_fd: int) -> None:
    """The server's loop: fork a child per request, report each child's exit; return when the
    request pipe closes. A child never returns from here."""
    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:
            pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # a terminal's Ctrl-C is for the children
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)   # its byte on wake_w ends select()
    buf = b""
    while True:
        ready, _, _ = select.select([req_fd, wake_r], [], [], 1.0)
        if wake_r in ready:
            while True:
                try:
                    if not os.read(wake_r, 512):
                        break
                except BlockingIOError:
                    break
        _reap(rep_fd)
        if req_fd not in ready:
            continue
        data = os.read(req_fd, 1 << 20)
        if not data:
            return
        buf += data
        *lines, buf = buf.split(b"\n")
        for line in lines:
            spec = json.loads(line)
            pid = os.fork()
            if pid == 0:
                os.close(req_fd)
                os.close(rep_fd)
                os.close(wake_r)
                os.close(wake_w)
                _child(spec)               # ends the child
            os.write(rep_fd, f"start {spec['id']} {pid}\n".encode())


def _reap(rep_fd: int) -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        os.write(rep_fd, f"exit {pid} {os.waitstatus_to_exitcode(status)}\n".encode())


def _child(spec: dict) -> None:
    """In the forked child: the signal handling, environment, directory and output files of a
    new interpreter, then the module's ``main()`` as ``python -m`` runs it."""
    signal.set_wakeup_fd(-1)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    os.environ.clear()
    os.environ.update(spec["env"])
    if spec.get("cwd"):
        os.chdir(spec["cwd"])
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    for fd, path in ((1, spec["out"]), (2, spec["err"])):
        f = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        os.dup2(f, fd)
        os.close(f)
    sys.stdout.reconfigure(line_buffering=True)   # as PYTHONUNBUFFERED: nothing lost to a kill
    mod = importlib.import_module(spec["module"])
    sys.argv = [getattr(mod, "__file__", None) or spec["module"], *spec["args"]]
    code = 1
    try:
        code = mod.main()
    except SystemExit as exc:
        code = exc.code
        if isinstance(code, str):     # sys.exit("message"): the interpreter prints it, exits 1
            print(code, file=sys.stderr)
    except BaseException:   # a bug: its traceback and 1, as the interpreter gives them
        traceback.print_exc()
    finally:
        # The node has shut rclpy down; the interpreter's finalisation is skipped, as
        # multiprocessing does in its children: in a forked child, C++ static destructors
        # crashed (SIGSEGV) after a start error that a real process exits from with 2.
        sys.stdout.flush()
        sys.stderr.flush()
        ctypes.CDLL(None).fflush(None)
        os._exit(code if isinstance(code, int) else (0 if code is None else 1))


if __name__ == "__main__":
    serve(int(sys.argv[1]), int(sys.argv[2]))

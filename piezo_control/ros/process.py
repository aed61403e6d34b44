"""The ``main`` of every executable of the package: ``--help`` without ROS (quiet on a closed
pipe), rclpy init, the node(s) built (a :class:`~piezo_control.ros.parameters.StartupError` is
one line on stderr and exit code 2; arguments rcl cannot parse, and a node the middleware
cannot create, likewise), spinning until SIGINT or SIGTERM, then each node's exit report, ``destroy_node()`` (the node leaves the graph),
``rclpy.try_shutdown()`` and exit code 0, however many SIGINT/SIGTERM come during the teardown
(from then on they are ignored); a bug is its traceback and exit code 1. A node with nothing to
save or make safe at its end (``teardown_timeout``: the trajectory and the simulated plant) does
not wait on the middleware's teardown beyond that long: Fast DDS's destruction of a service has
been seen to block for more than 10 s at exit; the node then says so in one line and exits
with its code. A signal only sets a stop flag (taken
by a watcher thread, which also wakes the executor), checked between executor slices of at most
:data:`SPIN_SLICE_S`: rclpy's own handlers shut the context down under a running callback, and
the EventsExecutor's ``spin()`` never returns on them.
"""

from __future__ import annotations

import faulthandler
import gc
import os
import re
import select
import signal
import sys
import tempfile
import threading
import traceback
import warnings
from typing import Any, Callable, Sequence

import rclpy
from rclpy.task import Future
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerOptions

from piezo_control.core.params import Schema
from piezo_control.ros.parameters import StartupError, help_text

SPIN_SLICE_S = 0.1         # the longest the spin loop stays in the executor between checks
TEARDOWN_S = 5.0           # teardown_timeout of the nodes that take one: within the graph
                           # runner's 10 s stop timeout
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class ArgvContext(Context):
    """An rclpy context that remembers the command line it was initialised with, so a
    :class:`~piezo_control.ros.parameters.SchemaParameters` can read its params files."""

    def __init__(self, argv: Sequence[str] | None = None):
        super().__init__()
        self.argv = list(sys.argv if argv is None else argv)


def make_executor(context=None):
    """The ``EventsExecutor`` where it imports, else the ``SingleThreadedExecutor``
    (``PIEZO_EXECUTOR=single`` forces it; see BENCHMARKS.md for the measured difference)."""
    if os.environ.get("PIEZO_EXECUTOR", "events").strip().lower() != "single":
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except (ImportError, AttributeError):  # pragma: no cover - older rclpy
            pass
    return SingleThreadedExecutor(context=context)


def spin(executor, context=None, until: Callable[[], bool] | None = None, node=None,
         wake_hook: Callable | None = None) -> None:
    """Spin until the context shuts down or ``until()`` becomes true.

    With ``node``, the executor stays in its own loop (``spin_until_future_complete``: no
    return to Python between callbacks, which ``spin_once`` costs at every event) and a timer of
    ``node`` every :data:`SPIN_SLICE_S` completes the future from the executor's thread once
    ``until()`` holds; the slices' timeout still bounds the wait should the timer not run.
    ``wake_hook(check)`` (with ``node``) is given a callable another thread may call to end the
    spin at once once ``until()`` holds (it completes the future the executor waits on; the
    EventsExecutor takes no guard condition), and ``None`` when spinning ends.
    Without ``node``: ``spin_once`` slices."""
    ok = (context.ok if context is not None else rclpy.ok)
    if node is None:
        while ok() and not (until is not None and until()):
            executor.spin_once(timeout_sec=SPIN_SLICE_S)
        return
    done = Future()
    lock = threading.Lock()   # check() runs on the executor's thread and on the watcher's

    def check() -> None:
        with lock:
            if until is not None and until() and not done.done():
                done.set_result(True)

    timer = node.create_timer(SPIN_SLICE_S, check)
    if wake_hook is not None:
        wake_hook(check)
    try:
        while ok() and not done.done() and not (until is not None and until()):
            executor.spin_until_future_complete(done, timeout_sec=10 * SPIN_SLICE_S)
    finally:
        if wake_hook is not None:
            wake_hook(None)
        node.destroy_timer(timer)


def wants_help(argv: Sequence[str]) -> bool:
    """``-h``/``--help`` among the program's own arguments (before ``--ros-args``)."""
    for tok in list(argv)[1:]:
        if tok == "--ros-args":
            return False
        if tok in ("-h", "--help"):
            return True
    return False


def print_help(text: str) -> int:
    """Print ``text`` to stdout; 0, also when the reader closed the pipe early (``--help | head
    -3``): the rest is dropped quietly, not a BrokenPipeError traceback, and stdout goes to
    /dev/null so that the interpreter's flush at exit does not fail again (the Python
    documentation's recipe, signal module, "Note on SIGPIPE"). 0, not 1: the reader had what it
    asked for, and ``ros2 run`` writes a line of its own into the same closed pipe (a second
    traceback) when its child fails."""
    try:
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    return 0


def main(node_factory: Callable[..., Any], node_name: str, args=None,
         schemas: Sequence[Schema] = (), until: Callable[[Any], bool] | None = None,
         after: Callable[[Any], int] | None = None,
         teardown_timeout: float | None = None) -> int:
    """Run the node (or the sequence of nodes) ``node_factory(context=...)`` builds, on one
    executor, and return the exit code (see the module docstring). A node with a finite job
    ends it with ``until(node)`` (checked every slice: spinning stops when true) and
    ``after(node)``, called once ROS is shut down unless the start failed, gives the exit code.
    The process is meant to end then: the stop signals are ignored from then on and the garbage
    collector is frozen (``gc.freeze()``) on the way out."""
    argv = list(sys.argv if args is None else args)
    if wants_help(argv):
        return print_help(help_text(node_name, schemas))
    faulthandler.register(signal.SIGUSR1, all_threads=True)   # kill -USR1: stacks to stderr
    context = ArgvContext(argv)
    # A stop signal, whichever thread the kernel gives it to, is written by Python's C-level
    # handler to a wakeup fd; a watcher thread reads it, sets the stop flag and wakes the
    # executor (the main thread may be inside the executor for a while).
    previous = {s: signal.signal(s, _ignore) for s in STOP_SIGNALS}
    watcher = _SignalWatcher()
    try:
        try:
            _init_quietly(argv, context)
        except Exception as exc:  # RCLError: a params file or a -p rule rcl cannot parse
            print(f"{node_name}: invalid arguments: {_rcl_reason(exc)}", file=sys.stderr,
                  flush=True)
            return 2
        return _run(node_factory, node_name, context, watcher, until, after, teardown_timeout)
    finally:
        # The process ends now, and a stop signal has nothing left to stop. Ignored (SIG_IGN),
        # not the previous handlers: ``ros2 launch`` in a terminal gets a node two SIGINTs (the
        # terminal's to the process group, then launch's own), and the second, 10-100 ms later,
        # raised KeyboardInterrupt after this or, once the interpreter's finalisation had reset
        # Python's handlers to SIG_DFL, killed the node (exit code -2); finalisation keeps
        # SIG_IGN.
        for s in previous:
            signal.signal(s, signal.SIG_IGN)
        watcher.close()
        sys.stdout.flush()
        sys.stderr.flush()
        # everything is shut down and flushed: the interpreter's final collections need not
        # walk the heap of every imported module again (most of an exit's CPU otherwise)
        gc.freeze()


def _ignore(signum, frame) -> None:
    """The handler of a stop signal that reached Python anyway: the watcher has it."""


class _SignalWatcher:
    """Reads the stop signals from Python's wakeup fd in a thread of its own: ``stop`` lists
    those received; ``wake`` (once set, see :func:`spin`) is called on one."""

    def __init__(self):
        self.stop: list = []
        self._wake = None
        self._lock = threading.Lock()   # wake() is never called once spin() has taken it back
        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)
        self._previous_fd = signal.set_wakeup_fd(self._write, warn_on_full_buffer=False)
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="signal-watcher", daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        while not self._closed.is_set():
            ready, _, _ = select.select([self._read], [], [], SPIN_SLICE_S)
            if not ready:
                continue
            data = os.read(self._read, 64)
            self.stop.extend(b for b in data if b in STOP_SIGNALS)
            with self._lock:
                if self.stop and self._wake is not None:
                    self._wake()

    def set_wake(self, wake: Callable | None) -> None:
        with self._lock:
            self._wake = wake

    def close(self) -> None:
        self._closed.set()
        try:
            os.write(self._write, b"\0")   # out of select() now, not after SPIN_SLICE_S
        except OSError:
            pass
        self._thread.join()
        signal.set_wakeup_fd(self._previous_fd)
        os.close(self._read)
        os.close(self._write)


def _teardown_guard(node_name: str, timeout: float | None, code: Callable[[], int]):
    """A daemon timer that ends the process with ``code()`` should the teardown take longer
    than ``timeout`` (None: no guard); ``cancel()`` it once the teardown returned."""
    if timeout is None:
        return None

    def fire() -> None:
        print(f"{node_name}: the middleware's teardown did not return within {timeout:g} s; "
              "exiting without it (the node's work is done)", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(code())
    guard = threading.Timer(timeout, fire)
    guard.daemon = True
    guard.start()
    return guard


def _run(node_factory, node_name: str, context, watcher, until=None, after=None,
         teardown_timeout: float | None = None) -> int:
    stop = watcher.stop
    nodes: list = []
    first = None
    executor = None
    code = 0
    try:
        built = _build(node_factory, context)
        nodes = list(built) if isinstance(built, (list, tuple)) else [built]
        first = nodes[0]
        if not stop:
            executor = make_executor(context)
            for node in nodes:
                executor.add_node(node)
            spin(executor, context, node=nodes[0], wake_hook=watcher.set_wake,
                 until=lambda: bool(stop) or (until is not None and until(first)))
    except StartupError as exc:
        print(f"{node_name}: {exc}", file=sys.stderr, flush=True)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # a bug (not a bad parameter): its traceback, never a silent exit 0
        traceback.print_exc()
        code = 1
    finally:
        _exit_reports(nodes)
        guard = _teardown_guard(node_name, teardown_timeout, lambda: code)
        if executor is not None:
            for node in nodes:
                executor.remove_node(node)
            executor.shutdown()
            del executor   # freed here, while rclpy is up, not at interpreter exit
        for node in nodes:
            node.destroy_node()
        del nodes
        rclpy.try_shutdown(context=context)
        if guard is not None:
            guard.cancel()
    if code == 0 and after is not None and first is not None:
        code = after(first)
    return code


def _build(node_factory, context):
    """``node_factory(context=context)``; a node the middleware cannot create (security
    enforced on a DDS built without it, a participant it cannot open) is a
    :class:`StartupError` in one line, without rclpy's warning about the half-made node."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Failed to fini", RuntimeWarning)
        try:
            return node_factory(context=context)
        except _rclpy.RCLError as exc:
            lines = _rcl_reason(exc).removeprefix("error creating node: ").splitlines()
            raise StartupError("cannot create the node: "
                               + "; ".join(line.strip() for line in lines if line.strip())
                               ) from None


def _exit_reports(nodes: Sequence) -> None:
    """Each node's ``exit_report()`` line, logged under its own (namespaced) logger."""
    for node in nodes:
        report = getattr(node, "exit_report", None)
        try:
            text = report() if report is not None else None
            if text:
                node.get_logger().info(text)
        except Exception as exc:  # never block the exit
            print(f"{node.get_name()}: exit report failed: {type(exc).__name__}: {exc}",
                  file=sys.stderr, flush=True)


def _init_quietly(argv: Sequence[str], context) -> None:
    """``rclpy.init`` with what rcl writes to stderr held back: on arguments it cannot parse
    it logs a line of its own before raising, and the caller prints the one line instead.
    Whatever it writes on a successful init is passed on."""
    sys.stderr.flush()
    saved = os.dup(2)
    ok = False
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            rclpy.init(args=argv, context=context,
                       signal_handler_options=SignalHandlerOptions.NO)
            ok = True
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if ok:
                held.seek(0)
                text = held.read()
                if text:
                    os.write(2, text)


def _rcl_reason(exc: Exception) -> str:
    """rcl's message without its prefix and source locations (``, at /path/file.c:123``)."""
    text = str(exc).strip().removeprefix("failed to initialize rcl: ")
    return re.sub(r", at [^,]*:\d+", "", text).strip() or type(exc).__name__

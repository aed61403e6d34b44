"""The real-time loop in a process of its own, the ROS side's proxy of it.

In one process the loop's thread shares the interpreter's lock with the ROS side: a thread
that holds it when the loop wakes (a callback, or one descheduled by other load while holding
it) makes the tick late, by milliseconds on a loaded machine (``python -m bench.loop_alone``:
FIFO alone 0.05 % of ticks late, beside a thread busy 2 ms at 50 Hz 1.3 %). So by default the
loop runs in a child process that imports no rclpy (``multiprocessing``, *spawn*: nothing of the
parent's threads or middleware comes along), and :class:`LoopProcess` gives the ROS side the
same interface a :class:`~piezo_control.realtime.loop.RealtimeLoop` does:

* the samples: the :class:`~piezo_control.realtime.handover.SampleRing` lives in shared memory
  (``multiprocessing.shared_memory``): the loop writes it, the ROS side reads it, no copy
  through a pipe and no lock;
* everything else goes over one pipe: to the child setpoints, calls of the cycle's methods
  (waited for, their result or error back) and stop; from it log lines, refused setpoints,
  ``~/state``'s terms, the ground truth, a status every :data:`STATUS_S` and the end. In the
  child a receiving thread and a sending thread do the pipe's work, blocked or asleep between
  messages, so the loop's thread never makes a system call for it.

The child ignores SIGINT and SIGTERM (a terminal sends them to the whole group): the parent
stops it, and a parent that dies closes the pipe, which stops the child the same way (ramp to
the safe voltage, write it, stop the driver). No rclpy.
"""

from __future__ import annotations

import itertools
import multiprocessing
import signal
import threading
import time
from dataclasses import dataclass, field
from multiprocessing import shared_memory

from piezo_control.realtime.driver import DriverError
from piezo_control.realtime.handover import Mailbox, SampleRing, Slot

STATUS_S = 0.1          # the child's status (counters, cycle) this often
SEND_S = 0.02           # the child's sending thread wakes this often
START_TIMEOUT_S = 60.0  # spawning an interpreter and importing numpy on a loaded machine


def spec_width(spec) -> int:
    """The columns of the loop's sample rows for ``spec`` (one joint, or several)."""
    from piezo_control.core.schemas import CONTROLLER
    from piezo_control.realtime.handover import sample_fields
    joints = CONTROLLER.joints(spec.values)
    return len(sample_fields(joints if len(joints) > 1 else None))


@dataclass
class LoopSpec:
    """What the child needs to build the loop (all of it picklable)."""

    driver: str                 # the driver's entry-point name
    driver_values: dict
    values: dict                # the controller's parameters
    period_ns: int
    epoch_ns: int
    state_every: int
    capacity: int
    sched: dict = field(default_factory=dict)
    spin_ns: int = 0
    bumpless_start: bool = True
    stall_ns: int | None = None     # RealtimeLoop's: a tick later than this is a stall


class LoopProcess:
    """The ROS side's handle of the loop in its own process (see the module docstring)."""

    def __init__(self, spec: LoopSpec):
        self.spec = spec
        self.epoch_ns = spec.epoch_ns
        self.width = spec_width(spec)
        self._shm = shared_memory.SharedMemory(create=True,
                                               size=SampleRing.nbytes(spec.capacity, self.width))
        self.ring = SampleRing(spec.capacity, self._shm.buf, self.width)
        self.logs, self.refused = Mailbox(), Mailbox()
        self.state, self._gt, self._status = Slot(), Slot(), Slot()
        self.finished = threading.Event()
        self._started = threading.Event()
        self._replies: dict = {}
        self._ids = itertools.count()
        self._send_lock = threading.Lock()
        self.error = None
        self.v = spec.values["safe_voltage"]
        self.counters = {"ticks": 0, "late_ticks": 0, "skipped": 0, "stalls": 0,
                         "driver_errors": 0, "max_late_ns": 0, "cpu_ns": 0, "error": None}
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=child_main, args=(spec, child, self._shm.name),
                                 name="piezo_rt_loop", daemon=True)
        self._child_conn = child
        self._reader = threading.Thread(target=self._read, name="piezo_rt_reader", daemon=True)

    # -- the interface of RealtimeLoop ----------------------------------------------------------
    def start(self) -> None:
        """Start the child and wait until its loop runs (or say why it cannot)."""
        self._proc.start()
        self._child_conn.close()
        self._reader.start()
        if not self._started.wait(START_TIMEOUT_S) or self.finished.is_set():
            self.stop(1.0)
            raise DriverError(self.error or f"the loop's process did not start within "
                                            f"{START_TIMEOUT_S:g} s")

    @property
    def running(self) -> bool:
        return self._started.is_set() and not self.finished.is_set()

    def post(self, item) -> None:
        self._send(("post", item))

    def request(self, kind: str, arg=None, timeout: float = 1.0):
        if kind != "call" or not self.running:
            raise RuntimeError(f"the real-time loop is not running ({self.error or 'stopped'})")
        rid = next(self._ids)
        done = threading.Event()
        self._replies[rid] = [done, None, None]
        self._send(("call", rid, arg))
        if not done.wait(timeout):
            self._replies.pop(rid, None)
            raise TimeoutError(f"the real-time loop did not take '{arg[0]}' within {timeout} s")
        _, result, error = self._replies.pop(rid)
        if error is not None:
            raise error
        return result

    def stop(self, timeout: float = 2.0) -> bool:
        try:
            self._send(("stop",))
        except (OSError, ValueError):
            pass
        self._proc.join(timeout)
        ok = not self._proc.is_alive()
        if not ok:
            self._proc.kill()
            self._proc.join(1.0)
        self.finished.wait(0.5)
        self._close()
        return ok

    def status(self):
        return self._status.get()

    def ground_truth_sample(self):
        return self._gt.get()

    @property
    def vs(self) -> list:
        """The voltage last written to each joint (the child's last count)."""
        return self.counters.get("vs") or [self.v]

    def __getattr__(self, name):          # ticks, late_ticks, ...: the child's last count
        counters = self.__dict__.get("counters", {})
        if name in counters and name != "error":
            return counters[name]
        raise AttributeError(name)

    @property
    def cpu_per_tick_us(self) -> float:
        c = self.counters
        return c["cpu_ns"] / c["ticks"] * 1e-3 if c["ticks"] else float("nan")

    # -- the pipe -------------------------------------------------------------------------------
    def _send(self, msg) -> None:
        with self._send_lock:
            self._conn.send(msg)

    def _read(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            if kind == "log":
                self.logs.post(msg[1])
            elif kind == "refused":
                self.refused.post(msg[1])
            elif kind == "state":
                self.state.set(msg[1])
            elif kind == "gt":
                self._gt.set(msg[1])
            elif kind == "status":
                self._status.set(msg[1])
                self.counters = msg[2]
                self.error = msg[2]["error"]
                self.v = msg[3]
            elif kind == "reply":
                entry = self._replies.get(msg[1])
                if entry is not None:
                    entry[1], entry[2] = msg[2], msg[3]
                    entry[0].set()
            elif kind == "started":
                self._status.set(msg[1])
                self._started.set()
            elif kind == "finished":
                if msg[2] is not None:
                    self.counters, self.v = msg[2], msg[3]
                self.error = msg[1] or self.counters["error"]
                break
        self.finished.set()
        self._started.set()

    def _close(self) -> None:
        self.ring.release()
        try:
            self._conn.close()
        except OSError:
            pass
        try:
            self._shm.close()
            self._shm.unlink()
        except (FileNotFoundError, BufferError):
            pass


# --- the child -----------------------------------------------------------------------------------

PROCESS_NAME = b"piezo_rt_loop"   # the loop's process in ps, top and /proc/<pid>/comm


def _name_process() -> None:
    try:
        import ctypes
        ctypes.CDLL(None).prctl(15, PROCESS_NAME, 0, 0, 0)     # PR_SET_NAME
    except (OSError, AttributeError):
        pass


def child_main(spec: LoopSpec, conn, shm_name: str) -> None:
    """The loop's process: build driver, cycle and loop, run the loop in this (main) thread."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)     # the parent stops the loop, not the terminal
    _name_process()
    from piezo_control.core.joints import cycle_for
    from piezo_control.realtime import driver as drivers
    from piezo_control.realtime.clock import MonotonicClock
    from piezo_control.realtime.loop import RealtimeLoop, Request

    lock = threading.Lock()

    def send(msg) -> None:
        with lock:
            try:
                conn.send(msg)
            except (OSError, ValueError):
                pass

    shm = shared_memory.SharedMemory(name=shm_name)
    ring = SampleRing(spec.capacity, shm.buf, spec_width(spec))
    loop = None
    try:
        factory = drivers.load(spec.driver)
        clock = MonotonicClock(spec.spin_ns)
        driver = factory(spec.driver_values, clock)
        drivers.check_joint_limits(driver, spec.values)
        cycle = cycle_for(spec.values, origin_ns=None)
        if spec.bumpless_start:
            cycle.start_from_safe_voltage()
        loop = RealtimeLoop(driver, cycle, spec.period_ns, clock, epoch_ns=spec.epoch_ns,
                            state_every=spec.state_every, ring=ring, sched=spec.sched,
                            stall_ns=spec.stall_ns)
    except Exception as exc:
        send(("finished", f"stage driver {spec.driver!r}: {exc}", None, None))
        ring.release()
        shm.close()
        conn.close()
        return

    def counters():
        return ({"ticks": loop.ticks, "late_ticks": loop.late_ticks, "skipped": loop.skipped,
                 "stalls": loop.stalls, "driver_errors": loop.driver_errors,
                 "max_late_ns": loop.max_late_ns, "cpu_ns": loop.cpu_ns, "error": loop.error,
                 "vs": list(loop.vs)}, loop.v)

    def receive() -> None:           # the parent's commands, into the loop's mailbox
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                msg = ("stop",)      # the parent is gone: stop the stage safely
            if msg[0] == "stop":
                loop._stop.set()
                return
            if msg[0] == "post":
                loop.inbox.post(msg[1])
            elif msg[0] == "call":
                req = Request("call", msg[2])
                loop.inbox.post(req)
                threading.Thread(target=reply, args=(msg[1], req), daemon=True).start()

    def reply(rid, req) -> None:
        while not req.done.wait(0.1):
            if loop.finished.is_set():
                req.error = RuntimeError("the real-time loop stopped")
                break
        send(("reply", rid, req.result, req.error))

    def sending() -> None:           # what the loop made, to the parent
        last_state = last_gt = None
        next_status = 0.0
        while not loop.finished.wait(SEND_S):
            while len(loop.logs):
                send(("log", loop.logs.take()))
            while len(loop.refused):
                send(("refused", loop.refused.take()))
            st = loop.state.get()
            if st is not None and st is not last_state:
                last_state = st
                send(("state", st))
            gt = loop.ground_truth_sample()
            if gt is not None and gt is not last_gt:
                last_gt = gt
                send(("gt", gt))
            now = time.monotonic()
            if now >= next_status:
                next_status = now + STATUS_S
                send(("status", loop.status(), *counters()))

    threading.Thread(target=receive, name="piezo_rt_receive", daemon=True).start()
    sender = threading.Thread(target=sending, name="piezo_rt_send", daemon=True)
    started = threading.Thread(target=_announce, args=(loop, send), daemon=True)
    started.start()
    sender.start()
    try:
        loop.run()
    finally:
        sender.join(1.0)
        while len(loop.logs):
            send(("log", loop.logs.take()))
        send(("status", loop.status(), *counters()))
        send(("finished", loop.error if not loop.ticks else None, *counters()))
        ring.release()
        shm.close()
        conn.close()


def _announce(loop, send) -> None:
    """'started' once the loop runs (its first tick), or nothing when it never does."""
    while not loop.running and not loop.finished.is_set():
        time.sleep(0.005)
    if loop.running:
        send(("started", loop.status()))


__all__ = ["LoopProcess", "LoopSpec", "PROCESS_NAME", "child_main"]

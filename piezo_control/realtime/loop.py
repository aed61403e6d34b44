"""The real-time loop: read -> update -> write at ``fs`` in one thread, as ros2_control runs it.

:class:`RealtimeLoop` runs, in a thread of its own, one tick per deadline ``t0 + k T`` on the
loop's clock (absolute deadlines: a late tick does not move the grid; the deadlines it slept
through are skipped and counted), or, with a driver whose sample clock paces the loop
(``wait_sample``, :mod:`piezo_control.realtime.driver`), one tick per sample clock, its deadline
the instant the driver's wait returns, under the same rules. It drives every joint of the
controller (a :class:`~piezo_control.core.cycle.ControlCycle`, or the
:class:`~piezo_control.core.joints.JointCycles` of several) through one stage driver, as
ros2_control's controller_manager reads every joint of a hardware component, updates, then
writes every joint. A tick is :meth:`RealtimeLoop.update`, one screen:

1. take what the ROS side posted (:class:`~piezo_control.realtime.handover.Mailbox`: setpoints,
   gains, enable, reset), in order;
2. **read** the stage driver once: the instant and a position per joint (a one-channel driver's
   ``(t_ns, x)`` is the one joint's);
3. **update** every joint: a new finite sample goes through the sensor-gap rules and the
   joint's controller (the same function the topic node calls); no new sample (the driver's
   instant did not advance, or that channel's NaN) is a gap (hold after ``sensor_timeout``,
   ramp to the safe voltage after ``safe_timeout``); a driver exception is the safe state of
   every joint at once, and so is one joint's safe state (its channel's gap, its travel
   limits): the other joints ramp with it and leave it when it does;
4. **write** every joint's voltage to the driver in one call (with the law's course, where the
   driver's output can follow it while the loop is late: ``write_course``);
5. the sample into the :class:`~piezo_control.realtime.handover.SampleRing` (every sample, for
   the record and the live views; every joint's columns in one row) and, every
   ``state_every`` samples, the controller's terms and the tick's lateness into a
   :class:`~piezo_control.realtime.handover.Slot` for ``~/state``.

Counters, plain integers the ROS side reads (it makes the rates and the verdicts of them,
:mod:`~piezo_control.realtime.health`, so the loop pays for none): ``ticks``, ``late_ticks``
(woken more than a period after the deadline), ``skipped`` (deadlines slept through),
``stalls`` (ticks later than ``stall_ns``), ``max_late_ns``, ``driver_errors``.

Times: the driver's instants are on the loop's clock (monotonic); the reference and the stamps
are ROS time, ``t_ns + epoch_ns`` with ``epoch_ns`` fixed at start, so setpoint stamps mean
what they mean to joint_trajectory_controller and a clock step of the system never bends the
grid. Logging is queued (``logs``) and written by the ROS side. On :meth:`stop` the loop ramps to
the safe voltage (at most ``STOP_RAMP_S``), writes it and stops the driver. The thread's own
scheduling (:mod:`~piezo_control.realtime.sched`) is applied in the thread. No rclpy.
"""

from __future__ import annotations

import math
import threading
import time

from piezo_control.realtime.driver import Channels
from piezo_control.realtime.handover import (DRIVER_ERROR, ENABLED, HOLD, NO_SAMPLE, SAFE_STATE,
                                             Mailbox, SampleRing, Slot, sample_fields)
from piezo_control.realtime.sched import make_thread_realtime

STOP_RAMP_S = 1.0        # on stop: the longest ramp to the safe voltage before it is written
CPU_EVERY = 256          # ticks between two reads of the thread's CPU time (a system call)
NAN = float("nan")


class Request:
    """A command for the loop that the ROS side may wait on (``done`` set once applied)."""

    __slots__ = ("kind", "arg", "done", "result", "error")

    def __init__(self, kind: str, arg=None):
        self.kind, self.arg = kind, arg
        self.done = threading.Event()
        self.result = self.error = None


class RealtimeLoop:
    """The loop (see the module docstring). ``cycle``: a ``ControlCycle`` (one joint) or a
    ``JointCycles``; ``driver``: a stage driver (``piezo_control.realtime.driver``), one- or
    multi-channel; ``clock``: ``now_ns``/``sleep_until``."""

    def __init__(self, driver, cycle, period_ns: int, clock, *, epoch_ns: int = 0,
                 state_every: int = 50, ring: SampleRing | None = None, sched: dict | None = None,
                 max_ticks: int | None = None, stall_ns: int | None = None):
        self.driver = driver
        self.cycle = cycle
        self.cycles = list(getattr(cycle, "cycles", (cycle,)))
        self.joints = tuple(getattr(cycle, "joints", ("",)))
        self.io = Channels(driver, self.joints)          # the driver's channels, in our order
        cycle.log = self._log
        if hasattr(driver, "log"):    # a driver with something to say says it in the loop's log
            driver.log = self._log
        self.period_ns = int(period_ns)
        self.clock = clock
        self.epoch_ns = int(epoch_ns)
        self.state_every = max(1, int(state_every))
        n = len(self.cycles)
        self.fields = sample_fields(self.joints if n > 1 else None)
        self.ring = ring if ring is not None else SampleRing(width=len(self.fields))
        if self.ring.width != len(self.fields):
            raise ValueError(f"the sample ring has {self.ring.width} columns, the loop's rows "
                             f"{len(self.fields)}")
        self.inbox = Mailbox()
        self.logs = Mailbox()
        self.refused = Mailbox()      # (reason, detail) of setpoints the reference refused
        self.state = Slot()           # (t_ns, terms, x, x_d, x_d_dot, x_d_ddot, flags, late_ns)
        self.sched = dict(sched or {})
        self.max_ticks = max_ticks
        self._stop = threading.Event()
        self._thread = None
        self.running = False
        self.stopping = False         # ramping to the safe voltage before the end
        self.vs = [c.safe_voltage if not c.ctrl.enabled else c.ctrl.last_output
                   for c in self.cycles]              # the voltage written, per joint
        self._forced = [False] * n    # in the safe state because another joint is
        self._flags = [0] * n         # per joint, this tick
        self._last_t = None           # the driver's instant of the last sample taken
        self._faulted = False         # the driver failed and has not had a good tick since
        self._state_count = 0
        # counters (read by the ROS side)
        self.ticks = self.late_ticks = self.skipped = self.driver_errors = 0
        self.max_late_ns = 0
        self.stalls = 0               # ticks later than stall_ns (None: none counted)
        self.stall_ns = (1 << 62) if stall_ns is None else int(stall_ns)
        self.cpu_ns = 0               # the loop thread's CPU time, every CPU_EVERY ticks
        self._cpu0 = 0
        self.error = None             # the last driver error, as text
        self.finished = threading.Event()

    @property
    def v(self) -> float:
        """The voltage written to the first joint (the one joint's)."""
        return self.vs[0]

    # -- the ROS side's calls -----------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="piezo_rt_loop", daemon=True)
        self._thread.start()

    def request_stop(self) -> None:
        """Ask the loop to ramp to the safe voltage and end, without waiting (any thread)."""
        self._stop.set()

    def stop(self, timeout: float = 2.0) -> bool:
        """Ask the loop to ramp to the safe voltage and end; True once it has."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return True

    def post(self, item) -> None:
        """A setpoint for the loop (``("setpoint", traj)``; several joints: ``("setpoint",
        {joint: traj})``), applied at its next tick."""
        self.inbox.post(item)

    def request(self, kind: str, arg=None, timeout: float = 1.0):
        """Post a command and wait until the loop has applied it (or apply it here when the
        loop is not running); its result, or raises its error."""
        req = Request(kind, arg)
        if self.running:
            self.inbox.post(req)
            if not req.done.wait(timeout):
                raise TimeoutError(f"the real-time loop did not take '{kind}' within {timeout} s")
        else:
            self._apply(req)
        if req.error is not None:
            raise req.error
        return req.result

    # -- the thread ---------------------------------------------------------------------------
    def run(self) -> None:
        """The loop's thread: scheduling, then a tick per deadline until stopped."""
        for level, text in make_thread_realtime(**self.sched):
            self._log(level, text)
        self._cpu0 = time.thread_time_ns()   # the thread's CPU before its ticks (imports)
        clock, T = self.clock, self.period_ns
        t0 = clock.now_ns()             # the grid: the driver's start, so a tick late by less
        try:                            # than a period still reads its own sample
            self.driver.start(t0)
        except Exception as exc:        # a driver that cannot start: no loop, said once
            self.error = f"stage driver failed to start: {type(exc).__name__}: {exc}"
            self._log("error", self.error)
            self.finished.set()
            return
        self.running = True
        # a driver whose sample clock paces the loop: its wait is the tick's sleep, the instant
        # it returns the tick's deadline (the lateness and skip rules below apply unchanged)
        wait = getattr(self.driver, "wait_sample", None)
        safe = [c.safe_voltage for c in self.cycles]
        k = 0
        stop_at = None
        try:
            while True:
                if wait is None:
                    deadline = t0 + k * T
                    clock.sleep_until(deadline)
                else:
                    deadline = wait()
                now = clock.now_ns()
                if self._stop.is_set() and stop_at is None:
                    stop_at = now + int(STOP_RAMP_S * 1e9)
                    self.stopping = True
                    self.cycle.begin_stop(now)
                self.update(deadline, now)
                if stop_at is not None and (self.vs == safe or now >= stop_at):
                    break
                if self.max_ticks is not None and self.ticks >= self.max_ticks:
                    break
                late = now - deadline
                if late >= T:           # slept through deadlines: skip them, keep the grid
                    n = late // T
                    self.skipped += n
                    k += n
                k += 1
        finally:
            self.running = False
            self._drain_requests()
            self._write_safe()
            try:
                self.driver.stop()
            except Exception as exc:
                self._log("error", f"stage driver failed to stop: {type(exc).__name__}: {exc}")
            self.cpu_ns = time.thread_time_ns() - self._cpu0
            self.finished.set()

    def update(self, deadline: int, now: int) -> None:
        """One tick: read -> update -> write (see the module docstring)."""
        if self.inbox:                                   # what the ROS side posted
            self._take_requests()
        t_ns, xs, flags = self._read(now)                # read every channel
        vs = self._compute(now, t_ns, xs, flags)         # update every joint
        flags = self._write(now, vs, flags)              # write every channel
        self._record(deadline, now, xs, flags)           # the sample, for the ROS side

    # -- steps of a tick ----------------------------------------------------------------------
    def _read(self, now: int) -> tuple:
        """``(t_ns, xs, flags)``: 0 for a new sample (each joint's NaN is its own gap);
        NO_SAMPLE (the driver's instant did not advance, or every channel is NaN) or
        DRIVER_ERROR (it raised)."""
        try:
            t_ns, xs = self.io.read()
        except Exception as exc:
            self._driver_fault(now, "read", exc)
            return self._last_t, self.io.nan, DRIVER_ERROR
        if self._last_t is None or t_ns > self._last_t:
            for x in xs:
                if x - x == 0.0:            # a sample: its instant is taken
                    self._last_t = t_ns
                    return t_ns, xs, 0
        return self._last_t, xs, NO_SAMPLE

    def _compute(self, now: int, t_ns, xs, flags: int) -> list:
        """Every joint's voltage: its cycle's for a new sample; the gap and fault rules'
        otherwise; every joint in the safe state while one is."""
        cycles = self.cycles
        if flags == DRIVER_ERROR:
            return [c.ramp(now) for c in cycles]        # the safe state, entered by _driver_fault
        if self.stopping or (not flags and self._faulted):
            # ending, or a driver that failed: one whole good tick before the law again
            return [c.ramp(now) for c in cycles]
        forced, per, vs = self._forced, self._flags, self.vs
        out = []
        for i, c in enumerate(cycles):
            x = xs[i]
            if forced[i]:                   # another joint's safe state: ramp while it lasts
                if any(d.safe_state and not forced[j] for j, d in enumerate(cycles)):
                    per[i] = 0
                    out.append(c.ramp(now))
                    continue
                forced[i] = False           # over: leave it as from a gap (computed frozen)
            if flags or x - x != 0.0:       # no new sample: hold, then the safe state
                per[i] = NO_SAMPLE
                ramp = c.watch(now)
                out.append(vs[i] if ramp is None else ramp)
                continue
            per[i] = 0
            c.arrived(now, x)               # leaves a hold (or a stall's) computed frozen
            if c.safe_state:                # a latched fault (beyond the travel limits)
                out.append(c.ramp(now))
            else:
                out.append(c.compute(t_ns + self.epoch_ns, x))
        if len(cycles) > 1:
            self._all_safe_with_one(now, out)
        return out

    def _all_safe_with_one(self, now: int, out: list) -> None:
        """A joint in the safe state by its own rules takes every other joint there (one
        driver: one hardware component, as ros2_control's)."""
        cycles = self.cycles
        src = next((i for i, c in enumerate(cycles) if c.safe_state and not self._forced[i]),
                   None)
        if src is None:
            return
        for i, c in enumerate(cycles):
            if i != src and not c.safe_state:
                self._forced[i] = True
                out[i] = c.fault(now, f"joint {self.joints[src]!r} is in the safe state")

    def _write(self, now: int, vs: list, flags: int) -> int:
        io = self.io
        try:
            if io.takes_course:             # a buffered output: the law's course with it
                io.write_course(vs, [c.course_rate() for c in self.cycles])
            else:
                io.write(vs)
        except Exception as exc:
            self._driver_fault(now, "write", exc)
            self.vs = [c.ramp_voltage for c in self.cycles]
            return flags | DRIVER_ERROR
        self.vs = vs
        if not flags:
            self._faulted = False
        return flags

    def _record(self, deadline: int, now: int, xs, flags: int) -> None:
        """The tick's row into the ring, its lateness counted, the terms now and then."""
        self.ticks += 1
        late = now - deadline
        if late > self.period_ns:
            self.late_ticks += 1
            if late > self.stall_ns:        # on late ticks only: nothing on a tick on time
                self.stalls += 1
        if late > self.max_late_ns:
            self.max_late_ns = late
        t_ns = self._last_t
        stamp = (now if t_ns is None else t_ns) + self.epoch_ns
        known = not flags & (NO_SAMPLE | DRIVER_ERROR)
        cycles, vs, per = self.cycles, self.vs, self._flags
        first = cycles[0]
        origin = first.origin_ns
        t = NAN if origin is None else (stamp - origin) * 1e-9
        work_us = (self.clock.now_ns() - now) * 1e-3
        if len(cycles) == 1:            # one joint: its row (SAMPLE_FIELDS), no lists made
            f = (flags | per[0] | (ENABLED if first.ctrl.enabled else 0)
                 | (HOLD if first.hold else 0) | (SAFE_STATE if first.safe_state else 0))
            self.ring.put(stamp, t, xs[0], vs[0], first.x_d, first.x_d_dot, first.x_d_ddot,
                          self.io.true_position() if known and not per[0] else NAN, f,
                          late * 1e-3, work_us)
        else:
            x_true = self.io.true_positions() if known else self.io.nan
            self.ring.put_joints(stamp, t, xs, vs, cycles, x_true,
                                 [flags | p | self._cycle_flags(c) for p, c in zip(per, cycles)],
                                 late * 1e-3, work_us)
        self._state_count += 1
        if self._state_count >= self.state_every:
            self._state_count = 0
            self.state.set(tuple(
                (stamp, tuple(c.ctrl.terms().values()), xs[i], c.x_d, c.x_d_dot, c.x_d_ddot,
                 flags | per[i] | self._cycle_flags(c), late) for i, c in enumerate(cycles))
                if len(cycles) > 1 else
                (stamp, tuple(first.ctrl.terms().values()), xs[0], first.x_d, first.x_d_dot,
                 first.x_d_ddot, flags | per[0] | self._cycle_flags(first), late))
        if self.ticks % CPU_EVERY == 0:
            self.cpu_ns = time.thread_time_ns() - self._cpu0

    @staticmethod
    def _cycle_flags(c) -> int:
        return ((ENABLED if c.ctrl.enabled else 0) | (HOLD if c.hold else 0)
                | (SAFE_STATE if c.safe_state else 0))

    def _driver_fault(self, now: int, what: str, exc: Exception) -> None:
        self.driver_errors += 1
        self._faulted = True
        channel = getattr(exc, "channel", None)
        where = f" (channel {channel})" if channel is not None else ""
        text = f"stage driver {what} failed{where}: {type(exc).__name__}: {exc}"
        if text != self.error:          # one line per kind of failure, not one per tick
            self.error = text
            self._log("error", text)
        for c in self.cycles:
            c.fault(now, "stage driver error" + where)

    def _write_safe(self) -> None:
        safe = [c.safe_voltage for c in self.cycles]
        try:
            self.io.write(safe)
            self.vs = safe
        except Exception as exc:
            self._log("error", f"stage driver failed to take the safe voltage: "
                               f"{type(exc).__name__}: {exc}")

    def _take_requests(self) -> None:
        inbox = self.inbox
        while len(inbox):
            req = inbox.take()
            self._apply(req)
            if isinstance(req, Request):
                req.done.set()

    def _drain_requests(self) -> None:
        """At the end: the requests still posted are applied (none waits in vain)."""
        self._take_requests()

    def _apply(self, req) -> None:
        """A command of the ROS side, in the loop's thread between two samples: a trajectory
        (``("setpoint", traj)``, or ``{joint: traj}`` for several joints; a refusal goes to
        ``refused``) or a call of one of the cycle's methods (``Request("call", (name,
        args))``, its result or error handed back)."""
        if isinstance(req, Request):
            try:
                if req.kind != "call":
                    raise ValueError(f"unknown request {req.kind!r}")
                name, args = req.arg
                req.result = getattr(self.cycle, name)(*args)
            except Exception as exc:             # handed back to the one who asked
                req.error = exc
            return
        kind, arg = req
        try:
            self.cycle.accept(arg)
        except ValueError as exc:               # Refused: the reference stays
            self.refused.post((getattr(exc, "reason", "refused"), getattr(exc, "detail", "")))

    def _log(self, level: str, text: str) -> None:
        self.logs.post((level, text))

    # -- figures --------------------------------------------------------------------------------
    def status(self):
        """The cycle's :class:`~piezo_control.core.cycle.CycleStatus` (several joints: a
        tuple of them), read off the thread."""
        return self.cycle.snapshot()

    def ground_truth_sample(self):
        f = getattr(self.driver, "ground_truth_sample", None)
        return None if f is None else f()

    @property
    def cpu_per_tick_us(self) -> float:
        return self.cpu_ns / self.ticks * 1e-3 if self.ticks else math.nan


__all__ = ["RealtimeLoop", "Request", "STOP_RAMP_S"]

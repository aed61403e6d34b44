"""What crosses between the real-time loop's thread and the ROS side, with no lock either holds.

ros2_control hands commands to a real-time controller through a ``RealtimeBuffer`` and lets
state out through a ``RealtimePublisher``; in CPython the same guarantees come from operations
the interpreter makes atomic, so neither side ever waits for the other:

* :class:`Mailbox` -- ROS side to loop: ``post(item)`` (a setpoint, a gain change, enable,
  reset), ``take()`` in the loop, oldest first (``collections.deque``'s ``append`` and
  ``popleft`` are atomic). Nothing is dropped: a burst of setpoints is applied in order.
* :class:`SampleRing` -- loop to ROS side: every sample as one row of :data:`SAMPLE_FIELDS`
  in a ring allocated once (``put`` writes floats into an ``array('d')`` and then bumps the
  count: no allocation per sample). ``read(since)`` copies the rows after ``since`` as a numpy
  array; rows the loop overwrote before the reader came (the ring is ``capacity`` samples,
  1.6 s at 2.5 kHz by default) are counted in ``lost``, never returned torn.
* :class:`Slot` -- the newest value of something the loop makes now and then (the
  controller's terms for ``~/state``, :func:`state_values`; a simulator's ground truth): one
  reference assignment.
"""

from __future__ import annotations

from array import array
from collections import deque

import numpy as np

NAN = float("nan")

#: the columns of a recorded sample (``~/samples``, :mod:`piezo_control.analysis`): its instant
#: as ``builtin_interfaces/Time`` (``sec``, ``nanosec``: exact in float64), the controller's
#: time (``t``, s since its origin: what the law was given, so a replay is exact), the measured
#: position, the voltage written, the reference used, the true position (NaN where the driver
#: does not know it), the state flags, the tick's lateness and the loop's work for it
SAMPLE_FIELDS = ("sec", "nanosec", "t", "x", "v_in", "x_d", "x_d_dot", "x_d_ddot", "x_true",
                 "flags", "late_us", "work_us")
N_FIELDS = len(SAMPLE_FIELDS)
#: bits of the ``flags`` column
ENABLED, HOLD, SAFE_STATE, DRIVER_ERROR, NO_SAMPLE = 1, 2, 4, 8, 16
#: the columns of :data:`SAMPLE_FIELDS` that are one joint's; a loop of several joints has one
#: set of them per joint, named ``<joint>.<field>``, between ``t`` and ``late_us``
JOINT_FIELDS = ("x", "v_in", "x_d", "x_d_dot", "x_d_ddot", "x_true", "flags")


def sample_fields(joints=None) -> tuple:
    """The columns of a loop's sample rows: :data:`SAMPLE_FIELDS` for one joint (``joints``
    None), else ``sec, nanosec, t``, then :data:`JOINT_FIELDS` of each joint as
    ``<joint>.<field>``, then ``late_us, work_us``."""
    if joints is None:
        return SAMPLE_FIELDS
    return (("sec", "nanosec", "t") + tuple(f"{j}.{f}" for j in joints for f in JOINT_FIELDS)
            + ("late_us", "work_us"))


class Mailbox:
    """ROS side to loop, in order, nothing dropped (see the module docstring)."""

    def __init__(self):
        self._q = deque()

    def post(self, item) -> None:
        self._q.append(item)

    def take(self):
        """The oldest item, or None."""
        try:
            return self._q.popleft()
        except IndexError:
            return None

    def __len__(self) -> int:
        return len(self._q)

    def __bool__(self) -> bool:
        return bool(self._q)


class Slot:
    """The newest value (``set`` from one thread, ``get`` from another)."""

    __slots__ = ("value",)

    def __init__(self, value=None):
        self.value = value

    def set(self, value) -> None:
        self.value = value

    def get(self):
        return self.value


class SampleRing:
    """The loop's samples for the ROS side (see the module docstring). ``buffer``: memory of
    :meth:`nbytes` bytes to hold it (shared memory, when the loop runs in a process of its
    own); the count of rows written lives in it too, so a reader elsewhere sees it."""

    def __init__(self, capacity: int = 4096, buffer=None, width: int = N_FIELDS):
        self.capacity = int(capacity)
        self.width = int(width)               # columns per row (sample_fields)
        if buffer is None:
            buffer = bytearray(self.nbytes(self.capacity, self.width))
        mem = memoryview(buffer)[:self.nbytes(self.capacity, self.width)]
        self._count = mem[:8].cast("q")        # rows written since the start
        self._buf = mem[8:].cast("d")
        self._view = np.frombuffer(mem[8:], dtype=np.float64).reshape(self.capacity, self.width)

    @staticmethod
    def nbytes(capacity: int, width: int = N_FIELDS) -> int:
        return 8 + 8 * int(width) * int(capacity)

    @property
    def count(self) -> int:
        return self._count[0]

    def put(self, t_ns: int, t: float, x: float, v: float, x_d: float, x_d_dot: float,
            x_d_ddot: float, x_true: float, flags: int, late_us: float, work_us: float) -> None:
        """One sample (the loop's thread only)."""
        buf = self._buf
        n = self._count[0]
        i = (n % self.capacity) * N_FIELDS
        sec, nsec = divmod(t_ns, 1_000_000_000)
        buf[i] = sec
        buf[i + 1] = nsec
        buf[i + 2] = t
        buf[i + 3] = x
        buf[i + 4] = v
        buf[i + 5] = x_d
        buf[i + 6] = x_d_dot
        buf[i + 7] = x_d_ddot
        buf[i + 8] = x_true
        buf[i + 9] = flags
        buf[i + 10] = late_us
        buf[i + 11] = work_us
        self._count[0] = n + 1

    def put_joints(self, t_ns: int, t: float, xs, vs, cycles, x_true, flags, late_us: float,
                   work_us: float) -> None:
        """One sample of several joints (:func:`sample_fields`; the loop's thread only):
        each joint's ``x``, ``v_in``, reference (its cycle's), ``x_true`` and ``flags``."""
        buf = self._buf
        n = self._count[0]
        i = (n % self.capacity) * self.width
        sec, nsec = divmod(t_ns, 1_000_000_000)
        buf[i] = sec
        buf[i + 1] = nsec
        buf[i + 2] = t
        i += 3
        for x, v, c, xt, f in zip(xs, vs, cycles, x_true, flags):
            buf[i] = x
            buf[i + 1] = v
            buf[i + 2] = c.x_d
            buf[i + 3] = c.x_d_dot
            buf[i + 4] = c.x_d_ddot
            buf[i + 5] = xt if not f & NO_SAMPLE else NAN
            buf[i + 6] = f
            i += 7
        buf[i] = late_us
        buf[i + 1] = work_us
        self._count[0] = n + 1

    def release(self) -> None:
        """Let go of the buffer (shared memory can then be closed)."""
        self._count.release()
        self._buf.release()
        self._view = None

    def last(self) -> np.ndarray | None:
        """A copy of the newest row, or None before the first."""
        rows, _, _ = self.read(self.count - 1)
        return rows[-1] if len(rows) else None

    def read(self, since: int) -> tuple:
        """``(rows, count, lost)``: copies of the rows ``since .. count-1`` still intact, the
        count to pass next time, and how many rows the loop overwrote before they were read."""
        end = self.count
        cap = self.capacity
        start = max(since, end - cap + 1, 0)   # one row of margin: the row being written
        rows = self._rows(start, end)
        after = self.count
        first_intact = after - cap + 1          # rows before this may be overwritten now
        if first_intact > start:
            rows = rows[first_intact - start:]
            start = first_intact
        return rows, end, max(0, start - max(since, 0))

    def _rows(self, start: int, end: int) -> np.ndarray:
        if end <= start:
            return np.empty((0, self.width))
        cap = self.capacity
        a, b = start % cap, end % cap
        if a < b or b == 0:
            return self._view[a:(b or cap)].copy()
        return np.concatenate((self._view[a:], self._view[:b]))


def state_values(state) -> tuple:
    """``(stamp_ns, values)`` of a value of the loop's ``state`` slot as ``~/state`` carries
    it: the controller's terms, then ``x``, ``x_d``, ``x_d_dot``, ``x_d_ddot``, ``enabled``,
    ``safe_state`` (1 or 0, from the flags) and ``tick_late`` (the tick's lateness, s)."""
    stamp_ns, terms, x, x_d, x_d_dot, x_d_ddot, flags, late_ns = state
    values = array("d", terms)
    values.extend((x, x_d, x_d_dot, x_d_ddot, 1.0 if flags & ENABLED else 0.0,
                   1.0 if flags & SAFE_STATE else 0.0, late_ns * 1e-9))
    return stamp_ns, values


def stamps_ns(rows: np.ndarray) -> np.ndarray:
    """The instants of sample rows, in integer nanoseconds."""
    return rows[:, 0].astype(np.int64) * 1_000_000_000 + rows[:, 1].astype(np.int64)


__all__ = ["DRIVER_ERROR", "ENABLED", "HOLD", "JOINT_FIELDS", "Mailbox", "NO_SAMPLE",
           "N_FIELDS", "SAFE_STATE", "SAMPLE_FIELDS", "SampleRing", "Slot", "sample_fields",
           "stamps_ns", "state_values"]

"""The identify node's record: each sample and its command into the bag, as ``identify --bag``
reads it back (:func:`piezo_control.identification.data.load_response`).

A sample is a ``position`` message (sensor_msgs/JointState, stamp = the sample's instant,
logged at it) and its command a ``voltage`` message (std_msgs/Float64) logged at the instant
it took effect: its sample's stamp over topics, the instant the loop thread wrote it with a
stage driver. Both are serialised by the bag's own typestore (rclpy's ``serialize_message``
pads).

:class:`LoopRecord` is the real-time loop's side (off the loop's thread): :meth:`LoopRecord.take`
copies the rows the loop put in its :class:`~piezo_control.realtime.handover.SampleRing` since
the last call; of them it keeps those of the excitation's samples (the first row of each sample instant
:class:`~piezo_control.identification.playback.Playback` gave a command for: rows without a new
sample, and those of the ramp after the excitation, are not samples of it), writes them to
the bag with the playback's write instants and keeps them for :meth:`LoopRecord.response`, the
response on the grid the fit takes. While the loop runs, :meth:`LoopRecord.take` only copies
the rows out of the ring; :meth:`LoopRecord.finish` serialises them into the bag once the loop
has stopped (at the end, on a failure or a stop signal: the node's exit), so the loop's thread
never waits for the interpreter while the bag is written. Rows the loop overwrote before they
were taken are counted in ``lost`` (the node sizes the ring to the whole excitation, so there
are none).

Several joints (:class:`~piezo_control.identification.playback.JointPlaybacks`): one
:class:`LoopRecord` per joint, each into a bag of its own (the one-joint bag, so ``identify
--bag`` reads it as it reads one joint's), from that joint's columns of the rows
(``<joint>.x``, ``<joint>.v_in``) and the samples of its own excitation (``samples``); the rows
are copied out of the ring once, by the first record (:class:`RingRows`, shared). No rclpy.
"""

from __future__ import annotations

import numpy as np

from piezo_control.identification.data import on_grid
from piezo_control.realtime.handover import SAMPLE_FIELDS, sample_fields, stamps_ns

POSITION_TYPE = "sensor_msgs/msg/JointState"
VOLTAGE_TYPE = "std_msgs/msg/Float64"
_X, _V = SAMPLE_FIELDS.index("x"), SAMPLE_FIELDS.index("v_in")


def cdr_position(typestore, stamp_ns: int, joint: str, x: float, frame_id: str = "") -> bytes:
    """A position sample as CDR (sensor_msgs/JointState)."""
    T = typestore.types
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    m = T[POSITION_TYPE](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec,
                                                                             nanosec=nsec),
                                        frame_id=frame_id),
        name=[joint], position=np.array([x]), velocity=np.array([], float),
        effort=np.array([], float))
    return bytes(typestore.serialize_cdr(m, POSITION_TYPE))


def cdr_voltage(typestore, v: float) -> bytes:
    """A command as CDR (std_msgs/Float64)."""
    return bytes(typestore.serialize_cdr(typestore.types[VOLTAGE_TYPE](data=float(v)),
                                         VOLTAGE_TYPE))


class RingRows:
    """The rows of a loop's :class:`~piezo_control.realtime.handover.SampleRing`, copied out
    (:meth:`take`: while the loop runs, a copy and no more) and joined once it has stopped
    (:meth:`all`)."""

    def __init__(self, ring):
        self.ring = ring
        self.read = 0                 # ring rows taken
        self.lost = 0
        self._chunks = []
        self._all = None

    def take(self) -> None:
        rows, self.read, lost = self.ring.read(self.read)
        self.lost += lost
        if len(rows):
            self._chunks.append(rows)

    def all(self) -> np.ndarray:
        """Every row taken, the last ones too (once the loop has stopped)."""
        if self._all is None:
            self.take()
            self._all = (np.concatenate(self._chunks) if self._chunks
                         else np.empty((0, self.ring.width)))
            self._chunks = []
        return self._all


class LoopRecord:
    """The real-time loop's samples of the excitation into the bag (see the module docstring).

    ``sink``: a :class:`~piezo_control.recording.bag.BagSink` with the ``position`` and
    ``voltage`` connections ``c_pos``, ``c_volt``; ``epoch_ns``: ROS time minus the loop's clock
    (the write instants are on the loop's clock, the stamps in ROS time). Several joints:
    ``joints`` the loop's (its rows' columns), ``joint`` one of them, ``samples`` ``(first,
    stop)`` the playback's samples this record keeps, ``rows`` the :class:`RingRows` the
    records share."""

    def __init__(self, sink, c_pos, c_volt, joint: str, playback, ring, epoch_ns: int, *,
                 joints=None, samples=None, rows: RingRows | None = None):
        self.sink, self.c_pos, self.c_volt = sink, c_pos, c_volt
        self.joint = joint
        self.playback = playback
        self.ring = ring
        self.epoch_ns = int(epoch_ns)
        self.rows = rows if rows is not None else RingRows(ring)
        fields = sample_fields(tuple(joints)) if joints is not None else SAMPLE_FIELDS
        pre = f"{joint}." if joints is not None else ""
        self._x, self._v = fields.index(pre + "x"), fields.index(pre + "v_in")
        self.samples = samples
        self.finished = False
        self.stamps, self.x, self.v, self.effect = [], [], [], []

    @property
    def lost(self) -> int:
        """Rows the loop overwrote before they were taken."""
        return self.rows.lost

    def take(self) -> None:
        """Copy the rows the loop made since the last call (while it runs: a copy, no more)."""
        self.rows.take()

    def finish(self) -> int:
        """Once the loop has stopped: the excitation's samples from the rows, into the bag
        (serialising holds the interpreter, which the loop's thread would wait for while it
        runs); how many. Once only."""
        if self.finished:
            return len(self.stamps)
        self.finished = True
        rows = self.rows.all()
        if not len(rows):
            return 0
        pb, st = self.playback, self.sink.typestore
        first, stop = self.samples if self.samples is not None else (0, pb.n)
        stop = min(stop, pb.count)
        items = []
        i = first
        for stamp, x, v in zip(stamps_ns(rows).tolist(), rows[:, self._x].tolist(),
                               rows[:, self._v].tolist()):
            while i < stop and pb.stamp_ns[i] < stamp:
                i += 1                # that sample's row was lost
            if i >= stop:
                break
            if stamp != pb.stamp_ns[i]:
                continue              # no new sample, or not one the excitation answered
            w = pb.write_ns[i] + self.epoch_ns
            self.stamps.append(stamp)
            self.x.append(x)
            self.v.append(v)
            self.effect.append(w)
            items.append((self.c_pos, stamp, cdr_position(st, stamp, self.joint, x)))
            items.append((self.c_volt, max(w, stamp), cdr_voltage(st, v)))
            i += 1
        self.sink.write(items)
        return len(self.stamps)

    def response(self, period_ns: int) -> tuple:
        """``(t, v, x, commands)`` on the grid (:func:`~piezo_control.identification.data.
        on_grid`)."""
        return on_grid(np.array(self.stamps, dtype=np.int64), self.x, self.v,
                       np.array(self.effect, dtype=np.int64), period_ns)

    def write_delays_us(self) -> np.ndarray:
        """For each sample, how long after its instant its command took effect (us)."""
        return (np.array(self.effect, dtype=np.int64)
                - np.array(self.stamps, dtype=np.int64)) * 1e-3


__all__ = ["LoopRecord", "RingRows", "cdr_position", "cdr_voltage"]

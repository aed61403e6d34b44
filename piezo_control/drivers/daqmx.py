"""``nidaqmx``: the stage on a National Instruments board, through NI's own Python package.

An analog input reads the position sensor's conditioner (``x = sensor_gain * V + sensor_offset``)
and an analog output drives the amplifier's input (the loop's stage voltage ``v`` written as
``v / amplifier_gain``), each a task of ``nidaqmx`` (NI-DAQmx's Python API, the optional extra
``piezo_control[nidaqmx]``; imported when the driver is built, so the package runs without it).
The tasks are created, configured and committed when the driver is built, so that every start
failure -- the package or the NI-DAQmx runtime missing, a device or a channel not found, a range
or a mode the board refuses -- is one :class:`~piezo_control.realtime.driver.DriverError` line
naming NI-DAQmx and what to do, before the loop starts; they are stopped and cleared at the
loop's ``stop()``, or whenever the driver goes unstarted (a ``weakref.finalize``).

``mode``:

* ``hwtsp`` (hardware-timed single point): the input runs on the board's sample clock at ``fs``
  and the driver paces the loop (``wait_sample``, :mod:`piezo_control.realtime.driver`): the
  wait is the blocking one-sample read, which returns at the next sample clock. A read or write
  that missed its clock (DAQmx -209800..-209803, as errors, or 209800..209802 as warnings) is a
  late tick, never a fault: the newest sample is taken, the clocks missed are skipped, and the
  tick is late by more than a period whatever the clocks' estimate says. The samples' instants
  are the board's grid, ``t0 + k/fs``, ``t0`` the first sample's arrival on the loop's clock (a
  grid, as the record wants it; the board's and the computer's clocks drift apart by their
  tolerances, tens of ppm at most, which the stamps keep); the ticks' deadlines, what their
  lateness is measured from, follow the on-time arrivals by 1/256 of each offset, so that the
  drift does not pile up as lateness;
* ``on_demand``: software-timed reads and writes, which every board does (USB included); the
  loop's clock paces the loop and a sample's instant is when its read began;
* ``auto``: ``hwtsp`` where the device lists it among its analog-input sample modes, else
  ``on_demand``. The loop's log says once which it is, on which board.

The output is written on demand in both modes, at once, as the paper's D/A: a hardware-timed
output would take effect a whole sample later (so the driver offers no ``write_course``: a
stalled loop leaves each output on its last voltage). Per tick the driver's Python is one stream
read and one stream write (``AnalogMultiChannelReader``/``Writer`` into arrays allocated once,
their shape checks off), no channel or attribute look-up (``python -m bench.daqmx``). The
parameters: :mod:`piezo_control.drivers.daqmx_params`.

**Several joints** (``joints``, e.g. ``['x', 'y', 'z']``: an XYZ stage on one board): one analog
input and one analog output per joint, ``channels.<joint>.ai_channel`` ... (a joint the map does
not name takes the flat value), all inputs in one task and all outputs in another, so a tick is
still one read and one write; the driver is then a multi-channel driver
(:mod:`piezo_control.realtime.driver`: ``joints``, ``read() -> (t_ns, positions)``,
``write(volts)``, in ``joints``' order) and its limits are what every joint's output takes. A
DAQmx error whose text names one of the channels (DAQmx's ``Channel Name:`` / ``Physical
Channel Name:`` lines) is raised with that joint as its ``channel`` (the loop's line and
``/diagnostics`` name it) and the channel in its line; every joint goes to the safe state with
it. Without ``joints`` the driver is the one-channel driver, its files unchanged.

Mid-run, a DAQmx error of a read is raised in one line with its code (the loop's safe state
follows, ramping the output to ``safe_voltage`` through the board that still answers); an error
of a write means the board no longer takes the output: the tasks are stopped, the error raised,
every write after it fails at once with it and the reads give no new sample (the loop stays in
its safe state, alive, until restarted). No rclpy.
"""

from __future__ import annotations

import re
import warnings
import weakref

import numpy as np

from piezo_control.core.timebase import period_ns
from piezo_control.drivers.daqmx_params import (CHANNEL_NAMES, DAQMX, NODE_NAME, TERMINALS,
                                                param_name)
from piezo_control.realtime.driver import DriverError

# a read or write that missed its sample clock: errors by default, warnings where a task
# converts late errors (209803 is another warning)
LATE = frozenset((-209800, -209801, -209802, -209803, 209800, 209801, 209802))
LATE_WARNINGS = r"\nWarning 20980[0-2] occurred"
TRACK_SHIFT = 8        # the deadlines follow an on-time arrival by 1/2**8 of its offset
NOT_INSTALLED = ("NI-DAQmx: the Python package nidaqmx is not installed ({}): pip install "
                 "nidaqmx (the extra piezo_control[nidaqmx]), with the NI-DAQmx runtime from "
                 "ni.com")
NO_RUNTIME = ("NI-DAQmx: the NI-DAQmx runtime is not installed on this machine (nidaqmx is, "
              "but finds no NI-DAQmx library): install NI-DAQmx from ni.com/downloads (Linux: "
              "python -m nidaqmx installdriver), then check the board with nilsdev or NI MAX")
# the channel a DAQmx error names, in its extended text (a bare one comes with a Device: line)
NAMED_CHANNEL = re.compile(r"^(?:Physical )?Channel Name:\s*(\S+)", re.M)
NAMED_DEVICE = re.compile(r"^Device:\s*(\S+)", re.M)


class DaqmxError(RuntimeError):
    """A DAQmx error in the loop, in one line with its code."""


def _first_line(exc) -> str:
    """DAQmx's description of an error: the first sentence of its first line."""
    line = (str(exc).strip().splitlines() or [type(exc).__name__])[0].strip()
    head, dot, rest = line.partition(". ")
    return head + "." if dot else line


def _fault(what: str, exc: Exception, physical: str = "") -> DaqmxError:
    code = getattr(exc, "error_code", None)
    what = f"{what} ({physical})" if physical else what
    if code is None:
        return DaqmxError(f"NI-DAQmx {what} failed: {type(exc).__name__}: {_first_line(exc)}")
    return DaqmxError(f"NI-DAQmx error {code} in {what}: {_first_line(exc)}")


def _close(tasks: list):
    """Stop and clear every task, the output first; the first error's line, or None."""
    first = None
    for task in reversed(tasks):
        for step in (task.stop, task.close):
            try:
                step()
            except Exception as exc:    # the others are still stopped and cleared
                first = first or _first_line(_fault("stop", exc))
    tasks.clear()
    return first


def _no_log(level: str, text: str) -> None:
    return None


def _nidaqmx():
    try:
        import nidaqmx
        import nidaqmx.stream_readers
        import nidaqmx.stream_writers
        import nidaqmx.system
    except ImportError as exc:
        raise DriverError(NOT_INSTALLED.format(exc)) from None
    return nidaqmx


class DaqmxDriver:
    """The ``nidaqmx`` stage driver (see the module docstring)."""

    SCHEMA = DAQMX
    NODE_NAME = NODE_NAME

    def __init__(self, values: dict, clock):
        v = self.values = DAQMX.validate(dict(values))
        self.clock = clock
        self.log = _no_log                   # the loop's, once it holds the driver
        self.period_ns = period_ns(v["fs"])
        self.timeout = v["timeout"]
        # one analog input and one analog output per joint, in joint order
        names = tuple(v["joints"]) or ("",)
        if v["joints"]:                      # a multi-channel driver (one channel: none)
            self.joints = names
        self._names = names
        self._many = bool(v["joints"])      # positions and volts as lists, joints named
        self._mapped = len(names) > 1        # a joint's values are its channels.<joint>.*
        per = [DAQMX.values_for(v, j) for j in names]
        self.ai_channels = [w["ai_channel"] for w in per]
        self.ao_channels = [w["ao_channel"] for w in per]
        self.sensor_gain = [w["sensor_gain"] for w in per]
        self.sensor_offset = [w["sensor_offset"] for w in per]
        self.amplifier_gain = [w["amplifier_gain"] for w in per]
        # what every joint's output takes: [ao_min, ao_max] times its amplifier's gain
        self.limits = (max(v["ao_min"] * g for g in self.amplifier_gain),
                       min(v["ao_max"] * g for g in self.amplifier_gain))
        n = len(names)
        self._ai = np.zeros(n)               # the samples read, volts
        self._ao = np.zeros(n)               # the outputs written, volts
        self._xs = [0.0] * n                 # the positions read (several joints), reused
        self._scale = tuple(zip(range(n), self.sensor_gain, self.sensor_offset))
        self._gains = tuple(zip(range(n), self.amplifier_gain))
        # a channel a DAQmx error names -> its joint's index
        self._index = {c.strip().lower(): i for chans in (self.ai_channels, self.ao_channels)
                       for i, c in enumerate(chans)}
        self._tasks = []
        self._finalizer = weakref.finalize(self, _close, self._tasks)
        self.mode = None
        self._paced = False                  # hwtsp: the read is the wait's sample
        self._said = ""                      # the mode, for the loop's log at start
        self._error = None                   # the last wait's error, raised by read()
        self._dead = None                    # a write failed: the tasks are stopped
        self._late = False                   # a write missed its clock: the next tick is late
        self._t0 = self._d0 = self._t_ns = 0    # the grid's origin; the clocks' estimate
        self._k = -1                         # the sample clock of the last sample
        nidaqmx = _nidaqmx()
        from nidaqmx.errors import DaqWarning
        # a late clock reported as a warning (a task converting late errors) is raised, so the
        # read says it, instead of a line on stderr at every late tick
        warnings.filterwarnings("error", message=LATE_WARNINGS, category=DaqWarning)
        try:
            self._open(nidaqmx)
        except BaseException:
            self._finalizer()
            raise

    # -- building ---------------------------------------------------------------------------------
    def _open(self, nidaqmx) -> None:
        from nidaqmx.constants import AcquisitionType, TaskMode, TerminalConfiguration
        from nidaqmx.errors import DaqError, DaqNotFoundError
        from nidaqmx.stream_readers import AnalogMultiChannelReader
        from nidaqmx.stream_writers import AnalogMultiChannelWriter
        v = self.values
        doing = ("creating a task", "", None)
        try:
            ai = nidaqmx.Task()
            self._tasks.append(ai)
            for i, name in enumerate(self.ai_channels):
                doing = (f"the input {name}{self._of(i)} over [{v['ai_min']:g}, "
                         f"{v['ai_max']:g}] V ({v['terminal_config']})", "set ai_min/ai_max "
                         "within the board's input ranges and terminal_config to one its inputs "
                         "have", self._param("ai_channel", i))
                ai.ai_channels.add_ai_voltage_chan(
                    name, terminal_config=TerminalConfiguration[TERMINALS[v["terminal_config"]]],
                    min_val=v["ai_min"], max_val=v["ai_max"])
                self._one_each(ai, i, "ai_channel")
            ao = nidaqmx.Task()
            self._tasks.append(ao)
            for i, name in enumerate(self.ao_channels):
                doing = (f"the output {name}{self._of(i)} over [{v['ao_min']:g}, "
                         f"{v['ao_max']:g}] V", "set ao_min/ao_max within the board's output "
                         "range", self._param("ao_channel", i))
                ao.ao_channels.add_ao_voltage_chan(name, min_val=v["ao_min"],
                                                   max_val=v["ao_max"])
                self._one_each(ao, i, "ao_channel")
            self.mode, board = self._mode(nidaqmx, AcquisitionType)
            if self.mode == "hwtsp":
                doing = (f"hardware-timed single point at {v['fs']:g} Hz", "set mode to "
                         "on_demand (or auto), or fs to a rate the board takes", None)
                ai.timing.cfg_samp_clk_timing(v["fs"],
                                              sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT)
            doing = ("the tasks", "check that no other program holds the board, and the "
                     "channels and ranges in NI MAX's test panels", None)
            ai.control(TaskMode.TASK_COMMIT)
            ao.control(TaskMode.TASK_COMMIT)
        except DaqNotFoundError:
            raise DriverError(NO_RUNTIME) from None
        except DaqError as exc:
            raise DriverError(self._start_error(exc, *doing)) from None
        except DriverError:
            raise
        except Exception as exc:             # another of nidaqmx's (e.g. an unsupported platform)
            raise DriverError(f"NI-DAQmx: {type(exc).__name__}: {_first_line(exc)}") from None
        reader = AnalogMultiChannelReader(ai.in_stream)
        writer = AnalogMultiChannelWriter(ao.out_stream, auto_start=False)
        reader.verify_array_shape = writer.verify_array_shape = False   # no look-up per call
        self._read_one, self._write_one = reader.read_one_sample, writer.write_one_sample
        self._ai_task, self._ao_task = ai, ao
        self._paced = self.mode == "hwtsp"
        if not self._paced:
            self.wait_sample = None          # the loop's clock paces the loop
        how = (f"hardware-timed single point at {v['fs']:g} Hz: the board's sample clock paces "
               "the loop" if self.mode == "hwtsp" else "on demand (software-timed): the loop's "
               "clock paces it")
        wired = "; ".join(f"{j + ': ' if self._many else ''}{a} in, {o} out"
                          for j, a, o in zip(self._names, self.ai_channels, self.ao_channels))
        self._said = (f"NI-DAQmx: {board}, {wired}, {how}"
                      + (" (mode auto)" if v["mode"] == "auto" else ""))

    def _of(self, i: int) -> str:
        return f" (joint {self._names[i]})" if self._many else ""

    def _param(self, name: str, i: int):
        """The parameter naming joint ``i``'s ``name`` (several joints), or None."""
        return param_name(name, self._names[i], True) if self._mapped else None

    def _one_each(self, task, i: int, kind: str) -> None:
        """A joint's channel name must be one channel (``Dev1/ai0:2`` is three)."""
        if task.number_of_channels == i + 1:
            return
        if self._mapped:
            raise DriverError(f"NI-DAQmx: {self._param(kind, i)} "
                              f"{getattr(self, kind + 's')[i]!r} must name one channel (a "
                              "joint has one analog input and one analog output)")
        v = self.values
        raise DriverError(f"NI-DAQmx: ai_channel {v['ai_channel']!r} and ao_channel "
                          f"{v['ao_channel']!r} must name one channel each")

    def _named(self, exc):
        """``(joint index, channel)`` of the first of the driver's channels a DAQmx error's
        text names, or None."""
        text = str(exc)
        device = NAMED_DEVICE.search(text)
        for m in NAMED_CHANNEL.finditer(text):
            name = m.group(1)
            if "/" not in name and device is not None:
                name = f"{device.group(1)}/{name}"
            i = self._index.get(name.lower())
            if i is not None:
                return i, name
        return None

    def _fault(self, what: str, exc: Exception) -> DaqmxError:
        """A mid-run error in one line; the joint it names as its ``channel`` (several)."""
        named = self._named(exc)
        err = _fault(what, exc, named[1] if named else "")
        if named is not None and hasattr(self, "joints"):
            err.channel = self.joints[named[0]]
        return err

    def _mode(self, nidaqmx, AcquisitionType) -> tuple:
        """``(mode, the board as the log names it)``: ``auto`` asks the inputs' devices."""
        from nidaqmx.errors import DaqError
        devs = list(dict.fromkeys(c.partition("/")[0] for c in self.ai_channels))
        board, hwtsp = devs[0], False
        try:
            for k, dev in enumerate(devs):
                device = nidaqmx.system.Device(dev)
                if k == 0:
                    board = f"{device.product_type} '{dev}'"
                if self.values["mode"] == "auto":
                    hwtsp = AcquisitionType.HW_TIMED_SINGLE_POINT in device.ai_samp_modes
                    if not hwtsp:
                        break
        except DaqError:       # a device that does not say: on demand works on every one
            hwtsp = False
        mode = self.values["mode"]
        return ("hwtsp" if hwtsp else "on_demand") if mode == "auto" else mode, board

    def _start_error(self, exc, doing: str, advice: str, param) -> str:
        """The line of a start failure: what was being done (the channel and its joint),
        DAQmx's code and words, the parameter to set (``param``, one joint's: several)."""
        code, first = exc.error_code, _first_line(exc)
        named = self._named(exc) if param is None else None
        if named is not None:        # the tasks' failure, which DAQmx pins on a channel
            i, name = named
            doing += f", at {name}{self._of(i)}"
        if code == -200220:
            return (f"NI-DAQmx: no device for {doing} (DAQmx error {code}: {first}): set "
                    + (f"{param} to a device" if param else "ai_channel and ao_channel to a "
                       "device") + " nilsdev or NI MAX lists")
        if code == -200170:
            return (f"NI-DAQmx: no such channel for {doing} (DAQmx error {code}: {first}): set "
                    + (f"{param} to a channel" if param else "ai_channel and ao_channel to "
                       "channels") + " the board has (nilsdev, NI MAX)")
        return (f"NI-DAQmx refused {doing} (DAQmx error {code}: {first})"
                + (f": {advice}" if advice else ""))

    # -- the contract ---------------------------------------------------------------------------
    def start(self, now_ns: int) -> None:
        self.log("info", self._said)
        try:
            self._ao_task.start()
            self._ai_task.start()
        except Exception as exc:
            raise self._fault("start", exc) from None
        self._t0 = self._d0 = int(now_ns)
        self._k = -1

    def stop(self) -> None:
        """Stop and clear both tasks (once; the loop has written the safe voltage)."""
        error = self._finalizer()
        if error:
            raise DaqmxError(error)

    def wait_sample(self) -> int:
        """hwtsp: the blocking one-sample read of the next sample clock (see the module
        docstring); its instant. Never raises: an error is ``read()``'s."""
        T = self.period_ns
        due = self._d0 + (self._k + 1) * T
        if self._dead is not None:
            return self._no_clock(due, None)
        late, self._late = self._late, False
        try:
            self._read_one(self._ai, self.timeout)
        except Exception as exc:
            if getattr(exc, "error_code", None) not in LATE:
                return self._no_clock(due, self._fault("read", exc))
            late = True                    # the newest sample, after its clock
        self._error = None
        now = self.clock.now_ns()
        if self._k < 0:                    # the first sample: the grid starts at its arrival
            self._t0 = self._d0 = self._t_ns = now
            self._k = 0
            return now
        behind = now - due
        self._k += 1 + (behind // T if behind >= T else 0)    # the clocks passed meanwhile
        self._t_ns = self._t0 + self._k * T
        if late:                           # the board's verdict: late by more than a period
            return min(due, now - T - 1)
        self._d0 += behind >> TRACK_SHIFT
        return min(due, now)

    def _no_clock(self, due: int, error) -> int:
        """No sample clock from the board: keep the pace on the loop's clock; the read then
        fails with ``error`` (None: gives no new sample)."""
        self._error = error
        self.clock.sleep_until(due)
        self._k += 1
        return due

    def _positions(self):
        """The sample in metres: one joint's position, or every joint's (a list, reused)."""
        ai = self._ai
        if not self._many:
            return ai.item(0) * self.sensor_gain[0] + self.sensor_offset[0]
        xs = self._xs
        for i, g, o in self._scale:
            xs[i] = ai.item(i) * g + o
        return xs

    def read(self) -> tuple:
        """hwtsp: the sample the wait took; on demand: a sample now (its instant: the read's
        start). After a failed write: no new sample (the tasks are stopped). Several joints:
        ``(t_ns, positions)`` in ``joints``' order."""
        if self._paced:
            if self._error is not None:
                raise self._error.with_traceback(None)
            return self._t_ns, self._positions()
        if self._dead is not None:
            return self._t_ns, self._positions()
        self._t_ns = t = self.clock.now_ns()
        try:
            self._read_one(self._ai, self.timeout)
        except Exception as exc:
            raise self._fault("read", exc) from None
        return t, self._positions()

    def write(self, v) -> None:
        """``v`` volts on the stage (several joints: a voltage per joint, in ``joints``'
        order), written at once in one call."""
        if self._dead is not None:
            raise self._dead.with_traceback(None)
        ao = self._ao
        if self._many:
            for i, g in self._gains:
                ao[i] = v[i] / g
        else:
            ao[0] = v / self.amplifier_gain[0]
        try:
            self._write_one(ao, self.timeout)
        except Exception as exc:
            if getattr(exc, "error_code", None) in LATE:
                self._late = True          # written, a clock late
                return
            self._dead = self._fault("write", exc)
            for task in reversed(self._tasks):     # the board does not take the output
                try:
                    task.stop()
                except Exception:
                    pass
            raise self._dead.with_traceback(None) from None


__all__ = ["CHANNEL_NAMES", "DAQMX", "DaqmxDriver", "DaqmxError", "LATE", "NODE_NAME"]

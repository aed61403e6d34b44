"""A stand-in NI-DAQmx: the simulated stage behind a board's analog input and output, reached by
NI's own ``nidaqmx`` code, without a board or the NI-DAQmx runtime.

Every call ``nidaqmx`` makes goes through one object, an implementation of
``nidaqmx._base_interpreter.BaseInterpreter`` that ``nidaqmx.Task()`` (and
``nidaqmx.system.Device``) takes from ``nidaqmx.utils._select_interpreter``. :func:`install`
replaces that one function, so that every task gets a :class:`StandIn`; everything above it --
``Task``, its channel collections, ``timing.cfg_samp_clk_timing``, the stream readers and
writers, the errors -- is NI's code, unchanged. The stand-in holds:

* boards (:class:`Board`: a name, a product type, ``ai0..`` and ``ao0..`` channels, the voltage
  ranges the board takes, whether it does hardware-timed single point);
* joints (:class:`Joint`): a simulated stage (:class:`~piezo_sim.core.plant.Stage`, on its own
  grid in the loop's clock's time, :class:`~piezo_sim.core.clocked.ClockedStage`, from the first
  task's start) whose sensor conditioner drives an analog input (``(x - sensor_offset) /
  sensor_gain`` volts) and whose amplifier an analog output drives (``amplifier_gain`` times the
  output's volts, applied at the instant written, as the ``sim`` driver's). Several joints are
  the axes of one stage (:meth:`StandIn.for_plant`: the plant's ``joints``, each axis's
  ``axes.<joint>.*`` and its ``coupling``, as the ``sim`` driver's ``SimAxes``), each on its own
  input and output; a task of several channels reads or writes them all in one call, which
  NI's ``AnalogMultiChannelReader``/``Writer`` make;
* a sample clock: a task configured for hardware-timed single point reads at ``start + j/rate``
  on the clock given (the loop's: ``IdealClock`` in the tests), its one-sample read sleeping to
  the next clock; a read that comes after a further clock has passed returns the newest sample
  and DAQmx's -209800 (``ReadNotCompleteBeforeSampClk``), as the board does; on-demand reads
  sample at once;
* injectable faults (:meth:`StandIn.inject`): the n-th call of a kind (``read``, ``write``,
  ``create_task``, ``create_ai``, ``create_ao``, ``timing``, ``commit``, ``start``) reports a
  DAQmx code, once, several times or for good, as an error or as a warning, naming a channel
  where given (DAQmx's ``Channel Name:`` line); late clocks (-209800..-209803) still deliver
  their sample, as the board's do;
* a journal of what was done to the tasks (``calls``: ``(what, task name)`` for create, commit,
  start, stop and clear), for the tests.

The boards, joints and faults are plain data (:mod:`piezo_sim.drivers.daqmx_board`).
Errors are nidaqmx's own classes with DAQmx's codes and first lines (:data:`MESSAGES`): a device
not on the list (-200220), a channel beyond its count (-200170), a range outside the board's
(-200077), HWTSP on a board without it (-200077), no runtime at all (``runtime=False``:
``DaqNotFoundError``, as nidaqmx raises it without NI-DAQmx). A joint without a stage
(``stage=None``) reads 0 V and drops its writes: the interpreter's own cost then is a few
attribute reads (``bench.daqmx``).

:func:`install_from_environment` builds one from the JSON in ``PIEZO_DAQMX_STANDIN`` (a test's
processes: the node and its loop's process import it from a ``sitecustomize``). No rclpy.
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from dataclasses import dataclass, field

from nidaqmx._base_interpreter import BaseInterpreter
from nidaqmx.constants import AcquisitionType, ChannelType, UsageTypeAI
from nidaqmx.errors import (DaqError, DaqNotFoundError, DaqReadError, DaqWarning,
                            DaqWriteError)
from nidaqmx.utils import unflatten_channel_string

from piezo_control.core.timebase import period_ns
from piezo_sim.core.clocked import ClockedStage
from piezo_sim.drivers.daqmx_board import (LATE_CODES, MESSAGES, NOT_FOUND, USB_6001, Board,
                                           Fault, Joint)

ENV = "PIEZO_DAQMX_STANDIN"
HWTSP = AcquisitionType.HW_TIMED_SINGLE_POINT.value


@dataclass
class _Task:
    name: str
    ai: list = field(default_factory=list)     # (joint, low, high) per channel, in order
    ao: list = field(default_factory=list)
    rate: float = 0.0                          # HWTSP sample clock [Hz]; 0: on demand
    period: int = 0
    running: bool = False
    start_ns: int = 0
    next_clock: int = 0                        # the sample clock the next read waits for


class StandIn(BaseInterpreter):
    """The stand-in interpreter (see the module docstring). ``clock``: ``now_ns`` and
    ``sleep_until``, the loop's."""

    def __init__(self, clock, joints=(), boards=(Board(),), runtime: bool = True,
                 coupling=None):
        self.clock = clock
        self.joints = list(joints) or [Joint()]
        self.boards = {b.name.lower(): b for b in boards}
        self.runtime = runtime
        # cross-talk (rows over ``joints``): an input reads its stage's sensor plus
        # coupling[i][k] times joint k's true displacement, as the sim driver's SimAxes
        self.coupling = [list(r) for r in coupling] if coupling else None
        self._row = {id(j): i for i, j in enumerate(self.joints)}
        self.tasks = {}
        self.calls = []                 # (what, task name): create, commit, start, stop, clear
        self.faults = []
        self.counts = {}                # calls of each kind so far
        self._handles = 0

    @classmethod
    def for_plant(cls, clock, values: dict, boards=(Board(),), wiring=None, **kw):
        """The stage of the plant's ``values`` (``piezo_sim.core.schema.PLANT``'s): with
        ``joints``, one axis per joint (its ``axes.<joint>.*``, the ``coupling``), joint i on
        ``Dev1/ai<i>`` and ``Dev1/ao<i>`` unless ``wiring`` (``{joint: Joint's fields}``) says
        otherwise; without, the one joint of ``wiring[""]``."""
        from piezo_sim.core.plant import Stage
        from piezo_sim.core.schema import PLANT, stage_from
        v = PLANT.validate(dict(values))
        names = tuple(v["joints"]) or ("",)
        wiring = wiring or {}
        joints = [Joint(Stage(stage_from(PLANT.values_for(v, j))),
                        **{"ai": f"Dev1/ai{i}", "ao": f"Dev1/ao{i}", **wiring.get(j, {})})
                  for i, j in enumerate(names)]
        n, c = len(names), v["coupling"]
        coupling = [c[i * n:(i + 1) * n] for i in range(n)] if c else None
        return cls(clock, joints, boards, coupling=coupling, **kw)

    # -- the tests' handles ---------------------------------------------------------------------
    def inject(self, call: str, code: int, at: int = 0, count: int | None = 1,
               warning: bool = False, channel: str = "") -> None:
        """The ``at``-th call of ``call`` (and ``count - 1`` more; None: all) reports ``code``
        (naming ``channel``, a physical channel, where given)."""
        self.faults.append(Fault(call, code, at, count, warning, channel))

    def _fault(self, call: str):
        """Count the call; the fault injected for it, or None."""
        n = self.counts.get(call, 0)
        self.counts[call] = n + 1
        for f in self.faults:
            if f.call == call and n >= f.at and (f.count is None or n < f.at + f.count):
                return f
        return None

    def _check(self, call: str, task: str = "", samples: int | None = None,
               written: int | None = None) -> None:
        """Count the call; raise (or warn) what a fault injected for it says."""
        f = self._fault(call)
        if f is not None:
            self._report(f.code, task, samples, written, f.warning, _named(f))

    @staticmethod
    def _report(code: int, task: str = "", samples=None, written=None, warning=False,
                detail: str = "") -> None:
        text = MESSAGES.get(code, "") + (f"\n\n{detail}" if detail else "")
        if warning:
            warnings.warn(DaqWarning(text, code))
            return
        if samples is not None:
            raise DaqReadError(text, code, samples, task)
        if written is not None:
            raise DaqWriteError(text, code, written, task)
        raise DaqError(text, code, task)

    def _task(self, handle) -> _Task:
        t = self.tasks.get(handle)
        if t is None:
            self._report(-200088)
        return t

    def _board_and_index(self, physical: str, kind: str) -> tuple:
        dev, _, chan = physical.partition("/")
        board = self.boards.get(dev.lower())
        if board is None:
            self._report(-200220, detail=f"Device Specified: {dev}")
        count = board.ai if kind == "ai" else board.ao
        if not (chan.lower().startswith(kind) and chan[2:].isdigit() and int(chan[2:]) < count):
            self._report(-200170, detail=f"Physical Channel Specified: {physical}")
        return board, int(chan[2:])

    def _joint(self, physical: str, kind: str) -> Joint:
        for j in self.joints:
            if (j.ai if kind == "ai" else j.ao).lower() == physical.lower():
                return j
        return Joint(stage=None, ai="", ao="")       # an unwired channel: 0 V, writes dropped

    @staticmethod
    def _range(ranges: tuple, low: float, high: float, what: str) -> tuple:
        """The smallest of the board's ranges that holds ``[low, high]`` (DAQmx's choice)."""
        fits = [(ranges[i], ranges[i + 1]) for i in range(0, len(ranges), 2)
                if ranges[i] <= low and high <= ranges[i + 1]]
        if not fits or low >= high:
            StandIn._report(-200077, detail=f"Property: DAQmx_{what}_Max\nRequested Value: "
                                            f"{high:g}\nPossible Values: {ranges}")
        return min(fits, key=lambda r: r[1] - r[0])

    # -- tasks ----------------------------------------------------------------------------------
    def create_task(self, session_name):
        if not self.runtime:
            raise DaqNotFoundError(NOT_FOUND)
        self._check("create_task")
        self._handles += 1
        name = session_name or f"_unnamedTask<{self._handles - 1}>"
        self.tasks[self._handles] = _Task(name)
        self.calls.append(("create", name))
        return self._handles, True

    def create_ai_voltage_chan(self, task, physical_channel, name_to_assign_to_channel,
                               terminal_config, min_val, max_val, units, custom_scale_name):
        t = self._task(task)
        self._check("create_ai", t.name)
        for physical in unflatten_channel_string(physical_channel):
            board, _ = self._board_and_index(physical, "ai")
            lo, hi = self._range(board.ai_ranges, min_val, max_val, "AI")
            t.ai.append((self._joint(physical, "ai"), lo, hi))

    def create_ao_voltage_chan(self, task, physical_channel, name_to_assign_to_channel, min_val,
                               max_val, units, custom_scale_name):
        t = self._task(task)
        self._check("create_ao", t.name)
        for physical in unflatten_channel_string(physical_channel):
            board, _ = self._board_and_index(physical, "ao")
            self._range(board.ao_ranges, min_val, max_val, "AO")
            t.ao.append((self._joint(physical, "ao"), min_val, max_val))

    def cfg_samp_clk_timing(self, task, rate, source, active_edge, sample_mode, samps_per_chan):
        t = self._task(task)
        self._check("timing", t.name)
        if sample_mode == HWTSP:
            names = [j.ai for j, _, _ in t.ai] + [j.ao for j, _, _ in t.ao]
            boards = [self.boards.get(n.partition("/")[0].lower()) for n in names if n]
            if any(b is not None and not b.hwtsp for b in boards):
                self._report(-200077, t.name, detail="Property: DAQmx_SampQuant_SampMode\n"
                             "Requested Value: Hardware Timed Single Point")
            ppm = max((b.clock_ppm for b in boards if b is not None), default=0.0)
            t.rate, t.period = float(rate), round(period_ns(rate) * (1.0 + ppm * 1e-6))

    def task_control(self, task, action):
        t = self._task(task)
        self._check("commit", t.name)
        self.calls.append(("commit", t.name))

    def start_task(self, task):
        t = self._task(task)
        self._check("start", t.name)
        now = self.clock.now_ns()
        t.running, t.start_ns, t.next_clock = True, now, 0
        for j, _, _ in t.ai + t.ao:
            if j.stage is not None and j.clocked is None:
                j.stage.reset()
                j.clocked = ClockedStage(j.stage, now)
        self.calls.append(("start", t.name))

    def stop_task(self, task):
        t = self._task(task)
        t.running = False
        self.calls.append(("stop", t.name))

    def clear_task(self, task):
        t = self.tasks.pop(task, None)
        if t is None:
            self._report(-200088)
        self.calls.append(("clear", t.name))

    # -- samples --------------------------------------------------------------------------------
    def read_analog_f64(self, task, num_samps_per_chan, timeout, fill_mode, read_array):
        t = self.tasks[task]
        late = False
        if t.period:                       # HWTSP: wait for the next sample clock
            due = t.start_ns + t.next_clock * t.period
            self.clock.sleep_until(due)
            newest = (self.clock.now_ns() - t.start_ns) // t.period
            late = newest > t.next_clock   # a further clock came first: the newest sample
            t.next_clock = newest + 1
        now = self.clock.now_ns()
        coupling = self.coupling
        if coupling is not None:           # every axis's true displacement, now
            for j in self.joints:
                if j.clocked is not None:
                    j.clocked.advance_to(now)
            own = [0.0 if j.clocked is None else j.stage.x for j in self.joints]
        for i, (j, lo, hi) in enumerate(t.ai):
            if j.clocked is None:
                read_array[i] = 0.0
                continue
            j.clocked.advance_to(now)
            x = j.stage.measure()
            if coupling is not None:
                row = coupling[self._row[id(j)]]
                x += sum(row[k] * own[k] for k in range(len(own)))
            volts = (x - j.sensor_offset) / j.sensor_gain
            read_array[i] = lo if volts < lo else hi if volts > hi else volts
        if self.faults:
            self._check("read", t.name, samples=1)
        if late:
            self._report(-209800, t.name, samples=1)
        return read_array, 1

    def read_analog_scalar_f64(self, task, timeout):
        import numpy as np
        out = np.zeros(1)
        self.read_analog_f64(task, 1, timeout, 0, out)
        return float(out[0])

    def write_analog_f64(self, task, num_samps_per_chan, auto_start, timeout, data_layout,
                         write_array):
        t = self.tasks[task]
        if not t.running and not auto_start:
            self._report(-200846, t.name, written=0)
        f = self._fault("write") if self.faults else None
        if f is not None and f.code not in LATE_CODES:       # not written
            self._report(f.code, t.name, written=0, warning=f.warning, detail=_named(f))
        now = self.clock.now_ns()
        for i, (j, lo, hi) in enumerate(t.ao):
            if j.clocked is not None:
                v = write_array[i]
                j.clocked.write(now, j.amplifier_gain * (lo if v < lo else hi if v > hi else v))
        if f is not None:                  # written, a clock late
            self._report(f.code, t.name, written=1, warning=f.warning)
        return 1

    def write_analog_scalar_f64(self, task, auto_start, timeout, value):
        import numpy as np
        return self.write_analog_f64(task, 1, auto_start, timeout, 0, np.array([value]))

    # -- attributes nidaqmx asks for --------------------------------------------------------------
    def get_task_attribute_string(self, task, attribute):
        t = self._task(task)
        if attribute == 0x1273:            # channel names
            return ", ".join(j.ai or j.ao for j, _, _ in t.ai + t.ao)
        return t.name                       # 0x1276: the name

    def get_task_attribute_uint32(self, task, attribute):
        t = self._task(task)
        return len(t.ai) + len(t.ao)        # 0x2181: number of channels

    def get_read_attribute_uint32(self, task, attribute):
        return len(self._task(task).ai)     # num_chans (shape checks)

    def get_read_attribute_string(self, task, attribute):
        return ", ".join(j.ai for j, _, _ in self._task(task).ai)    # 0x1823: channels to read

    def get_chan_attribute_int32(self, task, channel, attribute):
        t = self._task(task)                # Task.read()/write() ask per call (bench.daqmx)
        if attribute == 0x187f:             # the channel's type
            return ChannelType.ANALOG_INPUT.value if t.ai else ChannelType.ANALOG_OUTPUT.value
        return UsageTypeAI.VOLTAGE.value    # 0x0695: what an analog input measures

    def get_write_attribute_uint32(self, task, attribute):
        return len(self._task(task).ao)

    def _device(self, name: str) -> Board:
        b = self.boards.get(name.lower())
        if b is None:
            self._report(-200220, detail=f"Device Specified: {name}")
        return b

    def get_device_attribute_int32_array(self, device_name, attribute):
        b = self._device(device_name)       # 0x2fdc / 0x2fdd: AI / AO sample modes
        modes = [AcquisitionType.FINITE.value, AcquisitionType.CONTINUOUS.value]
        return modes + [HWTSP] if b.hwtsp else modes

    def get_device_attribute_string(self, device_name, attribute):
        return self._device(device_name).product_type      # 0x631: product type

    def get_device_attribute_double_array(self, device_name, attribute):
        b = self._device(device_name)       # 0x2990 / 0x299b: AI / AO voltage ranges
        return list(b.ao_ranges if attribute == 0x299b else b.ai_ranges)

    def get_error_string(self, error_code):
        return MESSAGES.get(error_code, f"DAQmx status {error_code}")

    def get_extended_error_info(self):
        return ""

    def internal_get_last_created_chan(self):
        raise NotImplementedError       # nidaqmx then names the channel itself

    def hash_task_handle(self, task_handle):
        return hash(task_handle)

    @property
    def driver_version(self):
        return (24, 8, 0)


def _named(f: Fault) -> str:
    """The extended text of a fault that names its channel (as DAQmx's does)."""
    return f"Channel Name: {f.channel}" if f.channel else ""


def _unsupported(name: str):
    def call(self, *args, **kwargs):
        raise NotImplementedError(f"the stand-in NI-DAQmx interpreter has no {name}")
    call.__name__ = name
    return call


# every other DAQmx function of the interface: not there (nidaqmx's own NotImplementedError)
for _name in sorted(StandIn.__abstractmethods__):
    setattr(StandIn, _name, _unsupported(_name))
StandIn.__abstractmethods__ = frozenset()


def install(standin: StandIn):
    """Make every ``nidaqmx`` task (and ``Device``) from now on use ``standin``; the function
    replaced, to put back (``nidaqmx.utils._select_interpreter = previous``)."""
    import nidaqmx.utils
    previous = nidaqmx.utils._select_interpreter
    nidaqmx.utils._select_interpreter = lambda grpc_options=None, interpreter=None: standin
    return previous


class _Journal(list):
    """``calls`` that also go, one line each, to a file (another process's record)."""

    def __init__(self, path: str):
        super().__init__()
        self.path = path

    def append(self, item) -> None:
        super().append(item)
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(f"{os.getpid()} {item[0]} {item[1]}\n")


def install_from_environment():
    """The stand-in described by ``$PIEZO_DAQMX_STANDIN`` (JSON), installed in this process:
    ``{"nidaqmx": "missing"}`` hides the package; else ``board`` (:class:`Board`'s fields),
    ``joint`` (:class:`Joint`'s numbers), ``plant`` (the stage's parameters, over the paper's
    defaults; with ``joints``, one axis each, :meth:`StandIn.for_plant`, wired as ``wiring``
    says: ``{joint: Joint's fields}``), ``faults`` (:class:`Fault`'s fields), ``runtime``
    (false: no NI-DAQmx) and ``journal`` (a file the task calls are appended to). None when
    the variable is not set."""
    text = os.environ.get(ENV)
    if not text:
        return None
    spec = json.loads(text)
    if spec.get("nidaqmx") == "missing":
        sys.modules["nidaqmx"] = None        # import nidaqmx: ModuleNotFoundError
        return None
    from piezo_control.realtime.clock import MonotonicClock
    from piezo_sim.core.plant import Stage
    from piezo_sim.core.schema import PLANT, stage_from
    plant = PLANT.validate(spec.get("plant", {}))
    boards = [Board(**spec.get("board", {}))]
    runtime = spec.get("runtime", True)
    if plant["joints"]:
        standin = StandIn.for_plant(MonotonicClock(), plant, boards, spec.get("wiring"),
                                    runtime=runtime)
    else:
        standin = StandIn(MonotonicClock(), [Joint(Stage(stage_from(plant)),
                                                   **spec.get("joint", {}))],
                          boards, runtime=runtime)
    for f in spec.get("faults", []):
        standin.inject(**f)
    if spec.get("journal"):
        standin.calls = _Journal(spec["journal"])
    install(standin)
    return standin


__all__ = ["Board", "ENV", "Fault", "Joint", "LATE_CODES", "MESSAGES", "StandIn", "USB_6001",
           "install", "install_from_environment"]

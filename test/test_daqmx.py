"""The nidaqmx stage driver through NI's own ``nidaqmx``: only its interpreter is replaced
(``nidaqmx.utils._select_interpreter``) by the stand-in (``piezo_sim.drivers.daqmx_standin``:
the simulated stage behind an analog input and output, a sample clock on the loop's clock,
injectable late clocks and DAQmx errors); ``Task``, its channels, timing, stream readers and
writers and errors are NI's. In process, under the ideal clock, so every assertion is exact:
the paper's closed loop in both modes, late clocks as late ticks, mid-run errors as the safe
state, the tasks stopped and cleared, each start failure's one line, the identification of the
stand-in's stage. No ROS, no timing (the node's exits and diagnostics: test_daqmx_node.py)."""

import math
import sys

import numpy as np
import pytest

nidaqmx = pytest.importorskip("nidaqmx", reason="nidaqmx is not installed (the test extra "
                                                "installs it: pip install -e '.[test]')")

from piezo_control.core.cycle import ControlCycle  # noqa: E402
from piezo_control.core.joint_trajectory import JointTrajectory, Point  # noqa: E402
from piezo_control.core.metrics import tracking_metrics  # noqa: E402
from piezo_control.core.timebase import seconds  # noqa: E402
from piezo_control.drivers.daqmx import DaqmxDriver  # noqa: E402
from piezo_control.realtime.clock import IdealClock  # noqa: E402
from piezo_control.realtime.driver import DriverError  # noqa: E402
from piezo_control.realtime.handover import (DRIVER_ERROR, NO_SAMPLE, SAFE_STATE,  # noqa: E402
                                             SAMPLE_FIELDS, SampleRing, stamps_ns)
from piezo_control.realtime.loop import RealtimeLoop  # noqa: E402
from piezo_sim.core.loop import Config, run  # noqa: E402
from piezo_sim.core.plant import Stage  # noqa: E402
from piezo_sim.drivers.daqmx_standin import USB_6001, Board, Joint, StandIn  # noqa: E402

T_NS = 400_000            # 2.5 kHz
COL = {n: i for i, n in enumerate(SAMPLE_FIELDS)}
CFG = Config.from_yaml("config/paper.yaml")
# the paper's amplifier range, -20..120 V, from a +-10 V output: -2..10 V times 12
PAPER = {"amplifier_gain": 12.0}


@pytest.fixture
def standin(monkeypatch):
    """``make(board=..., **joint)``: a stand-in with the paper's stage on one joint, installed
    as the interpreter of every nidaqmx task of the test."""
    def make(board=Board(), clock=None, **joint):
        s = StandIn(clock or IdealClock(0), [Joint(Stage(CFG.stage), **joint)], [board])
        monkeypatch.setattr(nidaqmx.utils, "_select_interpreter",
                            lambda grpc_options=None, interpreter=None: s)
        return s
    return make


class Rig:
    """The loop with the nidaqmx driver under an ideal clock, fed the trajectory's per-sample
    stream (as test_rt_loop.py's Rig); ``before(k, rig)`` runs between ticks. The true position
    of every sample, from the stand-in's stage, in ``x_true``."""

    def __init__(self, make, ticks, values=PAPER, before=None, board=Board()):
        self.clock = IdealClock(0, on_sleep=self._between)
        self.standin = make(board=board, clock=self.clock)
        self.stage = self.standin.joints[0].stage
        self.x_true = []
        measure = self.stage.measure
        self.stage.measure = lambda: (self.x_true.append(self.stage.x), measure())[1]
        self.cycle = ControlCycle(CFG.controller_values, origin_ns=None)
        self.driver = DaqmxDriver(dict(values), self.clock)
        self.before = before
        self.logs = []
        self.loop = RealtimeLoop(self.driver, self.cycle, T_NS, self.clock,
                                 ring=SampleRing(ticks + 16), max_ticks=ticks)

    def _between(self, t_ns):
        x, v, a = CFG.trajectory.sample(seconds(t_ns))
        self.loop.inbox.post(("setpoint", JointTrajectory(t_ns, [Point(0, x, v, a)])))
        if self.before is not None:
            self.before(t_ns // T_NS, self)

    def run(self):
        self.loop.run()
        while len(self.loop.logs):
            self.logs.append(self.loop.logs.take())
        rows, n, lost = self.loop.ring.read(0)
        assert lost == 0 and n == self.loop.ticks
        return rows


# --- the closed loop ------------------------------------------------------------------------

@pytest.mark.parametrize("board, mode", [(Board(), "hwtsp"), (USB_6001, "on_demand")],
                         ids=["hwtsp", "on_demand"])
def test_the_papers_closed_loop_through_nidaqmx_gives_the_papers_figures(standin, board, mode):
    """auto: HWTSP on the PCIe board (the board's clock paces the loop), on demand on the USB
    one; either way the paper's run, lockstep under the ideal clock, within 2 % of 0.449 /
    0.022 um, and voltage for voltage the in-process loop's to a nanovolt."""
    steps = CFG.default_steps()
    rig = Rig(standin, steps, board=board)
    rows = rig.run()
    assert rig.driver.mode == mode and (rig.driver.wait_sample is not None) == (mode == "hwtsp")
    assert ("info", rig.driver._said) in rig.logs and "(mode auto)" in rig.driver._said
    assert rig.loop.ticks == steps and rig.loop.late_ticks == rig.loop.driver_errors == 0
    assert np.array_equal(stamps_ns(rows), np.arange(steps) * T_NS)
    m = tracking_metrics(rows[:, COL["t"]], np.array(rig.x_true), rows[:, COL["x_d"]],
                         rows[:, COL["x_d_dot"]], rows[:, COL["x_d_ddot"]])
    assert m["max_abs_error_motion_m"] == pytest.approx(0.449e-6, rel=0.02)
    assert m["max_abs_error_steady_m"] == pytest.approx(0.022e-6, rel=0.02)
    # the in-process loop's run, but for the last bits of the volts <-> metres scaling
    ref = run(CFG, steps)
    assert np.max(np.abs(rows[:, COL["v_in"]] - ref.v_in)) < 1e-9
    assert m["max_abs_error_motion_m"] == pytest.approx(ref.metrics["max_abs_error_motion_m"],
                                                        rel=1e-6)
    assert rig.driver._ao[0] == 0.0        # the end: the safe voltage on the output


def test_a_stall_under_hwtsp_is_a_late_tick_with_the_grid_kept(standin):
    """The loop held 1.5 ms (3.75 periods) at tick 100: the board's read comes after three
    further clocks and says -209800; the sample is the newest (103), the tick late, three
    clocks skipped, the next one 104: as the loop's own clock does (test_rt_loop.py)."""
    def before(k, rig):
        if k == 100:
            rig.clock.stall(1_500_000)
    rig = Rig(standin, 110, before=before)
    rows = rig.run()
    assert list(stamps_ns(rows)[98:103] // T_NS) == [98, 99, 103, 104, 105]
    assert rig.loop.late_ticks == 1 and rig.loop.skipped == 3
    assert rows[100, COL["late_us"]] == 1500.0 and rows[101, COL["late_us"]] == 0.0
    assert rig.loop.driver_errors == 0 and not (rows[:, COL["flags"]].astype(int)
                                                & (DRIVER_ERROR | SAFE_STATE)).any()


@pytest.mark.parametrize("call, code, warning", [
    ("read", -209800, False), ("read", -209802, False), ("read", -209803, False),
    ("read", 209800, True), ("read", 209802, True), ("write", -209801, False),
    ("write", 209801, True)])
def test_each_late_clock_the_board_reports_is_a_late_tick_never_a_fault(standin, call, code,
                                                                        warning):
    """The board says a read or a write missed its sample clock (as an error, or as a warning):
    that tick (a write's: the next one) is late, one deadline skipped, and nothing else: no
    driver error, no safe state, every sample on its grid instant."""
    def inject(k, rig):
        if k == 0:
            rig.standin.inject(call, code, at=100, warning=warning)
    rig = Rig(standin, 200, before=inject)
    rows = rig.run()
    late = 101 if call == "write" else 100
    assert rig.loop.late_ticks == 1 and rig.loop.skipped == 1
    assert rows[late, COL["late_us"]] > T_NS * 1e-3 and rows[late - 1, COL["late_us"]] == 0.0
    assert rig.loop.driver_errors == 0 and rig.loop.error is None
    assert not (rows[:, COL["flags"]].astype(int) & (DRIVER_ERROR | SAFE_STATE)).any()
    assert np.array_equal(stamps_ns(rows), np.arange(200) * T_NS)
    assert rig.standin.counts[call] > 100          # the fault was reached


@pytest.mark.parametrize("track", [True, False], ids=["tracked", "untracked"])
def test_a_board_clock_that_drifts_keeps_the_stamps_on_the_grid_and_piles_up_no_lateness(
        standin, monkeypatch, track):
    """The board's sample clock 100 ppm slower than the loop's (40 ns a period): the stamps
    stay the board's grid, k/fs from the first sample, and the deadlines follow the arrivals,
    so the lateness stays near 256 * 40 ns and no tick is late; without that following (the
    check that this test can fail) the 10 000th tick is a period behind, a deadline skipped."""
    if not track:
        import piezo_control.drivers.daqmx as daqmx
        monkeypatch.setattr(daqmx, "TRACK_SHIFT", 62)
    rig = Rig(standin, 15_000, board=Board(clock_ppm=100.0))
    rows = rig.run()
    if track:
        assert np.array_equal(stamps_ns(rows), np.arange(15_000) * T_NS)
        assert rig.loop.late_ticks == rig.loop.skipped == 0 and rig.loop.max_late_ns < 12_000
    else:          # late, and clocks taken for missed: the stamps leave the board's count
        assert rig.loop.skipped > 0 and rig.loop.max_late_ns >= T_NS
        assert not np.array_equal(stamps_ns(rows), np.arange(15_000) * T_NS)


# --- mid-run errors, the end ----------------------------------------------------------------

@pytest.mark.parametrize("board", [Board(), USB_6001], ids=["hwtsp", "on_demand"])
def test_a_read_error_mid_run_is_the_safe_state_ramping_through_the_board(standin, board):
    """The board stops giving samples (DAQmx -201003) at read 300: one error line with the
    code, the safe state, and the output ramps to 0 V at 1000 V/s through the board, which
    still takes it; the loop keeps its pace and lives."""
    writes = []

    def spy(k, rig):
        if k == 0:
            rig.standin.inject("read", -201003, at=300, count=None)
            w = rig.driver._write_one
            rig.driver._write_one = lambda a, t: (writes.append(float(a[0]) * 12.0), w(a, t))[1]
    rig = Rig(standin, 700, before=spy, board=board)
    rows = rig.run()
    assert rig.loop.error == ("stage driver read failed: DaqmxError: NI-DAQmx error -201003 in "
                              "read: Device cannot be accessed.")
    assert [t for _, t in rig.logs].count(rig.loop.error) == 1      # one line, not one a tick
    flags = rows[:, COL["flags"]].astype(int)
    assert not (flags[:300] & DRIVER_ERROR).any() and (flags[300:] & SAFE_STATE).all()
    ramp = np.array(writes[300:])
    reached = int(np.argmax(np.abs(ramp) < 1e-9))
    assert writes[299] > 5.0 and reached > 0 and np.all(np.abs(ramp[reached:]) < 1e-9)
    assert np.allclose(np.diff(ramp[:reached]), -0.4, atol=1e-9)    # 1000 V/s, 0.4 ms a tick
    assert rig.loop.ticks == 700 and np.array_equal(stamps_ns(rows)[:300], np.arange(300) * T_NS)


def test_a_write_error_stops_the_tasks_and_the_loop_lives_on_in_the_safe_state(standin):
    """The board refuses the output at write 300: both tasks are stopped at once (the output
    first), every write after fails with the same line (said once), the reads give no new
    sample, and the loop keeps ticking at its pace, in the safe state; at its end both tasks
    are cleared."""
    def inject(k, rig):
        if k == 0:
            rig.standin.inject("write", -201003, at=300)
    rig = Rig(standin, 400, before=inject)
    rows = rig.run()
    s = rig.standin
    ai, ao = (name for what, name in s.calls if what == "create")
    assert s.calls[-6:] == [("stop", ao), ("stop", ai), ("stop", ao), ("clear", ao),
                            ("stop", ai), ("clear", ai)]
    assert s.counts["write"] == 301 and s.counts["read"] == 301    # nothing more was asked
    assert rig.loop.error == ("stage driver write failed: DaqmxError: NI-DAQmx error -201003 "
                              "in write: Device cannot be accessed.")
    assert [t for _, t in rig.logs].count(rig.loop.error) == 1
    flags = rows[:, COL["flags"]].astype(int)
    assert (flags[300:] & DRIVER_ERROR).all() and (flags[301:] & NO_SAMPLE).all()
    assert rig.loop.ticks == 400
    assert rig.clock.now_ns() == 399 * T_NS         # the pace kept on the loop's clock


def test_stop_writes_the_safe_voltage_then_stops_and_clears_both_tasks(standin):
    rig = Rig(standin, 50)
    rig.run()
    s = rig.standin
    ai, ao = (name for what, name in s.calls if what == "create")
    assert s.calls == [("create", ai), ("create", ao), ("commit", ai), ("commit", ao),
                       ("start", ao), ("start", ai),
                       ("stop", ao), ("clear", ao), ("stop", ai), ("clear", ai)]
    assert rig.driver._ao[0] == 0.0 and s.tasks == {}
    rig.driver.stop()                                 # once only
    assert len(s.calls) == 10


def test_a_driver_built_and_never_started_clears_its_tasks_when_dropped(standin):
    s = standin()
    driver = DaqmxDriver(PAPER, IdealClock())
    assert [w for w, _ in s.calls] == ["create", "create", "commit", "commit"]
    del driver
    assert [w for w, _ in s.calls][4:] == ["stop", "clear", "stop", "clear"] and s.tasks == {}


# --- start failures ---------------------------------------------------------------------------

START_FAILURES = [
    ({"ai_channel": "Dev9/ai0"}, "NI-DAQmx: no device for the input Dev9/ai0 over [-10, 10] V "
     "(diff) (DAQmx error -200220: Device identifier is invalid.): set ai_channel and "
     "ao_channel to a device nilsdev or NI MAX lists"),
    ({"ao_channel": "Dev1/ao7"}, "NI-DAQmx: no such channel for the output Dev1/ao7 over "
     "[-2, 10] V (DAQmx error -200170: Physical channel specified does not exist on this "
     "device.): set ai_channel and ao_channel to channels the board has (nilsdev, NI MAX)"),
    ({"ai_max": 20.0}, "NI-DAQmx refused the input Dev1/ai0 over [-10, 20] V (diff) (DAQmx "
     "error -200077: Requested value is not a supported value for this property.): set "
     "ai_min/ai_max within the board's input ranges and terminal_config to one its inputs "
     "have"),
    ({"ao_max": 12.0}, "NI-DAQmx refused the output Dev1/ao0 over [-2, 12] V (DAQmx error "
     "-200077: Requested value is not a supported value for this property.): set "
     "ao_min/ao_max within the board's output range"),
    ({"mode": "hwtsp", "board": USB_6001}, "NI-DAQmx refused hardware-timed single point at "
     "2500 Hz (DAQmx error -200077: Requested value is not a supported value for this "
     "property.): set mode to on_demand (or auto), or fs to a rate the board takes"),
]


@pytest.mark.parametrize("values, line", START_FAILURES,
                         ids=["device", "channel", "ai_range", "ao_range", "hwtsp"])
def test_each_start_failure_is_one_line_naming_nidaqmx_and_what_to_do(standin, values, line):
    values = dict(values)
    s = standin(board=values.pop("board", Board()))
    with pytest.raises(DriverError) as err:
        DaqmxDriver(values, IdealClock())
    assert str(err.value) == line
    assert s.tasks == {}          # what was created is cleared


def test_no_runtime_and_no_package_are_one_line_each(standin, monkeypatch):
    s = standin()
    s.runtime = False              # nidaqmx's own DaqNotFoundError, as without NI-DAQmx
    with pytest.raises(DriverError, match=r"^NI-DAQmx: the NI-DAQmx runtime is not installed "
                                          r"on this machine .*python -m nidaqmx installdriver"):
        DaqmxDriver({}, IdealClock())
    for name in [m for m in sys.modules if m == "nidaqmx" or m.startswith("nidaqmx.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "nidaqmx", None)
    with pytest.raises(DriverError, match=r"^NI-DAQmx: the Python package nidaqmx is not "
                                          r"installed .*: pip install nidaqmx"):
        DaqmxDriver({}, IdealClock())


def test_two_channels_in_one_name_are_refused(standin):
    s = standin()
    with pytest.raises(DriverError, match="must name one channel each"):
        DaqmxDriver({"ai_channel": "Dev1/ai0:1"}, IdealClock())
    assert s.tasks == {}


def test_the_parameters_refuse_crossed_ranges_and_a_zero_gain():
    from piezo_control.core.params import ParamError
    for bad, name in (({"ai_min": 5.0, "ai_max": 5.0}, "ai_max"), ({"ao_min": 11.0}, "ao_max"),
                      ({"sensor_gain": 0.0}, "sensor_gain")):
        with pytest.raises(ParamError, match=name):
            DaqmxDriver(bad, IdealClock())


# --- identification through the driver ---------------------------------------------------------

def test_identification_through_the_driver_recovers_the_stand_ins_stage(standin, tmp_path):
    """The identify node's real-time path (Playback in the loop, LoopRecord, the fit) with the
    nidaqmx driver in HWTSP: the stage's k within 1 %."""
    from piezo_control.identification.fit import fit
    from piezo_control.identification.playback import Playback
    from piezo_control.identification.record import POSITION_TYPE, VOLTAGE_TYPE, LoopRecord
    from piezo_control.identification.schema import IDENTIFY
    from piezo_control.recording.bag import BagSink
    v_ref = IDENTIFY.build(IDENTIFY.validate({"loops": 1, "chirp_s": 0.75, "binary_s": 0.1,
                                              "step_hold_s": 0.005})).excitation
    clock = IdealClock(0)
    s = standin(clock=clock)
    driver = DaqmxDriver(PAPER, clock)
    pb = Playback(v_ref, clock, safe_voltage=0.0, safe_ramp_rate=1000.0, sample_timeout=0.01,
                  start_timeout=0.01)
    ring = SampleRing(len(v_ref) + 4096)
    loop = RealtimeLoop(driver, pb, T_NS, clock, ring=ring)
    sink = BagSink(str(tmp_path / "bag"), recorder="test")
    record = LoopRecord(sink, sink.add_topic("/position", POSITION_TYPE),
                        sink.add_topic("/voltage", VOLTAGE_TYPE), "piezo", pb, ring, 0)

    def between(t_ns):
        if (t_ns // T_NS) % 64 == 0:
            record.take()
        if pb.done:
            loop.stop()
    clock.on_sleep = between
    loop.run()
    record.finish()
    sink.close()
    assert pb.count == len(v_ref) and pb.failed is None and driver.mode == "hwtsp"
    t, v, x, commands = record.response(T_NS)
    model = fit(t, v, x, tau=1 / (2 * math.pi * 5000), profile=False,
                commands=commands).model
    assert model.k == pytest.approx(CFG.stage.k, rel=0.01)
    assert ("stop", s.calls[0][1]) in s.calls and s.tasks == {}


# --- the parameters where a lab reads them, the benchmark -------------------------------------

def test_the_docs_params_file_is_the_schemas_and_fits_the_controllers_range(tmp_path):
    """doc/daq.md's params file: every name a parameter of its node, the values accepted, and
    the controller's range within the driver's limits it gives."""
    import re

    from conftest import ROOT
    from piezo_control.core.schemas import CONTROLLER
    from piezo_control.drivers.daqmx import DAQMX
    from piezo_control.interfaces.params_files import load_schema_values
    text = open(f"{ROOT}/doc/daq.md", encoding="utf-8").read()
    block = re.search(r"<!-- daq-params -->\n```text\n(.*?)```\n<!-- /daq-params -->", text, re.S)
    assert block, "doc/daq.md lost its params file"
    path = tmp_path / "my_daq.yaml"
    path.write_text(block.group(1))
    d = DAQMX.validate(load_schema_values(DAQMX, str(path)))
    c = load_schema_values(CONTROLLER, str(path))
    g = d["amplifier_gain"]
    assert d["ao_min"] * g <= c["v_min"] < c["v_max"] <= d["ao_max"] * g
    import yaml
    assert set(yaml.safe_load(path.read_text())) == {"/**/nidaqmx",
                                                     "/**/robust_adaptive_controller"}


@pytest.mark.parametrize("module, argv", [
    ("piezo_control.nodes.controller", ["robust_adaptive_controller", "--help"]),
    ("piezo_control.nodes.identify", ["--help"])], ids=["controller", "identify"])
def test_help_lists_the_drivers_parameters(module, argv, capsys):
    import importlib
    assert importlib.import_module(module).main(argv) == 0
    out = capsys.readouterr().out
    assert "parameters of nidaqmx" in out and "  ai_channel (str, default 'Dev1/ai0'" in out


def test_the_benchmark_runs_and_renders_as_the_report_does():
    """``bench.daqmx`` on a few ticks: every figure there, and its section renders (the
    committed results too); no timing is asserted."""
    import json

    from bench import daqmx, report
    res = daqmx.measure(ticks=200, repeats=1)
    for group in ("modes", "xyz"):          # one joint; x, y, z in one task each way
        for mode in ("hwtsp", "on_demand"):
            m = res[group][mode]
            assert set(m["us_per_tick"]) == {"interpreter", "driver", "streams", "task"}
            assert all(v > 0 for v in m["us_per_tick"].values())
    for key in ("loop_cpu_per_tick_us", "loop_cpu_per_tick_us_xyz"):
        assert set(res[key]) == {"sim", "hwtsp", "on_demand"}
    text = daqmx.markdown(res)
    assert "the driver above the interpreter" in text and "hwtsp, x, y, z |" in text
    with open(daqmx.OUT, encoding="utf-8") as fh:
        stored = json.load(fh)
    assert "the driver above the interpreter" in report.RENDERERS["daqmx"](stored)

"""The nidaqmx stage driver with several joints (an XYZ stage on one board) through NI's own
``nidaqmx``: only its interpreter is replaced, by the stand-in holding one simulated axis per
joint (``StandIn.for_plant``); ``Task``, its channels, timing, the multi-channel stream reader
and writer and the errors are NI's. Under the ideal clock, so every assertion is exact: the
3-joint closed loop through the driver is the ``sim`` driver's 3-joint loop (per-axis stages,
cross-talk, the wiring and the scaling per joint, the controller's joints in another order);
a fault on channel y takes x, y and z to the safe state and names y; a start failure on one
channel is one line naming NI-DAQmx, the joint and the parameter to set; the end stops and
clears both tasks. No ROS (the node's exit 2, ``/diagnostics`` and Ctrl-C:
test_daqmx_node.py)."""

import numpy as np
import pytest

nidaqmx = pytest.importorskip("nidaqmx", reason="nidaqmx is not installed (the test extra "
                                                "installs it: pip install -e '.[test]')")

from piezo_control.core.joint_trajectory import JointTrajectory, knots_of  # noqa: E402
from piezo_control.core.joints import JointCycles  # noqa: E402
from piezo_control.core.params import ParamError  # noqa: E402
from piezo_control.core.schemas import CONTROLLER  # noqa: E402
from piezo_control.drivers.daqmx import DAQMX, DaqmxDriver  # noqa: E402
from piezo_control.realtime.clock import IdealClock  # noqa: E402
from piezo_control.realtime.driver import (DriverError, check_joint_limits,  # noqa: E402
                                           check_limits)
from piezo_control.realtime.handover import (DRIVER_ERROR, NO_SAMPLE, SAFE_STATE,  # noqa: E402
                                             SampleRing, sample_fields, stamps_ns)
from piezo_control.realtime.loop import RealtimeLoop  # noqa: E402
from piezo_sim.core.loop import Config  # noqa: E402
from piezo_sim.core.schema import PLANT  # noqa: E402
from piezo_sim.drivers.daqmx_standin import Board, StandIn  # noqa: E402
from piezo_sim.drivers.sim import SimAxes, SimDriver  # noqa: E402

T_NS = 400_000
CFG = Config.from_yaml("config/paper.yaml")
XYZ = ("x", "y", "z")
ORDER = ("z", "x", "y")           # the controller's joints: not the driver's order
STEPS = 1506
# three different axes (y stiffer, z lighter with its own noise) and 1-2 % cross-talk
PLANT_XYZ = {**CFG.plant_values, "joints": list(XYZ), "axes.y.k": 2.4e6, "axes.z.m": 1.5e-4,
             "axes.z.seed": 7, "coupling": [0.0, 0.0, 0.0, 0.02, 0.0, 0.0, 0.0, 0.01, 0.0]}
# the wiring and scaling of each joint, crossed over the board's channels
WIRING = {"x": {"ai": "Dev1/ai2", "ao": "Dev1/ao1", "sensor_gain": 4.5e-6,
                "amplifier_gain": 12.0},
          "y": {"ai": "Dev1/ai0", "ao": "Dev1/ao3", "sensor_gain": 5e-6, "sensor_offset": -1e-6,
                "amplifier_gain": 15.0},
          "z": {"ai": "Dev1/ai5", "ao": "Dev1/ao0", "sensor_gain": 9e-6, "sensor_offset": 2e-6,
                "amplifier_gain": 20.0}}


def daq_values(**extra) -> dict:
    """The driver's parameters for WIRING: x's scaling is the flat values', y and z their own."""
    v = {"joints": list(XYZ), "amplifier_gain": 12.0}
    for j, w in WIRING.items():
        v[f"channels.{j}.ai_channel"], v[f"channels.{j}.ao_channel"] = w["ai"], w["ao"]
        if j != "x":
            for name in ("sensor_gain", "sensor_offset", "amplifier_gain"):
                v[f"channels.{j}.{name}"] = w[name]
    return {**v, **extra}


@pytest.fixture
def standin(monkeypatch):
    """``make(clock, board=...)``: the stand-in with PLANT_XYZ's axes wired as WIRING,
    installed as the interpreter of every nidaqmx task of the test."""
    def make(clock, board=Board()):
        s = StandIn.for_plant(clock, PLANT_XYZ, [board], WIRING)
        monkeypatch.setattr(nidaqmx.utils, "_select_interpreter",
                            lambda grpc_options=None, interpreter=None: s)
        return s
    return make


class Rig:
    """The 3-joint loop of the paper's run (every joint the paper's trajectory) under an ideal
    clock, through ``driver``: 'sim' (SimAxes over PLANT_XYZ) or 'daq' (the nidaqmx driver
    over the stand-in holding the same axes); ``before(k, rig)`` runs between ticks."""

    def __init__(self, driver, make=None, ticks=STEPS, board=Board(), before=None, **ctrl):
        self.clock = IdealClock(0, on_sleep=self._between)
        cv = CONTROLLER.validate({**CFG.controller_values, "joints": list(ORDER),
                                  "stage_driver": driver, **ctrl})
        self.cycle = JointCycles(cv, origin_ns=None)
        if driver == "sim":
            self.driver = SimDriver(PLANT.validate(PLANT_XYZ), self.clock)
            self.standin = None
        else:
            self.standin = make(self.clock, board)
            self.driver = DaqmxDriver(daq_values(), self.clock)
        self.before = before
        self.fields = sample_fields(ORDER)
        self.col = {n: i for i, n in enumerate(self.fields)}
        self.loop = RealtimeLoop(self.driver, self.cycle, T_NS, self.clock, max_ticks=ticks,
                                 ring=SampleRing(ticks + 16, width=len(self.fields)))
        tr = JointTrajectory(0, knots_of(CFG.trajectory))
        self.loop.post(("setpoint", {j: tr for j in ORDER}))
        self.logs = []

    def _between(self, t_ns):
        if self.before is not None:
            self.before(t_ns // T_NS, self)

    def run(self):
        self.loop.run()
        while len(self.loop.logs):
            self.logs.append(self.loop.logs.take())
        rows, n, lost = self.loop.ring.read(0)
        assert lost == 0 and n == self.loop.ticks
        return rows

    def column(self, rows, joint, name):
        return rows[:, self.col[f"{joint}.{name}"]]


# --- the closed loop ------------------------------------------------------------------------

@pytest.mark.parametrize("board, mode", [(Board(), "hwtsp"), (Board(hwtsp=False), "on_demand")],
                         ids=["hwtsp", "on_demand"])
def test_three_joints_through_nidaqmx_are_the_sim_drivers_three_joint_loop(standin, board,
                                                                           mode):
    """One AI task and one AO task of three channels each, read and written by NI's
    multi-channel stream reader and writer: every joint's voltages are the sim driver's 3-joint
    loop's to a nanovolt and its positions to a femtometre (the volts <-> metres scaling's last
    bits), the stamps the same grid, nothing late, no error. The axes differ, the channels are
    crossed and scaled per joint and the controller's joints are in another order, so a joint
    read, scaled or written on another's channel would fail this."""
    sim, daq = Rig("sim"), Rig("daq", standin, board=board)
    assert isinstance(sim.driver, SimAxes) and daq.driver.joints == XYZ
    ref, rows = sim.run(), daq.run()
    assert daq.driver.mode == mode and daq.loop.driver_errors == daq.loop.late_ticks == 0
    assert np.array_equal(stamps_ns(rows), stamps_ns(ref))
    assert np.array_equal(stamps_ns(rows), np.arange(STEPS) * T_NS)
    for j in XYZ:
        v, v_ref = daq.column(rows, j, "v_in"), sim.column(ref, j, "v_in")
        assert np.max(np.abs(v - v_ref)) < 1e-9, j
        assert np.max(np.abs(daq.column(rows, j, "x") - sim.column(ref, j, "x"))) < 1e-15, j
        assert np.array_equal(daq.column(rows, j, "flags"), sim.column(ref, j, "flags")), j
        assert np.ptp(v) > 10.0, j                 # it moved: the paper's run on every joint
    # the joints differ (the axes are not the same), and x's is not y's on the wire
    assert np.max(np.abs(daq.column(rows, "x", "v_in") - daq.column(rows, "y", "v_in"))) > 1.0
    said = daq.driver._said
    assert ("info", said) in daq.logs
    assert "x: Dev1/ai2 in, Dev1/ao1 out; y: Dev1/ai0 in, Dev1/ao3 out; z: Dev1/ai5 in" in said
    # the end: the safe voltage on every output, the board's volts
    assert list(daq.driver._ao) == [0.0, 0.0, 0.0]


def test_hwtsp_late_clocks_with_three_joints_are_late_ticks_with_the_grid_kept(standin):
    """The loop held 1.5 ms at tick 100 (the board's read says -209800 after three further
    clocks) and a write at tick 150 that missed its clock (-209801): two late ticks, four
    clocks skipped, no error, every joint on the board's grid; the positions come in one list
    the driver reuses (no list a tick)."""
    lists = set()

    def before(k, rig):
        if k == 0:
            rig.standin.inject("write", -209801, at=150)
        if k == 100:
            rig.clock.stall(1_500_000)
        if k > 1:
            lists.add(id(rig.driver._xs))
    rig = Rig("daq", standin, ticks=200, before=before)
    rows = rig.run()
    assert list(stamps_ns(rows)[98:103] // T_NS) == [98, 99, 103, 104, 105]
    assert rig.loop.late_ticks == 2 and rig.loop.skipped == 4 and rig.loop.driver_errors == 0
    assert rows[100, rig.col["late_us"]] == 1500.0 and rows[151, rig.col["late_us"]] > 400.0
    for j in XYZ:
        assert not (rig.column(rows, j, "flags").astype(int) & (DRIVER_ERROR | SAFE_STATE)).any()
    assert len(lists) == 1 and rig.driver.read()[1] is rig.driver._xs


def test_the_limits_are_every_joints_and_the_controllers_must_lie_within(standin):
    clock = IdealClock(0)
    standin(clock)
    drv = DaqmxDriver(daq_values(), clock)
    # -2..10 V out: x's x12 gives -24..120 V, y's x15 -30..150, z's x20 -40..200
    assert drv.limits == (-24.0, 120.0)
    check_limits(drv, -20.0, 120.0)
    with pytest.raises(DriverError, match=r"not within the stage driver's limits \[-24, 120\]"):
        check_limits(drv, -30.0, 120.0)
    # each joint's own range too (the loop's start checks every joint's)
    cv = {**CFG.controller_values, "joints": list(ORDER), "stage_driver": "nidaqmx"}
    check_joint_limits(drv, CONTROLLER.validate(cv))
    with pytest.raises(DriverError, match=r"^the controller's range for joint 'z', \[gains\.z\."
                                          r"v_min, gains\.z\.v_max\], = \[-20, 150\] V is not "
                                          r"within the stage driver's limits \[-24, 120\] V$"):
        check_joint_limits(drv, CONTROLLER.validate({**cv, "gains.z.v_max": 150.0}))


# --- a fault on one channel -------------------------------------------------------------------

@pytest.mark.parametrize("call, code, channel, line", [
    ("read", -201265, "Dev1/ai0", "stage driver read failed (channel y): DaqmxError: NI-DAQmx "
     "error -201265 in read (Dev1/ai0): Overvoltage protection has been activated."),
    ("write", -201265, "Dev1/ao3", "stage driver write failed (channel y): DaqmxError: NI-DAQmx "
     "error -201265 in write (Dev1/ao3): Overvoltage protection has been activated."),
    ("read", -201003, "", "stage driver read failed: DaqmxError: NI-DAQmx error -201003 in "
     "read: Device cannot be accessed.")], ids=["y_input", "y_output", "the_board"])
def test_a_fault_on_channel_y_takes_x_y_and_z_to_the_safe_state(standin, call, code, channel,
                                                                 line):
    """DAQmx names y's input (or output) at call 300: the loop's one line names channel y and
    DAQmx's code and channel, and every joint is in the safe state from that tick on; a read
    error ramps every output to 0 V through the board, a write error stops both tasks (the
    outputs hold; the reads give no new sample). A board-wide error names no channel."""
    def inject(k, rig):
        if k == 0:
            rig.standin.inject(call, code, at=300, count=None, channel=channel)
    rig = Rig("daq", standin, ticks=700, before=inject)
    rows = rig.run()
    assert rig.loop.error == line
    assert [t for _, t in rig.logs].count(line) == 1          # one line, not one a tick
    for j in XYZ:
        flags = rig.column(rows, j, "flags").astype(int)
        assert not (flags[:300] & (DRIVER_ERROR | SAFE_STATE)).any(), j
        assert (flags[300:] & SAFE_STATE).all() and (flags[300:] & DRIVER_ERROR).all(), j
        v = rig.column(rows, j, "v_in")
        assert v[299] > 5.0 and np.all(np.isfinite(v)), j
        if call == "read":        # the ramp at 1000 V/s (0.4 V a tick) to 0 V, on every joint
            ramp = v[300:]
            reached = int(np.argmax(np.abs(ramp) < 1e-9))
            assert reached > 0 and np.all(np.abs(ramp[reached:]) < 1e-9), j
            assert np.allclose(np.diff(ramp[:reached]), -0.4, atol=1e-9), j
    if call == "write":
        assert rig.standin.counts["write"] == 301 and rig.standin.counts["read"] == 301
        assert (rig.column(rows, "x", "flags")[301:].astype(int) & NO_SAMPLE).all()
    assert rig.loop.ticks == 700 and rig.clock.now_ns() == 699 * T_NS    # alive, on pace
    assert rig.standin.tasks == {}                 # stopped and cleared at the end


def test_the_channel_a_daqmx_error_names_is_found_in_each_of_its_forms(standin):
    """DAQmx names a channel as ``Channel Name: Dev1/ai0`` or as ``Physical Channel Name:
    ai0`` beside ``Device: Dev1``; a channel not the driver's is no joint's."""
    from nidaqmx.errors import DaqError
    standin(IdealClock(0))
    drv = DaqmxDriver(daq_values(), IdealClock(0))
    for text, want in (("x.\n\nChannel Name: Dev1/ao3\n\nTask Name: t", "y"),
                       ("x.\nDevice: Dev1\nPhysical Channel Name: ai5", "z"),
                       ("x.\n\nChannel Name: DEV1/AI2", "x"),
                       ("x.\n\nChannel Name: Dev1/ai7", None),
                       ("x.\n\nStatus Code: -200000", None)):
        err = drv._fault("read", DaqError(text, -200000))
        assert getattr(err, "channel", None) == want, text


# --- start failures ---------------------------------------------------------------------------

START = [
    ({"channels.y.ai_channel": "Dev1/ai99"}, "NI-DAQmx: no such channel for the input Dev1/ai99 "
     "(joint y) over [-10, 10] V (diff) (DAQmx error -200170: Physical channel specified does "
     "not exist on this device.): set channels.y.ai_channel to a channel the board has "
     "(nilsdev, NI MAX)"),
    ({"channels.z.ao_channel": "Dev9/ao0"}, "NI-DAQmx: no device for the output Dev9/ao0 (joint "
     "z) over [-2, 10] V (DAQmx error -200220: Device identifier is invalid.): set "
     "channels.z.ao_channel to a device nilsdev or NI MAX lists"),
    ({"channels.y.ai_channel": "Dev1/ai0:1"}, "NI-DAQmx: channels.y.ai_channel 'Dev1/ai0:1' "
     "must name one channel (a joint has one analog input and one analog output)"),
    ({"fault": ("commit", -200077, "Dev1/ao3")}, "NI-DAQmx refused the tasks, at Dev1/ao3 (joint "
     "y) (DAQmx error -200077: Requested value is not a supported value for this property.): "
     "check that no other program holds the board, and the channels and ranges in NI MAX's "
     "test panels"),
]


@pytest.mark.parametrize("values, line", START, ids=["channel", "device", "two", "commit"])
def test_a_start_failure_on_one_channel_is_one_line_naming_its_joint(standin, values, line):
    values = dict(values)
    s = standin(IdealClock(0))
    if "fault" in values:
        call, code, channel = values.pop("fault")
        s.inject(call, code, channel=channel)
    with pytest.raises(DriverError) as err:
        DaqmxDriver(daq_values(**values), IdealClock(0))
    assert str(err.value) == line
    assert s.tasks == {}          # what was created is cleared


def test_the_parameters_refuse_two_joints_on_one_channel_and_foreign_or_zero_entries():
    for bad, says in (({"channels.z.ai_channel": "dev1/AI0"}, r"channels\.z\.ai_channel="
                       r"'dev1/AI0': is also the channel of joint 'y': one per joint"),
                      ({"channels.z.sensor_gain": 0.0}, r"channels\.z\.sensor_gain=0.0: must "
                       "not be 0"),
                      ({"channels.w.ai_channel": "Dev1/ai7"}, r"'w' is not one of joints "
                       r"\['x', 'y', 'z'\]"),
                      ({"channels.y.amplifier_gain": -1.0}, r"channels\.y\.amplifier_gain=-1.0"
                       ": must be > 0")):
        with pytest.raises(ParamError, match=says):
            DAQMX.validate(daq_values(**bad))
    # no joints: one channel, the flat values; a map entry then names no joint of the driver
    assert DAQMX.joints(DAQMX.validate({})) == ("",)
    with pytest.raises(ParamError, match=r"'x' is not one of joints \[\]"):
        DAQMX.validate({"channels.x.ai_channel": "Dev1/ai1"})
    # one named joint: its entries are the flat values
    one = DAQMX.validate({"joints": ["x"], "channels.x.ai_channel": "Dev1/ai3"})
    assert one["ai_channel"] == "Dev1/ai3"


# --- the end ----------------------------------------------------------------------------------

def test_the_end_writes_the_safe_voltage_on_every_channel_then_stops_and_clears_both_tasks(
        standin):
    rig = Rig("daq", standin, ticks=50)
    reads, writes = [], []
    r, w = rig.driver._read_one, rig.driver._write_one
    rig.driver._read_one = lambda a, t: (reads.append(1), r(a, t))[1]
    rig.driver._write_one = lambda a, t: (writes.append(list(a)), w(a, t))[1]
    rig.run()
    s = rig.standin
    ai, ao = (name for what, name in s.calls if what == "create")
    assert s.calls == [("create", ai), ("create", ao), ("commit", ai), ("commit", ao),
                       ("start", ao), ("start", ai),
                       ("stop", ao), ("clear", ao), ("stop", ai), ("clear", ai)]
    assert writes[-1] == [0.0, 0.0, 0.0] and s.tasks == {}
    assert len(reads) == 50 and len(writes) == 51     # one read, one write a tick; the safe
    # voltage at the end


# --- the parameters where a lab reads them ----------------------------------------------------

def test_the_docs_xyz_params_file_is_the_schemas_and_the_stage_it_says(tmp_path):
    """doc/daq.md's XYZ block: every name a parameter of its node, the same joints in both
    sections, Z's own sensor scaling and travel, and the controller's range within the limits
    the driver's outputs give."""
    import re

    import yaml
    from conftest import ROOT
    from piezo_control.interfaces.params_files import load_schema_values
    text = open(f"{ROOT}/doc/daq.md", encoding="utf-8").read()
    block = re.search(r"<!-- daq-xyz-params -->\n```text\n(.*?)```\n<!-- /daq-xyz-params -->",
                      text, re.S)
    assert block, "doc/daq.md lost its XYZ params file"
    path = tmp_path / "my_xyz_daq.yaml"
    path.write_text(block.group(1))
    d = DAQMX.validate(load_schema_values(DAQMX, str(path)))
    c = CONTROLLER.validate(load_schema_values(CONTROLLER, str(path)))
    assert c["stage_driver"] == "nidaqmx"
    assert DAQMX.joints(d) == CONTROLLER.joints(c) == XYZ
    per = {j: DAQMX.values_for(d, j) for j in XYZ}
    assert [per[j]["ai_channel"] for j in XYZ] == ["Dev1/ai0", "Dev1/ai1", "Dev1/ai2"]
    assert [per[j]["sensor_gain"] for j in XYZ] == [4.5e-6, 4.5e-6, 1.5e-6]
    assert [CONTROLLER.values_for(c, j)["position_max"] for j in XYZ] == [45e-6, 45e-6, 15e-6]
    lo, hi = d["ao_min"] * d["amplifier_gain"], d["ao_max"] * d["amplifier_gain"]
    assert lo <= c["v_min"] < c["v_max"] <= hi
    assert set(yaml.safe_load(path.read_text())) == {"/**/nidaqmx",
                                                     "/**/robust_adaptive_controller"}

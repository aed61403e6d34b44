"""A whole stage identified through one multi-channel driver, in process: every joint's
excitation in turn in one run of the real-time loop (``JointPlaybacks``), the others held at
rest, a bag per joint, every joint's fit and tuning, one params file the controller with
several joints loads; the excitation bounded by every joint's travel limits. Under the ideal
clock, so every assertion is exact; a short excitation and the smallest gain search, with
Jacobian intervals (``profile=False``), to keep it to a few seconds. No ROS."""

import math

import numpy as np
import pytest
import yaml

from piezo_control.core.params import ParamError
from piezo_control.core.schemas import CONTROLLER
from piezo_control.identification.data import load_response
from piezo_control.identification.pipeline import fit_response, identify_joints
from piezo_control.identification.playback import JointPlaybacks, Playback, WriteInstants
from piezo_control.identification.record import (POSITION_TYPE, VOLTAGE_TYPE, LoopRecord,
                                                 RingRows)
from piezo_control.identification.schema import IDENTIFY
from piezo_control.interfaces import params_files
from piezo_control.realtime.clock import IdealClock
from piezo_control.realtime.handover import SampleRing, sample_fields
from piezo_control.realtime.loop import RealtimeLoop
from piezo_control.recording.bag import BagSink
from piezo_sim.core.loop import Config
from piezo_sim.drivers.sim import SimDriver

T_NS = 400_000            # 2.5 kHz
SHORT = {"loops": 1, "chirp_s": 0.05, "binary_s": 0.02, "step_hold_s": 0.005}
XYZ = ("x", "y", "z")
K = {"x": 1.6e6, "y": 2.0e6, "z": 2.4e6}
# three different axes, each with its own noise; 1-2 % cross-talk (row-major, zero diagonal).
# The sensors' range is widened below the rest (-1 um at 0 V): the sim adds the cross-talk to
# its reading after the sensor's clipping, so a clipped reading would not be the constant
# pipeline.clipped finds it by (a real sensor clips what it measures, cross-talk and all)
STAGE = {"joints": list(XYZ), "axes.x.k": K["x"], "axes.y.k": K["y"], "axes.z.k": K["z"],
         "axes.x.b": 2500.0, "axes.z.b": 3500.0, "axes.y.m": 0.09, "axes.y.seed": 2,
         "axes.z.seed": 3, "sensor_min": -50e-6,
         "coupling": [0.0, 0.02, 0.01, 0.02, 0.0, 0.01, 0.01, 0.02, 0.0]}
TAU = 1 / (2 * math.pi * 5000)
CFG = Config.from_yaml("config/paper.yaml")


def excitation(**over):
    return IDENTIFY.build(IDENTIFY.validate({**SHORT, **over})).excitation


class Together:
    """Every joint's excitation at once (what identify does not do): the same commands on
    every channel, as the loop's cycles."""

    def __init__(self, joints, commands, clock, **kw):
        self.joints = tuple(joints)
        self.cycles = [Playback(commands, clock, **kw) for _ in joints]
        self.n = len(commands)
        self.log = None

    done = property(lambda self: all(c.done for c in self.cycles))
    failed = property(lambda self: next((c.failed for c in self.cycles if c.failed), None))

    def wrote(self, t_ns):
        for c in self.cycles:
            c.wrote(t_ns)

    def begin_stop(self, now_ns):
        for c in self.cycles:
            c.begin_stop(now_ns)


class Stage:
    """The sim driver with the joints of ``plant``, the excitation of each joint in turn
    (``playback``: JointPlaybacks, or another of its shape) through the loop under an ideal
    clock, a bag per joint in ``folder`` (as the identify node records them)."""

    def __init__(self, folder, commands, plant=None, playback=JointPlaybacks, driver=None):
        self.clock = IdealClock(0, on_sleep=self._between)
        plant = {**CFG.plant_values, **STAGE, **(plant or {})}
        self.joints = tuple(plant["joints"])
        self.sim = SimDriver(plant, self.clock)
        self.driver = driver(self.sim) if driver else self.sim
        kw = {"safe_voltage": 0.0, "safe_ramp_rate": 1000.0, "sample_timeout": 0.01,
              "start_timeout": 0.01}
        self.playback = playback(self.joints, commands, self.clock, **kw)
        pb = self.playback
        self.ring = SampleRing(pb.n + 4096, width=len(sample_fields(self.joints)))
        self.logs = []
        self.loop = RealtimeLoop(WriteInstants(self.driver, pb, self.clock), pb, T_NS,
                                 self.clock, ring=self.ring)
        self.loop.logs.post = self.logs.append
        rows = RingRows(self.ring)
        self.sinks, self.records = [], []
        segments = getattr(pb, "segments", [(0, pb.n)] * len(self.joints))
        for j, c, seg in zip(self.joints, pb.cycles, segments):
            sink = BagSink(str(folder / j), recorder="test")
            self.sinks.append(sink)
            self.records.append(LoopRecord(sink, sink.add_topic("/position", POSITION_TYPE),
                                           sink.add_topic("/voltage", VOLTAGE_TYPE), j, c,
                                           self.ring, 0, joints=self.joints, samples=seg,
                                           rows=rows))

    def _between(self, t_ns):
        if (t_ns // T_NS) % 64 == 0:
            self.records[0].take()
        if self.playback.done or self.playback.failed:
            self.loop.stop()          # (no thread: only the flag, taken at the next tick)

    def run(self):
        self.loop.run()
        for r, s in zip(self.records, self.sinks):
            r.finish()
            s.close()
        return self

    def responses(self) -> dict:
        return {j: r.response(T_NS) for j, r in zip(self.joints, self.records)}


def test_three_axes_are_identified_one_after_another_into_one_params_file(tmp_path):
    v_ref = excitation()
    n = len(v_ref)
    st = Stage(tmp_path, v_ref).run()
    pb = st.playback
    assert pb.done and pb.failed is None and st.records[0].lost == 0 and pb.n == 3 * n
    # what the loop wrote, sample by sample: each joint's excitation in its own third of the
    # run, every other joint at rest (0 V) meanwhile
    rows, _, _ = st.ring.read(0)
    col = {c: i for i, c in enumerate(sample_fields(XYZ))}
    for i, j in enumerate(XYZ):
        for k, other in enumerate(XYZ):
            seg = rows[i * n:(i + 1) * n, col[f"{other}.v_in"]]
            if k == i:
                assert list(seg) == [float(u) for u in v_ref]
            else:
                assert not seg.any()
    # each joint's record is its own excitation's samples, on the grid, into its own bag
    for i, (j, rec) in enumerate(zip(XYZ, st.records)):
        assert rec.stamps == [(i * n + k) * T_NS for k in range(n)]
        assert rec.v == [float(u) for u in v_ref]
        assert list(rec.x) == list(rows[i * n:(i + 1) * n, col[f"{j}.x"]])
        t, v, x, cmd = rec.response(T_NS)
        tb, vb, xb, cb = load_response(str(tmp_path / j))     # what `identify --bag` reads
        assert list(tb) == list(t) and list(vb) == list(v) and list(xb) == list(x)
        assert all(np.array_equal(a, b) for a, b in zip(cb, cmd))
    # every joint fitted and tuned, one file
    path = tmp_path / "stage.yaml"
    said = []
    out = identify_joints(st.responses(), tau=TAU, params_file=str(path), stage_driver="sim",
                          source="the xyz stage", n_random=2, n_starts=0, log=said.append,
                          profile=False, timing_model=None)
    # (lockstep tuning only: this is the file's plumbing; the search under the timing model is
    # test_tune_identified.py's)
    fits = {j: o["fit"].model for j, o in out["joints"].items()}
    for j in XYZ:
        assert abs(fits[j].k / K[j] - 1) < 0.01, (j, fits[j].k)
    assert abs(fits["x"].b / 2500.0 - 1) < 0.02 and abs(fits["z"].b / 3500.0 - 1) < 0.02
    assert said[-1] == f"wrote {path} (x, y, z)"
    text = path.read_text()
    # the names quoted (to rcl an unquoted y is true); each joint's numbers in the header
    assert '    joints: ["x", "y", "z"]\n' in text and '    stage_driver: "sim"' in text
    for j in XYZ:
        assert f"# joint '{j}': {n} samples at 2500 Hz" in text
        assert f"#   k      = {fits[j].k:.6g}  [" in text
    params = yaml.safe_load(text)["/**/robust_adaptive_controller"]["ros__parameters"]
    assert "k_hat" not in params and "k_p" not in params   # only the joints' own entries
    for j in XYZ:
        gains = out["joints"][j]["tuning"]["gains"]
        assert params[f"gains.{j}.k_hat"] == fits[j].k and params[f"gains.{j}.m_hat"] == fits[j].m
        assert params[f"gains.{j}.k_p"] == gains.k_p
        assert params[f"gains.{j}.K_inv"] == list(gains.K_inv)
    # the controller with several joints takes it after config/paper.yaml, every joint its own
    docs = [params_files.read("config/paper.yaml"), params_files.read(str(path))]
    values = params_files.schema_values(CONTROLLER, docs, "/robust_adaptive_controller")
    assert CONTROLLER.joints(values) == XYZ and values["stage_driver"] == "sim"
    for j in XYZ:
        vj = CONTROLLER.values_for(values, j)
        assert vj["k_hat"] == fits[j].k and vj["b_hat"] == fits[j].b
        assert vj["alpha"] == out["joints"][j]["tuning"]["gains"].alpha


def test_together_the_cross_talk_would_bias_the_stiffness(tmp_path):
    """Why one after another: excited together with the same commands, x's reading carries
    2 % of y's and 1 % of z's displacement, which the same voltage made, so x's static gain
    reads 1 + 0.02 k_x/k_y + 0.01 k_x/k_z times its own: k_x 2.2 % low (one after another,
    above: within 0.1 %)."""
    v_ref = excitation()
    st = Stage(tmp_path, v_ref, playback=Together).run()
    t, v, x, cmd = st.records[0].response(T_NS)
    k = fit_response(t, v, x, tau=TAU, commands=cmd, profile=False).model.k
    expected = K["x"] / (1 + 0.02 * K["x"] / K["y"] + 0.01 * K["x"] / K["z"])
    assert k / K["x"] - 1 == pytest.approx(-0.0222, abs=0.001)
    assert abs(k / expected - 1) < 0.001


class NanOn:
    """The sim driver whose channel ``joint`` reads NaN from the read ``at`` on."""

    def __init__(self, sim, joint, at):
        self.sim, self.i, self.at, self.n = sim, sim.joints.index(joint), at, 0
        self.joints, self.limits, self.last_write_ns = sim.joints, sim.limits, None
        self.start, self.stop = sim.start, sim.stop

    def read(self):
        self.n += 1
        t, xs = self.sim.read()
        if self.n > self.at:
            xs = list(xs)
            xs[self.i] = float("nan")
        return t, xs

    def write(self, vs):
        self.sim.write(vs)
        self.last_write_ns = self.sim.last_write_ns


def test_one_joints_channel_lost_ends_every_joints_excitation(tmp_path):
    v_ref = excitation()
    st = Stage(tmp_path, v_ref, driver=lambda sim: NanOn(sim, "y", 300)).run()
    pb = st.playback
    # y's channel gone for sample_timeout (10 ms): y's excitation ends, and with it x's and z's
    assert pb.failed.startswith("joint 'y': the stage stopped giving samples for 0.010")
    assert all(c.safe_state for c in pb.cycles) and not pb.done
    assert "joint 'y' is in the safe state" in pb.cycles[0].failed
    assert [lv for lv, text in st.logs if "excitation ended" in text] == ["error"]   # one line
    assert st.loop.vs == [0.0, 0.0, 0.0]
    # x played on (a gap of y's is y's hold) until y's timeout at sample 325, 26 ticks after
    # its last reading; y's own excitation had not begun
    assert len(st.records[0].stamps) == 326 and st.records[1].stamps == []


def test_the_excitation_keeps_within_every_joints_travel_limits():
    """The predicted displacement of the default excitation (20..34 V, at most 1 um/V, 5 um
    offset: up to 39 um) against the travel limits, the controller's parameters."""
    def build(**over):
        return IDENTIFY.build(IDENTIFY.validate({**SHORT, **over}))
    assert build().limits.x_max == CONTROLLER.by_name["position_max"].default == 45e-6
    assert build(position_max=39.01e-6).limits.x_max == 39.01e-6
    with pytest.raises(ParamError, match=r"excitation refused: predicted displacement -5\.\.39 "
                       r"um .* leaves the travel limits \(position_min\.\.position_max\) "
                       r"0\.\.38\.99 um"):
        build(position_max=38.99e-6)
    # several joints: each its own limits; the first joint beyond them is named
    many = {"joints": list(XYZ), "stage_driver": "sim"}
    c = build(**many, **{"limits.y.position_max": 40e-6})
    assert [lim.x_max for lim in c.joint_limits] == [45e-6, 40e-6, 45e-6]
    with pytest.raises(ParamError, match="the travel limits of joint 'z' "
                                         r"\(limits\.z\.position_min\.\.position_max\) 0\.\.30"):
        build(**many, **{"limits.z.position_max": 30e-6})
    # the lower limit: the stage rests where it rests (0 V: -5..5 um by these bounds; the
    # paper's stage at -1 um, below the sensor's zero), and no command may take it lower
    assert build(position_min=1e-6).limits.x_min == 1e-6
    tight = {"gain_min": 0.3e-6, "v_rest": 10.0}       # rest predicted from -2 um
    build(**tight, v_lo=12.0)
    with pytest.raises(ParamError, match=r"predicted displacement -3\.5\.\.39 um .* \(or as "
                                         r"far as the rest at 10 V: -2\.\.15 um\)"):
        build(**tight, v_lo=5.0)
    with pytest.raises(ParamError, match="several joints are identified through one stage "
                                         "driver: set stage_driver"):
        build(joints=list(XYZ))

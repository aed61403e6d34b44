"""The loop stays safe under bad input and faults.

Every fault is injected into the real nodes, each running as a separate process as in a user's
graph (``conftest.node_procs``); this test process stands in for the parts it replaces (the
plant, the trajectory publisher or the controller) with its probe node. Each test asserts the
outcome and that the nodes kept running (alive, answering, exit code 0 on SIGINT, no traceback).

* bad messages: ``position`` (non-finite, empty, another / no joint name, several joints),
  ``setpoint`` (non-finite, no point, no / several positions, joint mismatch; missing
  velocities/accelerations are zeros), ``voltage`` at the plant (non-finite: the previous one
  holds; out of range: clamped), stamps that repeat or go back;
* stale inputs: ``sensor_timeout`` (safe state, ERROR, bumpless resume), ``setpoint_timeout``
  (hold, WARN), a controller killed mid-run (the plant ramps to its safe voltage) and restarted;
* bad parameters: at start (YAML and ``-p``: exit code 2, one line; also what rcl itself cannot
  parse, and a params-file value rcl would drop), at run time (a hypothesis fuzz of every
  parameter of the controller, plant and trajectory nodes against an oracle built from the same
  ``Schema.validate``; gains the law cannot take at its last sample; values the core object
  cannot evaluate); a crash while starting is never a silent exit 0;
* bounded adaptation (in process): seconds of saturation, then recovery;
* load: three axes in lockstep with a recorder each (``PIEZO_LONG_TESTS=1``: 60 simulated s).

Where a node's answer can be computed, it is: the voltage of every controller test is replayed
through an in-process :class:`RobustAdaptiveController` fed with the samples the node reports
in ``~/state``, and must match bit for bit (so an ignored message provably changed nothing).
"""

from __future__ import annotations

import math
import re
from dataclasses import replace as dataclasses_replace
import os
import signal
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from hypothesis import HealthCheck, Phase, given, settings, strategies as st  # noqa: E402

from conftest import (PERIOD_NS, ROOT, Diagnostics, FakeLoop,  # noqa: E402
                      lockstep_args)
from piezo_control.core.law import Gains, RobustAdaptiveController  # noqa: E402
from piezo_control.core.params import ParamError  # noqa: E402
from piezo_control.core.schemas import CONTROLLER, TRAJECTORY, gains_from  # noqa: E402
from piezo_control.core.timebase import seconds, stamp_ns  # noqa: E402
from piezo_control.core.trajectory import Trajectory  # noqa: E402
from piezo_control.interfaces import messages  # noqa: E402
from piezo_control.interfaces.params_files import load_schema_values  # noqa: E402
from piezo_sim.graph.commands import lockstep_setpoints  # noqa: E402
from piezo_sim.core.loop import Config, run  # noqa: E402
from piezo_sim.core.plant import StageParams  # noqa: E402
from piezo_sim.core.schema import PLANT as PLANT_SCHEMA  # noqa: E402

CONFIG = os.path.join(ROOT, "config", "paper.yaml")
CONTROLLER_MOD = "piezo_control.nodes.controller"
TRAJECTORY_MOD = "piezo_control.nodes.trajectory"
PLANT_MOD = "piezo_sim.nodes.plant"
RECORDER_MOD = "piezo_control.nodes.recorder"
COMPOSED_MOD = "piezo_sim.nodes.composed"
COMPOSED = "piezo_loop"
CTRL = "robust_adaptive_controller"
PLANT = "piezo_plant"
TRAJ = "trajectory_publisher"
DAC_LSB = 140.0 / 65535             # 16-bit D/A over [-20, 120] V

if not os.path.exists(CONFIG):  # pragma: no cover - the lead generates it
    pytest.skip("config/paper.yaml is not there", allow_module_level=True)

CTRL_VALUES = load_schema_values(CONTROLLER, CONFIG)
GAINS = gains_from(CTRL_VALUES)


def ros_args(*params, sim=False, config=CONFIG, remaps=()):
    args = ["--ros-args"]
    if config:
        args += ["--params-file", config]
    args += ["-p", f"use_sim_time:={str(sim).lower()}"]
    for a, b in remaps:
        args += ["-r", f"{a}:={b}"]
    for p in params:
        args += ["-p", p]
    return args


def assert_clean_exit(*procs):
    """SIGINT -> exit code 0 and no traceback: the node survived whatever the test did."""
    for p in procs:
        assert p.alive(), f"{p.name} died:\n{p.stderr()}"
    for p in procs:
        code, _ = p.stop()
        err = p.stderr()
        assert code == 0, (p.name, code, err)
        assert "Traceback" not in err, (p.name, err)


def replay(states, gains=GAINS, events=None) -> list:
    """The voltages an in-process controller gives for the samples in ``states`` (``events``:
    index -> callable(ctrl) run before that sample, e.g. the safe state's set_enabled)."""
    ctrl = RobustAdaptiveController(gains)
    out = []
    for i, s in enumerate(states):
        if events and i in events:
            events[i](ctrl)
        out.append(ctrl.update(seconds(s["t_ns"]), s["x"], s["x_d"], s["x_d_dot"],
                               s["x_d_ddot"]))
    return out


def replay_with_safe_states(states, safe, gains=GAINS) -> list:
    """Real time: a loaded machine may stall the test's samples for longer than the
    sensor timeout, and a safe state the test did not ask for is left bumplessly. Replays
    ``states`` like :func:`replay`; where a sample's voltage differs, it must be exactly what
    the law gives after passing through the safe state (``set_enabled(False, safe)``, then
    ``True``). Returns the indices of the samples that followed a safe state."""
    import copy
    ctrl = RobustAdaptiveController(gains)
    after_safe = []
    for i, s in enumerate(states):
        args = (seconds(s["t_ns"]), s["x"], s["x_d"], s["x_d_dot"], s["x_d_ddot"])
        trial = copy.deepcopy(ctrl)
        if trial.update(*args) != s["v_in"]:
            # after a hold or a safe state the first sample is computed frozen at the held
            # (or ramped) output, and the law continues from it bumplessly
            held = s["v_in"]
            prev = states[i - 1]["v_in"] if i else safe
            assert min(prev, safe) - 1e-9 <= held <= max(prev, safe) + 1e-9, f"sample {i} jumped"
            ctrl.set_enabled(False, held)
            assert ctrl.update(*args) == held
            ctrl.set_enabled(True)
            after_safe.append(i)
            continue
        assert ctrl.update(*args) == s["v_in"], f"sample {i} is not the law's"
    return after_safe


def controller(node_procs, *params, sim=True, diag_period="0.05"):
    # real time: ~/state at every sample (its default is 50 Hz), as FakeLoop reads it; a test's
    # own state_publish_rate comes later and wins
    every = () if sim else ("state_publish_rate:=2500.0",)
    return node_procs(CONTROLLER_MOD, *ros_args(f"diagnostics_period:={diag_period}", *every,
                                                *params, sim=sim), name="controller")


# --- bad position messages --------------------------------------------------------------------

BAD_POSITIONS = [   # (reason counted, positions, names)
    ("non-finite position", (math.nan,), ("piezo",)),
    ("non-finite position", (math.inf,), ("piezo",)),
    ("non-finite position", (-math.inf,), ("piezo",)),
    ("empty position array", (), ("piezo",)),
    ("empty position array", (), ()),
    ("another joint", (5e-6,), ("other",)),
    ("missing joint name", (5e-6,), ()),
    ("another joint", (5e-6, 6e-6), ("a", "b")),         # several joints, not its own
    ("length mismatch", (5e-6, 6e-6), ("piezo",)),       # two values for one name
    ("length mismatch", (5e-6,), ("piezo", "b")),        # two names for one value
]


def test_bad_position_messages_are_ignored_counted_and_change_nothing(node_procs, ros_probe):
    ctrl = controller(node_procs)
    diag = Diagnostics(ros_probe)
    loop = FakeLoop(ros_probe, sim=True)
    loop.connect()
    loop.sample(0)
    loop.setpoint(1)                          # sample 1's setpoint: only bad positions for it
    expected: dict = {}
    for i, (reason, positions, names) in enumerate(BAD_POSITIONS, 1):
        loop.position(1, positions, names)    # one at a time: the reader keeps the newest only
        diag.wait_count(CTRL, "bad_position", i)
        expected[reason] = expected.get(reason, 0) + 1
    assert diag.rejects(CTRL) == expected
    states = [loop.states[0], loop.sample(1), loop.sample(2, x=5.5e-6)]
    # no bad message was answered: one voltage per good sample, nothing else ...
    assert len(loop.voltages) == len(loop.states) == 3
    assert loop.voltages == [s["v_in"] for s in states]
    # ... and none of them touched the law's state: an in-process law fed with the good samples
    # only gives the same voltages, bit for bit
    assert replay(states) == loop.voltages
    assert all(math.isfinite(v) and -20.0 <= v <= 120.0 for v in loop.voltages)
    diag.wait(CTRL, lambda lv, m, v: v["samples"] == "3", "3 samples")
    assert diag.value(CTRL, "law_errors") == "0" and diag.value(CTRL, "callback_errors") == "0"
    assert_clean_exit(ctrl)
    err = ctrl.stderr()
    for reason in expected:                  # the warning names what was wrong
        assert f"position ignored: {reason}" in err, reason
    assert "position ignored: another joint: 'other' (expected 'piezo')" in err


def test_a_burst_of_bad_positions_is_counted_in_full_and_warned_about_once_a_second(
        node_procs, ros_probe):
    # a deep reader so that none of the burst is dropped before it is counted
    ctrl = controller(node_procs, "qos_depth:=1000")
    diag = Diagnostics(ros_probe)
    loop = FakeLoop(ros_probe, sim=True)
    loop.connect()
    loop.sample(0)
    n = 200
    t0 = time.monotonic()
    for _ in range(n):
        loop.position(1, (math.nan,))
    diag.wait_count(CTRL, "bad_position", n)
    elapsed = time.monotonic() - t0
    assert diag.rejects(CTRL) == {"non-finite position": n}
    assert len(loop.voltages) == 1            # still only the answer to sample 0
    assert_clean_exit(ctrl)
    warnings = [line for line in ctrl.stderr().splitlines()
                if "position ignored: non-finite position" in line]
    # throttled: at most one warning per second of the burst (plus the first), never 200
    assert 1 <= len(warnings) <= 2 + elapsed, (len(warnings), elapsed)
    assert warnings[0].endswith("position ignored: non-finite position: nan (1 so far)")


# --- the decoding rules themselves (piezo_control.interfaces.messages, no ROS) ----------------------------

class _Obj:
    def __init__(self, **kw):
        self.__dict__.update(kw)


def _stamp(t_ns):
    return _Obj(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def _sp_msg(names=("piezo",), points=1, positions=(6e-6,), velocities=(1e-3,),
            accelerations=(0.5,), stamp_ns=1_000_000_000, from_start_ns=0):
    pt = _Obj(positions=list(positions), velocities=list(velocities),
              accelerations=list(accelerations), time_from_start=_stamp(from_start_ns))
    return _Obj(header=_Obj(stamp=_stamp(stamp_ns)), joint_names=list(names),
                points=[pt] * points)


def test_parse_setpoints_is_for_stamp_plus_time_from_start_with_missing_terms_zero():
    from piezo_control.interfaces.messages import parse_setpoints
    # 1 s + 0.5 ms, hand-checked; duck-typed: any object with the message's fields
    assert parse_setpoints(_sp_msg(from_start_ns=500_000), "piezo") == \
        [(1_000_500_000, 6e-6, 1e-3, 0.5)]
    assert parse_setpoints(_sp_msg(velocities=(), accelerations=()), "piezo") == \
        [(1_000_000_000, 6e-6, 0.0, 0.0)]
    assert parse_setpoints(_sp_msg(names=("x",)), None)[0][1] == 6e-6     # None: any one joint


def test_parse_setpoints_takes_every_point_at_its_own_time():
    from piezo_control.interfaces.messages import parse_setpoints
    msg = _sp_msg(stamp_ns=2_000_000_000)
    pts = []
    for i, (dt, x) in enumerate(((0, 1e-6), (400_000, 2e-6), (800_000, 3e-6))):
        pts.append(_Obj(positions=[x], velocities=[float(i)], accelerations=[],
                        time_from_start=_stamp(dt)))
    msg.points = pts
    # 2 s, 2.0004 s, 2.0008 s; velocities 0, 1, 2; no accelerations: 0
    assert parse_setpoints(msg, "piezo") == [(2_000_000_000, 1e-6, 0.0, 0.0),
                                             (2_000_400_000, 2e-6, 1.0, 0.0),
                                             (2_000_800_000, 3e-6, 2.0, 0.0)]


@pytest.mark.parametrize("kwargs, joint, reason", [
    (dict(names=("x",)), "piezo", "joint mismatch"),
    (dict(names=("piezo", "x")), None, "joint mismatch"),
    (dict(points=0), "piezo", "no points"),
    (dict(positions=(1e-6, 2e-6)), "piezo", "positions must hold one value per joint"),
    (dict(positions=(math.nan,)), "piezo", "non-finite setpoint"),
    (dict(accelerations=(math.inf,)), "piezo", "non-finite setpoint"),
    (dict(points=2), "piezo", "points not in time order"),   # two points for the same time
])
def test_parse_setpoints_refuses_with_the_reason(kwargs, joint, reason):
    from piezo_control.interfaces.messages import BadInput, parse_setpoints
    with pytest.raises(BadInput) as exc:
        parse_setpoints(_sp_msg(**kwargs), joint)
    assert exc.value.reason == reason


@pytest.mark.parametrize("names, position, joint, reason", [
    (["piezo"], [], "piezo", "empty position array"),
    (["piezo", "b"], [1.0, 2.0], None, "several joints"),
    ([], [1.0], "piezo", "missing joint name"),
    (["x"], [1.0], "piezo", "another joint"),
    (["piezo"], [math.nan], "piezo", "non-finite position"),
])
def test_parse_position_refuses_with_the_reason(names, position, joint, reason):
    from piezo_control.interfaces.messages import BadInput, parse_position
    msg = _Obj(header=_Obj(stamp=_stamp(400_000)), name=names, position=position)
    with pytest.raises(BadInput) as exc:
        parse_position(msg, joint)
    assert exc.value.reason == reason
    msg.name, msg.position = ["x"], [2e-6]
    assert parse_position(msg, None) == (400_000, 2e-6)


def test_one_set_of_decoding_rules_for_controller_graph_and_analysis():
    from piezo_control.analysis import analyze, bag
    from piezo_control.interfaces import messages
    from piezo_control.nodes import controller as controller_node
    from piezo_control.nodes import setpoints
    from piezo_sim.graph import collector as graph
    assert setpoints.parse_trajectory is messages.parse_trajectory
    assert controller_node.parse_position is messages.parse_position
    assert analyze.parse_setpoints is messages.parse_setpoints     # its public API
    for mod in (bag, graph):     # the bag's and the runner's decoding: the controller's rules
        assert mod.parse_trajectory is messages.parse_trajectory, mod.__name__
        assert mod.setpoints_of is messages.setpoints_of, mod.__name__
    for mod in (analyze, bag, graph):
        assert mod.parse_position is messages.parse_position, mod.__name__


# --- bad setpoint messages --------------------------------------------------------------------

BAD_SETPOINTS = [   # (reason counted, setpoint() keyword arguments)
    ("non-finite setpoint", dict(positions=(math.nan,))),
    ("non-finite setpoint", dict(positions=(math.inf,))),
    ("non-finite setpoint", dict(velocities=(math.inf,))),
    ("non-finite setpoint", dict(accelerations=(-math.nan,))),
    ("no points", dict(points=False)),
    ("positions must hold one value per joint", dict(positions=())),
    ("positions must hold one value per joint", dict(positions=(6e-6, 7e-6))),
    ("joint mismatch", dict(names=("other",))),
    ("joint mismatch", dict(names=())),
    ("joint mismatch", dict(names=("a", "other"), positions=(6e-6, 7e-6))),
]


def test_bad_setpoint_messages_are_ignored_and_counted(node_procs, ros_probe):
    ctrl = controller(node_procs)
    diag = Diagnostics(ros_probe)
    loop = FakeLoop(ros_probe, sim=True)
    loop.connect()
    first = loop.sample(0)
    expected: dict = {}
    for i, (reason, kwargs) in enumerate(BAD_SETPOINTS, 1):
        loop.setpoint(1, **kwargs)
        diag.wait_count(CTRL, "bad_setpoint", i)
        expected["setpoint " + reason] = expected.get("setpoint " + reason, 0) + 1
    assert diag.rejects(CTRL) == expected
    # sample 1's position: its setpoint never came (all were bad), so it waits for one
    loop.position(1, (5e-6,))
    ros_probe.spin_for(0.3)
    assert len(loop.states) == 1 and len(loop.voltages) == 1
    loop.setpoint(1, (7e-6,), (1e-4,), (0.5,))          # the good one: sample 1 is computed
    second = loop.wait_state(1)
    assert (second["x_d"], second["x_d_dot"], second["x_d_ddot"]) == (7e-6, 1e-4, 0.5)
    assert replay([first, second]) == loop.voltages
    assert_clean_exit(ctrl)
    err = ctrl.stderr()
    for reason in expected:
        assert f"setpoint ignored: {reason[len('setpoint '):]}" in err, reason


def test_missing_velocities_and_accelerations_are_taken_as_zero(node_procs, ros_probe):
    ctrl = controller(node_procs)
    diag = Diagnostics(ros_probe)
    loop = FakeLoop(ros_probe, sim=True)
    loop.connect()
    states = [loop.sample(0)]
    for k, kwargs in ((1, dict(velocities=(), accelerations=())),
                      (2, dict(velocities=(2e-4,), accelerations=())),
                      (3, dict(velocities=(), accelerations=(0.7,)))):
        loop.setpoint(k, (6e-6,), **kwargs)
        loop.position(k, (5e-6,))
        states.append(loop.wait_state(k))
    assert [(s["x_d_dot"], s["x_d_ddot"]) for s in states[1:]] == \
        [(0.0, 0.0), (2e-4, 0.0), (0.0, 0.7)]
    assert replay(states) == loop.voltages
    diag.wait(CTRL, lambda lv, m, v: v["samples"] == "4", "4 samples")
    assert diag.value(CTRL, "bad_setpoint") == "0"       # accepted, not ignored
    assert_clean_exit(ctrl)


# --- stamps that repeat or go back ------------------------------------------------------------

def test_real_time_repeated_and_backward_stamps_are_ignored_and_counted(node_procs, ros_probe):
    ctrl = controller(node_procs, "sensor_timeout:=10.0", "setpoint_timeout:=60.0", sim=False)
    diag = Diagnostics(ros_probe)
    loop = FakeLoop(ros_probe, sim=False)
    loop.connect()
    k = loop.start_realtime(0)
    last = loop.states[-1]["t_ns"] // PERIOD_NS
    nv = len(loop.voltages)
    samples = int(diag.fresh_report(CTRL)["samples"])   # every update so far
    for i, bad_k in enumerate((last, last - 1, 0), 1):   # the same stamp, one back, far back
        loop.position(bad_k, (9e-6,))
        diag.wait_count(CTRL, "bad_position", i)
    assert diag.rejects(CTRL) == {"stamp not increasing": 3}
    loop.position(k + 1, (5e-6,))
    loop.wait_state(k + 1)
    assert len(loop.voltages) == nv + 1                  # only the good sample was answered
    # the law never saw dt <= 0 (no law error) and the ignored samples changed nothing
    fresh = loop.fresh_states()
    assert replay(fresh) == [s["v_in"] for s in fresh]
    diag.wait(CTRL, lambda lv, m, v: v["samples"] == str(samples + 1), "samples")
    assert diag.value(CTRL, "law_errors") == "0"
    assert_clean_exit(ctrl)
    assert "position ignored: stamp not increasing" in ctrl.stderr()


def test_lockstep_repeated_stamp_is_answered_again_without_an_update(node_procs, ros_probe):
    # in lockstep the plant sends sample 0 again when its answer may have been lost: the
    # controller answers a copy of the last sample with the same voltage and no new update
    ctrl = controller(node_procs)
    diag = Diagnostics(ros_probe)
    loop = FakeLoop(ros_probe, sim=True)
    loop.connect()
    states = [loop.sample(0), loop.sample(1, x=5.2e-6)]
    nv = len(loop.voltages)
    loop.position(1, (9e-6,))                            # a copy (x differs: it is not used)
    ros_probe.spin_until(lambda: len(loop.voltages) > nv, what="the repeated answer")
    assert loop.voltages[-1] == states[-1]["v_in"]
    loop.position(0, (9e-6,))                            # backwards: ignored, counted
    diag.wait_count(CTRL, "bad_position", 1)
    assert diag.rejects(CTRL) == {"stamp not increasing": 1}
    states.append(loop.sample(2, x=5.4e-6))
    assert len(loop.states) == 3 and len(loop.voltages) == 4
    assert replay(states) == [s["v_in"] for s in states]
    diag.wait(CTRL, lambda lv, m, v: v["repeated_samples"] == "1", "the repeat counted")
    assert_clean_exit(ctrl)


# --- the plant's voltage input ----------------------------------------------------------------

class PlantProbe:
    """Publishes ``voltage`` to a real-time plant and collects its ``~/ground_truth``."""

    def __init__(self, probe):
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64
        self.probe, self.Float64 = probe, Float64
        self.truth: list = []
        self.sub = probe.node.create_subscription(
            JointState, f"/{PLANT}/ground_truth",
            lambda m: self.truth.append(dict(zip(m.name, m.position),
                                             t_ns=stamp_ns(m.header.stamp))), 10000)
        self.pub = probe.node.create_publisher(Float64, "/voltage", 10)
        probe.spin_until(lambda: self.sub.get_publisher_count() >= 1
                         and self.pub.get_subscription_count() >= 1, what="the plant")

    def send(self, v):
        self.pub.publish(self.Float64(data=float(v)))

    def apply(self, v, expect=None):
        """Send ``v`` until the plant's D/A output shows ``expect`` (default ``v``)."""
        want = v if expect is None else expect

        def applied():
            self.send(v)
            self.probe.spin_for(0.02)
            return bool(self.truth) and abs(self.truth[-1]["v_cmd"] - want) <= DAC_LSB
        self.probe.spin_until(applied, what=f"{want} V applied")

    def after(self, n_samples):
        n = len(self.truth)
        self.probe.spin_until(lambda: len(self.truth) > n + n_samples,
                              what=f"{n_samples} more samples")
        return self.truth[n:]


def plant_realtime(node_procs, *params):
    # 250 Hz: a probe in Python sees every sample even on a busy machine
    return node_procs(PLANT_MOD, *ros_args("fs:=250.0", "diagnostics_period:=0.05",
                                           "ground_truth_publish_rate:=250.0", *params),
                      name="plant")


def test_a_non_finite_voltage_is_ignored_and_the_previous_one_holds(node_procs, ros_probe):
    plant = plant_realtime(node_procs, "command_timeout:=60.0")
    diag = Diagnostics(ros_probe)
    pp = PlantProbe(ros_probe)
    pp.apply(50.0)
    for i, bad in enumerate((math.nan, math.inf, -math.inf), 1):
        pp.send(bad)
        diag.wait_count(PLANT, "bad_commands", i)
    after = pp.after(25)
    assert all(abs(g["v_cmd"] - 50.0) <= DAC_LSB for g in after)     # 50 V still holds
    assert all(math.isfinite(v) for g in pp.truth for v in g.values())
    assert diag.value(PLANT, "clamped_commands") == "0"
    pp.apply(30.0)                                 # and the next good command is followed
    assert_clean_exit(plant)
    err = plant.stderr()
    assert "voltage ignored: non-finite voltage: nan (1 so far)" in err


def test_an_out_of_range_voltage_is_clamped_as_the_amplifier_would(node_procs, ros_probe):
    plant = plant_realtime(node_procs, "command_timeout:=60.0")
    diag = Diagnostics(ros_probe)
    pp = PlantProbe(ros_probe)
    for i, (v, clamped) in enumerate(((500.0, 120.0), (-300.0, -20.0), (1e308, 120.0),
                                      (-1e308, -20.0)), 1):
        pp.apply(v, expect=clamped)
        diag.wait(PLANT, lambda lv, m, vals: int(vals["clamped_commands"]) >= i,
                  f"{i} clamped commands")
        after = pp.after(5)
        assert all(abs(g["v_cmd"] - clamped) <= DAC_LSB for g in after), v
        # the stack voltage follows the clamped command, never beyond the amplifier's range
        assert all(-20.0 - 1e-9 <= g["v_amp"] <= 120.0 + 1e-9 for g in pp.truth)
    assert diag.value(PLANT, "bad_commands") == "0"
    assert_clean_exit(plant)


def test_in_lockstep_a_non_finite_voltage_still_answers_the_sample(node_procs, ros_probe):
    """The probe plays controller and trajectory for a lockstep plant; its answers to samples
    0..5 are 10, nan, inf, 500, -inf, 10 V. The plant must step on every answer (no stall),
    hold the last finite command for the non-finite ones and clamp 500 V to 120 V."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Bool, Float64
    from trajectory_msgs.msg import JointTrajectory
    from piezo_control.ros.qos import latched_qos
    steps = 7
    plant = node_procs(PLANT_MOD, *ros_args("lockstep:=true", f"steps:={steps}",
                                            "diagnostics_period:=0.05", sim=True), name="plant")
    diag = Diagnostics(ros_probe)
    node = ros_probe.node
    durable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    answers = [10.0, math.nan, math.inf, 500.0, -math.inf, 10.0, 10.0]
    truth, done, seen = [], [], []
    pub_v = node.create_publisher(Float64, "/voltage", 10)

    def on_position(m):     # the controller: one answer per sample, by stamp
        k = stamp_ns(m.header.stamp) // PERIOD_NS
        seen.append(k)
        pub_v.publish(Float64(data=answers[k]))
    node.create_subscription(JointState, "/position", on_position, durable)
    node.create_subscription(JointState, f"/{PLANT}/ground_truth",
                             lambda m: truth.append(dict(zip(m.name, m.position))), durable)
    node.create_subscription(Bool, f"/{PLANT}/done", lambda m: done.append(m.data),
                             latched_qos())
    node.create_subscription(Clock, "/clock", lambda m: None, 10)
    node.create_subscription(JointTrajectory, "/setpoint", lambda m: None, 10)
    node.create_publisher(JointTrajectory, "/setpoint", 10)   # the loop must look complete
    ros_probe.spin_until(lambda: True in done, timeout=60, what="the plant's run to finish")
    ros_probe.spin_until(lambda: len(truth) >= steps, what="every ground-truth sample")
    assert sorted(set(seen)) == list(range(steps))
    # v_cmd at sample k is the command applied over [t_(k-1), t_k): the answer to sample k-1
    expected = [0.0, 10.0, 10.0, 10.0, 120.0, 120.0, 10.0]
    assert [abs(g["v_cmd"] - e) <= DAC_LSB for g, e in zip(truth, expected)] == [True] * steps
    diag.wait(PLANT, lambda lv, m, v: v["samples"] == str(steps), "the plant's last report")
    assert diag.value(PLANT, "bad_commands") == "3"
    assert diag.value(PLANT, "clamped_commands") == "1"
    assert_clean_exit(plant)


# --- stale inputs -----------------------------------------------------------------------------

def test_no_position_for_sensor_timeout_is_a_safe_state_reported_and_left_bumplessly(
        node_procs, ros_probe):
    safe = 10.0     # not 0 V, so that "the output is the safe voltage" cannot be a coincidence
    # 1 s: long enough that a probe slowed down by a loaded machine does not trip it
    ctrl = controller(node_procs, "sensor_timeout:=0.5", "safe_timeout:=1.0",
                      "safe_ramp_rate:=1e6", "setpoint_timeout:=60.0",
                      f"safe_voltage:={safe}", sim=False)
    diag = Diagnostics(ros_probe)
    loop = FakeLoop(ros_probe, sim=False)
    loop.connect()
    k = loop.start_realtime(0)
    for _ in range(5):
        loop.sample(k, x_d=6e-6)
        k += 1
    entries = int(diag.wait(CTRL, lambda lv, m, v: True, "a report")[2]["safe_state_entries"])
    before = len(loop.states)
    last = loop.states[-1]
    assert last["safe_state"] == 0.0
    # no position for 1 s: a ramp (here at 1e6 V/s) to the safe voltage, ERROR on /diagnostics
    nv = len(loop.voltages)
    ros_probe.spin_until(lambda: safe in loop.voltages[nv:], what="the safe voltage")
    level, message, values = diag.wait(CTRL, lambda lv, m, v: lv == 2, "ERROR")
    assert message == "safe state: no position samples, ramping to the safe voltage"
    assert values["safe_state"] == "True" and values["enabled"] == "False"
    assert int(values["safe_state_entries"]) == entries + 1
    # adaptation frozen: phi_hat is still what the last sample left
    ph = [last[n] for n in ("phi_hat_m", "phi_hat_b", "phi_hat_k", "phi_hat_dc")]
    assert values["phi_hat"] == "[" + ", ".join(f"{p:.6g}" for p in ph) + "]"
    # the ramp starts at the held output and the watchdog then repeats the safe voltage
    assert loop.voltages[nv] == pytest.approx(last["v_in"]) and loop.voltages[-1] == safe
    assert len(loop.states) == before                  # and the law did not run
    # samples return: the first is computed frozen at the safe voltage (no integration over
    # the gap), and the law continues bumplessly from the next one ...
    first = loop.sample(k + 1000, x_d=6e-6)
    assert first["v_in"] == pytest.approx(safe, abs=1e-9)
    assert first["safe_state"] == 0.0 and first["enabled"] == 1.0   # again from the next
    # ... and the law drives again: the in-process law, passed through the same safe state,
    # agrees to the last bit over the whole run
    for j in range(2, 6):
        loop.sample(k + 1000 + j, x_d=6e-6)
    assert abs(loop.states[-1]["v_in"] - safe) > 1e-3
    after_safe = replay_with_safe_states(loop.fresh_states(), safe)
    # (a safe state the test did not ask for may also have come before the law's reset)
    assert before - loop.first in after_safe and len(after_safe) <= entries + 1
    diag.wait(CTRL, lambda lv, m, v: lv == 0 and m == "running", "OK again")
    assert_clean_exit(ctrl)
    assert re.search(r"no position for [0-9.]+ s: safe state \d+, ramping", ctrl.stderr())
    assert re.search(r"back after [0-9.]+ s: leaving safe state \d+", ctrl.stderr())


def test_no_setpoint_for_setpoint_timeout_holds_the_last_position_and_warns(node_procs,
                                                                           ros_probe):
    ctrl = controller(node_procs, "sensor_timeout:=10.0", "setpoint_timeout:=0.05", sim=False)
    diag = Diagnostics(ros_probe)
    loop = FakeLoop(ros_probe, sim=False)
    loop.connect()
    x, v, a = 6e-6, 1e-3, 0.5           # a moving setpoint, so that extrapolation shows
    k = 0
    while not loop.states:              # until the law runs (a setpoint has arrived)
        nv = len(loop.voltages)
        loop.setpoint(k, (x,), (v,), (a,))
        loop.position(k, (5e-6,))
        ros_probe.spin_until(lambda: len(loop.voltages) > nv, what=f"an answer to {k}")
        k += 1
    last_sp = (k - 1) * PERIOD_NS       # the last setpoint sent; no more from here on
    loop.reset_law()                    # (it has arrived by now)
    diag.wait(CTRL, lambda lv, m, vals: lv == 0, "OK while setpoints are fresh")

    def ref(kk):
        loop.position(kk, (5e-6,))
        s = loop.wait_state(kk)
        return s["x_d"], s["x_d_dot"], s["x_d_ddot"]

    assert last_sp > 0
    # after the last point it is held as it is (joint_trajectory_controller's rule): one and
    # ten periods later, not stale yet
    assert ref(k) == (x, v, a)
    assert ref(k + 9) == (x, v, a)
    assert diag.wait(CTRL, lambda lv, m, vals: True, "a report")[2][
        "stale_setpoint_samples"] == "0"
    # 80 ms > setpoint_timeout later: the same hold, reported as WARN
    assert ref(k + 200) == (x, 0.0, 0.0)
    level, message, values = diag.wait(CTRL, lambda lv, m, vals: lv == 1, "WARN")
    assert message == "setpoint stale: holding the last position"
    assert values["stale_setpoint_samples"] == "1"
    assert all(math.isfinite(s["v_in"]) and -20.0 <= s["v_in"] <= 120.0 for s in loop.states)
    fresh = loop.fresh_states()
    assert len(fresh) == 3 and replay(fresh) == [s["v_in"] for s in fresh]
    # a new setpoint: fresh again
    loop.setpoint(k + 201, (7e-6,))
    ros_probe.spin_for(0.2)
    loop.position(k + 201, (5e-6,))
    assert loop.wait_state(k + 201)["x_d"] == 7e-6
    diag.wait(CTRL, lambda lv, m, vals: lv == 0, "OK again")
    assert_clean_exit(ctrl)
    assert "no setpoint for more than 0.05 s in the middle of a motion: holding x_d = 6e-06 m" \
        in ctrl.stderr()


def test_a_real_time_controller_starts_from_the_safe_voltage_set_before_its_first_sample(
        node_procs, ros_probe):
    # bumpless_start: the first output of the law is the safe voltage, also one set at run time
    # before the first sample; until a setpoint is there the safe voltage is published
    ctrl = controller(node_procs, "sensor_timeout:=10.0", "setpoint_timeout:=60.0", sim=False)
    loop = FakeLoop(ros_probe, sim=False)
    loop.connect()
    k = 0
    while not loop.voltages:              # no setpoint yet: the (old) safe voltage answers
        loop.position(k)
        ros_probe.spin_for(0.05)
        k += 1
    assert set(loop.voltages) == {0.0} and not loop.states
    assert ros_probe.set_parameters(CTRL, {"safe_voltage": 10.0})[0].successful
    loop.setpoint(k, (30e-6,))            # far from x = 5 um: the fresh law would step off 10 V
    ros_probe.spin_for(0.3)
    nv = len(loop.voltages)
    loop.position(k, (5e-6,))
    ros_probe.spin_until(lambda: len(loop.voltages) > nv, what="the first law output")
    assert abs(loop.voltages[nv] - 10.0) < 1e-9
    fresh = RobustAdaptiveController(GAINS).update(seconds(k * PERIOD_NS), 5e-6, 30e-6, 0.0, 0.0)
    assert abs(fresh - 10.0) > 1.0
    assert_clean_exit(ctrl)


def test_a_killed_controller_makes_the_plant_ramp_to_safe_and_a_restarted_one_takes_over(
        node_procs, ros_probe):
    """Real time, 2.5 kHz. The probe holds a setpoint of 30 um (about 60 V); the controller is
    killed (SIGKILL: no goodbye), the plant ramps to its safe voltage (0 V) at 1000 V/s after
    its command timeout (0.25 s here: a controller slowed down by a loaded machine must not
    trip it before the kill), WARN; a new controller process takes over."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    ctrl_args = ("sensor_timeout:=1.0", "setpoint_timeout:=60.0")
    plant = node_procs(PLANT_MOD, *ros_args("command_timeout:=0.25", "diagnostics_period:=0.1",
                                            "ground_truth_publish_rate:=2500.0"), name="plant")
    ctrl = controller(node_procs, *ctrl_args, sim=False)
    diag = Diagnostics(ros_probe)
    node = ros_probe.node
    x_d = 30e-6
    truth, states = [], []
    node.create_subscription(
        JointState, f"/{PLANT}/ground_truth",
        lambda m: truth.append(dict(zip(m.name, m.position), t_ns=stamp_ns(m.header.stamp))),
        10000)
    sub_state = node.create_subscription(
        JointState, f"/{CTRL}/state",
        lambda m: states.append(dict(zip(m.name, m.position), t_ns=stamp_ns(m.header.stamp))),
        10000)
    pub_sp = node.create_publisher(JointTrajectory, "/setpoint", 10)
    holding = [True]

    def publish_setpoint():
        if holding[0]:
            # stamp 0, "start now": a stamp from this clock can be later than the plant's
            # sample the controller answers next, which would then hold the measured position
            # (waiting for the start) instead of taking 30 um
            m = JointTrajectory(joint_names=["piezo"])
            m.points = [JointTrajectoryPoint(positions=[x_d], velocities=[0.0],
                                             accelerations=[0.0])]
            pub_sp.publish(m)
    node.create_timer(0.02, publish_setpoint)
    ros_probe.spin_until(lambda: truth and abs(truth[-1]["x"] - x_d) < 0.2e-6, timeout=60,
                         what="the stage at 30 um")
    # about 60 V (more while a loaded machine makes it oscillate; a starved controller may
    # have let the plant's command timeout ramp it down for a moment: wait for it to hold)
    ros_probe.spin_until(lambda: truth[-1]["v_cmd"] > 20.0, timeout=60, what="about 60 V held")
    # (a controller slowed down by a loaded machine may have tripped the timeout already)
    timeouts = int(diag.wait(PLANT, lambda lv, m, v: lv == 0, "the plant OK")[2][
        "command_timeouts"])

    # the controller dies
    holding[0] = False
    ctrl.proc.kill()
    kill_ns = time.time_ns()       # the plant's real-time stamps are this clock too
    assert ctrl.proc.wait() == -signal.SIGKILL
    ros_probe.spin_until(lambda: abs(truth[-1]["v_cmd"]) <= DAC_LSB, timeout=30,
                         what="the ramp down to 0 V")
    level, message, values = diag.wait(PLANT, lambda lv, m, v: lv == 1, "WARN")
    assert message == "command timeout: ramping to the safe voltage"
    assert int(values["command_timeouts"]) == timeouts + 1
    ros_probe.spin_for(0.3)
    # Only a command can make the applied voltage rise, or fall faster than the ramp (1000 V/s:
    # 0.4 V per 0.4 ms sample, plus one D/A step). The last such change must come before the
    # controller died (200 ms of slack for a command in flight to a plant slowed down by a
    # loaded machine: the ramp starts 250 ms after the last command); after it the plant holds
    # and ramps only, down to 0 V, where it stays. (Not "from the kill on": a controller slowed
    # down by a loaded machine may have sent its last command well before it was killed.) Samples
    # lie whole periods apart: a tick the timer missed is integrated, not skipped.
    seg = [g for g in truth if g["t_ns"] >= kill_ns - 1_000_000_000]
    changes = [0]
    for i in range(1, len(seg)):
        a, b = seg[i - 1], seg[i]
        periods = round((b["t_ns"] - a["t_ns"]) / PERIOD_NS)
        assert periods >= 1
        if (b["v_cmd"] > a["v_cmd"] + DAC_LSB + 1e-9
                or a["v_cmd"] - b["v_cmd"] > periods * 0.4 + DAC_LSB + 1e-9):
            changes.append(i)
    ramp = seg[changes[-1]:]
    assert ramp[0]["t_ns"] < kill_ns + 200_000_000, (ramp[0]["t_ns"] - kill_ns) * 1e-6
    assert ramp[0]["v_cmd"] > 5.0, [round(g["v_cmd"], 2) for g in seg[::10]]   # a ramp, no jump
    end = next(i for i, g in enumerate(ramp) if abs(g["v_cmd"]) <= DAC_LSB)
    assert all(abs(g["v_cmd"]) <= DAC_LSB for g in ramp[end:])
    assert plant.alive()
    at_rest = truth[-1]

    # a new controller process takes over
    voltages = []
    node.create_subscription(Float64, "/voltage", lambda m: voltages.append(m.data), 10000)
    ctrl2 = controller(node_procs, *ctrl_args, sim=False)
    ros_probe.spin_until(lambda: sub_state.get_publisher_count() >= 1
                         and pub_sp.get_subscription_count() >= 1, what="the new controller")
    # Its ~/state writer must have matched our reader before its first state, which is lost
    # otherwise (volatile). It answers the plant with the safe voltage until it has a setpoint:
    # once those answers reach us, it has seen our endpoints (all announced long ago).
    ros_probe.spin_until(lambda: len(voltages) >= 20, timeout=60, what="its safe-voltage answers")
    assert set(voltages) == {0.0}
    ros_probe.spin_for(0.5)     # its reader of setpoint has matched us too
    n_take, n_states = len(truth), len(states)     # (the old controller's are all in)
    holding[0] = True
    ros_probe.spin_until(lambda: len(states) > n_states, what="the new controller's first sample")
    s0 = states[n_states]
    # its first output is the voltage the plant holds (bumpless_start: the safe voltage, 0 V,
    # which the plant ramped to), not the 60 V the old controller held, nor the fresh law's
    # 3.6 V (e_p ~ -27 um: -k_p e_p = 0.14 V, -k_s sigma = 1.5 V, -d sat(sigma/Delta) = 1.94 V)
    assert abs(s0["v_in"] - 0.0) < 1e-9 and s0["enabled"] == 1.0
    assert s0["x_dot_hat"] == 0.0 and abs(s0["x"] - at_rest["x_measured"]) < 1e-6
    # ... exactly the law that leaves a safe state at 0 V at that sample, from the measured state
    law = RobustAdaptiveController(GAINS)
    law.set_enabled(False, 0.0)
    law.set_enabled(True)
    assert s0["v_in"] == law.update(seconds(s0["t_ns"]), s0["x"], s0["x_d"], s0["x_d_dot"],
                                    s0["x_d_ddot"])
    fresh = RobustAdaptiveController(GAINS)
    assert fresh.update(seconds(s0["t_ns"]), s0["x"], s0["x_d"], 0.0, 0.0) > 3.0
    ros_probe.spin_until(lambda: abs(truth[-1]["x"] - x_d) < 0.2e-6, timeout=60,
                         what="the stage back at 30 um")
    # commands are back and the stage is at the setpoint again. (How far it overshoots on the
    # way -- the law's answer to a 27 um step: 0.6 um in process, 1.2 um measured here on a
    # quiet machine -- depends on how many ticks a loaded machine makes the timer miss, so it
    # is printed, not asserted.)
    # (From 0 V the law ramps up as phi_hat_dc adapts, K_inv * alpha = 6500 V/s while
    # |e_p| >> epsilon: printed, as a loaded machine stretches the sample intervals.)
    first = states[n_states:n_states + 20]
    rate = max(abs(b["v_in"] - a["v_in"]) / seconds(b["t_ns"] - a["t_ns"])
               for a, b in zip(first, first[1:]))
    print(f"takeover: first output {s0['v_in']:.3f} V, then at most {rate:.0f} V/s, overshoot "
          f"{(max(g['x'] for g in truth[n_take:]) - x_d) * 1e6:.2f} um")
    diag.wait(PLANT, lambda lv, m, v: lv == 0 and m == "running", "the plant OK again")
    assert_clean_exit(ctrl2, plant)


# --- bad parameters at start ------------------------------------------------------------------

def _yaml(tmp, name, node, text):
    path = tmp / f"{name}.yaml"
    path.write_text(f"/**/{node}:\n  ros__parameters:\n" + "".join(
        f"    {line}\n" for line in text.splitlines()))
    return str(path)


# (id, module, node, args builder(tmp) -> list, expected stderr line (or builder(tmp) -> line))
START_CASES = [
    ("p-epsilon", CONTROLLER_MOD, CTRL, lambda t: ["-p", "epsilon:=-1.0"],
     "invalid parameter epsilon=-1.0: must be > 0"),
    ("p-nan", CONTROLLER_MOD, CTRL, lambda t: ["-p", "k_p:=.nan"],
     "invalid parameter k_p=nan: must be finite"),
    ("p-vmin", CONTROLLER_MOD, CTRL, lambda t: ["-p", "v_min:=130.0"],
     "invalid parameter v_min=130.0: must be < v_max = 120.0"),
    ("p-safe-voltage", CONTROLLER_MOD, CTRL,
     lambda t: ["-p", "v_max:=40.0", "-p", "safe_voltage:=50.0"],
     "invalid parameter safe_voltage=50.0: must be within [v_min, v_max] = [-20, 40]"),
    ("p-choice", CONTROLLER_MOD, CTRL, lambda t: ["-p", "velocity_estimator:=kalman"],
     "invalid parameter velocity_estimator='kalman': must be one of backward_difference, "
     "filtered_difference, alpha_beta"),
    ("p-type", CONTROLLER_MOD, CTRL, lambda t: ["-p", "sensor_timeout:=[0.1]"],
     "invalid parameter sensor_timeout=[0.1]: must be a number (float)"),
    ("p-unparsable", CONTROLLER_MOD, CTRL, lambda t: ["-p", "K_inv:=[1.0, abc]"],
     "invalid arguments: Couldn't parse parameter override rule: '-p K_inv:=[1.0, abc]'. "
     "Error: Sequence should be of same type. Value type 'string' do not belong at line_num 1"),
    ("yaml-length", CONTROLLER_MOD, CTRL,
     lambda t: ["--params-file", _yaml(t, "c1", CTRL, "K_inv: [1.0, 2.0, 3.0]")],
     "invalid parameter K_inv=[1.0, 2.0, 3.0]: must have 4 elements"),
    ("yaml-typo", CONTROLLER_MOD, CTRL,
     lambda t: ["--params-file", _yaml(t, "c2", CTRL, "k_pp: 1.0")],
     "invalid parameter k_pp=1.0: unknown parameter of this node"),
    ("yaml-eq20", CONTROLLER_MOD, CTRL,
     lambda t: ["--params-file", _yaml(t, "c3", CTRL, "d: 10.0")],
     "invalid parameter d=10.0: must be >= delta_v_hd + epsilon_robust = 31.0 (eq. 20)"),
    ("yaml-projection", CONTROLLER_MOD, CTRL,
     lambda t: ["--params-file", _yaml(t, "c4", CTRL, "phi_hat_min: [0.0, 0.0, 0.0, 1.0]")],
     "invalid parameter phi_hat_0[3]=0.0: must be within [phi_hat_min[3], phi_hat_max[3]] = "
     "[1.0, 1000.0]"),
    # rcl drops a value of another type than an earlier file's (here paper.yaml's 5000.0) and
    # keeps the earlier one; the node reads the files too and refuses to start
    ("yaml-string", CONTROLLER_MOD, CTRL,
     lambda t: ["--params-file", _yaml(t, "c5", CTRL, 'k_p: "fast"')],
     "invalid parameter k_p='fast': must be a number (float)"),
    ("yaml-type-dropped", CONTROLLER_MOD, CTRL,
     lambda t: ["--params-file", _yaml(t, "c7", CTRL, "k_p: 5000"),
                "--params-file", _yaml(t, "c8", CTRL, "k_p: 6000.5")],
     "invalid parameter k_p=6000.5: given with another type than in an earlier params file, "
     "whose 5000.0 rcl keeps instead; write it as a float in every file"),
    ("yaml-broken", CONTROLLER_MOD, CTRL,
     lambda t: ["--params-file", _yaml(t, "c6", CTRL, "k_p: [1.0, 2.0")],
     lambda t: f"invalid arguments: Couldn't parse params file: '--params-file {t}/c6.yaml'. "
               "Error: Error parsing a event near line 3"),
    ("yaml-missing", CONTROLLER_MOD, CTRL, lambda t: ["--params-file", f"{t}/nowhere.yaml"],
     lambda t: f"invalid arguments: Couldn't parse params file: '--params-file "
               f"{t}/nowhere.yaml'. Error: Error opening YAML file"),
    ("p-string", CONTROLLER_MOD, CTRL, lambda t: ["-p", "k_p:=abc"],
     "invalid parameter k_p='abc': must be a number (float)"),
    ("p-unknown", CONTROLLER_MOD, CTRL, lambda t: ["-p", "k_pp:=1.0"],
     "invalid parameter k_pp=1.0: unknown parameter of this node"),
    ("plant-p-safe-voltage", PLANT_MOD, PLANT, lambda t: ["-p", "safe_voltage:=500.0"],
     "invalid parameter safe_voltage=500.0: must be in [-20, 120]"),
    ("plant-p-range", PLANT_MOD, PLANT, lambda t: ["-p", "amp_v_min:=130.0"],
     "invalid parameter amp_v_min=130.0: must be < amp_v_max=120.0"),
    ("plant-p-int", PLANT_MOD, PLANT, lambda t: ["-p", "dac_bits:=0"],
     "invalid parameter dac_bits=0: must be in [1, 32]"),
    ("plant-yaml-timeout", PLANT_MOD, PLANT,
     lambda t: ["--params-file", _yaml(t, "p1", PLANT, "command_timeout: 0.0")],
     "invalid parameter command_timeout=0.0: must be in (0, 60]"),
    ("trajectory-p-cycles", TRAJECTORY_MOD, TRAJ, lambda t: ["-p", "cycles:=0"],
     "invalid parameter cycles=0: must be in [1, 1e+09]"),
    ("trajectory-yaml-waypoints", TRAJECTORY_MOD, TRAJ,
     lambda t: ["--params-file", _yaml(t, "t1", TRAJ, "waypoints: [5.0e-6]")],
     "invalid parameter waypoints=[5e-06]: must have at least 2 elements"),
    # valid one by one, but the quintic's 1/T^5 overflows: the core's arithmetic error
    ("trajectory-p-overflow", TRAJECTORY_MOD, TRAJ,
     lambda t: ["-p", "move_durations:=[0.051, 1.0e-300]"],
     "invalid parameters: they cannot be evaluated together (ZeroDivisionError: float division "
     "by zero)"),
    ("trajectory-yaml-lengths", TRAJECTORY_MOD, TRAJ,
     lambda t: ["--params-file", _yaml(t, "t2", TRAJ, "move_durations: [0.051]")],
     "invalid parameter move_durations=[0.051]: has 1 entries, must have "
     "len(waypoints) - 1 = 2"),
    # the three nodes in one process: -p is for all of them, node:name:=value for one
    ("composed-p-all", COMPOSED_MOD, COMPOSED, lambda t: ["-p", "steps:=3"],
     "robust_adaptive_controller: invalid parameter steps=3: unknown parameter of this node"),
    ("composed-p-one", COMPOSED_MOD, COMPOSED, lambda t: ["-p", "piezo_plant:safe_voltage:=500.0"],
     "piezo_plant: invalid parameter safe_voltage=500.0: must be in [-20, 120]"),
]


# a real interpreter's exit after a start error, once per executable and way of failing (a
# node's own refusal, rcl's): the other cases check the line, from forked nodes (cheaper)
REAL_START_CASES = ("p-epsilon", "p-unparsable", "plant-p-safe-voltage", "trajectory-p-cycles",
                    "composed-p-one")


def _start_errors(node_procs, tmp_path, cases):
    """Every case at once (each ends by itself within a second or two): exit code 2, nothing
    on stdout, and on stderr the one line naming the node, the parameter, the value and the
    rule (one test, so that the processes start once, on one worker)."""
    procs = {case: node_procs(module, "--ros-args", "--params-file", CONFIG, *args(tmp_path),
                              name=case) for case, module, _, args, _ in cases}
    got, want = {}, {}
    for case, module, node, _, expected in cases:
        p = procs[case]
        code = p.wait_exit(timeout=180)   # ~30 starts at once on a loaded machine
        lines = [x for x in p.stderr().splitlines() if x.strip()]
        if module == COMPOSED_MOD:   # the nodes built before the refused one said "ready"
            lines = [x for x in lines if not x.startswith("[INFO]")]
        got[case] = (code, lines, p.stdout())
        line = expected(tmp_path) if callable(expected) else expected
        want[case] = (2, [f"{node}: {line}"], "")
    assert {c: g for c, g in got.items() if g != want[c]} == {}, \
        {c: want[c] for c in got if got[c] != want[c]}


def test_every_invalid_start_parameter_ends_the_node_with_one_line(node_procs, tmp_path):
    _start_errors(node_procs, tmp_path, [c for c in START_CASES if c[0] not in REAL_START_CASES])


@pytest.mark.real_processes
def test_a_start_error_ends_a_real_interpreter_with_one_line(node_procs, tmp_path):
    cases = [c for c in START_CASES if c[0] in REAL_START_CASES]
    assert len(cases) == len(REAL_START_CASES)
    _start_errors(node_procs, tmp_path, cases)


def test_override_files_of_the_same_or_an_integer_type_are_taken(node_procs, ros_probe,
                                                                  tmp_path):
    # the file check above must not refuse what rcl takes: an integer over a float, a number
    # PyYAML reads as a string (2e-6 has no dot), a later file over an earlier one, -p last
    override = _yaml(tmp_path, "over", CTRL, "k_p: 6000\nepsilon: 2e-6\nk_v: 150.0\n"
                                           "K_inv: [1.0e5, 2e5, 3.0e5, 4.0e5]")
    later = _yaml(tmp_path, "later", CTRL, "k_v: 160.0")
    node_procs(CONTROLLER_MOD, "--ros-args", "--params-file", CONFIG, "--params-file",
               override, "--params-file", later, "-p", "k_p:=7000.0", name="controller")
    ros_probe.wait_for_node(CTRL)
    got = ros_probe.get_parameters(f"/{CTRL}", ["k_p", "epsilon", "k_v", "K_inv"])
    assert got["k_p"] == 7000.0 and got["epsilon"] == 2e-6 and got["k_v"] == 160.0
    assert list(got["K_inv"]) == [1e5, 2e5, 3e5, 4e5]


def test_extreme_but_valid_start_values_start_the_node(node_procs, ros_probe):
    # epsilon = 1e-200 is > 0, so valid; the (32)/(34) check divides by epsilon^2 (0 in
    # floating point): the node must warn and run, not end (it used to exit 0 silently)
    ctrl = controller(node_procs, "epsilon:=1e-200", sim=True)
    loop = FakeLoop(ros_probe, sim=True)
    loop.connect()
    s = loop.sample(0)
    assert math.isfinite(s["v_in"]) and -20.0 <= s["v_in"] <= 120.0
    assert_clean_exit(ctrl)
    assert "stability conditions (32)/(34) could not be evaluated" in ctrl.stderr()


CRASHING_NODE = """
import sys
from piezo_control.ros.process import main
def factory(**kwargs):
    raise RuntimeError("a bug in the node's constructor")
sys.exit(main(factory, "crashing_node"))
"""


def test_a_crash_while_starting_is_never_a_silent_exit_0(node_procs, tmp_path, monkeypatch):
    (tmp_path / "crashing_node.py").write_text(CRASHING_NODE)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = node_procs("crashing_node", "--ros-args", name="crashing")
    assert p.wait_exit() == 1
    err = p.stderr()
    assert "Traceback" in err and "RuntimeError: a bug in the node's constructor" in err


# --- bad parameters at run time: a fuzz of every parameter ------------------------------------

def _ros_types():
    from rcl_interfaces.msg import ParameterType as T
    return {"bool": T.PARAMETER_BOOL, "int": T.PARAMETER_INTEGER, "float": T.PARAMETER_DOUBLE,
            "str": T.PARAMETER_STRING, "float[]": T.PARAMETER_DOUBLE_ARRAY,
            "str[]": T.PARAMETER_STRING_ARRAY, "int[]": T.PARAMETER_INTEGER_ARRAY,
            "bool[]": T.PARAMETER_BOOL_ARRAY, "unset": T.PARAMETER_NOT_SET}


def _value_msg(kind, value):
    from rcl_interfaces.msg import ParameterValue
    t = _ros_types()[kind]
    v = ParameterValue(type=t)
    field = {"bool": "bool_value", "int": "integer_value", "float": "double_value",
             "str": "string_value", "float[]": "double_array_value",
             "str[]": "string_array_value", "int[]": "integer_array_value",
             "bool[]": "bool_array_value"}.get(kind)
    if field:
        setattr(v, field, value)
    return v


INT64 = (-2**63, 2**63 - 1)
TEXT = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
               max_size=12)


def _float_values(p, scale):
    specials = [0.0, -0.0, 1.0, -1.0, 5e-324, 1e-300, -1e-300, 1e300, -1e300, 1.7e308,
                math.inf, -math.inf, math.nan]
    for bound in (p.low, p.high):
        if bound is not None:
            specials += [float(bound), math.nextafter(bound, -math.inf),
                         math.nextafter(bound, math.inf)]
    near = st.floats(-3.0, 3.0).map(lambda f: f * scale)
    return st.one_of(st.sampled_from(specials), near, st.floats(), st.floats(-1e3, 1e3))


def param_values(p):
    """(kind, value) pairs for parameter ``p``: mostly its own type, around and across its
    rules; sometimes another type (or an attempt to undeclare it)."""
    kind = p.kind
    if kind == "bool":
        own = st.booleans()
    elif kind == "int":
        lo = int(p.low) if p.low is not None else -10
        hi = int(min(p.high, 2**40)) if p.high is not None else 10
        own = st.one_of(st.integers(lo - 2, lo + 3), st.integers(hi - 3, hi + 2),
                        st.integers(*INT64))
    elif kind == "float":
        own = _float_values(p, abs(p.default) or 1.0)
    elif kind == "str":
        own = st.one_of(st.sampled_from(p.choices or (p.default,)), TEXT)
    elif kind == "float[]" and not p.default:   # an empty default (coupling): any list
        own = st.lists(_float_values(p, 1.0), max_size=6)
    elif kind == "float[]":
        n = p.length or len(p.default)
        scale = max((abs(x) for x in p.default), default=1.0) or 1.0
        elems = st.one_of(_float_values(p, scale), st.sampled_from(p.default))
        # mostly the right length with values near the current ones, sometimes any length
        own = st.one_of(st.lists(st.sampled_from(p.default).flatmap(
                                 lambda d: st.floats(0.2, 5.0).map(lambda f: d * f)),
                                 min_size=n, max_size=n),
                        st.lists(elems, min_size=n, max_size=n),
                        st.lists(elems, max_size=6))
    else:  # str[]
        own = st.lists(TEXT, max_size=4)
    own = own.map(lambda v, k=kind: (k, v))
    other = st.one_of(
        st.booleans().map(lambda v: ("bool", v)),
        st.integers(*INT64).map(lambda v: ("int", v)),
        st.floats().map(lambda v: ("float", v)),
        TEXT.map(lambda v: ("str", v)),
        st.lists(st.floats(), max_size=4).map(lambda v: ("float[]", v)),
        st.lists(st.integers(*INT64), max_size=4).map(lambda v: ("int[]", v)),
        st.lists(st.booleans(), max_size=4).map(lambda v: ("bool[]", v)),
        st.just(("unset", None)),
    ).filter(lambda kv, k=kind: kv[0] != k)
    return st.one_of(own, own, own, own, other)


def _ros_range_refuses(p, value) -> bool:
    """Whether rclpy's own range check (the descriptor's closed range, see piezo_control.ros.parameters)
    refuses ``value`` before the node's callback sees it; rclpy takes a float within a
    relative 1e-6 of a bound as on it."""
    from piezo_control.ros.parameters import descriptor_for
    d = descriptor_for(p)
    if p.kind == "int" and d.integer_range:
        r = d.integer_range[0]
        return not r.from_value <= value <= r.to_value
    if p.kind == "float" and d.floating_point_range:
        r = d.floating_point_range[0]
        if math.isclose(value, r.from_value, rel_tol=1e-6) or \
                math.isclose(value, r.to_value, rel_tol=1e-6):
            return False
        return not r.from_value < value < r.to_value
    return False


def expected_outcome(schema, current, name, kind, value, check=None):
    """The oracle: ``(accepted, new values or None, reason or None)`` by the same rules the
    node must follow -- rclpy refuses read-only parameters, a type other than the declared one
    and a value outside the descriptor's range; then ``Schema.validate`` of the full candidate
    set and the node's own rules (``check(old, new)``) decide, and their message is the reason
    (an arithmetic error of the core object is a refusal too: see piezo_control.ros.parameters)."""
    p = schema.by_name[name]
    if p.read_only or kind != p.kind or _ros_range_refuses(p, value):
        return False, None, None
    candidate = dict(current)
    candidate[name] = value
    try:
        values = schema.validate(candidate)
        if check is not None:
            check(current, values)
    except ParamError as exc:
        return False, None, str(exc)
    except ArithmeticError as exc:
        return False, None, str(ParamError(
            name, value, f"cannot be evaluated: {type(exc).__name__}: {exc}"))
    return True, values, None


class ParamClient:
    """Persistent SetParameters / GetParameters clients of one node."""

    def __init__(self, probe, node_name):
        from rcl_interfaces.srv import GetParameters, SetParameters
        self.probe = probe
        self.set_srv, self.get_srv = SetParameters, GetParameters
        self.set_client = probe.node.create_client(SetParameters, f"/{node_name}/set_parameters")
        self.get_client = probe.node.create_client(GetParameters, f"/{node_name}/get_parameters")
        probe.spin_until(lambda: self.set_client.service_is_ready()
                         and self.get_client.service_is_ready(), what=f"{node_name} services")

    def _call(self, client, req):
        # parameter requests are idempotent: sent again when an answer is lost (a response
        # writer that matched after the client was ready; see conftest.Probe.call)
        for attempt in range(4):
            future = client.call_async(req)
            try:
                self.probe.spin_until(future.done, 5.0, "a parameter service answer")
                return future.result()
            except AssertionError:
                client.remove_pending_request(future)
                if attempt == 3:
                    raise

    def set(self, items):
        from rcl_interfaces.msg import Parameter as PMsg
        req = self.set_srv.Request(parameters=[PMsg(name=n, value=_value_msg(k, v))
                                               for n, k, v in items])
        return list(self._call(self.set_client, req).results)

    def get(self, names):
        from rclpy.parameter import parameter_value_to_python
        res = self._call(self.get_client, self.get_srv.Request(names=list(names)))
        return {n: parameter_value_to_python(v) for n, v in zip(names, res.values)}


def _same(node_value, oracle_value):
    if isinstance(oracle_value, tuple):
        return list(node_value) == list(oracle_value)
    return node_value == oracle_value and type(node_value) is type(oracle_value)


def fuzz_parameters(probe, node_name, schema, start_values, check=None, on_accept=None,
                    examples=60):
    """Hypothesis-generated SetParameters requests against the running node; each answer
    must be the oracle's. Every parameter of the schema gets its own run (so each is fuzzed):
    requests of that parameter and up to 3 others, ``examples`` requests in all. At the end
    the node's parameters must be the oracle's (refused values left the old ones in place).
    ``on_accept(old, new)`` follows an accepted change (a model of the node's state).
    Returns the oracle's final values and the number of changes accepted / refused."""
    client = ParamClient(probe, node_name)
    names = [p.name for p in schema]
    strategies = {p.name: param_values(p) for p in schema}
    state = {"current": dict(start_values), "accepted": 0, "refused": 0}
    per_param = max(2, math.ceil(examples / len(names)))

    def request(items):
        results = client.set(items)
        assert len(results) == len(items)
        for (name, kind, value), res in zip(items, results):
            ok, values, reason = expected_outcome(schema, state["current"], name, kind,
                                                  value, check)
            if res.successful:          # keep the oracle in step with the node, whatever
                state["accepted"] += 1
                old = state["current"]
                state["current"] = values if ok else dict(old, **{name: value})
                if ok and on_accept is not None:
                    on_accept(old, values)
            else:
                state["refused"] += 1
            assert res.successful == ok, (name, kind, value, res.reason, reason)
            assert res.successful or res.reason
            if reason is not None:      # refused by the schema: the node gives the same reason
                assert res.reason == reason, (name, kind, value)

    def run_for(first):
        # generate only: the node is one long-running process whose parameters each request
        # changes, so replaying or shrinking an example would not meet it in the same state
        @settings(max_examples=per_param, deadline=None, database=None,
                  phases=[Phase.generate], suppress_health_check=list(HealthCheck))
        @given(data=st.data())
        def one_request(data):
            others = data.draw(st.lists(st.sampled_from(names), max_size=3, unique=True),
                               label="others")
            request([(n,) + data.draw(strategies[n], label=n)
                     for n in [first] + [o for o in others if o != first]])
        one_request()

    for first in names:
        run_for(first)
    got = client.get(names)
    for n in names:
        assert _same(got[n], state["current"][n]), (n, got[n], state["current"][n])
    return state


def _assert_survived(proc, diag, name):
    st_ = diag.wait(name, lambda lv, m, v: True, "a report after the fuzz")
    assert st_[2]["callback_errors"] == "0", st_
    err = proc.stderr()
    assert "could not apply" not in err and "Traceback" not in err, err[-3000:]


def test_gains_the_law_cannot_take_at_its_last_sample_are_refused(node_procs, ros_probe):
    # alpha = 1.7e308 is > 0, but the bumpless transfer at the last sample overflows with it:
    # accepted, the parameter would say what the law does not run
    ctrl = controller(node_procs)
    loop = FakeLoop(ros_probe, sim=True)
    loop.connect()
    states = [loop.sample(k) for k in range(3)]
    res = ros_probe.set_parameters(f"/{CTRL}", {"alpha": 1.7e308, "k_p": 6000.0})
    assert [r.successful for r in res] == [False, True]
    assert res[0].reason == ("alpha=1.7e+308: the law cannot take it at its last sample "
                             "(set_gains: the new gains overflow at the last state)")
    assert ros_probe.get_parameters(f"/{CTRL}", ["alpha"]) == {"alpha": 0.01}
    model = RobustAdaptiveController(GAINS)
    for st_ in states:
        model.update(seconds(st_["t_ns"]), st_["x"], st_["x_d"], st_["x_d_dot"],
                     st_["x_d_ddot"])
    model.set_gains(dataclasses_replace(GAINS, k_p=6000.0), bumpless=True)
    assert loop.sample(3)["v_in"] == model.update(seconds(3 * PERIOD_NS), 5e-6, 6e-6, 0.0, 0.0)
    assert_clean_exit(ctrl)
    assert "could not apply" not in ctrl.stderr()


def test_values_the_trajectory_cannot_evaluate_are_refused_at_run_time(node_procs, ros_probe):
    traj = node_procs(TRAJECTORY_MOD, *ros_args("fs:=100.0"), name="trajectory")
    ros_probe.wait_for_node(TRAJ)
    res = ros_probe.set_parameters(f"/{TRAJ}", {"move_durations": [0.051, 5e-324]})
    assert not res[0].successful
    assert res[0].reason == ("move_durations=[0.051, 5e-324]: cannot be evaluated: "
                             "ZeroDivisionError: float division by zero")
    assert list(ros_probe.get_parameters(f"/{TRAJ}", ["move_durations"])["move_durations"]) \
        == [0.051, 0.051]
    assert_clean_exit(traj)


def test_fuzzed_run_time_parameters_of_the_controller(node_procs, ros_probe):
    from piezo_control.core.cycle import check_gains_transfer
    from piezo_control.nodes.controller import _check_safe_voltage
    ctrl = controller(node_procs)
    diag = Diagnostics(ros_probe)
    loop = FakeLoop(ros_probe, sim=True)
    loop.connect()
    states = [loop.sample(k) for k in range(3)]   # a last state for set_gains' transfer
    # a model of the node's law, fed the same samples and every accepted change: it predicts
    # the refusals of gains the bumpless transfer cannot take, and the next output exactly
    model = RobustAdaptiveController(GAINS)
    assert replay(states) == [model.update(seconds(s["t_ns"]), s["x"], s["x_d"], s["x_d_dot"],
                                           s["x_d_ddot"]) for s in states]

    def check(old, new):
        _check_safe_voltage(new)
        check_gains_transfer(model, old, new)

    def on_accept(old, new):
        if gains_from(new) != model.gains:
            model.set_gains(gains_from(new), bumpless=True)
    start = dict(CTRL_VALUES, diagnostics_period=0.05)
    state = fuzz_parameters(ros_probe, CTRL, CONTROLLER, start, check, on_accept)
    assert state["accepted"] > 0 and state["refused"] > 0
    # the fuzz may have left travel limits that exclude the sample below (x 5 um, x_d 6 um):
    # its setpoint would be refused whole, and the sample never answered; back to the defaults
    # (one at a time, in the order the rule position_min < position_max lets through)
    limits = {n: CONTROLLER.defaults()[n] for n in ("position_min", "position_max")}
    for order in (("position_min", "position_max"), ("position_max", "position_min")):
        if all(ros_probe.set_parameters(f"/{CTRL}", {n: limits[n]})[0].successful
               for n in order):
            break
    assert ros_probe.get_parameters(f"/{CTRL}", list(limits)) == limits
    s = loop.sample(3)          # still computing, with what was accepted, within its limits
    try:
        expected = model.update(seconds(3 * PERIOD_NS), 5e-6, 6e-6, 0.0, 0.0)
    except (ValueError, ArithmeticError):
        expected = model.last_output          # the node holds the last output then
    assert s["v_in"] == expected
    cur = state["current"]
    assert math.isfinite(s["v_in"]) and cur["v_min"] <= s["v_in"] <= cur["v_max"]
    _assert_survived(ctrl, diag, CTRL)
    assert_clean_exit(ctrl)
    print(f"controller fuzz: {state['accepted']} accepted, {state['refused']} refused")


def test_fuzzed_run_time_parameters_of_the_plant(node_procs, ros_probe):
    from std_srvs.srv import Trigger
    plant = plant_realtime(node_procs)      # real time at 250 Hz: its timer keeps running
    diag = Diagnostics(ros_probe)
    start = dict(load_schema_values(PLANT_SCHEMA, CONFIG), fs=250.0, diagnostics_period=0.05,
                 ground_truth_publish_rate=250.0)
    state = fuzz_parameters(ros_probe, PLANT, PLANT_SCHEMA, start)
    assert state["accepted"] > 0 and state["refused"] > 0
    _assert_survived(plant, diag, PLANT)
    # the accepted stage takes effect at ~/reset: the node builds it and keeps running
    assert ros_probe.call(Trigger, f"/{PLANT}/reset", Trigger.Request()).success
    ros_probe.spin_for(0.3)
    assert plant.alive()
    assert ros_probe.get_parameters(f"/{PLANT}", ["fs"]) == {"fs": 250.0}   # still answering
    err = plant.stderr()
    assert "could not apply" not in err and "Traceback" not in err
    assert_clean_exit(plant)
    print(f"plant fuzz: {state['accepted']} accepted, {state['refused']} refused")


def test_a_service_whose_callback_fails_still_answers(ros_probe):
    # found by the trajectory fuzz: a restart whose stamp did not fit builtin_interfaces/Time
    # raised, and the caller waited for an answer that never came
    from std_srvs.srv import Trigger

    from piezo_control.ros.diagnostics import guarded_service
    node = ros_probe.node

    def restart(request, response):
        raise SystemError("stamp out of range")
    node.create_service(Trigger, "/probe_restart", guarded_service(node, restart))
    res = ros_probe.call(Trigger, "/probe_restart", Trigger.Request())
    assert (res.success, res.message) == (False, "restart failed (1 so far): SystemError: "
                                                 "stamp out of range")
    assert node.callback_errors == 1


def test_fuzzed_run_time_parameters_of_the_trajectory(node_procs, ros_probe):
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory
    traj = node_procs(TRAJECTORY_MOD, *ros_args("fs:=100.0", "diagnostics_period:=0.05"),
                      name="trajectory")
    diag = Diagnostics(ros_probe)
    start = dict(load_schema_values(TRAJECTORY, CONFIG), fs=100.0, diagnostics_period=0.05)
    state = fuzz_parameters(ros_probe, TRAJ, TRAJECTORY, start)
    assert state["accepted"] > 0 and state["refused"] > 0
    # the accepted trajectory takes effect at ~/restart; its points are finite
    got = []
    ros_probe.node.create_subscription(JointTrajectory, "/setpoint", got.append, 100)
    # (real time sends the knots once per restart: again until this late reader has them)
    deadline = time.monotonic() + 60.0
    while not got and time.monotonic() < deadline:
        assert ros_probe.call(Trigger, f"/{TRAJ}/restart", Trigger.Request()).success
        ros_probe.spin_for(0.5)
    assert got and len(got[-1].points) >= 2, "no knots after the restart"
    assert all(math.isfinite(v) for m in got for p in m.points
               for v in (*p.positions, *p.velocities, *p.accelerations))
    _assert_survived(traj, diag, TRAJ)
    assert_clean_exit(traj)
    print(f"trajectory fuzz: {state['accepted']} accepted, {state['refused']} refused")


# --- bounded adaptation (in process) ----------------------------------------------------------

# 5 um -> 80 um -> 20 um. 80 um is beyond the amplifier: 120 V holds the stage at 54 um, so the
# loop sits saturated at v_max for the 2 s dwell there, then must come back to 20 um. The
# sensor range is widened to 100 um so that it is the amplifier, not the sensor, that limits.
SAT_TRAJ = Trajectory.from_waypoints([5e-6, 80e-6, 20e-6], [0.05, 0.05], [0.1, 2.0, 0.5])
SAT_STAGE = StageParams(sensor_max=100e-6)
SAT_BACK = 0.1 + 0.05 + 2.0 + 0.05      # the end of the move back to 20 um (s)
# projection bounds of a plausible stage: |m*| <= 1 V s^2/m, |b| <= 1e4 V s/m,
# |k| <= 1e7 V/m, |v_dc| <= 140 V (the amplifier's span: a larger offset estimate is useless)
BOUNDS = dict(phi_hat_min=(-1.0, -1e4, -1e7, -140.0), phi_hat_max=(1.0, 1e4, 1e7, 140.0))
PHI = ("phi_hat_m", "phi_hat_b", "phi_hat_k", "phi_hat_dc")
OVERSHOOT_BOUND = 0.1e-6   # m: past 20 um after the move back (measured: 0.02 um)


def _saturated_run(**gains):
    g = Gains(**gains)
    r = run(Config(SAT_STAGE, g, SAT_TRAJ), record_terms=True)
    during = (r.t > 0.3) & (r.t < 2.1)       # the dwell at the unreachable 80 um
    back = r.t >= SAT_BACK
    return g, r, during, back


def test_seconds_of_saturation_then_recovery_without_overshoot():
    g, r, during, back = _saturated_run(anti_windup=True, **BOUNDS)
    assert np.all(r.terms["saturated"][during] == 1)      # 1.8 s pinned at v_max ...
    assert np.all(r.v_in[during] == 120.0)
    assert r.x_true.max() < 60e-6                          # ... the stage cannot get to 80 um
    phi = np.array([r.terms[n] for n in PHI])
    lo, hi = np.array(BOUNDS["phi_hat_min"])[:, None], np.array(BOUNDS["phi_hat_max"])[:, None]
    assert np.all((phi >= lo) & (phi <= hi))               # phi_hat inside the box, always
    assert np.all(np.isfinite(r.v_in)) and np.all((r.v_in >= -20.0) & (r.v_in <= 120.0))
    # back at 20 um: no undershoot beyond the bound (the move comes down), and tracking within
    # 0.1 um from 50 ms after the end of the move on
    assert 20e-6 - r.x_true[back].min() < OVERSHOOT_BOUND
    settled = r.t >= SAT_BACK + 0.05
    assert np.max(np.abs(r.x_true[settled] - 20e-6)) < 0.1e-6


def test_projection_alone_stops_the_windup_at_its_bound():
    # anti-windup off: phi_hat_dc winds up during saturation until the projection stops it
    g, r, during, back = _saturated_run(anti_windup=False, **BOUNDS)
    assert np.max(r.terms["phi_hat_dc"][during]) == 140.0
    assert 20e-6 - r.x_true[back].min() < OVERSHOOT_BOUND
    assert np.max(np.abs(r.x_true[r.t >= SAT_BACK + 0.05] - 20e-6)) < 0.1e-6


def test_without_anti_windup_and_projection_the_estimate_winds_up_and_recovery_fails():
    # the contrast that shows the two tests above measure something: no anti-windup, bounds
    # practically infinite -> phi_hat_dc winds up to ~1.3e4 V during the 2 s, and 0.5 s after
    # the setpoint came back the loop is still pinned at v_max, the stage 34 um too high
    g, r, during, back = _saturated_run(anti_windup=False, phi_hat_min=(-1e12,) * 4,
                                        phi_hat_max=(1e12,) * 4)
    assert np.max(r.terms["phi_hat_dc"]) > 1e4
    assert np.all(r.v_in[back] == 120.0)
    assert r.x_true[back].min() - 20e-6 > 10e-6


# --- load: three axes in lockstep with a recorder each ----------------------------------------

AXES = ("x", "y", "z")
LOOP_TOPICS = ("position", "setpoint", "voltage", f"{CTRL}/state", f"{PLANT}/ground_truth")


def rss_kib(pid) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


def lockstep_load(node_procs, ros_probe, tmp_path, steps, warm):
    """3 axes x (recorder, controller, trajectory, plant) in lockstep, ``steps`` samples each,
    started as ``python -m piezo_sim.graph --record`` starts them: the recorders first, and
    nothing waits for them (the lockstep writers are transient-local, so a recorder matched a
    little late still gets every message). RSS of every node is read at ``warm`` samples (all
    axes) and when all are done; then every node must answer a GetParameters request, and the
    bags must hold every message."""
    from std_msgs.msg import Bool, UInt64MultiArray
    from piezo_control.ros.qos import latched_qos
    diag = Diagnostics(ros_probe)
    procs = {}
    ready, done, recorded = {}, {}, {}
    for ns in AXES:
        remaps = [("__ns", f"/{ns}"), ("/clock", f"/{ns}/clock")]
        procs[f"{ns}/recorder"] = node_procs(
            RECORDER_MOD, *ros_args(f"output:={tmp_path / ('bag_' + ns)}", sim=True, config=None,
                                    remaps=remaps), name=f"recorder_{ns}")
        procs[f"{ns}/{CTRL}"] = node_procs(CONTROLLER_MOD, *ros_args(
            *lockstep_args(CTRL), sim=True, remaps=remaps), name=f"controller_{ns}")
        procs[f"{ns}/{TRAJ}"] = node_procs(TRAJECTORY_MOD, *ros_args(
            *lockstep_args(TRAJ), sim=True, remaps=remaps), name=f"trajectory_{ns}")
        procs[f"{ns}/{PLANT}"] = node_procs(PLANT_MOD, *ros_args(
            *lockstep_args(PLANT, steps), sim=True, remaps=remaps), name=f"plant_{ns}")
        ros_probe.node.create_subscription(Bool, f"/{ns}/recorder/ready",
                                           lambda m, ns=ns: ready.__setitem__(ns, m.data),
                                           latched_qos())
        ros_probe.node.create_subscription(Bool, f"/{ns}/{PLANT}/done",
                                           lambda m, ns=ns: done.__setitem__(ns, m.data),
                                           latched_qos())
        ros_probe.node.create_subscription(
            UInt64MultiArray, f"/{ns}/recorder/recorded",
            lambda m, ns=ns: recorded.__setitem__(ns, messages.recorded_counts(m)), latched_qos())
    t0 = time.monotonic()
    ros_probe.spin_until(lambda: all(ready.get(ns) for ns in AXES), timeout=120,
                         what="every recorder ready")

    def samples(ns):
        return int(diag.value(f"{ns}/{PLANT}", "samples", "0"))
    ros_probe.spin_until(lambda: all(samples(ns) >= warm for ns in AXES), timeout=300,
                         what=f"{warm} samples on every axis")
    rss0 = {name: rss_kib(p.proc.pid) for name, p in procs.items()}
    ros_probe.spin_until(lambda: all(done.get(ns) for ns in AXES),
                         timeout=120 + steps * len(AXES) / 50.0, what="every axis done")
    wall = time.monotonic() - t0
    rss1 = {name: rss_kib(p.proc.pid) for name, p in procs.items()}
    answers = {}
    for name in procs:        # every node still answers (ros2 param get)
        answers[name] = ros_probe.get_parameters(f"/{name}", ["use_sim_time"])["use_sim_time"]
    # the published counts, from each node's last report
    for ns in AXES:
        diag.wait(f"{ns}/{PLANT}", lambda lv, m, v: v["samples"] == str(steps),
                  f"{ns} plant's last report")
        diag.wait(f"{ns}/{CTRL}", lambda lv, m, v: v["samples"] == str(steps),
                  f"{ns} controller")
        # all the points of the run: a report from before the last batch would count short
        diag.wait(f"{ns}/{TRAJ}",
                  lambda lv, m, v: int(v["published"]) >= lockstep_setpoints(steps)[1],
                  f"{ns} trajectory")
    published = {ns: {k: diag.latest[f"{ns}/{n}"][2] for k, n in (
        ("plant", PLANT), ("controller", CTRL), ("trajectory", TRAJ))} for ns in AXES}
    # Stop the writers only once each recorder holds everything, as piezo_sim.graph --record
    # does: a recorder behind under this load (or awaiting a reliable repair) would otherwise
    # lose the tail for good (seen: the last 312 of 5000 samples of three topics).
    for ns in AXES:
        pub = published[ns]
        want = {"position": steps + int(pub["plant"]["sample0_resends"]),
                f"{PLANT}/ground_truth": steps, f"{CTRL}/state": steps, "voltage": steps,
                "setpoint": int(pub["trajectory"]["messages"])}
        try:
            ros_probe.spin_until(lambda ns=ns, want=want: all(
                recorded.get(ns, {}).get(t, 0) >= n for t, n in want.items()),
                60.0, f"{ns} recorder holding every message {want}")
        except AssertionError as exc:   # what it held: behind (load) or lost for good
            raise AssertionError(f"{exc}; it holds {recorded.get(ns)}") from None
    codes = {}
    for group in ([n for n in procs if not n.endswith("recorder")],
                  [n for n in procs if n.endswith("recorder")]):
        for n in group:
            procs[n].send(signal.SIGINT)
        for n in group:
            codes[n] = procs[n].wait_stopped(timeout=60)[0]
    return dict(procs=procs, rss0=rss0, rss1=rss1, answers=answers, codes=codes,
                published=published, wall=wall)


def check_load(result, tmp_path, steps, bound_kib):
    from rosbags.rosbag2 import Reader
    procs = result["procs"]
    assert result["codes"] == {n: 0 for n in procs}, {n: procs[n].stderr()[-2000:]
                                                      for n, c in result["codes"].items() if c}
    assert result["answers"] == {n: True for n in procs}
    growth = {n: result["rss1"][n] - result["rss0"][n] for n in procs}
    print(f"load: {steps} samples x {len(AXES)} axes in {result['wall']:.1f} s wall; "
          f"RSS growth (KiB) {growth}; RSS at the end (KiB) {result['rss1']}")
    assert max(growth.values()) < bound_kib, growth
    for ns in AXES:
        pub = result["published"][ns]
        resends = int(pub["plant"]["sample0_resends"])
        assert pub["plant"]["samples"] == str(steps)
        with Reader(tmp_path / f"bag_{ns}") as r:
            counts = {t: info.msgcount for t, info in r.topics.items()}
        got = {t: counts.get(f"/{ns}/{t}") for t in LOOP_TOPICS}
        print(f"axis {ns}: recorded {got}, published {pub['plant']['samples']} samples, "
              f"{pub['trajectory']['published']} setpoints, {pub['controller']['samples']} "
              f"states, resends {resends}")
        # every message published was recorded: the plant's samples (and copies of sample 0),
        # the trajectory's setpoints, one state per computed sample, >= one voltage per sample
        assert got["position"] == steps + resends
        assert got[f"{PLANT}/ground_truth"] == steps
        # the trajectory sends its points ahead, several to a message: the last have no sample
        messages, points = lockstep_setpoints(steps)
        assert got["setpoint"] == int(pub["trajectory"]["messages"]) >= messages
        assert int(pub["trajectory"]["published"]) >= points
        assert got[f"{CTRL}/state"] == int(pub["controller"]["samples"]) == steps
        assert got["voltage"] >= steps
        if resends == 0:
            assert got["voltage"] == steps and got["setpoint"] == messages
        rec = procs[f"{ns}/recorder"].stderr()
        assert "none lost" in rec and "LOST" not in rec, rec[-2000:]


def test_three_axes_and_recorders_in_lockstep_lose_nothing_and_stay_flat(node_procs, ros_probe,
                                                                        tmp_path):
    # 0.6 simulated seconds per axis (1500 samples). RSS is read at sample 500 and at the end.
    # The bound allows for what the lockstep writers keep by design: a transient-local history
    # of LOCKSTEP_HISTORY = 10000 samples per topic fills during this run (measured ~1 KiB per
    # sample and node, ~1 MiB over these 1000 samples); a leak of more than ~3 KiB per sample
    # fails. PIEZO_LONG_TESTS=1 runs the 60 s version, whose histories are full before the
    # first reading, with a much tighter bound.
    steps, warm = 1500, 500
    result = lockstep_load(node_procs, ros_probe, tmp_path, steps, warm=warm)
    check_load(result, tmp_path, steps, bound_kib=3 * (steps - warm))


@pytest.mark.skipif(os.environ.get("PIEZO_LONG_TESTS") != "1",
                    reason="60 simulated s x 3 axes takes minutes: PIEZO_LONG_TESTS=1")
def test_sixty_simulated_seconds_of_three_axes_and_recorders(node_procs, ros_probe, tmp_path):
    # 60 s at 2.5 kHz = 150001 samples per axis; RSS read at sample 15000 (every history full)
    steps = 150_001
    result = lockstep_load(node_procs, ros_probe, tmp_path, steps, warm=15_000)
    check_load(result, tmp_path, steps, bound_kib=4 * 1024)

"""The bag analysis: same metrics as the in-process runner, the paper's figures, clear errors.

Bags here are written directly with rosbags (the topics and stamps the graph publishes), so these
tests need no ROS graph; test_recorder.py analyses a bag recorded from the real graph.
"""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from piezo_control.analysis import analyze  # noqa: E402
from piezo_control.analysis import bag as analysis_bag  # noqa: E402
from piezo_control.core.law import RobustAdaptiveController  # noqa: E402
from piezo_control.core.metrics import tracking_metrics  # noqa: E402
from piezo_control.core.timebase import ns_to_stamp  # noqa: E402
from piezo_sim.core.loop import Config, run  # noqa: E402

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
PERIOD_NS = 400_000  # 2.5 kHz


def _header(t_ns):
    sec, nsec = ns_to_stamp(t_ns)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                    frame_id="")


def _joint_state(t_ns, names, values):
    return T["sensor_msgs/msg/JointState"](
        header=_header(t_ns), name=list(names), position=np.array(values, dtype=float),
        velocity=np.array([], dtype=float), effort=np.array([], dtype=float))


def _setpoint(t_ns, x, v, a, from_start_ns=0):
    d = T["builtin_interfaces/msg/Duration"]
    sec, nsec = ns_to_stamp(from_start_ns)
    point = T["trajectory_msgs/msg/JointTrajectoryPoint"](
        positions=np.array([x]), velocities=np.array([v]), accelerations=np.array([a]),
        effort=np.array([], dtype=float), time_from_start=d(sec=sec, nanosec=nsec))
    return T["trajectory_msgs/msg/JointTrajectory"](header=_header(t_ns - from_start_ns),
                                                     joint_names=["x"], points=[point])


def _trajectory(t_ns, points):
    """A one-joint JointTrajectory stamped ``t_ns``: ``points`` of (time from start, x[, v, a])."""
    d = T["builtin_interfaces/msg/Duration"]
    pts = []
    for p in points:
        sec, nsec = ns_to_stamp(p[0])
        pts.append(T["trajectory_msgs/msg/JointTrajectoryPoint"](
            positions=np.array([p[1]]), velocities=np.array(p[2:3], dtype=float),
            accelerations=np.array(p[3:4], dtype=float), effort=np.array([], dtype=float),
            time_from_start=d(sec=sec, nanosec=nsec)))
    return T["trajectory_msgs/msg/JointTrajectory"](header=_header(t_ns), joint_names=["x"],
                                                     points=pts)


def write_bag(path, samples, *, ns="", position=True, setpoint=True, voltage=True, state=True,
              ground_truth=True, state_names=RobustAdaptiveController.TERM_NAMES,
              truth_every=1, state_every=1, truth_lost=()):
    """A bag with the graph's topics. ``samples``: dicts with t_ns, x_m, x, x_dot, x_d, v_d, a_d,
    v_in and (for state) terms (a sequence in ``state_names`` order). ``truth_every`` /
    ``state_every``: ground truth / state only at every n-th sample (real time's thinning);
    ``truth_lost``: indices of samples whose ground truth is lost (a recorder behind)."""
    topics = {}
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        def conn(name, msgtype):
            topics[name] = w.add_connection(f"{ns}/{name}", msgtype, typestore=TS)
        if position:
            conn("position", "sensor_msgs/msg/JointState")
        if setpoint:
            conn("setpoint", "trajectory_msgs/msg/JointTrajectory")
        if voltage:
            conn("voltage", "std_msgs/msg/Float64")
        if state:
            conn("robust_adaptive_controller/state", "sensor_msgs/msg/JointState")
        if ground_truth:
            conn("piezo_plant/ground_truth", "sensor_msgs/msg/JointState")

        def put(name, t, msg):
            if name in topics:
                w.write(topics[name], t, TS.serialize_cdr(msg, topics[name].msgtype))

        for n, s in enumerate(samples):
            t = s["t_ns"]
            put("setpoint", t, _setpoint(t, s["x_d"], s["v_d"], s["a_d"]))
            if n % truth_every == 0 and n not in truth_lost:
                put("piezo_plant/ground_truth", t,
                    _joint_state(t, ["x", "x_dot", "v_h"], [s["x"], s["x_dot"], 0.0]))
            put("position", t, _joint_state(t, ["x"], [s["x_m"]]))
            if n % state_every == 0:
                put("robust_adaptive_controller/state", t + 1,
                    _joint_state(t, state_names, s["terms"]))
            put("voltage", t + 1, T["std_msgs/msg/Float64"](data=s["v_in"]))


def samples_of(result):
    """Per-sample dicts of a piezo_sim.core.loop RunResult (recorded with terms)."""
    names = RobustAdaptiveController.TERM_NAMES
    out = []
    for k in range(result.steps):
        out.append(dict(t_ns=k * PERIOD_NS, x_m=result.x_measured[k], x=result.x_true[k],
                        x_dot=result.x_dot_true[k], x_d=result.x_d[k], v_d=result.x_d_dot[k],
                        a_d=result.x_d_ddot[k], v_in=result.v_in[k],
                        terms=[result.terms[n][k] for n in names]))
    return out


@pytest.fixture(scope="module")
def paper_run():
    return run(Config.from_values(), record_terms=True)


@pytest.fixture(scope="module")
def paper_bag(tmp_path_factory, paper_run):
    path = tmp_path_factory.mktemp("bags") / "paper"
    write_bag(path, samples_of(paper_run))
    return str(path)


def _terms(v_in):
    names = RobustAdaptiveController.TERM_NAMES
    return [v_in if n in ("v_in", "v_in_unsat") else 0.0 for n in names]


def _tiny_samples():
    # Three samples, 0.4 ms apart: at rest, moving, at rest.
    return [dict(t_ns=0, x_m=1.0e-6, x=1.01e-6, x_dot=0.0, x_d=1.0e-6, v_d=0.0, a_d=0.0,
                 v_in=10.0, terms=_terms(10.0)),
            dict(t_ns=400_000, x_m=2.0e-6, x=1.97e-6, x_dot=1e-3, x_d=2.0e-6, v_d=1e-3, a_d=0.0,
                 v_in=20.0, terms=_terms(20.0)),
            dict(t_ns=800_000, x_m=3.0e-6, x=3.02e-6, x_dot=0.0, x_d=3.0e-6, v_d=0.0, a_d=0.0,
                 v_in=15.0, terms=_terms(15.0))]


# --- the metrics -------------------------------------------------------------------------------

def test_metrics_of_a_bag_equal_the_in_process_run(paper_bag, paper_run):
    m = analyze.compute_metrics(analyze.load_bag(paper_bag))
    ref = paper_run.metrics
    for key in ("max_abs_error_motion_m", "rms_error_motion_m", "max_abs_error_steady_m",
                "rms_error_steady_m"):
        assert abs(m[key] - ref[key]) <= 1e-12, key
    for key in ("samples", "motion_samples", "steady_samples", "saturated_samples"):
        assert m[key] == ref[key], key
    assert m["max_voltage_v"] == ref["max_voltage_v"]
    assert m["min_voltage_v"] == ref["min_voltage_v"]
    assert m["duration_s"] == ref["duration_s"]
    assert m["x_source"] == "ground_truth"


def test_hand_checked_metrics_of_a_tiny_bag(tmp_path):
    write_bag(tmp_path / "b", _tiny_samples())
    m = analyze.compute_metrics(analyze.load_bag(str(tmp_path / "b")))
    # errors x - x_d (true x): +0.01, -0.03, +0.02 um. Motion = sample 1 only (v_d != 0):
    # max |e| = 0.03 um. Dwells: [0] and [2], each a one-sample dwell whose second half is itself,
    # so steady = samples 0 and 2: max |e| = 0.02 um, rms = sqrt((0.01^2 + 0.02^2)/2) um.
    assert m["max_abs_error_motion_m"] == pytest.approx(0.03e-6, abs=1e-18)
    assert m["max_abs_error_steady_m"] == pytest.approx(0.02e-6, abs=1e-18)
    assert m["rms_error_steady_m"] == pytest.approx(math.sqrt((0.01**2 + 0.02**2) / 2) * 1e-6,
                                                    abs=1e-18)
    assert (m["samples"], m["motion_samples"], m["steady_samples"]) == (3, 1, 2)
    assert (m["max_voltage_v"], m["min_voltage_v"]) == (20.0, 10.0)


def test_without_ground_truth_the_measured_position_is_used(tmp_path):
    write_bag(tmp_path / "b", _tiny_samples(), ground_truth=False)
    data = analyze.load_bag(str(tmp_path / "b"))
    m = analyze.compute_metrics(data)
    # measured x equals x_d exactly in _tiny_samples: every error is 0
    assert data.x_source == "measured"
    assert m["max_abs_error_motion_m"] == 0.0 and m["max_abs_error_steady_m"] == 0.0
    assert any("ground truth" in n for n in data.notes)


def _thinned_samples():
    # Ten samples 0.4 ms apart: at rest (0-3), moving (4-6), at rest (7-9). Measured x = x_d +
    # m, true x = x_d + q: errors of the measured position 0, 0.1, ..., 0.9 um (sample n: 0.1 n
    # um), of the true position -0.05 n um.
    out = []
    for n in range(10):
        moving = 4 <= n <= 6
        x_d = 1e-6 * (1 + n)
        out.append(dict(t_ns=n * PERIOD_NS, x_m=x_d + 0.1e-6 * n, x=x_d - 0.05e-6 * n,
                        x_dot=0.0, x_d=x_d, v_d=1e-3 if moving else 0.0, a_d=0.0,
                        v_in=float(n), terms=_terms(float(n))))
    return out


def test_a_thinned_ground_truth_analyses_the_position_samples(tmp_path):
    # real time's default: ~/ground_truth and ~/state every 5th sample, position at every one
    write_bag(tmp_path / "b", _thinned_samples(), truth_every=5, state_every=5)
    data = analyze.load_bag(str(tmp_path / "b"))
    m = analyze.compute_metrics(data)
    assert data.t_ns.tolist() == [n * PERIOD_NS for n in range(10)]   # not the 2 truth stamps
    assert data.x_source == m["x_source"] == "measured"
    np.testing.assert_allclose(data.error, [0.1e-6 * n for n in range(10)], rtol=0, atol=1e-18)
    # motion = samples 4-6: max 0.6 um; steady = second halves of [0-3] and [7-9]: 2, 3, 8, 9
    assert m["max_abs_error_motion_m"] == pytest.approx(0.6e-6, abs=1e-18)
    assert m["max_abs_error_steady_m"] == pytest.approx(0.9e-6, abs=1e-18)
    assert m["samples"] == 10
    # the true position where it exists (samples 0 and 5), NaN elsewhere
    assert np.isfinite(data.x_true).tolist() == [n % 5 == 0 for n in range(10)]
    assert m["true_samples"] == 2
    assert m["max_abs_error_motion_true_m"] == pytest.approx(0.25e-6, abs=1e-18)   # sample 5
    assert math.isnan(m["max_abs_error_steady_true_m"])     # sample 0 is in the first half
    # controller terms NaN where ~/state was thinned; the control input from the voltage topic
    assert np.isfinite(data.terms["sigma"]).tolist() == [n % 5 == 0 for n in range(10)]
    assert data.voltage.tolist() == [float(n) for n in range(10)]
    assert data.voltage_source.startswith("voltage topic")
    assert any("ground truth at 2 of 10 samples" in n and "measured" in n for n in data.notes)
    assert sum("controller state missing for 8 of 10" in n for n in data.notes) == 1
    paths = analyze.write_outputs(data, m, str(tmp_path / "out"))   # figures: no crash
    doc = json.loads(open(paths["metrics"], encoding="utf-8").read())
    assert doc["max_abs_error_steady_true_m"] is None and doc["x_source"] == "measured"


@pytest.mark.parametrize("lost", [(), (3, 7)])
def test_a_ground_truth_at_every_sample_is_analysed_as_in_lockstep(tmp_path, lost):
    # only the state thinned, or a few truth messages lost (a real-time recorder behind): the
    # samples and the error stay the true position's
    write_bag(tmp_path / "b", _thinned_samples(), state_every=5, truth_lost=lost)
    data = analyze.load_bag(str(tmp_path / "b"))
    m = analyze.compute_metrics(data)
    assert data.x_source == "ground_truth" and "true_samples" not in m
    kept = [n for n in range(10) if n not in lost]
    assert data.t_ns.tolist() == [n * PERIOD_NS for n in kept]
    np.testing.assert_allclose(data.error, [-0.05e-6 * n for n in kept], rtol=0, atol=1e-18)


def test_the_replay_refuses_a_thinned_state_and_says_how_to_record_one(tmp_path, paper_run):
    from piezo_control.core.schemas import STATE_EXTRA_DOCS
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def replay(bag):
        return subprocess.run([sys.executable, "-m", "bench.replay", str(bag)], cwd=root,
                              capture_output=True, text=True, timeout=120)
    write_bag(tmp_path / "thin", _thinned_samples(), state_every=5)
    r = replay(tmp_path / "thin")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert "~/state holds 2 rows for 10 voltage commands" in r.stderr
    assert "state_publish_rate >= fs" in r.stderr
    # the state at every sample, as the node publishes it (terms, then x, x_d, ..., safe_state)
    # of 40 samples of the in-process loop: it replays, exactly (the first row starts it)
    full = samples_of(paper_run)[:40]
    for d in full:
        d["terms"] = list(d["terms"]) + [d["x_m"], d["x_d"], d["v_d"], d["a_d"], 1.0, 0.0,
                                         math.nan]
    write_bag(tmp_path / "full", full, state_names=RobustAdaptiveController.TERM_NAMES
              + tuple(n for n, _, _ in STATE_EXTRA_DOCS))
    r = replay(tmp_path / "full")
    assert r.returncode == 0, r.stderr
    assert "pure law vs node: 39 of 40 samples reproduced exactly" in r.stdout, r.stdout
    assert "1 resyncs" in r.stdout


def test_without_state_the_voltage_topic_gives_the_control_input(tmp_path):
    write_bag(tmp_path / "b", _tiny_samples(), state=False)
    data = analyze.load_bag(str(tmp_path / "b"))
    assert data.terms == {}
    assert data.voltage.tolist() == [10.0, 20.0, 15.0]
    assert data.voltage_source.startswith("voltage topic")
    assert any("no controller state" in n for n in data.notes)


def test_voltage_by_reception_time_when_counts_differ():
    # 3 measurements received at 0, 10, 20; commands at 5 (answers the 1st) and 25 (the 3rd):
    # the 2nd sample holds the 1st command (zero-order hold).
    stamps = [100, 200, 300]
    order = [(0, 100), (10, 200), (20, 300)]
    v, source = analysis_bag._voltage_per_sample(stamps, order, [(5, 1.0), (25, 3.0)])
    assert v.tolist() == [1.0, 1.0, 3.0]
    assert "reception" in source


def test_setpoint_time_is_stamp_plus_time_from_start(tmp_path):
    with Writer(tmp_path / "b", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cp = w.add_connection("/position", "sensor_msgs/msg/JointState", typestore=TS)
        cs = w.add_connection("/setpoint", "trajectory_msgs/msg/JointTrajectory", typestore=TS)
        w.write(cp, 1, TS.serialize_cdr(_joint_state(1_400_000, ["x"], [2e-6]), cp.msgtype))
        # header stamp 1.0 ms + time_from_start 0.4 ms = 1.4 ms, the measurement's stamp
        w.write(cs, 2, TS.serialize_cdr(_setpoint(1_400_000, 1.5e-6, 0.0, 0.0,
                                                  from_start_ns=400_000), cs.msgtype))
    data = analyze.load_bag(str(tmp_path / "b"))
    assert data.t_ns.tolist() == [1_400_000]
    assert data.error.tolist() == pytest.approx([0.5e-6], abs=1e-18)


def test_messages_the_controller_ignores_are_ignored_and_noted(tmp_path):
    # the analysis decodes with the controller's rules (piezo_control.interfaces.messages): a NaN setpoint
    # and a sample of two joints are no data, and the notes say so
    with Writer(tmp_path / "b", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cp = w.add_connection("/position", "sensor_msgs/msg/JointState", typestore=TS)
        cs = w.add_connection("/setpoint", "trajectory_msgs/msg/JointTrajectory", typestore=TS)
        for k, (x_d, names, xs) in enumerate([(1e-6, ["x"], [1e-6]),
                                              (math.nan, ["x"], [1e-6]),
                                              (2e-6, ["x", "y"], [1e-6, 0.0]),
                                              (2e-6, ["x"], [2.5e-6])]):
            t = k * PERIOD_NS
            w.write(cs, 2 * k, TS.serialize_cdr(_setpoint(t, x_d, 0.0, 0.0), cs.msgtype))
            w.write(cp, 2 * k + 1, TS.serialize_cdr(_joint_state(t, names, xs), cp.msgtype))
    data = analyze.load_bag(str(tmp_path / "b"))
    # sample 1 keeps its position but has no setpoint of its stamp: with stamps that differ the
    # analysis extrapolates as in real time; samples 0 and 3 have both; sample 2 is gone
    assert 2 * PERIOD_NS not in data.t_ns.tolist()
    assert data.t_ns.tolist()[0] == 0 and data.t_ns.tolist()[-1] == 3 * PERIOD_NS
    assert any("2 position/setpoint messages ignored" in n for n in data.notes), data.notes


def test_real_time_stamps_take_the_setpoints_interpolated_as_the_controller_does(tmp_path):
    # Setpoints at 0 and 0.4 ms; samples at 0.1, 0.5 and 0.9 ms (another clock, real time).
    # joint_trajectory_controller's rules: a quintic between the two points (both carry v, a):
    #   T = 4e-4 s, h = 1 um: c3 = 131250, c4 = -5.234375e8, c5 = 5.46875e11, so at 0.1 ms
    #   x_d = 1 um + 1e-3 * 1e-4 + c3 1e-12 + c4 1e-16 + c5 1e-20 = 1.184375 um;
    #   after the last point it is held: 2 um at 0.5 and 0.9 ms
    with Writer(tmp_path / "b", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cp = w.add_connection("/position", "sensor_msgs/msg/JointState", typestore=TS)
        cs = w.add_connection("/setpoint", "trajectory_msgs/msg/JointTrajectory", typestore=TS)
        w.write(cs, 0, TS.serialize_cdr(_trajectory(0, [(0, 1e-6, 1e-3, 0.0),
                                                        (400_000, 2e-6, 0.0, 10.0)]), cs.msgtype))
        for t in (100_000, 500_000, 900_000):
            w.write(cp, t, TS.serialize_cdr(_joint_state(t, ["x"], [3e-6]), cp.msgtype))
    data = analyze.load_bag(str(tmp_path / "b"))
    assert data.t_ns.tolist() == [100_000, 500_000, 900_000]
    assert data.t.tolist() == pytest.approx([0.0, 4e-4, 8e-4], abs=1e-15)  # from the 1st sample
    assert data.x_d.tolist() == pytest.approx([1.184375e-6, 2e-6, 2e-6], abs=1e-15)
    assert any("real time" in n for n in data.notes)


def test_a_later_trajectory_replaces_the_one_in_force_from_its_start(tmp_path):
    # The first message: 0 -> 2 um, linear over 2 ms from t = 1 ms (positions only); the second,
    # received later: 5 um from t = 2 ms, held. As the controller builds it: 0.5 um at 1.5 ms,
    # then 5 um from 2 ms on. The union of their points would interpolate 5 um (2 ms) -> 2 um
    # (3 ms): 3.5 um at 2.5 ms.
    ms = 1_000_000
    with Writer(tmp_path / "b", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cp = w.add_connection("/position", "sensor_msgs/msg/JointState", typestore=TS)
        cs = w.add_connection("/setpoint", "trajectory_msgs/msg/JointTrajectory", typestore=TS)
        w.write(cs, 0, TS.serialize_cdr(_trajectory(ms, [(0, 0.0), (2 * ms, 2e-6)]),
                                        cs.msgtype))
        w.write(cs, 1, TS.serialize_cdr(_trajectory(2 * ms, [(0, 5e-6), (ms, 5e-6)]),
                                        cs.msgtype))
        for t in (ms + ms // 2, 2 * ms + ms // 2, 4 * ms):
            w.write(cp, t, TS.serialize_cdr(_joint_state(t, ["x"], [3e-6]), cp.msgtype))
    data = analyze.load_bag(str(tmp_path / "b"))
    assert data.x_d.tolist() == pytest.approx([0.5e-6, 5e-6, 5e-6], abs=1e-15)


def test_several_axes_need_a_namespace(tmp_path):
    write_bag(tmp_path / "b", _tiny_samples(), ns="/x", voltage=False, state=False)
    with Writer(tmp_path / "two", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for ns in ("/x", "/y"):
            c = w.add_connection(f"{ns}/setpoint", "trajectory_msgs/msg/JointTrajectory",
                                 typestore=TS)
            w.write(c, 0, TS.serialize_cdr(_setpoint(0, 0.0, 0.0, 0.0), c.msgtype))
            c = w.add_connection(f"{ns}/position", "sensor_msgs/msg/JointState", typestore=TS)
            w.write(c, 0, TS.serialize_cdr(_joint_state(0, ["x"], [1e-6]), c.msgtype))
    with pytest.raises(analyze.AnalysisError, match="several axes.*/x, /y.*--namespace"):
        analyze.load_bag(str(tmp_path / "two"))
    data = analyze.load_bag(str(tmp_path / "two"), namespace="y")
    assert data.topics.position == "/y/position"
    assert analyze.load_bag(str(tmp_path / "b")).topics.namespace == "/x"


def test_find_topics_recognises_roles_by_name_and_type():
    t = analyze.find_topics({
        "/a/position": "sensor_msgs/msg/JointState",
        "/a/setpoint": "trajectory_msgs/msg/JointTrajectory",
        "/a/voltage": "std_msgs/msg/Float64",
        "/a/robust_adaptive_controller/state": "sensor_msgs/msg/JointState",
        "/a/piezo_plant/ground_truth": "sensor_msgs/msg/JointState",
        "/a/position_other": "sensor_msgs/msg/JointState",
        "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    })
    assert (t.namespace, t.position, t.setpoint, t.voltage, t.state, t.ground_truth) == (
        "/a", "/a/position", "/a/setpoint", "/a/voltage", "/a/robust_adaptive_controller/state",
        "/a/piezo_plant/ground_truth")


# --- the figures and files ---------------------------------------------------------------------

def test_figures_have_the_papers_axes(paper_bag):
    figs = analyze.make_figures(analyze.load_bag(paper_bag))
    # Fig. 3: position, velocity, acceleration; Figs. 4-6: two panels each
    assert {k: len(f.axes) for k, f in figs.items()} == {"fig3": 3, "fig4": 2, "fig5": 2,
                                                          "fig6": 2}
    labels = " ".join(ax.get_ylabel() + ax.get_xlabel() for f in figs.values() for ax in f.axes)
    for unit in ("(µm)", "(mm/s)", "(V)", "(s)"):
        assert unit in labels


def test_figures_without_state_keep_their_axes_and_say_so(tmp_path):
    write_bag(tmp_path / "b", _tiny_samples(), state=False, ground_truth=False)
    figs = analyze.make_figures(analyze.load_bag(str(tmp_path / "b")))
    assert {k: len(f.axes) for k, f in figs.items()} == analyze.FIGURE_AXES
    fig5_text = " ".join(t.get_text() for t in figs["fig5"].axes[0].texts)
    assert "σ not available" in fig5_text


def test_main_writes_metrics_json_and_pngs(paper_bag, paper_run, tmp_path, capsys):
    out = tmp_path / "out"
    assert analyze.main([paper_bag, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "max |error| during motion (um)" in printed and str(out) in printed
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["max_abs_error_motion_m"] == paper_run.metrics["max_abs_error_motion_m"]
    assert doc["topics"]["setpoint"] == "/setpoint"
    for name in analyze.FIGURE_FILES.values():
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name


def test_metrics_json_writes_nan_as_null(tmp_path):
    # a bag that never moves: the motion metrics are NaN (nothing to report) -> null in JSON
    samples = [dict(s, v_d=0.0) for s in _tiny_samples()]
    write_bag(tmp_path / "b", samples)
    assert analyze.main([str(tmp_path / "b"), "--out", str(tmp_path / "o"), "--no-figures"]) == 0
    doc = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert doc["max_abs_error_motion_m"] is None
    assert doc["motion_samples"] == 0


def test_default_output_folder_is_beside_the_bag(tmp_path):
    assert analyze.default_out_dir(str(tmp_path / "run" / "bag")) == str(
        (tmp_path / "run" / "bag_analysis").resolve())


# --- the errors --------------------------------------------------------------------------------

def _cli(*args):
    return subprocess.run([sys.executable, "-m", "piezo_control.analysis.analyze", *args],
                          capture_output=True, text=True, timeout=60)


def test_a_folder_that_is_no_bag_is_a_clear_error(tmp_path):
    r = _cli(str(tmp_path))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"analyze: error: {tmp_path}: not a rosbag2 bag "
                                             "(no metadata.yaml)"]


def test_a_missing_path_is_a_clear_error(tmp_path, capsys):
    assert analyze.main([str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert "no such file or folder" in err and "Traceback" not in err


def test_a_bag_without_the_needed_topics_names_them(tmp_path, capsys):
    write_bag(tmp_path / "b", _tiny_samples(), setpoint=False)
    assert analyze.main([str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "lacks the topics needed" in err and "setpoint" in err


def test_an_empty_bag_is_a_clear_error(tmp_path, capsys):
    write_bag(tmp_path / "b", [])
    assert analyze.main([str(tmp_path / "b")]) == 2
    assert "the bag is empty (0 messages)" in capsys.readouterr().err


def test_unmatched_stamps_are_a_clear_error(tmp_path, capsys):
    s = _tiny_samples()
    with Writer(tmp_path / "b", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cp = w.add_connection("/position", "sensor_msgs/msg/JointState", typestore=TS)
        cs = w.add_connection("/setpoint", "trajectory_msgs/msg/JointTrajectory", typestore=TS)
        w.write(cp, 0, TS.serialize_cdr(_joint_state(0, ["x"], [s[0]["x_m"]]), cp.msgtype))
        w.write(cs, 0, TS.serialize_cdr(_setpoint(5, 0.0, 0.0, 0.0), cs.msgtype))
    assert analyze.main([str(tmp_path / "b"), "--no-figures"]) == 2
    assert "no sample to analyse" in capsys.readouterr().err  # position before every setpoint


# --- a loop of several joints ------------------------------------------------------------------

XYZ_NM = {   # per joint: x_d (um) and the error x_true - x_d (nm) of the rows 2..12 analysed
    "x": ([5, 5, 5, 5, 6, 7, 8, 9, 9, 9, 9], [5, 4, 3, 2, 10, -20, 15, 1, 2, -4, 1]),
    "y": ([2, 2, 2, 2, 3, 4, 5, 6, 6, 6, 6], [0, 0, 1, -1, 30, 5, -5, 0, 0, 2, 6]),
    "z": ([1, 1, 1, 1, 1.5, 2, 2.5, 3, 3, 3, 3], [7] * 11),
}
XYZ_T0 = 1_000_000_000


def _xyz_rows():
    """13 ticks of a loop of x, y, z, 0.4 ms apart: row 0 before the trajectory's start (a
    wild error), row 1 at its start but before the controller follows it (t NaN, x_d 0), then
    at rest (2-5), moving (6-8: 2.5 mm/s), at rest (9-12); row 7 woke 500 us late."""
    from piezo_control.realtime.handover import sample_fields
    cols = sample_fields(("x", "y", "z"))
    col = {n: i for i, n in enumerate(cols)}
    rows = np.zeros((13, len(cols)))
    t_ns = XYZ_T0 + np.arange(13) * PERIOD_NS
    rows[:, col["sec"]], rows[:, col["nanosec"]] = t_ns // 10**9, t_ns % 10**9
    rows[:, col["t"]] = (np.arange(13) - 2) * 4e-4
    rows[1, col["t"]] = np.nan
    rows[7, col["late_us"]] = 500.0
    for j, (xd_um, e_nm) in XYZ_NM.items():
        xd = np.array([5.0, 0.0] + xd_um) * 1e-6
        e = np.array([1000.0, 1000.0] + e_nm) * 1e-9
        rows[:, col[f"{j}.x_d"]] = xd
        rows[:, col[f"{j}.x_true"]] = rows[:, col[f"{j}.x"]] = xd + e
        rows[6:9, col[f"{j}.x_d_dot"]] = 2.5e-3 if j != "z" else 1.25e-3
        rows[:, col[f"{j}.v_in"]] = 50.0
        rows[:, col[f"{j}.flags"]] = 1.0
    return rows, cols, t_ns


def write_xyz_bag(path):
    """The rows as the recorder takes one loop of x, y, z: ``~/samples``, a ``~/state`` of
    every joint at row 6, the setpoint (stamped at row 0) and the trajectory's ``~/origin``
    after a restart (row 1)."""
    rows, cols, t_ns = _xyz_rows()
    dim = T["std_msgs/msg/MultiArrayDimension"]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cs = w.add_connection("/robust_adaptive_controller/samples",
                              "std_msgs/msg/Float64MultiArray", typestore=TS)
        cst = w.add_connection("/robust_adaptive_controller/state",
                               "sensor_msgs/msg/JointState", typestore=TS)
        csp = w.add_connection("/setpoint", "trajectory_msgs/msg/JointTrajectory", typestore=TS)
        co = w.add_connection("/trajectory_publisher/origin", "builtin_interfaces/msg/Time",
                              typestore=TS)
        point = T["trajectory_msgs/msg/JointTrajectoryPoint"](
            positions=np.array([5e-6, 2e-6, 1e-6]), velocities=np.zeros(3),
            accelerations=np.array([], dtype=float), effort=np.array([], dtype=float),
            time_from_start=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0))
        w.write(csp, int(t_ns[0]), TS.serialize_cdr(T["trajectory_msgs/msg/JointTrajectory"](
            header=_header(int(t_ns[0])), joint_names=["x", "y", "z"], points=[point]),
            csp.msgtype))
        sec, nsec = ns_to_stamp(int(t_ns[1]))
        w.write(co, int(t_ns[1]), TS.serialize_cdr(
            T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), co.msgtype))
        for i in (0, 7):   # two batches
            part = rows[i:i + 7] if i == 0 else rows[7:]
            n, m = part.shape
            msg = T["std_msgs/msg/Float64MultiArray"](
                layout=T["std_msgs/msg/MultiArrayLayout"](
                    dim=[dim(label="samples", size=n, stride=n * m),
                         dim(label=",".join(cols), size=m, stride=m)], data_offset=0),
                data=np.ascontiguousarray(part).ravel())
            w.write(cs, int(t_ns[i]) + 1, TS.serialize_cdr(msg, cs.msgtype))
        w.write(cst, int(t_ns[6]) + 2, TS.serialize_cdr(_joint_state(
            int(t_ns[6]), ["x.sigma", "x.v_in", "y.sigma", "y.v_in", "z.sigma", "z.v_in"],
            [0.1, 1.0, 0.2, 2.0, 0.3, 3.0]), cst.msgtype))


def test_a_bag_of_one_loop_of_three_joints_is_analysed_per_joint_with_the_xy_path(tmp_path):
    write_xyz_bag(tmp_path / "b")
    datas = analyze.load_joints(str(tmp_path / "b"))
    assert list(datas) == ["x", "y", "z"]
    # from the restart's ~/origin (row 1), and from the first row the controller followed it
    # (row 2: row 1 has no controller time): 11 samples, the wild rows 0-1 left out
    for j, d in datas.items():
        assert d.t_ns.tolist() == (XYZ_T0 + np.arange(2, 13) * PERIOD_NS).tolist(), j
        assert d.error * 1e9 == pytest.approx(XYZ_NM[j][1], abs=1e-6)
        assert d.late_tick_ns.tolist() == [XYZ_T0 + 7 * PERIOD_NS]
    # each joint's own ~/state terms, at its sample: y's sigma is 0.2
    assert np.flatnonzero(np.isfinite(datas["y"].terms["sigma"])).tolist() == [4]
    assert datas["y"].terms["sigma"][4] == 0.2 and datas["z"].terms["v_in"][4] == 3.0
    res = analyze.analyze_joints(datas, str(tmp_path / "out"), figures=False)
    m = res["joints"]
    # motion = rows 6-8; steady = the second halves of the rests 2-5 and 9-12: rows 4, 5, 11, 12
    assert m["x"]["max_abs_error_motion_m"] == pytest.approx(20e-9)
    assert m["x"]["rms_error_motion_m"] == pytest.approx(math.sqrt((100 + 400 + 225) / 3) * 1e-9)
    assert m["x"]["max_abs_error_steady_m"] == pytest.approx(4e-9)
    assert m["y"]["max_abs_error_motion_m"] == pytest.approx(30e-9)
    assert m["y"]["max_abs_error_steady_m"] == pytest.approx(6e-9)
    assert m["z"]["max_abs_error_motion_m"] == pytest.approx(7e-9)
    assert m["z"]["max_abs_error_steady_m"] == pytest.approx(7e-9)
    assert [m[j]["samples"] for j in "xyz"] == [11] * 3
    # the XY path from the first motion (row 6) on: hypot of x's and y's errors
    path = res["xy"]
    assert path["joints"] == ("x", "y") and path["samples"] == 7
    assert path["start_ns"] == XYZ_T0 + 6 * PERIOD_NS
    assert path["x_d"] * 1e6 == pytest.approx([6, 7, 8, 9, 9, 9, 9])
    assert path["y"] * 1e6 == pytest.approx(
        np.array([3, 4, 5, 6, 6, 6, 6]) + np.array([30, 5, -5, 0, 0, 2, 6]) * 1e-3)
    sq = [1000, 425, 250, 1, 4, 20, 37]                      # (ex^2 + ey^2) in nm^2
    assert path["max_xy_error_um"] == pytest.approx(math.sqrt(1000) * 1e-3)
    assert path["rms_xy_error_um"] == pytest.approx(math.sqrt(sum(sq) / 7) * 1e-3)
    doc = json.load(open(tmp_path / "out" / "metrics.json"))
    assert doc["xy"]["samples"] == 7 and doc["xy"]["joints"] == ["x", "y"]
    assert doc["joints"]["y"]["max_abs_error_motion_m"] == pytest.approx(30e-9)
    assert os.path.getsize(tmp_path / "out" / "xy_path.png") > 1000
    assert os.path.isfile(tmp_path / "out" / "z" / "metrics.json")


def test_analyze_of_a_three_joint_bag_prints_every_joint_and_picks_one_or_refuses(tmp_path,
                                                                                 capsys):
    write_xyz_bag(tmp_path / "b")
    assert analyze.main([str(tmp_path / "b"), "--out", str(tmp_path / "all"),
                         "--no-figures"]) == 0
    out = capsys.readouterr().out
    assert all(f"joint {j}:" in out for j in "xyz"), out
    assert "XY path (x, y), 7 samples from the first motion on: max |error| 0.0316 um" in out
    assert os.path.isfile(tmp_path / "all" / "xy_path.png")   # drawn with --no-figures too
    # --joint: that joint as a one-joint bag's analysis
    assert analyze.main([str(tmp_path / "b"), "--out", str(tmp_path / "y"), "--joint", "y",
                         "--no-figures"]) == 0
    doc = json.load(open(tmp_path / "y" / "metrics.json"))
    assert doc["max_abs_error_motion_m"] == pytest.approx(30e-9) and doc["samples"] == 11
    capsys.readouterr()
    assert analyze.main([str(tmp_path / "b"), "--joint", "w", "--out", str(tmp_path / "w")]) == 2
    assert "no joint 'w' (joints: x, y, z)" in capsys.readouterr().err
    assert analyze.main([str(tmp_path / "b"), "--xy", "x,w", "--out", str(tmp_path / "v")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--xy x,w: two distinct joints" in err, err
    with pytest.raises(analyze.AnalysisError, match="several joints .*choose one with --joint"):
        analyze.load_bag(str(tmp_path / "b"))

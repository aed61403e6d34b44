"""The benchmark harness runs end to end at its smallest size (`python -m bench --smoke`: every
part, few steps, plants and candidates, a tiny tuning budget) and writes its JSON and Markdown.
No timing is asserted: timings on a shared machine are results, not requirements."""

import json
import math
import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """``python -m bench --smoke`` (every part of the harness at its smallest size), once."""
    from conftest import allocate_domains
    out = tmp_path_factory.mktemp("bench")
    md = out / "BENCHMARKS.md"
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    proc = subprocess.run(
        [sys.executable, "-m", "bench", "--smoke", "--out", str(out), "--write-md",
         "--md", str(md), "--ros-domain-base", str(allocate_domains(4))],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    with open(out / "benchmarks.json", encoding="utf-8") as fh:
        result = json.load(fh)
    return out, md, result


def measured(quick_run, part):
    """``(BENCHMARKS.md path, result, its ros section)``, or the test is skipped with the
    bench's reason when ``part`` of the ROS loop was not measured."""
    _, md, r = quick_run
    ros = r["sections"]["ros"]
    if not ros[part].get("ok"):
        pytest.skip(f"{part} not measured: {ros[part].get('reason')}")
    return md, r, ros


def test_json_states_command_machine_and_date(quick_run):
    _, _, r = quick_run
    assert r["command"].startswith("python -m bench --smoke")
    assert r["mode"] == "smoke"
    for key in ("date", "cores", "python", "rclpy"):
        assert key in r["machine"]


def test_tracking_table_has_every_controller_with_its_metrics(quick_run):
    _, _, r = quick_run
    tr = r["sections"]["tracking"]
    for name in ("paper law (Section VI gains)", "tuned law", "tuned PID",
                 "paper law, adaptation off (K^-1 = 0)", "paper law, robust term off (d = 0)",
                 "paper law, sign switching (eq. 18)"):
        assert name in tr
        for key in ("max_abs_error_motion_m", "rms_error_motion_m", "max_abs_error_steady_m",
                    "max_voltage_v", "saturated_samples"):
            assert key in tr[name]


def test_robustness_section_has_distributions_and_a_plot(quick_run):
    out, _, r = quick_run
    rob = r["sections"]["robustness"]
    assert rob["n"] == len(rob["plants"]) == 4                  # the smoke run's sweep
    assert set(rob["controllers"]) == set(r["sections"]["tracking"])
    for name, c in rob["controllers"].items():
        assert len(rob["per_plant"][name]["stable"]) == rob["n"]
        assert 0.0 <= c["share_stable"] <= 1.0
        assert set(c["max_error_motion_m"]) >= {"median", "p95", "max"}
        assert set(c["max_error_steady_m"]) >= {"median", "p95", "max"}
    assert (out / "robustness.png").stat().st_size > 1000


def test_simulator_tuning_ros_and_goal_sections_are_present(quick_run):
    _, _, r = quick_run
    s = r["sections"]
    assert s["simulator"]["throughput"]["loop_law_steps_per_s"] > 0
    assert "max_dev_x_m" in s["simulator"]["accuracy"]
    assert set(s["tuning"]["check"]) >= {"law", "pid"}
    assert s["tuning"]["quick_search"]["pid"]["ok"]             # the search ran to its end
    # the ROS part either measured or says why not
    for part in ("pingpong_single", "realtime", "lockstep"):
        assert "ok" in s["ros"][part] or s["ros"].get("skipped")
    assert all({"goal", "met", "detail"} <= set(g) for g in r["goals"])


def test_markdown_is_written_with_its_sections(quick_run):
    _, md, _ = quick_run
    text = md.read_text(encoding="utf-8")
    for heading in ("## Goals of the benchmarks", "## 1. Tracking", "## 2. Robustness",
                    "## 3. The ROS loop", "## 4. Lockstep", "## 5. The in-process simulator"):
        assert heading in text


def test_lockstep_has_a_pingpong_beside_it_and_recording_its_floor(quick_run):
    md, r, ros = measured(quick_run, "lockstep")
    near = ros["lockstep"]["beside"]
    assert len(near["ratios"]) == len(near["pingpong_round_trips_per_s"]) >= 1
    assert min(near["ratios"]) <= near["median_ratio"] <= max(near["ratios"])
    rc = ros["recording"]
    assert rc["ok"], rc
    assert len(rc["null_ratios"]) == len(rc["ratios"]) == rc["pairs"]
    # nothing lost (more: the plant sent sample 0 again, which the bag holds too)
    assert all(n is not None and n >= rc["steps"] for n in rc["recorded_positions"]), rc
    text = md.read_text(encoding="utf-8")
    assert "subscribers that take nothing" in text and "ping-pong right after" in text


def test_the_composed_graph_is_measured_against_both_ping_pongs(quick_run):
    md, r, ros = measured(quick_run, "lockstep")
    cp = ros["composed"]
    assert cp["ok"], cp
    assert all(run["exit_codes"]["composed"] == 0 for run in cp["runs"])
    assert len(cp["ratios_to_pingpong_two_processes"]) == len(cp["runs"]) >= 1
    assert len(cp["ratios_to_pingpong_one_process"]) == len(cp["runs"])
    goals = [g["goal"] for g in r["goals"]]
    assert sum("composed lockstep graph" in g for g in goals) == 2
    assert "### The three nodes in one process" in md.read_text(encoding="utf-8")


def test_the_tuned_law_has_the_pids_constraints_and_law_proof_also_the_proofs():
    # bench.tune: constraint 3 ((32)/(34), m* > 0 at the nominal plant) is law_proof's only
    sys.path.insert(0, REPO)
    from bench import common, tune
    from piezo_control.core.stability import check_stability
    law = common.load_tuned_law(common.TUNED_LAW_YAML)
    proof = common.load_tuned_law(common.TUNED_LAW_PROOF_YAML)
    # the stored sets as their headers state them (the law's need not hold (32)/(34))
    with open(common.TUNED_LAW_YAML, encoding="utf-8") as fh:
        holds = "m* > 0 at the nominal plant: hold " in fh.read()
    assert check_stability(law, 0.105, 3000.0, 2e6).ok == holds
    assert check_stability(proof, 0.105, 3000.0, 2e6).ok
    # a set outside them (the first timing-tuned law, before the delay margin): the law's
    # tuner takes it, the proof's refuses it
    from bench.__main__ import _point_of
    x = {"k_p": 313000.0, "k_v": 20.0, "k_s": 4.23, "K_inv0": 6030000.0, "K_inv1": 102000.0,
         "K_inv2": 7740000.0, "K_inv3": 6200000.0, "alpha": 0.00594, "boundary_layer": 0.917,
         "m_eq": 0.0109, "d": 22.0, "velocity_estimator": "backward_difference",
         "velocity_cutoff_hz": 50.5}
    assert not check_stability(tune.to_gains("law", x), 0.105, 3000.0, 2e6).ok
    ok = tune.Tuner("law").nominal(x)
    assert ok["ok"] and ok["J_lockstep"] < 0.1e-6, ok.get("why")
    assert ok["J"] >= ok["J_lockstep"]           # the objective: the worst with the timed runs
    refused = tune.Tuner("law_proof").nominal(x)
    assert not refused["ok"] and refused["why"] == "check_stability fails at nominal"
    assert _point_of("law", law)["k_p"] == law.k_p
    assert tune.SPACES["law_proof"] == tune.SPACES["law"]
    assert tune.START["law_proof"] == tune.START["law"]


def test_real_time_is_also_measured_with_the_three_nodes_in_one_process(quick_run):
    md, r, ros = measured(quick_run, "realtime")
    rc = ros["realtime_composed"]
    assert rc["ok"], rc
    assert rc["exit_codes"]["composed"] == 0
    assert set(rc["cpu_share"]) == {"composed"}
    assert rc["cpu_share"]["composed"] > 0       # /proc/PID/stat of the process it started
    # the bench says how it started them: forked as the tests' nodes (conftest), or not
    assert ros["forked_processes"] == (os.environ.get("PIEZO_FORK_NODES") == "1")
    assert "three nodes in one process (`piezo_loop`)" in md.read_text(encoding="utf-8")


# --- bench.realtime: the real-time loop's benchmark ---------------------------------------------

@pytest.fixture(scope="module")
def loop_smoke(tmp_path_factory):
    """``python -m bench.realtime --smoke`` (a recorded run and one without the recorder), once."""
    from conftest import allocate_domains
    out = tmp_path_factory.mktemp("realtime")
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    proc = subprocess.run(
        [sys.executable, "-m", "bench.realtime", "--smoke", "--out", str(out),
         "--ros-domain-id", str(allocate_domains(1))],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    with open(out / "realtime_loop.json", encoding="utf-8") as fh:
        return out, json.load(fh)


LOOP_FIGURES = {
    "timing": ("ticks", "grid_sampled", "late_p50_us", "late_p99_us", "late_p999_us",
               "late_max_us", "late_over_period", "work_p50_us"),
    "errors": ("max_motion_um", "p999_motion_um", "rms_motion_um", "max_rest_um",
               "p999_rest_um"),
}


def test_the_loop_bench_runs_each_smoke_mode_to_its_end_with_every_figure(loop_smoke):
    _, doc = loop_smoke
    runs = {r["mode"]: r for r in doc["runs"]}
    assert set(runs) == {"quiet", "no_recorder"}
    for mode, r in runs.items():
        assert r["ok"], r.get("reason")
        assert all(code == 0 for code in r["exit_codes"].values()), r["exit_codes"]
        for part, keys in LOOP_FIGURES.items():
            for key in keys:
                assert isinstance(r[part][key], (int, float)), (mode, part, key, r[part][key])
        for key in ("cpu_loop_thread_us", "cpu_process_us", "safe_state_entries",
                    "skipped_deadlines"):
            assert isinstance(r[key], (int, float)), (mode, key, r[key])
        assert r["cpu_process_us"] > 0                      # /proc of the process it started
        assert r["thread_priority"] == 50 and len(r["load_before"]) == 3
        # the host over the run's window, from the reader the preflight uses
        h = r["host"]
        assert 0.0 <= h["steal"] <= 1.0 and h["other_cores"] >= 0.0 and h["own_cores"] > 0.0
        assert h["seconds"] > 0.0 and len(h["load"]) == 2
    # the recorded run is analysed from its bag, and the bag lost none of the runner's samples
    assert runs["quiet"]["source"] == "bag" and runs["no_recorder"]["source"] == "runner"
    assert runs["quiet"]["bag"]["runner_samples_missing"] == 0
    # the run starts once the recorder is ready (runner): the bag holds it from its first sample
    assert runs["quiet"]["bag"]["starts_after_runner_s"] <= 0.0


def test_the_loop_bench_judges_every_goal_and_renders_as_the_report_does(loop_smoke):
    out, doc = loop_smoke
    from bench import goals, report
    judged = goals.realtime_loop(doc)
    assert [g["goal"] for g in judged[:len(goals.LOOP_GOALS)]] == [g[0] for g in
                                                                    goals.LOOP_GOALS]
    assert all(g["met"] in (True, False, None) for g in judged)
    md = (out / "realtime_loop.md").read_text(encoding="utf-8")
    assert report.RENDERERS["realtime_loop"](doc) == md.split("\n", 2)[2]
    assert "| quiet |" in md and "| no_recorder |" in md


def test_the_committed_loop_results_render_as_their_markdown():
    from bench import report
    with open(os.path.join(report.RESULTS, "realtime_loop.json"), encoding="utf-8") as fh:
        rendered = report.RENDERERS["realtime_loop"](json.load(fh))
    with open(os.path.join(report.RESULTS, "realtime_loop.md"), encoding="utf-8") as fh:
        assert rendered == fh.read().split("\n", 2)[2]


def _run(mode="quiet", steal=0.0, other=0.1, max_motion=0.8, within=0.999, ok=True):
    """A run of bench.realtime as its JSON holds it, with the figures the goals read."""
    return {"mode": mode, "ok": ok, "thread_priority": 50, "fifo_threads": [(1, 50)],
            "host": {"steal": steal, "other_cores": other},
            "timing": {"late_over_period": 1.0 - within, "late_p999_us": 300.0,
                       "late_max_us": 2000.0, "work_p50_us": 30.0},
            "errors": {"max_motion_um": max_motion, "p999_motion_um": 0.4,
                       "rms_motion_um": 0.25, "max_rest_um": 0.05, "p999_rest_um": 0.02},
            "safe_state_entries": 0}


def test_loop_goals_are_judged_on_the_runs_of_their_host_by_the_worst():
    from bench import goals
    doc = {"runs": [_run(max_motion=0.6), _run("no_recorder", max_motion=0.9),
                    _run(max_motion=0.7),
                    _run(max_motion=5.0, other=2.0),                 # loaded: not judged
                    _run(max_motion=1.4, steal=0.03),                # steal
                    _run("hog", max_motion=1.6, other=1.1),          # the hog
                    _run("hog", max_motion=9.0, other=1.6)]}         # hog on a loaded host
    assert [goals.condition(r) for r in doc["runs"]] == [
        "quiet", "quiet", "quiet", "loaded", "steal", "hog", "loaded"]
    judged = {g["goal"]: g for g in goals.realtime_loop(doc)}
    quiet = judged["quiet host: max error in motion <= 1 um"]
    assert quiet["met"] is True and quiet["runs"] == 3
    # median of 0.6, 0.9, 0.7 and the worst of them; the loaded and the steal run said apart
    assert quiet["detail"] == ("median 0.700 um, worst 0.900 um (3 run(s)); not judged: 1 "
                               "run(s) with host loaded, 1 run(s) with host steal")
    stressed = judged["steal >= 2 % or one CPU hog: max error in motion <= 1.5 um"]
    assert stressed["met"] is False and stressed["runs"] == 2       # 1.4 (steal), 1.6 (hog)
    assert stressed["detail"].startswith("median 1.500 um, worst 1.600 um (2 run(s))")
    assert judged["5-minute run: max error in motion <= 2 um"]["met"] is None
    tuned = judged["quiet host, stretch, config/tuned_law.yaml: RMS error in motion <= 0.05 um"]
    assert tuned["met"] is None and tuned["detail"] == "not measured"
    h = goals.holds(list(judged.values()))
    assert "max error in motion <= 1 um" in h["quiet host"]["met"]
    assert h["steal >= 2 % or one CPU hog"]["not met"] == ["max error in motion <= 1.5 um"]
    # within a period: more is better, the worst is the least
    within = judged["quiet host: ticks within one period >= 99.8 %"]
    assert within["met"] is True and "worst 99.90%" in within["detail"]


def test_the_summary_gives_median_and_worst_per_mode_and_host():
    from bench import goals
    doc = {"runs": [_run(within=0.999), _run(within=0.997), _run(within=0.998),
                    _run(other=3.0), _run("hog", other=1.0),
                    {"mode": "over_topics", "ok": True}, _run(ok=False)]}
    rows = {(g["mode"], g["condition"]): g for g in goals.summary(doc)}
    assert set(rows) == {("quiet", "quiet"), ("quiet", "loaded"), ("hog", "hog")}
    med, worst = rows[("quiet", "quiet")]["figures"]["within"]
    assert med == pytest.approx(0.998) and worst == pytest.approx(0.997)
    assert rows[("quiet", "quiet")]["runs"] == 3
    # a figure a run lacks is the worst: NaN, which meets no goal
    r = _run()
    r["errors"]["max_motion_um"] = None
    med, worst = goals.median_worst([_run(max_motion=0.5), r], "max_motion_um")
    assert med == 0.5 and math.isnan(worst)


def test_the_starvation_goal_is_judged_per_set_of_gains_with_the_rules_on():
    from bench import goals
    rows = [{"where": "motion", "burst": "1-4 ms", "loop_m": 1.7e-6, "oracle_m": 3e-6,
             "goal_m": 3.6e-6, "met": True},
            {"where": "rest", "burst": "1-4 ms", "loop_m": 0.2e-6, "oracle_m": 0.5e-6,
             "goal_m": 0.1e-6, "met": False}]
    doc = {"seeds": [1, 2], "tables": [
        {"gains": "paper", "file": None, "late_tick_rules": True, "rows": rows[:1]},
        {"gains": "paper", "file": None, "late_tick_rules": False, "rows": rows},
        {"gains": "tuned law", "file": "config/tuned_law.yaml", "late_tick_rules": True,
         "rows": rows}]}
    judged = goals.starvation(doc)
    assert [g["met"] for g in judged] == [True, False]
    assert judged[1]["goal"].startswith("starvation in process, tuned law gains "
                                        "(config/tuned_law.yaml)")
    assert "rest 1-4 ms: 0.200 um (goal 0.10, oracle 0.50)" in judged[1]["detail"]


def test_the_committed_starvation_goals_render_in_the_realtime_section():
    from bench import report
    with open(os.path.join(report.RESULTS, "starvation.json"), encoding="utf-8") as fh:
        md = report.RENDERERS["starvation_goals"](json.load(fh))
    assert md.count("| starvation in process,") == 3


def test_loop_figures_are_computed_as_defined():
    from bench import realtime
    # a dwell of 10 samples, a move of 1000, a dwell of 10: the errors hand-placed
    n_move = 1000
    t = [i * 4e-4 for i in range(10 + n_move + 10)]
    v = [0.0] * 10 + [1e-3] * n_move + [0.0] * 10
    a = [0.0] * len(t)
    x_d = [0.0] * len(t)
    e = [0.0] * len(t)
    e[10:10 + n_move] = [1e-9 * i for i in range(n_move)]   # 0 .. 999 nm in motion
    e[-1] = 5e-9                                            # rest: the second half of a dwell
    e[3] = 9e-9                             # the first half of a dwell: neither window
    fig = realtime.errors(t, e, x_d, v, a)
    assert fig["max_motion_um"] == pytest.approx(0.999)
    # p99.9 of 0..999 nm, linear between the order statistics: 998 + 0.001 * 1 nm
    assert fig["p999_motion_um"] == pytest.approx(0.998001, abs=1e-9)
    assert fig["max_rest_um"] == pytest.approx(0.005)
    assert fig["motion_samples"] == n_move and fig["rest_samples"] == 5 + 5


def test_safe_state_entries_count_the_rises_of_the_flag():
    from bench import realtime
    from piezo_control.realtime.handover import ENABLED, SAFE_STATE
    s, e = SAFE_STATE | ENABLED, ENABLED
    assert realtime.safe_entries([e, s, s, e, s, e]) == 2
    assert realtime.safe_entries([s, e, e]) == 1
    assert realtime.safe_entries([]) == 0


def test_rss_growth_counts_from_the_settle_time_and_takes_the_largest_after():
    from bench import realtime
    mib = realtime.MIB
    trace = [(100.0 + 5 * i, 0.0, (50 + (i if i < 12 else 12 + (i == 14) * 3)) * mib)
             for i in range(20)]     # grows 1 MiB / 5 s for a minute, then flat, one bump
    g = realtime.rss_growth(trace, settle_s=60.0)
    assert g["ok"] and g["rss_at_settle_mib"] == 62.0 and g["rss_max_mib"] == 65.0
    assert g["growth_mib"] == 3.0 and g["rss_end_mib"] == 62.0
    assert not realtime.rss_growth(trace[:12], settle_s=60.0)["ok"]


def test_the_three_processes_beside_the_loop_run_over_the_topics(monkeypatch, tmp_path):
    # run_graph's real time is the loop unless told: the three-process bench says loop=False
    from bench import realtime, realtime_topics
    import piezo_sim.graph.runner as runner
    seen = []

    def fake_run_graph(*args, **kwargs):
        seen.append(kwargs)
        raise runner.GraphError("stopped here")
    monkeypatch.setattr(runner, "run_graph", fake_run_graph)
    r = realtime.topics_run(1.0, str(tmp_path))
    assert not r["ok"] and "stopped here" in r["reason"]
    assert seen[0]["loop"] is False and seen[0]["composed"] is False
    with pytest.raises(runner.GraphError):
        realtime_topics.run_once("composed", 1.0, str(tmp_path))
    assert seen[1]["loop"] is False and seen[1]["composed"] is True


def test_every_mode_runs_as_often_interleaved_each_three_process_run_in_a_folder_of_its_own(
        monkeypatch, tmp_path):
    from bench import realtime
    calls = []

    def fake_loop(mode, duration, tmp, index=0, rss_every=0.25):
        calls.append((mode, index))
        return {"mode": mode, "duration_s": duration, "ok": False, "reason": "not run",
                "load_before": [0.0] * 3, "load_after": [0.0] * 3}

    def fake_topics(duration, tmp, index=0):
        calls.append(("over_topics", index))
        return {"mode": "over_topics", "duration_s": duration, "ok": False, "reason": "not run",
                "load_before": [0.0] * 3, "load_after": [0.0] * 3}
    def fake_xyz(mode, duration, tmp, index=0):
        calls.append((mode, index))
        return {"mode": mode, "duration_s": duration, "ok": False, "reason": "not run",
                "load_before": [0.0] * 3, "load_after": [0.0] * 3}
    monkeypatch.setattr(realtime, "loop_run", fake_loop)
    monkeypatch.setattr(realtime, "topics_run", fake_topics)
    monkeypatch.setattr(realtime, "xyz_run", fake_xyz)
    assert realtime.main(["--runs", "3", "--only", "quiet", "--only", "over_topics",
                          "--only", "hog", "--only", "xyz_hog", "--only", "xyz",
                          "--out", str(tmp_path)]) == 0
    order = ("quiet", "over_topics", "hog", "xyz_hog", "xyz")
    assert calls == [(m, i) for i in range(3) for m in order]
    doc = json.loads((tmp_path / "realtime_loop.json").read_text(encoding="utf-8"))
    assert [r["mode"] for r in doc["runs"]] == [c[0] for c in calls]
    # the round of each run, and one batch for the command: the xyz run's quiet run is known
    assert [r["round"] for r in doc["runs"]] == [c[1] for c in calls]
    assert len({r["batch"] for r in doc["runs"]}) == 1
    assert doc["travel"]["met"] is True                  # in process, with every command
    assert realtime.RUNS == 5
    # all modes: the stage of three joints right after the one joint it is set against
    assert realtime.MODES[:2] == ("quiet", "xyz") and "xyz_hog" in realtime.MODES


def test_the_hog_is_busy_and_ends_by_itself():
    from bench import realtime
    proc = subprocess.run([sys.executable, "-c", realtime.HOG.format(limit=0.3)], timeout=30)
    assert proc.returncode == 0


def test_the_identification_bench_reads_steal_the_written_file_and_the_old_grid(tmp_path):
    from types import SimpleNamespace

    import numpy as np

    from bench import identify_clock as ic
    from bench import identify_realtime as ir
    from piezo_control.core.law import Gains
    from piezo_control.identification.fit import FitResult
    from piezo_control.identification.model import NAMES, Model
    from piezo_control.identification.write import yaml_text
    # steal: 50 of the 1000 ticks of CPU time between the two snapshots
    a = {"t": 0.0, "cpu": [100, 0, 50, 800, 0, 0, 0, 50], "load": [1.0, 1.0, 1.0]}
    b = {"t": 2.0, "cpu": [200, 0, 100, 1600, 0, 0, 0, 100], "load": [2.0, 1.0, 1.0]}
    assert ic.host_over(a, b) == {"steal": 0.05, "load_before": 1.0, "load_after": 2.0,
                                  "seconds": 2.0}
    # the values and intervals of the file identify writes, read back from its header
    mdl = Model(0.105, 3000.0, 2e6, 0.3, 0.03, 0.0, 2.0)
    val = {n: getattr(mdl, n) for n in NAMES}
    r = FitResult(mdl, {n: 0.99 * v for n, v in val.items()},
                  {n: 1.02 * v for n, v in val.items()},
                  {n: True for n in NAMES}, 1e-9, 0.01, 1.0, 1000, 2500.0, 0.0, np.zeros(1))
    path = tmp_path / "id.yaml"
    path.write_text(yaml_text(r, Gains(), "test"))
    vals, ci, ctrl = ir.written(str(path))
    assert vals["m"] == 0.105 and ci["k"] == (1.98e6, 2.04e6) and ctrl["k_hat"] == 2e6
    assert ci["a"] == pytest.approx((0.297, 0.306))
    # the old grid: command 1 (written 0.75 T late) held from instant 2, where command 2 (0.25
    # T late) holds already; the dead time the median of 0.1, -0.25 and 0.25 T
    T = ic.T_NS
    rec = SimpleNamespace(stamps=[0, T, 2 * T], effect=[T // 10, T + 3 * T // 4, 2 * T + T // 4],
                          x=[1.0, 2.0, 3.0], v=[10.0, 20.0, 30.0])
    t, v, x, dead = ic.before(rec)
    assert list(v) == [10.0, 10.0, 30.0] and list(x) == [1.0, 2.0, 3.0]
    assert dead == pytest.approx(0.1 * T * 1e-9)
    # the starved clock is a seeded function of the ticks: the same plan twice
    s1, s2 = ic.Starvation(3, **ic.STARVED), ic.Starvation(3, **ic.STARVED)
    plan = [s1(k * T) for k in range(20000)]
    assert plan == [s2(k * T) for k in range(20000)] and min(plan) >= 0
    assert 0.004 < np.mean(np.array(plan) > 0.5e6) < 0.05      # late ticks and bursts
    assert 40e3 < np.median(plan) < 80e3                       # the jitter's median, 60 us


# --- bench.realtime's xyz mode: the whole stage in one loop ------------------------------------

def _joint(t_ns, e, v, x_d=0.0):
    """A joint's samples as ``load_joints`` gives them: the error ``e`` hand-placed."""
    from types import SimpleNamespace

    import numpy as np
    t_ns = np.asarray(t_ns, dtype=np.int64)
    x_d = np.full(len(t_ns), x_d)
    return SimpleNamespace(t_ns=t_ns, t=(t_ns - t_ns[0]) * 1e-9, x=x_d + np.asarray(e),
                           x_d=x_d, x_d_dot=np.asarray(v), x_d_ddot=np.zeros(len(t_ns)),
                           x_source="ground_truth")


def test_the_xyz_figures_are_computed_as_defined():
    import numpy as np

    from bench import realtime, realtime_xyz
    from piezo_control.realtime.handover import ENABLED, SAFE_STATE, sample_fields
    from piezo_sim.core.loop import Config
    cfg = Config.from_yaml(os.path.join(REPO, "config", "paper.yaml"))
    # a dwell of 10 samples, a move of 1000, a dwell of 10 (as the loop figures' test)
    n_move, T = 1000, 400_000
    n = 10 + n_move + 10
    t_ns = 10**18 + T * np.arange(n)
    v = [0.0] * 10 + [1e-3] * n_move + [0.0] * 10
    ex, ey, ez = np.zeros(n), np.zeros(n), np.zeros(n)
    ex[10:10 + n_move] = 1e-9 * np.arange(n_move)       # x: 0 .. 999 nm in motion
    ex[-1] = 5e-9                                       # at rest (the dwell's second half)
    ey[10:10 + n_move] = 2e-9                           # y: 2 nm in motion, 7 nm at rest
    ey[-1] = 7e-9
    ez[500] = -1.5e-6                                   # z: one excursion in motion
    datas = {"x": _joint(t_ns, ex, v, 5e-6), "y": _joint(t_ns, ey, v, 5e-6),
             "z": _joint(t_ns, ez, v, 15e-6)}
    cols = sample_fields(realtime.JOINTS)
    col = {c: i for i, c in enumerate(cols)}
    # the ticks: 5 before the first sample and 5 after the end, both late, are not the run's
    stamps = np.concatenate([t_ns[0] - T * np.arange(5, 0, -1), t_ns, t_ns[-1] + T * np.arange(
        1, 6)])
    rows = np.zeros((len(stamps), len(cols)))
    rows[:, col["sec"]], rows[:, col["nanosec"]] = stamps // 10**9, stamps % 10**9
    rows[:, col["late_us"]] = 20.0
    rows[:5, col["late_us"]] = rows[-5:, col["late_us"]] = 5000.0
    rows[[100, 300, 700], col["late_us"]] = 401.0         # 3 ticks more than a period late
    rows[:, col["work_us"]] = 50.0
    for j in realtime.JOINTS:
        rows[:, col[f"{j}.flags"]] = ENABLED
    rows[100:110, col["x.flags"]] = rows[200, col["x.flags"]] = SAFE_STATE | ENABLED
    rows[400, col["y.flags"]] = SAFE_STATE | ENABLED
    fig = realtime_xyz.xyz_figures(datas, rows, cols, cfg, xy_start_ns=int(t_ns[10]),
                                   end_ns=int(t_ns[-1]))
    je = fig["joint_errors"]
    assert je["x"]["max_motion_um"] == pytest.approx(0.999)
    assert je["y"]["max_motion_um"] == pytest.approx(0.002)
    assert je["z"]["max_motion_um"] == pytest.approx(1.5)
    assert [je[j]["max_rest_um"] for j in "xyz"] == pytest.approx([0.005, 0.007, 0.0])
    # each axis: the worst joint's figure
    assert fig["errors"]["max_motion_um"] == pytest.approx(1.5) and fig["worst_joint"] == "z"
    assert fig["errors"]["max_rest_um"] == pytest.approx(0.007)
    assert fig["errors"]["rms_motion_um"] == pytest.approx(je["x"]["rms_motion_um"])
    # the XY path from the move's start: hypot(i nm, 2 nm) for i = 0..999, then the dwell,
    # 0 but its last, hypot(5, 7) nm; z is no part of it
    assert fig["xy"]["samples"] == n_move + 10
    assert fig["xy"]["max_xy_error_um"] == pytest.approx(math.hypot(999, 2) * 1e-3)
    sum_sq = 999 * 1000 * 1999 / 6 + 4 * n_move + 5 ** 2 + 7 ** 2       # nm^2
    assert fig["xy"]["rms_xy_error_um"] == pytest.approx(math.sqrt(sum_sq / (n_move + 10)) * 1e-3)
    # the ticks of the run only: 3 of its 1020 late, every grid point sampled
    tm = fig["timing"]
    assert tm["ticks"] == n and tm["late_over_period"] == pytest.approx(3 / n)
    assert tm["grid_sampled"] == 1.0 and tm["late_max_us"] == 401.0
    assert fig["safe_entries_in_rows"] == 2 and fig["span_ns"] == [t_ns[0], t_ns[-1]]
    # the goals read the same figures
    from bench import goals
    r = dict(fig, mode="xyz")
    assert goals.FIGURES["xy_max_um"][1](r) == fig["xy"]["max_xy_error_um"]
    assert goals.FIGURES["within"][1](r) == pytest.approx(1 - 3 / n)


def _xyz(mode="xyz", steal=0.0, other=0.1, xy_max=0.8, motion=0.9, rest=0.05, cpu=100.0,
         rnd=0, batch="b1", ok=True):
    """A run of bench.realtime's xyz mode as its JSON holds it."""
    r = _run(mode, steal, other, motion, ok=ok)
    r["errors"]["max_rest_um"] = rest
    r.update(xy={"max_xy_error_um": xy_max, "rms_xy_error_um": 0.15}, cpu_loop_thread_us=cpu,
             round=rnd, batch=batch)
    return r


def test_the_xyz_goals_are_judged_per_host_and_the_cpu_against_the_quiet_run_of_its_round():
    from bench import goals

    def quiet(cpu, rnd, batch="b1", other=0.1):
        return dict(_run(other=other), cpu_loop_thread_us=cpu, round=rnd, batch=batch)
    doc = {"runs": [quiet(60.0, 0), _xyz(xy_max=0.7, cpu=105.0, rnd=0),
                    quiet(50.0, 1), _xyz(xy_max=0.9, cpu=110.0, rnd=1),      # ratio 2.2
                    quiet(55.0, 2, other=2.0), _xyz(xy_max=3.0, cpu=99.0, rnd=2, other=2.0),
                    _xyz("xyz_hog", other=1.1, motion=1.4, rest=0.08),       # the hog's host
                    _xyz("xyz_hog", other=1.1, motion=1.2, rest=0.12),
                    _xyz(cpu=90.0, rnd=0, batch="b0")]}      # another command: no pair
    assert [goals.condition(r) for r in doc["runs"][6:8]] == ["hog", "hog"]
    judged = {g["goal"]: g for g in goals.realtime_loop(doc)}
    xy = judged["quiet host, 3 joints in one loop: XY path max error <= 1 um"]
    assert xy["met"] is True and xy["runs"] == 3                 # 0.7, 0.9 and b0's 0.8
    assert xy["detail"].startswith("median 0.800 um, worst 0.900 um (3 run(s)); not judged: "
                                   "1 run(s) with host loaded")
    rest = judged["steal >= 2 % or one CPU hog, 3 joints in one loop: each axis's max error "
                  "at rest <= 0.1 um"]
    assert rest["met"] is False and rest["runs"] == 2 and "worst 0.1200 um" in rest["detail"]
    motion = judged["steal >= 2 % or one CPU hog, 3 joints in one loop: each axis's max error "
                    "in motion <= 1.5 um"]
    assert motion["met"] is True
    # one joint's goals do not take the xyz runs
    assert judged["quiet host: max error in motion <= 1 um"]["runs"] == 2
    # CPU: 105 / 60 = 1.75 and 110 / 50 = 2.2 judged; the loaded round said, not judged
    assert [p["ratio"] for p in goals.cpu_pairs(doc)] == pytest.approx([1.75, 2.2, 99 / 55])
    cpu = judged[goals.CPU_GOAL]
    assert cpu["met"] is False and cpu["runs"] == 2
    assert cpu["detail"] == ("median 1.98, worst 2.20 (2 pair(s), 3 joints / 1 joint: 105 / 60 "
                             "us, 110 / 50 us); not judged: 1.80 (hosts loaded / loaded)")
    doc["runs"][3]["cpu_loop_thread_us"] = 95.0                  # 1.9: met
    assert {g["goal"]: g for g in goals.realtime_loop(doc)}[goals.CPU_GOAL]["met"] is True
    alone = goals.cpu_goal({"runs": [_xyz()]})
    assert alone["met"] is None and "run both" in alone["detail"]


def test_out_of_travel_setpoints_are_refused_in_process_and_the_stage_stays_bit_for_bit():
    from bench import goals, realtime_xyz
    t = realtime_xyz.travel_check()
    assert t["met"] and len(t["refused"]) == 3 and t["refused_without"] == 0
    assert [r["reason"] for r in t["refused"]] == ["beyond the travel limits"] * 3
    assert "x = 30 m above position_max = 4.5e-05 m" in t["refused"][1]["detail"]
    assert "joint 'z'" in t["refused"][2]["detail"]         # x and y in travel: refused whole
    assert t["moved_um"] == {"x": 0.0, "y": 0.0, "z": 0.0} and t["voltage_difference_v"] == 0.0
    assert 0.0 < max(t["hold_range_um"].values()) < 0.1     # the hold's own noise, not zero
    g = goals.travel({"travel": t})[0]
    assert g["met"] is True and "3 of 3 refused" in g["detail"]
    assert goals.travel({"travel": dict(t, met=False, refused=t["refused"][:2])})[0]["met"] \
        is False
    assert goals.travel({})[0]["met"] is None


def test_the_xyz_runs_render_with_each_joint_and_the_cpu_ratio():
    from bench import realtime_md
    x = _xyz(cpu=105.0)
    x.update(duration_s=8.0, load_before=[1.0] * 3, load_after=[1.2] * 3, skipped_deadlines=0,
             joints=["x", "y", "z"], joint_errors={j: {"max_motion_um": m, "max_rest_um": 0.01}
                                                   for j, m in zip("xyz", (0.3, 0.9, 0.2))})
    x["errors"]["samples"] = 20000
    x["timing"].update(grid_sampled=0.999)
    q = dict(_run(), cpu_loop_thread_us=60.0, round=0, batch="b1", duration_s=8.0,
             load_before=[1.0] * 3, load_after=[1.2] * 3, skipped_deadlines=0,
             cpu_process_us=90.0, safe_state_entries=0)
    q["errors"]["samples"] = 20000
    q["timing"].update(late_p50_us=20.0, late_p99_us=100.0, grid_sampled=0.999)
    md = realtime_md.markdown({"runs": [q, x], "travel": None})
    assert len([ln for ln in md.splitlines() if ln.startswith("| quiet | 8 |")]) == 1
    row = [ln for ln in md.splitlines() if ln.startswith("| xyz | 8 |")]
    assert len(row) == 1
    assert ("| 0.800 / 0.150 | 0.300 / 0.900 / 0.200 | 0.0100 / 0.0100 / 0.0100 | 99.90 % | "
            "99.90 % | 0 | 105 / 60 (1.75) | 0 |") in row[0]


def test_a_run_sent_in_blocks_is_analysed_from_its_first_block():
    # a long run's trajectory comes in blocks of cycles, each sent before the previous ends: the
    # analysis starts at the first block, not the last (a 5-minute run is not its last minute);
    # an earlier trajectory the run did not continue is left out
    from bench.replay import run_start_ns
    from piezo_control.core.joint_trajectory import JointTrajectory, Point
    s = 1_000_000_000
    old = JointTrajectory(1 * s, [Point(0, 0.0), Point(s, 1e-6)])           # ends at 2 s
    blocks = [JointTrajectory(k * 60 * s + 5 * s, [Point(0, 0.0), Point(60 * s, 1e-6)])
              for k in range(5)]                                          # 5 s, 65 s, ... 245 s
    assert run_start_ns([old] + blocks) == 5 * s
    assert run_start_ns(blocks[-1:]) == 245 * s
    gap = [blocks[0], JointTrajectory(70 * s, [Point(0, 0.0), Point(s, 0.0)]), blocks[2]]
    assert run_start_ns(gap) == 125 * s                 # 70 s + 1 s ends before 125 s
    # a ~/restart inside the last trajectory's span is a new run, not a block: the trajectory
    # publisher's last ~/origin bounds the chain
    restarted = [blocks[0], JointTrajectory(30 * s, [Point(0, 0.0), Point(60 * s, 1e-6)])]
    assert run_start_ns(restarted) == 5 * s                 # by the spans alone: a block
    assert run_start_ns(restarted, origin_ns=30 * s) == 30 * s
    assert run_start_ns([old] + blocks, origin_ns=5 * s) == 5 * s   # blocks share the origin

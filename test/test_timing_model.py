"""The timing model the tuners judge gains by (piezo_control.realtime.timing): its quantile
table by hand, its seeded per-deadline draws, the files it reads, and its runs through the real
loop -- on time they are the lockstep run, the starvation cells cut short are the starvation
table's."""

import json
import math

import numpy as np
import pytest

from piezo_control.realtime import timing
from piezo_control.realtime.clock import IdealClock
from piezo_control.realtime.starvation import Burst

US = 1e-6
T_NS = 400_000


def test_between_two_quantiles_the_value_is_linear_in_log_one_minus_p():
    q = timing.Quantiles(((0.5, 30 * US), (0.99, 100 * US)))
    assert q.points[0] == (0.0, 0.0)                      # from (0, 0)
    v = q.value(np.array([0.0, 0.25, 0.5, 0.9, 0.99, 0.999]))
    # u = 0.25: ln(0.75) / ln(0.5) = 0.41504 of the way to 30 us
    assert v[1] == pytest.approx(30 * US * math.log(0.75) / math.log(0.5), rel=1e-12)
    assert v[1] == pytest.approx(12.451 * US, rel=1e-4)
    # u = 0.9: ln(0.1 / 0.5) / ln(0.01 / 0.5) = 0.41140 of the way from 30 to 100 us
    assert v[3] == pytest.approx((30 + 70 * math.log(0.2) / math.log(0.02)) * US, rel=1e-12)
    assert v[3] == pytest.approx(58.798 * US, rel=1e-4)
    assert list(v[[0, 2, 4]]) == pytest.approx([0.0, 30 * US, 100 * US], rel=1e-12)
    assert v[5] == 100 * US                               # the last point caps every draw


def test_a_point_below_a_lower_quantile_is_left_out_and_bad_ones_refused():
    # a p99 of 95 us where 1.45 % of the ticks were more than 400 us late: p99 is left out
    q = timing.Quantiles(((0.5, 30 * US), (0.9855, 400 * US), (0.99, 95 * US)))
    assert q.points == ((0.0, 0.0), (0.5, 30 * US), (0.9855, 400 * US))
    assert q.share_above(400 * US) == 0.0            # the cap: nothing beyond the last point
    for bad in (((1.0, 1e-3),), ((0.5, -1e-6),), ((0.5, math.nan),)):
        with pytest.raises(ValueError, match="quantile point"):
            timing.Quantiles(bad)
    with pytest.raises(ValueError):
        timing.Quantiles(())


def test_the_figures_of_a_run_place_the_late_share_at_a_period_and_the_max_at_one_per_run():
    m = timing.from_figures(late_p50_us=30, late_p99_us=100, late_p999_us=800, late_max_us=4000,
                            late_over_period=0.002, ticks=100_000, work_p50_us=50,
                            work_p99_us=90)
    flat = [v for point in m.lateness.points for v in point]
    assert flat == pytest.approx([0.0, 0.0, 0.5, 30 * US, 0.99, 100 * US, 0.998, 400 * US,
                                  0.999, 800 * US, 0.99999, 4000 * US])
    s = m.summary()
    assert (s["late_p50_us"], s["late_p99_us"], s["late_p999_us"], s["late_max_us"]) == \
        pytest.approx((30, 100, 800, 4000))
    assert s["late_over_period"] == pytest.approx(0.002, abs=2e-5)
    assert (s["work_p50_us"], s["work_p99_us"]) == pytest.approx((50, 90))


def test_quiet_is_section_9s_quiet_runs_and_the_default_the_busy_host_on_them():
    # the quiet host's runs of section 9, kept apart from its latest results (which may be a
    # loaded host's)
    with open("bench/results/timing_quiet.json", encoding="utf-8") as fh:
        runs = [r for r in json.load(fh)["runs"] if r.get("timing")]
    quiet = [r["timing"] for r in runs if r["mode"] == "quiet"]
    s = timing.QUIET.summary()
    for key in ("late_p50_us", "late_p99_us", "late_p999_us", "late_max_us", "work_p50_us",
                "work_p99_us"):
        assert s[key] == pytest.approx(max(t[key] for t in quiet), abs=0.05), key
    assert s["late_over_period"] == pytest.approx(max(t["late_over_period"] for t in quiet),
                                                  abs=2e-5)
    d = timing.DEFAULT.summary()
    # 1.45 % late, the worst 12.5 ms, p99.9 1.8 ms; on time as quiet: p50 29.1 us at
    # p = 0.5 (1 - 0.0145) / (1 - 0.00157) = 0.49353, so the median a little above it
    assert d["late_over_period"] == pytest.approx(0.0145, abs=2e-5)
    assert (d["late_p999_us"], d["late_max_us"]) == pytest.approx((1800.0, 12500.0))
    assert 29.1 < d["late_p50_us"] < 29.6 and timing.DEFAULT.work == timing.QUIET.work
    # 1.8 ms at p99.9 makes the model sample the run's 97.1 % of the grid: a tick late by L
    # skips floor(L / T) deadlines
    u = (np.arange(2_000_000) + 0.5) / 2_000_000
    skips = np.floor(timing.DEFAULT.lateness.value(u) / 400e-6).mean()
    assert 1.0 / (1.0 + skips) == pytest.approx(0.971, abs=5e-4)


def test_draws_are_per_deadline_seeded_and_the_sum_of_lateness_and_work():
    m = timing.TimingModel(timing.Quantiles(samples=(10 * US, 20 * US)),
                           timing.Quantiles(samples=(1 * US, 3 * US)))
    d = m.draws_s(1000, seed=4)
    rng = np.random.default_rng(4)
    u_late, u_work = rng.random(1000), rng.random(1000)
    expect = np.where(u_late < 0.5, 10 * US, 20 * US) + np.where(u_work < 0.5, 1 * US, 3 * US)
    assert np.array_equal(d, expect)
    assert np.array_equal(m.draws_s(1000, seed=4), d)
    assert not np.array_equal(m.draws_s(1000, seed=5), d)
    assert set(np.round(d / US).astype(int)) == {11, 13, 21, 23}


def test_the_hook_makes_each_deadline_late_by_its_own_draw_whichever_were_skipped():
    m = timing.TimingModel(timing.Quantiles(((0.5, 100 * US), (0.9, 300 * US))))   # < T
    draws = np.rint(m.draws_s(50, seed=2) * 1e9).astype(np.int64)

    def wakes(deadlines):
        clock = IdealClock(0)
        hook = m.hook(T_NS, 50, seed=2)
        hook.clock = clock
        clock.on_sleep = hook
        out = []
        for k in deadlines:
            clock.sleep_until(k * T_NS)
            out.append(clock.now_ns() - k * T_NS)
        return out
    assert wakes(range(10)) == list(draws[:10])
    assert wakes([0, 3, 7]) == [draws[0], draws[3], draws[7]]   # the same luck for every loop


def test_inside_a_burst_a_deadline_takes_the_bursts_uniform_draw():
    m = timing.TimingModel(timing.Quantiles(samples=(7 * US,)))   # 7 us at every tick
    hook = m.hook(T_NS, 100, seed=3, bursts=[Burst(0.004, 0.002, 1e-3, 4e-3)])

    class Clock:
        def stall(self, ns):
            self.ns = ns
    hook.clock = Clock()
    u = np.random.default_rng([3, 1]).random(100)
    got = []
    for k in range(20):
        hook.clock.ns = None
        hook(k * T_NS)
        got.append(hook.clock.ns)
    # deadlines 10 .. 14 (4 ms .. 6 ms): 1 ms + 3 ms u_k, the others 7 us
    assert got[10:15] == [int(1e6 + 3e6 * u[k]) for k in range(10, 15)]
    assert all(1e6 <= v <= 4e6 for v in got[10:15])
    assert got[:10] + got[15:] == [7000] * 15


def test_a_model_is_read_from_a_bench_result_a_figures_file_or_samples(tmp_path):
    run = {"mode": "quiet", "timing": {"late_p50_us": 29.0, "late_p99_us": 95.0,
                                       "late_p999_us": 750.0, "late_max_us": 2757.0,
                                       "late_over_period": 0.0016, "ticks": 149860,
                                       "work_p50_us": 59.0, "work_p99_us": 91.0}}
    p = tmp_path / "run.json"
    p.write_text(json.dumps(run))
    s = timing.load(str(p)).summary()
    assert (s["late_p50_us"], s["late_p999_us"], s["late_max_us"]) == \
        pytest.approx((29.0, 750.0, 2757.0))
    y = tmp_path / "host.yaml"
    y.write_text("late_p50_us: 40\nlate_over_period: 0.01\nlate_max_us: 5000\n")
    m = timing.load(str(y))
    assert m.summary()["late_over_period"] == pytest.approx(0.01, abs=1e-4)
    assert m.work.cap == 0.0
    raw = tmp_path / "raw.json"
    raw.write_text(json.dumps({"lateness_us": [10, 20, 30, 4000], "work_us": [50]}))
    m = timing.load(str(raw))
    assert m.lateness.cap == pytest.approx(4000 * US) and m.work.cap == pytest.approx(50 * US)


@pytest.mark.parametrize("text, says", [
    ("{}", "late_p50_us"), ("late_p50_us: -1\n", "late_p50_us=-1"),
    ("late_p50_us: 10\nlate_over_period: 1.5\n", "a share"), ("[1, 2]", "a mapping"),
    ('{"lateness_us": []}', "non-empty"), ("late_p50_us: [\n", "neither JSON nor YAML"),
])
def test_a_bad_model_file_is_one_line_naming_the_file(tmp_path, text, says):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ValueError, match=says) as e:
        timing.load(str(p))
    assert str(p) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ValueError, match="No such file"):
        timing.load(str(tmp_path / "missing.yaml"))


# --- runs through the real loop -----------------------------------------------------------------

@pytest.fixture(scope="module")
def paper():
    from bench import starvation as bs
    from piezo_control.core.schemas import TRAJECTORY
    from piezo_control.interfaces.params_files import load_schema_values
    from piezo_control.realtime import driver
    from piezo_sim.core.schema import PLANT
    return (bs.controller_values(None),
            TRAJECTORY.build(load_schema_values(TRAJECTORY, bs.PAPER, "")),
            load_schema_values(PLANT, bs.PAPER, ""), driver.load("sim"))


def test_on_time_the_timed_run_is_the_lockstep_run_bit_for_bit(paper):
    cv, tr, pv, f = paper
    on_time = timing.TimingModel(timing.Quantiles(((0.5, 0.0),)))
    (m,) = timing.timed_runs(cv, tr, on_time, seeds=(1,), driver_values=pv, factory=f)
    from bench.common import Candidate, evaluate
    from piezo_control.core.law import Gains
    from piezo_sim.core.plant import StageParams
    lock = evaluate(StageParams(), Candidate("paper", "law", Gains()))
    assert m["max_abs_error_motion_m"] == lock["max_abs_error_motion_m"]   # 0.449 um
    assert round(m["max_abs_error_motion_m"] * 1e6, 3) == 0.449
    assert m["rms_error_motion_m"] == lock["rms_error_motion_m"]
    assert m["late_ticks"] == 0 and m["saturated_samples"] == 0


def test_the_default_model_makes_late_ticks_and_a_run_is_a_function_of_its_seed(paper):
    cv, tr, pv, f = paper
    a = timing.timed_runs(cv, tr, timing.DEFAULT, seeds=(1, 2), driver_values=pv, factory=f)
    b = timing.timed_runs(cv, tr, timing.DEFAULT, seeds=(1, 2), driver_values=pv, factory=f)
    assert a == b
    assert all(m["late_ticks"] > 10 for m in a)          # 1.45 % of ~1500 ticks
    assert a[0]["max_abs_error_motion_m"] != a[1]["max_abs_error_motion_m"]
    # stop_above: the first run already worse, the second not run
    assert len(timing.timed_runs(cv, tr, timing.DEFAULT, seeds=(1, 2), driver_values=pv,
                                 factory=f, stop_above=1e-9)) == 1


def test_the_starvation_cells_cut_short_are_the_starvation_table(paper):
    from piezo_control.realtime import starvation as sv
    cv, tr, pv, f = paper
    full = sv.table(cv, tr, driver_values=pv)
    cut = timing.starvation_cells(cv, tr, driver_values=pv, factory=f)
    for a, b in zip(full, cut):
        assert (a["where"], a["burst"]) == (b["where"], b["burst"])
        assert a["loop_seeds_m"] == b["loop_seeds_m"] and a["oracle_seeds_m"] == b["oracle_seeds_m"]
        assert b["met"] == (b["loop_m"] <= timing.starvation_goal_m(b["where"], b["oracle_m"]))
    assert timing.starvation_goal_m("motion", 0.5e-6) == 1e-6
    assert timing.starvation_goal_m("motion", 2e-6) == pytest.approx(2.4e-6)
    assert timing.starvation_goal_m("rest", 5e-6) == 0.1e-6


def test_the_delay_margin_is_twice_the_median_lateness_and_work():
    # DEFAULT's median lateness: between (0.49353, 29.1 us) and (0.97719, 95.5 us), linear in
    # log(1 - p): 29.1 + 66.4 ln(0.5 / 0.50647) / ln(0.02281 / 0.50647) = 29.376 us; work 59.3
    r = (1 - 0.0145) / (1 - 0.00157)
    frac = math.log(0.5 / (1 - 0.5 * r)) / math.log((1 - 0.99 * r) / (1 - 0.5 * r))
    late = 29.1 + (95.5 - 29.1) * frac
    assert late == pytest.approx(29.376, abs=1e-3)
    assert timing.margin_delay_s(timing.DEFAULT) == pytest.approx(2 * (late + 59.3) * US,
                                                                 rel=1e-9)
    assert timing.margin_delay_s(timing.QUIET) == pytest.approx(2 * (29.1 + 59.3) * US)
    d = timing.constant_delay(177e-6)
    assert list(d.draws_s(5, seed=1)) == [177e-6] * 5

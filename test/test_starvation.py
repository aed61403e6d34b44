"""The loop under a starved host (piezo_control.realtime.starvation), in process and
deterministic: seeded bursts of late ticks (1-4 ms and 0.8-1.2 ms, 100 ms, in motion and at
rest) for the paper's gains, config/tuned_law.yaml and the gains identify wrote for the default
stage (config/identified_sim.yaml), each against the oracle that holds the unstalled run's
course. The goals: motion <= max(1 um, 1.2 x the oracle), rest <= 0.1 um. The same runs with the
late-tick rules off show that the rules, not the bursts' luck, meet them."""

import os

import numpy as np
import pytest
import yaml

from piezo_control.core.schemas import CONTROLLER, TRAJECTORY
from piezo_control.interfaces.params_files import load_schema_values
from piezo_control.realtime import starvation as sv
from piezo_sim.core.schema import PLANT

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, "config", "paper.yaml")
GAINS = {"paper": None, "tuned law": "config/tuned_law.yaml",
         "identified": "config/identified_sim.yaml"}


def setup(over: str | None, **extra):
    cv = load_schema_values(CONTROLLER, PAPER, "")
    if over:
        with open(os.path.join(ROOT, over)) as fh:
            doc = yaml.safe_load(fh)
        cv = CONTROLLER.validate({**cv, **doc["/**/robust_adaptive_controller"]["ros__parameters"]})
    cv = CONTROLLER.validate({**cv, **extra})
    return (cv, TRAJECTORY.build(load_schema_values(TRAJECTORY, PAPER, "")),
            load_schema_values(PLANT, PAPER, ""))


@pytest.fixture(scope="module", params=list(GAINS))
def table(request):
    cv, tr, pv = setup(GAINS[request.param])
    return request.param, sv.table(cv, tr, driver_values=pv)


def test_the_loop_meets_the_starvation_goals_for_each_set_of_gains(table):
    name, rows = table
    assert len(rows) == 4
    for r in rows:
        goal = max(1e-6, 1.2 * r["oracle_m"]) if r["where"] == "motion" else 0.1e-6
        assert r["loop_m"] <= goal, (name, r)


def test_a_stage_that_follows_the_course_keeps_every_burst_in_motion_within_1_um():
    # the sim's buffered output (course_horizon 10 ms): the stage follows the law's course
    # while the loop is late; 1-4 ms bursts in motion cost 0.77 / 0.87 / 0.83 um (paper, tuned
    # law, identified) where the held output costs 1.76 / 1.82 / 1.96 um
    for over in GAINS.values():
        cv, tr, pv = setup(over)
        b = sv.Burst(0.10, sv.DURATION_S, 1e-3, 4e-3)
        got = sv.cell(cv, tr, b, driver_values={**pv, "course_horizon": 0.01})
        assert got["loop_m"] <= 1e-6, (over, got)


def test_without_the_late_tick_rules_the_same_bursts_miss_the_goals():
    # the paper's gains as printed, on the same seeds: 1-4 ms bursts at rest grow into a 2 um
    # oscillation (the error terms held over several periods overshoot), 20x the goal
    cv, tr, pv = setup(None, late_tick_rules=False)
    b = sv.Burst(0.20, sv.DURATION_S, 1e-3, 4e-3)
    assert sv.cell(cv, tr, b, driver_values=pv)["loop_m"] > 1e-6


def test_the_oracle_on_time_is_the_unstalled_run_and_a_run_is_a_function_of_its_seeds():
    cv, tr, pv = setup(None)
    ref = sv.run(cv, tr, driver_values=pv, duration_s=0.2)
    t, x = sv.oracle(ref, ref.ticks_ns, tr, driver_values=pv)
    n = len(t)
    assert np.array_equal(t, ref.ticks_ns) and n == len(ref.rows)
    assert np.array_equal(x, ref.rows[:, sv._COL["x_true"]])
    late = sv.Lateness([sv.Burst(0.05, 0.05, 1e-3, 4e-3)], seed=7)
    a = sv.run(cv, tr, driver_values=pv, lateness=late, duration_s=0.2)
    b = sv.run(cv, tr, driver_values=pv, duration_s=0.2,
               lateness=sv.Lateness([sv.Burst(0.05, 0.05, 1e-3, 4e-3)], seed=7))
    assert np.array_equal(a.rows, b.rows, equal_nan=True)
    gaps = np.diff(a.ticks_ns)
    assert gaps.max() > 4 * ref.period_ns and a.loop.late_ticks > 0
    assert a.loop.late_ticks == np.count_nonzero(a.rows[:, sv._COL["late_us"]] > 400.0)

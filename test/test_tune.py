"""bench.tune judges every candidate under the timing model as well as in lockstep, and the
committed tuned files say what the procedure measured of their gains: their header lines are
made again here from the files' own gains (the search itself takes minutes: `python -m bench
--no-ros` repeats it and says whether it reproduces them)."""

import math
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from bench import common, tune  # noqa: E402
from bench.__main__ import _point_of  # noqa: E402
from piezo_control.core.law import Gains  # noqa: E402
from piezo_control.realtime import timing  # noqa: E402

FILES = {"law": (common.TUNED_LAW_YAML, common.load_tuned_law),
         "law_proof": (common.TUNED_LAW_PROOF_YAML, common.load_tuned_law)}


@pytest.mark.parametrize("which", list(FILES))
def test_a_committed_tuned_file_states_what_the_procedure_measures_of_its_gains(which):
    path, load = FILES[which]
    x = _point_of(which, load(path))
    t = tune.Tuner(which)
    nom = t.nominal(x)
    ok, worst, why = t.feasible(x)
    assert nom["ok"] and ok, why or nom["why"]
    lines = tune.figure_lines({"nominal_metrics": nom["metrics"], "worst_margin_ratio": worst,
                               "timing": t.timing_text(), "timed": nom["timed"],
                               "starvation": t.starvation})
    with open(path, encoding="utf-8") as fh:
        text = fh.read().splitlines()
    for line in lines:
        assert line in text, line
    assert "Timing model: this machine, busy (timing.DEFAULT)" in "\n".join(text)


def test_the_objective_is_the_worst_of_lockstep_and_the_timed_runs():
    x = _point_of("law", Gains())
    lock = tune.Tuner("law", timing_model=None).nominal(x)
    timed = tune.Tuner("law").nominal(x)
    assert lock["J"] == lock["J_lockstep"] == timed["J_lockstep"]
    assert round(lock["J"] * 1e6, 3) == 0.449                       # the paper's figure
    assert "timed" not in lock and len(timed["timed"]["late_ticks"]) == len(timing.SEEDS)
    assert timed["J"] == timed["timed"]["max_m"] > lock["J"]        # late ticks cost error
    # an on-time host: the timed runs are the lockstep run, so the objective is too
    on_time = timing.TimingModel(timing.Quantiles(samples=(0.0,)))
    same = tune.Tuner("law", timing_model=on_time, seeds=(1,)).nominal(x)
    assert same["J"] == lock["J"] and same["timed"]["late_ticks"] == [0]


def test_gains_tuned_in_lockstep_alone_are_refused_under_the_busy_host():
    # the PID config/tuned_pid.yaml held when it was tuned in lockstep alone (2026-12-15): the
    # best there, it rings with the busy host's late ticks
    x = {"p": 7.09e6, "i": 3.96e10, "d": 85.8, "velocity_estimator": "filtered_difference",
         "velocity_cutoff_hz": 777.0}
    lock = tune.Tuner("pid", timing_model=None).nominal(x)
    busy = tune.Tuner("pid").nominal(x)
    assert lock["ok"] and lock["J"] < 0.1e-6
    assert not busy["ok"] and busy["J"] == math.inf
    assert busy["why"].endswith("under the timing model (seed 1)")


def test_a_set_tuned_to_the_models_delay_has_no_delay_margin():
    # the first timing-tuned law (no delay margin yet): stable at the model's median delay of
    # 89 us, ringing at rest at 120 us (0.3 T) on the real clock; the paper's gains hold at
    # twice the median (177 us)
    edge = {"k_p": 313000.0, "k_v": 20.0, "k_s": 4.23, "K_inv0": 6030000.0, "K_inv1": 102000.0,
            "K_inv2": 7740000.0, "K_inv3": 6200000.0, "alpha": 0.00594, "boundary_layer": 0.917,
            "m_eq": 0.0109, "d": 22.0, "velocity_estimator": "backward_difference",
            "velocity_cutoff_hz": 50.5}
    t = tune.Tuner("law")
    nom = t.nominal(edge)
    assert nom["ok"]                                   # the nominal and timed runs pass ...
    ok, _, why = t._delay_margin(edge, nom["J_lockstep"], 0.0)
    assert not ok and why.startswith("no delay margin") and "177 us" in why   # ... not this
    paper = _point_of("law", Gains())
    assert t._delay_margin(paper, t.nominal(paper)["J_lockstep"], 0.0)[0]

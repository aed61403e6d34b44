"""The README's XYZ example end to end: a planner's three-joint trajectory on three lockstep axes,
each recorded and analysed, and its ``--help``."""

import os
import subprocess
import sys

import pytest

from conftest import ROOT
from piezo_control.core.metrics import PAPER_MAX_ERROR_MOTION_M, PAPER_MAX_ERROR_STEADY_M


def _tail(logs, name):
    path = os.path.join(logs, name.strip("/").replace("/", "_") + ".err")
    with open(path, encoding="utf-8", errors="replace") as fh:
        return fh.read()[-1500:]


def test_the_xyz_example_runs_every_axis_to_the_end_in_lockstep(ros_domain, tmp_path):
    from piezo_sim.examples import xyz
    # (the per-axis figures are analyze's, tested in test_analyze.py)
    res = xyz.run(os.path.join(ROOT, "config", "paper.yaml"), str(tmp_path / "xyz"),
                  figures=False)
    assert set(res["codes"]) == {f"/{a}/{n}" for a in "xyz"
                                 for n in ("plant", "controller", "recorder")} | {"/planner"}
    failed = {n: (c, _tail(res["logs"], n)) for n, c in res["codes"].items() if c != 0}
    assert failed == {}
    steps = round(xyz._duration() * 2500) + 1          # 0.1 s dwell + 7 legs of 50 ms + tail
    for a in "xyz":
        m = res["metrics"][a]
        assert m["samples"] == steps == 1126           # every sample of every axis recorded
        # a planner's cubic legs (the acceleration jumps at each corner) within the paper's
        # bounds of its quintic: during motion and at rest
        assert m["max_abs_error_motion_m"] < PAPER_MAX_ERROR_MOTION_M
        assert m["max_abs_error_steady_m"] < PAPER_MAX_ERROR_STEADY_M
        assert os.path.isfile(tmp_path / "xyz" / f"{a}_analysis" / "metrics.json")
    assert res["xy"]["samples"] == steps - 250         # from the end of the 0.1 s dwell on
    assert res["xy"]["max_xy_error_um"] < 0.5
    assert os.path.getsize(res["xy_png"]) > 1000


def test_the_xyz_example_in_real_time_is_one_loop_of_three_joints_and_one_bag(ros_domain,
                                                                            tmp_path):
    from piezo_sim.examples import xyz
    res = xyz.run(os.path.join(ROOT, "config", "paper.yaml"), str(tmp_path / "xyz"),
                  realtime=True, figures=False)
    # one controller process (its loop drives x, y and z), one recorder, the planner
    assert set(res["codes"]) == {"/robust_adaptive_controller", "/recorder", "/planner"}
    failed = {n: (c, _tail(res["logs"], n)) for n, c in res["codes"].items() if c != 0}
    assert failed == {}
    assert os.listdir(tmp_path / "xyz" / "bag")                      # one bag
    # every joint analysed from the same ticks of the one loop, from the path's start on
    n = res["loop"]["ticks"]
    assert n >= 100 and [res["metrics"][a]["samples"] for a in "xyz"] == [n] * 3
    for a in "xyz":
        assert os.path.isfile(tmp_path / "xyz" / "analysis" / a / "metrics.json")
    assert 0 < res["xy"]["samples"] < n and os.path.getsize(res["xy_png"]) > 1000
    assert res["loop"]["late_ticks"] <= n and "loop_cpu_per_tick_us" in res["loop"]
    assert set(res["host"]) == {"steal_share", "idle_share", "load_1m"}


def test_the_example_prints_help():
    # (xyz_planner's --help is test_runtime's, with every node's)
    r = subprocess.run([sys.executable, "-m", "piezo_sim.examples.xyz", "--help"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT,
                       env=dict(os.environ, PYTHONPATH=ROOT))
    assert r.returncode == 0 and r.stdout.startswith("usage: "), r.stderr


def test_the_path_repeats_its_approach_square_and_retract_and_ends_where_it_started():
    from piezo_control.examples.path import LEG_S, SETTLE_S, cycle_s, square_path
    from piezo_sim.examples import xyz
    one, three = square_path(), square_path(3)
    assert len(one) == 8 and one[-1][0] == SETTLE_S + 6 * LEG_S     # the example unchanged
    assert three[:len(one)] == one and len(three) == 2 + 3 * 6
    assert three[-1] == (SETTLE_S + 18 * LEG_S, one[0][1])          # back at the start
    assert [p for _, p in three[8:14]] == [p for _, p in one[2:]]   # the next cycle
    times = [t for t, _ in three]
    assert all(b > a for a, b in zip(times, times[1:]))
    assert cycle_s() == pytest.approx(6 * LEG_S)
    assert xyz._duration(3) - xyz._duration() == pytest.approx(2 * cycle_s())

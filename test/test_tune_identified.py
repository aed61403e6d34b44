"""The gain search on a model (identification.tuning): the (32)/(34) bound and repair with
hand-checked numbers, the margin corners, and a feasible set found on fixed stages."""

import math

import numpy as np

import pytest

from piezo_control.core.stability import check_stability
from piezo_control.identification.model import Model
from piezo_control.identification.tuning import (START, START_PROOF, Tuner, alpha_bound,
                                                 drivable_k, margin_models, round_down,
                                                 to_gains)

FS = 2500.0
TAU = 1.0 / (2.0 * math.pi * 5000.0)
BOX = {"m": (0.05, 0.2), "b": (1000.0, 2000.0), "k": (1e6, 2e6)}
NOMINAL = Model(m=0.105, b=3000.0, k=2e6, a=0.3, beta=0.03, v_dc=2.0)
TINY = {"n_random": 2, "n_starts": 1, "factors": (), "max_sweeps": 1}


def point(model):
    return {n: (getattr(model, n),) * 2 for n in ("m", "b", "k")}


def test_alpha_bound_is_the_tighter_of_32a_and_34b_at_the_heavy_soft_corner():
    # m* = 0.2 - 0.02 = 0.18: (32a) 1e-6 sqrt((1e6 + 1e6) / 0.36) = 2.357e-3,
    # (34b) 1e-6 (100 + 1000) / 0.18 = 6.11e-3
    a = alpha_bound(1e6, 100.0, 0.02, BOX)
    assert a == pytest.approx(1e-6 * math.sqrt(2e6 / 0.36), rel=1e-12)
    assert a == pytest.approx(2.357e-3, rel=1e-3)
    # k_v small: (34b) binds, 1e-6 (1 + 1000) / 0.18 = 5.56e-3 < (32a) 1.67e-2 at k_p = 1e8
    assert alpha_bound(1e8, 1.0, 0.02, BOX) == pytest.approx(1e-6 * 1001.0 / 0.18, rel=1e-12)
    # no bound when m* <= 0 at the heavy corner; none at all for an unbounded mass
    assert alpha_bound(1e6, 100.0, 0.3, BOX) == math.inf
    assert alpha_bound(1e6, 100.0, 0.02, {**BOX, "m": (0.05, math.inf)}) == 0.0


@pytest.mark.parametrize("factor, holds", [(0.999, True), (1.001, False)])
def test_the_bound_separates_gains_that_meet_32_34_at_every_corner(factor, holds):
    a = alpha_bound(1e6, 100.0, 0.02, BOX)
    x = {**START_PROOF, "k_p": 1e6, "k_v": 100.0, "m_eq": 0.02, "alpha": a * factor}
    reports = [check_stability(to_gains(x), m, b, k) for m in BOX["m"] for b in BOX["b"]
               for k in BOX["k"]]
    assert all(r.ok for r in reports) is holds
    if not holds:   # only (32a), and only at the heavy, soft corner
        bad = [(r, c.label) for r in reports for c in r.failures()]
        assert [label[:5] for _, label in bad] == ["(32a)"] * 2   # b_low and b_high


def test_round_down_stays_below():
    assert round_down(2.3575e-3) == 2.35e-3
    assert round_down(2.3549e-3) == 2.35e-3
    assert round_down(9.9961e-3) == 9.99e-3
    assert round_down(1.0e-3) == 1.0e-3


def test_a_candidate_that_violates_32_is_refused_without_a_run():
    t = Tuner(NOMINAL, BOX, {}, fs=FS, tau=TAU, **TINY)
    x = t.clip_round(START_PROOF)
    bad = {**x, "alpha": 1.1 * alpha_bound(x["k_p"], x["k_v"], x["m_eq"], BOX)}
    assert not t.proof_holds(to_gains(bad))
    J, metrics = t.nominal(bad)
    assert J == math.inf and metrics is None and t.runs == 0


@pytest.mark.parametrize("start", [START, START_PROOF], ids=["paper", "proof"])
def test_a_start_point_satisfies_32_34_and_m_star_by_construction(start):
    heavy = {**BOX, "m": (0.025, 0.87)}       # a mass the data barely bound
    t = Tuner(NOMINAL, heavy, {"m": 4.9}, fs=FS, tau=TAU, **TINY)
    x = t.clip_round(start)
    assert x["alpha"] < alpha_bound(x["k_p"], x["k_v"], x["m_eq"], heavy)
    assert x["m_eq"] < heavy["m"][0]
    assert t.proof_holds(to_gains(x))


def test_the_stiff_margin_corner_is_held_to_what_the_amplifier_can_drive():
    # a = beta = 0: k = (0.95 * 120 - v_dc) / x_top = 112 V / 35 um
    assert drivable_k(Model(0.1, 3000.0, 2e6, v_dc=2.0), 35e-6, 120.0) == pytest.approx(3.2e6)
    # Bouc-Wen rise from rest: h(114 V) = 0.3 / 0.03 (1 - exp(-3.42)) = 9.673 V
    h = 10.0 * (1.0 - math.exp(-3.42))
    assert drivable_k(NOMINAL, 35e-6, 120.0) == pytest.approx((114.0 - h - 2.0) / 35e-6)
    corners = margin_models(NOMINAL, {}, k_drivable=2.2e6)
    assert sorted({c.k for c in corners}) == pytest.approx([1.4e6, 2.2e6])
    assert sorted({c.m for c in corners}) == pytest.approx([0.0735, 0.1365])
    # never below the model's own k; unclipped without a limit
    assert max(c.k for c in margin_models(NOMINAL, {}, k_drivable=1e6)) == 2e6
    assert max(c.k for c in margin_models(NOMINAL, {"k": 0.1})) == pytest.approx(2.8e6)


@pytest.mark.parametrize("model, box, rel", [
    (NOMINAL, point(NOMINAL), {}),
    # stiff: needs about 114 V at the top, so its +30 % k corner is beyond 120 V
    (Model(0.0594, 4100.0, 2.656e6, 0.418, 0.0168, 0.0, 0.14), None, {}),
    # identified with a mass the data barely bound (95 % interval 0.025 .. 0.87)
    (Model(0.147, 4180.0, 1.40e6, 0.3, 0.03, 0.0, 1.0),
     {"m": (0.0249, 0.874), "b": (3913.0, 4469.0), "k": (1.396e6, 1.41e6)},
     {"m": 4.93, "b": 0.069, "k": 0.005}),
], ids=["nominal", "stiff", "mass-undetermined"])
def test_the_search_finds_a_feasible_set(model, box, rel):
    box = box or point(model)
    t = Tuner(model, box, rel, fs=FS, tau=TAU, **TINY)
    res = t.search()
    assert res["ok"], res
    assert t.proof_holds(res["gains"]) and t.feasible(res["x"])
    # the worst of the lockstep run and three runs on the busy host of timing.DEFAULT (1.45 %
    # of the ticks late, up to 12.5 ms): the paper's gains there, 1.47 um
    assert 0.0 < res["objective_m"] < 3e-6


def test_no_starts_take_the_best_feasible_candidate_without_a_coordinate_search():
    box = point(NOMINAL)
    quick = Tuner(NOMINAL, box, {}, fs=FS, tau=TAU, n_random=2, n_starts=0).search()
    # TINY has no factors, so its coordinate search from the best feasible start moves nothing:
    # the same set and the same runs, although the quick search has the default factors
    still = Tuner(NOMINAL, box, {}, fs=FS, tau=TAU, **TINY).search()
    assert quick["ok"] and still["ok"]
    assert quick["x"] == still["x"] and quick["objective_m"] == still["objective_m"]
    assert quick["runs"] == still["runs"]


def test_an_unbounded_mass_interval_is_refused_not_capped():
    with pytest.raises(ValueError, match="m .* not bounded"):
        Tuner(NOMINAL, {**BOX, "m": (0.05, math.inf)}, {}, fs=FS, tau=TAU, **TINY)


def test_the_profile_interval_feeds_the_box_and_an_open_upper_end_is_refused():
    from types import SimpleNamespace
    from piezo_control.identification.tuning import uncertainty
    low = {"m": 0.027, "b": 2900.0, "k": 1.99e6}     # m open below: the stated floor
    high = {"m": 0.4, "b": 3100.0, "k": 2.01e6}
    fit = SimpleNamespace(model=NOMINAL, low=low, high=high, open_low={"m": True},
                          open_high={})
    box, rel = uncertainty(fit)
    assert box == {n: (low[n], high[n]) for n in ("m", "b", "k")}
    assert rel["m"] == pytest.approx(0.4 / 0.105 - 1)
    fit.open_high = {"m": True}
    box, _ = uncertainty(fit)
    assert box["m"] == (0.027, math.inf)
    with pytest.raises(ValueError, match="m .* not bounded"):
        Tuner(NOMINAL, box, rel, fs=FS, tau=TAU, **TINY)


# --- the model under the real loop, and the timing model in the search --------------------------

def test_a_piecewise_interval_is_the_ode_with_the_command_switched_inside_it():
    # eq. (2) without hysteresis, the amplifier's lag: m x'' + b x' + k x = u - v_dc,
    # tau u' = v - u, with v = 10 V until 123 us into the 400 us interval, then 50 V
    from scipy.integrate import solve_ivp
    from piezo_control.identification.model_driver import PiecewiseModelStage
    mdl = Model(m=0.105, b=3000.0, k=2e6, v_dc=2.0)
    st = PiecewiseModelStage(mdl, FS, TAU, x0=0.0)

    def f(t, y, v):
        x, xd, u = y
        return [xd, (u - mdl.v_dc - mdl.b * xd - mdl.k * x) / mdl.m, (v - y[2]) / TAU]
    y = [0.0, 0.0, 0.0]
    for k in range(5):
        st.step_piecewise(10.0, [(123_000, 50.0)])
        a = solve_ivp(f, (0, 123e-6), y, args=(10.0,), rtol=1e-11, atol=1e-16, method="LSODA")
        b = solve_ivp(f, (123e-6, 400e-6), a.y[:, -1], args=(50.0,), rtol=1e-11, atol=1e-16,
                      method="LSODA")
        y = b.y[:, -1]
        assert st.x == pytest.approx(y[0], rel=1e-7, abs=1e-14)
    # a switch at the interval's start is the whole step with the new command, bit for bit
    p, q = PiecewiseModelStage(NOMINAL, FS, TAU), PiecewiseModelStage(NOMINAL, FS, TAU)
    for k in range(10):
        p.step_piecewise(3.0 * k, [(0, 7.0 * k)])
        q.step(7.0 * k)
    assert (p.x, p._v, p._u, p._h) == (q.x, q._v, q._u, q._h)


def test_on_time_the_model_under_the_real_loop_is_the_lockstep_run():
    from piezo_control.identification import model_driver
    from piezo_control.realtime import starvation as sv
    from piezo_control.identification.tuning import closed_loop
    t = Tuner(NOMINAL, point(NOMINAL), {}, fs=FS, tau=TAU, **TINY)
    g = to_gains(t.clip_round(START_PROOF))
    lock = closed_loop(NOMINAL, g, FS, TAU)
    run = sv.run(t.controller_values(g), t.trajectory, factory=model_driver.factory(
        NOMINAL, FS, TAU))
    x = run.rows[:t.reference.steps, sv._COL["x_true"]]
    x_d = run.rows[:t.reference.steps, sv._COL["x_d"]]
    # the loop's reference is the trajectory's knots (joint_trajectory), the same to 1e-19 m
    assert np.max(np.abs(x_d - np.array(t.reference.x_d))) < 1e-18
    e = np.abs(x - np.array(t.reference.x_d))[np.array(t.reference.motion)]
    assert e.max() == pytest.approx(lock["max_abs_error_motion_m"], rel=1e-9)


def test_the_search_judges_a_candidate_under_the_timing_model():
    from piezo_control.realtime import timing
    x = Tuner(NOMINAL, point(NOMINAL), {}, fs=FS, tau=TAU, **TINY).clip_round(START_PROOF)
    lock = Tuner(NOMINAL, point(NOMINAL), {}, fs=FS, tau=TAU, timing_model=None, **TINY)
    timed = Tuner(NOMINAL, point(NOMINAL), {}, fs=FS, tau=TAU, **TINY)
    J0, m0 = lock.nominal(x)
    J1, m1 = timed.nominal(x)
    assert lock.runs == 1 and timed.runs == 1 + len(timing.SEEDS)
    assert J0 == m0["max_abs_error_motion_m"] and "timed" not in m0
    # the objective: the worst of the lockstep run and the timed runs
    assert J1 == max([J0] + [r["max_abs_error_motion_m"] for r in m1["timed"]]) > J0
    # a host that delays every command by 0.35 T: this set rings, and is refused
    slow = timing.TimingModel(timing.Quantiles(samples=(140e-6,)))
    bad = Tuner(NOMINAL, point(NOMINAL), {}, fs=FS, tau=TAU, timing_model=slow, **TINY)
    assert bad.nominal(x)[0] == math.inf


@pytest.mark.parametrize("last, steady, ok", [(1.05e-7, 5e-8, True), (1.15e-7, 5e-8, False),
                                              (1.05e-7, 1.1e-7, False)])
def test_the_long_run_constraint_compares_the_last_cycle_with_the_first(last, steady, ok):
    from piezo_control.core.metrics import windows_from_setpoints
    from piezo_control.core.trajectory import Trajectory
    from piezo_control.identification.tuning import cycle_errors, repeated
    tr = repeated(Trajectory.paper(), 3)
    assert tr.cycles == 3 and tr.period == pytest.approx(0.602)
    t = np.arange(int(tr.duration * FS) + 1) / FS
    ref = np.array([tr.sample(v) for v in t])
    motion, rest = windows_from_setpoints(t, ref[:, 1], ref[:, 2])
    e = np.zeros(len(t))
    first, third = t < 0.602, t >= 2 * 0.602
    e[motion & first] = 1e-7           # the first cycle: 0.1 um in motion, nothing at rest
    e[motion & third] = last           # the last: 1.05 or 1.15 x that (DRIFT_RATIO 1.1) ...
    e[rest & third] = steady           # ... and 0.05 or 0.11 um steady (STEADY_MAX_M 0.1)
    c = cycle_errors(t, ref[:, 0] + e, ref[:, 0], ref[:, 1], ref[:, 2], tr)
    assert (c["first_rms_m"], c["last_rms_m"], c["last_steady_m"]) == \
        pytest.approx((1e-7, last, steady))
    assert (c["first_motion_m"], c["last_motion_m"]) == pytest.approx((1e-7, last))
    assert c["ok"] is ok


def test_the_timed_start_is_the_committed_proof_set():
    # START_TIMED is config/tuned_law_proof.yaml (bench.tune): a rerun that changes the file
    # must change the start point too
    import yaml
    from piezo_control.identification.tuning import START_TIMED
    with open("config/tuned_law_proof.yaml", encoding="utf-8") as fh:
        p = yaml.safe_load(fh)["/**/robust_adaptive_controller"]["ros__parameters"]
    want = {**{n: p[n] for n in ("k_p", "k_v", "k_s", "alpha", "boundary_layer", "m_eq", "d",
                                 "velocity_estimator", "velocity_cutoff_hz")},
            **{f"K_inv{i}": v for i, v in enumerate(p["K_inv"])}}
    assert START_TIMED == want


def test_the_identify_node_names_its_host(tmp_path):
    from piezo_control.core.params import ParamError
    from piezo_control.identification.schema import IDENTIFY
    from piezo_control.realtime import timing
    build = lambda v: IDENTIFY.build(IDENTIFY.validate({"timing_model": v}))   # noqa: E731
    assert build("busy").timing_model is timing.DEFAULT
    assert build("quiet").timing_model is timing.QUIET and build("none").timing_model is None
    f = tmp_path / "pc.yaml"
    f.write_text("late_p50_us: 20\nlate_p99_us: 80\nwork_p50_us: 40\nwork_p99_us: 70\n")
    assert build(str(f)).timing_model.summary()["late_p99_us"] == pytest.approx(80)
    with pytest.raises(ParamError, match="timing_model.*no late_p50_us"):
        f.write_text("late: 1\n")
        build(str(f))
    with pytest.raises(ParamError, match="timing_model.*No such file"):
        build(str(tmp_path / "missing.yaml"))

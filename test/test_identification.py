"""Identification: hand-checked small cases and the simulated stage recovered."""

import math
from dataclasses import replace

import numpy as np
import pytest

from piezo_control.identification.excitation import (Design, ExcitationError, Limits, check,
                                                     design)
from piezo_control.identification.fit import IdentificationError, fit
from piezo_control.identification.model import Model, loop_area, simulate
from piezo_control.identification.write import yaml_text

FS = 2500.0
T = 1.0 / FS


def test_a_noiseless_linear_stage_is_recovered_exactly():
    true = Model(m=0.105, b=3000.0, k=2e6, a=0.0, beta=0.0, gamma=0.0, v_dc=1.5)
    v = design(Design(binary_s=0.0), FS, Limits())     # (the binary sequence is not needed)
    x = simulate(true, v, T)
    start = Model(0.2, 2000.0, 1.5e6, 0.1, 0.05, 0.0, 0.0)   # hysteresis free to go to zero
    r = fit(np.arange(len(v)) * T, v, x, start=start)
    assert r.model.k == pytest.approx(2e6, rel=1e-4)
    assert r.model.b == pytest.approx(3000.0, rel=1e-3)
    assert r.model.v_dc == pytest.approx(1.5, abs=1e-3)
    assert r.model.a < 0.01   # a & beta -> 0 trade against each other; the loop vanishes
    assert loop_area(r.model, 20.0, 34.0) < 1e-3 * 14.0 * 7e-6


def test_an_excitation_over_the_limit_is_refused_before_it_starts():
    with pytest.raises(ExcitationError, match="predicted displacement"):
        design(Design(v_lo=20.0, v_hi=60.0), FS, Limits())   # 60 V * 1 um/V > 45 um
    with pytest.raises(ExcitationError, match="voltage"):
        check([0.0, 150.0], Limits())
    # the bound itself: 39 V + 5 um offset is 44 um, inside 45 um
    check([0.0, 39.0], Limits())


def test_too_short_and_flat_data_are_refused():
    t = np.arange(100) * T
    with pytest.raises(IdentificationError, match="too short"):
        fit(t, np.ones(100), np.zeros(100))
    t = np.arange(600) * T
    with pytest.raises(IdentificationError, match="voltage never changes"):
        fit(t, np.ones(600), np.linspace(0, 1e-6, 600))


def test_noise_is_refused():
    v = design(Design(), FS, Limits())
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 5e-6, len(v))
    # a small evaluation budget: pure noise is refused as noise or as not converging, and
    # either way nothing is identified (the full budget only takes longer to say so)
    with pytest.raises(IdentificationError, match="noisy|converge"):
        fit(np.arange(len(v)) * T, v, x, max_nfev=20)


def test_a_bag_without_the_needed_topics_is_refused(tmp_path):
    from piezo_control.identification.data import load_response
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    path = tmp_path / "bag"
    with Writer(path, version=9) as w:
        conn = w.add_connection("/other", "std_msgs/msg/Float64", typestore=ts)
        msg = ts.types["std_msgs/msg/Float64"](data=1.0)
        w.write(conn, 1, ts.serialize_cdr(msg, "std_msgs/msg/Float64"))
    with pytest.raises(IdentificationError, match="position"):
        load_response(str(path))


@pytest.fixture(scope="module")
def simulated():
    from piezo_sim.core.loop import open_loop
    from piezo_sim.core.plant import StageParams
    p = StageParams()
    # the default excitation with 1 s of the binary sequence instead of 4 (the suite's time;
    # the bench runs the default on 20 stages)
    t, vq, y = open_loop(p, design(Design(binary_s=1.0), p.fs, Limits()))
    tau = 1.0 / (2.0 * math.pi * p.amp_bandwidth_hz)
    valid = (y > p.sensor_min) & (y < p.sensor_max)   # readings clipped by the sensor out
    return p, fit(t, vq, y, tau=tau, valid=valid)


def test_the_simulated_stage_is_identified(simulated):
    p, r = simulated
    assert abs(r.model.k / p.k - 1) < 0.02
    assert abs(r.model.b / p.b - 1) < 0.05
    true = Model(p.m, p.b, p.k, p.bw_a, p.bw_beta, p.bw_gamma, p.v_dc)
    assert abs(loop_area(r.model, 0, 100) / loop_area(true, 0, 100) - 1) < 0.10
    assert r.low["k"] < p.k < r.high["k"]
    assert r.low["m"] < p.m < r.high["m"]
    assert r.method["m"] == r.method["b"] == r.method["k"] == "profile"
    assert r.method["a"] == "jacobian"
    # the mass is reported as not determined exactly when its interval is too wide or open
    assert r.determined["m"] == (not any(n.startswith("m is not") for n in r.notes))
    assert r.open_low["m"] == any(n.startswith("m is not bounded below") for n in r.notes)
    # with the noise model the high frequencies' sensor noise, not the disturbances, sets the
    # mass's interval
    assert len(r.noise_filter) == 9 and r.high["m"] / r.low["m"] < 1.05


def test_no_parameters_from_gains_that_break_the_proof(simulated):
    from piezo_control.core.law import Gains
    _, r = simulated
    with pytest.raises(IdentificationError, match="no parameters written"):
        # m_eq above the mass's lower bound: m* < 0 at the light corners
        yaml_text(r, replace(Gains(), m_eq=1.01 * r.low["m"]), "sim")
    ok = replace(Gains(), m_eq=0.5 * r.low["m"], k_p=6.6e6, k_v=156.0, alpha=0.001)
    text = yaml_text(r, ok, "sim")
    assert "k_hat:" in text and ("NOT DETERMINED" in text) == (not r.determined["m"])
    # an end the data leave open is marked as such in the file, not passed off as measured
    opened = replace(r, determined={**r.determined, "m": False}, open_low={"m": True})
    line = [ln for ln in yaml_text(opened, ok, "sim").splitlines() if ln.startswith("#   m ")]
    assert len(line) == 1 and "NOT DETERMINED" in line[0] and "a stated floor" in line[0]


def test_the_profile_interval_of_a_linear_fit_is_the_closed_form_one():
    # y = A theta + noise: the profile of theta_1 crosses chi2_1(95 %) = 3.8415 noise variances
    # exactly at theta_hat_1 +- 1.96 sqrt(s2 [(A^T A)^-1]_11)
    from piezo_control.identification.profile import Q95, profile_bound
    rng = np.random.default_rng(3)
    A = rng.normal(size=(200, 3))
    y = A @ np.array([1.0, -2.0, 0.5]) + rng.normal(0.0, 0.1, 200)
    p_hat, *_ = np.linalg.lstsq(A, y, rcond=None)
    s2 = float(np.sum((A @ p_hat - y) ** 2)) / 197
    half = 1.959964 * math.sqrt(s2 * np.linalg.inv(A.T @ A)[1, 1])
    assert Q95 == pytest.approx(1.959964, abs=1e-6)
    for d in (1, -1):
        b = profile_bound(lambda p: A @ p - y, p_hat, 1, s2, d, p_hat[1] + 10.0 * d,
                          step0=0.3 * half, tol=1e-9)
        assert not b.open and b.value == pytest.approx(p_hat[1] + d * half, rel=1e-6)


def test_a_parameter_the_data_cannot_bound_is_reported_open_on_that_side():
    # n samples of p0 and n of p0 (1 - exp(-p1)), noiseless at p0 = 1, p1 = 20: above 20 the
    # second group cannot change, so p1 is open above; below, with p0 refitted, the cost is
    # n (1 - g)^2 / (1 + g^2), g = 1 - exp(-p1), which reaches 3.8415 s2 at
    # g = (1 - sqrt(1 - (1 - c)^2)) / (1 - c), c = 3.8415 s2 / n
    from piezo_control.identification.profile import CHI2_95_1DOF, profile_bound
    n, s2, g_true = 50, 1e-4, 1.0 - math.exp(-20.0)

    def resid(p):
        return np.concatenate([np.full(n, p[0] - 1.0),
                               np.full(n, p[0] * (1.0 - math.exp(-p[1])) - g_true)])
    up = profile_bound(resid, [1.0, 20.0], 1, s2, 1, 39.5, step0=1.0)
    assert up.open and up.value == 39.5 and up.q_last < 1e-3
    c = CHI2_95_1DOF * s2 / n
    g = (1.0 - math.sqrt(1.0 - (1.0 - c) ** 2)) / (1.0 - c)
    down = profile_bound(resid, [1.0, 20.0], 1, s2, -1, 0.5, step0=1.0, tol=1e-6)
    assert not down.open and down.value == pytest.approx(-math.log(1.0 - g), rel=1e-4)


def test_the_excitation_ends_with_a_full_range_random_binary_sequence():
    # ramp 50 + 250 + 125, four loops 4 * 500, ten steps of round(62.5) = 62, chirp 3750, the
    # return 50 + 250 + 50: 7145 samples; the binary sequence adds 0.01 s at mid (25) and 4 s
    # (10000) just before the return
    plain = design(Design(binary_s=0.0), FS, Limits())
    v = design(Design(), FS, Limits())
    assert len(plain) == 7145 and len(v) == 7145 + 25 + 10000
    seg = v[7145 - 350 + 25:7145 - 350 + 25 + 10000]
    assert set(np.unique(seg)) == {20.0, 34.0} and 0.45 < np.mean(seg == 34.0) < 0.55
    assert np.array_equal(v[:7145 - 350], plain[:-350]) and np.array_equal(v[-350:], plain[-350:])
    held = design(Design(binary_hold=3), FS, Limits())[7145 - 350 + 25:][:9999]
    assert np.all(held.reshape(-1, 3) == held.reshape(-1, 3)[:, :1])   # 3 samples per value
    with pytest.raises(ExcitationError, match="binary"):
        design(Design(binary_hold=0), FS, Limits())


def test_the_model_follows_the_stage_through_hysteresis_and_the_amplifier_lag(monkeypatch):
    # noise, disturbances and converters off, the stage and the model are the same equations:
    # steps of 14 V through the 5 kHz amplifier move h along the exact series of exp(-n s/tau)
    import piezo_control.identification.model as model_mod
    from piezo_sim.core.loop import open_loop
    from piezo_sim.core.plant import StageParams
    p = replace(StageParams(), v_dn_amplitudes=(0.0, 0.0), v_dn_noise_std=0.0,
                sensor_noise_std=0.0, adc_bits=32, dac_bits=32, v_dc=0.0, f_e=0.0)
    v = np.repeat([20.0, 34.0, 20.0, 27.0, 34.0, 20.0], 6)
    _, _, y = open_loop(p, v)
    tau = 1.0 / (2.0 * math.pi * p.amp_bandwidth_hz)
    mdl = Model(p.m, p.b, p.k, p.bw_a, p.bw_beta, p.bw_gamma, 0.0)
    assert np.max(np.abs(simulate(mdl, v, T, 0.0, tau) - y)) < 1e-12     # 0.001 nm
    # h taken as moving with exp(-s/tau) alone misses the stage by nanometres
    monkeypatch.setattr(model_mod, "SERIES_TERMS", 1)
    assert np.max(np.abs(simulate(mdl, v, T, 0.0, tau) - y)) > 1e-9


def test_the_noise_model_filter_of_an_alternating_and_a_sinusoidal_sequence():
    from piezo_control.identification.fit import whitening
    # r_k = -r_{k-1} exactly: AR(1) coefficient -1, filter [1, 1]
    alt = np.tile([1.0, -1.0], 50)
    assert np.allclose(whitening(alt, 1), [1.0, 1.0], atol=1e-12)
    # cos(w k) over 20 whole periods: r_k = 2 cos(w) r_{k-1} - r_{k-2}, filter [1, -2 cos w, 1]
    w = 2.0 * math.pi / 25.0
    r = np.cos(w * np.arange(500))
    assert np.allclose(whitening(r, 2), [1.0, -2.0 * math.cos(w), 1.0], atol=1e-9)
    # samples marked invalid (and the 2 after them) do not enter, whatever they hold
    valid = np.ones(500, bool)
    valid[200:225] = False         # one whole period out: the mean stays 0
    assert np.allclose(whitening(np.where(valid, r, 1e3), 2, valid),
                       [1.0, -2.0 * math.cos(w), 1.0], atol=1e-9)


def test_the_node_parameters_of_the_excitation_are_the_design_and_limits_fields():
    # the schema passes every parameter named as a field of Design or Limits; their defaults
    # are the same, so the node and an in-process design() of Design() excite alike
    from dataclasses import fields
    from piezo_control.identification.schema import IDENTIFY
    defaults = IDENTIFY.defaults()
    for cls in (Design, Limits):
        shared = {f.name: f.default for f in fields(cls) if f.name in defaults}
        assert shared == {n: defaults[n] for n in shared}, cls.__name__
    # but the displacement's: the node's are the controller's travel limits, per joint
    assert {f.name for f in fields(Limits)} - set(defaults) == {"x_min", "x_max"}
    limits = IDENTIFY.build(defaults).limits
    assert (limits.x_min, limits.x_max) == (defaults["position_min"], defaults["position_max"])
    assert {f.name for f in fields(Design)} - set(defaults) == {"chirp_f0_hz", "chirp_share",
                                                               "binary_seed"}


def test_commands_at_their_own_instants_are_the_model_on_a_finer_grid():
    """``Simulator(commands=...)``: each command held from the instant it took effect until the
    next one's, checked against the model on a grid 20 times finer, the instants on it: one
    command per interval at one instant for all (a dead time) and at one drawn for each; and
    commands drawn anywhere, two in some intervals, none in others."""
    from piezo_control.identification.model import Commands, Simulator
    rng = np.random.default_rng(3)
    v = np.repeat(rng.uniform(20.0, 34.0, 60), 3)
    n, M, tau = len(v), 20, 1 / (2 * math.pi * 5000)

    def fine(mdl, at, vals):   # on the fine grid: each value from its fine step on, 0 V before
        fv = np.zeros(n * M)
        for i, u in zip(at, vals):
            fv[i:] = u
        return Simulator(fv, T / M, 1e-6, tau)(mdl)[::M]
    anywhere = np.sort(rng.choice(n * M, 150, replace=False))
    cases = [(np.arange(n) * M + 5, v), (np.arange(n) * M + rng.integers(0, M, n), v),
             (anywhere, rng.uniform(20.0, 34.0, 150))]
    assert np.any(np.diff(anywhere // M) == 0) and len(np.unique(anywhere // M)) < n
    # linear: exact; with hysteresis: to the model's own accuracy within a sample (its series
    # in the amplifier's exponential is truncated, and the finer grid expands it at each step)
    for mdl, rel in ((Model(0.105, 3000.0, 2e6, 0.0, 0.0, 0.0, 1.0), 1e-12),
                     (Model(1.5, 300.0, 2e6, 0.0, 0.0, 0.0, 1.0), 1e-12),      # underdamped
                     (Model(0.105, 3000.0, 2e6, 0.3, 0.03, 0.0, 1.0), 1e-9),
                     (Model(0.105, 3000.0, 2e6, 0.1, 0.05, 0.01, 1.0), 1e-4)):
        for at, vals in cases:
            cmd = Commands(at // M, (at % M) * T / M, vals)
            y = Simulator(v, T, 1e-6, tau, commands=cmd)(mdl)
            assert y[0] == 1e-6
            assert np.max(np.abs(y - fine(mdl, at, vals))) < rel * np.ptp(y)
    # and it is not the held response (the check above can fail): a quarter of a period moves
    # x by more than 1 % of its range
    held = Simulator(v, T, 1e-6, tau)(mdl)
    late = Simulator(v, T, 1e-6, tau, commands=Commands.at(v, T / 4))(mdl)
    assert np.max(np.abs(late - held)) > 1e-2 * np.ptp(y)
    # every command at its interval's start is the held response, bit for bit
    assert np.array_equal(Simulator(v, T, 1e-6, tau, commands=Commands.at(v, 0.0))(mdl), held)
    with pytest.raises(ValueError, match="instant"):
        Simulator(v, T, commands=Commands.at(v, T))
    with pytest.raises(ValueError, match="time order"):
        Simulator(v, T, commands=Commands(np.array([1, 0]), np.array([1e-5, 1e-5]), v[:2]))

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
    v = design(Design(), FS, Limits())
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
    from piezo_sim.core.plant import Stage, StageParams
    p = StageParams()
    v = design(Design(), p.fs, Limits())
    st = Stage(p)
    y, vq = np.empty(len(v)), np.empty(len(v))
    for i, vi in enumerate(v):
        y[i] = st.measure()
        vq[i] = st.quantise_command(vi)
        st.step(float(vi))
    tau = 1.0 / (2.0 * math.pi * p.amp_bandwidth_hz)
    valid = (y > p.sensor_min) & (y < p.sensor_max)   # readings clipped by the sensor out
    return p, fit(np.arange(len(v)) / p.fs, vq, y, tau=tau, valid=valid)


def test_the_simulated_stage_is_identified(simulated):
    p, r = simulated
    assert abs(r.model.k / p.k - 1) < 0.02
    assert abs(r.model.b / p.b - 1) < 0.05
    true = Model(p.m, p.b, p.k, p.bw_a, p.bw_beta, p.bw_gamma, p.v_dc)
    assert abs(loop_area(r.model, 0, 100) / loop_area(true, 0, 100) - 1) < 0.10
    assert r.low["k"] < p.k < r.high["k"]
    assert r.low["m"] < p.m < r.high["m"]
    # the mass is reported as not determined exactly when its interval is too wide; the chirp
    # up to fs/2 for 1.5 s bounds it within about -25 % .. +40 % on this stage
    assert r.determined["m"] == (not any(n.startswith("m is not determined") for n in r.notes))
    assert r.high["m"] / r.low["m"] < 2.5


def test_no_parameters_from_gains_that_break_the_proof(simulated):
    from piezo_control.core.law import Gains
    _, r = simulated
    with pytest.raises(IdentificationError, match="no parameters written"):
        yaml_text(r, Gains(), "sim")   # the paper's m_eq = 0.1 is above the mass's lower bound
    ok = replace(Gains(), m_eq=0.5 * r.low["m"], k_p=6.6e6, k_v=156.0, alpha=0.001)
    text = yaml_text(r, ok, "sim")
    assert "k_hat:" in text and ("NOT DETERMINED" in text) == (not r.determined["m"])

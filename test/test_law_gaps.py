"""The law after missed samples: the adaptation step (13) is limited to ``max_adaptation_step``.

A real-time controller sees sample stamps several periods apart (the plant missed ticks, or the
newest sample replaced older ones in a depth-1 queue). The rectangle rule would extrapolate the
last sigma over the whole gap; with the paper's gains, at rest and |e_p| >> epsilon (|sigma| ~
alpha), that moves phi_hat_dc by K^-1 alpha dt = 6500 V/s * dt: a recorded real-time run jumped
phi_hat_dc from 4.8 V to 163.6 V on one sample 26 ms after the previous one (bench/replay.py).
Hand-checked numbers below: eps = 4e-6 so that a 3e-6 error gives s = 0.6 (as in test_law.py).
"""

import math

import pytest

from piezo_control.core.law import Gains, RobustAdaptiveController
from piezo_control.core.params import ParamError
from piezo_control.core.schemas import CONTROLLER

T = 4e-4
X_D = 1e-5


def _after_gap(dt, **kw):
    """At rest on target, then one sample ``dt`` later 3e-6 above it."""
    c = RobustAdaptiveController(Gains(epsilon=4e-6, **kw))
    c.update(0.0, X_D, X_D, 0.0, 0.0)
    c.update(dt, X_D + 3e-6, X_D, 0.0, 0.0)
    return c


def test_default_limit_is_two_periods_of_the_paper_rate():
    assert Gains().max_adaptation_step == 2 * T


def test_a_gap_integrates_only_the_limit():
    # dt = 10 ms (25 periods): x_dot_hat = 3e-6/1e-2 = 3e-4 (the whole interval), s = 0.6,
    # sigma = 3e-4 + 0.01*0.6 = 6.3e-3. Limited to 8e-4 s: dphi_dc = -8e-4*6.5e5*6.3e-3
    # = -520*6.3e-3 = -3.276, dphi_k = -3.276 * x_d = -3.276e-5 (not -40.95 / -4.095e-4)
    c = _after_gap(1e-2)
    tm = c.terms()
    assert tm["x_dot_hat"] == pytest.approx(3e-4, rel=1e-12)
    assert tm["sigma"] == pytest.approx(6.3e-3, rel=1e-12)
    m, b, k, dc = c.phi_hat
    assert (m, b) == (0.0, 0.0)
    assert dc == pytest.approx(-3.276, rel=1e-12)
    assert k == pytest.approx(-3.276e-5, rel=1e-12)


def test_without_limit_the_gap_is_extrapolated():
    # max_adaptation_step = 0: dphi_dc = -1e-2*6.5e5*6.3e-3 = -40.95 (the paper's rule on any dt)
    c = _after_gap(1e-2, max_adaptation_step=0.0)
    assert c.phi_hat[3] == pytest.approx(-40.95, rel=1e-12)


def test_a_step_at_the_limit_is_integrated_whole():
    # dt = 8e-4 exactly: x_dot_hat = 3.75e-3, sigma = 9.75e-3,
    # dphi_dc = -8e-4*6.5e5*9.75e-3 = -5.07
    c = _after_gap(8e-4)
    assert c.phi_hat[3] == pytest.approx(-5.07, rel=1e-12)


def test_regular_steps_are_the_unlimited_law_bit_for_bit():
    # the lockstep loop and the paper figures: every step is one period, below the limit
    a = RobustAdaptiveController(Gains())
    b = RobustAdaptiveController(Gains(max_adaptation_step=0.0))
    for k in range(200):
        t = k * T
        x = 1e-6 * math.sin(300.0 * t)
        ref = (2e-6, 1e-4 * math.cos(50.0 * t), 0.0)
        assert a.update(t, x, *ref) == b.update(t, x, *ref)
        assert a.phi_hat == b.phi_hat


def test_gap_at_rest_moves_the_output_by_at_most_the_limit():
    # the recorded case, paper gains: at rest at x_d = 5 um, 2.75 um below it (|e_p| >>
    # eps = 1e-6, s = -2.75/sqrt(2.75^2 + 1) = -0.939793), no motion, one sample 26 ms after
    # the last. sigma = 0.01 s = -9.39793e-3; the law's output (before the limits) moves by
    # the phi_hat_dc step -6.5e5 * 8e-4 * sigma = 520 * 9.39793e-3 = +4.88692 V (the
    # unlimited rule: 6500 * 0.026 * 0.939793 = +158.825 V, beyond v_max: the recorded
    # 4.8 -> 163.6 V)
    s_ = -2.75 / math.hypot(2.75, 1.0)
    for limit, step in ((8e-4, -6.5e5 * 8e-4 * 0.01 * s_), (0.0, -6.5e5 * 0.026 * 0.01 * s_)):
        c = RobustAdaptiveController(Gains(max_adaptation_step=limit))
        c.update(0.0, 2.25e-6, 5e-6, 0.0, 0.0)
        c.update(T, 2.25e-6, 5e-6, 0.0, 0.0)
        v0, dc0 = c.terms()["v_in_unsat"], c.phi_hat[3]
        c.update(T + 0.026, 2.25e-6, 5e-6, 0.0, 0.0)
        assert c.phi_hat[3] - dc0 == pytest.approx(step, rel=1e-9)
        assert c.terms()["v_in_unsat"] - v0 == pytest.approx(step, rel=1e-9)
    assert -6.5e5 * 8e-4 * 0.01 * s_ == pytest.approx(4.88692, abs=1e-5)


def test_negative_limit_is_refused():
    with pytest.raises(ParamError) as e:
        Gains(max_adaptation_step=-1e-3)
    assert e.value.name == "max_adaptation_step"
    assert "must be >= 0" in str(e.value)


def test_schema_refuses_a_limit_below_one_period():
    with pytest.raises(ParamError) as e:
        CONTROLLER.validate({"max_adaptation_step": 1e-4})       # fs = 2500: 1/fs = 4e-4
    assert e.value.name == "max_adaptation_step"
    assert "must be 0 (no limit) or >= 1/fs = 0.0004 s" in str(e.value)
    for ok in (0.0, 4e-4, 8e-4):
        assert CONTROLLER.validate({"max_adaptation_step": ok})["max_adaptation_step"] == ok

"""The control law (piezo_control/core/law.py) against the paper's equations, with hand-checked numbers.

Conventions of the hand calculations below: "eps" is epsilon of eq. (3), T = 4e-4 s (2.5 kHz).
A convenient point: e_p = -3e-6, eps = 4e-6 gives sqrt(eps^2 + e_p^2) = 5e-6, so
rho = 1e-6, s = -0.6, varrho = 16e-12/125e-18 = 128000.
"""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from piezo_control.core import law
from piezo_control.core.law import (TERM_NAMES, Gains, RobustAdaptiveController, rho, s, s_dot,
                                    sat, sigma, sign, varrho, x_eq_ddot)
from piezo_control.core.rules import ParamError
from piezo_control.core.stability import check_stability, lyapunov
from piezo_control.core.velocity import FilteredDifference

T = 4e-4
SQRT2 = math.sqrt(2.0)


# ==== eqs (3)-(6), (14), (19), (45), sign ======================================================

def test_eq3_4_5_at_e_equal_eps():
    # e_p = eps = 1e-6: sqrt(2) 1e-6 -> rho = (sqrt2 - 1) 1e-6 = 4.1421356e-7,
    # s = 1/sqrt2 = 0.70710678, varrho = 1e-12/(2e-12)^(3/2) = 1/(2 sqrt2 1e-6) = 353553.39
    assert rho(1e-6, 1e-6) == pytest.approx((SQRT2 - 1.0) * 1e-6, rel=1e-12)
    assert s(1e-6, 1e-6) == pytest.approx(1.0 / SQRT2, rel=1e-12)
    assert varrho(1e-6, 1e-6) == pytest.approx(1.0 / (2.0 * SQRT2 * 1e-6), rel=1e-12)


def test_eq3_4_5_at_3_4_5_point():
    # e_p = -3e-6, eps = 4e-6: rho = 5e-6 - 4e-6 = 1e-6, s = -3/5, varrho = 16e-12/125e-18
    assert rho(-3e-6, 4e-6) == pytest.approx(1e-6, rel=1e-12)
    assert s(-3e-6, 4e-6) == pytest.approx(-0.6, rel=1e-12)
    assert varrho(-3e-6, 4e-6) == pytest.approx(128000.0, rel=1e-12)


def test_eq3_4_5_at_zero_error():
    # e_p = 0: rho = 0, s = 0, varrho = eps^2/eps^3 = 1/eps = 1e6
    assert rho(0.0, 1e-6) == 0.0
    assert s(0.0, 1e-6) == 0.0
    assert varrho(0.0, 1e-6) == pytest.approx(1e6, rel=1e-12)


def test_special_function_has_no_cancellation_or_overflow():
    # |e_p| << eps: rho ~ e^2/(2 eps) = 1e-24/2e-6 = 5e-19 (the difference form gives 0)
    assert rho(1e-12, 1e-6) == pytest.approx(5e-19, rel=1e-9)
    # huge e_p: s -> sign(e_p), varrho -> 0, no inf/NaN
    assert s(1e300, 1e-6) == 1.0 and s(-1e300, 1e-6) == -1.0
    assert varrho(1e300, 1e-6) == 0.0
    assert rho(1e300, 1e-6) == pytest.approx(1e300, rel=1e-12)


EPS = 2e-6
POINTS = [-5 * EPS, -EPS, -0.3 * EPS, 0.0, 0.2 * EPS, EPS, 3 * EPS, 20 * EPS]


@pytest.mark.parametrize("e", POINTS)
def test_s_is_derivative_of_rho(e):
    h = 1e-4 * EPS
    fd = (rho(e + h, EPS) - rho(e - h, EPS)) / (2 * h)
    assert fd == pytest.approx(s(e, EPS), rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("e", POINTS)
def test_varrho_is_derivative_of_s(e):
    h = 1e-4 * EPS
    fd = (s(e + h, EPS) - s(e - h, EPS)) / (2 * h)
    assert fd == pytest.approx(varrho(e, EPS), rel=1e-6)


def test_eq6_s_dot():
    # s_dot = varrho e_p_dot = 128000 * 2e-3 = 256
    assert s_dot(-3e-6, 2e-3, 4e-6) == pytest.approx(256.0, rel=1e-12)


def test_eq14_sigma():
    # sigma = e_p_dot + alpha s = 2e-3 + 1e-2*(-0.6) = -4e-3
    assert sigma(-3e-6, 2e-3, 1e-2, 4e-6) == pytest.approx(-4e-3, rel=1e-12)


def test_eq19_x_eq_ddot():
    # x_eq_ddot = x_d_ddot - alpha s_dot = 0.05 - 1e-2*256 = -2.51
    assert x_eq_ddot(0.05, -3e-6, 2e-3, 1e-2, 4e-6) == pytest.approx(-2.51, rel=1e-12)


@pytest.mark.parametrize("z,expected", [(-3.0, -1.0), (-1.0, -1.0), (-0.25, -0.25), (0.0, 0.0),
                                        (0.5, 0.5), (1.0, 1.0), (2.0, 1.0)])
def test_eq45_sat(z, expected):
    assert sat(z) == expected


@pytest.mark.parametrize("z,expected", [(-1e-30, -1.0), (0.0, 0.0), (-0.0, 0.0), (7.0, 1.0)])
def test_sign_is_zero_at_zero(z, expected):
    assert sign(z) == expected


# ==== one full update by hand: eqs (13), (15), (46) ===========================================

HAND_GAINS = Gains(epsilon=4e-6, f_e=0.5, phi_hat_0=(0.01, 100.0, 1e5, 1.0))
XD = (1e-5, 1e-3, 0.05)        # x_d, x_d_dot, x_d_ddot


def _hand_controller(**kw):
    c = RobustAdaptiveController(dataclasses.replace(HAND_GAINS, **kw))
    # first call: x = 5.8e-6 (velocity estimate 0, no adaptation)
    c.update(0.0, 5.8e-6, *XD)
    return c


def test_full_update_by_hand():
    # second call at t = 4e-4, x = 7e-6:
    #   x_dot_hat = (7e-6 - 5.8e-6)/4e-4 = 3e-3;  e_p = 7e-6 - 1e-5 = -3e-6;
    #   e_p_dot = 3e-3 - 1e-3 = 2e-3;  s = -0.6, varrho = 128000, s_dot = 256 (eps = 4e-6)
    #   sigma = 2e-3 + 0.01*(-0.6) = -4e-3;  x_eq_ddot = 0.05 - 0.01*256 = -2.51
    # adaptation (13): dt sigma = 4e-4*(-4e-3) = -1.6e-6; dphi = -6.5e5*(-1.6e-6) x_d = 1.04 x_d
    #   x_d = [0.05, 1e-3, 1e-5, 1] -> dphi = [0.052, 1.04e-3, 1.04e-5, 1.04]
    #   phi_hat = [0.062, 100.00104, 100000.0000104, 2.04]
    # (15): v_hat_in = 0.05*0.062 + 1e-3*100.00104 + 1e-5*100000.0000104 + 2.04
    #                = 0.0031 + 0.10000104 + 1.000000000104 + 2.04 = 3.143101040104
    # (46): v_p = -5000*(-3e-6) = 0.015, v_v = -200*2e-3 = -0.4, v_f_e = 0.5,
    #   v_eq = 0.1*(-2.51) = -0.251, v_s = -150*(-4e-3) = 0.6,
    #   v_d = -31 sat(-4e-3/0.16) = -31*(-0.025) = 0.775
    #   v_in = 0.015 - 0.4 + 3.143101040104 + 0.5 - 0.251 + 0.6 + 0.775 = 4.382101040104
    c = _hand_controller()
    v = c.update(T, 7e-6, *XD)
    expected = {
        'e_p': -3e-6, 'e_p_dot': 2e-3, 'x_dot_hat': 3e-3, 'sigma': -4e-3, 's': -0.6,
        's_dot': 256.0, 'x_eq_ddot': -2.51, 'phi_hat_m': 0.062, 'phi_hat_b': 100.00104,
        'phi_hat_k': 100000.0000104, 'phi_hat_dc': 2.04, 'v_p': 0.015, 'v_v': -0.4,
        'v_hat_in': 3.143101040104, 'v_f_e': 0.5, 'v_eq': -0.251, 'v_s': 0.6, 'v_d': 0.775,
        'v_in_unsat': 4.382101040104, 'v_in': 4.382101040104, 'saturated': 0}
    terms = c.terms()
    assert tuple(terms) == TERM_NAMES
    for name, value in expected.items():
        assert terms[name] == pytest.approx(value, rel=1e-9), name
    assert v == terms['v_in']
    assert c.last_output == v
    assert c.phi_hat == (terms['phi_hat_m'], terms['phi_hat_b'], terms['phi_hat_k'],
                         terms['phi_hat_dc'])


def test_eq18_sign_switching_by_hand():
    # same state with switching="sign": v_d = -31 sign(-4e-3) = +31 instead of 0.775
    #   v_in = 4.382101040104 - 0.775 + 31 = 34.607101040104
    c = _hand_controller(switching="sign")
    assert c.update(T, 7e-6, *XD) == pytest.approx(34.607101040104, rel=1e-9)
    assert c.terms()['v_d'] == 31.0


def test_eq18_sign_term_is_zero_at_zero_sigma():
    # first call with x = x_d and x_d_dot = 0: e_p = 0, e_p_dot = 0 -> sigma = 0 -> v_d = 0
    c = RobustAdaptiveController(Gains(switching="sign"))
    c.update(0.0, 1e-5, 1e-5, 0.0, 0.0)
    assert c.terms()['sigma'] == 0.0
    assert c.terms()['v_d'] == 0.0


def test_terms_add_up_to_v_in_unsat():
    c = _hand_controller()
    c.update(T, 7e-6, *XD)
    tm = c.terms()
    total = (tm['v_p'] + tm['v_v'] + tm['v_hat_in'] + tm['v_f_e'] + tm['v_eq'] + tm['v_s']
             + tm['v_d'])
    assert total == pytest.approx(tm['v_in_unsat'], rel=1e-15)


# ==== adaptation (13) ==========================================================================

def _one_step(gains, x1, dt=T, x_d=1e-5):
    c = RobustAdaptiveController(gains)
    c.update(0.0, x_d, x_d, 0.0, 0.0)       # at the target, at rest
    c.update(dt, x1, x_d, 0.0, 0.0)
    return c


def test_adaptation_sign_and_exact_step():
    # position 3e-6 above a constant target (eps = 4e-6): x_dot_hat = 3e-6/4e-4 = 7.5e-3,
    # s = 0.6, sigma = 7.5e-3 + 0.01*0.6 = 0.0135 > 0.
    # x_d = [0, 0, 1e-5, 1]: dphi_dc = -4e-4*6.5e5*0.0135 = -260*0.0135 = -3.51,
    # dphi_k = -260*1e-5*0.0135 = -3.51e-5, m and b unchanged (x_d_ddot = x_d_dot = 0)
    c = _one_step(Gains(epsilon=4e-6), 1.3e-5)
    assert c.terms()['sigma'] == pytest.approx(0.0135, rel=1e-9)
    m, b, k, dc = c.phi_hat
    assert (m, b) == (0.0, 0.0)
    assert k == pytest.approx(-3.51e-5, rel=1e-9)
    assert dc == pytest.approx(-3.51, rel=1e-9)
    assert dc < 0.0            # positive sigma (position above target) lowers phi_hat_dc


def test_adaptation_integrates_over_actual_dt():
    # dt = 1e-3 instead of 4e-4 (no step limit): x_dot_hat = 3e-6/1e-3 = 3e-3,
    # sigma = 3e-3 + 6e-3 = 9e-3, dphi_dc = -1e-3*6.5e5*9e-3 = -5.85
    c = _one_step(Gains(epsilon=4e-6, max_adaptation_step=0.0), 1.3e-5, dt=1e-3)
    assert c.phi_hat[3] == pytest.approx(-5.85, rel=1e-9)


def test_adaptation_uses_each_K_inv_entry():
    # K_inv = (1, 2, 3, 4), x_d = [0.05, 1e-3, 1e-5, 1], dt sigma = -1.6e-6 (hand state above)
    # dphi = 1.6e-6 * [1*0.05, 2*1e-3, 3*1e-5, 4*1] = [8e-8, 3.2e-9, 4.8e-11, 6.4e-6]
    c = _hand_controller(K_inv=(1, 2, 3, 4), phi_hat_0=(0.0, 0.0, 0.0, 0.0))
    c.update(T, 7e-6, *XD)
    assert list(c.phi_hat) == pytest.approx([8e-8, 3.2e-9, 4.8e-11, 6.4e-6], rel=1e-9)


def test_first_call_does_not_adapt_and_estimates_zero_velocity():
    c = RobustAdaptiveController(Gains(phi_hat_0=(0.0, 0.0, 0.0, 1.5)))
    c.update(0.0, 3e-6, 1e-5, 2e-4, 0.0)    # sigma != 0, but no step yet
    tm = c.terms()
    assert tm['x_dot_hat'] == 0.0
    assert tm['sigma'] != 0.0
    assert c.phi_hat == (0.0, 0.0, 0.0, 1.5)


def test_adaptation_off_freezes_phi_hat():
    g = Gains(adaptation=False, phi_hat_0=(0.01, 2.0, 3.0, 4.0))
    c = RobustAdaptiveController(g)
    for k in range(20):
        c.update(k * T, 1e-6 * k, 5e-6, 1e-3, 0.05)
    assert c.phi_hat == (0.01, 2.0, 3.0, 4.0)
    # and the adaptive version would have moved
    c2 = RobustAdaptiveController(dataclasses.replace(g, adaptation=True))
    for k in range(20):
        c2.update(k * T, 1e-6 * k, 5e-6, 1e-3, 0.05)
    assert c2.phi_hat != (0.01, 2.0, 3.0, 4.0)


def test_robust_off_removes_d_term():
    # hand state: v_d = 0.775 with robust=True; robust=False gives v_d = 0 and
    # v_in = 4.382101040104 - 0.775 = 3.607101040104
    c = _hand_controller(robust=False)
    assert c.update(T, 7e-6, *XD) == pytest.approx(3.607101040104, rel=1e-9)
    assert c.terms()['v_d'] == 0.0


# ==== output limits, anti-windup, projection ==================================================
# State for these: x_d = 0 (x_d = [0, 0, 0, 1]: only phi_hat_dc adapts), x constant at +-1e-6
# (eps = 1e-6, x_dot_hat = 0): s = +-1/sqrt2, sigma = +-0.01/sqrt2 = +-0.0070710678,
# v_p = -+0.005, v_s = -+1.0606602, v_d = -+31*0.0441942 = -+1.3700194, x_eq_ddot = 0.
# The update's contribution x_d^T dphi = dphi_dc = -4e-4*6.5e5*sigma = -+1.8384776.

DPHI = 260.0 * 0.01 / SQRT2        # 1.8384776...


def _sat_step(x, dc0, **kw):
    g = Gains(phi_hat_0=(0.0, 0.0, 0.0, dc0), **kw)
    c = RobustAdaptiveController(g)
    c.update(0.0, x, 0.0, 0.0, 0.0)
    v = c.update(T, x, 0.0, 0.0, 0.0)
    return c, v


def test_saturated_high_update_deepening_is_not_integrated():
    # x = -1e-6, phi_dc = 5: v_unsat = 0.005 + 5 + 1.0606602 + 1.3700194 = 7.4356796 > v_max = 1;
    # the update (+1.838) would deepen it -> phi_dc stays 5, output clamped at 1
    c, v = _sat_step(-1e-6, 5.0, v_min=-1.0, v_max=1.0)
    assert c.phi_hat[3] == 5.0
    assert v == 1.0
    assert c.terms()['saturated'] == 1
    assert c.terms()['v_in_unsat'] == pytest.approx(7.4356796, rel=1e-7)


def test_saturated_high_without_anti_windup_integrates():
    # same, anti_windup off: phi_dc = 5 + 1.8384776 = 6.8384776, v_unsat = 9.2741572
    c, v = _sat_step(-1e-6, 5.0, v_min=-1.0, v_max=1.0, anti_windup=False)
    assert c.phi_hat[3] == pytest.approx(5.0 + DPHI, rel=1e-12)
    assert c.terms()['v_in_unsat'] == pytest.approx(9.2741572, rel=1e-7)
    assert v == 1.0


def test_saturated_high_update_leaving_is_integrated():
    # x = +1e-6, phi_dc = 5: v_unsat(old phi) = -0.005 + 5 - 1.0606602 - 1.3700194 = 2.5643204
    # > 1 (saturated), the update (-1.838) leads back -> integrated: phi_dc = 3.1615224,
    # v = 2.5643204 - 1.8384776 = 0.7258428 (inside the limits again)
    c, v = _sat_step(1e-6, 5.0, v_min=-1.0, v_max=1.0)
    assert c.phi_hat[3] == pytest.approx(5.0 - DPHI, rel=1e-12)
    assert v == pytest.approx(0.7258428, rel=1e-6)
    assert c.terms()['saturated'] == 0


def test_saturated_low_update_deepening_is_not_integrated():
    # mirror: x = +1e-6, phi_dc = -5: v_unsat = -7.4356796 < v_min = -1, update -1.838 deepens
    c, v = _sat_step(1e-6, -5.0, v_min=-1.0, v_max=1.0)
    assert c.phi_hat[3] == -5.0
    assert v == -1.0
    assert c.terms()['saturated'] == -1


def test_saturated_low_update_leaving_is_integrated():
    # x = -1e-6, phi_dc = -5: v_unsat(old) = -2.5643204, update +1.838 -> phi_dc = -3.1615224
    c, v = _sat_step(-1e-6, -5.0, v_min=-1.0, v_max=1.0)
    assert c.phi_hat[3] == pytest.approx(-5.0 + DPHI, rel=1e-12)
    assert v == pytest.approx(-0.7258428, rel=1e-6)


def _tracking_run(gains, n=300):
    c = RobustAdaptiveController(gains)
    out = []
    for k in range(n):
        t = k * T
        w = 2 * math.pi * 5.0
        x_d = 1e-5 + 5e-6 * math.sin(w * t)
        x = x_d + 2e-8 * math.sin(3.0 * w * t + 0.4)
        out.append(c.update(t, x, x_d, 5e-6 * w * math.cos(w * t),
                            -5e-6 * w * w * math.sin(w * t)))
        assert c.terms()['saturated'] == 0
    return out, c.phi_hat


def test_anti_windup_does_not_change_unsaturated_behaviour():
    on, phi_on = _tracking_run(Gains(anti_windup=True))
    off, phi_off = _tracking_run(Gains(anti_windup=False))
    assert on == off and phi_on == phi_off
    assert phi_on != Gains().phi_hat_0        # the run did adapt


def test_projection_upper_bound():
    # x = -1e-6, phi_dc = 5, wide limits (unsaturated): 5 + 1.838 = 6.838 -> clipped at 6.5
    hi = (1e3, 1e6, 1e9, 6.5)
    c, _ = _sat_step(-1e-6, 5.0, phi_hat_max=hi)
    assert c.phi_hat[3] == 6.5


def test_projection_lower_bound():
    # x = +1e-6, phi_dc = 5: 5 - 1.838 = 3.162 -> clipped at 4
    lo = (-1e3, -1e6, -1e9, 4.0)
    c, _ = _sat_step(1e-6, 5.0, phi_hat_min=lo)
    assert c.phi_hat[3] == 4.0


def test_projection_on_stiffness_estimate():
    # x_d = 1e-5, x = 1.3e-5 (eps = 1e-6): phi_k would become -260*1e-5*sigma < 0 -> clipped at 0
    lo = (-1e3, -1e6, 0.0, -1e3)
    c = _one_step(Gains(phi_hat_min=lo), 1.3e-5)
    assert c.phi_hat[2] == 0.0
    assert c.phi_hat[3] < 0.0                  # the other entries still adapt


# ==== dt semantics and bad inputs ===============================================================

def _twins():
    a, b = RobustAdaptiveController(), RobustAdaptiveController()
    for c in (a, b):
        c.update(0.0, 1e-6, 2e-6, 1e-3, 0.0)
        c.update(T, 1.5e-6, 2.4e-6, 1e-3, 0.0)
    return a, b


def test_dt_zero_returns_last_output_and_updates_nothing():
    a, b = _twins()
    last, terms, phi = a.last_output, a.terms(), a.phi_hat
    assert a.update(T, 9e-6, 0.0, 0.0, 0.0) == last
    assert a.terms() == terms and a.phi_hat == phi
    assert a.update(2 * T, 2e-6, 2.8e-6, 1e-3, 0.0) == b.update(2 * T, 2e-6, 2.8e-6, 1e-3, 0.0)


def test_negative_dt_raises_and_keeps_state():
    a, b = _twins()
    terms = a.terms()
    with pytest.raises(ValueError, match=r"t=0\.0001.*dt="):
        a.update(1e-4, 2e-6, 2.8e-6, 1e-3, 0.0)
    assert a.terms() == terms
    assert a.update(2 * T, 2e-6, 2.8e-6, 1e-3, 0.0) == b.update(2 * T, 2e-6, 2.8e-6, 1e-3, 0.0)


@pytest.mark.parametrize("index,name", list(enumerate(["t", "x", "x_d", "x_d_dot", "x_d_ddot"])))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_raises_naming_it_and_keeps_state(index, name, bad):
    a, b = _twins()
    args = [2 * T, 2e-6, 2.8e-6, 1e-3, 0.0]
    args[index] = bad
    with pytest.raises(ValueError, match=rf"^{name}=.*must be finite"):
        a.update(*args)
    assert a.update(2 * T, 2e-6, 2.8e-6, 1e-3, 0.0) == b.update(2 * T, 2e-6, 2.8e-6, 1e-3, 0.0)


def test_overflow_raises_instead_of_nan_and_keeps_state():
    # finite inputs whose error overflows: e_p = 1e308 - (-1e308) = inf
    c = RobustAdaptiveController()
    with pytest.raises(ValueError, match="overflow"):
        c.update(0.0, 1e308, -1e308, 0.0, 0.0)
    # nothing was committed: the next update is still a first call
    fresh = RobustAdaptiveController()
    assert c.update(0.0, 1e-6, 2e-6, 0.0, 0.0) == fresh.update(0.0, 1e-6, 2e-6, 0.0, 0.0)
    assert c.terms()['x_dot_hat'] == 0.0


def test_reset_restores_initial_state():
    g = Gains(phi_hat_0=(0.0, 1.0, 2.0, 3.0))
    c = RobustAdaptiveController(g)
    for k in range(5):
        c.update(k * T, 1e-6 * k, 0.0, 0.0, 0.0)
    c.reset()
    assert c.phi_hat == (0.0, 1.0, 2.0, 3.0)
    fresh = RobustAdaptiveController(g)
    # an earlier time is accepted (history cleared) and gives a first-call output
    assert c.update(0.0, 1e-6, 2e-6, 0.0, 0.0) == fresh.update(0.0, 1e-6, 2e-6, 0.0, 0.0)
    assert c.terms() == fresh.terms()


# ==== set_gains, set_enabled ===================================================================

def _running(gains=Gains()):
    c = RobustAdaptiveController(gains)
    # last state: x = 7e-6, x_d = 5e-6 -> e_p = 2e-6
    for k, x in enumerate((5e-6, 6e-6, 7e-6)):
        c.update(k * T, x, 5e-6, 0.0, 0.0)
    return c


def test_set_gains_bumpless_keeps_output_and_shifts_phi_dc():
    # k_p 5000 -> 8000 changes v_p by -3000*e_p = -6e-3 V at the last state; bumpless shifts
    # phi_hat_dc by +6e-3 V so the output at that state is unchanged
    c = _running()
    v_before, dc_before = c.last_output, c.phi_hat[3]
    c.set_gains(dataclasses.replace(Gains(), k_p=8000.0))
    assert c.terms()['v_in'] == pytest.approx(v_before, abs=1e-12)
    assert c.last_output == pytest.approx(v_before, abs=1e-12)
    assert c.phi_hat[3] == pytest.approx(dc_before + 6e-3, rel=1e-9)
    assert c.terms()['v_p'] == pytest.approx(-8000.0 * 2e-6, rel=1e-9)


def test_set_gains_not_bumpless_jumps():
    c = _running()
    v_before, dc_before = c.last_output, c.phi_hat[3]
    c.set_gains(dataclasses.replace(Gains(), k_p=8000.0), bumpless=False)
    assert c.last_output == pytest.approx(v_before - 6e-3, rel=1e-9)
    assert c.phi_hat[3] == dc_before


def test_set_gains_keeps_estimator_unless_its_settings_change():
    c = _running()
    est = c.velocity_estimator
    c.set_gains(dataclasses.replace(Gains(), k_v=300.0, velocity_cutoff_hz=100.0))
    assert c.velocity_estimator is est      # cutoff is not a setting of backward_difference
    c.set_gains(dataclasses.replace(Gains(), velocity_estimator="filtered_difference"))
    assert isinstance(c.velocity_estimator, FilteredDifference)
    # primed with the last sample (t = 8e-4, x = 7e-6, x_dot_hat = 2.5e-3): one more sample at
    # the same slope gives a*2.5e-3 + (1-a)*2.5e-3 = 2.5e-3, not a first-call 0
    c.update(3 * T, 8e-6, 5e-6, 0.0, 0.0)
    assert c.terms()['x_dot_hat'] == pytest.approx(2.5e-3, rel=1e-9)


def test_set_gains_before_first_update_takes_new_phi_hat_0():
    c = RobustAdaptiveController()
    c.set_gains(Gains(phi_hat_0=(0.0, 0.0, 0.0, 2.0)))
    assert c.phi_hat == (0.0, 0.0, 0.0, 2.0)


def test_set_gains_rejects_non_gains():
    with pytest.raises(TypeError):
        RobustAdaptiveController().set_gains({"k_p": 1.0})


def test_disabled_returns_safe_voltage_freezes_adaptation_tracks_velocity():
    c = _running()
    phi = c.phi_hat
    c.set_enabled(False, safe_voltage=2.0)
    assert c.last_output == 2.0
    assert c.update(3 * T, 8e-6, 5e-6, 0.0, 0.0) == 2.0
    assert c.update(4 * T, 9e-6, 5e-6, 0.0, 0.0) == 2.0
    assert c.update(4 * T, 9e-6, 5e-6, 0.0, 0.0) == 2.0       # dt == 0 while disabled
    assert c.phi_hat == phi
    assert c.terms()['x_dot_hat'] == pytest.approx(1e-6 / T, rel=1e-9)   # estimator tracks
    assert not c.enabled


def test_re_enable_is_bumpless():
    c = _running()
    c.set_enabled(False, safe_voltage=2.0)
    c.update(3 * T, 8e-6, 5e-6, 0.0, 0.0)
    c.set_enabled(True)
    # first output after re-enabling continues from the applied 2.0 V (phi_hat_dc shifted)
    assert c.update(4 * T, 9e-6, 5e-6, 0.0, 0.0) == pytest.approx(2.0, abs=1e-12)
    dc = c.phi_hat[3]
    # then the law runs again (the output moves, phi_hat adapts)
    v = c.update(5 * T, 9e-6, 5e-6, 0.0, 0.0)
    assert v != pytest.approx(2.0, abs=1e-3)
    assert c.phi_hat[3] != dc


def test_set_enabled_rejects_bad_safe_voltage():
    c = RobustAdaptiveController()
    for bad in (math.nan, 200.0, -21.0):
        with pytest.raises(ValueError, match="safe_voltage"):
            c.set_enabled(False, safe_voltage=bad)
    assert c.enabled


# ==== Gains validation =========================================================================

def test_gain_error_message_exact():
    with pytest.raises(ParamError) as e:
        Gains(alpha=-1)
    assert str(e.value) == "alpha=-1.0: must be > 0"
    assert (e.value.name, e.value.value, e.value.rule) == ("alpha", -1.0, "must be > 0")
    assert isinstance(e.value, ValueError)


def test_eq20_d_rule_message_exact():
    # d >= delta_v_hd + epsilon_robust = 30 + 1 = 31
    with pytest.raises(ParamError) as e:
        Gains(d=20.0)
    assert str(e.value) == "d=20.0: must be >= delta_v_hd + epsilon_robust = 31.0 (eq. 20)"
    Gains(d=31.0)                  # the boundary is allowed
    Gains(delta_v_hd=10.0, d=11.0)


@pytest.mark.parametrize("kwargs,name,fragment", [
    ({"epsilon": 0.0}, "epsilon", "epsilon=0.0: must be > 0"),
    ({"alpha": 0}, "alpha", "alpha=0.0: must be > 0"),
    ({"boundary_layer": -0.1}, "boundary_layer", "boundary_layer=-0.1: must be > 0"),
    ({"m_eq": 0.0}, "m_eq", "m_eq=0.0: must be > 0"),
    ({"k_s": -150.0}, "k_s", "k_s=-150.0: must be > 0"),
    ({"epsilon_robust": 0.0, "d": 30.0}, "epsilon_robust", "epsilon_robust=0.0: must be > 0"),
    ({"velocity_cutoff_hz": 0.0}, "velocity_cutoff_hz", "velocity_cutoff_hz=0.0: must be > 0"),
    ({"K_inv": (1.0, 1.0, 0.0, 1.0)}, "K_inv", "K_inv[2]=0.0: must be > 0"),
    ({"K_inv": (1.0, 1.0, 1.0)}, "K_inv", "must have 4 elements"),
    ({"phi_hat_0": 3.0}, "phi_hat_0", "must be a sequence of 4 numbers"),
    ({"k_p": math.nan}, "k_p", "k_p=nan: must be finite"),
    ({"f_e": math.inf}, "f_e", "f_e=inf: must be finite"),
    ({"K_inv": (math.inf, 1.0, 1.0, 1.0)}, "K_inv", "K_inv[0]=inf: must be finite"),
    ({"k_v": "200"}, "k_v", "k_v='200': must be a real number"),
    ({"k_p": True}, "k_p", "must be a real number"),
    ({"delta_v_hd": -1.0}, "delta_v_hd", "delta_v_hd=-1.0: must be >= 0"),
    ({"v_min": 120.0, "v_max": 100.0}, "v_min", "v_min=120.0: must be < v_max = 100.0"),
    ({"v_min": 5.0, "v_max": 5.0}, "v_min", "must be < v_max"),
    ({"phi_hat_min": (0.0, 0.0, 0.0, 2.0), "phi_hat_max": (1.0, 1.0, 1.0, 1.0)},
     "phi_hat_min", "phi_hat_min[3]=2.0: must be <= phi_hat_max[3] = 1.0"),
    ({"phi_hat_0": (0.0, 2e6, 0.0, 0.0)}, "phi_hat_0",
     "phi_hat_0[1]=2000000.0: must be within [phi_hat_min[1], phi_hat_max[1]]"),
    ({"switching": "tanh"}, "switching", "switching='tanh': must be one of"),
    ({"velocity_estimator": "kalman"}, "velocity_estimator",
     "velocity_estimator='kalman': must be one of"),
    ({"alpha_beta": (2.5, 0.1)}, "alpha_beta", "alpha_beta[0]=2.5: must be in (0, 2)"),
    ({"alpha_beta": (0.5, 3.5)}, "alpha_beta", "alpha_beta[1]=3.5: must be in (0, 4 - 2"),
    ({"alpha_beta": (0.5,)}, "alpha_beta", "must have 2 elements"),
    ({"anti_windup": "yes"}, "anti_windup", "anti_windup='yes': must be a bool"),
    ({"adaptation": 1}, "adaptation", "must be a bool"),
    ({"robust": None}, "robust", "must be a bool"),
])
def test_validation_rules_name_the_parameter(kwargs, name, fragment):
    with pytest.raises(ParamError) as e:
        Gains(**kwargs)
    assert e.value.name == name
    assert fragment in str(e.value)
    assert str(e.value).startswith(name)


def test_gains_accept_ints_and_lists():
    g = Gains(k_p=5000, K_inv=[1, 2, 3, 4], phi_hat_0=[0, 0, 0, 1], alpha_beta=[0.5, 0.1])
    assert type(g.k_p) is float
    assert g.K_inv == (1.0, 2.0, 3.0, 4.0) and all(type(v) is float for v in g.K_inv)
    assert g.phi_hat_0 == (0.0, 0.0, 0.0, 1.0) and isinstance(g.phi_hat_0, tuple)
    assert g.alpha_beta == (0.5, 0.1)
    assert type(Gains(k_p=np.int64(7)).k_p) is float          # numpy scalars too (YAML/arrays)
    assert hash(g) == hash(Gains(k_p=5000.0, K_inv=(1.0, 2.0, 3.0, 4.0),
                                 phi_hat_0=(0.0, 0.0, 0.0, 1.0)))


def test_default_gains_are_the_paper_values():
    g = Gains()
    assert (g.k_p, g.k_v, g.K_inv, g.epsilon, g.alpha, g.m_eq, g.boundary_layer) == \
        (5000.0, 200.0, (6.5e5,) * 4, 1e-6, 1e-2, 0.1, 0.16)
    assert (g.delta_v_hd, g.epsilon_robust, g.d, g.k_s, g.f_e, g.phi_hat_0) == \
        (30.0, 1.0, 31.0, 150.0, 0.0, (0.0,) * 4)


# ==== stability conditions (32), (34) ==========================================================

def test_stability_paper_gains_pass_with_hand_margins():
    # m* = 0.105 - 0.1 = 0.005
    # (32a) rhs = 2*(1e-2)^2*0.005/(1e-6)^2 - 2e6 = 1e6 - 2e6 = -1e6, margin 5000+1e6 = 1.005e6
    # (32b) rhs = -3000, margin 3200; (34a) rhs = -2e6, margin 2.005e6
    # (34b) rhs = 1e-2*0.005/1e-6 - 3000 = 50 - 3000 = -2950, margin 3150; m*: margin 0.005
    r = check_stability(Gains(), 0.105, 3000.0, 2e6)
    assert r.ok and r.failures() == []
    margins = [c.margin for c in r.conditions]
    assert margins == pytest.approx([1.005e6, 3200.0, 2.005e6, 3150.0, 0.005], rel=1e-9)
    labels = [c.label for c in r.conditions]
    assert [lab.split()[0] for lab in labels[:4]] == ["(32a)", "(32b)", "(34a)", "(34b)"]
    assert "m*" in labels[4]
    label, lhs, rhs, margin, ok = r.conditions[0]        # plain (label, lhs, rhs, margin, ok)
    assert (lhs, ok) == (5000.0, True) and rhs == pytest.approx(-1e6, rel=1e-9)


def test_stability_fails_32a():
    # m_hat = 0.2 -> m* = 0.1: (32a) rhs = 2e-4*0.1/1e-12 - 2e6 = 2e7 - 2e6 = 1.8e7,
    # margin 5000 - 1.8e7 = -1.7995e7; (34b) rhs = 1000 - 3000 = -2000 still holds
    r = check_stability(Gains(), 0.2, 3000.0, 2e6)
    assert not r.ok
    (f,) = r.failures()
    assert f.label.startswith("(32a)")
    assert f.margin == pytest.approx(-1.7995e7, rel=1e-9)
    assert "FAIL" in str(r) and "(32a)" in str(r) and "-1.7995e+07" in str(r)


def test_stability_fails_34b():
    # m_hat = 0.15, b_hat = 0, k_hat = 2e7: m* = 0.05,
    # (32a) rhs = 2e-4*0.05/1e-12 - 2e7 = 1e7 - 2e7 = -1e7 (holds),
    # (34b) rhs = 1e-2*0.05/1e-6 - 0 = 500 > k_v = 200: margin -300
    r = check_stability(Gains(), 0.15, 0.0, 2e7)
    (f,) = r.failures()
    assert f.label.startswith("(34b)")
    assert f.margin == pytest.approx(-300.0, rel=1e-9)
    assert "(34b)" in str(r) and "-300" in str(r)


def test_stability_fails_negative_m_star():
    # m_hat = 0.05 < m_eq = 0.1: m* = -0.05, the proof does not cover it
    r = check_stability(Gains(), 0.05, 3000.0, 2e6)
    (f,) = r.failures()
    assert "m*" in f.label and f.margin == pytest.approx(-0.05, rel=1e-9)


# ==== Lyapunov functions (31)/(28), (35), (39) ================================================

def test_lyapunov_by_hand():
    # e_p = -3e-6, e_p_dot = 2e-3, eps = 4e-6 (rho = 1e-6, s = -0.6), m = 0.2 (m* = 0.1),
    # b = 3000, k = 2e6, k_p = 5000, k_v = 200, alpha = 0.01:
    # u1 (28) = 1/2*0.1*4e-6 + 0.01*3200*1e-6 + 1/2*2.005e6*9e-12 + 0.01*0.1*(-0.6)*2e-3
    #         = 2e-7 + 3.2e-5 + 9.0225e-6 - 1.2e-6 = 4.00225e-5
    # (31) gives the same: 1/4*0.1*(2e-3 - 0.012)^2 + 1/4*0.1*4e-6
    #         + (1.0025e6 - 1e-4*0.1/25e-12)*9e-12 + 3.2e-5
    #         = 2.5e-6 + 1e-7 + 5.4225e-6 + 3.2e-5 = 4.00225e-5
    # u2 (35), K_inv = (1, 2, 4, 8), dphi = (-0.1, 2, -4, 1):
    #         1/2*(0.01/1 + 4/2 + 16/4 + 1/8) = 1/2*6.135 = 3.0675
    # u3 (39) = 1/2*0.1*(-4e-3)^2 = 8e-7
    g = Gains(epsilon=4e-6, K_inv=(1, 2, 4, 8))
    u1, u2, u3 = lyapunov(-3e-6, 2e-3, -4e-3, (0.0, 0.0, 0.0, 0.0), (0.1, -2.0, 4.0, -1.0),
                          g, 0.2, 3000.0, 2e6)
    assert u1 == pytest.approx(4.00225e-5, rel=1e-9)
    assert u2 == pytest.approx(3.0675, rel=1e-12)
    assert u3 == pytest.approx(8e-7, rel=1e-12)


@pytest.mark.parametrize("e,ed", [(1e-7, -3e-4), (-5e-6, 1e-3), (2e-5, 4e-2), (0.0, 1e-3)])
def test_lyapunov_u1_eq28_equals_eq31(e, ed):
    g = Gains()
    m, b, k = 0.105, 3000.0, 2e6
    ms = m - g.m_eq
    eq31 = (0.25 * ms * (ed + 2 * g.alpha * s(e, g.epsilon)) ** 2 + 0.25 * ms * ed ** 2
            + ((k + g.k_p) / 2 - g.alpha ** 2 * ms / (g.epsilon ** 2 + e ** 2)) * e ** 2
            + g.alpha * (b + g.k_v) * rho(e, g.epsilon))
    u1, _, _ = lyapunov(e, ed, 0.0, (0.0,) * 4, (0.0,) * 4, g, m, b, k)
    assert u1 == pytest.approx(eq31, rel=1e-9)


# ==== property test ============================================================================

def _pos(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def gains_strategy(draw):
    delta_v_hd = draw(_pos(0.0, 50.0))
    eps_r = draw(_pos(0.1, 5.0))
    v_min = draw(_pos(-50.0, 0.0))
    return Gains(
        k_p=draw(_pos(0.0, 1e5)), k_v=draw(_pos(0.0, 1e3)),
        K_inv=tuple(draw(_pos(1.0, 1e7)) for _ in range(4)),
        epsilon=draw(_pos(1e-8, 1e-4)), alpha=draw(_pos(1e-4, 1.0)),
        m_eq=draw(_pos(1e-3, 1.0)), boundary_layer=draw(_pos(1e-3, 1.0)),
        delta_v_hd=delta_v_hd, epsilon_robust=eps_r,
        d=delta_v_hd + eps_r + draw(_pos(0.0, 20.0)),
        k_s=draw(_pos(1.0, 1e3)), f_e=draw(_pos(-5.0, 5.0)),
        switching=draw(st.sampled_from(("sat", "sign"))),
        v_min=v_min, v_max=v_min + draw(_pos(1.0, 200.0)),
        anti_windup=draw(st.booleans()), adaptation=draw(st.booleans()),
        robust=draw(st.booleans()),
        velocity_estimator=draw(st.sampled_from(law.VELOCITY_ESTIMATORS)),
        velocity_cutoff_hz=draw(_pos(10.0, 2000.0)),
    )


step = st.tuples(_pos(1e-6, 1e-2), _pos(-1e-3, 1e-3), _pos(-1e-3, 1e-3), _pos(-1.0, 1.0),
                 _pos(-100.0, 100.0))


@settings(max_examples=150, deadline=None)
@given(gains_strategy(), st.lists(step, min_size=1, max_size=30))
def test_output_always_finite_and_within_limits(gains, steps):
    c = RobustAdaptiveController(gains)
    t = 0.0
    for dt, x, x_d, v_d, a_d in steps:
        t += dt
        v = c.update(t, x, x_d, v_d, a_d)
        assert math.isfinite(v)
        assert gains.v_min <= v <= gains.v_max
        assert all(lo <= p <= hi for p, lo, hi in
                   zip(c.phi_hat, gains.phi_hat_min, gains.phi_hat_max))

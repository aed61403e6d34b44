"""Velocity estimators (piezo_control/core/velocity.py): exact values, delays, dt semantics."""

import math
import random

import pytest

from piezo_control.core.velocity import (VELOCITY_ESTIMATORS, AlphaBeta, BackwardDifference,
                                    FilteredDifference, make_velocity_estimator)

T = 4e-4            # 2.5 kHz
FS = 2500.0
ALL = (BackwardDifference, FilteredDifference, AlphaBeta)


def _run(est, ts, xs):
    return [est.update(t, x) for t, x in zip(ts, xs)]


# ---- common dt semantics ----------------------------------------------------------------------

@pytest.mark.parametrize("cls", ALL)
def test_first_update_returns_zero(cls):
    assert cls().update(0.3, 1.7e-5) == 0.0


@pytest.mark.parametrize("cls", ALL)
def test_dt_zero_returns_last_estimate_and_changes_nothing(cls):
    a, b = cls(), cls()
    for est in (a, b):
        est.update(0.0, 0.0)
        est.update(T, 1e-6)
    last = a.update(2 * T, 3e-6)
    b.update(2 * T, 3e-6)
    # same instant again with another position: ignored
    assert a.update(2 * T, 9e-6) == last
    # and the history is untouched: both continue identically
    assert a.update(3 * T, 4e-6) == b.update(3 * T, 4e-6)


@pytest.mark.parametrize("cls", ALL)
def test_negative_dt_raises_and_keeps_state(cls):
    a, b = cls(), cls()
    for est in (a, b):
        est.update(0.0, 0.0)
        est.update(T, 1e-6)
    with pytest.raises(ValueError, match=r"t=0\.0002.*dt="):
        a.update(T / 2, 5e-6)
    assert a.update(2 * T, 3e-6) == b.update(2 * T, 3e-6)


@pytest.mark.parametrize("cls", ALL)
@pytest.mark.parametrize("bad", [(math.nan, 1e-6), (2 * T, math.nan), (2 * T, math.inf),
                                 (math.inf, 1e-6)])
def test_non_finite_input_raises_and_keeps_state(cls, bad):
    a, b = cls(), cls()
    for est in (a, b):
        est.update(0.0, 0.0)
        est.update(T, 1e-6)
    with pytest.raises(ValueError, match="finite"):
        a.update(*bad)
    assert a.update(2 * T, 3e-6) == b.update(2 * T, 3e-6)


@pytest.mark.parametrize("cls", ALL)
def test_non_finite_first_input_raises(cls):
    est = cls()
    with pytest.raises(ValueError, match="finite"):
        est.update(0.0, math.nan)
    assert est.update(0.0, 1e-6) == 0.0      # still a first update


@pytest.mark.parametrize("cls", ALL)
def test_reset_forgets_history(cls):
    est = cls()
    est.update(0.0, 0.0)
    est.update(T, 1e-6)
    est.reset()
    assert est.update(5.0, 2e-6) == 0.0      # a first update again, even at a later time
    est.reset()
    assert est.update(0.0, 0.0) == 0.0       # and an earlier time is no longer "dt < 0"


@pytest.mark.parametrize("cls", ALL)
def test_undo_reverts_last_update(cls):
    a, b = cls(), cls()
    for est in (a, b):
        est.update(0.0, 0.0)
        est.update(T, 1e-6)
    a.update(2 * T, 7e-6)
    a.undo()
    assert a.update(2 * T, 3e-6) == b.update(2 * T, 3e-6)


@pytest.mark.parametrize("cls", (BackwardDifference, FilteredDifference))
def test_prime_sets_last_sample(cls):
    est = cls()
    est.prime(1.0, 2e-6, 1e-3)
    # the next update differences against (1.0, 2e-6): a slope of 1e-3 m/s. Backward difference:
    # exactly 1e-3; filtered: a*1e-3 + (1-a)*1e-3 = 1e-3 (the filter state was primed at 1e-3).
    assert est.update(1.0 + T, 2e-6 + 4e-7) == pytest.approx(1e-3, rel=1e-9)


def test_prime_alpha_beta():
    est = AlphaBeta(0.5, 0.1)
    est.prime(1.0, 2e-6, 1e-3)
    # x_p = 2e-6 + 4e-4*1e-3 = 2.4e-6 = measured -> residual 0 -> v_hat stays 1e-3
    assert est.update(1.0 + T, 2.4e-6) == pytest.approx(1e-3, rel=1e-9)


# ---- backward difference ----------------------------------------------------------------------

def test_backward_difference_exact_on_ramp():
    # x = 2e-3 t: every difference is 2e-3 m/s (zero error on a ramp)
    est = BackwardDifference()
    ts = [k * T for k in range(6)]
    v = _run(est, ts, [2e-3 * t for t in ts])
    assert v[0] == 0.0
    assert v[1:] == pytest.approx([2e-3] * 5, rel=1e-12)


def test_backward_difference_half_sample_delay_on_parabola():
    # x = A t^2/2, A = 0.07: v_k = A (t_k^2 - t_{k-1}^2)/(2T) = A (t_k - T/2).
    # t = 8e-4: x = 0.035*6.4e-7 = 2.24e-8, previous 0.035*1.6e-7 = 5.6e-9,
    # v = 1.68e-8/4e-4 = 4.2e-5 = 0.07*(8e-4 - 2e-4): the true velocity half a sample earlier.
    est = BackwardDifference()
    est.update(T, 0.035 * T * T)
    assert est.update(2 * T, 0.035 * 4 * T * T) == pytest.approx(4.2e-5, rel=1e-12)
    assert est.delay_s(FS) == 2e-4


def test_backward_difference_uses_actual_dt():
    est = BackwardDifference()
    est.update(0.0, 0.0)
    # dt = 1e-3, dx = 3e-6 -> 3e-3 m/s
    assert est.update(1e-3, 3e-6) == pytest.approx(3e-3, rel=1e-12)


# ---- filtered difference ----------------------------------------------------------------------

A_500 = math.exp(-T * 2 * math.pi * 500.0)    # = exp(-0.4 pi) = 0.2846095433360293


def test_filtered_difference_ramp_exact_values():
    # slope c = 1e-3 m/s, f_c = 500 Hz, a = exp(-4e-4*2*pi*500) = 0.28460954...
    # v_0 = 0 (first), v_1 = (1-a) c = 7.1539046e-4, v_2 = (1-a^2) c = 9.1899741e-4,
    # v_3 = (1-a^3) c = 9.7694589e-4
    est = FilteredDifference(500.0)
    ts = [k * T for k in range(4)]
    v = _run(est, ts, [1e-3 * t for t in ts])
    assert v[0] == 0.0
    assert v[1] == pytest.approx(7.153904566639707e-4, rel=1e-9)
    assert v[2] == pytest.approx(9.189974078420569e-4, rel=1e-9)
    assert v[3] == pytest.approx(9.769458892368932e-4, rel=1e-9)


def test_filtered_difference_discretised_for_actual_dt():
    # one step of 2T equals two steps of T for the same constant slope (exact discretisation):
    # after v_1 = (1-a) c, a step of 8e-4 has a' = exp(-8e-4*2*pi*500) = a^2 = 0.0810026, so
    # v = a^2 (1-a) c + (1-a^2) c = (1-a^3) c = 9.7694589e-4 (= v_3 of the uniform ramp).
    est = FilteredDifference(500.0)
    est.update(0.0, 0.0)
    est.update(T, 1e-3 * T)
    assert est.update(3 * T, 1e-3 * 3 * T) == pytest.approx(9.769458892368932e-4, rel=1e-9)


def test_filtered_difference_delay_on_parabola():
    # steady delay D = T/2 + T a/(1-a) = 2e-4 + 4e-4*0.2846095/0.7153905 = 3.591352e-4 s
    # (about 1/(2 pi f_c) = 3.183e-4; the half-sample of the difference is absorbed).
    est = FilteredDifference(500.0)
    acc = 0.07
    v = 0.0
    for k in range(200):
        t = k * T
        v = est.update(t, 0.5 * acc * t * t)
    delay = (acc * t - v) / acc
    assert est.delay_s(FS) == pytest.approx(3.591352194790122e-4, rel=1e-9)
    assert delay == pytest.approx(est.delay_s(FS), rel=1e-6)


def test_filtered_difference_rejects_bad_cutoff():
    for bad in (0.0, -5.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="cutoff_hz"):
            FilteredDifference(bad)


# ---- alpha-beta ----------------------------------------------------------------------------

def test_alpha_beta_exact_first_steps():
    # (alpha, beta) = (0.5, 0.1), dt = 1e-3.
    # k=0: x_hat = 0, v_hat = 0.
    # k=1, x = 1e-6: x_p = 0, r = 1e-6, x_hat = 0.5e-6, v_hat = 0 + (0.1/1e-3)*1e-6 = 1e-4
    # k=2, x = 2e-6: x_p = 0.5e-6 + 1e-3*1e-4 = 0.6e-6, r = 1.4e-6, x_hat = 1.3e-6,
    #      v_hat = 1e-4 + 100*1.4e-6 = 2.4e-4
    est = AlphaBeta(0.5, 0.1)
    assert est.update(0.0, 0.0) == 0.0
    assert est.update(1e-3, 1e-6) == pytest.approx(1e-4, rel=1e-12)
    assert est.update(2e-3, 2e-6) == pytest.approx(2.4e-4, rel=1e-12)


def test_alpha_beta_zero_lag_on_ramp_after_convergence():
    # poles of the error dynamics: z^2 - (2 - a - b) z + (1 - a) = z^2 - 1.4 z + 0.5,
    # |z| = sqrt(0.5) = 0.707: after 200 samples the error is ~1e-30 of the initial one.
    est = AlphaBeta(0.5, 0.1)
    for k in range(200):
        v = est.update(k * T, 1e-5 + 1.1e-3 * k * T)
    assert v == pytest.approx(1.1e-3, rel=1e-9)


def test_alpha_beta_delay_on_parabola():
    # velocity lag A T (alpha - beta/2)/beta = 0.07*4e-4*4.5 = 1.26e-4 m/s,
    # i.e. a delay of 4.5 samples = 1.8e-3 s
    est = AlphaBeta(0.5, 0.1)
    acc = 0.07
    for k in range(300):
        t = k * T
        v = est.update(t, 0.5 * acc * t * t)
    assert acc * t - v == pytest.approx(1.26e-4, rel=1e-6)
    assert est.delay_s(FS) == pytest.approx(1.8e-3, rel=1e-12)


def test_alpha_beta_noise_gain_matches_docstring():
    # white position noise std s -> velocity std (s/T) sqrt(2 b^2/(a (4 - 2a - b)))
    # = (s/T) sqrt(0.02/1.45) = 0.11744 s/T (backward difference: sqrt(2) s/T = 1.414 s/T)
    rng = random.Random(7)
    s_noise = 1e-9
    est = AlphaBeta(0.5, 0.1)
    vs = [est.update(k * T, rng.gauss(0.0, s_noise)) for k in range(40000)][100:]
    mean = sum(vs) / len(vs)
    std = math.sqrt(sum((v - mean) ** 2 for v in vs) / len(vs))
    assert std * T / s_noise == pytest.approx(0.1174440439029407, rel=0.05)


@pytest.mark.parametrize("ab", [(0.0, 0.1), (2.0, 0.1), (0.5, 0.0), (0.5, 3.0), (math.nan, 0.1)])
def test_alpha_beta_rejects_unstable_gains(ab):
    with pytest.raises(ValueError, match="alpha|beta"):
        AlphaBeta(*ab)


# ---- factory ---------------------------------------------------------------------------------

def test_factory_builds_each_name():
    kinds = [type(make_velocity_estimator(n, cutoff_hz=100.0, alpha_beta=(0.4, 0.05)))
             for n in VELOCITY_ESTIMATORS]
    assert kinds == [BackwardDifference, FilteredDifference, AlphaBeta]
    assert make_velocity_estimator("filtered_difference", cutoff_hz=100.0).cutoff_hz == 100.0
    ab = make_velocity_estimator("alpha_beta", alpha_beta=(0.4, 0.05))
    assert (ab.alpha, ab.beta) == (0.4, 0.05)


def test_factory_rejects_unknown_name():
    with pytest.raises(ValueError, match="velocity_estimator='kalman'"):
        make_velocity_estimator("kalman")

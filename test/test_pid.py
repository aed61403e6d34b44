"""Tests of piezo_control.core.pid: the control_toolbox-style PID baseline."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_control.core.law import RobustAdaptiveController
from piezo_control.core.pid import PID_PARAM_NAMES, TERM_NAMES, Pid, PidGains, pid_gains_from
from piezo_control.core.rules import ParamError
from piezo_control.core.velocity import FilteredDifference

BD = dict(velocity_estimator="backward_difference")


def make(**kw):
    base = dict(p=0.0, i=0.0, d=0.0, **BD)
    base.update(kw)
    return Pid(PidGains(**base))


# --- proportional ------------------------------------------------------------------------------

def test_p_only_output_is_p_times_x_d_minus_x():
    pid = make(p=1e6)
    # error = 3e-6 - 1e-6 = 2e-6 m; 1e6 V/m * 2e-6 m = 2 V
    v = pid.update(0.0, 1e-6, 3e-6, 0.0, 0.0)
    assert v == pytest.approx(2.0, rel=1e-12)
    t = pid.terms()
    assert t["e_p"] == pytest.approx(-2e-6, rel=1e-12)   # law convention x - x_d
    assert t["v_p"] == pytest.approx(2.0, rel=1e-12)
    assert t["v_i"] == 0.0 and t["v_d"] == 0.0 and t["saturated"] == 0


# --- integral ----------------------------------------------------------------------------------

def test_integral_accumulates_i_dt_error_with_the_error_at_the_end_of_the_step():
    pid = make(i=100.0)
    assert pid.update(0.0, 0.0, 1.0, 0.0, 0.0) == 0.0    # first call: no step to integrate
    # t = 0.5, error 1: 0.5 s * 100 * 1 = 50 V
    assert pid.update(0.5, 0.0, 1.0, 0.0, 0.0) == pytest.approx(50.0)
    # t = 1.0, error 0.5: 50 + 0.5 * 100 * 0.5 = 75 V
    assert pid.update(1.0, 0.5, 1.0, 0.0, 0.0) == pytest.approx(75.0)
    assert pid.i_term == pytest.approx(75.0)


def test_integral_term_is_clamped_to_i_clamp():
    pid = make(i=100.0, i_clamp_max=10.0)
    pid.update(0.0, 0.0, 1.0, 0.0, 0.0)
    # 0 + 0.5 * 100 * 1 = 50 -> clamped to 10
    assert pid.update(0.5, 0.0, 1.0, 0.0, 0.0) == 10.0
    assert pid.i_term == 10.0


# --- output clamp and anti-windup --------------------------------------------------------------

def test_output_is_clamped_and_flagged():
    pid = make(p=100.0)
    v = pid.update(0.0, 0.0, 2.0, 0.0, 0.0)     # 100 * 2 = 200 V > 120 V
    assert v == 120.0
    t = pid.terms()
    assert t["v_in_unsat"] == 200.0 and t["saturated"] == 1
    v = pid.update(0.5, 2.0, 1.0, 0.0, 0.0)     # 100 * (1 - 2) = -100 V < -20 V
    assert v == -20.0 and pid.terms()["saturated"] == -1


def test_conditional_integration_freezes_an_increment_that_deepens_saturation():
    pid = make(p=200.0, i=100.0, anti_windup="conditional")
    pid.update(0.0, 0.0, 1.0, 0.0, 0.0)
    # P alone 200 * 1 = 200 V > 120: the +50 V increment would deepen it -> frozen
    assert pid.update(0.5, 0.0, 1.0, 0.0, 0.0) == 120.0
    assert pid.i_term == 0.0


def test_conditional_integration_keeps_an_increment_leading_back_inside():
    pid = make(p=100.0, i=100.0, ff_velocity=200.0, anti_windup="conditional")
    pid.update(0.0, 0.2, 0.0, 1.0, 0.0)
    # feed-forward 200 * 1 = 200 V saturates high; the error x_d - x = -0.2 gives P = -20 V and
    # the increment 0.5 * 100 * (-0.2) = -10 V, which leads back inside: kept although the
    # output (200 - 20 - 10 = 170 V) is still saturated
    assert pid.update(0.5, 0.2, 0.0, 1.0, 0.0) == 120.0
    assert pid.i_term == pytest.approx(-10.0)
    assert pid.terms()["v_in_unsat"] == pytest.approx(170.0)


def test_without_anti_windup_the_integral_winds_up_while_saturated():
    pid = make(p=200.0, i=100.0, anti_windup="none")
    pid.update(0.0, 0.0, 1.0, 0.0, 0.0)
    assert pid.update(0.5, 0.0, 1.0, 0.0, 0.0) == 120.0
    assert pid.i_term == pytest.approx(50.0)     # 0.5 * 100 * 1, unchecked


def test_back_calculation_bleeds_the_excess_with_the_tracking_time_constant():
    pid = make(p=200.0, i=100.0, anti_windup="back_calculation", tracking_time_constant=1.0)
    pid.update(0.0, 0.0, 1.0, 0.0, 0.0)          # first call: no dt, no correction
    assert pid.update(0.5, 0.0, 1.0, 0.0, 0.0) == 120.0
    # i_term = 0.5*100*1 = 50 in this output (v_unsat = 250); then
    # i_term += dt/T_t (v - v_unsat) = 50 + 0.5/1 * (120 - 250) = -15 for the next sample
    assert pid.terms()["v_i"] == pytest.approx(50.0)
    assert pid.terms()["v_in_unsat"] == pytest.approx(250.0)
    assert pid.i_term == pytest.approx(-15.0)


def test_default_tracking_time_constant_follows_control_toolbox():
    # d > 0: sqrt(d / i) = sqrt(400 / 100) = 2 s; d = 0: p / i = 300 / 100 = 3 s
    assert PidGains(p=300.0, i=100.0, d=400.0).effective_tracking_time_constant() == 2.0
    assert PidGains(p=300.0, i=100.0, d=0.0).effective_tracking_time_constant() == 3.0
    assert PidGains(p=300.0, i=100.0, tracking_time_constant=0.5) \
        .effective_tracking_time_constant() == 0.5
    assert math.isinf(PidGains(p=300.0, i=0.0).effective_tracking_time_constant())


# --- derivative and feed-forward ---------------------------------------------------------------

def test_derivative_acts_on_desired_velocity_minus_estimated_velocity():
    pid = make(d=10.0)
    # first call: estimate 0; 10 * (0.5 - 0) = 5 V
    assert pid.update(0.0, 0.0, 0.0, 0.5, 0.0) == pytest.approx(5.0)
    # backward difference (1 - 0) / 0.5 = 2 m/s; 10 * (0.5 - 2) = -15 V
    v = pid.update(0.5, 1.0, 1.0, 0.5, 0.0)
    assert v == pytest.approx(-15.0)
    assert pid.terms()["x_dot_hat"] == pytest.approx(2.0)
    assert pid.terms()["e_p_dot"] == pytest.approx(1.5)


def test_derivative_uses_the_filtered_estimator_by_default():
    pid = Pid(PidGains(p=0.0, i=0.0, d=10.0, velocity_cutoff_hz=100.0))
    ref = FilteredDifference(100.0)
    xs = [0.0, 1e-6, 3e-6, 6e-6]
    for k, x in enumerate(xs):
        t = k * 4e-4
        v = pid.update(t, x, x, 0.0, 0.0)
        assert v == pytest.approx(-10.0 * ref.update(t, x), rel=1e-12, abs=1e-15)


def test_feed_forward_is_off_by_default_and_adds_velocity_and_acceleration_terms():
    assert make().update(0.0, 0.0, 0.0, 1.0, 2.0) == 0.0
    pid = make(ff_velocity=2.0, ff_acceleration=3.0)
    # 2 * 1 + 3 * 2 = 8 V
    assert pid.update(0.0, 0.0, 0.0, 1.0, 2.0) == pytest.approx(8.0)
    assert pid.terms()["v_ff"] == pytest.approx(8.0)


# --- dt semantics ------------------------------------------------------------------------------

def test_dt_zero_returns_the_last_output_and_integrates_nothing():
    pid = make(p=10.0, i=100.0)
    pid.update(0.0, 0.0, 1.0, 0.0, 0.0)
    v = pid.update(0.5, 0.0, 1.0, 0.0, 0.0)       # 10 + 50 = 60 V
    assert pid.update(0.5, 0.0, 0.2, 0.0, 0.0) == v == pytest.approx(60.0)
    assert pid.i_term == pytest.approx(50.0)


def test_negative_dt_raises_and_leaves_the_state_unchanged():
    pid = make(p=10.0, i=100.0)
    pid.update(0.0, 0.0, 1.0, 0.0, 0.0)
    pid.update(0.5, 0.0, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="dt"):
        pid.update(0.25, 0.0, 1.0, 0.0, 0.0)
    assert pid.i_term == pytest.approx(50.0)
    assert pid.update(1.0, 0.0, 1.0, 0.0, 0.0) == pytest.approx(10.0 + 100.0)  # continues


@pytest.mark.parametrize("bad", ["t", "x", "x_d", "x_d_dot", "x_d_ddot"])
def test_non_finite_input_raises_naming_it(bad):
    pid = make(p=1.0)
    args = dict(t=0.0, x=0.0, x_d=0.0, x_d_dot=0.0, x_d_ddot=0.0)
    args[bad] = math.nan
    with pytest.raises(ValueError, match=bad):
        pid.update(**args)
    assert pid.last_output == 0.0


# --- bumpless transfer, enable, reset ----------------------------------------------------------

def _pi_at_60_volts():
    pid = make(p=10.0, i=100.0)
    pid.update(0.0, 0.0, 1.0, 0.0, 0.0)
    assert pid.update(0.5, 0.0, 1.0, 0.0, 0.0) == pytest.approx(60.0)   # 10 + 50
    return pid


def test_bumpless_set_gains_shifts_the_integral_term():
    pid = _pi_at_60_volts()
    pid.set_gains(PidGains(p=20.0, i=100.0, **BD))
    # output kept at 60 V: i_term = 60 - 20 * 1 = 40
    assert pid.i_term == pytest.approx(40.0)
    assert pid.terms()["v_in"] == pytest.approx(60.0)


def test_set_gains_without_bumpless_jumps():
    pid = _pi_at_60_volts()
    pid.set_gains(PidGains(p=20.0, i=100.0, **BD), bumpless=False)
    assert pid.i_term == pytest.approx(50.0)
    assert pid.terms()["v_in"] == pytest.approx(70.0)   # 20 + 50


def test_disabled_returns_safe_voltage_and_re_enable_is_bumpless():
    pid = make(p=10.0, i=100.0)
    pid.set_enabled(False, safe_voltage=5.0)
    assert pid.update(0.0, 0.0, 1.0, 0.0, 0.0) == 5.0
    assert pid.update(0.5, 0.0, 1.0, 0.0, 0.0) == 5.0
    assert pid.i_term == 0.0                            # frozen while disabled
    pid.set_enabled(True)
    # first update after enabling continues from 5 V: i_term = 5 - 10 = -5
    assert pid.update(1.0, 0.0, 1.0, 0.0, 0.0) == pytest.approx(5.0)
    assert pid.i_term == pytest.approx(-5.0)
    # and the PI carries on from there: -5 + 0.5 * 100 * 1 + 10 = 55 V
    assert pid.update(1.5, 0.0, 1.0, 0.0, 0.0) == pytest.approx(55.0)


def test_reset_clears_integral_and_history():
    pid = _pi_at_60_volts()
    pid.reset()
    assert pid.i_term == 0.0 and pid.last_output == 0.0
    assert pid.update(0.1, 0.0, 1.0, 0.0, 0.0) == pytest.approx(10.0)   # a first call again


# --- validation --------------------------------------------------------------------------------

@pytest.mark.parametrize("kw, message", [
    (dict(p=-1.0), "p=-1.0: must be >= 0"),
    (dict(i=math.inf), "i=inf: must be finite"),
    (dict(v_min=120.0), "v_min=120.0: must be < v_max"),
    (dict(i_clamp_min=5.0, i_clamp_max=1.0), "i_clamp_min=5.0: must be <= i_clamp_max"),
    (dict(anti_windup="clamp"), "anti_windup='clamp': must be one of"),
    (dict(velocity_estimator="kalman"), "velocity_estimator='kalman'"),
    (dict(velocity_cutoff_hz=0.0), "velocity_cutoff_hz=0.0: must be > 0"),
    (dict(d=True), "d=True: must be a real number"),
])
def test_bad_gains_raise_naming_parameter_value_and_rule(kw, message):
    with pytest.raises(ParamError) as info:
        PidGains(**kw)
    assert message in str(info.value)


def test_pid_gains_from_controller_parameter_names():
    g = pid_gains_from({"pid_p": 1.0, "pid_i": 2.0, "pid_d": 3.0, "pid_anti_windup":
                        "back_calculation", "v_max": 100.0, "k_p": 99.0})
    assert (g.p, g.i, g.d, g.anti_windup, g.v_max) == (1.0, 2.0, 3.0, "back_calculation", 100.0)
    assert "pid_v_min" not in PID_PARAM_NAMES       # limits are the node's shared v_min/v_max


def test_pid_gains_from_names_the_parameter_in_errors():
    with pytest.raises(match=r"pid_i_clamp_min=5.0: must be <= i_clamp_max"):
        pid_gains_from({"pid_i_clamp_min": 5.0, "pid_i_clamp_max": 1.0})


def test_has_the_law_interface():
    for name in ("update", "terms", "set_gains", "set_enabled", "reset", "last_output",
                 "gains", "enabled", "TERM_NAMES"):
        assert hasattr(RobustAdaptiveController, name) and hasattr(Pid, name)
    for name in ("e_p", "e_p_dot", "v_in", "saturated"):
        assert name in TERM_NAMES
    assert list(Pid().terms()) == list(TERM_NAMES)


# --- closed loop: the integrator holds the stage -----------------------------------------------

def test_integral_action_removes_the_static_offset_a_p_only_loop_leaves():
    from piezo_sim.core.loop import Config, run
    config = Config.from_values()
    p_only = run(config, controller=Pid(PidGains(p=2e6, i=0.0))).metrics
    pi = run(config, controller=Pid(PidGains(p=2e6, i=2e9))).metrics
    # P only against k = 2e6 V/m: about half of x_d is left as error (> 2 um at 5 um)
    assert p_only["max_abs_error_steady_m"] > 2e-6
    assert pi["max_abs_error_steady_m"] < 0.1e-6


# --- property ----------------------------------------------------------------------------------

finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(p=st.floats(0, 1e7), i=st.floats(0, 1e10), d=st.floats(0, 1e4),
       aw=st.sampled_from(["back_calculation", "conditional", "none"]),
       samples=st.lists(st.tuples(finite, finite, finite, finite), min_size=1, max_size=30))
def test_bounded_inputs_give_finite_outputs_within_the_limits(p, i, d, aw, samples):
    pid = Pid(PidGains(p=p, i=i, d=d, anti_windup=aw))
    for k, (x, x_d, v, a) in enumerate(samples):
        out = pid.update(k * 4e-4, x * 1e-6, x_d * 1e-6, v * 1e-3, a)
        assert math.isfinite(out) and -20.0 <= out <= 120.0
        assert all(math.isfinite(float(val)) for val in pid.terms().values())


def test_back_calculation_never_removes_more_than_the_excess_in_one_sample():
    pid = make(p=200.0, i=100.0, anti_windup="back_calculation", tracking_time_constant=0.25,
               i_clamp_min=-1000.0)
    pid.update(0.0, 0.0, 1.0, 0.0, 0.0)
    pid.update(0.5, 0.0, 1.0, 0.0, 0.0)
    # dt/T_t = 0.5/0.25 = 2 -> capped at 1: i_term = 50 + 1 * (120 - 250) = -80
    assert pid.i_term == pytest.approx(-80.0)

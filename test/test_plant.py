"""Tests of piezo_sim.core.plant: eq. (2) stage, Bouc-Wen hysteresis, amplifier, D/A, sensor, noise."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from piezo_control.core.timebase import seconds
from piezo_sim.core.hold import CommandDelay
from piezo_sim.core.plant import BLOCK, PlantError, Stage, StageParams

QUIET = dict(v_dc=0.0, v_dn_amplitudes=(), v_dn_frequencies_hz=(), v_dn_noise_std=0.0,
             sensor_noise_std=0.0)   # no disturbances, no sensor noise


def _quintic(t, t0, duration, v0, v1):
    if t <= t0:
        return v0
    if t >= t0 + duration:
        return v1
    r = (t - t0) / duration
    return v0 + (v1 - v0) * r ** 3 * (10.0 - 15.0 * r + 6.0 * r * r)


def paper_like_command(k, fs=2500.0):
    """0 -> 10 V, 10 -> 80 V, 80 -> 10 V in 51 ms quintics (the paper's 5-35-5 um moves in volts),
    plus a 15 V, 20 ms pulse at 0.5 s so that large D/A jumps are covered too."""
    t = k / fs
    if t < 0.1:
        return _quintic(t, 0.0, 0.05, 0.0, 10.0)
    if t < 0.3:
        return _quintic(t, 0.1, 0.051, 10.0, 80.0)
    return _quintic(t, 0.35, 0.051, 80.0, 10.0) + (15.0 if 0.5 <= t < 0.52 else 0.0)


def reference_deviation(params, commands, breaks=()):
    """Run the Stage and an independent solve_ivp integration of Stage.rhs (restarted at every
    sample boundary, and at ``breaks``) with the same D/A outputs.

    Returns (max |state - reference| per component of [x, x_dot, u, h], the Stage's states)."""
    stage = Stage(params)
    states, held = [stage.state], []
    for v in commands:
        stage.step(v)
        states.append(stage.state)
        held.append(stage.ground_truth()["v_cmd"])
    y = list(states[0])
    ref = [tuple(y)]
    for k, vq in enumerate(held):
        ta, tb = seconds(k * stage.period_ns), seconds((k + 1) * stage.period_ns)
        cuts = [ta] + [b for b in breaks if ta < b < tb] + [tb]
        for a, b in zip(cuts[:-1], cuts[1:]):
            sol = solve_ivp(stage.rhs, (a, b), y, method="DOP853", rtol=1e-11,
                            atol=[1e-15, 1e-13, 1e-12, 1e-12], args=(vq,))
            assert sol.success
            y = sol.y[:, -1]
        ref.append(tuple(y))
    states = np.array(states)
    return np.abs(states - np.array(ref)).max(axis=0), states


# --- integration accuracy ----------------------------------------------------------------------

def test_matches_solve_ivp_on_paper_like_profile_with_defaults():
    # defaults: Bouc-Wen, v_dc, sinusoids and band-limited noise; 0.6 s at 2.5 kHz (crosses a
    # noise block boundary at sample 1024)
    dev, _ = reference_deviation(StageParams(), [paper_like_command(k) for k in range(1500)])
    print(f"\nmax |x - x_ref| = {dev[0]:.3e} m, |x_dot - ref| = {dev[1]:.3e} m/s")
    assert dev[0] <= 1e-12      # aim was 1e-11 m; measured ~1e-15 m
    assert dev[1] <= 1e-9


def test_matches_solve_ivp_with_gamma_and_a_load_step_inside_a_sample():
    # gamma != 0: h crosses zero inside samples on the way down (exact split, slow path);
    # the load step at 0.30013 s falls 130 us into sample 750 (slow path too)
    params = StageParams(bw_gamma=0.02, f_e_step=1.0, f_e_step_time=0.30013)
    dev, states = reference_deviation(params, [paper_like_command(k) for k in range(1500)],
                                      breaks=(0.30013,))
    print(f"\nmax |x - x_ref| = {dev[0]:.3e} m")
    assert states[:, 3].min() < -1.0 and states[:, 3].max() > 1.0   # h did cross zero
    assert dev[0] <= 1e-12


@pytest.mark.parametrize("params", [
    StageParams(),                                  # overdamped, gamma = 0
    StageParams(b=50.0, bw_gamma=-0.015),           # underdamped (zeta = 0.05), gamma < 0
    StageParams(hysteresis="none", b=2.0 * math.sqrt(2e6 * 0.105)),   # critically damped
], ids=["defaults", "underdamped_gamma", "critical"])
def test_matches_solve_ivp_for_random_full_range_commands(params):
    # commands jump across (and beyond) the whole -20..120 V range every sample: the long
    # Bouc-Wen series (q = beta |dv| up to 4.2) and the D/A clamp are exercised
    rng = np.random.default_rng(7)
    dev, _ = reference_deviation(params, rng.uniform(-40.0, 140.0, 150).tolist())
    assert dev[0] <= 1e-12


# --- a command that switches inside a sample (real-time arrival, fractional delay) -------------

def piecewise_deviation(params, segments, seed=3):
    """Run ``Stage.step_piecewise`` on ``segments`` (per sample: ``(v_start, [(s, v), ...])``)
    and solve_ivp restarted at every sample boundary and switch with the same D/A outputs."""
    stage = Stage(params)
    y = list(stage.state)
    worst = np.zeros(4)
    for v_start, switches in segments:
        ta = seconds(stage.t_ns)
        held = [(0.0, stage.quantise_command(v_start))] + [
            (s, stage.quantise_command(v)) for s, v in switches]
        stage.step_piecewise(v_start, switches)
        tb = seconds(stage.t_ns)
        for (s, vq), nxt in zip(held, [h[0] for h in held[1:]] + [tb - ta]):
            if nxt > s:
                sol = solve_ivp(stage.rhs, (ta + s, ta + nxt), y, method="DOP853", rtol=1e-11,
                                atol=[1e-15, 1e-13, 1e-12, 1e-12], args=(vq,))
                assert sol.success
                y = sol.y[:, -1]
        worst = np.maximum(worst, np.abs(np.array(stage.state) - y))
    return worst, stage


@pytest.mark.parametrize("params", [
    StageParams(),
    StageParams(b=50.0, bw_gamma=-0.015),
    StageParams(hysteresis="none", b=2.0 * math.sqrt(2e6 * 0.105)),
    StageParams(bw_beta=0.0),
], ids=["defaults", "underdamped_gamma", "critical", "linear_h"])
def test_a_command_switching_inside_the_interval_matches_solve_ivp(params):
    rng = np.random.default_rng(11)
    period = seconds(Stage(params).period_ns)
    segments = []
    for k in range(120):
        v = rng.uniform(-30.0, 130.0, 3).tolist()
        s = sorted(rng.uniform(0.0, period, 2).tolist())
        segments.append((v[0], [(s[0], v[1])] if k % 3 else [(s[0], v[1]), (s[1], v[2])]))
    dev, stage = piecewise_deviation(params, segments)
    print(f"\nmax |x - x_ref| = {dev[0]:.3e} m, |x_dot - ref| = {dev[1]:.3e} m/s")
    assert dev[0] <= 1e-12 and dev[1] <= 1e-9
    assert dev[2] <= 1e-8          # u (V): the reference's own tolerance
    assert stage.k == 120


def test_the_switch_takes_effect_at_its_instant_not_at_the_tick():
    # 0 -> 100 V arriving half-way: the stage moves less than with 100 V over the whole sample
    # and more than with 0 V; at s = 0 it is the plain zero-order hold of the new command
    whole, half, at_zero = Stage(), Stage(), Stage()
    whole.step(100.0)
    half.step_piecewise(0.0, [(0.5 * half._T, 100.0)])
    at_zero.step_piecewise(0.0, [(0.0, 100.0)])
    assert 0.0 < half.x < whole.x
    assert at_zero.state == pytest.approx(whole.state, rel=1e-9, abs=1e-15)
    assert half.ground_truth()["v_cmd"] == whole.ground_truth()["v_cmd"]


def test_no_switch_is_the_zero_order_hold_bit_for_bit():
    a, b = Stage(), Stage()
    for k in range(300):
        v = paper_like_command(k)
        a.step(v)
        b.step_piecewise(v, ())
    assert a.state == b.state and a.measure() == b.measure()


@pytest.mark.parametrize("s", [-1e-9, 1.0])
def test_a_switch_outside_the_interval_is_refused(s):
    with pytest.raises(ValueError, match="switch at"):
        Stage().step_piecewise(0.0, [(s, 10.0)])


def test_non_finite_switched_command_raises_naming_v_cmd():
    with pytest.raises(PlantError, match="v_cmd"):
        Stage().step_piecewise(0.0, [(1e-5, float("nan"))])


def test_closed_form_transition_equals_the_matrix_exponential():
    for params in (StageParams(), StageParams(b=50.0), StageParams(b=2.0 * math.sqrt(2e6 * 0.105))):
        stage = Stage(params)
        for s in (0.0, 1e-9, 1e-6, 1.7e-4, stage._T):
            ref = stage._mech.phi(s)
            got = stage._mech.transition(s)
            assert got == pytest.approx(ref.ravel().tolist(), rel=1e-11, abs=1e-12)


def test_command_delay_whole_samples_is_the_held_previous_command():
    period = seconds(Stage().period_ns)
    cmds = [paper_like_command(k) for k in range(200)]
    for n in (1, 2):
        ref, got = Stage(), Stage()
        delay = CommandDelay(float(n), period)
        for k, v in enumerate(cmds):
            ref.step(cmds[k - n] if k >= n else 0.0)
            delay.step(got, v)
        assert got.state == ref.state


def test_command_delay_fraction_switches_inside_the_interval():
    period = seconds(Stage().period_ns)
    cmds = [paper_like_command(k) for k in range(200)]
    ref, got = Stage(), Stage()
    delay = CommandDelay(1.25, period)
    for k, v in enumerate(cmds):
        old = cmds[k - 2] if k >= 2 else 0.0
        new = cmds[k - 1] if k >= 1 else 0.0
        ref.step_piecewise(old, [(0.25 * period, new)])
        delay.step(got, v)
    assert got.state == ref.state
    assert CommandDelay(0.0, period).delay == 0.0
    with pytest.raises(ValueError, match="command delay"):
        CommandDelay(2.5, period)


# --- static behaviour ---------------------------------------------------------------------------

def _settle(params, v, steps=2000):
    stage = Stage(params)
    for _ in range(steps):    # 0.8 s: slowest pole ~ -680 1/s -> e^-540
        stage.step(v)
    return stage


def test_static_gain_without_hysteresis_is_one_over_k():
    stage = _settle(StageParams(hysteresis="none", **QUIET), 100.0)
    # D/A: code = round(120 * 65535/140) = round(56172.857) = 56173,
    # v_q = -20 + 56173 * 140/65535 = 100.000305 V -> x = v_q / 2e6 = 50.000153 um
    assert stage.ground_truth()["v_cmd"] == pytest.approx(100.000305, abs=1e-6)
    assert stage.x == pytest.approx(100.00030518043795 / 2e6, rel=1e-12, abs=0)
    assert stage.x_dot == pytest.approx(0.0, abs=1e-15)


def test_static_position_at_100_volts_with_bouc_wen_is_45_um():
    stage = _settle(StageParams(**QUIET), 100.0)
    # monotone rise from h = 0: h = (a/beta)(1 - e^(-beta u)) = 10 (1 - e^-3.0000092) = 9.502134 V
    # x = (100.000305 - 9.502134) / 2e6 = 45.249086 um
    assert stage.ground_truth()["v_h"] == pytest.approx(9.502134, abs=1e-6)
    assert stage.x == pytest.approx(45.249086e-6, abs=1e-12)
    defaults = Stage()   # with v_dc = 2 V and the disturbances: average over the last 0.4 s
    xs = []
    for k in range(2500):
        defaults.step(100.0)
        if k >= 1500:
            xs.append(defaults.x)
    print(f"\nx(100 V): no disturbances {stage.x * 1e6:.4f} um, defaults {np.mean(xs) * 1e6:.4f} um")
    # (100.000305 - 9.502134 - 2) / 2e6 = 44.2491 um; the sinusoids/noise average out to < 0.02 um
    assert np.mean(xs) == pytest.approx(44.2491e-6, abs=0.02e-6)


def test_hysteresis_of_defaults_is_14_percent():
    # two 10 s triangles 0 -> 100 -> 0 V, second (periodic) loop measured on the true x.
    # Closed form (quasi-static), A = a/beta = 10 V, E = e^-3 = 0.049787:
    #   width = 2A (1 - sqrt E)^2/(1 + E) = 20 * 0.60353/1.049787 = 11.498 V (at 50 V)
    #   peak-to-peak = 100 - 2A (1 - E)/(1 + E) = 100 - 18.103 = 81.897 V -> 14.04 %
    fs = 2500.0
    n = int(10.0 * fs)
    half = n // 2
    stage = Stage(StageParams(**QUIET))
    u, x = [], []
    for _ in range(2):
        u.clear()
        x.clear()
        for i in range(n):
            stage.step(100.0 * (i if i < half else n - i) / half)
            g = stage.ground_truth()
            u.append(g["v_amp"])
            x.append(g["x"])
    u, x = np.array(u), np.array(x)
    top = int(np.argmax(u))
    grid = np.linspace(1.0, 99.0, 981)
    up = np.interp(grid, u[:top + 1], x[:top + 1])
    down = np.interp(grid, u[top:][::-1], x[top:][::-1])
    ptp = x.max() - x.min()
    width = np.max(down - up)   # h is higher on the way up, so x is lower there
    percent = 100.0 * width / ptp
    print(f"\nhysteresis {percent:.3f} % (width {width * 1e6:.4f} um, "
          f"peak-to-peak {ptp * 1e6:.4f} um)")
    assert 10.0 <= percent <= 15.0
    assert percent == pytest.approx(14.04, abs=0.1)   # + ~0.06 % of dynamic lag at 0.1 Hz
    assert ptp == pytest.approx(81.897 / 2e6, rel=2e-3)


def test_no_hysteresis_means_no_loop():
    stage = Stage(StageParams(hysteresis="none", **QUIET))
    for i in range(200):
        stage.step(0.5 * i)
    assert stage.ground_truth()["v_h"] == 0.0


# --- amplifier and D/A --------------------------------------------------------------------------

def test_amplifier_reaches_one_minus_e_inverse_after_one_time_constant():
    # bandwidth 2500/(2 pi) Hz -> tau = 1/(2 pi f) = 0.4 ms = one sample
    stage = Stage(StageParams(hysteresis="none", amp_bandwidth_hz=2500.0 / (2.0 * math.pi),
                              **QUIET))
    stage.step(50.0)
    vq = stage.ground_truth()["v_cmd"]
    assert stage.ground_truth()["v_amp"] == pytest.approx(vq * (1.0 - math.exp(-1.0)), rel=1e-12)
    stage.step(50.0)   # two time constants: 1 - e^-2
    assert stage.ground_truth()["v_amp"] == pytest.approx(vq * (1.0 - math.exp(-2.0)), rel=1e-12)


def test_dac_clamps_to_the_amplifier_range():
    stage = Stage()
    assert stage.quantise_command(1e3) == 120.0
    assert stage.quantise_command(-1e3) == -20.0
    stage.step(500.0)
    assert stage.ground_truth()["v_cmd"] == 120.0


def test_dac_lsb_and_nearest_code():
    stage = Stage()
    lsb = 140.0 / 65535.0    # 16 bits over -20..120 V, both ends are codes
    assert stage.dac_lsb == lsb
    # 0 V: (0 + 20)/lsb = 9362.14 -> code 9362 -> -20 + 9362*140/65535 = -20/65535 V
    assert stage.quantise_command(0.0) == pytest.approx(-20.0 / 65535.0, abs=1e-12)
    # 0.4 LSB above a code rounds down, 0.6 LSB rounds up
    assert stage.quantise_command(-20.0 + 100.4 * lsb) == pytest.approx(-20.0 + 100 * lsb, abs=1e-12)
    assert stage.quantise_command(-20.0 + 100.6 * lsb) == pytest.approx(-20.0 + 101 * lsb, abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.floats(min_value=-1e4, max_value=1e4))
def test_dac_output_is_a_code_within_half_an_lsb(v):
    stage = _DAC_STAGE
    q = stage.quantise_command(v)
    clamped = min(max(v, -20.0), 120.0)
    assert abs(q - clamped) <= 0.5 * stage.dac_lsb * (1 + 1e-9)
    code = (q + 20.0) / stage.dac_lsb
    assert abs(code - round(code)) < 1e-6


_DAC_STAGE = Stage()


def test_non_finite_command_raises_naming_v_cmd():
    stage = Stage()
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(PlantError, match="v_cmd"):
            stage.step(bad)
    assert stage.k == 0   # nothing advanced


# --- sensor -------------------------------------------------------------------------------------

def test_adc_quantises_to_nearest_code():
    stage = Stage(StageParams(x0=20e-6, **QUIET))
    # lsb = 45e-6/65535; 20e-6/lsb = 29126.67 -> code 29127 -> 29127 * 45e-6/65535 = 20.0002289 um
    assert stage.adc_lsb == 45e-6 / 65535
    assert stage.measure() == pytest.approx(29127 * 45e-6 / 65535, abs=1e-18)


@pytest.mark.parametrize("x0, expected", [(50e-6, 45e-6), (-1e-6, 0.0), (45e-6, 45e-6)])
def test_adc_clips_to_sensor_range(x0, expected):
    assert Stage(StageParams(x0=x0, **QUIET)).measure() == expected


def _hold_at_20um(**kw):
    params = StageParams(hysteresis="none", x0=20e-6, v_dc=0.0, v_dn_amplitudes=(),
                         v_dn_frequencies_hz=(), v_dn_noise_std=0.0, **kw)
    return Stage(params), 40.0   # k x0 = 2e6 * 20e-6 = 40 V holds x near 20 um


def test_sensor_noise_statistics():
    stage, v = _hold_at_20um()
    err = []
    for _ in range(10_000):
        err.append(stage.measure() - stage.x)
        stage.step(v)
    err = np.array(err)
    # std = sqrt(2e-9^2 + lsb^2/12), lsb = 0.687 nm -> sqrt(4e-18 + 3.93e-20) = 2.0098e-9 m;
    # mean: 4 sigma/sqrt(1e4) = 8e-11 m; std of the std estimate: 0.7 % -> 3 % bound
    assert abs(err.mean()) < 8e-11
    assert err.std() == pytest.approx(2.0098e-9, rel=0.03)


def test_sensor_noise_is_independent_of_the_disturbance_stream():
    a, v = _hold_at_20um()
    b = Stage(StageParams(hysteresis="none", x0=20e-6, v_dc=0.0, v_dn_amplitudes=(),
                          v_dn_frequencies_hz=(), v_dn_noise_std=0.3))
    ea, eb = [], []
    for _ in range(3000):
        ea.append(a.measure() - a.x)
        eb.append(b.measure() - b.x)
        a.step(v)
        b.step(v)
    # same seed, disturbance noise on/off: the sensor draws are the same up to quantisation
    assert np.max(np.abs(np.array(ea) - np.array(eb))) <= a.adc_lsb * (1 + 1e-9)
    assert not np.allclose(a.x, b.x, rtol=0, atol=1e-12)   # the disturbance did act on b


# --- disturbances -------------------------------------------------------------------------------

def test_band_limited_noise_has_the_set_std_and_correlation():
    stage = Stage(StageParams(v_dn_amplitudes=(), v_dn_frequencies_hz=(), v_dn_noise_std=0.05))
    n = []
    for _ in range(20_000):
        n.append(stage.ground_truth()["v_dn"])
        stage.step(0.0)
    n = np.array(n)
    # AR(1): alpha = exp(-2 pi 100 Hz * 0.4 ms) = exp(-0.2513) = 0.7777, stationary std 0.05 V;
    # effective N ~ 2e4 (1 - alpha)/(1 + alpha) = 2500 -> std within ~1.4 % (3 sigma 4.5 %)
    assert n.std() == pytest.approx(0.05, rel=0.06)
    assert np.corrcoef(n[:-1], n[1:])[0, 1] == pytest.approx(0.7777, abs=0.02)


def test_v_dn_is_the_sinusoids_plus_interpolated_noise():
    stage = Stage(StageParams(v_dn_amplitudes=(0.5, 0.2), v_dn_frequencies_hz=(50.0, 120.0)))
    samples = []
    for _ in range(3):
        samples.append(stage.ground_truth()["v_dn"])
        stage.step(0.0)
    t1, t2 = seconds(stage.period_ns), seconds(2 * stage.period_ns)
    assert stage.v_dn_at(t1) == pytest.approx(samples[1], abs=1e-12)
    # midway: the noise is the mean of its end points, the sinusoids are exact
    sines = lambda t: 0.5 * math.sin(2 * math.pi * 50 * t) + 0.2 * math.sin(2 * math.pi * 120 * t)
    mid = 0.5 * (t1 + t2)
    noise_mid = 0.5 * ((samples[1] - sines(t1)) + (samples[2] - sines(t2)))
    assert stage.v_dn_at(mid) == pytest.approx(sines(mid) + noise_mid, abs=1e-12)


def test_v_dn_of_an_old_block_is_regenerated_identically():
    stage = Stage()
    early = stage.v_dn_at(0.0123)
    for _ in range(5 * BLOCK):   # old blocks leave the cache
        stage.step(10.0)
    assert stage.v_dn_at(0.0123) == early


def test_load_step_switches_at_its_time():
    stage = Stage(StageParams(f_e=0.5, f_e_step=2.0, f_e_step_time=0.3))
    assert stage.f_e_at(0.2999) == 0.5
    assert stage.f_e_at(0.3) == 2.5
    for _ in range(750):   # 750 * 0.4 ms = 0.3 s
        stage.step(0.0)
    assert stage.ground_truth()["f_e"] == 2.5


# --- determinism and reset ----------------------------------------------------------------------

def _record(stage, n=1500):
    out = []
    for k in range(n):
        out.append(stage.measure())
        stage.step(paper_like_command(k))
    out.append(stage.x)
    return out


def test_same_seed_gives_identical_sequences():
    assert _record(Stage()) == _record(Stage())


def test_other_seed_gives_other_sequences():
    assert _record(Stage(StageParams(seed=2))) != _record(Stage())


def test_reset_reproduces_the_run_and_the_rest_state():
    stage = Stage(StageParams(x0=3e-6))
    first = _record(stage)
    stage.reset()
    assert (stage.t_ns, stage.k, stage.state) == (0, 0, (3e-6, 0.0, 0.0, 0.0))
    assert _record(stage) == first


def test_time_advances_by_the_integer_period():
    stage = Stage()
    for _ in range(3):
        stage.step(1.0)
    assert (stage.t_ns, stage.k, stage.period_ns) == (1_200_000, 3, 400_000)


# --- validation ---------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, name", [
    (dict(m=0.0), "m"),
    (dict(k=-1.0), "k"),
    (dict(b=-1.0), "b"),
    (dict(fs=0.0), "fs"),
    (dict(amp_bandwidth_hz=0.0), "amp_bandwidth_hz"),
    (dict(v_dn_noise_cutoff_hz=-5.0), "v_dn_noise_cutoff_hz"),
    (dict(dac_bits=0), "dac_bits"),
    (dict(adc_bits=33), "adc_bits"),
    (dict(dac_bits=16.5), "dac_bits"),
    (dict(sensor_min=50e-6), "sensor_min"),
    (dict(amp_v_min=130.0), "amp_v_min"),
    (dict(m=float("nan")), "m"),
    (dict(x0=float("inf")), "x0"),
    (dict(v_dn_amplitudes=(0.5, float("nan"))), "v_dn_amplitudes"),
    (dict(v_dn_amplitudes=(0.5,)), "v_dn_frequencies_hz"),
    (dict(hysteresis="preisach"), "hysteresis"),
    (dict(bw_gamma=0.05), "bw_gamma"),
    (dict(bw_a=1.0), "bw_a"),
    (dict(bw_beta=-0.1), "bw_beta"),
    (dict(bw_beta=2.0), "bw_beta"),   # 2 * 140 = 280 > 200: series length limit
    (dict(sensor_noise_std=-1e-9), "sensor_noise_std"),
    (dict(seed=-1), "seed"),
])
def test_validation_names_the_parameter(kwargs, name):
    with pytest.raises(PlantError) as info:
        StageParams(**kwargs)
    assert info.value.name == name
    assert str(info.value).startswith(f"{name}=")


def test_validation_normalises_types():
    p = StageParams(m=1, v_dn_amplitudes=[1, 2], v_dn_frequencies_hz=[10, 20])
    assert isinstance(p.m, float) and p.v_dn_amplitudes == (1.0, 2.0)
    assert isinstance(p.v_dn_frequencies_hz, tuple)

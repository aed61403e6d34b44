"""The in-process closed loop: the paper's result, the theorem's Lyapunov function, the CLI."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from piezo_control.core.law import RobustAdaptiveController, sigma
from piezo_control.core.stability import lyapunov
from piezo_control.core.metrics import PAPER_MAX_ERROR_MOTION_M, PAPER_MAX_ERROR_STEADY_M
from piezo_sim.core.loop import Config, run


@pytest.fixture(scope="module")
def paper_run():
    return run(Config.from_yaml("config/paper.yaml"), record_terms=True)


def test_paper_scenario_meets_section_vii(paper_run):
    m = paper_run.metrics
    assert m["max_abs_error_motion_m"] <= PAPER_MAX_ERROR_MOTION_M
    assert m["max_abs_error_steady_m"] <= PAPER_MAX_ERROR_STEADY_M
    assert m["saturated_samples"] == 0


def test_paper_scenario_is_the_papers_trajectory(paper_run):
    # 30 um range, peak 1.1 mm/s and ~0.07 m/s^2 (Section VII); 0.602 s at 2.5 kHz = 1506 samples
    r = paper_run
    assert r.steps == 1506
    assert np.ptp(r.x_d) == pytest.approx(30e-6, rel=1e-12)
    assert np.max(np.abs(r.x_d_dot)) == pytest.approx(1.1e-3, rel=0.01)
    assert np.max(np.abs(r.x_d_ddot)) == pytest.approx(0.0666, rel=0.01)


def test_paper_run_never_saturates_so_anti_windup_changes_nothing():
    base = Config.from_yaml("config/paper.yaml")
    off = Config.from_values(base.plant_values, dict(base.controller_values, anti_windup=False),
                             base.trajectory_values)
    assert np.array_equal(run(base).x_true, run(off).x_true)


def test_every_term_recorded_adds_up_to_v_in(paper_run):
    t = paper_run.terms
    total = t["v_p"] + t["v_v"] + t["v_hat_in"] + t["v_f_e"] + t["v_eq"] + t["v_s"] + t["v_d"]
    np.testing.assert_allclose(total, t["v_in_unsat"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(t["v_in"], paper_run.v_in)


def test_the_run_is_deterministic():
    c = Config.from_yaml("config/paper.yaml")
    assert np.array_equal(run(c, steps=300).x_measured, run(c, steps=300).x_measured)


def test_one_sample_delay_is_applied():
    c = Config.from_values({"command_delay_samples": 1})
    r0 = run(Config.from_values(), steps=50)
    r1 = run(c, steps=50)
    # the first command only reaches the stage one sample later, so the trajectories differ
    assert r1.x_true[2] != r0.x_true[2]
    assert np.all(np.isfinite(r1.v_in))


def test_progress_callback_and_bad_steps():
    seen = []
    run(Config.from_values(), steps=2001, progress=lambda k, n: seen.append((k, n)))
    assert seen == [(0, 2001), (1000, 2001), (2000, 2001)]
    with pytest.raises(ValueError, match="steps=0"):
        run(Config.from_values(), steps=0)


# --- Fidelity to the theorem (Section V) ---------------------------------------------------------
def _ideal(fs):
    """The theorem's setting: ideal sensor and D/A, sign law (18), small step, m > m_eq."""
    return Config.from_values(
        plant=dict(fs=fs, sensor_noise_std=0.0, adc_bits=32, dac_bits=32,
                   amp_bandwidth_hz=1e6, v_dn_noise_std=0.0),
        controller=dict(fs=fs, switching="sign"))


def _lyapunov_series(config, controller=None):
    r = run(config, record_terms=True, controller=controller)
    g, st = config.gains, config.stage
    phi_true = (st.m - g.m_eq, st.b, st.k, st.v_dc)
    e = r.x_true - r.x_d
    e_dot = r.x_dot_true - r.x_d_dot
    phi = np.stack([r.terms[n] for n in ("phi_hat_m", "phi_hat_b", "phi_hat_k", "phi_hat_dc")], 1)
    u = np.array([sum(lyapunov(e[k], e_dot[k], sigma(e[k], e_dot[k], g.alpha, g.epsilon),
                               tuple(phi[k]), phi_true, g, st.m, st.b, st.k))
                  for k in range(len(e))])
    return r, u, e, e_dot


@pytest.fixture(scope="module")
def ideal_runs():
    return {100_000.0: _lyapunov_series(_ideal(100_000.0))}


def test_default_stage_meets_the_theorems_conditions():
    from piezo_control.core.stability import check_stability
    c = _ideal(100_000.0)
    report = check_stability(c.gains, c.stage.m, c.stage.b, c.stage.k)
    assert report.ok, str(report)
    assert c.stage.m > c.gains.m_eq
    # |v_hd| = |v_h + v_dn| <= 10 V (Bouc-Wen a/beta) + 0.15 V < delta_v_hd = 30 V (eq. 16)


def test_lyapunov_function_is_non_increasing(ideal_runs):
    # eq. (44): u_dot <= -w - k_s sigma^2 - eps|sigma| <= 0. Sampled every 1 ms the discrete run
    # may only rise by integration error; measured ~2e-4 of the total decrease at 100 kHz.
    r, u, _, _ = ideal_runs[100_000.0]
    checkpoints = u[::100]
    decrease = u[0] - u[-1]
    assert decrease > 0
    assert np.max(np.diff(checkpoints)) <= 1e-3 * decrease


def test_lyapunov_check_catches_a_wrong_adaptation_sign():
    # negative control: the same check must fail when the law is wrong (eq. 13 with + instead of -)
    config = _ideal(100_000.0)
    ctrl = RobustAdaptiveController(config.gains)
    object.__setattr__(ctrl.gains, "K_inv", tuple(-k for k in config.gains.K_inv))
    ctrl.set_gains(ctrl.gains, bumpless=False)  # recompute the cached constants
    _, u, _, _ = _lyapunov_series(config, controller=ctrl)
    checkpoints = u[::100]
    assert np.max(np.diff(checkpoints)) > 1e-3 * (u[0] - u[-1])


def test_tracking_errors_converge(ideal_runs):
    _, _, e, e_dot = ideal_runs[100_000.0]
    n10 = 1000  # last 10 ms of the final dwell
    assert np.mean(np.abs(e[-n10:])) < 0.1e-6
    # e_p_dot chatters under the discontinuous sign law (Remark 1) by an amount that shrinks
    # with the step (each step applies +-d to the mass: ~ d dt / m), so e_p_dot -> 0 as dt -> 0.
    # Measured rms over the last 10 ms: 7.9, 4.8, 2.5 mm/s at 12.5, 25, 50 kHz.
    rms = []
    for fs in (12_500.0, 25_000.0, 50_000.0):
        r = run(_ideal(fs))
        ed = (r.x_dot_true - r.x_d_dot)[-int(fs / 100):]
        rms.append(math.sqrt(np.mean(ed ** 2)))
    assert rms[0] > rms[1] > rms[2]
    assert rms[2] < 0.5 * rms[0]


# --- CLI -------------------------------------------------------------------------------------
def test_simulate_json_has_the_documented_keys():
    out = subprocess.run([sys.executable, "-m", "piezo_sim.simulate", "--config",
                          "config/paper.yaml", "--json"], capture_output=True, text=True,
                         check=True)
    m = json.loads(out.stdout)
    for key in ("max_abs_error_motion_m", "rms_error_motion_m", "max_abs_error_steady_m",
                "max_voltage_v", "saturated_samples", "steps", "wall_time_s"):
        assert key in m
    assert m["steps"] == 1506


def test_simulate_bad_override_is_one_clear_line():
    out = subprocess.run([sys.executable, "-m", "piezo_sim.simulate", "--set",
                          "controller.alpha=-1"], capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0
    assert "alpha=-1" in out.stderr and "Traceback" not in out.stderr


def test_closed_loop_integration_matches_solve_ivp_on_the_paper_scenario(paper_run):
    # the exact command sequence of the closed-loop paper run, re-integrated by solve_ivp
    # (DOP853, rtol 1e-11) from the continuous eq. (2): the issue asks <= 1 nm; measured ~1e-15 m
    from test_plant import reference_deviation
    from piezo_sim.core.plant import StageParams
    dev, states = reference_deviation(StageParams(), list(paper_run.v_in))
    np.testing.assert_array_equal(states[:-1, 0], paper_run.x_true)  # same stage, same run
    assert dev[0] <= 1e-9
    print(f"\nclosed-loop paper scenario: max |x - x_solve_ivp| = {dev[0]:.2e} m")

"""BENCHMARKS.md from the bench's result dict, and the goal verdicts of issue 6."""

from __future__ import annotations

import math
import os

from bench import robustness, tune
from bench.common import TUNED_LAW_PROOF, um
from piezo_sim.graph.commands import LOCKSTEP_BATCH, LOCKSTEP_LEAD

TUNED_LAW = "tuned law"
TUNED_PID = "tuned PID"
PAPER_LAW = "paper law (Section VI gains)"


def _f(v, fmt="{:.3g}"):
    if v is None:
        return "n/a"
    if isinstance(v, str):
        return v
    if isinstance(v, float) and (math.isnan(v) or math.isinf(v)):
        return "inf" if isinstance(v, float) and math.isinf(v) else "n/a"
    return fmt.format(v)


def _pct(v):
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f} %"


def _numbered_rows(w, head: str, columns: list, fmts: str) -> None:
    """A table of runs numbered from 1: ``head`` names the columns after the number, each of
    ``columns`` a list of values, formatted by the ``|``-separated ``fmts``."""
    fmt = fmts.split("|")
    w(f"| {head} |")
    w("|---" * (len(fmt) + 1) + "|")
    for i, row in enumerate(zip(*columns), 1):
        w(f"| {i} | " + " | ".join(f.format(v) for f, v in zip(fmt, row)) + " |")


def goals(res: dict) -> list:
    """The issue's goals, each with the measured numbers and met / not met."""
    S = res["sections"]
    out = []
    tr = S.get("tracking", {})
    if TUNED_LAW in tr and TUNED_PID in tr:
        a = tr[TUNED_LAW]["max_abs_error_motion_m"]
        b = tr[TUNED_PID]["max_abs_error_motion_m"]
        out.append({"goal": "nominal plant: tuned law's max error during motion <= tuned PID's",
                    "met": bool(a <= b),
                    "detail": f"tuned law {um(a, 4)} um vs tuned PID {um(b, 4)} um"})
    rob = S.get("robustness", {}).get("controllers", {})
    if TUNED_PID in rob:
        pid_p95 = rob[TUNED_PID]["max_error_motion_m"]["p95"]
        for name in (PAPER_LAW, TUNED_LAW, TUNED_LAW_PROOF):
            if name in rob:
                p95 = rob[name]["max_error_motion_m"]["p95"]
                out.append({"goal": f"robustness sweep: {name}'s p95 max error during motion "
                                    "<= 1/5 of the tuned PID's",
                            "met": bool(p95 <= pid_p95 / 5.0),
                            "detail": f"{um(p95)} um vs tuned PID {um(pid_p95)} um "
                                      f"(ratio {_f(p95 / pid_p95 if pid_p95 else math.nan)})"})
    ros = S.get("ros", {})
    ls = ros.get("lockstep", {})
    if ls.get("ok"):
        real_time, pingpong = _lockstep_goals_met(ls)
        out.append({"goal": "lockstep graph >= 1x real time at 2.5 kHz",
                    "met": real_time,
                    "detail": f"{ls['steps_per_s']:.0f} steps/s "
                              f"({ls['real_time_factor_2500hz']:.2f}x)"})
        if "ratio_to_pingpong_events" in ls:
            near = ls.get("beside", {})
            out.append({"goal": "lockstep graph >= 0.6 of the bare rclpy ping-pong (same "
                                "executor as the nodes: EventsExecutor)",
                        "met": pingpong,
                        "detail": (f"median ratio {_f(near.get('median_ratio'), '{:.2f}')} over "
                                   f"{len(near.get('ratios', []))} run(s), each with a ping-pong "
                                   "right after it ("
                                   + ", ".join(f"{r:.2f}" for r in near.get("ratios", []))
                                   + "); against the ping-pong at the start: "
                                   f"{ls['ratio_to_pingpong_events']:.2f} (SingleThreadedExecutor: "
                                   f"{_f(ls.get('ratio_to_pingpong_single'), '{:.2f}')})")})
    else:
        out.append({"goal": "lockstep graph >= 1x real time and >= 0.6 of ping-pong",
                    "met": False, "detail": "not measured: " + str(ls.get("reason", "skipped"))})
    cp = ros.get("composed", {})
    if cp.get("ok"):
        out.append({"goal": "composed lockstep graph (the three nodes in one process, "
                            "piezo_loop) >= 1x real time at 2.5 kHz",
                    "met": bool(cp["median_steps_per_s"] >= 2500.0),
                    "detail": f"median {cp['median_steps_per_s']:.0f} steps/s "
                              f"({cp['real_time_factor_2500hz']:.2f}x) over "
                              f"{len(cp['runs'])} run(s)"})
        r2 = cp.get("median_ratio_to_pingpong_two_processes")
        out.append({"goal": "composed lockstep graph >= 0.6 of the bare rclpy ping-pong "
                            "between two processes",
                    "met": bool(r2 is not None and r2 >= 0.6),
                    "detail": f"median ratio {_f(r2, '{:.2f}')}; it does not cross processes, "
                              "so against a ping-pong between two nodes of one process (its "
                              "own limit) it is "
                              f"{_f(cp.get('median_ratio_to_pingpong_one_process'), '{:.2f}')}"})
    rc = ros.get("recording", {})
    if rc.get("ok"):
        out.append({"goal": "recording slows the lockstep loop by <= 10 % (issue 4)",
                    "met": bool(rc["cost"] <= 0.10),
                    "detail": f"{_pct(rc['cost'])} (median of {rc['pairs']} alternating "
                              f"pair(s), ratios {', '.join(f'{r:.2f}' for r in rc['ratios'])}); "
                              "subscribers that take nothing alone cost "
                              f"{_pct(rc['null_cost'])}"})
    elif ros and not ros.get("lockstep", {}).get("skipped"):
        out.append({"goal": "recording slows the lockstep loop by <= 10 % (issue 4)",
                    "met": False, "detail": "not measured: " + str(rc.get("reason", "skipped"))})
    return out


def _rel(path: str, md_path: str) -> str:
    return os.path.relpath(path, os.path.dirname(os.path.abspath(md_path)))


def markdown(res: dict, png_path: str, md_path: str) -> str:
    S = res["sections"]
    m = res["machine"]
    L = []
    w = L.append
    w("# Benchmarks")
    w("")
    w(f"Generated by `{res['command']}` (mode: {res['mode']}) on {m['date']}, in "
      f"{res.get('seconds', 0):.0f} s.")
    w(f"Machine: {m['cores']} cores ({m['cpu'] or 'unknown CPU'}), {m['implementation']} "
      f"{m['python']}, numpy {m['numpy']}, rclpy {m['rclpy'] or 'not installed'}, "
      f"{m['platform']}; load average at start {m.get('load_average_at_start')}.")
    w("The machine is shared with other work: every timing is one run's ratio or distribution, "
      "not a guarantee (the test suite runs `python -m bench --quick` only to check the harness, "
      "with no timing assertion). Regenerate with `python -m bench` (full) from the repository "
      "root; the JSON with every number is `bench/results/benchmarks.json`.")
    w("")
    # ---------------------------------------------------------------- goals
    w("## Goals of issue 6")
    w("")
    w("| goal | measured | verdict |")
    w("|---|---|---|")
    for g in res["goals"]:
        w(f"| {g['goal']} | {g['detail']} | {'met' if g['met'] else '**NOT MET**'} |")
    w("")
    # ---------------------------------------------------------------- tracking
    w("## 1. Tracking on the paper scenario (nominal simulated stage)")
    w("")
    w("Fig. 3 trajectory (5 -> 35 -> 5 um, 51 ms quintic moves, 0.602 s) on `StageParams()` "
      "(the stage of `config/paper.yaml`), in process (`piezo_sim.core.loop.run`, the loop the lockstep "
      "graph reproduces exactly). Errors use the true position; windows as defined in "
      "`piezo_control/core/metrics.py` (motion: desired velocity or acceleration non-zero; steady: "
      "second half of every dwell).")
    w("")
    w("| controller | max error, motion (um) | RMS error, motion (um) | max error, steady (um) "
      "| max voltage (V) | saturated samples |")
    w("|---|---|---|---|---|---|")
    w("| *paper, Section VII* | *0.5* | - | *0.03* | - | - |")
    for name, r in S["tracking"].items():
        w(f"| {name} | {um(r['max_abs_error_motion_m'], 4)} | {um(r['rms_error_motion_m'], 4)} | "
          f"{um(r['max_abs_error_steady_m'], 4)} | {_f(r['max_voltage_v'], '{:.2f}')} | "
          f"{r['saturated_samples']} |")
    w("")
    # ---------------------------------------------------------------- tuning
    T = S["tuning"]
    w("## Tuning (`bench/tune.py`)")
    w("")
    w("`python -m bench.tune --which all --write` (seed 1) produced `config/tuned_law.yaml`, "
      "`config/tuned_law_proof.yaml`, `config/tuned_pid.yaml` and `bench/tuned_pid_ff.yaml`. "
      "The same procedure and budget for every controller:")
    w("")
    w("* scenario: the paper trajectory on the nominal stage; **objective**: max |x - x_d| "
      "during motion, minimised;")
    w(f"* **constraints**: nominal run stable, no saturated sample, steady error <= "
      f"{tune.STEADY_MAX_M * 1e6:g} um; **stability margin**: the same gains on the 8 plants "
      f"with m, b, k at {1 - tune.MARGIN_SCALE:g}x / {1 + tune.MARGIN_SCALE:g}x nominal (every "
      f"corner of the +-30 % box) stable, never saturating, and within {tune.MARGIN_RATIO:g}x "
      f"of the nominal error; `{TUNED_LAW_PROOF}` (`law_proof`) must also satisfy the paper's "
      "(32), (34) and m* > 0 at the nominal plant (`law.check_stability`); `tuned law`, the "
      "set compared with the PID, is held to the PID's constraints only (the PID has no such "
      "condition, and the proof's are sufficient, far from necessary: see section 2);")
    w("* **search**: log-uniform random search (1500 candidates, `numpy.random.default_rng(1)`, "
      "values rounded to 3 significant digits before evaluation so the stored numbers are the "
      "evaluated ones), then a coordinate search (factors 4, 2, 1.41, 1.19, 1.09) from the 3 "
      "best feasible candidates and from the start point (the paper's gains for the law); "
      "the velocity estimator (backward or filtered difference) is part of the search;")
    w("* the PID's anti-windup is conditional integration; its feed-forward is off in "
      "`tuned PID` and searched in `tuned PID + feed-forward`.")
    w("")
    w("Search boxes (log scale):")
    w("")
    for which, space in tune.SPACES.items():
        parts = []
        for k, v in space.items():
            parts.append(f"{k} {{{', '.join(v)}}}" if isinstance(v[0], str)
                         else f"{k} [{v[0]:g}, {v[1]:g}]")
        w(f"* {which}: " + "; ".join(parts))
    w("")
    w("| set | objective (um) | feasible | worst margin plant (x nominal error) | (32)/(34)/m*>0 at "
      "nominal |")
    w("|---|---|---|---|---|")
    for which, c in T.get("check", {}).items():
        w(f"| {which} | {um(c['objective_m'], 4)} | {c['feasible']} | "
          f"{_f(c['worst_margin_ratio'], '{:.2f}')} | "
          f"{'-' if c['check_stability_ok'] is None else c['check_stability_ok']} |")
    w("")
    if "rerun" in T:
        w("Reproducibility: this run repeated the tuning from scratch: " + "; ".join(
            f"{w_}: {um(r['objective_m'], 4)} um in {r['runs']} runs / {_f(r['seconds'], '{:.0f}')}"
            f" s, identical to the stored set: **{'yes' if r['identical_to_stored'] else 'no'}**"
            for w_, r in T["rerun"].items()) + ".")
        w("")
    w("Tuned gains (the paper's in brackets):")
    w("")
    ctrl = res["controllers"]
    g = ctrl.get(TUNED_LAW, {}).get("gains", {})
    if g:
        from piezo_control.core.law import Gains
        p = Gains()
        keys = ("k_p", "k_v", "K_inv", "alpha", "m_eq", "boundary_layer", "d", "k_s",
                "velocity_estimator", "velocity_cutoff_hz")
        def paper(k):
            v = getattr(p, k)
            return list(v) if isinstance(v, tuple) else v
        w("* law: " + ", ".join(f"{k} = {g[k]} ({paper(k)})" for k in keys))
        gp = ctrl.get(TUNED_LAW_PROOF, {}).get("gains", {})
        if gp:
            w(f"* {TUNED_LAW_PROOF}: " + ", ".join(f"{k} = {gp[k]} ({paper(k)})" for k in keys))
    for name in (TUNED_PID, "tuned PID + velocity/acceleration feed-forward"):
        g = ctrl.get(name, {}).get("gains", {})
        if g:
            keys = ("p", "i", "d", "velocity_estimator", "velocity_cutoff_hz", "anti_windup",
                    "ff_velocity", "ff_acceleration")
            w(f"* {name}: " + ", ".join(f"{k} = {g[k]}" for k in keys))
    w("")
    g = ctrl.get(TUNED_LAW, {}).get("gains", {})
    if g:
        from piezo_control.core.law import Gains
        p = Gains()
        w(f"How the tuned law differs from the paper's: k_p = {g['k_p']:g} V/m "
          f"({g['k_p'] / p.k_p:.0f}x the paper's; the stiffness is 2e6 V/m), m_eq = "
          f"{g['m_eq']:g}"
          + (" (so m* = m - m_eq > 0 for every m the sweep draws, >= 0.0525)"
             if g["m_eq"] < 0.0525 else "") + ", and "
          f"a {g['velocity_estimator']} velocity estimate. The phi_hat_dc adaptation "
          "(K_inv[3]) integrates sigma = e_p_dot + alpha s(e_p), i.e. acts as an integral "
          "action; the tuned law is a high-gain PID-like loop plus the adaptive feed-forward "
          "of x_d.")
        w("")
    # ---------------------------------------------------------------- robustness
    R = S["robustness"]
    w("## 2. Robustness: the same gains on random plants")
    w("")
    w(f"{R['n']} plants drawn by `bench/robustness.py` (seed {R['seed']}, uniform, "
      "independent), the paper trajectory, gains fixed:")
    w("")
    w("| quantity | range |")
    w("|---|---|")
    b = robustness.BOUNDS
    w(f"| m, b, k | x[{b['m_factor'][0]:g}, {b['m_factor'][1]:g}] of 0.105 V s^2/m, 3000 V s/m, "
      "2e6 V/m |")
    w(f"| Bouc-Wen a, beta | x[{b['bw_a_factor'][0]:g}, {b['bw_a_factor'][1]:g}] of 0.3, "
      "0.03 1/V |")
    w(f"| v_dc | [{b['v_dc_v'][0]:g}, {b['v_dc_v'][1]:g}] V |")
    w(f"| load f_e, and a step f_e_step at a random time in [{b['f_e_step_time_s'][0]:g}, "
      f"{b['f_e_step_time_s'][1]:g}] s | [{b['f_e_v'][0]:g}, {b['f_e_v'][1]:g}] V each |")
    w(f"| sinusoid 1: amplitude, frequency | [0, {b['v_dn_amplitude_1_v'][1]:g}] V, "
      f"[{b['v_dn_frequency_1_hz'][0]:g}, {b['v_dn_frequency_1_hz'][1]:g}] Hz |")
    w(f"| sinusoid 2: amplitude, frequency | [0, {b['v_dn_amplitude_2_v'][1]:g}] V, "
      f"[{b['v_dn_frequency_2_hz'][0]:g}, {b['v_dn_frequency_2_hz'][1]:g}] Hz |")
    w(f"| band-limited noise std | [0, {b['v_dn_noise_std_v'][1]:g}] V |")
    w("")
    w(f"**Stable** means: {res['stable_rule']}. Statistics are over all plants, unstable ones "
      "included with the error they produced (`inf`: the controller overflowed).")
    w("")
    nb = R["plants_beyond_amplifier"]
    w(f"{nb} of the {R['n']} plants ({100 * nb / R['n']:.1f} %) need more than the amplifier's "
      "120 V to hold 35 um (stiff k, strong hysteresis, adverse load; static estimate "
      "`robustness.required_voltage`): no controller can track those without saturating. "
      "The 'reachable' columns leave them out.")
    w("")
    w("| controller | stable | stable (reachable) | max error in motion (um): median / p95 / max "
      "| steady error (um): median / p95 / max | runs with saturation |")
    w("|---|---|---|---|---|---|")
    for name, c in R["controllers"].items():
        mm, ms = c["max_error_motion_m"], c["max_error_steady_m"]
        w(f"| {name} | {_pct(c['share_stable'])} | {_pct(c['share_stable_reachable'])} | "
          f"{um(mm['median'])} / {um(mm['p95'])} / {um(mm['max'])} | "
          f"{um(ms['median'], 4)} / {um(ms['p95'], 4)} / {um(ms['max'], 4)} | "
          f"{_pct(c['share_saturating'])} |")
    w("")
    w("Reachable plants only, max error during motion (um): " + "; ".join(
        f"{name}: median {um(c['max_error_motion_reachable_m']['median'])}, p95 "
        f"{um(c['max_error_motion_reachable_m']['p95'])}"
        for name, c in R["controllers"].items()) + ".")
    w("")
    w("**m* = m - m_eq < 0.** The proof needs m* > 0 (u1 of eq. 31). With m within +-50 % of "
      "0.105 and the paper's m_eq = 0.1, m* is negative for a large share of the plants:")
    w("")
    w("| law | m_eq | plants with m* < 0 | stable when m* > 0 | stable when m* < 0 | "
      "(32), (34), m* > 0 all hold |")
    w("|---|---|---|---|---|---|")
    for name, c in R["controllers"].items():
        if c["kind"] != "law":
            continue
        w(f"| {name} | {c['m_eq']:g} | {_pct(c['share_m_star_negative'])} | "
          f"{_pct(c['share_stable_m_star_positive'])} | "
          f"{_pct(c['share_stable_m_star_negative'])} | "
          f"{_pct(c['share_proof_conditions_hold'])} |")
    w("")
    w(f"![robustness]({_rel(png_path, md_path)})")
    w("")
    w("ECDFs: a curve further left and higher is better; the dashed lines are the paper's "
      "figures.")
    w("")
    # ---------------------------------------------------------------- ROS
    ros = S.get("ros", {})
    w("## 3. The ROS loop in real time at 2.5 kHz (three processes; and in one)")
    w("")
    rt = ros.get("realtime", {})
    if ros.get("skipped"):
        w(f"Skipped: {ros.get('reason')}.")
    elif rt.get("ok"):
        w("`python -m piezo_sim.nodes.plant`, `python -m piezo_control.nodes.trajectory` and "
          "`python -m piezo_control.nodes.controller`, each `--ros-args --params-file "
          "config/paper.yaml` (trajectory repeated), plus a monitor process "
          "(`bench/ros_loop.py`, EventsExecutor, deep reader queue) that records the arrival of "
          "every controller `~/state` message (stamped with its sample's stamp and published "
          "right after the `voltage` command) and the nodes' `/diagnostics`. The window is the "
          "span of the plant's diagnostics reports; rate and late ticks are the plant's own "
          "counters over it. Latency = arrival of the controller's output at the monitor minus "
          "the sample's stamp (plant and monitor read the same system clock; the `voltage` "
          "message itself has no stamp, so the stamped `~/state` published right after it "
          "pairs every output with its sample -- it includes the monitor's own reception "
          "delay). The plant times the commands itself too (its `/diagnostics`, whole run): "
          "arrival of the first command after each sample minus the instant that sample went "
          "out, exact while the controller keeps up (a late answer to an earlier sample counts "
          "as the newer sample's). A "
          "sample missed its deadline unless an output for it arrived within one period of its "
          "stamp; samples the controller never computed count as missed (its `position` queue "
          "is KEEP_LAST 1: behind, it takes the newest sample). CPU = utime + stime from "
          "/proc/<pid>/stat over the window, as a share of one core.")
        w("")
        rc = ros.get("realtime_composed", {})
        cols = [_realtime_rows(rt)] + ([_realtime_rows(rc)] if rc.get("ok") else [])
        w("| quantity | three processes |" + (" three nodes in one process (`piezo_loop`) |"
                                              if len(cols) > 1 else ""))
        w("|---" * (len(cols) + 1) + "|")
        for i, (label, _) in enumerate(cols[0]):
            w(f"| {label} | " + " | ".join(c[i][1] for c in cols) + " |")
        if rc.get("ok"):
            w("")
            w("The second column is the same run with the three nodes in one process "
              "(`python -m piezo_sim.nodes.composed`, as `piezo_sim.graph.runner --composed --realtime` "
              "starts it): the plant's and the trajectory's timers and the controller share "
              "one executor thread, so a command no longer waits for another process to wake.")
        elif rc and not rc.get("ok"):
            w("")
            w(f"Three nodes in one process: not measured: {rc.get('reason', 'unknown')}.")
    else:
        w(f"Not measured: {rt.get('reason', 'unknown')}.")
    w("")
    w("## 4. Lockstep throughput against a bare rclpy ping-pong")
    w("")
    for ex, label in (("single", "SingleThreadedExecutor"), ("events", "EventsExecutor")):
        pp = ros.get(f"pingpong_{ex}", {})
        if pp.get("ok"):
            w(f"* Ping-pong, rclpy {label}: **{pp['round_trips_per_s']:.0f} round trips/s** "
              f"({pp['us_per_round_trip']:.0f} us each, {pp['round_trips']} round trips).")
        elif not ros.get("skipped"):
            w(f"* Ping-pong, rclpy {label}: failed: {pp.get('reason')}")
    w("")
    w("Two processes, `JointState` on `ping` -> `Float64` on `pong` (the loop's `position` and "
      "`voltage` types), reliable KEEP_LAST 1, one message in flight: the fastest a lockstep "
      "plant <-> controller exchange can go in Python on this machine. The nodes use the "
      "EventsExecutor (`piezo_control.ros.process.make_executor`), so that is the limit to "
      "compare with.")
    w("")
    ls = ros.get("lockstep", {})
    if ls.get("ok"):
        w(f"Lockstep graph (`lockstep: true`, `use_sim_time: true` on all nodes; steps/s from "
          f"the plant's sample counter in its diagnostics, nothing else subscribed): "
          f"**{ls['steps_per_s']:.0f} steps/s** over {ls['samples']} steps = "
          f"{ls['real_time_factor_2500hz']:.2f}x real time at 2.5 kHz; ratio to the "
          f"EventsExecutor ping-pong {_f(ls.get('ratio_to_pingpong_events'), '{:.2f}')}, to the "
          f"SingleThreadedExecutor one {_f(ls.get('ratio_to_pingpong_single'), '{:.2f}')}. "
          "CPU per node: " + ", ".join(f"{k} {_pct(v)}" for k, v in
                                       ls.get("cpu_share", {}).items()) + ".")
        near = ls.get("beside", {})
        if near.get("ratios"):
            w("")
            w("The machine's speed changes within minutes (the ping-pong at the start and the "
              "lockstep run are minutes apart), so each lockstep run as `piezo_sim.graph.runner` runs "
              "it is also compared with a ping-pong measured right after it:")
            w("")
            _numbered_rows(w, "run | lockstep (steps/s) | ping-pong right after (round trips/s) "
                           "| ratio", [near["lockstep_steps_per_s"],
                                       near["pingpong_round_trips_per_s"], near["ratios"]],
                           "{:.0f}|{:.0f}|{:.2f}")
            w("")
            w(f"Median ratio: **{near['median_ratio']:.2f}**.")
        w("")
        w("A lockstep step is one ping-pong round trip plus the nodes' work: the plant "
          "publishes `position` first, the controller already holds that stamp's `setpoint` "
          f"(the trajectory node sends its points up to `lead_samples` = {LOCKSTEP_LEAD} ahead "
          f"of the clock, `points_per_message` = {LOCKSTEP_BATCH} to a message, so the "
          f"controller takes a setpoint message only every {LOCKSTEP_BATCH} samples) and takes "
          "its time from the sample (`clock_from_position`), so it answers at once; the plant's "
          "`/clock` and `~/ground_truth`, the trajectory's next points and the controller's "
          "`~/state` go out while the other side computes (`piezo_sim.graph.runner.lockstep_params`).")
        sa = ros.get("sent_ahead", {})
        if sa.get("ok"):
            w("")
            w("What that buys, against the plain design (a setpoint published on each `/clock`, "
              "which the controller waits for, and the controller reading `/clock` too), in "
              "alternating pairs:")
            w("")
            _numbered_rows(w, "pair | as `piezo_sim.graph.runner` runs it (steps/s) | plain design "
                           "(steps/s)", [sa["plain_steps_per_s"], sa["without_steps_per_s"]],
                           "{:.0f}|{:.0f}")
            w("")
            w(f"Speed-up: **{sa['speedup']:.2f}x** (median over {sa['pairs']} pair(s)); the "
              "result is the same to the last bit either way (`test/test_graph.py`).")
    elif not ros.get("skipped"):
        w(f"Lockstep not measured: {ls.get('reason', 'unknown')}.")
    w("")
    cp = ros.get("composed", {})
    if cp.get("ok"):
        w("### The three nodes in one process")
        w("")
        w("The same lockstep graph with its three nodes in one process on one EventsExecutor "
          "(`piezo_loop`, `piezo_sim.nodes.composed`; `python -m piezo_sim.graph --composed`; the "
          "same nodes, topics and parameters, and the same result to the last bit, "
          "`test/test_graph.py`). Each run is followed by the two-process ping-pong and by the "
          "same ping-pong between two nodes of one process (`python -m bench.ros_loop "
          "pingpong-inprocess`):")
        w("")
        runs = cp["runs"]
        _numbered_rows(w, "run | composed (steps/s) | ping-pong, two processes (round trips/s) "
                       "| ratio | ping-pong, one process (round trips/s) | ratio",
                       [[r["steps_per_s"] for r in runs],
                        [r["pingpong_two_processes"] or math.nan for r in runs],
                        [r["steps_per_s"] / r["pingpong_two_processes"]
                         if r["pingpong_two_processes"] else math.nan for r in runs],
                        [r["pingpong_one_process"] or math.nan for r in runs],
                        [r["steps_per_s"] / r["pingpong_one_process"]
                         if r["pingpong_one_process"] else math.nan for r in runs]],
                       "{:.0f}|{:.0f}|{:.2f}|{:.0f}|{:.2f}")
        w("")
        cpu = [r["cpu_share"] for r in runs if r.get("cpu_share") is not None]
        w(f"Median **{cp['median_steps_per_s']:.0f} steps/s** = "
          f"{cp['real_time_factor_2500hz']:.2f}x real time, "
          f"{_f(cp.get('ratio_to_three_processes'), '{:.2f}')}x the three-process graph's first "
          "run above"
          + (f"; the process used {_pct(cpu[-1])} of a core (one executor thread plus the "
             "middleware's)" if cpu else "")
          + ". In one process no message has to wake another process, and the step is "
          "mostly one executor thread's work: the plant's integration, the law, and rclpy's "
          "conversion of each message. That work, not the middleware, is now the limit: the "
          "ping-pong between two nodes of one process is several times faster than the loop.")
        w("")
    rc = ros.get("recording", {})
    if rc.get("ok"):
        w("### The cost of recording")
        w("")
        w(f"The same lockstep run ({rc['steps']} steps) without and with `piezo_control.nodes.recorder` "
          "(its default topics: position, setpoint, voltage, ~/state, ~/ground_truth, "
          "/diagnostics; its own process, all its threads at `nice` 10 -- `nice_middleware`, as "
          "`piezo_sim.graph.runner --record` runs it in lockstep), in alternating pairs so that a "
          "change of the machine's load hits both halves of a pair:")
        w("")
        _numbered_rows(w, "pair | without (steps/s) | with (steps/s) | ratio | position messages "
                       "in the bag | with subscribers that take nothing (steps/s) | ratio",
                       [rc["plain_steps_per_s"], rc["recorded_steps_per_s"], rc["ratios"],
                        rc["recorded_positions"], rc["null_steps_per_s"], rc["null_ratios"]],
                       "{:.0f}|{:.0f}|{:.2f}|{}|{:.0f}|{:.2f}")
        w("")
        w(f"Cost: **{_pct(rc['cost'])}** (1 - median ratio); the recorder used "
          f"{_pct(rc.get('recorder_cpu_share'))} of a core in the last recorded run. The last "
          "two columns measure what any recorder pays before it does anything: a process "
          "whose subscriptions to the same topics (and `/clock`) are matched and never taken "
          "(KEEP_LAST 1, no executor, `python -m bench.ros_loop null-subscribers`) costs the "
          f"loop **{_pct(rc['null_cost'])}**. That part is the middleware delivering about "
          "five more messages per step to another process, on the writers' side and in that "
          "process's receive threads, on a machine whose two cores the loop keeps busy; what "
          "the recorder itself adds (taking and writing) is the difference.")
        w("")
    # ---------------------------------------------------------------- simulator
    sim = S["simulator"]
    th, ac = sim["throughput"], sim["accuracy"]
    w("## 5. The in-process simulator")
    w("")
    w("| quantity | value |")
    w("|---|---|")
    w(f"| closed loop (stage + law + trajectory + recording), {th['steps']} steps | "
      f"{th['loop_law_steps_per_s']:.0f} steps/s ({th['loop_law_us_per_step']:.1f} us/step, "
      f"{th['loop_law_steps_per_s'] / 2500:.0f}x real time) |")
    w(f"| closed loop with the PID | {th['loop_pid_steps_per_s']:.0f} steps/s |")
    w(f"| stage alone (measure + step) | {th['stage_steps_per_s']:.0f} steps/s |")
    w(f"| law alone (update) | {th['law_updates_per_s']:.0f} updates/s |")
    w(f"| max deviation of x from solve_ivp over {ac['samples']} closed-loop samples "
      f"(x spans {ac['x_span_m'] * 1e6:.1f} um) | {ac['max_dev_x_m']:.2e} m |")
    w(f"| max deviation of x_dot | {ac['max_dev_x_dot_m_s']:.2e} m/s |")
    w(f"| max deviation of amplifier output u / hysteresis h | {ac['max_dev_u_v']:.2e} V / "
      f"{ac['max_dev_h_v']:.2e} V |")
    w("")
    w(f"Reference: {ac['reference']}; the stage replays the D/A outputs of a closed-loop run "
      "of the paper's law (`bench/simulator.py`).")
    w("")
    # ---------------------------------------------------------------- honest notes
    w("## Where the goals are not met, and what that means")
    w("")
    for g in res["goals"]:
        if not g["met"]:
            w(f"* **{g['goal']}**: {g['detail']}.")
    w("")
    w(NOTES_PLACEHOLDER)
    return "\n".join(L).replace(NOTES_PLACEHOLDER, notes(res)) + "\n"


NOTES_PLACEHOLDER = "@@NOTES@@"


def _composed_realtime(rc: dict) -> str:
    """A sentence of the real-time note on the composed run (section 3's second column)."""
    if not rc.get("ok"):
        return ""
    held = rc["achieved_rate_hz"] >= 0.99 * rc["target_rate_hz"] and rc["missed_share"] < 0.01
    return (f"With the three nodes in one process the timer reaches "
            f"{rc['achieved_rate_hz']:.0f} Hz ({_pct(rc['late_ticks_share'])} late ticks) and "
            f"{_pct(rc['missed_share'])} of the samples miss their command"
            + (": in this run one executor thread kept up. " if held else
               ": one executor thread does not keep up with the three nodes' work either. "))


def _realtime_rows(rt: dict) -> list:
    """(quantity, value) rows of one real-time run of section 3, in table order."""
    rows = [("window, plant samples", f"{rt['span_s']:.1f} s, {rt['samples']}"),
            ("achieved sample rate", f"{rt['achieved_rate_hz']:.0f} Hz (target 2500)"),
            ("late ticks (interval > 1.5 periods) / longest interval",
             f"{_pct(rt['late_ticks_share'])} / {rt['plant_max_interval_s'] * 1e3:.1f} ms"),
            ("samples the controller computed", _pct(rt["controller_computed_share"])),
            ("latency stamp -> controller output, median / p99 / max",
             f"{rt['latency_median_s'] * 1e6:.0f} / {rt['latency_p99_s'] * 1e6:.0f} / "
             f"{rt['latency_max_s'] * 1e6:.0f} us"),
            ("samples whose command missed the next sample", _pct(rt["missed_share"]))]
    pd = rt.get("plant_diagnostics", {})
    if "command_latency_p50_us" in pd:
        n_cmd = float(pd["commands_before_next_sample"])
        n_miss = float(pd["samples_without_command"])
        rows.append(("at the plant: sample out -> first command in, median / p99 / max (whole "
                     "run)", f"{float(pd['command_latency_p50_us']):.0f} / "
                     f"{float(pd['command_latency_p99_us']):.0f} / "
                     f"{float(pd['command_latency_max_us']):.0f} us"))
        rows.append(("at the plant: samples with no command before the next sample (whole run)",
                     _pct(n_miss / (n_cmd + n_miss) if n_cmd + n_miss else math.nan)))
    else:
        rows += [("at the plant: sample out -> first command in, median / p99 / max (whole "
                  "run)", "-"),
                 ("at the plant: samples with no command before the next sample (whole run)",
                  "-")]
    rows.append(("CPU per process (share of one core)", ", ".join(
        f"{k} {_pct(v)}" for k, v in rt.get("cpu_share", {}).items())))
    rows.append(("controller: safe-state entries (sensor timeout)",
                 str(rt.get("controller_diagnostics", {}).get("safe_state_entries", "n/a"))))
    return rows


def _plant_side(pd: dict) -> str:
    """The plant's own command timing (its /diagnostics), as a clause of the real-time note."""
    if "command_latency_p50_us" not in pd:
        return ""
    missed = float(pd["samples_without_command"])
    share = missed / max(1.0, missed + float(pd["commands_before_next_sample"]))
    return (f"; counted from the instant each sample actually left the plant, the median is "
            f"{float(pd['command_latency_p50_us']):.0f} us and {_pct(share)} of the samples got "
            "no command before the next one")


def notes(res: dict) -> str:
    """Plain-language reading of the numbers (computed, so it cannot drift from them)."""
    S = res["sections"]
    tr = S["tracking"]
    R = S["robustness"]
    rob = R["controllers"]
    lines = []
    if PAPER_LAW in tr and TUNED_PID in tr and TUNED_LAW in tr:
        a = tr[TUNED_LAW]["max_abs_error_motion_m"]
        b = tr[TUNED_PID]["max_abs_error_motion_m"]

        def against_pid(x):
            return (f"{100 * (x / b - 1):.0f} % behind the PID" if x > b
                    else f"{100 * (1 - x / b):.0f} % ahead of the PID")
        text = (
            f"* **Nominal plant.** The paper's gains give "
            f"{um(tr[PAPER_LAW]['max_abs_error_motion_m'], 3)} um during motion and "
            f"{um(tr[PAPER_LAW]['max_abs_error_steady_m'], 3)} um at rest (paper: 0.5 / 0.03 um). "
            f"Tuned by the same procedure, constraints and budget, the law reaches {um(a, 4)} um "
            f"and the PID {um(b, 4)} um: the law is {against_pid(a)}.")
        if TUNED_LAW_PROOF in tr:
            c = tr[TUNED_LAW_PROOF]["max_abs_error_motion_m"]
            text += (f" Held also to the proof's conditions (32), (34) and m* > 0 at the nominal "
                     f"plant, which the PID has no counterpart of, it reaches {um(c, 4)} um, "
                     f"{against_pid(c)}.")
        text += (
            " How much depends on the search (measured on 2026-12-15 with `python -m "
            "bench.tune --which law|pid --seed N` and `--n-random 6000 --n-starts 10`): seeds "
            "1-4 give 0.0705, 0.0570, 0.0701 and 0.0656 um for the law against 0.0715, 0.0712, "
            "0.0690 and 0.0747 um for the PID -- the law ahead by 1, 20 and 12 % at seeds 1, 2 "
            "and 4, behind by 2 % at seed 3 -- and four times the candidates with 10 starts "
            "give 0.0566 um against 0.0670 um (16 % ahead); within (32)/(34) the law's best "
            "over seeds 1-4 was 0.0706 um (2026-12-14) and 0.0717 um with the larger budget, "
            "behind the PID. The simulated stage is overdamped and almost linear along the "
            "trajectory, sampled at 2.5 kHz with 2 nm noise: a high-gain PI(D) (integral gain "
            "~4e10 V/(m s), a closed-loop bandwidth near the sampling limit) already does well, "
            "and what the law adds on the plant it was tuned on is its adaptive feed-forward of "
            "x_d, when the proof's conditions do not hold its gains back.")
        lines.append(text)
    plants = R.get("plants", [])
    reach = R.get("reachable", [])
    if TUNED_PID in R.get("per_plant", {}) and plants:
        st = R["per_plant"][TUNED_PID]["stable"]
        bad = [p for p, ok, r in zip(plants, st, reach) if r and not ok]
        if bad:
            low_b = sum(1 for p in bad if p["b"] < 0.75 * 3000.0)
            share_all = sum(1 for p, r in zip(plants, reach) if r and p["b"] < 0.75 * 3000.0) \
                / max(1, sum(reach))
            lines.append(
                f"* **Why the PID loses the sweep.** Of the {len(bad)} reachable plants on which "
                f"the tuned PID is not stable, {low_b} have b < 0.75x nominal (against "
                f"{100 * share_all:.0f} % of all reachable plants): with its proportional gain "
                "above the stiffness, less damping turns it into a sustained oscillation of "
                "several um (no saturation, no divergence; 'unstable' by the final-error rule). "
                "Its margin check covered +-30 %, the sweep goes to +-50 %. The law's robust and "
                "adaptive terms keep its worst cases near 1-3 um, so its p95 is a fraction of "
                "the PID's even though the medians are close.")
    if PAPER_LAW in rob:
        c = rob[PAPER_LAW]
        lines.append(
            f"* **The proof's conditions are conservative.** With the paper's gains, (32), (34) "
            f"and m* > 0 hold for only {_pct(c['share_proof_conditions_hold'])} of the plants "
            f"(m* < 0 for {_pct(c['share_m_star_negative'])}), yet the law is stable on "
            f"{_pct(c['share_stable'])} of them, including "
            f"{_pct(c['share_stable_m_star_negative'])} of the m* < 0 ones. (32a), k_p > 2 alpha^2 m*/epsilon^2 - k, fails with the "
            "paper's k_p = 5000 V/m as soon as m* > (k_p + k) epsilon^2 / (2 alpha^2), "
            "0.005 to 0.015 V s^2/m over the sweep's k: the conditions are sufficient, far "
            "from necessary.")
    ab = {n: rob[n] for n in rob if "adaptation off" in n or "sign switching" in n}
    for n, c in ab.items():
        if "adaptation off" in n:
            lines.append(
                f"* **Ablation, adaptation off**: {um(tr[n]['max_abs_error_motion_m'], 2)} um "
                "at the nominal plant. phi_hat_dc (and phi_hat_k) are the law's only source of "
                "the ~70 V that hold 35 um against k = 2e6 V/m; k_p = 5000 V/m alone moves the "
                "stage by a fraction of a micrometre.")
        else:
            lines.append(
                f"* **Ablation, sign law (18)**: d = 31 V switched every 400 us chatters "
                f"({um(tr[n]['max_abs_error_motion_m'], 2)} um, {tr[n]['saturated_samples']} "
                "saturated samples at the nominal plant): the boundary layer (45)/(46) is what "
                "makes the discrete-time law usable. Removing the robust term altogether (d = 0) "
                "costs little here, because the adaptation already absorbs v_dc and the load.")
    ros = S.get("ros", {})
    rt, ls = ros.get("realtime", {}), ros.get("lockstep", {})
    load = res["machine"].get("load_average_at_start")
    if rt.get("ok"):
        lines.append(
            f"* **Real time is not held on this machine.** Two cores shared with other jobs "
            f"(load average {load[0]:.1f} at the start) and three Python nodes needing about "
            f"{sum(v for v in rt['cpu_share'].values() if v) * 100:.0f} % of a core together: "
            f"the plant's timer reaches {rt['achieved_rate_hz']:.0f} Hz with "
            f"{_pct(rt['late_ticks_share'])} late ticks, the controller computes "
            f"{_pct(rt['controller_computed_share'])} of the samples, and the median latency "
            f"({rt['latency_median_s'] * 1e6:.0f} us from the sample's stamp, which includes "
            "the plant's own late ticks) is beyond the 400 us period, so most commands miss "
            "the next sample (the plant then holds the previous one)"
            + _plant_side(rt.get("plant_diagnostics", {})) + ". "
            "Gaps longer than the controller's `sensor_timeout` (4 ms) sent it into its safe "
            f"state {rt.get('controller_diagnostics', {}).get('safe_state_entries', '?')} times. "
            + _composed_realtime(ros.get("realtime_composed", {})) +
            "Run the ROS loop in lockstep (exact, deterministic) on a machine like this one; "
            "real time at 2.5 kHz needs free cores (or a compiled controller).")
    if ls.get("ok"):
        per_step = {k: (v / ls["steps_per_s"] * 1e6 if v else None)
                    for k, v in ls["cpu_share"].items()}
        lines.append(
            f"* **Lockstep throughput.** {ls['steps_per_s']:.0f} steps/s; CPU per step: "
            + ", ".join(f"{k} {v:.0f} us" for k, v in per_step.items() if v is not None)
            + ". The bare ping-pong moves one message each way in "
            f"{ros['pingpong_events']['us_per_round_trip']:.0f} us; a lockstep step is that "
            "round trip (position -> voltage) plus each node's Python work per message "
            "(conversions, buffers, the `~/state` and `~/ground_truth` vectors, counters), and "
            "the messages off the critical path (`/clock`, the setpoint sent ahead, `~/state`, "
            "`~/ground_truth`) still take CPU on the same two cores. "
            + _goals_sentence(*_lockstep_goals_met(ls))
            + " The ratio to the slower SingleThreadedExecutor ping-pong is "
            f"{_f(ls.get('ratio_to_pingpong_single'), '{:.2f}')}.")
        total = sum(v for v in per_step.values() if v is not None)
        cores = res["machine"].get("cores") or os.cpu_count() or 1
        if total > 0:
            lines.append(
                f"* **The CPU ceiling.** The three nodes need {total:.0f} us of CPU per step "
                f"together, so {cores} core(s) allow at most {cores * 1e6 / total:.0f} steps/s "
                "even if every node overlapped perfectly with the others "
                f"({cores * 1e6 / total / 2500:.2f}x real time); 1x real time needs at most "
                f"{cores * 400:.0f} us per step on this machine. Most of it is rclpy's per-message "
                "work (conversion of each message to and from Python, the executor's dispatch), "
                "which the loop's topics of issue 3 (`position`, `voltage`, `~/state`, "
                f"`~/ground_truth` and `/clock` every sample; the setpoints once every "
                f"{LOCKSTEP_BATCH}) "
                "multiply"
                + f"; the two cores were busy {ls['steps_per_s'] * total / (cores * 1e6):.0%} "
                "of the time (the rest is the round trip's waiting: plant and controller take "
                "turns). Beyond this, a faster graph needs fewer messages per step, fewer "
                "processes (the three nodes in one, section 4: no step crosses a process) or "
                "nodes in a compiled language, not a different executor.")
    return "\n".join(lines)


def _lockstep_goals_met(ls: dict) -> tuple:
    """(>= 1x real time at 2.5 kHz, >= 0.6 of the EventsExecutor ping-pong) of a lockstep run:
    the ratio is the median over the runs each measured next to a ping-pong (``beside``), as
    this machine's speed changes within minutes; the ratio to the ping-pong at the start only
    where there is none."""
    ratio = ls.get("beside", {}).get("median_ratio")
    if ratio is None:
        ratio = ls.get("ratio_to_pingpong_events", 0.0)
    return bool(ls["steps_per_s"] >= 2500.0), bool(ratio >= 0.6)


def _goals_sentence(real_time: bool, pingpong: bool) -> str:
    """Which of the two lockstep goals (1x real time, 0.6 of the ping-pong) this run met."""
    if real_time and pingpong:
        return "Both goals (1x real time, 0.6 of the ping-pong) are met in this run."
    if not (real_time or pingpong):
        return "Both goals (1x real time, 0.6 of the ping-pong) are missed in this run."
    met, missed = (("1x real time", "0.6 of the ping-pong") if real_time
                   else ("0.6 of the ping-pong", "1x real time"))
    return f"The goal of {met} is met in this run, {missed} is missed."

"""BENCHMARKS.md: sections 1-5 from the bench's result dict (one function per section, the same
text for the same results), then the sections kept in ``bench/sections/*.md``, in name order.

    python -m bench.report            # rewrite BENCHMARKS.md from the committed results
    python -m bench.report --check    # exit 1 if BENCHMARKS.md is not what that writes

Nothing is measured here: the results are ``bench/results/benchmarks.json`` (``python -m bench``
writes it and then this document) and the files a section names. A section file is Markdown,
``## N. Title`` first; a line ``<!-- generated: KIND PATH -->`` in it is replaced by the
rendering of the result file PATH by :data:`RENDERERS` [KIND], so a section may hold generated
tables beside its hand-written text. Adding a section is adding one file (and rerunning this).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import sys

from bench import report_ros, robustness, tune
from bench.common import REPO, TUNED_LAW_PROOF, um
from bench.goals import goals  # noqa: F401 - report.goals is the bench's entry
from bench.notes import notes
from bench.text import TUNED_LAW, TUNED_PID, num, pct, rel


def markdown(res: dict, png_path: str, md_path: str) -> str:
    """The whole of BENCHMARKS.md (``png_path``: the robustness plot, linked from ``md_path``)."""
    lines = []
    w = lines.append
    _header(w, res)
    _goals_table(w, res)
    _tracking(w, res["sections"])
    _tuning(w, res["sections"]["tuning"])
    _tuned_gains(w, res["controllers"])
    _robustness(w, res, png_path, md_path)
    ros = res["sections"].get("ros", {})
    report_ros.realtime(w, ros)
    report_ros.lockstep(w, ros)
    report_ros.composed(w, ros)
    report_ros.recording(w, ros)
    _simulator(w, res["sections"]["simulator"])
    _not_met(w, res)
    w(notes(res))
    w("")
    w(kept_sections())
    return "\n".join(lines).rstrip("\n") + "\n"


SECTIONS = os.path.join(REPO, "bench", "sections")
RESULTS = os.path.join(REPO, "bench", "results")
MD = os.path.join(REPO, "BENCHMARKS.md")
GENERATED = re.compile(r"^<!-- generated: (\w+) (\S+) -->$", re.M)


def _identify(res: dict) -> str:
    from bench import identify   # its numpy and fit imports only when a section asks for it
    return identify.markdown(res).split("\n", 2)[2]   # the section's own heading stays


def _realtime(res: dict) -> str:
    from bench import realtime_topics
    return realtime_topics.markdown(res["runs"], res["delay_sweep"]).split("\n", 2)[2]


def _realtime_loop(res: dict) -> str:
    from bench import realtime_md
    return realtime_md.markdown(_unclean(res)).split("\n", 2)[2]


def _starvation(res: dict) -> str:
    from bench import starvation
    return starvation.markdown(_unclean(res)).split("\n", 2)[2]


def _realtime_tuned(res: dict) -> str:
    from bench import realtime_tuned
    return realtime_tuned.markdown(_unclean(res)).split("\n", 2)[2]


def _timed(res: dict) -> str:
    from bench import timed
    return timed.markdown(_unclean(res)).split("\n", 2)[2]


def _starvation_goals(res: dict) -> str:
    from bench import realtime_md
    return realtime_md.starvation_goals(_unclean(res))


def _daqmx(res: dict) -> str:
    from bench import daqmx
    return daqmx.markdown(res).split("\n", 2)[2]


def _identify_realtime(res: dict) -> str:
    from bench import identify_realtime
    return identify_realtime.markdown(_unclean(res)).split("\n", 2)[2]


# KIND of a ``<!-- generated: KIND PATH -->`` line -> its rendering of the JSON at PATH
# (each the result's own Markdown, ``bench/results/KIND.md``, without its heading)
RENDERERS = {"identify": _identify, "realtime": _realtime, "realtime_loop": _realtime_loop,
             "starvation": _starvation, "starvation_goals": _starvation_goals,
             "daqmx": _daqmx, "identify_realtime": _identify_realtime,
             "realtime_tuned": _realtime_tuned, "timed": _timed}


def kept_sections(folder: str = SECTIONS) -> str:
    """The files of ``folder`` (``*.md``, in name order), each generated line rendered."""
    def render(m):
        kind, path = m.group(1), m.group(2)
        if kind not in RENDERERS:
            raise ValueError(f"unknown generated kind {kind!r} (known: {sorted(RENDERERS)})")
        with open(os.path.join(REPO, path), encoding="utf-8") as fh:
            return RENDERERS[kind](json.load(fh)).rstrip("\n")
    parts = []
    for path in sorted(glob.glob(os.path.join(folder, "*.md"))):
        with open(path, encoding="utf-8") as fh:
            parts.append(GENERATED.sub(render, fh.read()).strip("\n") + "\n")
    return "\n".join(parts)


def _unclean(obj):
    """Inverse of common.jsonable for the numbers: 'inf', '-inf', 'nan' strings back to floats."""
    if isinstance(obj, dict):
        return {k: _unclean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_unclean(v) for v in obj]
    if obj in ("inf", "-inf", "nan"):
        return float(obj)
    return obj


def from_stored(json_path: str, md_path: str) -> str:
    """BENCHMARKS.md from a stored ``benchmarks.json`` (its robustness plot beside it); the
    goals are judged again from its sections, by today's :func:`goals`."""
    with open(json_path, encoding="utf-8") as fh:
        res = _unclean(json.load(fh))
    res["goals"] = goals(res)
    png = os.path.join(os.path.dirname(os.path.abspath(json_path)), "robustness.png")
    return markdown(res, png_path=png, md_path=md_path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.report",
                                 description="BENCHMARKS.md from the committed results")
    ap.add_argument("--check", action="store_true",
                    help="write nothing; exit 1 if BENCHMARKS.md is out of date")
    ap.add_argument("--json", default=os.path.join(RESULTS, "benchmarks.json"))
    ap.add_argument("--md", default=MD)
    args = ap.parse_args(argv)
    wanted = from_stored(args.json, args.md)
    current = open(args.md, encoding="utf-8").read() if os.path.exists(args.md) else None
    if args.check:
        if current != wanted:
            print(f"{args.md} is out of date: run python -m bench.report", file=sys.stderr)
            return 1
        return 0
    with open(args.md, "w", encoding="utf-8") as fh:
        fh.write(wanted)
    print(f"wrote {args.md}")
    return 0


def _header(w, res: dict) -> None:
    """Title, how the file is made and how to add to it, the machine, how to read timings."""
    m = res["machine"]
    load = m.get("load_average_at_start")
    w("# Benchmarks")
    w("")
    w("<!-- GENERATED by `python -m bench.report`: edit bench/sections/*.md or bench/report.py, "
      "not this file -->")
    w("")
    w(f"Sections 1-5 and the goals were generated by `{res['command']}` (mode: {res['mode']}) "
      f"on {m['date']}, in {res.get('seconds', 0):.0f} s; the JSON with every number is "
      "`bench/results/benchmarks.json`. Sections 6 on are the files of `bench/sections/`, in "
      "name order, with the tables their `<!-- generated: ... -->` lines name rendered from "
      "their results. `python -m bench.report` rewrites this file from the committed results "
      "without measuring anything (`test/test_docs.py` checks that it is up to date); "
      "`python -m bench` measures sections 1-5 again and then writes it. To add a section, add "
      "one file, `bench/sections/<NN>-<name>.md` (`## NN. Title` first), and run "
      "`python -m bench.report`.")
    w("")
    if res.get("kept"):
        k = res["kept"]
        w(f"That run measured the parts the tuned sets change (tracking, tuning, robustness) "
          f"and kept sections {', '.join(k['sections'])} (the simulator's throughput and "
          f"accuracy, the ROS loop) from `{k['from']}` of {k['date']}.")
        w("")
    w(f"Machine: {m['cores']} cores ({m['cpu'] or 'unknown CPU'}), {m['implementation']} "
      f"{m['python']}, numpy {m['numpy']}, rclpy {m['rclpy'] or 'not installed'}, "
      f"{m['platform']}; load average at start "
      + (", ".join(f"{x:.2f}" for x in load) if load else "unknown") + ".")
    w("The machine is shared with other work: every timing is one run's ratio or distribution, "
      "not a guarantee (the test suite runs `python -m bench --smoke` only to check the harness, "
      "with no timing assertion).")
    w("")


def _goals_table(w, res: dict) -> None:
    """Every goal with its numbers and verdict."""
    w("## Goals of the benchmarks")
    w("")
    w("| goal | measured | verdict |")
    w("|---|---|---|")
    for g in res["goals"]:
        w(f"| {g['goal']} | {g['detail']} | {'met' if g['met'] else '**NOT MET**'} |")
    w("")


def _tracking(w, S: dict) -> None:
    """Section 1: every controller on the nominal stage."""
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
          f"{um(r['max_abs_error_steady_m'], 4)} | {num(r['max_voltage_v'], '{:.2f}')} | "
          f"{r['saturated_samples']} |")
    w("")


def _tuning(w, T: dict) -> None:
    """The tuning procedure, its search boxes and the stored sets re-checked."""
    from piezo_control.realtime import starvation as sv
    from piezo_control.realtime import timing
    from piezo_control.identification.tuning import DRIFT_CYCLES, DRIFT_RATIO
    w("## Tuning (`bench/tune.py`)")
    w("")
    w("`python -m bench.tune --which all --write` (seed 1) produced `config/tuned_law.yaml`, "
      "`config/tuned_law_proof.yaml`, `config/tuned_pid.yaml` and `bench/tuned_pid_ff.yaml`. "
      "The same procedure and budget for every controller:")
    w("")
    w("* scenario: the paper trajectory on the nominal stage, run twice: in lockstep (the "
      "in-process loop) and in the real-time loop under a **timing model** of the host "
      "(`piezo_control.realtime.timing`: `piezo_control.realtime.starvation.run` with the "
      "`sim` driver under the ideal clock, every deadline woken as late as the model draws "
      "it, lateness plus the loop's work, seeded per deadline, once per seed); the default "
      f"model is `piezo_control.realtime.timing.DEFAULT`, {T.get('timing') or 'this machine on a busy day'} "
      "(`--timing FILE` takes a user's figures, `--timing quiet` this machine quiet, "
      "`--timing none` is lockstep alone);")
    w("* **objective**: max |x - x_d| during motion, the worst of the lockstep run and the "
      "timed runs, minimised;")
    w(f"* **constraints**: the lockstep run and every timed run stable, no saturated sample, "
      f"steady error <= {tune.STEADY_MAX_M * 1e6:g} um; **long run**: the pattern repeated "
      f"{DRIFT_CYCLES} times (lockstep), its last cycle's RMS error in motion within "
      f"{DRIFT_RATIO:g}x of the first's and its steady error within {tune.STEADY_MAX_M * 1e6:g} um (an "
      "adaptation that drifts shows there, not in one cycle); **delay margin**: with every "
      "command twice the model's median lateness + work after its sample (the real loop, no "
      f"tick skipped) stable, unsaturated, steady within {tune.STEADY_MAX_M * 1e6:g} um and "
      f"within {tune.MARGIN_RATIO:g}x of the lockstep error; **starvation**: the cells of "
      f"section 12 ({len(sv.PLACES) * len(sv.BURSTS)} bursts of late ticks, seeds "
      f"{', '.join(map(str, sv.SEEDS))}), motion <= max({timing.MOTION_FLOOR_M * 1e6:g} um, "
      f"{timing.MOTION_RATIO:g}x the oracle), rest <= {timing.REST_MAX_M * 1e6:g} um; "
      f"**stability margin**: the same gains on the 8 plants "
      f"with m, b, k at {1 - tune.MARGIN_SCALE:g}x / {1 + tune.MARGIN_SCALE:g}x nominal (every "
      f"corner of the +-30 % box, lockstep) stable, never saturating, and within "
      f"{tune.MARGIN_RATIO:g}x of the nominal lockstep error; `{TUNED_LAW_PROOF}` (`law_proof`) "
      "must also satisfy the paper's (32), (34) and m* > 0 at the nominal plant "
      "(`piezo_control.core.stability.check_stability`); `tuned law`, the "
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
    w("The stored sets checked again by this run (objective: the worst of lockstep and the "
      "timed runs; the constraint a set misses, if any):")
    w("")
    w("| set | objective (um) | lockstep (um) | timed RMS (um) | feasible | worst margin plant "
      "(x nominal error) | (32)/(34)/m*>0 at nominal |")
    w("|---|---|---|---|---|---|---|")
    for which, c in T.get("check", {}).items():
        timed = c.get("timed") or {}
        feas = str(c["feasible"]) if c["feasible"] or not c.get("reason") else \
            f"False: {c['reason']}"
        w(f"| {which} | {um(c['objective_m'], 4)} | {um(c.get('lockstep_m'), 4)} | "
          f"{um(timed.get('rms_m'), 4)} | {feas} | "
          f"{num(c['worst_margin_ratio'], '{:.2f}')} | "
          f"{'-' if c['check_stability_ok'] is None else c['check_stability_ok']} |")
    w("")
    if "rerun" in T:
        w("Reproducibility: this run repeated the tuning from scratch: " + "; ".join(
            f"{w_}: {um(r['objective_m'], 4)} um in {r['runs']} runs / {num(r['seconds'], '{:.0f}')}"
            f" s, identical to the stored set: **{'yes' if r['identical_to_stored'] else 'no'}**"
            for w_, r in T["rerun"].items()) + ".")
        w("")


def _tuned_gains(w, ctrl: dict) -> None:
    """The tuned gains beside the paper's, and how the tuned law differs."""
    w("Tuned gains (the paper's in brackets):")
    w("")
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


def _robustness(w, res: dict, png_path: str, md_path: str) -> None:
    """Section 2: the sweep's plants, its results and the m* < 0 split."""
    R = res["sections"]["robustness"]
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
        w(f"| {name} | {pct(c['share_stable'])} | {pct(c['share_stable_reachable'])} | "
          f"{um(mm['median'])} / {um(mm['p95'])} / {um(mm['max'])} | "
          f"{um(ms['median'], 4)} / {um(ms['p95'], 4)} / {um(ms['max'], 4)} | "
          f"{pct(c['share_saturating'])} |")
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
        w(f"| {name} | {c['m_eq']:g} | {pct(c['share_m_star_negative'])} | "
          f"{pct(c['share_stable_m_star_positive'])} | "
          f"{pct(c['share_stable_m_star_negative'])} | "
          f"{pct(c['share_proof_conditions_hold'])} |")
    w("")
    w(f"![robustness]({rel(png_path, md_path)})")
    w("")
    w("ECDFs: a curve further left and higher is better; the dashed lines are the paper's "
      "figures.")
    w("")


def _simulator(w, sim: dict) -> None:
    """Section 5: the in-process simulator's throughput and accuracy."""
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


def _not_met(w, res: dict) -> None:
    """The goals not met, one line each."""
    w("## Where the goals are not met, and what that means")
    w("")
    for g in res["goals"]:
        if not g["met"]:
            w(f"* **{g['goal']}**: {g['detail']}.")
    w("")


if __name__ == "__main__":
    sys.exit(main())

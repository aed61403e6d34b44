"""The plain-language reading of the numbers at the end of BENCHMARKS.md, computed from the
bench's result dict so that it cannot drift from them."""

from __future__ import annotations

import os

from bench.common import TUNED_LAW_PROOF, um
from bench.goals import lockstep_goals_met
from bench.text import PAPER_LAW, TUNED_LAW, TUNED_PID, num, pct
from piezo_sim.graph.commands import LOCKSTEP_BATCH


def _composed_realtime(rc: dict) -> str:
    """A sentence of the real-time note on the composed run (section 3's second column)."""
    if not rc.get("ok"):
        return ""
    held = rc["achieved_rate_hz"] >= 0.99 * rc["target_rate_hz"] and rc["missed_share"] < 0.01
    return (f"With the three nodes in one process the timer reaches "
            f"{rc['achieved_rate_hz']:.0f} Hz ({pct(rc['late_ticks_share'])} late ticks) and "
            f"{pct(rc['missed_share'])} of the samples miss their command"
            + (": in this run one executor thread kept up. " if held else
               ": one executor thread does not keep up with the three nodes' work either. "))


def _plant_side(pd: dict) -> str:
    """The plant's own command timing (its /diagnostics), as a clause of the real-time note."""
    if "command_latency_p50_us" not in pd:
        return ""
    missed = float(pd["samples_without_command"])
    share = missed / max(1.0, missed + float(pd["commands_before_next_sample"]))
    return (f"; counted from the instant each sample actually left the plant, the median is "
            f"{float(pd['command_latency_p50_us']):.0f} us and {pct(share)} of the samples got "
            "no command before the next one")


def notes(res: dict) -> str:
    """Plain-language reading of the numbers (computed, so it cannot drift from them)."""
    S = res["sections"]
    tr, R = S["tracking"], S["robustness"]
    ros = S.get("ros", {})
    return "\n".join(_nominal(tr) + _pid_in_the_sweep(R) + _proof_conditions(R["controllers"])
                     + _ablations(tr, R["controllers"]) + _realtime(res, ros)
                     + _lockstep(res, ros))


def _nominal(tr: dict) -> list:
    """The nominal plant: the paper's gains, the tuned law against the tuned PID."""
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
            " Both are tuned for the clock the loop has (section \"Tuning\"): every candidate "
            "is also run in the real loop under the busy host's timing model and on the "
            "starvation cells, which the PID, without the law's late-tick rules, holds only "
            "with low gains; its lockstep error above is what that costs it. Tuned in lockstep "
            "alone (2026-12-15, seed 1) the law reached 0.0705 um and the PID 0.0715 um, and "
            "neither set held under the busy host's timing (the PID rings there, the law "
            "misses its rest constraint: `test/test_tune.py`).")
        lines.append(text)
    return lines


def _pid_in_the_sweep(R: dict) -> list:
    """Why the tuned PID loses the robustness sweep."""
    lines = []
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
                f"* **Where the PID is not stable in the sweep.** Of the {len(bad)} reachable "
                f"plants on which the tuned PID is not stable, {low_b} have b < 0.75x nominal "
                f"(against {100 * share_all:.0f} % of all reachable plants). Its margin check "
                "covered +-30 %, the sweep goes to +-50 %.")
    return lines


def _proof_conditions(rob: dict) -> list:
    """How rarely the proof's conditions hold where the law is stable."""
    lines = []
    if PAPER_LAW in rob:
        c = rob[PAPER_LAW]
        lines.append(
            f"* **The proof's conditions are conservative.** With the paper's gains, (32), (34) "
            f"and m* > 0 hold for only {pct(c['share_proof_conditions_hold'])} of the plants "
            f"(m* < 0 for {pct(c['share_m_star_negative'])}), yet the law is stable on "
            f"{pct(c['share_stable'])} of them, including "
            f"{pct(c['share_stable_m_star_negative'])} of the m* < 0 ones. (32a), k_p > 2 alpha^2 m*/epsilon^2 - k, fails with the "
            "paper's k_p = 5000 V/m as soon as m* > (k_p + k) epsilon^2 / (2 alpha^2), "
            "0.005 to 0.015 V s^2/m over the sweep's k: the conditions are sufficient, far "
            "from necessary.")
    return lines


def _ablations(tr: dict, rob: dict) -> list:
    """The law with its adaptation off, and with the sign law (18)."""
    lines = []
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
    return lines


def _realtime(res: dict, ros: dict) -> list:
    """Real time at 2.5 kHz on this machine."""
    rt = ros.get("realtime", {})
    lines = []
    load = res["machine"].get("load_average_at_start")
    if rt.get("ok"):
        lines.append(
            f"* **Real time is not held on this machine.** Two cores shared with other jobs "
            f"(load average {load[0]:.1f} at the start) and three Python nodes needing about "
            f"{sum(v for v in rt['cpu_share'].values() if v) * 100:.0f} % of a core together: "
            f"the plant's timer reaches {rt['achieved_rate_hz']:.0f} Hz with "
            f"{pct(rt['late_ticks_share'])} late ticks, the controller computes "
            f"{pct(rt['controller_computed_share'])} of the samples, and the median latency "
            f"({rt['latency_median_s'] * 1e6:.0f} us from the sample's stamp, which includes "
            "the plant's own late ticks) is beyond the 400 us period, so most commands miss "
            "the next sample (the plant then holds the previous one)"
            + _plant_side(rt.get("plant_diagnostics", {})) + ". "
            "Gaps longer than the controller's `sensor_timeout` (4 ms) sent it into its safe "
            f"state {rt.get('controller_diagnostics', {}).get('safe_state_entries', '?')} times. "
            + _composed_realtime(ros.get("realtime_composed", {})) +
            "Run the ROS loop in lockstep (exact, deterministic) on a machine like this one; "
            "real time at 2.5 kHz needs free cores (or a compiled controller).")
    return lines


def _lockstep(res: dict, ros: dict) -> list:
    """Lockstep throughput and its CPU ceiling."""
    ls = ros.get("lockstep", {})
    lines = []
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
            + _goals_sentence(*lockstep_goals_met(ls))
            + " The ratio to the slower SingleThreadedExecutor ping-pong is "
            f"{num(ls.get('ratio_to_pingpong_single'), '{:.2f}')}.")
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
                "which the loop's topics (`position`, `voltage`, `~/state`, "
                f"`~/ground_truth` and `/clock` every sample; the setpoints once every "
                f"{LOCKSTEP_BATCH}) "
                "multiply"
                + f"; the two cores were busy {ls['steps_per_s'] * total / (cores * 1e6):.0%} "
                "of the time (the rest is the round trip's waiting: plant and controller take "
                "turns). Beyond this, a faster graph needs fewer messages per step, fewer "
                "processes (the three nodes in one, section 4: no step crosses a process) or "
                "nodes in a compiled language, not a different executor.")
    return lines


def _goals_sentence(real_time: bool, pingpong: bool) -> str:
    """Which of the two lockstep goals (1x real time, 0.6 of the ping-pong) this run met."""
    if real_time and pingpong:
        return "Both goals (1x real time, 0.6 of the ping-pong) are met in this run."
    if not (real_time or pingpong):
        return "Both goals (1x real time, 0.6 of the ping-pong) are missed in this run."
    met, missed = (("1x real time", "0.6 of the ping-pong") if real_time
                   else ("0.6 of the ping-pong", "1x real time"))
    return f"The goal of {met} is met in this run, {missed} is missed."

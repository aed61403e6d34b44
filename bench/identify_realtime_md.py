"""The Markdown of ``python -m bench.identify_realtime`` (``bench/results/identify_realtime.md``,
BENCHMARKS.md section 14), from its result dict."""

from __future__ import annotations

import math

PARAMS = ("m", "b", "k", "a")
GOALS = {"m": 0.03, "b": 0.03, "k": 0.01, "a": 0.05}     # |error| at most
COVERAGE_GOAL = 0.9
TRACKING_GOALS = {"motion_max_um": 1.0, "rest_max_um": 0.06}


def _pct(e: float) -> str:
    return f"{e:+.2%}"


def _params_table(rows: list, lines: list, with_host: bool) -> None:
    """Per stage: each parameter's error, its interval (covered or not) and the figures."""
    head = "| stage | " + " | ".join(f"{n} error (95 % interval)" for n in PARAMS)
    lines.append(head + (" | steal / load |" if with_host else " |") + " grid not read | "
                 "command inside its interval p50 / p99 (us) | intervals with two |")
    lines.append("|" + "---|" * (len(PARAMS) + (5 if with_host else 4)))
    for r in rows:
        if "params" not in r:
            lines.append(f"| {r['stage']} | failed: exit {r.get('exit_code')} |"
                         + " |" * (len(PARAMS) + (3 if with_host else 2)))
            continue
        cells = []
        for n in PARAMS:
            e = r["params"][n]
            mark = "" if e["covered"] else " **miss**"
            over = "" if abs(e["error"]) <= GOALS[n] else " **over**"
            cells.append(f"{_pct(e['error'])}{over} ({_pct(e['low'])} .. {_pct(e['high'])}"
                         f"{mark})")
        extra = (f" {r['host']['steal']:.1%} / {r['host']['load_before']}..."
                 f"{r['host']['load_after']} |" if with_host else "")
        lines.append(f"| {r['stage']} | " + " | ".join(cells) + " |" + extra
                     + f" {r['not_read']} of {r['grid']} | {r['switch_us']['p50']:.0f} / "
                     f"{r['switch_us']['p99']:.0f} | {r.get('shared_intervals', '')} |")
    good = [r for r in rows if "params" in r]
    if good:
        within = {n: sum(abs(r["params"][n]["error"]) <= GOALS[n] for r in good)
                  for n in PARAMS}
        cov = sum(r["params"][n]["covered"] for r in good for n in PARAMS)
        worst = {n: max(abs(r["params"][n]["error"]) for r in good) for n in PARAMS}
        z = [r["params"][n]["error"] / ((r["params"][n]["high"] - r["params"][n]["low"])
                                          / (2 * 1.959964)) for r in good for n in PARAMS]
        lines += ["", "Within the goals (" + ", ".join(f"{n} {GOALS[n]:.0%}" for n in PARAMS)
                  + "): " + ", ".join(f"{n} {within[n]} of {len(good)} (worst "
                                      f"{worst[n]:.2%})" for n in PARAMS)
                  + f"; the 95 % intervals hold the truth on {cov} of {len(good) * len(PARAMS)}"
                  f" ({cov / (len(good) * len(PARAMS)):.0%}; goal {COVERAGE_GOAL:.0%}); each "
                  "error over its interval's standard error (the half-width over 1.96), RMS "
                  f"over them: {math.sqrt(sum(e * e for e in z) / len(z)):.2f} (1 for honest "
                  "intervals)."]


def markdown(res: dict) -> str:
    lines = ["## Identification through the sim stage driver on a starved and on the real "
             "clock (`python -m bench.identify_realtime`)", ""]
    st = res.get("settings", {})
    lines += [f"Stages: `bench.robustness.random_plants({st.get('stages')}, seed="
              f"{st.get('seed')})`, the load step held off while identifying; the default "
              "excitation (17170 samples, 6.9 s). Errors are the identified value over the "
              "stage's; the intervals are relative to the identified value; a parameter "
              "beyond its goal is **over**, an interval that misses the truth **miss**.", ""]
    if res.get("cause"):
        lines += ["### What the lateness of the real clock did to the fit (in process, ideal "
                  "clock, deterministic)", "",
                  "The paper stage; the ticks made late one kind at a time (`Starvation`, seed "
                  "7); fitted as the node fits now (each command from the instant it took "
                  "effect) and as it fitted before (each command held from the grid instant "
                  "nearest its effect, the median of what is left a dead time; the readings the "
                  "sensor clipped left out in both); point estimates.", "",
                  "| ticks late | grid not read | dead time before (us) | now: m / b / k / a "
                  "| before: m / b / k / a |", "|---|---|---|---|---|"]
        for r in res["cause"]:
            now = " / ".join(_pct(r["now"][n]["error"]) for n in PARAMS)
            old = (" / ".join(_pct(r["before"][n]["error"]) for n in PARAMS)
                   if "before" in r else "")
            dead = f"{r['dead_time_us']:.0f}" if "before" in r else ""
            lines.append(f"| {r['kind']} | {r['not_read']} of {r['grid']} | {dead} | {now} | "
                         f"{old} |")
        lines.append("")
    if res.get("exact"):
        e = res["exact"]
        h = e["host"]
        lines += ["### The model against the stage on the real clock (in process)", "",
                  f"The default excitation on the paper stage without noise, disturbances or "
                  f"converter steps, through the loop on the real clock (SCHED_FIFO "
                  f"{st.get('thread_priority')}; steal {h['steal']:.2%}, load "
                  f"{h['load_before']}...{h['load_after']}): {e['late_ticks']} ticks more than "
                  f"a period late, {e['not_read']} of {e['grid']} grid samples not read, the "
                  f"commands a median {e['switch_us']['p50']:.0f} us into their intervals (p99 "
                  f"{e['switch_us']['p99']:.0f} us), {e['shared_intervals']} intervals with "
                  f"two. The model with the stage's own parameters at the recorded instants "
                  f"misses the readings by at most {e['miss_m']:.2g} m "
                  f"({e['samples_missed_by_1e-12']} samples by more than 1e-12 m; the first "
                  f"sample read at {e['first_sample_x_um']:.3f} um, the sim's stage starting "
                  f"at 0, off its rest), {e['miss_after_10ms_m']:.2g} m after the first 10 ms; "
                  f"held from the grid plus the median delay (before): "
                  f"{e['miss_before_m']:.2g} m.", ""]
    if res.get("lockstep"):
        lines += ["### On time (in process: the lockstep run, bit for bit)", "",
                  "Each stage through `RealtimeLoop` with the sim driver under `IdealClock`, "
                  "every tick on its deadline; the node's fit with its 95 % intervals.", ""]
        _params_table(res["lockstep"], lines, with_host=False)
        lines.append("")
    if res.get("ideal"):
        lines += ["### On a starved ideal clock (in process, deterministic)", "",
                  f"Each stage through `RealtimeLoop` with the sim driver under `IdealClock`, "
                  f"starved by `STARVED` ({res.get('starved')}), seed 1000 + stage; the node's "
                  "fit (`fit_response`) with its 95 % intervals.", ""]
        _params_table(res["ideal"], lines, with_host=False)
        lines.append("")
    if res.get("realtime"):
        lines += ["### In real time (`identify` with `stage_driver:=sim`)", "",
                  f"The loop thread at SCHED_FIFO {st.get('thread_priority')}; steal is the "
                  "share of the host's CPU time stolen over the run (`/proc/stat`), the load "
                  "the 1-minute average before and after.", ""]
        _params_table(res["realtime"], lines, with_host=True)
        lines.append("")
    if res.get("tracking"):
        lines += ["### The written gains on the true stage in real time", "",
                  f"`python -m piezo_sim.graph --config STAGE.yaml --realtime --duration "
                  f"{st.get('duration')} --json`, STAGE.yaml being config/paper.yaml with the "
                  "stage (load step included) and, for the identified gains, the written "
                  "controller parameters; the loop thread at SCHED_FIFO "
                  f"{st.get('thread_priority')}. Goals: motion max <= "
                  f"{TRACKING_GOALS['motion_max_um']} um, rest max <= "
                  f"{TRACKING_GOALS['rest_max_um']} um.", "",
                  "| stage | gains | motion max / RMS (um) | rest max (um) | grid sampled | "
                  "ticks > 1 period late | steal / load | lockstep: motion / rest max (um) | "
                  "in process, quiet host's timing model: motion / rest max (um) |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in res["tracking"]:
            h = r["host"]
            ls, tm = r.get("lockstep"), r.get("timed")
            ls = f" {ls['motion_max_um']:.3f} / {ls['rest_max_um']:.3f} |" if ls else " |"
            ls += f" {tm['motion_max_um']:.3f} / {tm['rest_max_um']:.3f} |" if tm else " |"
            if "error" in r:
                lines.append(f"| {r['stage']} | {r['gains']} | failed (exit "
                             f"{r['exit_code']}) | | | | {h['steal']:.1%} / "
                             f"{h['load_before']}...{h['load_after']} |" + ls)
                continue
            lines.append(f"| {r['stage']} | {r['gains']} | {r['motion_max_um']:.3f} / "
                         f"{r['motion_rms_um']:.3f} | {r['rest_max_um']:.3f} | "
                         f"{(r['grid_sampled'] or math.nan):.2%} | "
                         f"{(r['late_over_period'] or math.nan):.2%} | {h['steal']:.1%} / "
                         f"{h['load_before']}...{h['load_after']} |" + ls)
        lines.append("")
    if res.get("tick_cost"):
        tc = res["tick_cost"]
        lines += [f"Loop per tick under the ideal clock (sim driver, best of 5): law "
                  f"{tc['law']:.1f} us, excitation {tc['playback']:.1f} us.", ""]
    m = res.get("machine", {})
    lines += [f"Machine: {m.get('cpu', '')}, {m.get('cores', '')} cores; parts run "
              + ", ".join(f"{k} {v}" for k, v in res.get("dates", {}).items()) + "."]
    return "\n".join(lines) + "\n"

"""Identification verified on the simulator: N random stages of the robustness sweep's
distribution, each identified from its own excitation (in process: bit for bit the identify
node's lockstep run through the ROS graph, as test_identify_node checks), then gains tuned on the
identified model against gains tuned on the true model, both run on the true stage.

    python -m bench.identify [--n 20] [--seed 6] [--n-random 30] [--n-starts N] [--jobs 2] [--only 4,18]
                             [--json PATH] [--md PATH] [--render JSON]

The load step of the sweep's stages is held off during the identification (a load that changes
mid-run is not part of eq. (2)) and applied in the closed-loop runs. Both tunings use the same
search (``piezo_control.identification.tuning``) with the same small budget; "true model" means
eq. (2) with the stage's own m, b, k, a, beta, gamma and v_dc + f_e and exact intervals.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from dataclasses import replace

import numpy as np

from bench.common import Candidate, evaluate, machine
from bench.robustness import random_plants, required_voltage
from piezo_control.identification.excitation import Design, Limits, design
from piezo_control.identification.fit import IdentificationError, fit
from piezo_control.identification.model import Model, loop_area
from piezo_control.identification.tuning import BUDGET, Tuner, uncertainty
from piezo_sim.core.loop import open_loop


def one(i, p, args, v):
    tau = 1.0 / (2.0 * math.pi * p.amp_bandwidth_hz)
    t, vq, y = open_loop(replace(p, f_e_step=0.0), v)
    t0 = time.perf_counter()
    need = required_voltage(p)
    row = {"plant": i, "m": p.m, "b": p.b, "k": p.k, "bw_a": p.bw_a, "bw_beta": p.bw_beta,
           "required_v": need, "beyond_amplifier": need > p.amp_v_max}
    try:
        r = fit(t, vq, y, tau=tau, valid=(y > p.sensor_min) & (y < p.sensor_max))
    except IdentificationError as exc:
        row["error"] = str(exc)
        return row
    row["fit_s"] = time.perf_counter() - t0
    mdl = r.model
    true = Model(p.m, p.b, p.k, p.bw_a, p.bw_beta, p.bw_gamma, p.v_dc + p.f_e)
    row.update({"k_err": mdl.k / p.k - 1, "b_err": mdl.b / p.b - 1, "m_err": mdl.m / p.m - 1,
                "m_low": r.low["m"], "m_high": r.high["m"], "m_determined": r.determined["m"],
                "m_open_low": r.open_low.get("m", False),
                "m_open_high": r.open_high.get("m", False),
                "k_ci_rel": r.high["k"] / mdl.k - 1, "b_ci_rel": r.high["b"] / mdl.b - 1,
                "m_ci_rel": r.high["m"] / mdl.m - 1,
                "covered": {n: bool(r.low[n] <= getattr(true, n) <= r.high[n])
                            for n in ("m", "b", "k")},
                "area_err_0_100": loop_area(mdl, 0, 100) / loop_area(true, 0, 100) - 1,
                "area_err_excitation": (loop_area(mdl, args.v_lo, args.v_hi)
                                        / loop_area(true, args.v_lo, args.v_hi) - 1),
                "rms_residual_m": r.rms_residual_m,
                "undetermined": [n for n, d in r.determined.items() if not d]})
    box, rel = uncertainty(r)
    budget = {**BUDGET, "n_random": args.n_random, "n_starts": args.n_starts}
    out = {}
    for name, model, bx, rl in (("identified", mdl, box, rel),
                                ("true", true, {n: (getattr(true, n),) * 2 for n in box},
                                 {n: 0.0 for n in box})):
        c0 = time.process_time()
        try:
            res = Tuner(model, bx, rl, fs=p.fs, tau=tau, **budget).search()
        except ValueError as exc:
            res = {"ok": False, "reason": str(exc)}
        cpu = time.process_time() - c0
        if not res.get("ok"):
            out[name] = {"ok": False, "reason": res.get("reason"), "cpu_s": cpu}
            continue
        m = evaluate(p, Candidate(name, "law", res["gains"]))
        out[name] = {"ok": True, "stable": m["stable"], "runs": res["runs"], "cpu_s": cpu,
                     "objective_m": res["objective_m"],
                     "error_motion_m": m["max_abs_error_motion_m"],
                     "error_steady_m": m["max_abs_error_steady_m"], "x": res["x"]}
    row["tuned"] = out
    if out["identified"].get("ok") and out["true"].get("ok"):
        row["ratio"] = out["identified"]["error_motion_m"] / out["true"]["error_motion_m"]
    return row


def _one(job):
    return one(*job)


def markdown(res) -> str:
    rows = [r for r in res["rows"] if "k_err" in r]
    ke = [abs(r["k_err"]) for r in rows]
    be = [abs(r["b_err"]) for r in rows]
    ae = [abs(r["area_err_0_100"]) for r in rows]
    ratios = [r["ratio"] for r in rows if "ratio" in r]
    lines = ["## Identification (`python -m bench.identify`)", "",
             f"{res['n']} random stages of the robustness sweep's distribution (seed "
             f"{res['seed']}), each identified in process from its own {res['samples']}-sample "
             f"excitation ({res['v_lo']:g}..{res['v_hi']:g} V), load step held off during the "
             "identification. The in-process run is the identify node's through the ROS graph "
             "in lockstep, bit for bit (`test/test_identify_node.py`).", "",
             "| quantity | median | max | bound |", "|---|---|---|---|",
             f"| k error | {np.median(ke):.3%} | {max(ke):.3%} | 2 % |",
             f"| b error | {np.median(be):.3%} | {max(be):.3%} | 5 % |",
             f"| loop area error (0..100 V loop) | {np.median(ae):.3%} | {max(ae):.3%} | 10 % |",
             f"| m error | {np.median([abs(r['m_err']) for r in rows]):.1%} | "
             f"{max(abs(r['m_err']) for r in rows):.1%} | (not required) |"]
    if ratios:
        lines.append(f"| error ratio, gains tuned on identified / on true model | "
                     f"{np.median(ratios):.3f} | {max(ratios):.3f} | 1.2 |")
    nd = sum(1 for r in rows if not r["m_determined"])

    def failed(kind):
        return [r for r in rows if not r.get("tuned", {}).get(kind, {}).get("ok")]

    def unstable(kind):
        return sum(1 for r in rows if r.get("tuned", {}).get(kind, {}).get("ok")
                   and not r["tuned"][kind]["stable"])
    beyond = [r["plant"] for r in rows if r.get("beyond_amplifier")]
    tuned = [t for r in rows for t in r.get("tuned", {}).values() if t.get("ok")]
    cpu = [t["cpu_s"] for r in rows for t in r.get("tuned", {}).values() if "cpu_s" in t]
    ol = [r["plant"] for r in rows if r.get("m_open_low")]
    oh = [r["plant"] for r in rows if r.get("m_open_high")]
    cov = {n: [r["plant"] for r in rows if not r.get("covered", {}).get(n, True)]
           for n in ("m", "b", "k")}
    rel = {n: [r[f"{n}_ci_rel"] for r in rows if f"{n}_ci_rel" in r] for n in ("m", "b", "k")}
    if all(rel.values()):
        lines += ["", "95 % intervals: upper half-width (relative) median / max: "
                  + ", ".join(f"{n} {np.median(rel[n]):.2%} / {max(rel[n]):.2%}" for n in rel)
                  + "; the true value outside its interval: "
                  + ", ".join(f"{n} on {len(cov[n])} {cov[n]}" for n in cov) + "."]
    lines += ["", f"Fits that failed: {res['n'] - len(rows)}. m judged not determined "
              f"(95 % profile interval open, or wider than +-50 %) on {nd} of {len(rows)} "
              f"stages; open below (the data do not exclude the mass floor) on {len(ol)} "
              f"{ol}, open above on {len(oh)}. Tunings that "
              f"found a feasible set: identified {len(rows) - len(failed('identified'))} of "
              f"{len(rows)}, true {len(rows) - len(failed('true'))} of {len(rows)}"
              + (f" (stages {beyond} need more than the amplifier's 120 V to hold the top of "
                 "the trajectory: no gains can track them)" if beyond else "")
              + "; unstable on the true stage with gains from the identified model: "
              f"{unstable('identified')}, from the true model: {unstable('true')}."]
    if ratios:
        srt = sorted(ratios)
        lines += ["", f"Error ratio on the true stage, per stage (sorted): "
                  + ", ".join(f"{q:.2f}" for q in srt) + f"; {sum(q <= 1.2 for q in srt)} of "
                  f"{len(srt)} within 1.2; on stages where m is determined: "
                  + ", ".join(f"{r['ratio']:.2f}" for r in rows if "ratio" in r
                              and r["m_determined"]) + "."]
        worst = max((r for r in rows if "ratio" in r), key=lambda r: r["ratio"])
        ti, tt = worst["tuned"]["identified"], worst["tuned"]["true"]
        lines += ["", f"Worst: stage {worst['plant']}, {worst['ratio']:.2f}x (true m {worst['m']:.4g}"
                  f", identified {worst['m'] * (1 + worst['m_err']):.4g}, 95 % interval "
                  f"{worst['m_low']:.4g} .. {worst['m_high']:.4g}"
                  + (" open below" if worst.get("m_open_low") else "") + "; objective on its "
                  f"own model {ti['objective_m'] * 1e9:.0f} nm identified, "
                  f"{tt['objective_m'] * 1e9:.0f} nm true; alpha {ti['x']['alpha']:.3g} "
                  f"against {tt['x']['alpha']:.3g})."]
    lines += ["", f"Tuning budget, the same for both: {res['n_random']} random candidates "
              f"around the bench's (32)/(34) set, {res['n_starts']} start(s), factors "
              f"{BUDGET['factors']}, {BUDGET['max_sweeps']} sweeps (the bench's tune: 1500 "
              "over the whole box, 3 starts, 4 .. 1.09, 3 sweeps); "
              f"{np.mean([t['runs'] for t in tuned]):.0f} closed-loop runs and "
              f"{np.mean(cpu):.1f} s CPU per tuning on average; the whole run "
              f"{res['seconds'] / 60:.1f} min."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=6)
    ap.add_argument("--n-random", type=int, default=30)
    ap.add_argument("--n-starts", type=int, default=BUDGET["n_starts"])
    ap.add_argument("--jobs", type=int, default=1, help="stages run in parallel processes")
    ap.add_argument("--only", default="", help="comma-separated stage indices (a subset)")
    ap.add_argument("--v-lo", type=float, default=20.0)
    ap.add_argument("--v-hi", type=float, default=34.0)
    ap.add_argument("--json", default="bench/results/identify.json")
    ap.add_argument("--md", default="bench/results/identify.md")
    ap.add_argument("--render", default="", help="only re-write --md from this JSON")
    args = ap.parse_args(argv)
    if args.render:
        with open(args.render, encoding="utf-8") as fh:
            md = markdown(json.load(fh))
        with open(args.md, "w", encoding="utf-8") as fh:
            fh.write(md)
        print(md)
        return 0
    v = design(Design(v_lo=args.v_lo, v_hi=args.v_hi), 2500.0, Limits())
    t0 = time.perf_counter()
    only = {int(i) for i in args.only.split(",") if i.strip()}
    todo = [(i, p) for i, p in enumerate(random_plants(args.n, args.seed))
            if not only or i in only]
    rows = []
    with ProcessPoolExecutor(args.jobs) if args.jobs > 1 else nullcontext() as pool:
        done = (pool.map(_one, [(i, p, args, v) for i, p in todo]) if pool
                else (one(i, p, args, v) for i, p in todo))
        for row in done:     # in stage order; every stage is seeded, so jobs change nothing
            rows.append(row)
            print(json.dumps({k: row.get(k) for k in ("plant", "k_err", "b_err", "m_err",
                                                       "area_err_0_100", "ratio", "error")}),
                  flush=True)
            _save(args, v, rows, t0)
    md = _save(args, v, rows, t0)
    print(md)
    return 0


def _save(args, v, rows, t0) -> str:
    """Write the JSON and the table of the stages done so far (a cut run keeps its results)."""
    res = {"machine": machine(), "n": len(rows), "seed": args.seed, "n_random": args.n_random,
           "n_starts": args.n_starts, "only": args.only,
           "v_lo": args.v_lo, "v_hi": args.v_hi, "samples": len(v),
           "seconds": time.perf_counter() - t0, "rows": rows}
    with open(args.json, "w", encoding="utf-8") as fh:
        json.dump(res, fh, indent=1, default=str)
    md = markdown(res)
    with open(args.md, "w", encoding="utf-8") as fh:
        fh.write(md)
    return md


if __name__ == "__main__":
    sys.exit(main())

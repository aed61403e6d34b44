"""python -m bench [--quick | --smoke] [--out DIR] [--write-md] [--md PATH] [--no-ros] [--no-retune]
[--tuned-parts]

Runs every benchmark and writes ``DIR/benchmarks.json`` (always), ``DIR/robustness.png`` and, in
full mode (or with ``--write-md``), ``BENCHMARKS.md``. ``--quick`` runs small sizes and a tiny
tuning budget; ``--smoke`` the smallest run through every part (the harness test's); full mode
also re-runs the seeded tuning and states whether it reproduces the stored sets. The stored
tuned sets are what the tables use in every mode. ``--tuned-parts`` (after ``python -m
bench.tune --write``): full mode for the parts the tuned sets change (tracking, tuning,
robustness), the simulator's and the ROS sections kept from ``OUT/benchmarks.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

from bench import common, report, robustness, ros_loop, simulator, tracking, tune
from piezo_sim.graph import forked


def _tune_check(stored: dict, log) -> dict:
    """Re-evaluate the stored tuned sets: objective and the margin constraint."""
    out = {}
    for which, gains in stored.items():
        if gains is None:
            continue
        t = tune.Tuner(which)
        x = _point_of(which, gains)
        nom = t.nominal(x)
        feas = t.feasible(x)
        out[which] = {"objective_m": nom.get("J_raw"), "lockstep_m": nom.get("J_lockstep"),
                      "timed": nom.get("timed"), "feasible": feas[0],
                      "worst_margin_ratio": feas[1], "reason": feas[2] or nom.get("why"),
                      "check_stability_ok": None}
        if which in tune.LAWS:
            from piezo_control.core.stability import check_stability
            rep = check_stability(gains, 0.105, 3000.0, 2e6)
            out[which]["check_stability_ok"] = rep.ok
            out[which]["check_stability"] = str(rep)
        log(f"[tune-check] {which}: {out[which]['objective_m'] * 1e6:.4f} um, feasible "
            f"{feas[0]}, worst margin x{feas[1]:.2f}")
    return out


def _point_of(which: str, g) -> dict:
    if which in tune.LAWS:
        return {"k_p": g.k_p, "k_v": g.k_v, "k_s": g.k_s, "K_inv0": g.K_inv[0],
                "K_inv1": g.K_inv[1], "K_inv2": g.K_inv[2], "K_inv3": g.K_inv[3],
                "alpha": g.alpha, "boundary_layer": g.boundary_layer, "m_eq": g.m_eq, "d": g.d,
                "velocity_estimator": g.velocity_estimator,
                "velocity_cutoff_hz": g.velocity_cutoff_hz}
    x = {"p": g.p, "i": g.i, "d": g.d, "velocity_estimator": g.velocity_estimator,
         "velocity_cutoff_hz": g.velocity_cutoff_hz}
    if which == "pid_ff":
        x.update({"ff_velocity": g.ff_velocity, "ff_acceleration": g.ff_acceleration})
    return x


# each mode's sizes of the in-process parts: plants of the sweep, steps of the throughput run,
# samples checked against solve_ivp
SIZES = {"full": {"n_plants": 300, "throughput": 25000, "accuracy": 1506},
         "quick": {"n_plants": 16, "throughput": 5000, "accuracy": 200},
         "smoke": {"n_plants": 4, "throughput": 1000, "accuracy": 30}}


def _arguments(argv):
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="small N, short runs (~2 minutes)")
    size.add_argument("--smoke", action="store_true",
                      help="the smallest run through every part (checks the harness only)")
    ap.add_argument("--out", default=os.path.join(common.REPO, "bench", "results"),
                    help="output directory (JSON, PNG, logs)")
    ap.add_argument("--write-md", action="store_true", help="write BENCHMARKS.md in quick mode")
    ap.add_argument("--md", default=os.path.join(common.REPO, "BENCHMARKS.md"),
                    help="where BENCHMARKS.md goes")
    ap.add_argument("--no-ros", action="store_true", help="skip the ROS measurements")
    ap.add_argument("--no-retune", action="store_true", help="full mode: skip the re-tuning")
    ap.add_argument("--tuned-parts", action="store_true",
                    help="full mode, only the parts the tuned sets change (tracking, tuning, "
                    "robustness); the simulator's and the ROS measurements kept from "
                    "OUT/benchmarks.json (after a re-tuning: python -m bench.tune --write)")
    ap.add_argument("--ros-domain-base", type=int, default=ros_loop.DOMAIN_BASE,
                    help=f"first of the 4 ROS_DOMAIN_IDs used (default {ros_loop.DOMAIN_BASE})")
    ap.add_argument("--md-from", default=None, metavar="JSON",
                    help="only re-render BENCHMARKS.md from a benchmarks.json of an earlier run")
    ap.add_argument("--n-plants", type=int, default=None,
                    help="robustness sweep size (default 300, quick 16, smoke 4)")
    return ap.parse_args(argv)


def _render_only(args) -> int:
    """``--md-from``: BENCHMARKS.md from a stored benchmarks.json (``bench.report``)."""
    with open(args.md, "w", encoding="utf-8") as fh:
        fh.write(report.from_stored(args.md_from, args.md))
    print(f"wrote {args.md} from {args.md_from}")
    return 0


def _stored_sets(log) -> dict:
    """The stored tuned gains (None where a file is missing)."""
    stored = {}
    for which, loader, path in (("law", common.load_tuned_law, common.TUNED_LAW_YAML),
                                ("law_proof", common.load_tuned_law,
                                 common.TUNED_LAW_PROOF_YAML),
                                ("pid", common.load_tuned_pid, common.TUNED_PID_YAML),
                                ("pid_ff", common.load_tuned_pid, common.TUNED_PID_FF_YAML)):
        stored[which] = loader(path) if os.path.exists(path) else None
        if stored[which] is None:
            log(f"missing {path}: run `python -m bench.tune --write` first")
    return stored


def _tuning(stored: dict, mode: str, retune: bool, log) -> dict:
    """The stored sets checked; quick: a tiny search of the law and the PID; smoke: of the PID
    only (the same search; the law's objective and constraints are in the check); full: the
    reproducibility re-run."""
    out = {"check": _tune_check(stored, log), "procedure": tune.__doc__,
           "spaces": tune.SPACES, "start": tune.START, "timing": tune.Tuner("law").timing_text()}
    if mode != "full":
        n_random = 12 if mode == "quick" else 2
        out["quick_search"] = {w: tune.tune(w, quick=True, n_random=n_random)
                               for w in (("law", "pid") if mode == "quick" else ("pid",))}
    elif retune:
        rerun = {}
        for w in ("law", "law_proof", "pid", "pid_ff"):
            r = tune.tune(w, log=log)
            same = (stored[w] is not None and r.get("ok")
                    and _point_of(w, tune.to_gains(w, r["x"])) == _point_of(w, stored[w]))
            rerun[w] = {"objective_m": r.get("objective_m"), "runs": r.get("runs"),
                        "seconds": r.get("seconds"), "x": r.get("x"),
                        "identical_to_stored": bool(same)}
            log(f"[retune] {w}: identical to stored: {same}")
        out["rerun"] = rerun
    return out


def _ros(args, mode: str, log) -> dict:
    if args.no_ros:
        return {"skipped": True, "reason": "--no-ros"}
    with tempfile.TemporaryDirectory(prefix="bench_ros_") as tmp:
        try:
            return ros_loop.bench(tmp, mode, log=log, domain_base=args.ros_domain_base)
        except Exception as exc:  # noqa: BLE001 - report, do not lose the other sections
            return {"skipped": True, "reason": f"ROS bench failed: {exc!r}"}
        finally:
            forked.shutdown(10.0)   # reaped: its children's CPU counts in the bench's


def main(argv=None) -> int:
    args = _arguments(argv)
    if args.md_from:
        return _render_only(args)
    mode = "smoke" if args.smoke else "quick" if args.quick else "full"
    size = SIZES[mode]
    os.makedirs(args.out, exist_ok=True)
    t_all = time.perf_counter()
    argv_s = argv if argv is not None else sys.argv[1:]
    command = "python -m bench" + ("" if not argv_s else " " + " ".join(argv_s))

    def log(s):
        print(f"[{time.perf_counter() - t_all:6.1f} s] {s}", flush=True)

    res = {"command": command, "mode": mode, "machine": common.machine(),
           "stable_rule": common.STABLE_RULE, "sections": {}}
    S = res["sections"]
    kept = None
    if args.tuned_parts:
        path = os.path.join(args.out, "benchmarks.json")
        try:
            with open(path, encoding="utf-8") as fh:
                kept = report._unclean(json.load(fh))
        except (OSError, ValueError) as exc:
            print(f"python -m bench: --tuned-parts needs {path}: {exc}", file=sys.stderr)
            return 2
        res["kept"] = {"from": kept.get("command"), "date": kept.get("machine", {}).get("date"),
                       "sections": ["simulator", "ros"]}
    stored = _stored_sets(log)
    cands = common.candidates(stored["law"], stored["pid"], stored["pid_ff"],
                              stored["law_proof"])
    res["controllers"] = {c.name: {"kind": c.kind, "gains": common.jsonable(
        vars(c.gains) if hasattr(c.gains, "__dict__") else {})} for c in cands}
    S["tracking"] = tracking.table(cands, log=log)
    S["tuning"] = _tuning(stored, mode, not args.no_retune, log)
    rob = robustness.sweep(cands, n=args.n_plants or size["n_plants"], log=log)
    png = os.path.join(args.out, "robustness.png")
    robustness.plot(rob, png)
    S["robustness"] = dict(rob, png=png)
    if kept is not None:
        log(f"[kept] simulator and ROS sections of {kept.get('command')} "
            f"({kept.get('machine', {}).get('date')})")
        S["simulator"], S["ros"] = kept["sections"]["simulator"], kept["sections"]["ros"]
    else:
        log("[simulator] throughput and accuracy")
        S["simulator"] = {"throughput": simulator.throughput(size["throughput"],
                                                             stored["pid"] or common.PidGains()),
                          "accuracy": simulator.accuracy(size["accuracy"])}
        S["ros"] = _ros(args, mode, log)
    res["goals"] = report.goals(res)
    res["seconds"] = time.perf_counter() - t_all
    path = os.path.join(args.out, "benchmarks.json")
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(common.jsonable(res), fh, indent=1)
    log(f"wrote {path}")
    if mode == "full" or args.write_md:
        with open(args.md, "w", encoding="utf-8") as fh:
            fh.write(report.markdown(res, png_path=png, md_path=args.md))
        log(f"wrote {args.md}")
    for g in res["goals"]:
        log(f"goal: {g['goal']}: {'MET' if g['met'] else 'NOT MET'} ({g['detail']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

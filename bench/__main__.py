"""python -m bench [--quick] [--out DIR] [--write-md] [--md PATH] [--no-ros] [--retune]

Runs every benchmark of issue 6 and writes ``DIR/benchmarks.json`` (always),
``DIR/robustness.png`` and, in full mode (or with ``--write-md``), ``BENCHMARKS.md``.

* ``--quick``: small N and short runs (about a minute); the tuning runs with a tiny budget into
  the JSON only (the stored ``config/tuned_*.yaml`` are used for the tables either way).
* full mode also re-runs the seeded tuning and states whether it reproduces the stored sets
  (skip with ``--no-retune``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

from bench import common, report, robustness, ros_loop, simulator, tracking, tune


def _clean(obj):
    """JSON-safe: inf/nan as strings, tuples as lists, numpy scalars as floats."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return obj


def _unclean(obj):
    """Inverse of _clean for the numbers: 'inf', '-inf', 'nan' strings back to floats."""
    if isinstance(obj, dict):
        return {k: _unclean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_unclean(v) for v in obj]
    if obj in ("inf", "-inf", "nan"):
        return float(obj)
    return obj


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
        out[which] = {"objective_m": nom.get("J_raw"), "feasible": feas[0],
                      "worst_margin_ratio": feas[1], "reason": feas[2],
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small N, short runs (~1 minute)")
    ap.add_argument("--out", default=os.path.join(common.REPO, "bench", "results"),
                    help="output directory (JSON, PNG, logs)")
    ap.add_argument("--write-md", action="store_true", help="write BENCHMARKS.md in quick mode")
    ap.add_argument("--md", default=os.path.join(common.REPO, "BENCHMARKS.md"),
                    help="where BENCHMARKS.md goes")
    ap.add_argument("--no-ros", action="store_true", help="skip the ROS measurements")
    ap.add_argument("--no-retune", action="store_true", help="full mode: skip the re-tuning")
    ap.add_argument("--ros-domain-base", type=int, default=ros_loop.DOMAIN_BASE,
                    help="first of the 4 ROS_DOMAIN_IDs used (default 121)")
    ap.add_argument("--md-from", default=None, metavar="JSON",
                    help="only re-render BENCHMARKS.md from a benchmarks.json of an earlier run")
    ap.add_argument("--n-plants", type=int, default=None,
                    help="robustness sweep size (default 300, quick 16)")
    args = ap.parse_args(argv)
    if args.md_from:
        with open(args.md_from, encoding="utf-8") as fh:
            res = _unclean(json.load(fh))
        png = res["sections"]["robustness"].get("png") or os.path.join(args.out, "robustness.png")
        with open(args.md, "w", encoding="utf-8") as fh:
            fh.write(report.markdown(res, png_path=png, md_path=args.md))
        print(f"wrote {args.md} from {args.md_from}")
        return 0
    quick = args.quick
    os.makedirs(args.out, exist_ok=True)
    t_all = time.perf_counter()
    argv_s = argv if argv is not None else sys.argv[1:]
    command = "python -m bench" + ("" if not argv_s else " " + " ".join(argv_s))

    def log(s):
        print(f"[{time.perf_counter() - t_all:6.1f} s] {s}", flush=True)

    res = {"command": command, "mode": "quick" if quick else "full",
           "machine": common.machine(), "stable_rule": common.STABLE_RULE, "sections": {}}
    S = res["sections"]

    # --- controllers -------------------------------------------------------------------------
    stored = {"law": None, "law_proof": None, "pid": None, "pid_ff": None}
    for which, loader, path in (("law", common.load_tuned_law, common.TUNED_LAW_YAML),
                                ("law_proof", common.load_tuned_law,
                                 common.TUNED_LAW_PROOF_YAML),
                                ("pid", common.load_tuned_pid, common.TUNED_PID_YAML),
                                ("pid_ff", common.load_tuned_pid, common.TUNED_PID_FF_YAML)):
        if os.path.exists(path):
            stored[which] = loader(path)
        else:
            log(f"missing {path}: run `python -m bench.tune --write` first")
    cands = common.candidates(stored["law"], stored["pid"], stored["pid_ff"],
                              stored["law_proof"])
    res["controllers"] = {c.name: {"kind": c.kind, "gains": _clean(vars(c.gains)
                                                                   if hasattr(c.gains, "__dict__")
                                                                   else {})}
                          for c in cands}

    # --- 1. tracking --------------------------------------------------------------------------
    S["tracking"] = tracking.table(cands, log=log)

    # --- tuning: stored sets checked; quick: tiny search; full: reproducibility re-run ---------
    S["tuning"] = {"check": _tune_check(stored, log), "procedure": tune.__doc__,
                   "spaces": tune.SPACES, "start": tune.START}
    if quick:
        S["tuning"]["quick_search"] = {w: tune.tune(w, quick=True) for w in ("law", "pid")}
    elif not args.no_retune:
        rerun = {}
        for w in ("law", "law_proof", "pid", "pid_ff"):
            r = tune.tune(w, log=log)
            same = (stored[w] is not None and r.get("ok")
                    and _point_of(w, tune.to_gains(w, r["x"])) == _point_of(w, stored[w]))
            rerun[w] = {"objective_m": r.get("objective_m"), "runs": r.get("runs"),
                        "seconds": r.get("seconds"), "x": r.get("x"),
                        "identical_to_stored": bool(same)}
            log(f"[retune] {w}: identical to stored: {same}")
        S["tuning"]["rerun"] = rerun

    # --- 2. robustness ------------------------------------------------------------------------
    n = args.n_plants or (16 if quick else 300)
    rob = robustness.sweep(cands, n=n, log=log)
    png = os.path.join(args.out, "robustness.png")
    robustness.plot(rob, png)
    S["robustness"] = rob
    S["robustness"]["png"] = png

    # --- 5. simulator -------------------------------------------------------------------------
    log("[simulator] throughput and accuracy")
    S["simulator"] = {
        "throughput": simulator.throughput(5000 if quick else 25000,
                                           stored["pid"] or common.PidGains()),
        "accuracy": simulator.accuracy(200 if quick else 1506),
    }

    # --- 3./4. ROS ----------------------------------------------------------------------------
    if args.no_ros:
        S["ros"] = {"skipped": True, "reason": "--no-ros"}
    else:
        with tempfile.TemporaryDirectory(prefix="bench_ros_") as tmp:
            try:
                S["ros"] = ros_loop.bench(tmp, quick, log=log,
                                          domain_base=args.ros_domain_base)
            except Exception as exc:  # noqa: BLE001 - report, do not lose the other sections
                S["ros"] = {"skipped": True, "reason": f"ROS bench failed: {exc!r}"}

    res["goals"] = report.goals(res)
    res["seconds"] = time.perf_counter() - t_all
    path = os.path.join(args.out, "benchmarks.json")
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(_clean(res), fh, indent=1)
    log(f"wrote {path}")
    if not quick or args.write_md:
        md = report.markdown(res, png_path=png, md_path=args.md)
        with open(args.md, "w", encoding="utf-8") as fh:
            fh.write(md)
        log(f"wrote {args.md}")
    for g in res["goals"]:
        log(f"goal: {g['goal']}: {'MET' if g['met'] else 'NOT MET'} ({g['detail']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Reproducible gain tuning in the in-process simulator: the PID baseline and the law, by one
seeded procedure for every controller (``python -m bench.tune [--which law|law_proof|pid|pid_ff|all]
[--seed 1] [--quick] [--write] [--n-random 1500] [--n-starts 3] [--timing busy|quiet|none|FILE]
[--timing-seeds 1,2,3]``). Every candidate is judged twice on the nominal stage: in lockstep
(``evaluate``, the in-process loop) and under a timing model (:mod:`piezo_control.realtime.
timing`: the real loop, :func:`piezo_control.realtime.starvation.run` with the ``sim`` driver,
every deadline as late as the host's measured lateness draws it, once per seed of
``--timing-seeds``; default :data:`piezo_control.realtime.timing.DEFAULT`, this machine's).
Objective: the max |x - x_d| during motion of the Fig. 3 trajectory, the worst of the lockstep
run and the timed runs. Constraints: the lockstep run and every timed run stable, unsaturated,
with steady error <= ``STEADY_MAX_M``; the same gains on the 8 corner plants of the
+-``MARGIN_SCALE`` (m, b, k) box stable, unsaturated and within ``MARGIN_RATIO`` of the nominal
lockstep error (lockstep); the delay margin (every command ``timing.margin_delay_s``, twice the
model's median lateness + work, after its sample: stable, unsaturated, within ``MARGIN_RATIO``
of the lockstep error); the pattern repeated ``DRIFT_CYCLES`` times without drifting; the
starvation cells' goals
(:func:`piezo_control.realtime.timing.starvation_cells`: bursts of late ticks in motion and at
rest, motion <= max(1 um, 1.2 x the oracle), rest <= 0.1 um); ``law_proof`` also meets the
paper's (32), (34) and m* > 0 at the nominal plant. ``--timing none`` leaves out the timed
runs, the delay margin and the starvation cells. Search: ``n_random`` log-uniform candidates in :data:`SPACES` (rounded to 3 significant
digits before evaluation, so the stored numbers are the evaluated ones) from
``numpy.random.default_rng(seed)`` plus :data:`START`, then a coordinate search with the step
factors :data:`FACTORS` from the ``n_starts`` best feasible ones. ``--write`` stores the results
as ROS parameter files (``config/tuned_*.yaml``, ``bench/tuned_pid_ff.yaml``) whose header says
what the gains do (:func:`figure_lines`); BENCHMARKS.md states the procedure and the results.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from bench.common import (FINAL_ERROR_MAX_M, REPO, TUNED_LAW_PROOF_YAML, TUNED_LAW_YAML,
                          TUNED_PID_FF_YAML, TUNED_PID_YAML, Candidate, evaluate, machine)
from bench.tune_space import (LAWS, MARGIN_SCALE, NOMINAL, SPACES, START, margin_plants,
                              overrides, round_sig, to_gains)
from piezo_control.core.law import Gains
from piezo_control.core.stability import check_stability
from piezo_control.core.trajectory import Trajectory
from piezo_control.identification.drift import DRIFT_CYCLES, STEADY_MAX_M, cycle_errors, repeated
from piezo_control.realtime import timing
from piezo_control.realtime.starvation import SEEDS as STARVATION_SEEDS

PAPER_YAML = os.path.join(REPO, "config", "paper.yaml")
MARGIN_RATIO = 2.0
FACTORS = (4.0, 2.0, 1.41, 1.19, 1.09)


class Tuner:
    """The search of the module docstring for one controller kind."""

    def __init__(self, which: str, seed: int = 1, n_random: int = 1500, n_starts: int = 3,
                 factors=FACTORS, max_sweeps: int = 3, log=None,
                 timing_model: timing.TimingModel | None = timing.DEFAULT,
                 seeds=timing.SEEDS, starvation: bool = True,
                 drift_cycles: int = DRIFT_CYCLES):
        self.which = which
        self.drift_cycles, self._long_traj = drift_cycles, None
        self.timing = timing_model
        self.seeds = tuple(seeds)
        self.starvation = starvation and timing_model is not None
        self._loop = None             # (paper controller values, trajectory, plant, factory)
        self.kind = "law" if which in LAWS else "pid"
        self.space = SPACES[which]
        self.names = list(self.space)
        self.seed = seed
        self.n_random = n_random
        self.n_starts = n_starts
        self.factors = tuple(factors)
        self.max_sweeps = max_sweeps
        self.log = log or (lambda msg: None)
        self.margin = margin_plants()
        self.runs = 0
        self._nominal_cache = {}
        self._feasible_cache = {}

    def timing_text(self) -> str:
        """The timing model and seeds, as the tuned file's header states them."""
        if self.timing is None:
            return "none (lockstep only)"
        f = self.timing.summary()
        return (f"{f['source'] or 'a timing model'}: lateness p50 / p99 / p99.9 / max "
                f"{f['late_p50_us']:.0f} / {f['late_p99_us']:.0f} / {f['late_p999_us']:.0f} / "
                f"{f['late_max_us']:.0f} us, {100 * f['late_over_period']:.2f} % of ticks > 1 "
                f"period late, work p50 / p99 {f['work_p50_us']:.0f} / {f['work_p99_us']:.0f} us;"
                f" seeds {', '.join(map(str, self.seeds))}; delay margin "
                f"{timing.margin_delay_s(self.timing) * 1e6:.0f} us")

    def _key(self, x):
        return tuple(x[n] for n in self.names)

    def clip_round(self, x: dict) -> dict:
        out = {}
        for n in self.names:
            if isinstance(self.space[n][0], str):
                out[n] = x[n]
                continue
            lo, hi = self.space[n]
            out[n] = round_sig(min(max(x[n], lo), hi))
        return out

    def nominal(self, x: dict, worse_than: float = math.inf) -> dict:
        """Objective and nominal constraints of a point (cached). Exact when ``J <
        worse_than``; otherwise ``J`` is only some value ``>= worse_than`` (the timed runs stop
        at the first whose error passes it; ``exact`` False)."""
        key = self._key(x)
        got = self._nominal_cache.get(key)
        if got is not None and (got.get("exact", True) or got["J"] >= worse_than):
            return got
        try:
            gains = to_gains(self.which, x)
        except ValueError as exc:
            res = {"J": math.inf, "ok": False, "why": f"invalid: {exc}"}
            self._nominal_cache[key] = res
            return res
        if self.which == "law_proof":   # constraint 3
            rep = check_stability(gains, NOMINAL.m, NOMINAL.b, NOMINAL.k)
            if not rep.ok:
                res = {"J": math.inf, "ok": False, "why": "check_stability fails at nominal"}
                self._nominal_cache[key] = res
                return res
        m = evaluate(NOMINAL, Candidate("x", self.kind, gains))
        self.runs += 1
        J = m["max_abs_error_motion_m"]
        why = ("unstable at nominal" if not m["stable"] else "saturates at nominal"
               if m["saturated_samples"] != 0 else "steady error > 0.1 um at nominal"
               if not m["max_abs_error_steady_m"] <= STEADY_MAX_M else None)
        res = {"J": J if why is None else math.inf, "J_raw": J, "J_lockstep": J,
               "ok": why is None, "why": why, "metrics": m}
        if why is None and self.timing is not None:
            res.update(self._timed(x, J, worse_than))
        self._nominal_cache[key] = res
        return res

    def loop_setup(self) -> tuple:
        """(config/paper.yaml's controller values, its trajectory, its plant values, the
        ``sim`` driver's factory): what the real loop's runs of a candidate share."""
        if self._loop is None:
            from piezo_control.core.schemas import CONTROLLER, TRAJECTORY
            from piezo_control.interfaces.params_files import load_schema_values
            from piezo_control.realtime import driver
            from piezo_sim.core.schema import PLANT
            self._loop = (load_schema_values(CONTROLLER, PAPER_YAML, ""),
                          TRAJECTORY.build(load_schema_values(TRAJECTORY, PAPER_YAML, "")),
                          load_schema_values(PLANT, PAPER_YAML, ""), driver.load("sim"))
        return self._loop

    def controller_values(self, x: dict) -> dict:
        """The controller node's parameters of a candidate: config/paper.yaml's, with the
        tuned file's (:func:`overrides`) on top, as ``--params-file`` stacks them."""
        from piezo_control.core.schemas import CONTROLLER
        base = self.loop_setup()[0]
        return CONTROLLER.validate({**base, **overrides(self.which, x)})

    def _timed(self, x: dict, J_lockstep: float, worse_than: float = math.inf) -> dict:
        """Timing constraint and objective: the real loop on the nominal stage under the timing
        model, once per seed (:func:`piezo_control.realtime.timing.timed_runs`); each run
        finite, unsaturated, steady error <= ``STEADY_MAX_M``, last 50 ms within 1 um. ``J``
        becomes the largest motion error of the lockstep run and of these. The seeds stop at
        the first run that fails, or whose error passes ``worse_than``."""
        _, traj, plant, factory = self.loop_setup()
        cv = self.controller_values(x)
        runs, why = [], None
        for seed in self.seeds:
            (m,) = timing.timed_runs(cv, traj, self.timing, (seed,), driver_values=plant,
                                     factory=factory)
            runs.append(m)
            self.runs += 1
            if not m["finite"] or not m["final_error_m"] <= FINAL_ERROR_MAX_M:
                why = f"unstable under the timing model (seed {m['seed']})"
            elif m["saturated_samples"] != 0:
                why = f"saturates under the timing model (seed {m['seed']})"
            elif not m["max_abs_error_steady_m"] <= STEADY_MAX_M:
                why = f"steady error > 0.1 um under the timing model (seed {m['seed']})"
            if why or not m["max_abs_error_motion_m"] < worse_than:
                break
        J = max([J_lockstep] + [m["max_abs_error_motion_m"] for m in runs])
        exact = why is not None or len(runs) == len(self.seeds)
        timed = {"max_m": J, "rms_m": max(m["rms_error_motion_m"] for m in runs),
                 "steady_m": max(m["max_abs_error_steady_m"] for m in runs),
                 "late_ticks": [m["late_ticks"] for m in runs]}
        return {"J": J if why is None else math.inf, "J_raw": J, "ok": why is None,
                "why": why, "timed": timed, "exact": exact}

    def feasible(self, x: dict) -> tuple:
        """(ok, worst margin-plant ratio, reason): constraint 2 for a nominal-feasible point."""
        key = self._key(x)
        got = self._feasible_cache.get(key)
        if got is not None:
            return got
        nom = self.nominal(x)
        if not nom["ok"]:
            return (False, math.inf, nom["why"])
        gains = to_gains(self.which, x)
        worst = 0.0
        res = (True, 0.0, None)
        for sp in self.margin:
            m = evaluate(sp, Candidate("x", self.kind, gains))
            self.runs += 1
            ratio = m["max_abs_error_motion_m"] / nom["J_lockstep"]
            worst = max(worst, ratio)
            if not m["stable"]:
                res = (False, math.inf, f"unstable at m={sp.m:.4g} b={sp.b:.4g} k={sp.k:.4g}")
                break
            if m["saturated_samples"] != 0:
                res = (False, ratio, f"saturates at m={sp.m:.4g} b={sp.b:.4g} k={sp.k:.4g}")
                break
            if ratio > MARGIN_RATIO:
                res = (False, ratio, f"error x{ratio:.2f} at m={sp.m:.4g} b={sp.b:.4g} "
                       f"k={sp.k:.4g}")
                break
        else:
            res = (True, worst, None)
        if res[0] and self.drift_cycles > 1:
            res = self._long_run(x, worst)
        if res[0] and self.timing is not None:
            res = self._delay_margin(x, nom["J_lockstep"], worst)
        if res[0] and self.starvation:
            _, traj, plant, factory = self.loop_setup()
            cells = timing.starvation_cells(self.controller_values(x), traj, driver_values=plant,
                                            factory=factory, first_miss=True)
            self.runs += 1 + len(cells) * len(STARVATION_SEEDS)
            bad = [c for c in cells if not c["met"]]
            if bad:
                c = bad[0]
                res = (False, worst, f"starvation {c['where']} {c['burst']}: "
                       f"{c['loop_m'] * 1e6:.3f} um > {c['goal_m'] * 1e6:.3f} um")
        self._feasible_cache[key] = res
        return res

    def _delay_margin(self, x: dict, J_lockstep: float, worst: float) -> tuple:
        """The delay margin: the real loop with every command ``timing.margin_delay_s`` of the
        model (2x its median lateness + work) after its sample stable, unsaturated, steady
        within ``STEADY_MAX_M`` and within ``MARGIN_RATIO`` of the lockstep error."""
        _, traj, plant, factory = self.loop_setup()
        d = timing.margin_delay_s(self.timing)
        (m,) = timing.timed_runs(self.controller_values(x), traj, timing.constant_delay(d),
                                 (1,), driver_values=plant, factory=factory)
        self.runs += 1
        if (m["finite"] and m["saturated_samples"] == 0
                and m["max_abs_error_steady_m"] <= STEADY_MAX_M
                and m["max_abs_error_motion_m"] <= MARGIN_RATIO * J_lockstep):
            return (True, worst, None)
        return (False, worst, f"no delay margin: {m['max_abs_error_motion_m'] * 1e6:.3f} um in "
                f"motion, {m['max_abs_error_steady_m'] * 1e6:.3f} um steady with every command "
                f"{d * 1e6:.0f} us late")

    def _long_run(self, x: dict, worst: float) -> tuple:
        """The long-run constraint: the pattern repeated ``drift_cycles`` times on the nominal
        plant, lockstep; the last cycle within ``DRIFT_RATIO`` of the first's RMS in motion, steady
        within ``STEADY_MAX_M`` (``identification.drift.cycle_errors``)."""
        from piezo_sim.core.loop import Config, run
        if self._long_traj is None:
            self._long_traj = repeated(Trajectory.paper(), self.drift_cycles)
        try:
            r = run(Config(stage=NOMINAL, gains=Gains(), trajectory=self._long_traj),
                    controller=Candidate("x", self.kind, to_gains(self.which, x)).make())
        except ValueError:
            return (False, worst, f"overflows over {self.drift_cycles} cycles")
        self.runs += 1
        c = cycle_errors(r.t, r.x_true, r.x_d, r.x_d_dot, r.x_d_ddot, self._long_traj)
        if c["ok"]:
            return (True, worst, None)
        return (False, worst, f"drifts over {self.drift_cycles} cycles: last cycle RMS "
                f"{c['last_rms_m'] * 1e6:.4f} um in motion against the first's "
                f"{c['first_rms_m'] * 1e6:.4f}, {c['last_steady_m'] * 1e6:.4f} um steady")

    def _coordinate(self, best: dict, best_J: float) -> tuple:
        """Coordinate search from a feasible point (module docstring, phase 2)."""
        hist = []
        for f in self.factors:
            for _ in range(self.max_sweeps):
                improved = False
                for n in self.names:
                    if isinstance(self.space[n][0], str):
                        moves = [c for c in self.space[n] if c != best[n]]
                    else:
                        moves = [best[n] * f, best[n] / f]
                    for value in moves:
                        x = dict(best)
                        x[n] = value
                        x = self.clip_round(x)
                        if x == best:
                            continue
                        J = self.nominal(x, worse_than=best_J)["J"]
                        if J < best_J and self.feasible(x)[0]:
                            best, best_J, improved = x, J, True
                            break
                if not improved:
                    break
            hist.append((f, best_J))
        return best, best_J, hist

    def search(self) -> dict:
        t0 = time.perf_counter()
        rng = np.random.default_rng(self.seed)
        start = self.clip_round(START[self.which])
        pool = [start]
        for _ in range(self.n_random):
            x = {}
            for n in self.names:
                if isinstance(self.space[n][0], str):
                    x[n] = self.space[n][int(rng.integers(len(self.space[n])))]
                    continue
                lo, hi = self.space[n]
                x[n] = math.exp(rng.uniform(math.log(lo), math.log(hi)))
            pool.append(self.clip_round(x))
        scored = [(self.nominal(x)["J"], i, x) for i, x in enumerate(pool)]
        scored.sort(key=lambda s: (s[0], s[1]))
        starts, checked = [], 0
        for J, _, x in scored:
            if not math.isfinite(J) or len(starts) >= self.n_starts:
                break
            checked += 1
            if self.feasible(x)[0]:
                starts.append((x, J))
        start_nom = self.nominal(start)
        start_feas = self.feasible(start)
        if start_feas[0] and all(x != start for x, _ in starts):
            starts.append((start, start_nom["J"]))
        self.log(f"[tune {self.which}] random phase: {len(pool)} candidates, "
                 f"{sum(1 for s in scored if math.isfinite(s[0]))} nominal-feasible, "
                 f"{checked} margin-checked; start points "
                 + ", ".join(f"{J * 1e6:.4f}" for _, J in starts) + " um")
        if not starts:
            return {"which": self.which, "ok": False, "runs": self.runs,
                    "reason": "no feasible candidate"}
        best, best_J, history = None, math.inf, []
        for k, (x0, J0) in enumerate(starts):
            x, J, hist = self._coordinate(x0, J0)
            self.log(f"[tune {self.which}] start {k}: {J0 * 1e6:.4f} -> {J * 1e6:.4f} um "
                     f"({self.runs} runs, {time.perf_counter() - t0:.0f} s)")
            history.append({"start": k, "from_m": J0, "to_m": J, "steps": hist})
            if J < best_J:
                best, best_J = x, J
        nom = self.nominal(best)
        ok, worst, _ = self.feasible(best)
        return {"which": self.which, "ok": ok, "x": best, "objective_m": best_J,
                "worst_margin_ratio": worst, "nominal_metrics": _jsonable(nom["metrics"]),
                "timed": nom.get("timed"), "timing": self.timing_text(),
                "seeds": list(self.seeds) if self.timing is not None else [],
                "starvation": self.starvation,
                "runs": self.runs, "seconds": time.perf_counter() - t0,
                "history": history, "seed": self.seed, "n_random": self.n_random,
                "n_starts": self.n_starts,
                "factors": list(self.factors),
                "space": {k: list(v) for k, v in self.space.items()}}


def _jsonable(d: dict) -> dict:
    return {k: (v if not isinstance(v, float) or math.isfinite(v) else str(v))
            for k, v in d.items()}


_FILES = {"law": "config/tuned_law.yaml", "law_proof": "config/tuned_law_proof.yaml",
          "pid": "config/tuned_pid.yaml", "pid_ff": "bench/tuned_pid_ff.yaml"}
_WHAT = {"law": "the paper's law (eq. 46)",
         "law_proof": "the paper's law (eq. 46) within its proof's conditions",
         "pid": "the PID baseline (piezo_control.core.pid)",
         "pid_ff": "the PID baseline (piezo_control.core.pid)"}


def figure_lines(result: dict) -> list:
    """The header lines of a tuned file that state what its gains do (from the evaluations of
    its point alone, so a test can make them again from the file's gains)."""
    m = result["nominal_metrics"]
    out = [f"# Nominal plant, lockstep: max error during motion "
           f"{m['max_abs_error_motion_m'] * 1e6:.4f} um, steady "
           f"{m['max_abs_error_steady_m'] * 1e6:.4f} um, max {m['max_voltage_v']:.2f} V, "
           "no saturation;",
           f"# worst of the 8 +-30 % (m, b, k) corner plants: x{result['worst_margin_ratio']:.2f} "
           "of the nominal error."]
    out.append(f"# Timing model: {result['timing']}.")
    t = result.get("timed")
    if t:
        out.append(f"# Under it (the real loop, nominal plant): max error during motion "
                   f"{t['max_m'] * 1e6:.4f} um (the objective), RMS {t['rms_m'] * 1e6:.4f} um, "
                   f"steady {t['steady_m'] * 1e6:.4f} um"
                   + ("; the starvation cells' goals met." if result.get("starvation") else "."))
    return out


def yaml_text(which: str, result: dict, command: str) -> str:
    """A ROS parameter file with only the overridden controller parameters, and its origin."""
    import yaml
    ov = overrides(which, result["x"])
    what = _WHAT[which]
    lines = [
        f"# Tuned gains of {what} for the simulated stage: GENERATED by",
        f"#   {command}",
        f"# (seed {result['seed']}, {result['n_random']} random candidates + coordinate search, "
        f"{result['runs']} runs; procedure: bench/tune.py, BENCHMARKS.md).",
        *figure_lines(result)]
    lines += [
        "# Use it on top of config/paper.yaml: --params-file config/paper.yaml --params-file "
        + _FILES[which],
    ]
    if which in LAWS:
        proof = check_stability(to_gains(which, result["x"]), NOMINAL.m, NOMINAL.b, NOMINAL.k)
        lines.append("# The proof's conditions (32), (34), m* > 0 at the nominal plant: "
                     + ("hold" if proof.ok else "do not hold")
                     + (" (required of this set)." if which == "law_proof" else
                        " (not required: the same constraints as the PID; "
                        "config/tuned_law_proof.yaml requires them)."))
    else:
        lines.append("# controller_type and the pid_* parameters are read by the controller node "
                     "(controller_type: pid selects piezo_control.core.pid.Pid).")
    lines += ["/**/robust_adaptive_controller:", "  ros__parameters:"]
    for k, v in ov.items():   # block style, one parameter a line (as config/paper.yaml)
        text = yaml.safe_dump(v, default_flow_style=True, width=1000).strip()
        if text.endswith("\n..."):
            text = text[:-4].strip()
        lines.append(f"    {k}: {text}")
    return "\n".join(lines) + "\n"


def tune(which: str, seed: int = 1, quick: bool = False, log=None, n_random: int | None = None,
         n_starts: int = 3, timing_model: timing.TimingModel | None = timing.DEFAULT,
         seeds=timing.SEEDS) -> dict:
    """Run the tuning of one controller kind under ``timing_model`` (None: lockstep only, the
    procedure before the timing model). ``quick``: a tiny budget, ``n_random`` candidates
    (default 12), one start, one sweep at factor 2, the first of ``seeds`` only: a check of
    the harness, not a tuning."""
    if quick:
        t = Tuner(which, seed=seed, n_random=12 if n_random is None else n_random, n_starts=1,
                  factors=(2.0,), max_sweeps=1, log=log, timing_model=timing_model,
                  seeds=tuple(seeds)[:1])
    else:
        t = Tuner(which, seed=seed, n_random=1500 if n_random is None else n_random,
                  n_starts=n_starts, log=log, timing_model=timing_model, seeds=seeds)
    return t.search()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--which", default="all", choices=_FILES.keys() | {"all"})
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="tiny budget (harness check only)")
    ap.add_argument("--write", action="store_true",
                    help="write config/tuned_law.yaml, config/tuned_law_proof.yaml, "
                    "config/tuned_pid.yaml and "
                    "bench/tuned_pid_ff.yaml")
    ap.add_argument("--json", default=None, help="write all results to this JSON file")
    ap.add_argument("--n-random", type=int, default=None,
                    help="phase 1 candidates (a larger budget: does a result depend on it?)")
    ap.add_argument("--n-starts", type=int, default=3, help="phase 2 start points")
    ap.add_argument("--timing", default="busy", metavar="busy|quiet|none|FILE",
                    help="the timing model candidates are judged under: busy (this machine's, "
                    "timing.DEFAULT), quiet, none (lockstep only) or a JSON/YAML file of "
                    "lateness figures (piezo_control.realtime.timing.load)")
    ap.add_argument("--timing-seeds", default=",".join(map(str, timing.SEEDS)),
                    help="seeds of the timed runs of every candidate")
    args = ap.parse_args(argv)
    if (args.n_random is not None and args.n_random < 1) or args.n_starts < 1:
        ap.error("--n-random and --n-starts must be >= 1")
    try:
        seeds = tuple(int(v) for v in args.timing_seeds.split(","))
    except ValueError:
        ap.error(f"--timing-seeds {args.timing_seeds!r}: comma-separated integers")
    try:
        model = timing.named(args.timing)
    except ValueError as exc:
        ap.error(str(exc))
    which = tuple(_FILES) if args.which == "all" else (args.which,)
    cmd = "python -m bench.tune " + " ".join(argv if argv is not None else sys.argv[1:])
    results = {}
    for w in which:
        res = tune(w, seed=args.seed, quick=args.quick, log=lambda s: print(s, flush=True),
                   n_random=args.n_random, n_starts=args.n_starts, timing_model=model,
                   seeds=seeds)
        results[w] = res
        if res.get("ok"):
            print(f"{w}: objective {res['objective_m'] * 1e6:.4f} um, worst margin "
                  f"x{res['worst_margin_ratio']:.2f}, {res['runs']} runs, "
                  f"{res['seconds']:.0f} s: {res['x']}")
        else:
            print(f"{w}: no feasible set ({res.get('reason')})")
        if args.write and res.get("ok"):
            path = {"law": TUNED_LAW_YAML, "law_proof": TUNED_LAW_PROOF_YAML,
                    "pid": TUNED_PID_YAML, "pid_ff": TUNED_PID_FF_YAML}[w]
            with open(path, "w", encoding="utf-8") as fh:
                fh.write(yaml_text(w, res, cmd.strip()))
            print(f"wrote {path}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"command": cmd.strip(), "machine": machine(), "results": results}, fh,
                      indent=1, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())

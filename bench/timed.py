"""Sets of gains under the timing models on seeds the tuners never saw: ``python -m bench.timed``.

    python -m bench.timed [--seeds 101-115] [--cycles 100] [--json PATH] [--md PATH] [FILE ...]

For the paper's gains and each parameter file (default: config/tuned_law.yaml,
config/tuned_law_proof.yaml, config/identified_sim.yaml, config/tuned_pid.yaml, each on top of
config/paper.yaml): the real loop with the ``sim`` driver on the paper pattern under
:data:`piezo_control.realtime.timing.QUIET` and :data:`~piezo_control.realtime.timing.DEFAULT`
(the busy host), once per seed of ``--seeds`` (the tuners judge by seeds 1-3: these are
held out), with each run's max error in motion (the median and the worst over the seeds), the
RMS in motion pooled over them and the worst steady error; and the pattern repeated
``--cycles`` times on time (the long run: the first and the last cycle's RMS in motion, as a
minute of real time repeats it a hundred times), and :data:`BUSY_CYCLES` times under the busy
host (late ticks over many cycles). Deterministic, the same on any machine.
Writes ``bench/results/timed.json`` and ``.md`` (BENCHMARKS section 15).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from bench.common import REPO, machine, write_results
from bench.starvation import PAPER, controller_values

FILES = ("config/tuned_law.yaml", "config/tuned_law_proof.yaml", "config/identified_sim.yaml",
         "config/tuned_pid.yaml")
JSON = os.path.join(REPO, "bench", "results", "timed.json")
BUSY_CYCLES = 20          # the long run under the busy host (12 s of the pattern)
MD = os.path.join(REPO, "bench", "results", "timed.md")


def _seeds(text: str) -> tuple:
    if "-" in text:
        lo, hi = (int(v) for v in text.split("-"))
        return tuple(range(lo, hi + 1))
    return tuple(int(v) for v in text.split(","))


def judge(over: str | None, seeds, cycles: int) -> dict:
    """One set of gains: its figures under each model and over the long run."""
    from piezo_control.core.schemas import TRAJECTORY
    from piezo_control.identification.tuning import cycle_errors, repeated
    from piezo_control.interfaces.params_files import load_schema_values
    from piezo_control.realtime import driver, timing
    from piezo_control.realtime import starvation as sv
    from piezo_control.realtime.handover import stamps_ns
    from piezo_sim.core.schema import PLANT
    cv = controller_values(over)
    tr = TRAJECTORY.build(load_schema_values(TRAJECTORY, PAPER, ""))
    pv = load_schema_values(PLANT, PAPER, "")
    f = driver.load("sim")
    out = {"file": over or "config/paper.yaml"}
    for name, model in (("quiet", timing.QUIET), ("busy", timing.DEFAULT)):
        runs = timing.timed_runs(cv, tr, model, seeds, driver_values=pv, factory=f)
        mx = [r["max_abs_error_motion_m"] for r in runs]
        out[name] = {"max_median_m": float(np.median(mx)), "max_m": max(mx),
                     "rms_m": float(np.sqrt(np.mean([r["rms_error_motion_m"] ** 2
                                                     for r in runs]))),
                     "steady_m": max(r["max_abs_error_steady_m"] for r in runs),
                     "late_ticks": int(sum(r["late_ticks"] for r in runs))}
    long = repeated(tr, cycles)
    run = sv.run(cv, long, driver_values=pv, factory=f)
    t = stamps_ns(run.rows) * 1e-9
    keep = t <= long.duration + 1e-12
    ref = np.array([long.sample(float(s)) for s in t[keep]])
    c = cycle_errors(t[keep], run.rows[keep, sv._COL["x_true"]], ref[:, 0], ref[:, 1], ref[:, 2],
                     long)
    out["long_run"] = {"cycles": cycles, **c}
    # the same long run under the busy host: a real minute repeats the pattern 100 times with
    # late ticks, which one cycle under the model or a long run on time does not
    (b,) = timing.timed_runs(cv, repeated(tr, BUSY_CYCLES), timing.DEFAULT, seeds[:1],
                             driver_values=pv, factory=f)
    out["busy_long"] = {"cycles": BUSY_CYCLES, "seed": seeds[0],
                        "max_m": b["max_abs_error_motion_m"], "rms_m": b["rms_error_motion_m"],
                        "steady_m": b["max_abs_error_steady_m"]}
    return out


def markdown(res: dict) -> str:
    um = lambda v, d=3: f"{v * 1e6:.{d}f}"  # noqa: E731
    lines = ["## Gains under the timing models, held-out seeds (`python -m bench.timed`)", "",
             f"Seeds {res['seeds'][0]}-{res['seeds'][-1]} (the tuners judge by 1-3); µm. "
             "Max in motion: median / worst over the seeds; RMS in motion pooled over them; "
             f"steady: the worst. Long run: the pattern {res['cycles']} times on time, the RMS "
             "in motion of its first / last cycle.", "",
             f"Busy, {BUSY_CYCLES} cycles: the pattern repeated under the busy host (seed "
             f"{res['seeds'][0]}), max / RMS in motion, steady.", "",
             "| gains | quiet: max | RMS | steady | busy: max | RMS | steady | long run: RMS "
             f"first / last | busy, {BUSY_CYCLES} cycles |", "|---" * 9 + "|"]
    for r in res["sets"]:
        q, b, lr, bl = r["quiet"], r["busy"], r["long_run"], r["busy_long"]
        lines.append(f"| `{r['file']}` | {um(q['max_median_m'])} / {um(q['max_m'])} | "
                     f"{um(q['rms_m'])} | {um(q['steady_m'], 4)} | {um(b['max_median_m'])} / "
                     f"{um(b['max_m'])} | {um(b['rms_m'])} | {um(b['steady_m'], 4)} | "
                     f"{um(lr['first_rms_m'], 4)} / {um(lr['last_rms_m'], 4)} | "
                     f"{um(bl['max_m'])} / {um(bl['rms_m'])} / {um(bl['steady_m'], 4)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.timed",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="*", default=list(FILES))
    ap.add_argument("--seeds", default="101-115")
    ap.add_argument("--cycles", type=int, default=100)
    ap.add_argument("--json", default=JSON)
    ap.add_argument("--md", default=MD)
    a = ap.parse_args(argv)
    try:
        seeds = _seeds(a.seeds)
    except ValueError:
        ap.error(f"--seeds {a.seeds!r}: LO-HI or comma-separated integers")
    if not seeds or a.cycles < 2:
        ap.error("at least one seed and two cycles")
    t0 = time.perf_counter()
    res = {"machine": machine(), "seeds": list(seeds), "cycles": a.cycles,
           "sets": [judge(over, seeds, a.cycles) for over in [None] + list(a.files)]}
    res["wall_s"] = time.perf_counter() - t0
    write_results(res, a.json, a.md, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())

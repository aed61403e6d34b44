"""The starvation table: the real-time loop under seeded bursts of late ticks, against the oracle.

    python -m bench.starvation [--seeds 1,2,3] [--json PATH] [--md PATH]

For the paper's gains, config/tuned_law.yaml and config/identified_sim.yaml (the gains identify
wrote for the default stage), with the late-tick rules (``late_tick_rules``, the default) and
without them, and with the rules on a stage whose output follows the loop's course for up to
:data:`COURSE_HORIZON_S` (the sim's ``course_horizon``: a buffered output):
``piezo_control.realtime.starvation.table`` -- the loop with the ``sim`` driver
under the ideal clock, 100 ms in which every tick wakes late by a uniform 1-4 ms or 0.8-1.2 ms,
once in motion (0.10 s, the first move) and once at rest (0.20 s), the largest |x_true - x_d|
in the burst and the 50 ms after it, worst of the seeds; beside it the oracle, the unstalled
run's voltages held at the same ticks. Deterministic: the same on any machine, so no load is
recorded. Goals: motion <= max(1 um, 1.2 x the oracle), rest <= 0.1 um.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import yaml

from bench.common import REPO, machine, write_results
from piezo_control.core.schemas import CONTROLLER, TRAJECTORY
from piezo_control.interfaces.params_files import load_schema_values
from piezo_control.realtime import starvation as sv
from piezo_sim.core.schema import PLANT

PAPER = os.path.join(REPO, "config", "paper.yaml")
GAINS = (("paper", None), ("tuned law", "config/tuned_law.yaml"),
         ("identified", "config/identified_sim.yaml"))
JSON = os.path.join(REPO, "bench", "results", "starvation.json")
MD = os.path.join(REPO, "bench", "results", "starvation.md")
MOTION_FLOOR_M, MOTION_RATIO, REST_MAX_M = 1e-6, 1.2, 0.1e-6
COURSE_HORIZON_S = 0.01     # the sim's buffered output: the loop's course for up to 10 ms


def controller_values(over: str | None, **extra) -> dict:
    """config/paper.yaml's controller values, ``over``'s on top, then ``extra``."""
    cv = load_schema_values(CONTROLLER, PAPER, "")
    if over:
        with open(os.path.join(REPO, over), encoding="utf-8") as fh:
            doc = yaml.safe_load(fh)
        cv = {**cv, **doc["/**/robust_adaptive_controller"]["ros__parameters"]}
    return CONTROLLER.validate({**cv, **extra})


def goal_m(row: dict) -> float:
    if row["where"] == "motion":
        return max(MOTION_FLOOR_M, MOTION_RATIO * row["oracle_m"])
    return REST_MAX_M


def measure(seeds=sv.SEEDS) -> dict:
    tr = TRAJECTORY.build(load_schema_values(TRAJECTORY, PAPER, ""))
    pv = load_schema_values(PLANT, PAPER, "")
    out = []
    for name, over in GAINS:
        for rules, horizon in ((True, 0.0), (True, COURSE_HORIZON_S), (False, 0.0)):
            rows = sv.table(controller_values(over, late_tick_rules=rules), tr, seeds=seeds,
                            driver_values={**pv, "course_horizon": horizon})
            for r in rows:
                r["goal_m"] = goal_m(r)
                r["met"] = r["loop_m"] <= r["goal_m"]
            out.append({"gains": name, "file": over, "late_tick_rules": rules,
                        "course_horizon_s": horizon, "rows": rows})
    return {"machine": machine(), "seeds": list(seeds), "tables": out}


def markdown(res: dict) -> str:
    lines = ["## The starvation table (`python -m bench.starvation`)", "",
             f"Seeds {', '.join(map(str, res['seeds']))}; the worst of them. µm; goal: motion "
             "≤ max(1, 1.2 × oracle), rest ≤ 0.1.", "",
             "| gains | late-tick rules | output | motion 1-4 ms | motion 0.8-1.2 ms | "
             "rest 1-4 ms | rest 0.8-1.2 ms |", "|---|---|---|---|---|---|---|"]
    for t in res["tables"]:
        cells = []
        for r in t["rows"]:
            mark = "" if r["met"] else " ✗"
            cells.append(f"{r['loop_m'] * 1e6:.3f}{mark} (oracle {r['oracle_m'] * 1e6:.2f})")
        out = ("course, " + f"{t['course_horizon_s'] * 1e3:g} ms" if t.get("course_horizon_s")
               else "held")
        lines.append(f"| {t['gains']} | {'on' if t['late_tick_rules'] else 'off'} | {out} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.starvation",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default=",".join(map(str, sv.SEEDS)))
    ap.add_argument("--json", default=JSON)
    ap.add_argument("--md", default=MD)
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = measure(tuple(int(s) for s in a.seeds.split(",")))
    res["wall_s"] = time.perf_counter() - t0
    write_results(res, a.json, a.md, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())

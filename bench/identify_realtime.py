"""Identification through the ``sim`` stage driver, on a starved clock and on the real one:
``python -m bench.identify_realtime``.

    python -m bench.identify_realtime [--stages 10] [--seed 6]
                                      [--parts cause,exact,lockstep,ideal,realtime,tracking]
                                      [--thread-priority 50] [--duration 20] [--ticks 20000]
                                      [--json PATH] [--md PATH] [--render JSON] [--keep DIR]

The stages are the robustness sweep's (``bench.robustness.random_plants(--stages, --seed)``:
m, b, k and the hysteresis each within +-50 % of the paper stage's, offsets, loads and
disturbances), the load step held off while identifying (a load that changes mid-run is not
eq. (2)), as ``bench.identify`` does. Parts (``--parts``; a run of some keeps the others the
JSON holds):

* ``cause``: what the real clock's lateness does to the fit, in process and deterministic: the
  default excitation on the paper stage, played by ``RealtimeLoop`` with the sim driver under
  ``IdealClock``, its ticks made late by ``bench.identify_clock.Starvation`` one kind at a
  time, fitted (point estimates) as the node does now (each command from the instant it took
  effect, ``fit(commands=...)``) and as it did before (``bench.identify_clock.before``: each
  command held from the grid instant nearest its effect, the median of what is left a dead
  time; the readings the sensor clipped left out in both, so that the table shows the
  clock's part alone); and the fit with every instant taken 1 us early or late.
* ``exact``: the model against the stage on the real clock (``bench.identify_clock.exact``):
  the paper stage without noise through the loop in real time, in process; how far the model
  with the stage's own parameters at the recorded instants misses the readings.
* ``lockstep``: each stage identified in process through the loop under ``IdealClock``, every
  tick on time (the lockstep run, bit for bit), with the node's fit and its 95 % intervals
  (``piezo_control.identification.pipeline.fit_response``): what the clock is compared with.
* ``ideal``: the same, the clock starved by ``bench.identify_clock.STARVED`` (each stage its
  own seed).
* ``realtime``: each stage identified by the ``identify`` node with ``stage_driver:=sim`` in
  real time (its own process, the loop thread at SCHED_FIFO ``--thread-priority``, the default
  excitation and tuning budget), read back from the parameter file it writes (the values and
  intervals of its header) and its bag; the host's CPU steal (``/proc/stat``) and load average
  over the run beside it.
* ``tracking``: the gains each real-time run wrote, on its true stage (load step included) in
  the real-time loop, ``python -m piezo_sim.graph --realtime`` for ``--duration`` s of the
  paper pattern repeated (the config: config/paper.yaml, the stage in its plant section, the
  written parameters in the controller's); the paper's gains on the same stage beside it;
  steal and load beside each.
* ``timed``: each of those runs again in process under the quiet host's timing model
  (``tracking_timed``: deterministic, the pattern as often as in the real-time run), beside
  it: what the model of this host predicts.

``--ticks``: the loop's per-tick cost under the ideal clock (no sleeping), the law's
``ControlCycle`` and the excitation's ``Playback`` with the sim driver, best of 5. Writes
``bench/results/identify_realtime.json`` and ``.md`` (BENCHMARKS.md section 14, rendered by
``bench.identify_realtime_md``). The in-process parts are ``bench.identify_clock``'s.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np
import yaml

from bench.identify_clock import (PARAMS, STARVED, T_NS, _command_figures, cause, exact, host,
                                  host_over, ideal, plant_values, stages, truth)
from bench.identify_realtime_md import markdown

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CONFIG = os.path.join(ROOT, "config", "paper.yaml")
RESULTS = os.path.join(HERE, "results")
SECTION = "/**/robust_adaptive_controller"
PLANT = "/**/piezo_plant"
PARTS = ("cause", "exact", "lockstep", "ideal", "realtime", "tracking", "timed")


# --- real time ---------------------------------------------------------------------------------

def stage_config(p, tmp: str, name: str, controller: dict | None = None,
                 cycles: int | None = None) -> str:
    """config/paper.yaml with the stage ``p`` in its plant section (and ``controller``
    parameters, the trajectory's ``cycles``); its path."""
    with open(CONFIG, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    doc[PLANT]["ros__parameters"].update(plant_values(p))
    if controller:
        doc[SECTION]["ros__parameters"].update(controller)
    if cycles:
        doc["/**/trajectory_publisher"]["ros__parameters"]["cycles"] = int(cycles)
    path = os.path.join(tmp, name)
    with open(path, "w", encoding="utf-8") as fh:
        yaml.safe_dump(doc, fh)
    return path


_HEADER = re.compile(r"^#\s+(\w+)\s+=\s+(\S+)\s+\[(\S+), (\S+)\]")


def written(path: str) -> tuple:
    """``(values, intervals, controller parameters)`` of a file ``identify`` wrote."""
    vals, ci = {}, {}
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    for line in text.splitlines():
        m = _HEADER.match(line)
        if m:
            vals[m.group(1)] = float(m.group(2))
            ci[m.group(1)] = (float(m.group(3)), float(m.group(4)))
    return vals, ci, yaml.safe_load(text)[SECTION]["ros__parameters"]


def realtime_identify(i: int, p, tmp: str, priority: int, timeout: float = 1800.0) -> dict:
    """Stage ``p`` identified by the ``identify`` node with the sim driver in real time."""
    from piezo_control.identification.data import load_response
    cfg = stage_config(replace(p, f_e_step=0.0), tmp, f"stage{i}.yaml")
    bag, params = os.path.join(tmp, f"bag{i}"), os.path.join(tmp, f"identified{i}.yaml")
    cmd = [sys.executable, "-m", "piezo_control.nodes.identify", "--ros-args",
           "--params-file", cfg, "-p", "stage_driver:=sim", "-p", f"thread_priority:={priority}",
           "-p", f"output:={bag}", "-p", f"params_file:={params}", "-p", "figures:=''"]
    h0 = host()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    h1 = host()
    out = {"stage": i, "exit_code": proc.returncode, "host": host_over(h0, h1),
           "log": [ln for ln in proc.stderr.splitlines() if "loop:" in ln or "FIFO" in ln
                   or "identify:" in ln][-6:]}
    if proc.returncode != 0:
        out["error"] = proc.stderr[-1500:]
        return out
    vals, ci, ctrl = written(params)
    tr = truth(p)
    out["params"] = {n: {"error": vals[n] / getattr(tr, n) - 1,
                         "covered": bool(ci[n][0] <= getattr(tr, n) <= ci[n][1]),
                         "low": ci[n][0] / vals[n] - 1, "high": ci[n][1] / vals[n] - 1}
                     for n in PARAMS}
    out["controller"] = ctrl
    t, v, x, cmd = load_response(bag)
    out.update(_command_figures(x, cmd))
    return out


def tracking(i: int, p, tmp: str, controller: dict | None, duration: float,
             priority: int, timeout: float = 300.0) -> dict:
    """The gains ``controller`` (None: the paper's) on the true stage ``p`` in the real-time
    loop: ``python -m piezo_sim.graph --realtime``; max error in motion and at rest (um)."""
    from piezo_sim.core.loop import Config
    one = Config.from_yaml(CONFIG).trajectory.duration
    ctrl = dict(controller or {}, thread_priority=priority)
    cfg = stage_config(p, tmp, f"track{i}_{'id' if controller else 'paper'}.yaml", ctrl,
                       cycles=int(duration / one) + 3)
    cmd = [sys.executable, "-m", "piezo_sim.graph", "--config", cfg, "--realtime",
           "--duration", str(duration), "--json"]
    h0 = host()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    h1 = host()
    out = {"stage": i, "gains": "identified" if controller else "paper",
           "host": host_over(h0, h1), "exit_code": proc.returncode, "command": cmd[1:],
           "lockstep": tracking_lockstep(p, controller)}
    try:
        m = next(iter(json.loads(proc.stdout).values()))["metrics"]
    except (ValueError, StopIteration, KeyError):
        return dict(out, error=(proc.stderr or proc.stdout)[-1500:])
    out.update({"motion_max_um": m["max_abs_error_motion_m"] * 1e6,
                "motion_rms_um": m["rms_error_motion_m"] * 1e6,
                "rest_max_um": m["max_abs_error_steady_m"] * 1e6,
                "grid_sampled": m.get("grid_sampled"), "late_over_period": m.get(
                    "late_over_period"), "safe_state_samples": m.get("safe_state_samples")})
    return out


def tracking_lockstep(p, controller: dict | None) -> dict:
    """The same gains on the same stage in lockstep (in process, ``bench.common.evaluate``: the
    paper pattern once, the loop the lockstep graph reproduces bit for bit)."""
    from bench.common import Candidate, evaluate
    from piezo_control.core.schemas import CONTROLLER, gains_from
    values = CONTROLLER.validate(dict(controller or {}))
    m = evaluate(p, Candidate("gains", "law", gains_from(values)))
    return {"motion_max_um": m["max_abs_error_motion_m"] * 1e6,
            "rest_max_um": m["max_abs_error_steady_m"] * 1e6, "stable": m["stable"]}


def tracking_timed(p, controller: dict | None, duration: float) -> dict:
    """The same gains on the same stage in process under the quiet host's timing model
    (``piezo_control.realtime.timing.QUIET``, seed 1: the real loop under the ideal clock, each
    deadline as late as the model draws it), the pattern repeated as in the real-time run:
    what the model of this host's lateness predicts for it (deterministic)."""
    from piezo_control.core.schemas import CONTROLLER, TRAJECTORY
    from piezo_control.realtime import timing
    from piezo_sim.core.schema import PLANT
    one = TRAJECTORY.build(TRAJECTORY.defaults()).duration
    tv = dict(TRAJECTORY.defaults(), cycles=int(duration / one) + 1)
    trajectory = TRAJECTORY.build(TRAJECTORY.validate(tv))
    values = CONTROLLER.validate({**CONTROLLER.defaults(), **(controller or {})})
    m = timing.timed_runs(values, trajectory, timing.QUIET, seeds=(1,),
                          driver_values={**PLANT.defaults(), **plant_values(p)})[0]
    return {"motion_max_um": m["max_abs_error_motion_m"] * 1e6,
            "rest_max_um": m["max_abs_error_steady_m"] * 1e6, "cycles": tv["cycles"],
            "model": "quiet", "seed": 1}


# --- the loop's per-tick cost under the ideal clock ---------------------------------------------

def tick_cost(ticks: int = 20000, repeat: int = 5) -> dict:
    """Microseconds per tick of ``RealtimeLoop.run`` with the sim driver under ``IdealClock``:
    the law (``ControlCycle``, paper gains, a fixed setpoint) and the excitation
    (``Playback``, written through ``WriteInstants`` as the node writes); best of ``repeat``."""
    from piezo_control.core.cycle import ControlCycle
    from piezo_control.core.joint_trajectory import JointTrajectory, Point
    from piezo_control.identification.playback import Playback, WriteInstants
    from piezo_control.realtime.clock import IdealClock
    from piezo_control.realtime.handover import SampleRing
    from piezo_control.realtime.loop import RealtimeLoop
    from piezo_sim.core.loop import Config
    from piezo_sim.drivers.sim import SimDriver
    cfg = Config.from_yaml(CONFIG)

    def once(kind: str) -> float:
        clock = IdealClock(0)
        driver = SimDriver(cfg.plant_values, clock)
        if kind == "law":
            cycle = ControlCycle(cfg.controller_values, origin_ns=None)
            cycle.accept(JointTrajectory(0, [Point(0, 2e-5, 0.0, 0.0)]))
        else:
            cycle = Playback(np.full(ticks + 1, 25.0), clock, safe_voltage=0.0,
                             safe_ramp_rate=1000.0, sample_timeout=1.0, start_timeout=1.0)
            driver = WriteInstants(driver, cycle, clock)
        loop = RealtimeLoop(driver, cycle, T_NS, clock, ring=SampleRing(4096), max_ticks=ticks)
        t0 = time.perf_counter()
        loop.run()
        return (time.perf_counter() - t0) / loop.ticks * 1e6
    return {kind: min(once(kind) for _ in range(repeat)) for kind in ("law", "playback")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stages", type=int, default=10)
    ap.add_argument("--seed", type=int, default=6)
    ap.add_argument("--parts", default=",".join(PARTS),
                    help=f"comma-separated, of {', '.join(PARTS)} (the others are kept)")
    ap.add_argument("--thread-priority", type=int, default=50,
                    help="the loop thread's SCHED_FIFO priority (0: default scheduler)")
    ap.add_argument("--duration", type=float, default=20.0,
                    help="seconds of each tracking run")
    ap.add_argument("--no-reference", action="store_true",
                    help="tracking: skip the paper's gains on each stage")
    ap.add_argument("--ticks", type=int, default=20000, help="ticks of the per-tick cost (0: "
                    "skip it)")
    ap.add_argument("--json", default=os.path.join(RESULTS, "identify_realtime.json"))
    ap.add_argument("--md", default=os.path.join(RESULTS, "identify_realtime.md"))
    ap.add_argument("--render", default="", help="only re-write --md from this JSON")
    ap.add_argument("--keep", default="", help="keep the stage configs, bags and written "
                    "parameter files of the real-time parts in this folder (default: a "
                    "temporary one)")
    args = ap.parse_args(argv)
    if args.render:
        with open(args.render, encoding="utf-8") as fh:
            md = markdown(json.load(fh))
        with open(args.md, "w", encoding="utf-8") as fh:
            fh.write(md)
        print(md)
        return 0
    from bench.common import jsonable, machine
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    bad = set(parts) - set(PARTS)
    if bad:
        ap.error(f"unknown parts {sorted(bad)}")
    res = {}
    if os.path.exists(args.json):
        with open(args.json, encoding="utf-8") as fh:
            old = json.load(fh)
        if old.get("settings", {}).get("stages") is not None:
            res = old                       # the parts not run now are kept
    res.update({"machine": machine(), "starved": STARVED,
                "settings": {"stages": args.stages, "seed": args.seed,
                             "thread_priority": args.thread_priority,
                             "duration": args.duration}})
    res.setdefault("dates", {})

    def save():
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(jsonable(res), fh, indent=1)
    stamp = lambda: time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())  # noqa: E731
    if "cause" in parts:
        res["cause"], res["dates"]["cause"] = cause(), stamp()
        save()
    if "exact" in parts:
        res["exact"], res["dates"]["exact"] = exact(args.thread_priority), stamp()
        save()
    if "lockstep" in parts:
        res["lockstep"] = ideal(args.stages, args.seed, starved=False)
        res["dates"]["lockstep"] = stamp()
        save()
    if "ideal" in parts:
        res["ideal"], res["dates"]["ideal"] = ideal(args.stages, args.seed), stamp()
        save()
    todo = stages(args.stages, args.seed)
    if args.keep:
        os.makedirs(args.keep, exist_ok=True)
    with (contextlib.nullcontext(os.path.abspath(args.keep)) if args.keep
          else tempfile.TemporaryDirectory()) as tmp:
        if "realtime" in parts:
            res["realtime"] = []
            for i, p in enumerate(todo):
                r = realtime_identify(i, p, tmp, args.thread_priority)
                res["realtime"].append(r)
                print(json.dumps({k: r.get(k) for k in ("stage", "exit_code", "host")}
                                 | {n: [round(e["error"], 5), e["covered"]]
                                    for n, e in r.get("params", {}).items()}), flush=True)
                save()
            res["dates"]["realtime"] = stamp()
        if "tracking" in parts:
            res["tracking"] = []
            for r in res.get("realtime", []):
                i = r["stage"]
                runs = [r.get("controller")] if r.get("controller") else []
                if not args.no_reference:
                    runs.append(None)
                for ctrl in runs:
                    t = tracking(i, todo[i], tmp, ctrl, args.duration, args.thread_priority)
                    res["tracking"].append(t)
                    print(json.dumps({k: t.get(k) for k in ("stage", "gains", "motion_max_um",
                                                            "rest_max_um", "host")}),
                          flush=True)
                    save()
            res["dates"]["tracking"] = stamp()
    if "timed" in parts:       # in process, for every real-time tracking run the JSON holds
        written = {r["stage"]: r.get("controller") for r in res.get("realtime", [])}
        for t in res.get("tracking", []):
            ctrl = written.get(t["stage"]) if t["gains"] == "identified" else None
            t["timed"] = tracking_timed(todo[t["stage"]], ctrl, args.duration)
        res["dates"]["timed"] = stamp()
        save()
    if args.ticks:
        res["tick_cost"] = tick_cost(args.ticks)
    save()
    md = markdown(res)
    with open(args.md, "w", encoding="utf-8") as fh:
        fh.write(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The in-process simulator's throughput (steps per second of the loop with the law and the
PID, of the stage alone and of the law alone) and accuracy: the voltages of a closed-loop run
of the paper scenario replayed into a fresh ``Stage`` and into ``scipy.integrate.solve_ivp``
(DOP853, rtol 1e-11) of ``Stage.rhs``, restarted at every sample with the same D/A output, as
``test/test_plant.py`` does; the largest deviations of the state over the run.
"""

from __future__ import annotations

import time

import numpy as np

from piezo_control.core.law import Gains, RobustAdaptiveController
from piezo_control.core.pid import Pid
from piezo_control.core.timebase import seconds
from piezo_control.core.trajectory import Trajectory
from piezo_sim.core.loop import Config, run
from piezo_sim.core.plant import Stage, StageParams


def throughput(steps: int, pid_gains) -> dict:
    """Steps per second of the loop (law, PID), of the stage alone and of the law alone."""
    cfg = Config(stage=StageParams(), gains=Gains(), trajectory=Trajectory.paper())
    out = {"steps": steps}
    r = run(cfg, steps=steps)
    out["loop_law_steps_per_s"] = r.metrics["steps_per_second"]
    r = run(cfg, steps=steps, controller=Pid(pid_gains))
    out["loop_pid_steps_per_s"] = r.metrics["steps_per_second"]
    stage = Stage(StageParams())
    measure, step = stage.measure, stage.step
    t0 = time.perf_counter()
    for k in range(steps):
        measure()
        step(50.0 + 20.0 * ((k >> 6) & 1))   # a square wave: the Bouc-Wen series is exercised
    out["stage_steps_per_s"] = steps / (time.perf_counter() - t0)
    ctrl = RobustAdaptiveController(Gains())
    update = ctrl.update
    traj = Trajectory.paper().sample
    t0 = time.perf_counter()
    for k in range(steps):
        t = k * 4e-4
        r_, rd, rdd = traj(t % 0.6)
        update(t, r_ + 1e-8, r_, rd, rdd)
    out["law_updates_per_s"] = steps / (time.perf_counter() - t0)
    out["loop_law_us_per_step"] = 1e6 / out["loop_law_steps_per_s"]
    return out


def accuracy(samples: int) -> dict:
    """Max deviation of the Stage from solve_ivp on the paper run's own commands."""
    from scipy.integrate import solve_ivp
    cfg = Config(stage=StageParams(), gains=Gains(), trajectory=Trajectory.paper())
    commands = run(cfg, steps=samples).v_in.tolist()
    stage = Stage(StageParams())
    states, held = [stage.state], []
    for v in commands:
        stage.step(v)
        states.append(stage.state)
        held.append(stage.ground_truth()["v_cmd"])
    y = list(states[0])
    ref = [tuple(y)]
    t0 = time.perf_counter()
    for k, vq in enumerate(held):
        a, b = seconds(k * stage.period_ns), seconds((k + 1) * stage.period_ns)
        sol = solve_ivp(stage.rhs, (a, b), y, method="DOP853", rtol=1e-11,
                        atol=[1e-15, 1e-13, 1e-12, 1e-12], args=(vq,))
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed at sample {k}: {sol.message}")
        y = sol.y[:, -1]
        ref.append(tuple(y))
    dev = np.abs(np.array(states) - np.array(ref)).max(axis=0)
    span = np.ptp(np.array(states)[:, 0])
    return {"samples": samples, "max_dev_x_m": float(dev[0]), "max_dev_x_dot_m_s": float(dev[1]),
            "max_dev_u_v": float(dev[2]), "max_dev_h_v": float(dev[3]),
            "x_span_m": float(span), "solve_ivp_seconds": time.perf_counter() - t0,
            "reference": "solve_ivp DOP853 rtol 1e-11 atol [1e-15 m, 1e-13 m/s, 1e-12 V, 1e-12 V],"
                         " restarted at every sample"}

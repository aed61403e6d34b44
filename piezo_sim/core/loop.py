"""The sampled-data closed loop, in process: the same loop the ROS graph runs, without ROS.

At each sample instant ``t_k = k * period_ns``:

1. the stage's sensor is read (``Stage.measure``: noise, 16-bit A/D, range clip),
2. the reference is evaluated at ``t_k`` (``Trajectory.sample``),
3. the controller computes ``v_in`` from that sample (``RobustAdaptiveController.update``),
4. the stage holds the command over ``[t_k, t_k+1)`` (zero-order hold, ``Stage.step``);
   with ``command_delay_samples = d`` (0..2) the command takes effect ``d`` periods after
   ``t_k`` instead (``piezo_sim.core.hold.CommandDelay``), as in a loop whose computation and
   transport take that long.

The lockstep ROS graph performs exactly these calls in the same order with the same floats
(times converted by ``piezo_control.core.timebase.seconds``), which is why it reproduces this loop
to the last bit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from piezo_control.core.law import Gains, RobustAdaptiveController
from piezo_control.core.metrics import tracking_metrics
from piezo_control.core.schemas import CONTROLLER, TRAJECTORY, gains_from, make_controller
from piezo_control.core.timebase import period_ns, seconds
from piezo_control.core.trajectory import Trajectory
from piezo_control.interfaces.params_files import load_schema_values
from piezo_sim.core.hold import CommandDelay
from piezo_sim.core.plant import Stage, StageParams
from piezo_sim.core.schema import PLANT, stage_from


@dataclass
class Config:
    """Everything one closed-loop run needs, as read from a ROS parameter file."""

    stage: StageParams
    gains: Gains
    trajectory: Trajectory
    command_delay_samples: float = 0.0
    plant_values: dict = field(default_factory=dict)
    controller_values: dict = field(default_factory=dict)
    trajectory_values: dict = field(default_factory=dict)

    @classmethod
    def from_values(cls, plant: Mapping[str, Any] | None = None,
                    controller: Mapping[str, Any] | None = None,
                    trajectory: Mapping[str, Any] | None = None) -> "Config":
        """Validated config from per-node overrides (each over its schema's defaults)."""
        pv = PLANT.validate(dict(plant or {}))
        cv = CONTROLLER.validate(dict(controller or {}))
        tv = TRAJECTORY.validate(dict(trajectory or {}))
        return cls(stage_from(pv), gains_from(cv), TRAJECTORY.build(tv),
                   pv["command_delay_samples"], pv, cv, tv)

    @classmethod
    def from_yaml(cls, path: str, namespace: str = "") -> "Config":
        """The config the three nodes in ``namespace`` would get from ``--params-file path``."""
        pv, cv, tv = (load_schema_values(s, path, namespace)
                      for s in (PLANT, CONTROLLER, TRAJECTORY))
        return cls(stage_from(pv), gains_from(cv), TRAJECTORY.build(tv),
                   pv["command_delay_samples"], pv, cv, tv)

    def default_steps(self) -> int:
        """Samples covering the trajectory from t = 0 to its end, both included."""
        return int(round(self.trajectory.duration * self.stage.fs)) + 1


@dataclass
class RunResult:
    """Sampled signals of a run (one entry per sample) and its metrics."""

    t: np.ndarray
    x_measured: np.ndarray
    x_true: np.ndarray
    x_dot_true: np.ndarray
    x_d: np.ndarray
    x_d_dot: np.ndarray
    x_d_ddot: np.ndarray
    v_in: np.ndarray
    terms: dict
    metrics: dict
    wall_time_s: float

    @property
    def steps(self) -> int:
        return len(self.t)


def run(config: Config, steps: int | None = None, record_terms: bool = False,
        progress=None, controller=None) -> RunResult:
    """Run the closed loop for ``steps`` samples (default: the whole trajectory).

    ``record_terms`` also keeps every term of ``v_in`` per sample (slower; for plots and the
    Lyapunov test). ``progress(k, steps)`` is called every 1000 samples when given.
    ``controller`` replaces the paper's law by any object with the same ``update(t, x, x_d,
    x_d_dot, x_d_ddot)``, ``terms()`` and ``TERM_NAMES`` (a baseline, e.g. ``piezo_control.core.pid``).
    """
    steps = config.default_steps() if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps={steps}: must be >= 1")
    stage = Stage(config.stage)
    if controller is not None:
        ctrl = controller
    elif config.controller_values:
        ctrl = make_controller(config.controller_values)  # law or PID, as the node would
    else:
        ctrl = RobustAdaptiveController(config.gains)
    traj_sample = config.trajectory.sample
    delay = CommandDelay(config.command_delay_samples, seconds(stage.period_ns))
    if period_ns(config.stage.fs) <= 0:  # pragma: no cover - guarded by validation
        raise ValueError("fs too high")

    t = np.empty(steps)
    xm = np.empty(steps)
    xt = np.empty(steps)
    xtd = np.empty(steps)
    xd = np.empty(steps)
    xdd = np.empty(steps)
    xddd = np.empty(steps)
    vin = np.empty(steps)
    terms = {name: np.empty(steps) for name in ctrl.TERM_NAMES} if record_terms else {}

    measure, step, update = stage.measure, stage.step, ctrl.update
    t0 = time.perf_counter()
    for k in range(steps):
        tk = seconds(stage.t_ns)
        y = measure()
        r, rd, rdd = traj_sample(tk)
        v = update(tk, y, r, rd, rdd)
        t[k] = tk
        xm[k] = y
        xt[k] = stage.x
        xtd[k] = stage.x_dot
        xd[k] = r
        xdd[k] = rd
        xddd[k] = rdd
        vin[k] = v
        if record_terms:
            for name, value in ctrl.terms().items():
                terms[name][k] = value
        if delay.delay:
            delay.step(stage, v)
        else:
            step(v)
        if progress is not None and k % 1000 == 0:
            progress(k, steps)
    wall = time.perf_counter() - t0

    sat = terms.get("saturated")
    metrics = tracking_metrics(t, xt, xd, xdd, xddd, voltage=vin,
                               saturated=sat if sat is not None
                               else (vin >= config.stage.amp_v_max) | (vin <= config.stage.amp_v_min))
    metrics["steps"] = steps
    metrics["wall_time_s"] = wall
    metrics["steps_per_second"] = steps / wall if wall > 0 else float("inf")
    metrics["real_time_factor"] = (steps / config.stage.fs) / wall if wall > 0 else float("inf")
    return RunResult(t, xm, xt, xtd, xd, xdd, xddd, vin, terms, metrics, wall)


def open_loop(params, v) -> tuple:
    """The stage driven open loop by the commands ``v``, one per sample, as the lockstep graph
    does with the identify node: ``(t, D/A output, measured x)`` at each sample, from rest
    (``params``: a ``StageParams``)."""
    st = Stage(params)
    y, vq = np.empty(len(v)), np.empty(len(v))
    for i, vi in enumerate(v):
        y[i] = st.measure()
        vq[i] = st.quantise_command(vi)
        st.step(float(vi))
    return np.arange(len(v)) / params.fs, vq, y

"""What a graph run gives back per axis: the samples, matched by stamp and checked, and their
metrics (:func:`piezo_control.core.metrics.tracking_metrics`).

Lockstep (:func:`lockstep_result`): every topic must hold exactly the run's stamps (the
trajectory's last points aside, which are for samples that never come), ``v_in`` comes from the
controller's stamped ``~/state`` and the ``voltage`` topic must say the same, the repeated
answers to a resent sample 0 aside; else :class:`GraphError`. Real time
(:func:`realtime_result`): the samples from the trajectory's origin on, each with the reference
in force at its stamp; they are the ground truth's unless it is thinned against the positions
(``ground_truth_publish_rate`` < fs, real time's default), else the positions': ``metrics`` is
then of the measured position (``x_source``), with the true position's error at the samples
that have it (``*_true_m``) and ``x_true`` NaN elsewhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from piezo_control.core.metrics import tracking_metrics
from piezo_control.core.timebase import seconds
from piezo_sim.core.loop import Config
from piezo_sim.graph.collector import Collector
from piezo_sim.graph.commands import Axis, lockstep_setpoints


class GraphError(RuntimeError):
    """The graph run failed (a node died, timed out, lost messages, ...)."""


@dataclass
class AxisResult:
    """What the runner collected for one axis, sample by sample, and its metrics."""

    namespace: str
    t_ns: np.ndarray
    t: np.ndarray
    x_true: np.ndarray
    x_dot_true: np.ndarray
    x_measured: np.ndarray
    x_d: np.ndarray
    x_d_dot: np.ndarray
    x_d_ddot: np.ndarray
    v_in: np.ndarray
    metrics: dict
    counts: dict
    exit_codes: dict = field(default_factory=dict)
    wall_time_s: float = math.nan
    diagnostics: dict = field(default_factory=dict)   # node -> last /diagnostics values
    joint: str | None = None      # one joint of a loop of several (None: the axis's one joint)

    @property
    def label(self) -> str:
        """The namespace, and the joint of a loop of several: ``/ joint x``."""
        return self.namespace if self.joint is None else f"{self.namespace} joint {self.joint}"


def lockstep_result(c: Collector, axis: Axis, cfg: Config, steps: int) -> AxisResult:
    name = axis.ns or "/"
    counts = c.counts()
    extra = counts.pop("voltage") - steps    # answers to sample 0 sent again (plant_node)
    # the trajectory's last points are for samples that never come
    expected = dict({k: steps for k in counts}, setpoint=lockstep_setpoints(steps)[1])
    if counts != expected or extra < 0:
        raise GraphError(f"axis '{name}': expected {expected} distinct stamps per topic, got "
                         f"{c.counts()} (lost or extra messages)")
    t_ns = np.array([k for k, _ in c.truth], dtype=np.int64)
    stamps = t_ns.tolist()
    if not (stamps == sorted(c.position) == sorted(c.setpoint)[:steps] == sorted(c.state)):
        raise GraphError(f"axis '{name}': ground_truth, position, setpoint and state stamps "
                         "differ")
    names = c.truth_names
    truth = np.array([row for _, row in c.truth])
    ix, ixd = names.index("x"), names.index("x_dot")
    sp = np.array([c.setpoint[k] for k in stamps])
    v = np.array([c.state[k] for k in stamps])
    # the voltage topic must say the same, the repeated answers to sample 0 aside
    sent = c.voltage[:1] + c.voltage[1 + extra:]
    if set(c.voltage[1:1 + extra]) - {c.voltage[0]} or not np.array_equal(sent, v):
        raise GraphError(f"axis '{name}': the voltage topic differs from the v_in of ~/state")
    t = np.array([seconds(int(k)) for k in t_ns])
    g = cfg.gains
    m = tracking_metrics(t, truth[:, ix], sp[:, 0], sp[:, 1], sp[:, 2], voltage=v,
                         saturated=(v >= g.v_max) | (v <= g.v_min))
    wall = (c.done_wall - c.first_wall) if c.done_wall and c.first_wall else math.nan
    m["steps"] = steps
    m["wall_time_s"] = wall
    m["steps_per_second"] = steps / wall if wall and wall > 0 else math.nan
    return AxisResult(name, t_ns, t, truth[:, ix], truth[:, ixd],
                      np.array([c.position[k] for k in stamps]), sp[:, 0], sp[:, 1], sp[:, 2],
                      v, m, c.counts(), wall_time_s=wall)


def realtime_result(c: Collector, axis: Axis, cfg: Config) -> AxisResult:
    from piezo_control.analysis.bag import true_error_metrics, truth_is_thinned
    from piezo_control.core.joint_trajectory import reference_of_trajectories
    if not (c.truth or c.position) or not c.setpoint:
        raise GraphError(f"axis '{axis.ns or '/'}': no samples collected ({c.counts()})")
    # the first setpoint stamp of the (re)started trajectory
    start = min((k for k in c.setpoint if k >= c.restart_ns), default=None)
    # the messages in order, as the controller follows them: the restarted trajectory replaces
    # the first from its start (a union of their points is neither)
    ref = reference_of_trajectories(c.trajectories)
    pos = c.position
    truth = dict(c.truth)
    # the samples are the ground truth's unless it is thinned (ground_truth_publish_rate < fs),
    # else the positions': the error is then of the measured position, the true one's beside
    # it at the samples that have it
    use_truth = bool(truth) and not truth_is_thinned(truth, pos)
    names = c.truth_names
    ix, ixd = (names.index("x"), names.index("x_dot")) if names else (0, 0)
    nan_row = [math.nan] * (max(ix, ixd) + 1)
    rows = []
    samples = c.truth if use_truth else [(k, truth.get(k, nan_row)) for k in sorted(pos)]
    for k, row in samples:
        if start is None or k < start:
            continue            # before the (re)start of the trajectory
        rows.append((k, row, ref.sample(k)[:3], pos.get(k, math.nan)))
    if not rows:
        raise GraphError(f"axis '{axis.ns or '/'}': no sample after the trajectory's start "
                         f"({c.counts()})")
    t_ns = np.array([r[0] for r in rows], dtype=np.int64)
    t = (t_ns - t_ns[0]) * 1e-9
    x_true = np.array([r[1][ix] for r in rows])
    x_measured = np.array([r[3] for r in rows])
    ref = np.array([r[2] for r in rows])
    v = np.array(c.voltage)
    g = cfg.gains
    m = tracking_metrics(t, x_true if use_truth else x_measured, ref[:, 0], ref[:, 1],
                         ref[:, 2], voltage=v, saturated=(v >= g.v_max) | (v <= g.v_min))
    m["x_source"] = "ground_truth" if use_truth else "measured"
    if not use_truth and truth:
        m.update(true_error_metrics(t, x_true, ref[:, 0], ref[:, 1], ref[:, 2]))
    return AxisResult(axis.ns or "/", t_ns, t, x_true, np.array([r[1][ixd] for r in rows]),
                      x_measured, ref[:, 0], ref[:, 1], ref[:, 2], v, m, c.counts())


def loop_result(c: Collector, axis: Axis, cfg: Config, joint: str | None = None) -> AxisResult:
    """The real-time loop's run from its ``~/samples`` (every sample it made, with the true
    position the sim driver knows and the reference it used), from the trajectory's restart
    on; ``metrics`` are of the true position, with the loop's timing beside them. ``joint``:
    that joint of a loop of several (its ``<joint>.<field>`` columns)."""
    from piezo_control.analysis.samples import following, joint_columns
    from piezo_control.realtime.handover import DRIVER_ERROR, HOLD, NO_SAMPLE, SAFE_STATE
    if not c.samples:
        raise GraphError(f"axis '{axis.ns or '/'}': no ~/samples of the real-time loop "
                         f"collected ({c.counts()})")
    col = joint_columns(c.sample_names, joint)
    if "x" not in col:
        raise GraphError(f"axis '{axis.ns or '/'}': no joint {joint!r} in ~/samples "
                         f"({c.sample_names})")
    rows = np.concatenate(c.samples)
    t_ns = rows[:, col["sec"]].astype(np.int64) * 1_000_000_000 + \
        rows[:, col["nanosec"]].astype(np.int64)
    start = min((k for k in c.setpoint if k >= c.restart_ns), default=None)
    # and from the first row the controller followed a reference (the restarted trajectory
    # reaches it ticks after its start; a controller that had none holds x_d 0 until then)
    keep = following(rows, col, start if start is not None else int(t_ns[-1]) + 1)
    if not keep.any():
        raise GraphError(f"axis '{axis.ns or '/'}': no sample after the trajectory's start")
    rows, t_ns = rows[keep], t_ns[keep]
    flags = rows[:, col["flags"]].astype(np.int64)
    ticks = rows
    # a tick without a new sample (the driver's instant did not advance, or it failed) is
    # counted, not a sample
    sampled = (flags & (NO_SAMPLE | DRIVER_ERROR)) == 0
    rows, t_ns, flags = rows[sampled], t_ns[sampled], flags[sampled]
    t = (t_ns - t_ns[0]) * 1e-9
    v = rows[:, col["v_in"]]
    g = cfg.gains
    xd, xdd, xddd = rows[:, col["x_d"]], rows[:, col["x_d_dot"]], rows[:, col["x_d_ddot"]]
    m = tracking_metrics(t, rows[:, col["x_true"]], xd, xdd, xddd, voltage=v,
                         saturated=(v >= g.v_max) | (v <= g.v_min))
    m["x_source"] = "ground_truth"
    m.update(loop_timing(ticks, col, t_ns, cfg))
    m["ticks_without_sample"] = int(len(ticks) - len(rows))
    m["safe_state_samples"] = int(np.count_nonzero(flags & SAFE_STATE))
    m["hold_samples"] = int(np.count_nonzero(flags & HOLD))
    nan = np.full(len(t), math.nan)
    return AxisResult(axis.ns or "/", t_ns, t, rows[:, col["x_true"]], nan,
                      rows[:, col["x"]], xd, xdd, xddd, v, m,
                      dict(c.counts(), samples=len(rows)), joint=joint)


def loop_timing(rows, col: dict, t_ns, cfg: Config) -> dict:
    """Tick lateness percentiles, late ticks and the share of the grid sampled, of loop rows."""
    period = round(1e9 / cfg.stage.fs)
    late = rows[:, col["late_us"]]
    work = rows[:, col["work_us"]]
    span = int(t_ns[-1] - t_ns[0]) // period + 1
    return {
        "ticks": int(len(rows)),         # t_ns: the instants of the ticks that had a sample
        "grid_sampled": len(np.unique(t_ns)) / span,
        "late_p50_us": float(np.percentile(late, 50)),
        "late_p99_us": float(np.percentile(late, 99)),
        "late_p999_us": float(np.percentile(late, 99.9)),
        "late_max_us": float(late.max()),
        "late_over_period": float(np.mean(late > period / 1000.0)),
        "work_p50_us": float(np.percentile(work, 50)),
        "work_p99_us": float(np.percentile(work, 99)),
    }

"""The long-run constraint of the gain search: an adaptation that drifts.

One cycle of the paper pattern can hide an adaptation that drifts: the tuned law of one search
tracked its first cycle well and reached several times that error after a minute of real time.
So a candidate also runs the pattern :data:`DRIFT_CYCLES` times (:func:`repeated`), and
:func:`cycle_errors` compares its last cycle with its first: the RMS error in motion within
:data:`DRIFT_RATIO` of the first's, the last cycle's steady error within the tuner's
``STEADY_MAX_M``. Used by :class:`~piezo_control.identification.tuning.Tuner` and
``bench.tune``. No rclpy.
"""

from __future__ import annotations

import math

import numpy as np

from piezo_control.core.metrics import windows_from_setpoints
from piezo_control.core.trajectory import Trajectory

STEADY_MAX_M = 0.1e-6     # the tuner's steady-error constraint, here and for every run
#: the pattern repeated this often (lockstep): a real-time run repeats it a hundred times a
#: minute, and an adaptation that drifts shows in 20 cycles (the last cycle's RMS in motion:
#: the paper's gains 1.065x the first's, a set tuned without this constraint 2.7x)
DRIFT_CYCLES = 20
DRIFT_RATIO = 1.1


def repeated(trajectory: Trajectory, cycles: int) -> Trajectory:
    """``trajectory`` (one cycle) repeated ``cycles`` times."""
    tr = trajectory
    return Trajectory.from_waypoints(tr.waypoints, tr.move_durations, tr.dwells,
                                     tr.velocities, tr.accelerations, cycles=cycles,
                                     start_time=tr.start_time)


def cycle_errors(t, x, x_d, x_d_dot, x_d_ddot, trajectory: Trajectory) -> dict:
    """The first and the last cycle of a run over a repeated ``trajectory``: their RMS and max
    error in motion, the last one's steady error (``tracking_metrics``' windows over the whole
    run), and ``ok``: the long-run constraint (:data:`DRIFT_RATIO`, ``STEADY_MAX_M``) met."""
    t = np.asarray(t, dtype=float)
    e = np.abs(np.asarray(x, dtype=float) - np.asarray(x_d, dtype=float))
    motion, steady = windows_from_setpoints(t, x_d_dot, x_d_ddot)
    n = trajectory.cycles
    edges = [trajectory.start_time + c * trajectory.period for c in (0, 1, n - 1, n)]

    def part(mask, lo, hi):
        m = mask & (t >= lo) & (t < hi)
        return e[m] if m.any() else np.array([math.nan])
    first, last = part(motion, edges[0], edges[1]), part(motion, edges[2], edges[3] + 1.0)
    out = {"first_rms_m": float(np.sqrt(np.mean(first ** 2))),
           "last_rms_m": float(np.sqrt(np.mean(last ** 2))),
           "first_motion_m": float(np.max(first)), "last_motion_m": float(np.max(last)),
           "last_steady_m": float(np.max(part(steady, edges[2], edges[3] + 1.0)))}
    out["ok"] = bool(np.all(np.isfinite(e)) and out["last_rms_m"] <= DRIFT_RATIO
                     * out["first_rms_m"] and out["last_steady_m"] <= STEADY_MAX_M)
    return out


__all__ = ["DRIFT_CYCLES", "DRIFT_RATIO", "STEADY_MAX_M", "cycle_errors", "repeated"]

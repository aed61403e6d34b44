"""Tracking metrics with one definition, shared by the in-process runner and the bag analysis.

The paper's Section VII words "within 0.5 um during motion and less than 0.03 um at steady
state" are made precise once, from the setpoint samples alone, so a recorded bag and an
in-process run give the same windows: **motion** is every sample whose desired velocity or
acceleration is non-zero, a **dwell** a maximal run of samples with both zero, and **steady**
the second half (in time) of every dwell, including the initial hold. The error is position
minus desired position (the true position where the simulator provides it, else the measured
one). No ROS import.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

PAPER_MAX_ERROR_MOTION_M = 0.5e-6
PAPER_MAX_ERROR_STEADY_M = 0.03e-6

# A setpoint counts as "at rest" below these magnitudes (the quintic's own values are exactly 0
# in a dwell; the tolerance only absorbs float noise of a user's own trajectory).
_REST_V = 1e-12
_REST_A = 1e-9


def windows_from_setpoints(t: Sequence[float], x_d_dot: Sequence[float],
                           x_d_ddot: Sequence[float]) -> tuple:
    """Boolean masks ``(motion, steady)`` over the samples, as defined in the module docstring."""
    t = np.asarray(t, dtype=float)
    v = np.asarray(x_d_dot, dtype=float)
    a = np.asarray(x_d_ddot, dtype=float)
    if not (t.shape == v.shape == a.shape):
        raise ValueError("t, x_d_dot and x_d_ddot must have the same length")
    rest = (np.abs(v) <= _REST_V) & (np.abs(a) <= _REST_A)
    motion = ~rest
    steady = np.zeros_like(rest)
    n = len(t)
    i = 0
    while i < n:
        if not rest[i]:
            i += 1
            continue
        j = i
        while j < n and rest[j]:
            j += 1
        t_mid = 0.5 * (t[i] + t[j - 1])
        steady[i:j] = t[i:j] >= t_mid
        i = j
    return motion, steady


def tracking_metrics(t, x, x_d, x_d_dot, x_d_ddot, voltage=None, saturated=None) -> dict:
    """The metrics table of a run: max/RMS error in motion, max error at steady state, voltage.

    Keys: ``max_abs_error_motion_m``, ``rms_error_motion_m``, ``max_abs_error_steady_m``,
    ``rms_error_steady_m``, ``max_voltage_v``, ``min_voltage_v``, ``saturated_samples``,
    ``samples``, ``motion_samples``, ``steady_samples``, ``duration_s``. Empty windows give NaN
    (there is nothing to report), never a misleading zero.
    """
    t = np.asarray(t, dtype=float)
    e = np.asarray(x, dtype=float) - np.asarray(x_d, dtype=float)
    motion, steady = windows_from_setpoints(t, x_d_dot, x_d_ddot)

    def _max(mask):
        return float(np.max(np.abs(e[mask]))) if mask.any() else math.nan

    def _rms(mask):
        return float(np.sqrt(np.mean(e[mask] ** 2))) if mask.any() else math.nan

    out = {
        "max_abs_error_motion_m": _max(motion),
        "rms_error_motion_m": _rms(motion),
        "max_abs_error_steady_m": _max(steady),
        "rms_error_steady_m": _rms(steady),
        "samples": int(len(t)),
        "motion_samples": int(motion.sum()),
        "steady_samples": int(steady.sum()),
        "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
    }
    if voltage is not None:
        v = np.asarray(voltage, dtype=float)
        out["max_voltage_v"] = float(np.max(v)) if len(v) else math.nan
        out["min_voltage_v"] = float(np.min(v)) if len(v) else math.nan
    if saturated is not None:
        out["saturated_samples"] = int(np.count_nonzero(np.asarray(saturated)))
    return out


def meets_paper(m: dict) -> bool:
    """Whether a metrics dict meets Section VII (0.5 um in motion, 0.03 um at steady state)."""
    return (m["max_abs_error_motion_m"] <= PAPER_MAX_ERROR_MOTION_M
            and m["max_abs_error_steady_m"] <= PAPER_MAX_ERROR_STEADY_M)


def format_table(m: dict) -> str:
    """The metrics beside the paper's figures, as a small text table."""
    def um(v):
        return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v * 1e6:.4f}"

    rows = [
        ("max |error| during motion (um)", um(m.get("max_abs_error_motion_m")), "0.5"),
        ("RMS error during motion (um)", um(m.get("rms_error_motion_m")), "-"),
        ("max |error| at steady state (um)", um(m.get("max_abs_error_steady_m")), "0.03"),
        ("max voltage (V)", f"{m['max_voltage_v']:.2f}" if "max_voltage_v" in m else "n/a", "-"),
        ("saturated samples", str(m.get("saturated_samples", "n/a")), "0"),
        ("samples", str(m.get("samples")), "-"),
    ]
    w = max(len(r[0]) for r in rows)
    lines = [f"{'metric'.ljust(w)}  {'this run':>10}  {'paper':>6}",
             f"{'-' * w}  {'-' * 10}  {'-' * 6}"]
    lines += [f"{a.ljust(w)}  {b:>10}  {c:>6}" for a, b, c in rows]
    verdict = "meets" if meets_paper(m) else "does NOT meet"
    lines.append(f"-> {verdict} the paper's figures (Section VII)")
    return "\n".join(lines)

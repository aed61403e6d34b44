"""The host apart from the controller: the tracking error in the windows that follow the real-time
loop's late ticks, and outside them.

A tick that wakes more than a period after its deadline (a *late tick*, as the loop counts
them; the rows' ``late_us`` of ``~/samples``) left the stage on its held voltage for the
deadlines it slept through: what the error does then is the host's doing, and what it does
elsewhere the controller's. A sample is in the *host's window* when it is at or after a late
tick's stamp and less than ``window_s`` after it (:func:`after_late`): the late tick itself
and the next :data:`DEFAULT_WINDOW_S`. The default is how long the error of a stall lasts:
with the paper's gains and the tuned law, one tick 2.5 ms late at the trajectory's peak
velocity adds up to 2-3 um, and from 10 ms after it on less than 0.05 um, or 10 % of that
peak (``test/test_rt_health.py`` runs it under the ideal clock). :func:`host_metrics` gives,
in the motion and the steady windows of ``core.metrics``, the error's max and RMS inside the
host's windows and outside them, the samples inside and the share of the squared error they
hold. No ROS import.
"""

from __future__ import annotations

import math

import numpy as np

from piezo_control.core.metrics import windows_from_setpoints

DEFAULT_WINDOW_S = 0.010


def after_late(t_ns, late_ns, window_s: float = DEFAULT_WINDOW_S) -> np.ndarray:
    """Per sample, whether it lies in the window ``[late, late + window_s)`` of a late tick
    (``late_ns``: the late ticks' stamps, sorted)."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    late_ns = np.asarray(late_ns, dtype=np.int64)
    if not len(late_ns):
        return np.zeros(len(t_ns), dtype=bool)
    i = np.searchsorted(late_ns, t_ns, side="right") - 1    # the last late tick at or before
    since = t_ns - late_ns[np.maximum(i, 0)]
    return (i >= 0) & (since < int(round(window_s * 1e9)))


def host_metrics(t, t_ns, error, x_d_dot, x_d_ddot, late_ns,
                 window_s: float = DEFAULT_WINDOW_S) -> dict:
    """The error inside the host's windows and outside them (see the module docstring).

    Keys, for ``phase`` in motion and steady: ``max_abs_error_{phase}_host_m``,
    ``rms_error_{phase}_host_m`` (inside), ``max_abs_error_{phase}_controller_m``,
    ``rms_error_{phase}_controller_m`` (outside), ``host_samples_{phase}`` and
    ``host_share_of_squared_error_{phase}`` (NaN where a set is empty); ``late_ticks`` and
    ``host_window_s``."""
    e = np.abs(np.asarray(error, dtype=float))
    motion, steady = windows_from_setpoints(t, x_d_dot, x_d_ddot)
    host = after_late(t_ns, late_ns, window_s)
    out = {"late_ticks": int(len(late_ns)), "host_window_s": float(window_s)}
    for phase, mask in (("motion", motion), ("steady", steady)):
        inside, outside = mask & host, mask & ~host
        for who, m in (("host", inside), ("controller", outside)):
            out[f"max_abs_error_{phase}_{who}_m"] = float(e[m].max()) if m.any() else math.nan
            out[f"rms_error_{phase}_{who}_m"] = (float(np.sqrt(np.mean(e[m] ** 2))) if m.any()
                                                 else math.nan)
        out[f"host_samples_{phase}"] = int(inside.sum())
        total = float(np.sum(e[mask] ** 2))
        out[f"host_share_of_squared_error_{phase}"] = (float(np.sum(e[inside] ** 2)) / total
                                                      if total > 0 else math.nan)
    return out


def summary_lines(m: dict) -> list:
    """The host's and the controller's error as lines for ``analyze``'s output."""
    if "late_ticks" not in m:
        return []

    def um(v):
        return "n/a" if v is None or math.isnan(v) else f"{v * 1e6:.4f} um"

    def pct(v):
        return "n/a" if v is None or math.isnan(v) else f"{100 * v:.1f} %"

    w = m["host_window_s"] * 1e3
    lines = [f"host vs controller: {m['late_ticks']} ticks more than a period late; the host's "
             f"windows are each late tick and the {w:g} ms after it"]
    for phase in ("motion", "steady"):
        lines.append(
            f"  {phase}: {m[f'host_samples_{phase}']} samples in them, "
            f"{pct(m[f'host_share_of_squared_error_{phase}'])} of the squared error, max "
            f"{um(m[f'max_abs_error_{phase}_host_m'])}; outside (the controller's own): max "
            f"{um(m[f'max_abs_error_{phase}_controller_m'])}, RMS "
            f"{um(m[f'rms_error_{phase}_controller_m'])}")
    return lines


__all__ = ["DEFAULT_WINDOW_S", "after_late", "host_metrics", "summary_lines"]

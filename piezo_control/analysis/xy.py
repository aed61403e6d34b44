"""The XY path of a stage: two joints' desired against actual position, at the same instants.

:func:`xy_path` takes the :class:`~piezo_control.analysis.bag.BagData` of the X and the Y joint
(one bag of a several-joint loop: the same stamps; two bags of two controllers: Y interpolated
at X's stamps) and gives the path and its error, ``hypot(x - x_d, y - y_d)``, from
``start_ns`` on (default :func:`motion_start_ns`: where the first dwell ends, the settling on
the first point left out as the per-joint steady window leaves it out), to the end of both.
:func:`xy_figure` draws it (matplotlib's Agg backend, no pyplot). No ROS import.
"""

from __future__ import annotations

import numpy as np

from piezo_control.core.metrics import windows_from_setpoints

UM = 1e6


def motion_start_ns(datas) -> int:
    """The stamp of the first sample in the motion window (``windows_from_setpoints``) of any
    of ``datas``; the first sample's when none moves."""
    starts = []
    for d in datas:
        motion, _ = windows_from_setpoints(d.t, d.x_d_dot, d.x_d_ddot)
        if motion.any():
            starts.append(int(d.t_ns[np.argmax(motion)]))
    return min(starts) if starts else int(min(d.t_ns[0] for d in datas))


def xy_path(dx, dy, start_ns: int | None = None) -> dict:
    """The XY path of joints ``dx`` (X) and ``dy`` (Y) from ``start_ns`` on (see the module
    docstring): ``t_ns``, ``x_d``, ``y_d``, ``x``, ``y``, ``error`` (m, per sample) and its
    numbers ``samples``, ``max_xy_error_um``, ``rms_xy_error_um``, ``start_ns``."""
    if start_ns is None:
        start_ns = motion_start_ns([dx, dy])
    keep = (dx.t_ns >= start_ns) & (dx.t_ns <= dy.t_ns[-1])
    t = dx.t_ns[keep]
    xd, xa = dx.x_d[keep], dx.x[keep]
    if np.array_equal(dx.t_ns, dy.t_ns):    # one loop: the same samples
        yd, ya = dy.x_d[keep], dy.x[keep]
    else:   # another controller's clock: Y at X's instants
        tx, ty = t.astype(float), dy.t_ns.astype(float)
        yd, ya = np.interp(tx, ty, dy.x_d), np.interp(tx, ty, dy.x)
    err = np.hypot(xa - xd, ya - yd)
    return {"t_ns": t, "x_d": xd, "y_d": yd, "x": xa, "y": ya, "error": err,
            "samples": int(len(t)), "start_ns": int(start_ns),
            "max_xy_error_um": float(err.max() * UM) if len(err) else float("nan"),
            "rms_xy_error_um": (float(np.sqrt(np.mean(err ** 2))) * UM if len(err)
                                else float("nan"))}


def numbers(path: dict) -> dict:
    """The path's numbers (no arrays): for metrics.json and a summary."""
    return {k: path[k] for k in ("samples", "max_xy_error_um", "rms_xy_error_um", "start_ns")}


def xy_figure(path: dict, png: str, names=("x", "y")) -> None:
    """The XY path, desired against actual, as a PNG (its max and RMS error in the title)."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure  # no pyplot: no global state, no display

    fig = Figure(figsize=(5.5, 5.5), layout="constrained")
    ax = fig.subplots()
    ax.plot(path["x_d"] * UM, path["y_d"] * UM, "k--", lw=1.0, label="desired")
    ax.plot(path["x"] * UM, path["y"] * UM, "C0", lw=1.2, label="actual")
    ax.set_xlabel(f"{names[0]} (µm)")
    ax.set_ylabel(f"{names[1]} (µm)")
    ax.set_aspect("equal")
    ax.set_title(f"XY path: max |error| {path['max_xy_error_um']:.3f} µm, "
                 f"RMS {path['rms_xy_error_um']:.3f} µm")
    ax.legend(loc="center")
    fig.savefig(png, dpi=110)

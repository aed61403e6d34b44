"""The paper's Figs. 3-6 (Section VII) of a :class:`~piezo_control.analysis.bag.BagData`, with
matplotlib's Agg backend and no pyplot (no global state, no display). Every figure always has
the axes of :data:`FIGURE_AXES`; a signal the bag lacks is replaced by what it has or by a note.
"""

from __future__ import annotations

import numpy as np

from piezo_control.analysis.bag import BagData

PAPER_BOUNDARY_LAYER = 0.16  # Delta (m/s), Section VI

FIGURE_FILES = {
    "fig3": "fig3_desired_trajectory.png",
    "fig4": "fig4_position_velocity.png",
    "fig5": "fig5_sigma_error.png",
    "fig6": "fig6_control_input.png",
}
# Axes per figure (the tests count them): Fig. 3 position/velocity/acceleration; Fig. 4 position
# and velocity; Fig. 5 sigma and error; Fig. 6 control input and actual against desired.
FIGURE_AXES = {"fig3": 3, "fig4": 2, "fig5": 2, "fig6": 2}


UM, MM_S = 1e6, 1e3


def _note(ax, text):
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=9,
            color="0.35", wrap=True)


def _finite(t, y):
    """``(t, y)`` at the samples where ``y`` is finite: a thinned signal (NaN between its
    samples) is drawn through the samples it has, not as isolated dots."""
    keep = np.isfinite(y)
    return t[keep], y[keep]


def make_figures(data: BagData, *, boundary_layer: float = PAPER_BOUNDARY_LAYER,
                 host=None) -> dict:
    """The paper's Figs. 3-6 as matplotlib figures ``{"fig3": Figure, ...}`` (Agg backend).

    Every figure always has the axes listed in ``FIGURE_AXES``; a signal the bag lacks is
    replaced by what it has (true or desired velocity for the estimate) or by a note saying so.
    ``host``: per sample, whether it is in a window after a late tick of the real-time loop
    (``analysis.host.after_late``); Fig. 5 draws the error there in a colour of its own.
    """
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure  # no pyplot: no global state, no display

    t = data.t
    figs = {}

    # Fig. 3: desired motion trajectory.
    f = Figure(figsize=(7, 7), layout="constrained")
    ax = f.subplots(3, 1, sharex=True)
    ax[0].plot(t, data.x_d * UM)
    ax[0].set_ylabel("desired position (µm)")
    ax[1].plot(t, data.x_d_dot * MM_S)
    ax[1].set_ylabel("desired velocity (mm/s)")
    ax[2].plot(t, data.x_d_ddot)
    ax[2].set_ylabel("desired acceleration (m/s²)")
    ax[2].set_xlabel("time (s)")
    f.suptitle("Fig. 3  Desired motion trajectory")
    figs["fig3"] = f

    # Fig. 4: actual positions and estimated velocities.
    f = Figure(figsize=(7, 6), layout="constrained")
    ax = f.subplots(2, 1, sharex=True)
    ax[0].plot(t, data.x_d * UM, "--", label="desired")
    label = "actual (true)" if data.x_source == "ground_truth" else "actual (measured)"
    ax[0].plot(t, data.x * UM, label=label)
    ax[0].set_ylabel("position (µm)")
    ax[0].legend(loc="best")
    ax[1].plot(t, data.x_d_dot * MM_S, "--", label="desired")
    if "x_dot_hat" in data.terms:
        ax[1].plot(*_finite(t, data.terms["x_dot_hat"] * MM_S), label="estimated")
    if data.x_dot_true is not None:
        ax[1].plot(*_finite(t, data.x_dot_true * MM_S), ":", label="true")
    if "x_dot_hat" not in data.terms:
        ax[1].set_title("no controller state in the bag: estimated velocity not available",
                        fontsize=9)
    ax[1].set_ylabel("velocity (mm/s)")
    ax[1].set_xlabel("time (s)")
    ax[1].legend(loc="best")
    f.suptitle("Fig. 4  Actual positions and estimated velocities")
    figs["fig4"] = f

    # Fig. 5: switching function sigma within +-Delta, and the position tracking error.
    f = Figure(figsize=(7, 6), layout="constrained")
    ax = f.subplots(2, 1, sharex=True)
    if "sigma" in data.terms:
        ax[0].plot(*_finite(t, data.terms["sigma"] * MM_S), label="σ")
        ax[0].axhline(boundary_layer * MM_S, color="r", ls="--", lw=1, label="±Δ")
        ax[0].axhline(-boundary_layer * MM_S, color="r", ls="--", lw=1)
        ax[0].legend(loc="best")
    else:
        _note(ax[0], "no controller state in the bag: σ not available")
    ax[0].set_ylabel("σ (mm/s)")
    ax[1].plot(t, data.error * UM, label="error")
    if host is not None and host.any():
        ax[1].plot(t, np.where(host, data.error, np.nan) * UM, color="tab:red", lw=1,
                   label="after a late tick (the host)")
        ax[1].legend(loc="best")
    for bound in (0.5, -0.5):
        ax[1].axhline(bound, color="0.6", ls=":", lw=1)
    ax[1].set_ylabel("position error (µm)")
    ax[1].set_xlabel("time (s)")
    f.suptitle(f"Fig. 5  Switching function (Δ = {boundary_layer:g} m/s) and position error")
    figs["fig5"] = f

    # Fig. 6: control input, and actual against desired position.
    f = Figure(figsize=(7, 7), layout="constrained")
    ax = f.subplots(2, 1)
    if data.voltage is not None:
        ax[0].plot(t, data.voltage)
    else:
        _note(ax[0], "no control input in the bag")
    ax[0].set_ylabel("control input (V)")
    ax[0].set_xlabel("time (s)")
    ax[1].plot(data.x_d * UM, data.x * UM, label=label)
    lo, hi = float(np.min(data.x_d)) * UM, float(np.max(data.x_d)) * UM
    ax[1].plot([lo, hi], [lo, hi], "k:", lw=1, label="ideal (actual = desired)")
    ax[1].set_xlabel("desired position (µm)")
    ax[1].set_ylabel("actual position (µm)")
    ax[1].legend(loc="best")
    f.suptitle("Fig. 6  Control input and actual against desired position")
    figs["fig6"] = f
    return figs



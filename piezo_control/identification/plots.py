"""The identification's two figures (PNG, matplotlib's Agg backend): the fitted response against
the measured one with the residual, and the identified hysteresis loop against the measured one
(position against the commanded voltage over the quasi-static loops at the excitation's start).
"""

from __future__ import annotations

import numpy as np


def loop_samples(v) -> int:
    """Samples of the quasi-static part: up to the first jump of the command (the staircase)."""
    dv = np.abs(np.diff(np.asarray(v, dtype=float)))
    moving = dv[dv > 0]
    if moving.size == 0:
        return len(v)
    jumps = np.nonzero(dv > 5.0 * np.median(moving))[0]
    return int(jumps[0]) + 1 if jumps.size else len(v)


def draw(fit, t, v, x, prefix: str) -> list:
    """Write ``<prefix>_response.png`` and ``<prefix>_loop.png``; return their paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, v, x = (np.asarray(a, dtype=float) for a in (t, v, x))
    xf = np.asarray(fit.x_fit, dtype=float)
    paths = [f"{prefix}_response.png", f"{prefix}_loop.png"]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True,
                                 gridspec_kw={"height_ratios": [3, 1]})
    a1.plot(t, x * 1e6, lw=0.8, label="measured")
    a1.plot(t, xf * 1e6, lw=0.8, ls="--", label="identified model (eq. 2 + Bouc-Wen)")
    a1.set_ylabel("x (um)")
    a1.legend(loc="best")
    a1.set_title(f"fit: residual RMS {fit.rms_residual_m * 1e9:.1f} nm")
    a2.plot(t, (x - xf) * 1e9, lw=0.6, color="k")
    a2.set_ylabel("residual (nm)")
    a2.set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)
    n = loop_samples(v)
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(v[:n], x[:n] * 1e6, lw=0.9, label="measured")
    ax.plot(v[:n], xf[:n] * 1e6, lw=0.9, ls="--", label="identified")
    ax.set_xlabel("commanded voltage (V)")
    ax.set_ylabel("x (um)")
    m = fit.model
    ax.set_title(f"hysteresis loop: a={m.a:.3g}, beta={m.beta:.3g}, gamma={m.gamma:.3g}")
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths


__all__ = ["draw", "loop_samples"]

"""Tracking on the paper scenario at the nominal stage (issue 6, item 1).

Every controller of ``bench.common.candidates`` runs the Fig. 3 trajectory on ``StageParams()``
(the stage ``config/paper.yaml`` describes) with the metrics of ``piezo_control.core.metrics``:
max and RMS |x - x_d| during motion (true position), max at steady state, max voltage,
saturated samples. The paper reports 0.5 um during motion and 0.03 um at steady state.
"""

from __future__ import annotations

from bench.common import evaluate
from piezo_sim.core.plant import StageParams

KEYS = ("max_abs_error_motion_m", "rms_error_motion_m", "max_abs_error_steady_m",
        "rms_error_steady_m", "max_voltage_v", "min_voltage_v", "saturated_samples",
        "stable", "samples", "steps_per_second")


def table(cands: list, stage: StageParams | None = None, log=None) -> dict:
    """{name: metrics} for every candidate on the nominal stage."""
    stage = stage or StageParams()
    out = {}
    for c in cands:
        m = evaluate(stage, c)
        out[c.name] = {k: m.get(k) for k in KEYS}
        out[c.name]["kind"] = c.kind
        if log:
            log(f"[tracking] {c.name}: max motion {m['max_abs_error_motion_m'] * 1e6:.4f} um, "
                f"steady {m['max_abs_error_steady_m'] * 1e6:.4f} um")
    return out

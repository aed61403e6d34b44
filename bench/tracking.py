"""Tracking on the paper scenario at the nominal stage: every controller of
``bench.common.candidates`` on the Fig. 3 trajectory and ``StageParams()`` (the stage of
``config/paper.yaml``), with the metrics of ``piezo_control.core.metrics`` (max and RMS error
during motion, max at steady state, voltages, saturated samples). BENCHMARKS.md, section 1.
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

"""Robustness sweep: the same fixed gains on N seeded random plants (:func:`random_plants`, each
parameter drawn uniformly within :data:`BOUNDS`: m, b, k and the hysteresis within +-50 % of
nominal, constant and stepped loads, two sinusoidal disturbances and a band-limited noise), the
paper's Fig. 3 trajectory, *stable* as ``bench.common.STABLE_RULE``. Statistics are over all
plants (an overflowed run counts as ``inf``), also split by the sign of m* = m - m_eq (the
proof needs m* > 0) and without the plants that need more than the amplifier's voltage
(:func:`required_voltage`). The results are in BENCHMARKS.md, section 2.
"""

from __future__ import annotations

import math
import time

import numpy as np

from bench.common import evaluate
from piezo_control.core.stability import check_stability
from piezo_sim.core.plant import StageParams

NOMINAL = StageParams()
TOP_M = 35e-6          # the trajectory's upper waypoint

# name: (low, high) of the uniform draw (relative factors for m, b, k, bw_a, bw_beta)
BOUNDS = {
    "m_factor": (0.5, 1.5), "b_factor": (0.5, 1.5), "k_factor": (0.5, 1.5),
    "bw_a_factor": (0.5, 1.5), "bw_beta_factor": (0.5, 1.5),
    "v_dc_v": (-5.0, 5.0), "f_e_v": (-5.0, 5.0), "f_e_step_v": (-5.0, 5.0),
    "f_e_step_time_s": (0.05, 0.55),
    "v_dn_amplitude_1_v": (0.0, 0.5), "v_dn_frequency_1_hz": (20.0, 200.0),
    "v_dn_amplitude_2_v": (0.0, 0.25), "v_dn_frequency_2_hz": (100.0, 500.0),
    "v_dn_noise_std_v": (0.0, 0.1),
}


def random_plants(n: int, seed: int = 6) -> list:
    """``n`` random StageParams (see the module docstring), reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        d = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in BOUNDS.items()}
        out.append(StageParams(
            m=NOMINAL.m * d["m_factor"], b=NOMINAL.b * d["b_factor"], k=NOMINAL.k * d["k_factor"],
            bw_a=NOMINAL.bw_a * d["bw_a_factor"], bw_beta=NOMINAL.bw_beta * d["bw_beta_factor"],
            v_dc=d["v_dc_v"], f_e=d["f_e_v"], f_e_step=d["f_e_step_v"],
            f_e_step_time=d["f_e_step_time_s"],
            v_dn_amplitudes=(d["v_dn_amplitude_1_v"], d["v_dn_amplitude_2_v"]),
            v_dn_frequencies_hz=(d["v_dn_frequency_1_hz"], d["v_dn_frequency_2_hz"]),
            v_dn_noise_std=d["v_dn_noise_std_v"], seed=1000 + i))
    return out


def required_voltage(p: StageParams) -> float:
    """Static stack voltage holding ``TOP_M`` on the rising branch, worst load:
    ``u = k x + h(u) + v_dc + max(f_e, f_e + f_e_step) + sum |A_i|`` with the Bouc-Wen rise
    from rest ``h(u) = (a/beta)(1 - exp(-beta u))`` (solved by fixed point)."""
    load = p.v_dc + max(p.f_e, p.f_e + p.f_e_step) + sum(abs(a) for a in p.v_dn_amplitudes)
    if p.hysteresis == "none" or p.bw_beta == 0.0:
        return p.k * TOP_M + load + (p.bw_a * p.k * TOP_M if p.bw_beta == 0.0 else 0.0)
    A = p.bw_a / p.bw_beta
    u = p.k * TOP_M + load
    for _ in range(100):
        u = p.k * TOP_M + load + A * (1.0 - math.exp(-p.bw_beta * max(u, 0.0)))
    return u


def _stats(values) -> dict:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"median": math.nan, "p95": math.nan, "max": math.nan, "n": 0}
    # inf (an overflowed run) is kept: the percentile is then inf if it reaches those runs
    return {"median": float(np.percentile(a, 50, method="inverted_cdf")),
            "p95": float(np.percentile(a, 95, method="inverted_cdf")),
            "max": float(np.max(a)), "n": int(a.size)}


def sweep(cands: list, n: int = 200, seed: int = 6, log=None) -> dict:
    """Run every candidate on the same ``n`` random plants; per-candidate statistics."""
    log = log or (lambda s: None)
    plants = random_plants(n, seed)
    v_req = [required_voltage(p) for p in plants]
    reachable = [v <= NOMINAL.amp_v_max for v in v_req]
    out = {"n": n, "seed": seed, "bounds": BOUNDS,
           "plants_beyond_amplifier": int(sum(not r for r in reachable)),
           "controllers": {}, "per_plant": {}}
    for c in cands:
        t0 = time.perf_counter()
        rows = [evaluate(p, c) for p in plants]
        stable = np.array([r["stable"] for r in rows])
        emot = [r["max_abs_error_motion_m"] for r in rows]
        estd = [r["max_abs_error_steady_m"] for r in rows]
        reach = np.array(reachable)
        entry = {
            "kind": c.kind,
            "share_stable": float(stable.mean()),
            "share_stable_reachable": float(stable[reach].mean()) if reach.any() else math.nan,
            "max_error_motion_m": _stats(emot),
            "max_error_steady_m": _stats(estd),
            "max_error_motion_reachable_m": _stats([e for e, r in zip(emot, reachable) if r]),
            "max_error_steady_reachable_m": _stats([e for e, r in zip(estd, reachable) if r]),
            "share_saturating": float(np.mean([r["saturated_samples"] != 0 for r in rows])),
            "overflowed": int(sum(r["error"] is not None for r in rows)),
            "seconds": time.perf_counter() - t0,
        }
        if c.kind == "law":
            g = c.gains
            mstar_pos = np.array([p.m - g.m_eq > 0.0 for p in plants])
            proof = np.array([check_stability(g, p.m, p.b, p.k).ok for p in plants])
            entry["m_eq"] = g.m_eq
            entry["share_m_star_negative"] = float((~mstar_pos).mean())
            entry["share_stable_m_star_positive"] = (float(stable[mstar_pos].mean())
                                                     if mstar_pos.any() else math.nan)
            entry["share_stable_m_star_negative"] = (float(stable[~mstar_pos].mean())
                                                     if (~mstar_pos).any() else math.nan)
            entry["share_proof_conditions_hold"] = float(proof.mean())
            entry["max_error_motion_m_star_positive_m"] = _stats(
                [e for e, ok in zip(emot, mstar_pos) if ok])
            entry["max_error_motion_m_star_negative_m"] = _stats(
                [e for e, ok in zip(emot, mstar_pos) if not ok])
        out["controllers"][c.name] = entry
        out["per_plant"][c.name] = {"stable": stable.tolist(), "max_error_motion_m": emot,
                                    "max_error_steady_m": estd}
        log(f"[robustness] {c.name}: stable {entry['share_stable']:.1%}, p95 max motion error "
            f"{entry['max_error_motion_m']['p95'] * 1e6:.3f} um ({entry['seconds']:.1f} s)")
    out["reachable"] = reachable
    out["required_voltage_v"] = v_req
    out["plants"] = [{"m": p.m, "b": p.b, "k": p.k, "bw_a": p.bw_a, "bw_beta": p.bw_beta,
                      "v_dc": p.v_dc, "f_e": p.f_e, "f_e_step": p.f_e_step}
                     for p in plants]
    return out


def plot(result: dict, path: str) -> None:
    """ECDFs of the max error during motion and of the steady error, one curve per controller."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    keys = (("max_error_motion_m", "max |error| during motion (um)", 0.5),
            ("max_error_steady_m", "max |error| at steady state (um)", 0.03))
    for ax, (key, label, paper) in zip(axes, keys):
        for name, rows in result["per_plant"].items():
            v = np.sort(np.asarray(rows[key], dtype=float) * 1e6)
            v = np.where(np.isfinite(v), v, 1e6)      # overflowed runs plotted at 1 m
            y = np.arange(1, len(v) + 1) / len(v)
            ax.step(v, y, where="post", label=name, lw=1.3)
        ax.axvline(paper, color="k", ls="--", lw=0.8)
        ax.text(paper, 0.02, f" paper {paper:g} um", fontsize=8)
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("share of plants <= x")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"{result['n']} random plants (seed {result['seed']}): m, b, k, hysteresis "
                 "+-50 %, random disturbances and loads; same gains", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

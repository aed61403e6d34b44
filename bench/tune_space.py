"""What bench.tune searches: the spaces, the start points, a point as gains and as the
controller's parameters, and the margin plants.

A point of a search is a flat dict of the space's names (``K_inv`` as ``K_inv0`` ..
``K_inv3``); :func:`to_gains` makes it the law's :class:`~piezo_control.core.law.Gains` or the
PID's :class:`~piezo_control.core.pid.PidGains`, :func:`overrides` the controller node's
parameters a tuned file holds. No rclpy.
"""

from __future__ import annotations

from dataclasses import replace

from piezo_control.core.law import Gains
from piezo_control.core.pid import PidGains
from piezo_control.identification.tuning import MARGIN_SCALE, round_sig
from piezo_sim.core.plant import StageParams

NOMINAL = StageParams()

# name: (low, high) searched on a log scale, or a tuple of choices (strings); the start point of
# each search is given below.
ESTIMATORS = ("backward_difference", "filtered_difference")
SPACES = {
    "law": {
        "k_p": (1e3, 1e7), "k_v": (1.0, 1e4), "k_s": (1.0, 1e4),
        "K_inv0": (1e2, 1e10), "K_inv1": (1e2, 1e12), "K_inv2": (1e2, 1e15),
        "K_inv3": (1e3, 1e8), "alpha": (1e-3, 1e-1), "boundary_layer": (1e-3, 1.0),
        "m_eq": (0.01, 0.104), "d": (1.0, 100.0),
        "velocity_estimator": ESTIMATORS, "velocity_cutoff_hz": (50.0, 1250.0),
    },
    "pid": {"p": (1e4, 1e7), "i": (1e7, 1e11), "d": (1.0, 1e4),
            "velocity_estimator": ESTIMATORS, "velocity_cutoff_hz": (50.0, 1250.0)},
    "pid_ff": {"p": (1e4, 1e7), "i": (1e7, 1e11), "d": (1.0, 1e4),
               "velocity_estimator": ESTIMATORS, "velocity_cutoff_hz": (50.0, 1250.0),
               "ff_velocity": (10.0, 1e4), "ff_acceleration": (1e-3, 1.0)},
}
SPACES["law_proof"] = SPACES["law"]
LAWS = ("law", "law_proof")   # the two tuned sets of the law (constraint 3: law_proof only)
_G = Gains()
START = {
    "law": {"k_p": _G.k_p, "k_v": _G.k_v, "k_s": _G.k_s, "K_inv0": _G.K_inv[0],
            "K_inv1": _G.K_inv[1], "K_inv2": _G.K_inv[2], "K_inv3": _G.K_inv[3],
            "alpha": _G.alpha, "boundary_layer": _G.boundary_layer, "m_eq": _G.m_eq,
            "d": _G.d, "velocity_estimator": _G.velocity_estimator,
            "velocity_cutoff_hz": _G.velocity_cutoff_hz},
    # a PID that holds on the busy host of the timing model (p 1e6, i 1e9, d 100 with a
    # filtered difference, the start before it, rings there)
    "pid": {"p": 5e5, "i": 1e9, "d": 3000.0, "velocity_estimator": "backward_difference",
            "velocity_cutoff_hz": 500.0},
    "pid_ff": {"p": 5e5, "i": 1e9, "d": 3000.0, "velocity_estimator": "backward_difference",
               "velocity_cutoff_hz": 500.0, "ff_velocity": 3000.0, "ff_acceleration": 0.1},
}
START["law_proof"] = START["law"]


def to_gains(which: str, x: dict):
    """The Gains / PidGains of a point of the search space."""
    if which in LAWS:
        eps_r = _G.epsilon_robust
        return Gains(k_p=x["k_p"], k_v=x["k_v"], k_s=x["k_s"],
                     K_inv=(x["K_inv0"], x["K_inv1"], x["K_inv2"], x["K_inv3"]),
                     alpha=x["alpha"], boundary_layer=x["boundary_layer"], m_eq=x["m_eq"],
                     d=x["d"], delta_v_hd=max(0.0, x["d"] - eps_r),
                     velocity_estimator=x["velocity_estimator"],
                     velocity_cutoff_hz=x["velocity_cutoff_hz"])
    return PidGains(anti_windup="conditional", **x)


def margin_plants() -> list:
    """The 8 corners of the +-30 % (m, b, k) box around the nominal stage."""
    out = []
    for fm in (1 - MARGIN_SCALE, 1 + MARGIN_SCALE):
        for fb in (1 - MARGIN_SCALE, 1 + MARGIN_SCALE):
            for fk in (1 - MARGIN_SCALE, 1 + MARGIN_SCALE):
                out.append(replace(NOMINAL, m=NOMINAL.m * fm, b=NOMINAL.b * fb,
                                   k=NOMINAL.k * fk))
    return out


def overrides(which: str, x: dict) -> dict:
    """The controller-node parameters a result overrides (the content of the tuned YAML)."""
    if which in LAWS:
        g = to_gains(which, x)
        return {"k_p": g.k_p, "k_v": g.k_v, "K_inv": list(g.K_inv), "alpha": g.alpha,
                "m_eq": g.m_eq, "boundary_layer": g.boundary_layer,
                "delta_v_hd": g.delta_v_hd, "d": g.d, "k_s": g.k_s,
                "velocity_estimator": g.velocity_estimator,
                "velocity_cutoff_hz": g.velocity_cutoff_hz}
    out = {"controller_type": "pid"}
    g = to_gains(which, x)
    out.update({"pid_p": g.p, "pid_i": g.i, "pid_d": g.d, "pid_anti_windup": g.anti_windup,
                "pid_velocity_estimator": g.velocity_estimator,
                "pid_velocity_cutoff_hz": g.velocity_cutoff_hz})
    if which == "pid_ff":
        out.update({"pid_ff_velocity": g.ff_velocity, "pid_ff_acceleration": g.ff_acceleration})
    return out


__all__ = ["ESTIMATORS", "LAWS", "MARGIN_SCALE", "NOMINAL", "SPACES", "START", "margin_plants",
           "overrides", "round_sig", "to_gains"]

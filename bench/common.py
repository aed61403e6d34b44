"""Shared pieces of the benchmarks: the controllers under test (:class:`Candidate`, the stored
tuned sets, the ablations), the machine a run was on, and :func:`evaluate`, from which every
in-process number comes: one closed-loop run of ``piezo_sim.core.loop.run`` (the loop the
lockstep graph reproduces bit for bit) with the metrics of ``piezo_control.core.metrics`` and
the bench's definition of *stable* (:data:`STABLE_RULE`).
"""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
import sys
from dataclasses import dataclass, replace

import numpy as np
import yaml

from piezo_control.core.law import Gains, RobustAdaptiveController
from piezo_control.core.pid import Pid, PidGains, pid_gains_from
from piezo_control.core.schemas import CONTROLLER
from piezo_control.core.trajectory import Trajectory
from piezo_sim.core.loop import Config, run
from piezo_sim.core.plant import StageParams

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TUNED_LAW_YAML = os.path.join(REPO, "config", "tuned_law.yaml")
TUNED_LAW_PROOF_YAML = os.path.join(REPO, "config", "tuned_law_proof.yaml")
TUNED_LAW_PROOF = "tuned law within (32)/(34)"   # its name in the tables
TUNED_PID_YAML = os.path.join(REPO, "config", "tuned_pid.yaml")
TUNED_PID_FF_YAML = os.path.join(REPO, "bench", "tuned_pid_ff.yaml")
SECTION = "/**/robust_adaptive_controller"

# --- the definition of "stable" used everywhere in the bench ---------------------------------
SAT_SHARE_MAX = 0.01        # at most 1 % of the samples with the output at a limit
FINAL_WINDOW_S = 0.05       # the last 50 ms of the run (inside the final 0.2 s dwell) ...
FINAL_ERROR_MAX_M = 1e-6    # ... must have |x - x_d| <= 1 um
STABLE_RULE = (f"the run finishes with finite outputs (the controller raised no overflow), at "
               f"most {SAT_SHARE_MAX:.0%} of the samples have the output at a limit, and "
               f"|x - x_d| <= {FINAL_ERROR_MAX_M * 1e6:g} um over the last "
               f"{FINAL_WINDOW_S * 1e3:g} ms (in the final dwell)")


@dataclass(frozen=True)
class Candidate:
    """A controller under test: a name and a factory of fresh controller objects."""
    name: str
    kind: str                    # "law" or "pid"
    gains: object                # Gains or PidGains

    def make(self):
        return (RobustAdaptiveController(self.gains) if self.kind == "law"
                else Pid(self.gains))


def evaluate(stage: StageParams, candidate: Candidate, trajectory: Trajectory | None = None,
             steps: int | None = None) -> dict:
    """One closed-loop run; the tracking metrics plus ``stable``, ``final_error_m``,
    ``saturated_share`` and ``error`` (an exception text, if the controller overflowed)."""
    traj = trajectory if trajectory is not None else Trajectory.paper()
    cfg = Config(stage=stage, gains=Gains(), trajectory=traj)
    try:
        r = run(cfg, steps=steps, controller=candidate.make())
    except ValueError as exc:    # the controller refused a sample (numerical overflow)
        return {"stable": False, "error": str(exc)[:200],
                "max_abs_error_motion_m": math.inf, "rms_error_motion_m": math.inf,
                "max_abs_error_steady_m": math.inf, "final_error_m": math.inf,
                "saturated_share": 1.0, "max_voltage_v": math.nan, "saturated_samples": -1}
    m = dict(r.metrics)
    e = np.abs(r.x_true - r.x_d)
    n_final = max(1, int(round(FINAL_WINDOW_S * stage.fs)))
    m["final_error_m"] = float(np.max(e[-n_final:]))
    m["saturated_share"] = m["saturated_samples"] / max(1, m["samples"])
    finite = bool(np.all(np.isfinite(r.v_in)) and np.all(np.isfinite(r.x_true)))
    m["stable"] = bool(finite and m["saturated_share"] <= SAT_SHARE_MAX
                       and m["final_error_m"] <= FINAL_ERROR_MAX_M)
    m["error"] = None
    return m


# --- the controllers -------------------------------------------------------------------------

def _section(path: str) -> dict:
    with open(path, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh) or {}
    return dict((doc.get(SECTION) or {}).get("ros__parameters") or {})


def load_tuned_law(path: str = TUNED_LAW_YAML) -> Gains:
    """The tuned law's Gains from its parameter file (validated by the CONTROLLER schema)."""
    values = CONTROLLER.validate(_section(path))
    from piezo_control.core.schemas import gains_from
    return gains_from(values)


def load_tuned_pid(path: str = TUNED_PID_YAML) -> PidGains:
    """The tuned PID's gains from its parameter file (``pid_*`` names, ``controller_type``)."""
    values = _section(path)
    values.pop("controller_type", None)
    return pid_gains_from(values)


def ablations(base: Gains, label: str = "paper") -> list:
    """The paper's law with one part removed at a time: adaptation, robust term, boundary layer."""
    return [
        Candidate(f"{label} law, adaptation off (K^-1 = 0)", "law",
                  replace(base, adaptation=False)),
        Candidate(f"{label} law, robust term off (d = 0)", "law", replace(base, robust=False)),
        Candidate(f"{label} law, sign switching (eq. 18)", "law", replace(base, switching="sign")),
    ]


def candidates(tuned_law: Gains | None, tuned_pid: PidGains | None,
               tuned_pid_ff: PidGains | None = None,
               tuned_law_proof: Gains | None = None) -> list:
    """Every controller of the tracking table, in table order."""
    out = [Candidate("paper law (Section VI gains)", "law", Gains())]
    if tuned_law is not None:
        out.append(Candidate("tuned law", "law", tuned_law))
    if tuned_law_proof is not None:
        out.append(Candidate(TUNED_LAW_PROOF, "law", tuned_law_proof))
    if tuned_pid is not None:
        out.append(Candidate("tuned PID", "pid", tuned_pid))
    if tuned_pid_ff is not None:
        out.append(Candidate("tuned PID + velocity/acceleration feed-forward", "pid",
                             tuned_pid_ff))
    out += ablations(Gains(), "paper")
    return out


# --- the machine -----------------------------------------------------------------------------

def machine() -> dict:
    """Cores, CPU model, Python, numpy, rclpy (if importable) and the date, for every report."""
    cpu = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        from importlib.metadata import version
        rclpy_v = version("rclpy")
    except Exception:  # noqa: BLE001 - any failure means "not available"
        rclpy_v = None
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "cores": os.cpu_count(),
        "cpu": cpu,
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "numpy": np.__version__,
        "rclpy": rclpy_v,
        "platform": platform.platform(),
        "load_average_at_start": load,
    }


def um(v, digits: int = 3) -> str:
    """Metres as micrometres for a table ('inf'/'n/a' kept readable)."""
    if v is None:
        return "n/a"
    if isinstance(v, float) and math.isnan(v):
        return "n/a"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return f"{v * 1e6:.{digits}f}"


def jsonable(obj):
    """JSON-safe, as the benches write their results: inf/nan as strings, tuples as lists,
    numpy scalars as numbers (``bench.report`` reads them back)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return obj


def write_results(res: dict, json_path: str, md_path: str, markdown) -> str:
    """A bench's result as its JSON (:func:`jsonable`) and its Markdown (``markdown(res)``,
    which ``bench.report`` renders again from the JSON); the Markdown, printed and returned."""
    with open(json_path, "w", encoding="utf-8") as fh:
        json.dump(jsonable(res), fh, indent=1)
        fh.write("\n")
    text = markdown(res)
    with open(md_path, "w", encoding="utf-8") as fh:
        fh.write(text)
    print(text)
    return text

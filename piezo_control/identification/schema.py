"""The ``identify`` node's parameters: one :class:`~piezo_control.core.params.Schema`, the single
source of their names, defaults, ranges and descriptions. Building it checks the excitation
against the safe range (:func:`piezo_control.identification.excitation.design`) of every joint,
so a refused excitation is a parameter error before the node publishes anything. The travel
limits are the controller's parameters, same names and meaning (``position_min``,
``position_max``, per joint ``limits.<joint>.*``), as are ``joints`` (several: identified one
after another through one stage driver, which they need) and the real-time loop's. No ROS
import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

from piezo_control.core.params import JointMap, Param, ParamError, Schema
from piezo_control.core.schemas import CONTROLLER, LIMIT_NAMES, loop_params, realtime_params
from piezo_control.identification.excitation import (Design, ExcitationError, Limits, check,
                                                     design)
from piezo_control.realtime import timing

NODE_NAME = "identify"


@dataclass(frozen=True)
class IdentifyConfig:
    """The identify node's validated settings (built by :data:`IDENTIFY`). ``limits``: the
    first joint's (the one joint's); ``joint_limits``: every joint's, in ``joints`` order."""

    joint_name: str
    fs: float
    limits: Limits
    design: Design
    excitation: np.ndarray
    tau: float
    output: str
    params_file: str
    figures: str
    source: str
    n_random: int
    n_starts: int
    start_timeout: float
    sample_timeout: float
    joints: tuple = ()
    joint_limits: tuple = ()
    stage_driver: str = ""
    timing_model: Any = timing.DEFAULT


def _named(cls, values: Mapping[str, Any]) -> dict:
    """The values of the parameters named as fields of the dataclass ``cls``."""
    return {f.name: values[f.name] for f in fields(cls) if f.name in values}


def joint_limits(values: Mapping[str, Any], joint: str) -> Limits:
    """The excitation's safe range for ``joint``: its travel limits as the displacement's."""
    vj = IDENTIFY.values_for(values, joint)
    return Limits(x_min=vj["position_min"], x_max=vj["position_max"], **_named(Limits, vj))


def _build(values: Mapping[str, Any]) -> IdentifyConfig:
    joints = IDENTIFY.joints(values)
    many = len(joints) > 1
    if many and not values["stage_driver"]:
        raise ParamError("joints", list(joints), "several joints are identified through one "
                         "stage driver: set stage_driver (over topics identify drives one joint)")
    try:
        limits = tuple(joint_limits(values, j) for j in joints)
        d = Design(**_named(Design, values))   # fields without a parameter keep their default
        v = None
        for j, lim in zip(joints, limits):
            what = (f"the travel limits of joint {j!r} (limits.{j}.position_min..position_max)"
                    if many else "the travel limits (position_min..position_max)")
            if v is None:
                v = design(d, values["fs"], lim, rest=True, what=what)
            else:
                check(v, lim, d.v_rest, what)
    except ExcitationError as exc:
        raise ParamError("v_lo/v_hi", (values["v_lo"], values["v_hi"]), str(exc)) from None
    try:
        host = timing.named(values["timing_model"])
    except ValueError as exc:
        raise ParamError("timing_model", values["timing_model"], str(exc)) from None
    bw = values["amplifier_bandwidth_hz"]
    tau = 0.0 if bw == 0.0 else 1.0 / (2.0 * math.pi * bw)
    return IdentifyConfig(joints[0], values["fs"], limits[0], d, v, tau,
                          values["output"], values["params_file"], values["figures"],
                          values["source"], values["n_random"], values["n_starts"],
                          values["start_timeout"],
                          values["sample_timeout"], joints, limits, values["stage_driver"],
                          host)


_D, _L = Design(), Limits()   # the excitation's parameter defaults are theirs
_C = CONTROLLER.by_name       # the travel limits' are the controller's
# the real-time loop's parameters, the controller's (same names, same meaning)
_LOOP = {p.name: p for p in loop_params() + realtime_params(loop=True)}
LOOP_PARAMS = ("stage_driver", "thread_priority", "cpu_affinity", "lock_memory",
               "spin_before_deadline")

IDENTIFY = Schema(NODE_NAME, [
    Param("joint_name", "piezo", "the position message's joint", read_only=True),
    Param("fs", 2500.0, "the stage's sample rate (one command answers each position sample)",
          unit="Hz", low=1.0, high=1e6, low_open=True, read_only=True),
    Param("v_min", _L.v_min, "lowest voltage the excitation may command", unit="V",
          low=-1000.0, high=1000.0, read_only=True),
    Param("v_max", _L.v_max, "highest voltage the excitation may command", unit="V",
          low=-1000.0, high=1000.0, read_only=True),
    Param("joints", (), "the joints to identify, as the controller's joints (empty: the one "
          "joint joint_name); several: one after another through the one stage driver "
          "(stage_driver, its channels), the others held at v_rest, into one params file",
          type="str[]", read_only=True),
    Param("position_min", _C["position_min"].default, "the controller's travel limit, lower "
          "end: the excitation's predicted displacement may not go below it (nor below the "
          "rest's own prediction, v_rest)", unit="m", low=-1.0, high=1.0, read_only=True),
    Param("position_max", _C["position_max"].default, "the controller's travel limit, upper "
          "end: the excitation's predicted displacement may not go above it (nor above the "
          "rest's)", unit="m", low=-1.0, high=1.0, read_only=True),
    Param("gain_min", _L.gain_min, "lowest static gain the stage can have (for the predicted "
          "range)", unit="m/V", low=0.0, high=1.0, read_only=True),
    Param("gain_max", _L.gain_max, "highest static gain the stage can have (for the predicted "
          "range)", unit="m/V", low=0.0, high=1.0, low_open=True, read_only=True),
    Param("offset_max", _L.offset_max, "largest |v_dc + f_e| / k of the stage", unit="m", low=0.0,
          high=1.0, read_only=True),
    Param("v_lo", _D.v_lo, "the excitation's lower voltage", unit="V", low=-1000.0, high=1000.0,
          read_only=True),
    Param("v_hi", _D.v_hi, "the excitation's upper voltage", unit="V", low=-1000.0, high=1000.0,
          read_only=True),
    Param("v_rest", _D.v_rest, "voltage before and after the excitation", unit="V", low=-1000.0,
          high=1000.0, read_only=True),
    Param("loop_hz", _D.loop_hz, "frequency of the quasi-static hysteresis loops", unit="Hz",
          low=0.01, high=1000.0, read_only=True),
    Param("loops", _D.loops, "full-amplitude loops (then one of half, one of quarter amplitude)",
          low=1, high=100, read_only=True),
    Param("step_hold_s", _D.step_hold_s, "hold of each step of the staircase", unit="s", low=0.001,
          high=10.0, read_only=True),
    Param("chirp_f1_hz", _D.chirp_f1_hz, f"end frequency of the chirp (from "
          f"{_D.chirp_f0_hz:g} Hz; at most fs/2)", unit="Hz", low=3.0, high=1e5, read_only=True),
    Param("chirp_s", _D.chirp_s, "duration of the chirp", unit="s", low=0.01, high=100.0,
          read_only=True),
    Param("binary_s", _D.binary_s, "duration of the random binary sequence between v_lo and "
          "v_hi after the chirp (0: none)", unit="s", low=0.0, high=100.0, read_only=True),
    Param("binary_hold", _D.binary_hold, "samples each value of the random binary sequence is held",
          low=1, high=1000, read_only=True),
    Param("amplifier_bandwidth_hz", 5000.0, "the amplifier's -3 dB bandwidth (datasheet; a "
          "known first-order lag, not identified; 0: ideal)", unit="Hz", low=0.0, high=1e7,
          read_only=True),
    Param("output", "", "bag folder to create (must not exist; several joints: a folder of "
          "one bag per joint, <output>/<joint>); empty: identify_YYYY_MM_DD-HH_MM_SS in the "
          "working directory", read_only=True),
    Param("params_file", "identified.yaml", "the controller parameter YAML to write (several "
          "joints: one file, every joint's values)", read_only=True),
    Param("figures", "identified", "prefix of the two PNGs (<prefix>_response.png, "
          "<prefix>_loop.png; several joints: <prefix>_<joint>_...); empty: none",
          read_only=True),
    Param("source", "the stage", "the stage's name, for the YAML's header", read_only=True),
    Param("n_random", 30, "random candidates of the gain search, drawn around the bench's "
          "(32)/(34) set (the bench's tune: 1500 over its whole box)",
          low=0, high=100000, read_only=True),
    Param("n_starts", 2, "best candidates the coordinate search of the gains starts from (more: "
          "a better optimum, at the CPU of a search each; 0: no coordinate search, the best "
          "feasible candidate as it is)", low=0, high=100, read_only=True),
    Param("timing_model", "busy", "the host the gains are judged on besides lockstep: busy "
          "(a busy 2-core VM, piezo_control.realtime.timing.DEFAULT), quiet, none (lockstep "
          "only) or a JSON/YAML file of your PC's lateness figures (a preflight's or "
          "bench.realtime's: late_p50_us, late_p99_us, ...)", read_only=True),
    Param("start_timeout", 30.0, "the longest wait for the stage's first position sample",
          unit="s", low=0.1, high=3600.0, read_only=True),
    Param("sample_timeout", 5.0, "the longest gap between position samples during the run",
          unit="s", low=0.01, high=3600.0, read_only=True),
    *(_LOOP[n] for n in LOOP_PARAMS),
    Param("safe_ramp_rate", CONTROLLER.by_name["safe_ramp_rate"].default, "stage_driver: slew "
          "limit of the ramp to v_rest when the excitation ends early (a driver error, no "
          "samples for sample_timeout, a stop signal)", unit="V/s", low=0.0, low_open=True,
          read_only=True),
], _build, description="identifies a stage open loop and writes controller parameters",
    maps=(JointMap("limits", LIMIT_NAMES, "the travel limits of one joint (the controller's)"),))


__all__ = ["IDENTIFY", "IdentifyConfig", "LOOP_PARAMS", "NODE_NAME", "joint_limits"]

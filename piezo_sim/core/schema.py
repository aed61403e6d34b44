"""The parameter schema of the simulated stage node (see ``piezo_control/core/params.py``).

Every field of :class:`piezo_sim.core.plant.StageParams` is a parameter, with its default taken from
the dataclass (so it is written once); the table below only adds the description, unit and range.
A field without an entry here fails at import, so the schema cannot silently fall behind.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from piezo_control.core.params import JointMap, Param, ParamError, Schema
from piezo_control.core.rules import NONNEGATIVE, POSITIVE
from piezo_control.core.schemas import common_params, joints_param, realtime_params
from piezo_sim.core.plant import StageParams

_POS = POSITIVE
_NONNEG = NONNEGATIVE

# name: (description, unit, rules, read_only)
_DOCS = {
    "fs": None,  # shared with the other nodes: see common_params()
    "m": ("effective mass of eq. 2 (volt units)", "V s^2/m", _POS, False),
    "b": ("effective damping of eq. 2", "V s/m", _NONNEG, False),
    "k": ("effective stiffness of eq. 2 (45 um at 100 V with the hysteresis share)", "V/m",
          _POS, False),
    "hysteresis": ("hysteresis model driven by the stack voltage", "", {}, True),
    "bw_a": ("Bouc-Wen a (dimensionless), h_dot = a u_dot - beta |u_dot| h - gamma u_dot |h|", "",
             {}, False),
    "bw_beta": ("Bouc-Wen beta", "1/V", {}, False),
    "bw_gamma": ("Bouc-Wen gamma", "1/V", {}, False),
    "v_dc": ("constant disturbance v_dc of eq. 2", "V", {}, False),
    "v_dn_amplitudes": ("amplitudes of the sinusoids of the time-varying disturbance v_dn", "V",
                        {}, False),
    "v_dn_frequencies_hz": ("frequencies of those sinusoids", "Hz", _NONNEG, False),
    "v_dn_noise_std": ("standard deviation of the band-limited noise in v_dn", "V", _NONNEG,
                       False),
    "v_dn_noise_cutoff_hz": ("cut-off of that noise's first-order filter", "Hz", _POS, False),
    "f_e": ("constant external load f_e of eq. 2", "V", {}, False),
    "f_e_step": ("load step added at f_e_step_time", "V", {}, False),
    "f_e_step_time": ("time of the load step", "s", _NONNEG, False),
    "amp_v_min": ("amplifier lower output limit", "V", {}, True),
    "amp_v_max": ("amplifier upper output limit", "V", {}, True),
    "amp_bandwidth_hz": ("amplifier first-order bandwidth", "Hz", _POS, True),
    "dac_bits": ("D/A resolution over the amplifier range", "bit", dict(low=1, high=32), True),
    "sensor_min": ("sensor range, lower end", "m", {}, True),
    "sensor_max": ("sensor range, upper end", "m", {}, True),
    "adc_bits": ("A/D resolution over the sensor range", "bit", dict(low=1, high=32), True),
    "sensor_noise_std": ("strain-gauge noise (Gaussian, seeded)", "m", _NONNEG, False),
    "seed": ("seed of the disturbance and sensor noise", "", dict(low=0, high=2**31 - 1), True),
    "x0": ("initial position, at rest", "m", {}, True),
}

_FIELDS = [f for f in dataclasses.fields(StageParams)]
_missing = [f.name for f in _FIELDS if f.name not in _DOCS]
if _missing:  # pragma: no cover - a developer error, caught by the test suite at import
    raise RuntimeError(f"piezo_sim.core.schema: StageParams fields without documentation: {_missing}")

STAGE_NAMES = tuple(f.name for f in _FIELDS)
_DEFAULT_STAGE = StageParams()


def _stage_params() -> list:
    out = []
    for f in _FIELDS:
        doc = _DOCS[f.name]
        if doc is None:
            continue
        description, unit, rules, read_only = doc
        default = getattr(_DEFAULT_STAGE, f.name)
        if isinstance(default, list):
            default = tuple(default)
        out.append(Param(f.name, default, description, unit, read_only=read_only, **rules))
    return out


def stage_from(values: Mapping[str, Any]) -> StageParams:
    """Build ``StageParams`` from a dict holding (at least) every stage parameter."""
    return StageParams(**{name: values[name] for name in STAGE_NAMES})


AXIS_NAMES = tuple(n for n in STAGE_NAMES if n != "fs")    # what may differ between axes


def _build_plant(values: Mapping[str, Any]) -> StageParams:
    joints = PLANT.joints(values)
    n = len(joints)
    c = values["coupling"]
    if c and len(c) != n * n:
        raise ParamError("coupling", list(c), f"must have {n} x {n} = {n * n} elements (one "
                         f"row per joint of joints {list(joints)}), or none")
    if any(c[i * n + i] != 0.0 for i in range(n)) if c else False:
        raise ParamError("coupling", list(c), "its diagonal must be 0 (an axis's own "
                         "displacement is not cross-talk)")
    out = [stage_from(PLANT.values_for(values, j)) for j in joints]
    return out[0]


PLANT = Schema(
    "piezo_plant",
    common_params() + _stage_params() + [
        Param("lockstep", False, "advance one sample only when the command answering the "
              "previous one has arrived, and publish /clock (use with use_sim_time)",
              read_only=True),
        Param("lockstep_wait_for", "", "lockstep: before sample 0, also wait until this "
              "latched std_msgs/Bool topic reads true (a relative name resolves in the plant's "
              "namespace: recorder/ready is the ~/ready of a recorder beside it), so that an "
              "observer started with the loop has every sample from the first; empty: wait "
              "for the loop only", read_only=True),
        Param("lockstep_timeout", 2.0, "lockstep: report an ERROR on /diagnostics when no "
              "command arrived for this long (wall time), and keep waiting", "s", **_POS,
              high=3600.0),
        Param("command_delay_samples", 0.0, "lockstep and in process: the command computed "
              "from sample k takes effect this many sample periods after t_k (0: from t_k on; "
              "1: from t_(k+1) on; fractions switch inside the interval, as a real-time "
              "command does when it arrives), to predict real-time accuracy; real time "
              "applies each command at its arrival instead", "samples",
              low=0.0, high=2.0, read_only=True),
        Param("steps", 0, "stop after this many samples (0 = run forever)", low=0,
              high=2**62, read_only=True),
        Param("exit_when_done", False, "steps > 0: end the process once the steps are done "
              "(ros2 launch then shuts the loop down); false: stay up, ~/done true",
              read_only=True),
        Param("command_timeout", 0.5, "real time: after command_timeout * fs samples "
              "published with no command since, the plant ramps its voltage to safe_voltage (a "
              "dead controller must not hold the stage at a stale voltage); counted in samples "
              "the plant published, so a stall of the plant itself does not count", "s", **_POS,
              high=60.0),
        Param("safe_voltage", 0.0, "voltage the plant ramps to on a command timeout", "V",
              low=-20.0, high=120.0),
        Param("safe_ramp_rate", 1000.0, "slew rate of that ramp", "V/s", **_POS),
        Param("ground_truth_publish_rate", 50.0, "real time: rate of ~/ground_truth, every "
              "round(fs/rate)-th sample (the analysis then takes the error of the measured "
              "position, published at every sample); >= fs: every sample. Lockstep always "
              "publishes every sample", "Hz", **_POS, read_only=True),
        Param("course_horizon", 0.0, "the sim driver: > 0 makes its D/A a buffered, "
              "hardware-timed output that follows the loop's course (write_course: the "
              "voltage and its rate) for up to this long after each write, so a stalled loop "
              "leaves the stage on its course instead of on its last voltage; 0: each command "
              "is held, as on an on-demand or hardware-timed single-point DAQ", "s",
              low=0.0, high=1.0, read_only=True),
        joints_param("of the simulated stage, one axis each (the sim driver's channels)"),
        Param("coupling", (), "several joints: the cross-talk between axes, row-major, "
              "coupling[i*N + j] the share of axis j's displacement that axis i's position and "
              "sensor show (a flexure XYZ stage: 0.01-0.03); its diagonal 0; empty: none",
              type="float[]", read_only=True),
    ] + realtime_params(),
    _build_plant,
    "The simulated piezo stage of eq. 2 with amplifier, hysteresis and strain-gauge sensor.",
    maps=(JointMap("axes", AXIS_NAMES, "the stage of one axis (the sim driver with several "
                                       "joints)"),),
)


# ~/ground_truth of the plant node: (name, meaning, unit), in message order (doc/nodes.md table)
GROUND_TRUTH_DOCS = (
    ("x", "true position", "m"),
    ("x_dot", "true velocity", "m/s"),
    ("v_h", "hysteresis voltage (Bouc-Wen state h)", "V"),
    ("v_dn", "time-varying disturbance v_dn(t)", "V"),
    ("v_amp", "stack voltage (amplifier output)", "V"),
    ("v_cmd", "D/A output held over the interval that ended at this sample", "V"),
    ("f_e", "external load f_e(t)", "V"),
    ("x_measured", "the sensor reading published on `position`", "m"),
)
GROUND_TRUTH_NAMES = tuple(name for name, _, _ in GROUND_TRUTH_DOCS)

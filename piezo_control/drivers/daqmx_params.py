"""The parameters of the ``nidaqmx`` stage driver (:mod:`piezo_control.drivers.daqmx`): its
schema, ``DAQMX``, on a parameter node ``nidaqmx`` beside the controller (or ``identify``), the
single source of their names, defaults, ranges and docs, and the rules between them (crossed
ranges, a zero sensor gain, two joints on one channel). With several ``joints`` a joint's
channels and scaling are the map ``channels.<joint>.*`` (:data:`CHANNEL_NAMES`), the flat
values their defaults. No rclpy, no nidaqmx.
"""

from __future__ import annotations

from piezo_control.core.params import JointMap, Param, Schema
from piezo_control.core.rules import POSITIVE, ParamError

NODE_NAME = "nidaqmx"
MODES = ("auto", "hwtsp", "on_demand")
TERMINALS = {"default": "DEFAULT", "diff": "DIFF", "rse": "RSE", "nrse": "NRSE",
             "pseudo_diff": "PSEUDO_DIFF"}
# what may differ between joints: a joint's channels and its sensor's and amplifier's scaling
CHANNEL_NAMES = ("ai_channel", "ao_channel", "sensor_gain", "sensor_offset", "amplifier_gain")


def param_name(name: str, joint: str, many: bool) -> str:
    """The parameter a lab sets for ``name`` of ``joint``: its map entry with several joints."""
    return f"channels.{joint}.{name}" if many else name


def _rules(values):
    """The rules between parameters (the schema's build)."""
    for lo, hi in (("ai_min", "ai_max"), ("ao_min", "ao_max")):
        if not values[lo] < values[hi]:
            raise ParamError(hi, values[hi], f"must be greater than {lo} = {values[lo]:g}")
    joints = tuple(values["joints"])
    many = len(joints) > 1
    seen = {}
    for j in joints or ("",):
        w = DAQMX.values_for(values, j)
        if w["sensor_gain"] == 0.0:
            raise ParamError(param_name("sensor_gain", j, many), 0.0, "must not be 0")
        for kind in ("ai_channel", "ao_channel"):
            other = seen.setdefault((kind, w[kind].strip().lower()), j)
            if other != j:          # two joints on one wire
                raise ParamError(param_name(kind, j, many), w[kind],
                                 f"is also the channel of joint {other!r}: one per joint")
    return values


DAQMX = Schema(NODE_NAME, [
    Param("ai_channel", "Dev1/ai0", "analog input wired to the position sensor's conditioner "
          "output (a physical channel as nilsdev or NI MAX names it)", read_only=True),
    Param("ao_channel", "Dev1/ao0", "analog output wired to the amplifier's input",
          read_only=True),
    Param("terminal_config", "diff", "input terminal configuration: diff (the conditioner's "
          "output and its ground on an input pair), rse (single-ended to the board's AI GND), "
          "nrse, pseudo_diff, or default (the board's own)", choices=tuple(TERMINALS),
          read_only=True),
    Param("ai_min", -10.0, "input range, low end (the board uses its smallest range that "
          "holds [ai_min, ai_max])", "V", read_only=True),
    Param("ai_max", 10.0, "input range, high end", "V", read_only=True),
    Param("ao_min", -2.0, "output range, low end: the stage driver's limits are [ao_min, "
          "ao_max] * amplifier_gain, and the controller's [v_min, v_max] must lie within",
          "V", read_only=True),
    Param("ao_max", 10.0, "output range, high end", "V", read_only=True),
    Param("sensor_gain", 4.5e-6, "the sensor's scaling: x = sensor_gain * V_in + "
          "sensor_offset (4.5e-6: 45 um over a 10 V conditioner output)", "m/V",
          read_only=True),
    Param("sensor_offset", 0.0, "the position at 0 V in", "m", read_only=True),
    Param("amplifier_gain", 10.0, "the amplifier's gain, stage volts per volt at its input: "
          "the loop's voltage v is written as v / amplifier_gain", "V/V", **POSITIVE,
          read_only=True),
    Param("mode", "auto", "hwtsp: hardware-timed single point, the board's sample clock at fs "
          "paces the loop (PCIe/PXIe X and M Series); on_demand: software-timed, the loop's "
          "clock paces it (every board, USB included); auto: hwtsp where the board has it, else "
          "on_demand (the log says which)", choices=MODES, read_only=True),
    Param("fs", 2500.0, "sample rate: the board's sample clock in hwtsp; the same as the "
          "controller's fs (one tick per sample)", "Hz", **POSITIVE, high=100000.0,
          read_only=True),
    Param("timeout", 0.1, "the longest one read or write waits for the board; a longer wait is "
          "a DAQmx error (the safe state)", "s", **POSITIVE, high=10.0, read_only=True),
    Param("joints", (), "several joints on the board (an XYZ stage: ['x', 'y', 'z'], quoted in "
          "YAML), each with its own analog input and output (channels.<joint>.*), read in one "
          "task and written in another; the controller's joints, the same names in any order. "
          "Empty: one joint on ai_channel and ao_channel", type="str[]", read_only=True),
], _rules, "The nidaqmx stage driver (stage_driver:=nidaqmx): an NI board's analog inputs and "
           "outputs through NI-DAQmx, on a parameter node 'nidaqmx' beside the node.",
    maps=(JointMap("channels", CHANNEL_NAMES, "one joint's analog input and output and its "
                                              "sensor's and amplifier's scaling"),))


__all__ = ["CHANNEL_NAMES", "DAQMX", "MODES", "NODE_NAME", "TERMINALS", "param_name"]

"""What the ``nidaqmx`` stage driver costs the loop per tick: ``python -m bench.daqmx``.

The driver over the stand-in NI-DAQmx interpreter (``piezo_sim.drivers.daqmx_standin``, NI's
``nidaqmx`` above it unchanged), under the ideal clock (no waiting: the HWTSP read's sleep to
the sample clock returns at once), CPU time of this thread (``time.thread_time_ns``) per tick
over ``--ticks`` ticks, ``--repeats`` times in alternating order, the median taken. Per mode
(``hwtsp``: ``wait_sample`` + ``read`` + ``write``; ``on_demand``: ``read`` + ``write``):

* ``interpreter``: the interpreter's own calls of a tick alone (``read_analog_f64`` and
  ``write_analog_f64`` with the driver's arrays), the floor;
* ``driver``: the driver's calls as the loop makes them;
* ``streams``: nidaqmx's stream reader and writer alone (``AnalogMultiChannelReader.
  read_one_sample``, ``AnalogMultiChannelWriter.write_one_sample``, shape checks off);
* ``task``: ``Task.read()`` and ``Task.write(v)``, what a first driver would call.

Each with one joint (``modes``) and with three (``xyz``: an XYZ stage on one board, joints x, y,
z on ai0..2 and ao0..2, one task of three channels each way, the positions and volts as lists).
The stand-in's joints here have no stage (0 V in, writes dropped), so its calls cost only their
Python; ``driver - interpreter`` is the driver's own Python per tick with nidaqmx's stream
layer, the figure held to 10 us in each. Beside them, the whole loop's CPU per tick on the paper
run (``RealtimeLoop`` under the ideal clock, ``loop.cpu_per_tick_us``) with the ``sim`` driver
and with ``nidaqmx`` over the stand-in holding the same simulated stage, for one joint and for
three (every joint the paper's run; ``sim``'s ``SimAxes``). The CPU steal over the run
(``/proc/stat``) and the load average are recorded beside the figures; CPU time, not wall, so
the machine's load matters little. Writes ``bench/results/daqmx.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from bench.common import REPO, jsonable, machine

OUT = os.path.join(REPO, "bench", "results", "daqmx.json")
BOUND_US = 10.0                 # the driver's own Python per tick, above the interpreter's
T_NS = 400_000
XYZ = ("x", "y", "z")


def _steal() -> tuple:
    """(steal, total) jiffies of all CPUs so far (``/proc/stat``'s first line)."""
    try:
        with open("/proc/stat") as fh:
            f = [int(x) for x in fh.readline().split()[1:]]
        return f[7], sum(f)
    except (OSError, IndexError, ValueError):
        return 0, 0


def xyz_values() -> dict:
    """The driver's parameters for x, y, z on ai0..2 and ao0..2 (the stand-in's wiring)."""
    v = {"amplifier_gain": 12.0, "joints": list(XYZ)}
    for i, j in enumerate(XYZ):
        v[f"channels.{j}.ai_channel"], v[f"channels.{j}.ao_channel"] = f"Dev1/ai{i}", f"Dev1/ao{i}"
    return v


def _driver(mode: str, stage=None, joints: int = 1, plant=None):
    """A driver in ``mode`` over a fresh stand-in: one joint (without a stage unless given) or
    three (without stages, or the axes of the plant values ``plant``)."""
    from piezo_control.drivers.daqmx import DaqmxDriver
    from piezo_control.realtime.clock import IdealClock
    from piezo_sim.drivers.daqmx_standin import USB_6001, Board, Joint, StandIn, install
    clock = IdealClock(0)
    board = Board() if mode == "hwtsp" else USB_6001 if joints == 1 else Board(hwtsp=False)
    if plant is not None:
        standin = StandIn.for_plant(clock, plant, [board])
    elif joints == 1:
        standin = StandIn(clock, [Joint(stage)], [board])
    else:
        standin = StandIn(clock, [Joint(None, f"Dev1/ai{i}", f"Dev1/ao{i}")
                                  for i in range(joints)], [board])
    install(standin)
    drv = DaqmxDriver(xyz_values() if joints > 1 else {"amplifier_gain": 12.0}, clock)
    assert drv.mode == mode
    drv.start(0)
    return drv, standin, clock


def _per_tick(fn, ticks: int) -> float:
    t0 = time.thread_time_ns()
    fn(ticks)
    return (time.thread_time_ns() - t0) / ticks * 1e-3


def variants(mode: str, joints: int = 1) -> dict:
    """name -> f(ticks): one mode's ways of doing a tick's read and write, for ``joints``."""
    from nidaqmx.constants import FillMode
    drv, standin, clock = _driver(mode, joints=joints)
    volts = 12.0 if joints == 1 else [12.0] * joints     # what the loop hands the driver
    out = 1.0 if joints == 1 else [1.0] * joints
    ai, ao = drv._ai_task, drv._ao_task
    h_ai, h_ao = ai._handle, ao._handle
    fill = FillMode.GROUP_BY_CHANNEL.value
    rbuf, wbuf, timeout = drv._ai, drv._ao, drv.timeout
    read_i, write_i = standin.read_analog_f64, standin.write_analog_f64
    read_s, write_s = drv._read_one, drv._write_one
    wait, read, write = drv.wait_sample, drv.read, drv.write
    paced = wait is not None

    def interpreter(n):
        for _ in range(n):
            read_i(h_ai, 1, timeout, fill, rbuf)
            write_i(h_ao, 1, False, timeout, fill, wbuf)

    def driver(n):
        if paced:
            for _ in range(n):
                wait()
                read()
                write(volts)
        else:
            for _ in range(n):
                read()
                write(volts)

    def streams(n):
        for _ in range(n):
            read_s(rbuf, timeout)
            write_s(wbuf, timeout)

    def task(n):
        for _ in range(n):
            ai.read()
            ao.write(out)

    return {"interpreter": interpreter, "driver": driver, "streams": streams, "task": task}


def loop_per_tick(ticks: int, joints: int = 1) -> dict:
    """The whole loop's CPU per tick on the paper run, with ``sim`` and with ``nidaqmx`` over
    the stand-in holding the same stage (both modes); ``joints`` 3: x, y, z, one loop."""
    from piezo_control.core.cycle import ControlCycle
    from piezo_control.core.joint_trajectory import JointTrajectory, knots_of
    from piezo_control.core.joints import JointCycles
    from piezo_control.core.schemas import CONTROLLER
    from piezo_control.realtime.clock import IdealClock
    from piezo_control.realtime.handover import SampleRing, sample_fields
    from piezo_control.realtime.loop import RealtimeLoop
    from piezo_sim.core.loop import Config
    from piezo_sim.core.plant import Stage
    from piezo_sim.core.schema import PLANT
    from piezo_sim.drivers.sim import SimDriver
    cfg = Config.from_values(trajectory={"cycles": ticks // 1500 + 1})
    plant = PLANT.validate({**cfg.plant_values, "joints": list(XYZ)}) if joints > 1 else None
    tr = JointTrajectory(0, knots_of(cfg.trajectory))
    out = {}
    for name in ("sim", "hwtsp", "on_demand"):
        if name == "sim":
            clock = IdealClock(0)
            drv = SimDriver(plant or cfg.plant_values, clock)
        elif joints > 1:
            drv, _, clock = _driver(name, joints=joints, plant=plant)
        else:
            drv, _, clock = _driver(name, Stage(cfg.stage))
        if joints > 1:
            cycle = JointCycles(CONTROLLER.validate({**cfg.controller_values, "joints": list(XYZ),
                                                     "stage_driver": name}), origin_ns=None)
            ring = SampleRing(ticks + 8, width=len(sample_fields(XYZ)))
            goal = {j: tr for j in XYZ}
        else:
            cycle = ControlCycle(cfg.controller_values, origin_ns=None)
            ring, goal = SampleRing(ticks + 8), tr
        loop = RealtimeLoop(drv, cycle, T_NS, clock, ring=ring, max_ticks=ticks)
        loop.inbox.post(("setpoint", goal))
        loop.run()
        assert loop.ticks == ticks and loop.driver_errors == 0, loop.error
        out[name] = loop.cpu_per_tick_us
    return out


def _modes(ticks: int, repeats: int, joints: int) -> dict:
    out = {}
    for mode in ("hwtsp", "on_demand"):
        runs = variants(mode, joints)
        got = {name: [] for name in runs}
        for r in range(repeats):
            order = list(runs) if r % 2 == 0 else list(runs)[::-1]
            for name in order:
                got[name].append(_per_tick(runs[name], ticks))
        med = {name: statistics.median(v) for name, v in got.items()}
        out[mode] = {
            "us_per_tick": med, "all_us_per_tick": got,
            "driver_over_interpreter_us": med["driver"] - med["interpreter"],
            "streams_over_interpreter_us": med["streams"] - med["interpreter"],
            "task_over_interpreter_us": med["task"] - med["interpreter"]}
    return out


def measure(ticks: int, repeats: int) -> dict:
    steal0, total0 = _steal()
    load0 = os.getloadavg()
    res = {"ticks": ticks, "repeats": repeats, "bound_us": BOUND_US,
           "modes": _modes(ticks, repeats, 1), "xyz": _modes(ticks, repeats, len(XYZ))}
    loop_ticks = max(ticks // 4, 1500)
    res["loop_cpu_per_tick_us"] = loop_per_tick(loop_ticks)
    res["loop_cpu_per_tick_us_xyz"] = loop_per_tick(loop_ticks, len(XYZ))
    steal1, total1 = _steal()
    res["steal_share"] = (steal1 - steal0) / (total1 - total0) if total1 > total0 else None
    res["load_before"], res["load_after"] = list(load0), list(os.getloadavg())
    res["within_bound"] = all(m["driver_over_interpreter_us"] <= BOUND_US
                              for group in ("modes", "xyz") for m in res[group].values())
    res["machine"] = machine()
    import nidaqmx
    res["nidaqmx"] = getattr(nidaqmx, "__version__", "?")
    return res


def markdown(res: dict) -> str:
    """The section's tables (``bench.report`` renders them into BENCHMARKS.md)."""
    groups = [(res["modes"], "1 joint")]
    if "xyz" in res:                 # (results from before the driver had several joints)
        groups.append((res["xyz"], "x, y, z"))
    cols = [(g[mode], f"{how}, {n}") for g, n in groups
            for mode, how in (("hwtsp", "hwtsp"), ("on_demand", "on demand"))]
    lines = ["## nidaqmx driver", "",
             f"CPU per tick, median of {res['repeats']} runs of {res['ticks']} ticks, "
             f"nidaqmx {res['nidaqmx']}; CPU steal {100 * (res['steal_share'] or 0):.1f} % "
             f"over the run, load average {res['load_before'][0]:.1f} before and "
             f"{res['load_after'][0]:.1f} after. hwtsp: `wait_sample`, `read`, `write`; on "
             "demand: `read`, `write`; x, y, z: three channels in each task:", "",
             "| per tick | " + " | ".join(name for _, name in cols) + " |",
             "|---|" + "---|" * len(cols)]
    rows = (("the stand-in interpreter's calls alone (the floor)", "interpreter"),
            ("the driver, as the loop calls it", "driver"),
            ("nidaqmx's stream reader and writer alone", "streams"),
            ("`Task.read()` and `Task.write(v)`", "task"))
    for text, key in rows:
        lines.append(f"| {text} | " + " | ".join(f"{m['us_per_tick'][key]:.2f} µs"
                                                  for m, _ in cols) + " |")
    lines.append(f"| **the driver above the interpreter** (bound {res['bound_us']:g} µs) | "
                 + " | ".join(f"**{m['driver_over_interpreter_us']:.2f} µs**" for m, _ in cols)
                 + " |")
    lines.append("| `Task.read()` / `Task.write()` above the interpreter | "
                 + " | ".join(f"{m['task_over_interpreter_us']:.2f} µs" for m, _ in cols) + " |")
    lps = [(res["loop_cpu_per_tick_us"], "1 joint")]
    if "loop_cpu_per_tick_us_xyz" in res:
        lps.append((res["loop_cpu_per_tick_us_xyz"], "x, y, z (one loop)"))
    lines += ["", "The whole loop on the paper run (`RealtimeLoop` under the ideal clock, "
              "`cpu_per_tick_us`), the same simulated stage behind each driver (x, y, z: "
              "three axes, each the paper's run; `sim` is then `SimAxes`):", "",
              "| driver | " + " | ".join(f"loop CPU per tick, {n}" for _, n in lps) + " |",
              "|---|" + "---|" * len(lps)]
    for key, text in (("sim", "`sim`"), ("hwtsp", "`nidaqmx`, hwtsp, over the stand-in"),
                      ("on_demand", "`nidaqmx`, on demand, over the stand-in")):
        lines.append(f"| {text} | " + " | ".join(f"{lp[key]:.1f} µs" for lp, _ in lps) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.daqmx",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=OUT)
    a = ap.parse_args(argv)
    res = measure(a.ticks, a.repeats)
    with open(a.out, "w", encoding="utf-8") as fh:
        json.dump(jsonable(res), fh, indent=2)
        fh.write("\n")
    print(markdown(res))
    print(f"wrote {a.out}")
    return 0 if res["within_bound"] else 1


if __name__ == "__main__":
    raise SystemExit(main())

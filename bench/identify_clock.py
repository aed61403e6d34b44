"""The in-process parts of ``python -m bench.identify_realtime``: the stages, the starved ideal
clock (:class:`Starvation`), the excitation played by ``RealtimeLoop`` with the sim driver under
``IdealClock`` (:func:`loop_record`), the representation before (:func:`before`), the host's
steal and load (:func:`host`, :func:`host_over`), and the
parts ``cause``, ``exact`` (the real clock, in process), ``lockstep`` and ``ideal`` (see
``bench.identify_realtime``'s docstring). Deterministic but for ``exact``.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import replace

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
CONFIG = os.path.join(os.path.dirname(HERE), "config", "paper.yaml")
T_NS = 400_000
PARAMS = ("m", "b", "k", "a")


# --- the host --------------------------------------------------------------------------------

def host() -> dict:
    """A snapshot of the host: ``/proc/stat``'s CPU counters and the load average."""
    with open("/proc/stat", encoding="utf-8") as fh:
        cpu = [int(f) for f in fh.readline().split()[1:9]]
    return {"t": time.monotonic(), "cpu": cpu, "load": list(os.getloadavg())}


def host_over(a: dict, b: dict) -> dict:
    """Between two snapshots: the share of the CPU time stolen (steal over user .. steal),
    the 1-minute load average at both ends and the seconds."""
    d = [y - x for x, y in zip(a["cpu"], b["cpu"])]
    total = sum(d)
    return {"steal": d[7] / total if total > 0 else math.nan,
            "load_before": round(a["load"][0], 2), "load_after": round(b["load"][0], 2),
            "seconds": round(b["t"] - a["t"], 1)}


def stages(n: int, seed: int) -> list:
    """The ``n`` random stages (StageParams) of ``bench.robustness`` from ``seed``."""
    from bench.robustness import random_plants
    return random_plants(n, seed)


def truth(p):
    """The stage as the model names it (``v_dc`` stands for every constant voltage)."""
    from piezo_control.identification.model import Model
    return Model(p.m, p.b, p.k, p.bw_a, p.bw_beta, p.bw_gamma, p.v_dc + p.f_e)


def plant_values(p) -> dict:
    """A StageParams as the plant's (and the sim driver's) parameters."""
    from piezo_sim.core.schema import STAGE_NAMES
    out = {n: getattr(p, n) for n in STAGE_NAMES}
    return {n: list(v) if isinstance(v, tuple) else v for n, v in out.items()}


def excitation():
    from piezo_control.identification.schema import IDENTIFY
    from piezo_control.interfaces.params_files import load_schema_values
    return IDENTIFY.build(load_schema_values(IDENTIFY, CONFIG, ""))


# --- the starved clock ------------------------------------------------------------------------

class Starvation:
    """How late each tick wakes (ns), seeded, as a starved host makes it: every tick by an
    exponential of median ``jitter_us`` (the wake-up latency of a real clock; this machine's
    loop thread measured a median 48-70 us, p99 390-420 us, under load), a share ``p_late`` of
    them by a uniform ``late_ms``, and bursts (``bursts_per_s``, each a uniform
    ``burst_ms`` long) in which every tick is late by a uniform ``burst_late_ms``."""

    def __init__(self, seed: int, jitter_us: float = 0.0, p_late: float = 0.0,
                 late_ms=(0.5, 12.0), bursts_per_s: float = 0.0, burst_ms=(20.0, 100.0),
                 burst_late_ms=(1.0, 4.0), constant_us: float = 0.0):
        self.rng = np.random.default_rng(seed)
        self.jitter_us, self.p_late, self.late_ms = jitter_us, p_late, late_ms
        self.p_burst = bursts_per_s * T_NS * 1e-9
        self.burst_ms, self.burst_late_ms = burst_ms, burst_late_ms
        self.constant_ns = constant_us * 1e3
        self.until = -1

    def __call__(self, t_ns: int) -> int:
        r = self.rng
        late = self.constant_ns
        if self.jitter_us:
            late += r.exponential(self.jitter_us / math.log(2)) * 1e3
        if t_ns < self.until:
            late = max(late, r.uniform(*self.burst_late_ms) * 1e6)
        elif self.p_burst and r.random() < self.p_burst:
            self.until = t_ns + r.uniform(*self.burst_ms) * 1e6
            late = max(late, r.uniform(*self.burst_late_ms) * 1e6)
        elif self.p_late and r.random() < self.p_late:
            late = max(late, r.uniform(*self.late_ms) * 1e6)
        return int(late)


# the starved host of the ``ideal`` part: 0.5 % of ticks 0.5..12 ms late, a burst every 2 s
STARVED = {"jitter_us": 60.0, "p_late": 0.005, "bursts_per_s": 0.5}
# the ``cause`` part: one kind of lateness at a time, then all of them
KINDS = (("on time", {}),
         ("every tick 60 us late", {"constant_us": 60.0}),
         ("jitter: exponential, median 60 us", {"jitter_us": 60.0}),
         ("0.5 % of ticks 0.5..12 ms late", {"p_late": 0.005}),
         ("bursts: 0.5/s, 20..100 ms of 1..4 ms late", {"bursts_per_s": 0.5}),
         ("all three (the ideal part's)", STARVED))


def loop_record(p, commands, starve=None):
    """The excitation played by the real-time loop with the sim driver (the stage ``p``) under
    the ideal clock, its ticks late as ``starve`` says; ``(record, loop)``, the record as the
    identify node's (:class:`~piezo_control.identification.record.LoopRecord`)."""
    from piezo_control.identification.playback import Playback
    from piezo_control.identification.record import POSITION_TYPE, VOLTAGE_TYPE, LoopRecord
    from piezo_control.realtime.clock import IdealClock
    from piezo_control.realtime.handover import SampleRing
    from piezo_control.realtime.loop import RealtimeLoop
    from piezo_control.recording.bag import BagSink
    from piezo_sim.drivers.sim import SimDriver
    box = {}

    def between(t_ns):
        if starve is not None:
            box["clock"].stall(starve(t_ns))
        if box["pb"].done:
            box["loop"].stop()
    clock = box["clock"] = IdealClock(0, on_sleep=between)
    pb = box["pb"] = Playback(commands, clock, safe_voltage=0.0, safe_ramp_rate=1e3,
                              sample_timeout=1.0, start_timeout=1.0)
    ring = SampleRing(len(commands) + 8192)
    loop = box["loop"] = RealtimeLoop(SimDriver(plant_values(p), clock), pb, T_NS, clock,
                                      ring=ring)
    with tempfile.TemporaryDirectory() as tmp:
        sink = BagSink(os.path.join(tmp, "bag"), recorder="bench")
        rec = LoopRecord(sink, sink.add_topic("/position", POSITION_TYPE),
                         sink.add_topic("/voltage", VOLTAGE_TYPE), "piezo", pb, ring, 0)
        loop.run()
        rec.finish()
        sink.close()
    return rec, loop


def before(rec) -> tuple:
    """The response as the node had it before: each command held from the grid instant nearest
    to when it took effect, the median of what is left of the delays a dead time of the
    model; ``(t, v, x, dead time)``."""
    stamps = np.array(rec.stamps, dtype=np.int64)
    eff = np.array(rec.effect, dtype=np.int64)
    T = T_NS
    k = (stamps - stamps[0] + T // 2) // T
    n = int(k[-1]) + 1
    x = np.full(n, math.nan)
    x[k] = rec.x
    late = np.maximum(eff - stamps, 0)
    start = np.maximum.accumulate(k + (late + T // 2) // T)
    held = np.searchsorted(start, np.arange(n), side="right") - 1
    v = np.array(rec.v)[np.maximum(held, 0)]
    lag = float(np.median(late - T * ((late + T // 2) // T))) * 1e-9
    return np.arange(n) * T * 1e-9, v, x, min(max(lag, 0.0), 0.5 * T * 1e-9)


def errors(model, p, fitres=None) -> dict:
    """Relative error of each parameter (and, with the fit, whether its 95 % interval holds
    the truth, and the interval's half-widths)."""
    tr = truth(p)
    out = {}
    for n in PARAMS:
        e = {"error": getattr(model, n) / getattr(tr, n) - 1}
        if fitres is not None:
            e.update(covered=bool(fitres.low[n] <= getattr(tr, n) <= fitres.high[n]),
                     low=fitres.low[n] / getattr(model, n) - 1,
                     high=fitres.high[n] / getattr(model, n) - 1)
        out[n] = e
    return out


def _record_figures(rec, loop) -> dict:
    _, _, x, cmd = rec.response(T_NS)
    return {"late_ticks": loop.late_ticks, "skipped": loop.skipped, **_command_figures(x, cmd)}


def _command_figures(x, cmd) -> dict:
    """The grid, the samples not read, when inside their intervals the commands took effect
    (us) and the intervals two commands took effect in."""
    inside = cmd.inside * 1e6
    return {"grid": len(x), "not_read": int(np.isnan(x).sum()),
            "switch_us": {"p50": float(np.median(inside)) if len(inside) else 0.0,
                          "p99": float(np.percentile(inside, 99)) if len(inside) else 0.0},
            "shared_intervals": int(np.count_nonzero(np.diff(cmd.k) == 0))}


def cause(log=print) -> list:
    """The ``cause`` part (module docstring): the paper stage, one kind of lateness at a time."""
    from piezo_control.identification.fit import fit
    from piezo_control.identification.model import Commands
    from piezo_control.identification.pipeline import fit_response
    from piezo_sim.core.loop import Config
    c = excitation()
    p = replace(Config.from_yaml(CONFIG).stage, f_e_step=0.0)
    rows = []
    for name, kw in KINDS:
        rec, loop = loop_record(p, c.excitation, Starvation(7, **kw) if kw else None)
        t, v, x, cmd = rec.response(T_NS)
        now = fit_response(t, v, x, tau=c.tau, commands=cmd, profile=False).model
        tb, vb, xb, lag = before(rec)
        read = np.isfinite(xb)
        idx = np.arange(len(xb))
        old = fit(tb, vb, np.interp(idx, idx[read], xb[read]), tau=c.tau,
                  valid=read & ~_clipped(xb), profile=False,
                  commands=Commands.at(vb, lag) if lag else None).model
        row = {"kind": name, **_record_figures(rec, loop), "dead_time_us": lag * 1e6,
               "now": errors(now, p), "before": errors(old, p)}
        rows.append(row)
        log(json.dumps({"kind": name, "now": {n: round(e["error"], 5) for n, e in
                                              row["now"].items()},
                        "before": {n: round(e["error"], 5) for n, e in row["before"].items()}}))
        if kw == {"jitter_us": 60.0}:      # how much the instant itself matters
            for shift in (-1e-6, 1e-6):
                s2 = cmd.s + shift
                moved = Commands(cmd.k, np.where((s2 > 0.0) & (s2 < 0.999 * T_NS * 1e-9), s2,
                                                 cmd.s), cmd.v)
                m = fit_response(t, v, x, tau=c.tau, commands=moved, profile=False).model
                rows.append({"kind": f"{name}, every instant taken {abs(shift) * 1e6:g} us "
                                     f"{'early' if shift < 0 else 'late'}",
                             **_record_figures(rec, loop), "dead_time_us": math.nan,
                             "now": errors(m, p)})
    return rows


def exact(priority: int, log=print) -> dict:
    """The ``exact`` part: the default excitation on the paper stage without noise,
    disturbances or converter steps, through the loop with the sim driver on the real clock
    (in process, the loop thread at SCHED_FIFO ``priority``, written through ``WriteInstants``
    as the node writes); the model with the stage's own parameters at the recorded instants
    against every reading: the largest miss, over all and after the first 10 ms, and that of
    the representation before (:func:`before`)."""
    from piezo_control.identification.model import Commands, Simulator
    from piezo_control.identification.playback import Playback, WriteInstants
    from piezo_control.identification.record import POSITION_TYPE, VOLTAGE_TYPE, LoopRecord
    from piezo_control.realtime.clock import MonotonicClock
    from piezo_control.realtime.handover import SampleRing
    from piezo_control.realtime.loop import RealtimeLoop
    from piezo_control.recording.bag import BagSink
    from piezo_sim.core.loop import Config
    from piezo_sim.drivers.sim import SimDriver
    c = excitation()
    p = replace(Config.from_yaml(CONFIG).stage, v_dn_amplitudes=(0.0, 0.0), v_dn_noise_std=0.0,
                sensor_noise_std=0.0, adc_bits=32, dac_bits=32, sensor_min=-50e-6,
                sensor_max=50e-6)
    clock = MonotonicClock(0)
    pb = Playback(c.excitation, clock, safe_voltage=0.0, safe_ramp_rate=1e3,
                  sample_timeout=1.0, start_timeout=1.0)
    ring = SampleRing(len(c.excitation) + 20000)
    loop = RealtimeLoop(WriteInstants(SimDriver(plant_values(p), clock), pb, clock), pb, T_NS,
                        clock, ring=ring, sched={"priority": priority})
    h0 = host()
    with tempfile.TemporaryDirectory() as tmp:
        sink = BagSink(os.path.join(tmp, "bag"), recorder="bench")
        rec = LoopRecord(sink, sink.add_topic("/position", POSITION_TYPE),
                         sink.add_topic("/voltage", VOLTAGE_TYPE), "piezo", pb, ring, 0)
        loop.start()
        while not pb.done and not loop.finished.is_set():
            time.sleep(0.2)
            rec.take()
        loop.stop()
        rec.finish()
        sink.close()
    h1 = host()
    t, v, x, cmd = rec.response(T_NS)
    read = np.isfinite(x)
    tau = 1 / (2 * math.pi * p.amp_bandwidth_hz)
    miss = np.abs(Simulator(v, T_NS * 1e-9, x[0], tau, commands=cmd)(truth(p)) - x)
    miss[~read] = 0.0
    tb, vb, xb, lag = before(rec)
    old = np.abs(Simulator(vb, T_NS * 1e-9, xb[0], tau,
                           commands=Commands.at(vb, lag))(truth(p)) - xb)
    old[~np.isfinite(xb)] = 0.0
    settle = int(round(0.01 / (T_NS * 1e-9)))
    out = {"host": host_over(h0, h1), "late_ticks": loop.late_ticks, "skipped": loop.skipped,
           "first_sample_x_um": float(x[0]) * 1e6, **_command_figures(x, cmd),
           "miss_m": float(miss.max()), "miss_after_10ms_m": float(miss[settle:].max()),
           "samples_missed_by_1e-12": int(np.count_nonzero(miss > 1e-12)),
           "miss_before_m": float(old.max())}
    log(json.dumps(out))
    return out


def _clipped(x):
    from piezo_control.identification.pipeline import clipped
    return clipped(x)


def ideal(n: int, seed: int, log=print, starved: bool = True) -> list:
    """The ``ideal`` part: each stage through the loop under the starved ideal clock, fitted
    as the node fits (95 % intervals: profile likelihood for m, b, k); ``starved=False``: the
    ``lockstep`` part, the same on time (the lockstep run, bit for bit)."""
    from piezo_control.identification.pipeline import fit_response
    c = excitation()
    rows = []
    for i, p in enumerate(stages(n, seed)):
        p = replace(p, f_e_step=0.0)
        rec, loop = loop_record(p, c.excitation,
                                Starvation(1000 + i, **STARVED) if starved else None)
        t, v, x, cmd = rec.response(T_NS)
        t0 = time.perf_counter()
        r = fit_response(t, v, x, tau=1 / (2 * math.pi * p.amp_bandwidth_hz), commands=cmd)
        row = {"stage": i, **_record_figures(rec, loop), "fit_s": time.perf_counter() - t0,
               "params": errors(r.model, p, r)}
        rows.append(row)
        log(json.dumps({"stage": i, **{n: [round(e["error"], 5), e["covered"]]
                                       for n, e in row["params"].items()}}))
    return rows

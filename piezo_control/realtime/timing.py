"""A timing model of a host: how late the loop's ticks come, for judging gains before real time.

On the real clock a tick of :class:`~piezo_control.realtime.loop.RealtimeLoop` wakes some
lateness ``L`` after its deadline and writes its voltage a work time ``W`` later; the sample it
read is the one of its deadline (``L < T``), so every command reaches the stage ``L + W`` after
its sample, and a tick more than a period late has slept through deadlines (a late tick: the
law's late-tick rules act on it). Gains tuned in lockstep (``L = W = 0``) can be stable there
and ring at ``L + W`` of a fifth of a period. A :class:`TimingModel` is the host's figures:

* ``lateness``: the distribution of ``L``, by its quantiles, as the benchmark and the preflight
  report them (p50 / p99 / p99.9 / max of the rows' ``late_us``, and the share of ticks more
  than a period late); ``work``: that of ``W`` (p50 / p99 of ``work_us``);
* between two quantile points the value is linear in ``log(1 - p)`` (an exponential tail), from
  ``(0, 0)``; the share late puts the point ``(1 - late_share, T)``; the max is the quantile
  ``1 - 1/ticks`` of the run that measured it and the cap of every draw; a point below one of
  lower ``p`` (figures that contradict each other, e.g. a p99 under the period when more than
  1 % of the ticks were late) is left out.

:meth:`TimingModel.hook` is the ``on_sleep`` hook of an
:class:`~piezo_control.realtime.clock.IdealClock` (as :class:`~piezo_control.realtime.
starvation.Lateness`, for :func:`~piezo_control.realtime.starvation.run`): every deadline ``k``
wakes ``L_k + W_k`` late, both drawn once per deadline index from ``numpy.random.
default_rng(seed)`` (inverse transform: ``L_k = Q(u_k)``), so a deadline has the same lateness
whatever the gains (common random numbers: candidates are compared on the same host luck) and a
run is a pure function of its seed. Under the ideal clock the loop computes in no time, so the
work is part of the wake-up: the rows' ``late_us`` is ``L + W`` (a tick counts late when
``L + W > T``; with ``W`` < 0.25 T the two differ only for the ticks with ``L`` within ``W`` of a
period).

:data:`DEFAULT` is this machine on a busy day: the ticks on time as quiet runs of
``python -m bench.realtime`` measured them (:data:`QUIET`, BENCHMARKS section 9), late ones as
often and as late as a 5-minute real-time run under ~3 % steal had them (1.45 % of ticks, the
worst 12.5 ms). A tuner judges a candidate on about 20 late ticks a run under it, where the
quiet host gives two or three, and gains that hold there hold when the host is quiet. :func:`load`
reads a user's model from a JSON or YAML file (:func:`from_figures`'s keys; or a bench or
preflight JSON holding them, flat or under ``timing``; or ``lateness_us: [samples]``). Also the
runs a tuner judges by: :func:`timed_runs` (the real loop under a model, its tracking metrics)
and :func:`starvation_cells` (the starvation table's cells with their goals). No rclpy.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

T_DEFAULT_S = 1.0 / 2500.0


@dataclass(frozen=True)
class Quantiles:
    """A distribution on ``[0, cap]`` by its quantile points ``((p, value), ...)`` (module
    docstring); ``samples`` instead: the empirical distribution of those values."""

    points: tuple = ()
    samples: tuple = ()

    def __post_init__(self):
        if self.samples:
            s = tuple(sorted(float(v) for v in self.samples))
            if not all(math.isfinite(v) and v >= 0.0 for v in s):
                raise ValueError("timing samples must be finite and >= 0")
            object.__setattr__(self, "samples", s)
            return
        pts = sorted((float(p), float(v)) for p, v in self.points)
        if not pts:
            raise ValueError("a distribution needs quantile points or samples")
        for p, v in pts:
            if not (0.0 <= p < 1.0) or not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"quantile point ({p!r}, {v!r}): p must be in [0, 1) and the "
                                 "value finite and >= 0")
        if pts[0][0] > 0.0:
            pts.insert(0, (0.0, 0.0))
        mono = [pts[0]]
        for p, v in pts[1:]:
            if v < mono[-1][1]:
                continue                 # below a lower quantile: inconsistent, left out
            if p == mono[-1][0]:
                mono[-1] = (p, v)
            else:
                mono.append((p, v))
        object.__setattr__(self, "points", tuple(mono))

    @property
    def cap(self) -> float:
        return self.samples[-1] if self.samples else self.points[-1][1]

    def value(self, u) -> np.ndarray:
        """``Q(u)`` for ``u`` in ``[0, 1)`` (array in, array out)."""
        u = np.asarray(u, dtype=float)
        if self.samples:
            s = np.asarray(self.samples)
            return s[np.minimum((u * len(s)).astype(np.int64), len(s) - 1)]
        p = np.array([q for q, _ in self.points])
        v = np.array([x for _, x in self.points])
        # linear in log(1 - p): np.interp needs increasing abscissae, -log(1 - p) is
        out = np.interp(-np.log1p(-np.minimum(u, np.nextafter(1.0, 0.0))), -np.log1p(-p), v)
        return np.minimum(out, v[-1])

    def share_above(self, x: float, n: int = 200_000) -> float:
        """The share of the distribution above ``x`` (on a fine grid of ``u``; for reports)."""
        u = (np.arange(n) + 0.5) / n
        return float(np.mean(self.value(u) > x))


@dataclass(frozen=True)
class TimingModel:
    """A host's timing (module docstring): ``lateness`` and ``work`` in seconds."""

    lateness: Quantiles
    work: Quantiles = field(default_factory=lambda: Quantiles(((0.0, 0.0),)))
    source: str = ""

    def draws_s(self, n: int, seed: int) -> np.ndarray:
        """``L_k + W_k`` (s) of deadlines ``k = 0 .. n-1`` for ``seed``."""
        rng = np.random.default_rng(seed)
        u_late = rng.random(n)
        u_work = rng.random(n)
        return self.lateness.value(u_late) + self.work.value(u_work)

    def hook(self, period_ns: int, n: int, seed: int, bursts=()) -> "TickLateness":
        """The clock hook for ``n`` deadlines of ``period_ns`` (``bursts``:
        :class:`~piezo_control.realtime.starvation.Burst` s over it)."""
        return TickLateness(self.draws_s(n, seed), period_ns, bursts, seed)

    def summary(self, period_s: float = T_DEFAULT_S) -> dict:
        """p50 / p99 / p99.9 / max of ``L``, the share of ticks with ``L > T``, p50 / p99 of
        ``W`` (us): the figures the model reproduces."""
        q = self.lateness.value(np.array([0.5, 0.99, 0.999]))
        w = self.work.value(np.array([0.5, 0.99]))
        return {"late_p50_us": q[0] * 1e6, "late_p99_us": q[1] * 1e6,
                "late_p999_us": q[2] * 1e6, "late_max_us": self.lateness.cap * 1e6,
                "late_over_period": self.lateness.share_above(period_s),
                "work_p50_us": w[0] * 1e6, "work_p99_us": w[1] * 1e6, "source": self.source}


class TickLateness:
    """The ``on_sleep`` hook: the deadline ``t`` wakes ``draws[t // period]`` late, or, inside
    a burst, a uniform ``late_min_s .. late_max_s`` drawn for that deadline (seeded)."""

    def __init__(self, draws_s, period_ns: int, bursts=(), seed: int = 0):
        self.stall_ns = np.rint(np.asarray(draws_s, dtype=float) * 1e9).astype(np.int64).tolist()
        self.period_ns = int(period_ns)
        self.bursts = [(round(b.start_s * 1e9), round((b.start_s + b.duration_s) * 1e9),
                        b.late_min_s * 1e9, b.late_max_s * 1e9) for b in bursts]
        self._burst_u = np.random.default_rng([seed, 1]).random(len(self.stall_ns)).tolist()
        self.clock = None

    def __call__(self, deadline_ns: int) -> None:
        k = min(deadline_ns // self.period_ns, len(self.stall_ns) - 1)
        for b0, b1, lo, hi in self.bursts:
            if b0 <= deadline_ns < b1:
                self.clock.stall(int(lo + (hi - lo) * self._burst_u[k]))
                return
        if self.stall_ns[k]:
            self.clock.stall(self.stall_ns[k])


def from_figures(*, late_p50_us: float, late_p99_us: float | None = None,
                 late_p999_us: float | None = None, late_max_us: float | None = None,
                 late_over_period: float | None = None, ticks: int | None = None,
                 work_p50_us: float = 0.0, work_p99_us: float | None = None,
                 period_us: float = T_DEFAULT_S * 1e6, source: str = "") -> TimingModel:
    """A model from a run's figures (us; ``late_over_period``: the share of ticks more than a
    period late; ``ticks``: how many the run had, which places its max, default 150000, a
    minute at 2.5 kHz). Missing quantiles are left out of the table."""
    pts = [(0.5, late_p50_us)]
    if late_p99_us is not None:
        pts.append((0.99, late_p99_us))
    if late_p999_us is not None:
        pts.append((0.999, late_p999_us))
    if late_over_period is not None:
        if not 0.0 <= late_over_period < 1.0:
            raise ValueError(f"late_over_period={late_over_period!r}: a share in [0, 1)")
        if late_over_period > 0.0:
            pts.append((1.0 - late_over_period, period_us))
    if late_max_us is not None:
        n = 150_000 if ticks is None else int(ticks)
        if n < 2:
            raise ValueError(f"ticks={ticks!r}: at least 2")
        pts.append((1.0 - 1.0 / n, late_max_us))
    work = [(0.5, work_p50_us)] + ([] if work_p99_us is None else [(0.99, work_p99_us)])
    return TimingModel(Quantiles(tuple((p, v * 1e-6) for p, v in pts)),
                       Quantiles(tuple((p, v * 1e-6) for p, v in work)), source)


_FIGURES = ("late_p50_us", "late_p99_us", "late_p999_us", "late_max_us", "late_over_period",
            "ticks", "work_p50_us", "work_p99_us", "period_us")


def from_dict(doc: dict, source: str = "") -> TimingModel:
    """A model from a parsed file (see :func:`load`)."""
    if not isinstance(doc, dict):
        raise ValueError("a timing model is a mapping")
    if "lateness_us" in doc:                         # raw samples
        lat = doc["lateness_us"]
        work = doc.get("work_us", [0.0])
        if not isinstance(lat, list) or not lat or not isinstance(work, list) or not work:
            raise ValueError("lateness_us and work_us: non-empty lists of microseconds")
        return TimingModel(Quantiles(samples=tuple(v * 1e-6 for v in lat)),
                           Quantiles(samples=tuple(v * 1e-6 for v in work)), source)
    flat = doc.get("timing", doc)
    if not isinstance(flat, dict) or "late_p50_us" not in flat:
        raise ValueError("no late_p50_us (a timing model needs at least the median lateness: "
                         "late_p50_us, late_p99_us, late_p999_us, late_max_us, "
                         "late_over_period, ticks, work_p50_us, work_p99_us, period_us)")
    kw = {}
    for k in _FIGURES:
        if flat.get(k) is not None:
            v = flat[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0:
                raise ValueError(f"{k}={v!r}: a finite number >= 0")
            kw[k] = v
    return from_figures(source=source, **kw)


def load(path: str) -> TimingModel:
    """A model from a JSON or YAML file (module docstring); ``ValueError`` with one line."""
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except OSError as exc:
        raise ValueError(f"timing model {path}: {exc.strerror}") from None
    try:
        doc = json.loads(text)
    except ValueError:
        import yaml
        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f", line {mark.line + 1}" if mark is not None else ""
            what = getattr(exc, "problem", None) or "unreadable"
            raise ValueError(f"timing model {path}: neither JSON nor YAML ({what}{where})") \
                from None
    try:
        return from_dict(doc, source=os.path.basename(path))
    except ValueError as exc:
        raise ValueError(f"timing model {path}: {exc}") from None


# --- judging gains under a model ---------------------------------------------------------------

#: the seeds of the runs a tuner judges a candidate by (common to every candidate)
SEEDS = (1, 2, 3)
#: the starvation goals (issue "Goals"; bench.starvation): motion <= max(floor, ratio x oracle)
MOTION_FLOOR_M, MOTION_RATIO, REST_MAX_M = 1e-6, 1.2, 0.1e-6
_FINAL_S = 0.05           # the last 50 ms: the final dwell (the bench's stable rule)


#: the delay margin: gains must also hold when every command takes effect this many times the
#: model's median delay (lateness + work) after its sample, on every tick (a phase margin: a
#: set tuned to the edge rings when the host is a little slower than the model)
DELAY_MARGIN = 2.0


def margin_delay_s(model: TimingModel, factor: float = DELAY_MARGIN) -> float:
    """The constant delay of the delay margin: ``factor`` x (median lateness + median work)."""
    return factor * float(model.lateness.value(0.5) + model.work.value(0.5))


def constant_delay(delay_s: float) -> TimingModel:
    """Every tick ``delay_s`` late: its command ``delay_s`` after its sample, none skipped
    (``delay_s`` < a period)."""
    return TimingModel(Quantiles(samples=(float(delay_s),)), source=f"{delay_s * 1e6:.0f} us")


def starvation_goal_m(where: str, oracle_m: float) -> float:
    """The goal of a starvation cell: ``motion`` <= max(1 um, 1.2 x oracle), rest <= 0.1 um."""
    if where == "motion":
        return max(MOTION_FLOOR_M, MOTION_RATIO * oracle_m)
    return REST_MAX_M


def run_metrics(run, trajectory, v_min: float, v_max: float) -> dict:
    """The tracking metrics (:func:`~piezo_control.core.metrics.tracking_metrics`, the lockstep
    bench's) of a :class:`~piezo_control.realtime.starvation.Run`'s rows up to the trajectory's
    end: the true position against ``trajectory`` at each sample's instant (as the lockstep
    run and the starvation cells judge it); plus ``final_error_m`` (the last 50 ms),
    ``finite`` and the loop's ``late_ticks``."""
    from piezo_control.core.metrics import tracking_metrics
    from piezo_control.realtime.handover import SAMPLE_FIELDS, stamps_ns
    col = {n: i for i, n in enumerate(SAMPLE_FIELDS)}
    rows = run.rows
    t = stamps_ns(rows) * 1e-9
    keep = t <= trajectory.duration + 1e-12
    rows, t = rows[keep], t[keep]
    x, v = rows[:, col["x_true"]], rows[:, col["v_in"]]
    ref = np.array([trajectory.sample(float(s)) for s in t]).reshape(-1, 3)
    x_d = ref[:, 0]
    m = tracking_metrics(t, x, x_d, ref[:, 1], ref[:, 2], voltage=v,
                         saturated=(v >= v_max) | (v <= v_min))
    final = t >= t[-1] - _FINAL_S if len(t) else keep[:0]
    m["final_error_m"] = float(np.max(np.abs(x[final] - x_d[final]))) if final.any() \
        else math.inf
    m["finite"] = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(v)))
    m["late_ticks"] = int(run.loop.late_ticks)
    return m


def timed_runs(controller_values: dict, trajectory, model: TimingModel, seeds=SEEDS, *,
               driver_values: dict | None = None, factory=None, stop_above: float = math.inf
               ) -> list:
    """The real loop (:func:`~piezo_control.realtime.starvation.run`, under an ideal clock) over
    ``trajectory`` once per seed, every deadline as late as ``model`` draws it; each run's
    :func:`run_metrics`. Stops after the first run whose max error in motion exceeds
    ``stop_above`` (a tuner's candidate already worse than its best)."""
    from piezo_control.realtime import starvation as sv
    period_ns = round(1e9 / controller_values["fs"])
    n = round(trajectory.duration * 1e9) // period_ns + 8
    out = []
    for seed in seeds:
        run = sv.run(controller_values, trajectory, driver_values=driver_values,
                     factory=factory, lateness=model.hook(period_ns, n, seed))
        m = run_metrics(run, trajectory, controller_values["v_min"],
                        controller_values["v_max"])
        m["seed"] = seed
        out.append(m)
        if not m["max_abs_error_motion_m"] <= stop_above:
            break
    return out


def starvation_cells(controller_values: dict, trajectory, *, driver_values: dict | None = None,
                     factory=None, seeds=None, first_miss: bool = False) -> list:
    """The starvation table (:func:`~piezo_control.realtime.starvation.table`: the same cells,
    seeds and figures) with each run cut at its window's end, which changes none of them (a
    run's rows up to an instant do not depend on where it stops); every row with its goal and
    whether it is met. ``first_miss``: stop at the first cell that misses its goal."""
    from piezo_control.realtime import starvation as sv
    from piezo_control.realtime import driver as drivers
    seeds = sv.SEEDS if seeds is None else seeds
    factory = factory or drivers.load("sim")
    ends = [start + sv.DURATION_S + sv.AFTER_S for _, start in sv.PLACES]
    reference = sv.run(controller_values, trajectory, driver_values=driver_values,
                       factory=factory, duration_s=max(ends) + 0.01)
    out = []
    for where, start in sv.PLACES:
        t1 = start + sv.DURATION_S + sv.AFTER_S
        for lo, hi in sv.BURSTS:
            b = sv.Burst(start, sv.DURATION_S, lo, hi)
            loop_e, oracle_e = [], []
            for seed in seeds:
                got = sv.run(controller_values, trajectory, driver_values=driver_values,
                             factory=factory, lateness=sv.Lateness([b], seed=seed),
                             duration_s=t1 + 0.005)
                loop_e.append(got.error_m(trajectory, start, t1))
                t, x = sv.oracle(reference, got.ticks_ns, trajectory,
                                 driver_values=driver_values, factory=factory)
                oracle_e.append(sv._max_error(t, x, trajectory, start, t1))
            row = {"where": where, "burst": b.label, "loop_m": max(loop_e),
                   "oracle_m": max(oracle_e), "loop_seeds_m": loop_e,
                   "oracle_seeds_m": oracle_e}
            row["goal_m"] = starvation_goal_m(where, row["oracle_m"])
            row["met"] = bool(row["loop_m"] <= row["goal_m"])
            out.append(row)
            if first_miss and not row["met"]:
                return out
    return out


#: this machine quiet: the worst of each figure over the three quiet runs of
#: ``python -m bench.realtime`` (BENCHMARKS section 9, 2026-12-22; their figures are kept in
#: bench/results/timing_quiet.json)
QUIET = from_figures(late_p50_us=29.1, late_p99_us=95.5, late_p999_us=752.3,
                     late_max_us=3811.7, late_over_period=0.00157, ticks=150_000,
                     work_p50_us=59.3, work_p99_us=91.1, source="this machine, quiet "
                     "(timing.QUIET)")
_LATE_BUSY = 0.0145       # the 5-minute run under ~3 % steal: ticks more than a period late
_ON_TIME = (1.0 - _LATE_BUSY) / (1.0 - 0.00157)   # QUIET's on-time quantiles, rescaled
#: this machine busy (the default, module docstring): the ticks on time as QUIET's (its p50 and
#: p99 at ``p x (1 - 0.0145) / (1 - 0.00157)``), late ones as often and as late as the 5-minute
#: real-time run under ~3 % steal had them (``python -m piezo_sim.graph --realtime --duration
#: 300 --record``: 1.45 % more than a period late, the worst 12.5 ms of 750000 ticks, 97.1 % of
#: the grid sampled); its p99.9 was not recorded: 1.8 ms makes the model sample 97.1 % of the
#: grid too (each tick late by L skips floor(L / T) deadlines)
DEFAULT = TimingModel(
    Quantiles(((0.5 * _ON_TIME, 29.1e-6), (0.99 * _ON_TIME, 95.5e-6),
               (1.0 - _LATE_BUSY, T_DEFAULT_S), (0.999, 1.8e-3), (1.0 - 1.0 / 750_000, 12.5e-3))),
    QUIET.work, source="this machine, busy (timing.DEFAULT)")

def named(text: str) -> "TimingModel | None":
    """The model a parameter or an option names: ``busy`` (:data:`DEFAULT`), ``quiet``
    (:data:`QUIET`), ``none`` (None: lockstep only) or a file for :func:`load`;
    ``ValueError`` with one line."""
    key = text.strip()
    if key in ("", "busy"):
        return DEFAULT
    if key == "quiet":
        return QUIET
    if key == "none":
        return None
    return load(key)


__all__ = ["DEFAULT", "DELAY_MARGIN", "QUIET", "constant_delay", "margin_delay_s", "named", "MOTION_FLOOR_M", "MOTION_RATIO", "Quantiles", "REST_MAX_M", "SEEDS",
           "TickLateness", "TimingModel", "from_dict", "from_figures", "load", "run_metrics",
           "starvation_cells", "starvation_goal_m", "timed_runs"]

"""From a recorded response to the controller's parameter file: fit, tune, write, draw.

:func:`identify` fits eq. (2) + Bouc-Wen (:func:`~piezo_control.identification.fit.fit`), tunes
the law's gains on the identified model within its intervals
(:class:`~piezo_control.identification.tuning.Tuner`, budget :data:`~piezo_control.
identification.tuning.BUDGET` with ``n_random`` random candidates), writes the YAML (refused
unless (32)/(34) and m* > 0 hold over the intervals) and the two PNGs. Every failure is an
:class:`~piezo_control.identification.fit.IdentificationError` raised before anything is
written. A position that is NaN is a grid instant whose sample was not read
(:func:`~piezo_control.identification.data.on_grid`): the model is driven through it by the
voltage held there and fitted without it. :func:`cli` is the offline entry (``identify --bag BAG``,
``python -m piezo_control.identification``). No rclpy.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from piezo_control.identification.fit import IdentificationError, fit
from piezo_control.identification.tuning import BUDGET, Tuner, uncertainty
from piezo_control.identification.write import yaml_text
from piezo_control.realtime.timing import DEFAULT as DEFAULT_TIMING
from piezo_control.realtime.timing import load as load_timing

PROG = "identify"


def identify(t, v, x, *, tau: float, params_file: str, figures: str = "",
             source: str = "the stage", n_random: int = BUDGET["n_random"],
             n_starts: int = BUDGET["n_starts"], log=None, lag: float = 0.0,
             timing_model=DEFAULT_TIMING) -> dict:
    """Fit, tune and write; returns ``{"fit", "tuning", "params_file", "figures"}``. ``lag``:
    how long after their samples the commands took effect (s, the median; the real-time
    loop's read -> write), a dead time the fit models (``fit(delay=...)``). ``timing_model``:
    the host the gains are judged on (:mod:`piezo_control.realtime.timing`; None: lockstep
    only)."""
    say = log or (lambda s: None)
    T = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    delay = min(max(lag, 0.0), 0.5 * T)
    if delay > 0.0:
        say(f"the commands took effect {delay * 1e6:.0f} us (median) after their samples: "
            "fitted as that dead time")
    x = x_read = np.asarray(x, dtype=float)
    valid = np.isfinite(x)
    if not valid.all():
        missing = int((~valid).sum())
        if not valid.any():
            raise IdentificationError("no position sample was recorded")
        say(f"{missing} of {len(x)} grid samples were not read (late ticks): the model is "
            "driven through them by the voltage held there and fitted without them")
        idx = np.arange(len(x))
        x = np.interp(idx, idx[valid], x[valid])   # (for the fit's start point only)
    r = fit(t, v, x, tau=tau, valid=None if valid.all() else valid, delay=delay)
    for n in r.notes:
        say(n)
    box, rel = uncertainty(r)
    try:
        res = Tuner(r.model, box, rel, fs=r.fs, tau=tau, timing_model=timing_model,
                    **{**BUDGET, "n_random": n_random, "n_starts": n_starts}).search()
    except ValueError as exc:
        raise IdentificationError(f"no gains: {exc}") from None
    if not res.get("ok"):
        raise IdentificationError(f"no gains: {res.get('reason')}; no parameters written")
    text = yaml_text(r, res["gains"], source)       # refuses failed checks before any write
    paths = []
    if figures:
        from piezo_control.identification.plots import draw
        paths = draw(r, t, v, x_read, figures)
    with open(params_file, "w", encoding="utf-8") as fh:
        fh.write(text)
    say(f"wrote {params_file}" + (f", {', '.join(paths)}" if paths else ""))
    return {"fit": r, "tuning": res, "params_file": params_file, "figures": paths}


def parser() -> argparse.ArgumentParser:
    """The arguments of :func:`cli`, the offline form ``identify --bag BAG ...``."""
    ap = argparse.ArgumentParser(prog=PROG, description="identify a stage from a recorded bag "
                                 "and write controller parameters (eq. 2 + Bouc-Wen)")
    ap.add_argument("--bag", required=True, help="bag with 'position' and 'voltage'")
    ap.add_argument("--params-file", default="identified.yaml")
    ap.add_argument("--figures", default="identified", help="PNG prefix ('' for none)")
    ap.add_argument("--amplifier-bandwidth-hz", type=float, default=5000.0,
                    help="the amplifier's bandwidth (0: ideal)")
    ap.add_argument("--joint", default=None)
    ap.add_argument("--source", default=None)
    ap.add_argument("--n-random", type=int, default=BUDGET["n_random"])
    ap.add_argument("--n-starts", type=int, default=BUDGET["n_starts"])
    ap.add_argument("--timing", default=None, metavar="FILE|none",
                    help="the host's timing model the gains are judged under (lateness "
                    "figures, JSON or YAML: piezo_control.realtime.timing.load; 'none': "
                    "lockstep only; default: the built-in one)")
    return ap


def cli(argv=None) -> int:
    """``identify --bag BAG [--params-file F] [--figures P] [--amplifier-bandwidth-hz HZ]``."""
    ap = parser()
    a = ap.parse_args(argv)
    model = DEFAULT_TIMING
    if a.timing == "none":
        model = None
    elif a.timing is not None:
        try:
            model = load_timing(a.timing)
        except ValueError as exc:
            ap.error(str(exc))
    from piezo_control.identification.data import load_response
    tau = 0.0 if a.amplifier_bandwidth_hz <= 0 else 1 / (2 * math.pi * a.amplifier_bandwidth_hz)
    try:
        t, v, x, lag = load_response(a.bag, a.joint, with_lag=True)
        out = identify(t, v, x, tau=tau, params_file=a.params_file, figures=a.figures,
                       source=a.source or a.bag, n_random=a.n_random, n_starts=a.n_starts,
                       log=lambda s: print(f"{PROG}: {s}", file=sys.stderr), lag=lag,
                       timing_model=model)
    except IdentificationError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    m = out["fit"].model
    print(f"{PROG}: k = {m.k:.6g} V/m, b = {m.b:.6g} V s/m, m = {m.m:.4g} V s^2/m "
          f"(determined: {out['fit'].determined['m']}), gains in {a.params_file}")
    return 0


__all__ = ["cli", "identify", "parser"]

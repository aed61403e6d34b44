"""From a recorded response to the controller's parameter file: fit, tune, write, draw.

:func:`identify` fits eq. (2) + Bouc-Wen (:func:`~piezo_control.identification.fit.fit`), tunes
the law's gains on the identified model within its intervals
(:class:`~piezo_control.identification.tuning.Tuner`, budget :data:`~piezo_control.
identification.tuning.BUDGET` with ``n_random`` random candidates), writes the YAML (refused
unless (32)/(34) and m* > 0 hold over the intervals) and the two PNGs. Every failure is an
:class:`~piezo_control.identification.fit.IdentificationError` raised before anything is
written. A position that is NaN is a grid instant whose sample was not read
(:func:`~piezo_control.identification.data.on_grid`): the model is driven through it by the
voltage held there and fitted without it; so are the readings the sensor clipped
(:func:`clipped`); each command is modelled from the instant it took effect (``commands``).
:func:`identify_joints` does the same for each joint of a stage identified joint after joint
(every joint's fit, tuning and checks those of one joint) and writes one file of them all
(:func:`~piezo_control.identification.write.joints_yaml_text`); one joint's failure writes
nothing. :func:`cli` is the offline entry (``identify --bag BAG``,
``python -m piezo_control.identification``; ``--joints x,y,z`` with the node's folder of a bag
per joint: its one file again). No rclpy.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from piezo_control.identification.fit import IdentificationError, fit
from piezo_control.identification.tuning import BUDGET, Tuner, uncertainty
from piezo_control.identification.write import joints_yaml_text, yaml_text
from piezo_control.realtime.timing import DEFAULT as DEFAULT_TIMING
from piezo_control.realtime.timing import named as named_timing

PROG = "identify"
CLIP_RUN = 5            # the same extreme reading this many samples in a row: the sensor clips


def identify(t, v, x, *, tau: float, params_file: str, figures: str = "",
             source: str = "the stage", n_random: int = BUDGET["n_random"],
             n_starts: int = BUDGET["n_starts"], log=None, commands=None,
             timing_model=DEFAULT_TIMING) -> dict:
    """Fit (:func:`fit_response`), tune and write; returns ``{"fit", "tuning", "params_file",
    "figures"}``. ``timing_model``: the host the gains are judged on
    (:mod:`piezo_control.realtime.timing`; None: lockstep only)."""
    say = log or (lambda s: None)
    r, res = _fit_and_tune(t, v, x, tau, commands, n_random, n_starts, say,
                           timing_model=timing_model)
    text = yaml_text(r, res["gains"], source)       # refuses failed checks before any write
    paths = []
    if figures:
        from piezo_control.identification.plots import draw
        paths = draw(r, t, v, np.asarray(x, dtype=float), figures)
    with open(params_file, "w", encoding="utf-8") as fh:
        fh.write(text)
    say(f"wrote {params_file}" + (f", {', '.join(paths)}" if paths else ""))
    return {"fit": r, "tuning": res, "params_file": params_file, "figures": paths}


def _fit_and_tune(t, v, x, tau, commands, n_random, n_starts, say,
                  timing_model=DEFAULT_TIMING, **kw):
    r = fit_response(t, v, x, tau=tau, commands=commands, log=say, **kw)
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
    return r, res


def identify_joints(responses: dict, *, tau: float, params_file: str, stage_driver: str,
                    figures: str = "", source: str = "the stage",
                    n_random: int = BUDGET["n_random"], n_starts: int = BUDGET["n_starts"],
                    log=None, profile: bool = True, timing_model=DEFAULT_TIMING) -> dict:
    """Every joint of ``responses`` (``{joint: (t, v, x, commands)}``, in the controller's
    ``joints`` order) fitted and tuned as :func:`identify` does one, then one file of them
    all; ``figures``: ``<figures>_<joint>_*.png``; ``profile=False``: Jacobian intervals only
    (quicker, for checks of the estimates). Returns ``{"joints": {joint: {"fit", "tuning",
    "figures"}}, "params_file"}``; an :class:`IdentificationError` naming the joint writes
    nothing."""
    say = log or (lambda s: None)
    out = {}
    for joint, (t, v, x, commands) in responses.items():
        said = lambda s, j=joint: say(f"joint {j!r}: {s}")   # noqa: E731
        try:
            r, res = _fit_and_tune(t, v, x, tau, commands, n_random, n_starts, said,
                                   timing_model=timing_model, profile=profile)
        except IdentificationError as exc:
            raise IdentificationError(f"joint {joint!r}: {exc}") from None
        out[joint] = {"fit": r, "tuning": res, "figures": [], "response": (t, v, x)}
        m = r.model
        said(f"k = {m.k:.6g} V/m, b = {m.b:.6g} V s/m, m = {m.m:.4g} V s^2/m")
    text = joints_yaml_text([(j, o["fit"], o["tuning"]["gains"]) for j, o in out.items()],
                            source, stage_driver)   # refuses failed checks before any write
    paths = []
    if figures:
        from piezo_control.identification.plots import draw
        for joint, o in out.items():
            t, v, x = o.pop("response")
            o["figures"] = draw(o["fit"], t, v, np.asarray(x, dtype=float),
                                f"{figures}_{joint}")
            paths += o["figures"]
    for o in out.values():
        o.pop("response", None)
    with open(params_file, "w", encoding="utf-8") as fh:
        fh.write(text)
    say(f"wrote {params_file} ({', '.join(out)})" + (f", {', '.join(paths)}" if paths else ""))
    return {"joints": out, "params_file": params_file}


def fit_response(t, v, x, *, tau: float, commands=None, log=None, **kw):
    """The fit of a recorded response as :func:`identify` makes it: a NaN position (a grid
    sample not read) and the readings :func:`clipped` by the sensor are left out, and the
    ``commands`` at the instants they took effect (:class:`~piezo_control.identification.
    model.Commands` of :func:`~piezo_control.identification.data.on_grid`: the real-time
    loop's late writes) are modelled exactly; ``kw`` go to
    :func:`~piezo_control.identification.fit.fit`."""
    say = log or (lambda s: None)
    if commands is not None and len(commands.inside):
        late = commands.inside * 1e6
        say(f"{len(late)} commands took effect inside their intervals (median "
            f"{np.median(late):.0f} us, at most {late.max():.0f} us after the interval's "
            "start): each modelled from its own instant")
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
    clip = clipped(x_read)
    if clip.any():
        ends = ", ".join(f"{u * 1e6:.4g} um" for u in np.unique(x_read[clip]))
        say(f"{int(clip.sum())} readings at the end of the sensor's range ({ends}) left out "
            "of the fit: the stage was beyond it")
        valid &= ~clip
    return fit(t, v, x, tau=tau, valid=None if valid.all() else valid, commands=commands,
               **kw)


def clipped(x) -> np.ndarray:
    """The readings clipped by the sensor's range: those at the record's lowest (highest) value
    where that value is held for at least :data:`CLIP_RUN` samples in a row somewhere (a reading
    with noise does not repeat its extreme that often; the stage beyond the range does, at rest
    before and after the excitation), all of them, also those alone on the way through the
    range's end."""
    x = np.asarray(x, dtype=float)
    out = np.zeros(len(x), bool)
    ok = np.isfinite(x)
    if not ok.any():
        return out
    for end in (np.min(x[ok]), np.max(x[ok])):
        at = x == end
        run = np.convolve(at, np.ones(CLIP_RUN, int), mode="valid")
        if len(run) and run.max() >= CLIP_RUN:
            out |= at
    return out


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
    ap.add_argument("--joints", default=None, help="several joints, comma-separated, in the "
                    "controller's order: BAG is the identify node's folder of a bag per joint "
                    "(BAG/<joint>), and one file of them all is written")
    ap.add_argument("--stage-driver", default=None, help="with --joints: the stage driver "
                    "they were identified through (the file's stage_driver)")
    ap.add_argument("--source", default=None)
    ap.add_argument("--n-random", type=int, default=BUDGET["n_random"])
    ap.add_argument("--n-starts", type=int, default=BUDGET["n_starts"])
    ap.add_argument("--timing", default="busy", metavar="busy|quiet|none|FILE",
                    help="the host's timing model the gains are judged under: busy (the "
                    "default, piezo_control.realtime.timing.DEFAULT), quiet, none (lockstep "
                    "only) or a file of the host's lateness figures (JSON or YAML: "
                    "piezo_control.realtime.timing.load)")
    return ap


def cli(argv=None) -> int:
    """``identify --bag BAG [--params-file F] [--figures P] [--amplifier-bandwidth-hz HZ]``."""
    ap = parser()
    a = ap.parse_args(argv)
    try:
        a.timing_model = named_timing(a.timing)
    except ValueError as exc:
        ap.error(str(exc))
    from piezo_control.identification.data import load_response
    tau = 0.0 if a.amplifier_bandwidth_hz <= 0 else 1 / (2 * math.pi * a.amplifier_bandwidth_hz)
    say = lambda s: print(f"{PROG}: {s}", file=sys.stderr)   # noqa: E731
    if a.joints is not None:
        return _cli_joints(a, tau, say)
    try:
        t, v, x, commands = load_response(a.bag, a.joint)
        out = identify(t, v, x, tau=tau, params_file=a.params_file, figures=a.figures,
                       source=a.source or a.bag, n_random=a.n_random, n_starts=a.n_starts,
                       log=say, commands=commands, timing_model=a.timing_model)
    except IdentificationError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    m = out["fit"].model
    print(f"{PROG}: k = {m.k:.6g} V/m, b = {m.b:.6g} V s/m, m = {m.m:.4g} V s^2/m "
          f"(determined: {out['fit'].determined['m']}), gains in {a.params_file}")
    return 0


def _cli_joints(a, tau: float, say) -> int:
    """``identify --bag FOLDER --joints x,y,z --stage-driver D``: the node's file again."""
    import os

    from piezo_control.identification.data import load_response
    joints = [j.strip() for j in a.joints.split(",") if j.strip()]
    if len(joints) < 2 or len(set(joints)) != len(joints) or not a.stage_driver:
        say("--joints needs two or more distinct names and --stage-driver (the driver they "
            "were identified through)")
        return 2
    try:
        responses = {j: load_response(os.path.join(a.bag, j)) for j in joints}
        identify_joints(responses, tau=tau, params_file=a.params_file,
                        stage_driver=a.stage_driver, figures=a.figures,
                        source=a.source or a.bag, n_random=a.n_random, n_starts=a.n_starts,
                        log=say, timing_model=a.timing_model)
    except IdentificationError as exc:
        say(str(exc))
        return 2
    return 0


__all__ = ["CLIP_RUN", "cli", "clipped", "fit_response", "identify", "identify_joints",
           "parser"]

"""Turn a recorded bag into the paper's metrics and figures (Section VII, Figs. 3-6).

    analyze BAG [--out DIR] [--namespace NS] [--boundary-layer DELTA] [--v-min V] [--v-max V]
                [--late-window MS]
    python -m piezo_control.analysis.analyze BAG ...

``BAG`` is a rosbag2 folder (or its ``.mcap`` file) written by the ``recorder`` node or by
``ros2 bag record``; :mod:`piezo_control.analysis.bag` rebuilds the samples from it. The metrics
are ``piezo_control.core.metrics.tracking_metrics`` of those samples, the function the in-process
runner uses, so a lockstep bag and ``piezo_sim.core.loop.run`` of the same config give the same
numbers (of the true position in lockstep; of the measured one when the bag's ground truth is
thinned, as real time's is by default, with the true position's error at the samples that have
it beside, ``*_true_m``): printed as a table and written to ``DIR/metrics.json``, with the figures
(:mod:`piezo_control.analysis.figures`) in ``DIR/fig3_desired_trajectory.png`` ... ``fig6_*.png``.
Delta of Fig. 5 is not in the bag (``--boundary-layer``, default the paper's 0.16 m/s). A bag of
the real-time loop (``~/samples``) also separates the host from the controller
(:mod:`piezo_control.analysis.host`): the error in the windows that follow its late ticks
(``--late-window``, default 10 ms) and outside them, the share of the squared error inside;
Fig. 5 draws the error in those windows in a colour of its own. Exit
codes: 0 success, 2 (one line on stderr) for a path that is no bag, a bag its recorder never
closed (the line names ``reindex BAG``, :mod:`piezo_control.recording.reindex`), a bag without
the needed topics, an empty bag or no sample to analyse. A split bag (``NAME_0.mcap``,
``NAME_1.mcap``, ...) is read as one, compressed chunks as they are.

A bag of a loop of several joints (one controller, ``joints``) is analysed per joint
(:func:`analyze_joints`): each joint's table, ``DIR/<joint>/metrics.json`` and figures, from
the trajectory's start on (``joints.trajectory_start_ns``), and the XY path of two of them
(``--xy``, default ``x,y`` when the loop has both, else its first two:
:mod:`piezo_control.analysis.xy`) as ``DIR/xy_path.png``, with ``DIR/metrics.json`` holding
every joint's numbers and the path's. ``--joint J`` analyses one joint as a one-joint bag.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from piezo_control.analysis import xy
from piezo_control.analysis.bag import (AnalysisError, BagData, Topics, find_topics,
                                        load_bag, true_error_metrics)
from piezo_control.analysis.joints import load_joints
from piezo_control.analysis.figures import (FIGURE_AXES, FIGURE_FILES,
                                            PAPER_BOUNDARY_LAYER, make_figures)
from piezo_control.analysis.host import DEFAULT_WINDOW_S, after_late, host_metrics, summary_lines
from piezo_control.core.metrics import format_table, tracking_metrics
# the one decoder of the loop's messages, the one the bag reading uses
from piezo_control.interfaces.messages import parse_position, parse_setpoints

__all__ = ["AnalysisError", "BagData", "Topics", "find_topics", "load_bag", "load_joints",
           "analyze_joints", "xy_joints", "compute_metrics",
           "true_error_metrics", "make_figures", "write_outputs", "default_out_dir", "main",
           "FIGURE_FILES", "FIGURE_AXES", "parse_position", "parse_setpoints"]

DEFAULT_V_MIN = -20.0        # amplifier output range (V), Section VI
DEFAULT_V_MAX = 120.0


# --- metrics -----------------------------------------------------------------------------------

def compute_metrics(data: BagData, *, boundary_layer: float = PAPER_BOUNDARY_LAYER,
                    v_min: float = DEFAULT_V_MIN, v_max: float = DEFAULT_V_MAX,
                    late_window: float = DEFAULT_WINDOW_S) -> dict:
    """``tracking_metrics`` of the samples (same definitions as the in-process runner) plus
    where each signal came from, with the controller state sigma against Delta, and with the
    real-time loop's late ticks the host's windows apart (``host.host_metrics``)."""
    v = data.voltage
    if v is not None and np.isnan(v).any():
        v = v[~np.isnan(v)] if (~np.isnan(v)).any() else None
    sat = data.terms.get("saturated")
    if sat is not None and np.isnan(sat).any():
        sat = None
    if sat is None and data.voltage is not None and not np.isnan(data.voltage).any():
        sat = (data.voltage >= v_max) | (data.voltage <= v_min)
    m = tracking_metrics(data.t, data.x, data.x_d, data.x_d_dot, data.x_d_ddot,
                         voltage=v, saturated=sat)
    m["x_source"] = data.x_source
    if data.x_source != "ground_truth" and data.x_true is not None:
        m.update(true_error_metrics(data.t, data.x_true, data.x_d, data.x_d_dot,
                                    data.x_d_ddot))
    m["voltage_source"] = data.voltage_source
    m["namespace"] = data.topics.namespace
    m["boundary_layer_m_s"] = boundary_layer
    sigma = data.terms.get("sigma")
    if sigma is not None and not np.isnan(sigma).all():
        s = np.abs(sigma[~np.isnan(sigma)])
        m["max_abs_sigma_m_s"] = float(s.max())
        m["share_within_boundary_layer"] = float(np.mean(s <= boundary_layer))
    if data.late_tick_ns is not None:
        m.update(host_metrics(data.t, data.t_ns, data.error, data.x_d_dot, data.x_d_ddot,
                              data.late_tick_ns, late_window))
    return m


# --- outputs -----------------------------------------------------------------------------------

def _jsonable(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN: "nothing to report" becomes null
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return _jsonable(value.item())
    return value


def write_outputs(data: BagData, metrics: dict, out_dir: str, *,
                  boundary_layer: float = PAPER_BOUNDARY_LAYER, figures: bool = True,
                  late_window: float = DEFAULT_WINDOW_S) -> dict:
    """Write ``metrics.json`` and the PNGs into ``out_dir`` (created); return the paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = {}
    doc = {k: _jsonable(v) for k, v in metrics.items()}
    doc["bag"] = os.path.abspath(data.bag)
    doc["topics"] = {role: getattr(data.topics, role) for role in
                     ("position", "setpoint", "voltage", "state", "ground_truth")}
    doc["notes"] = list(data.notes)
    p = os.path.join(out_dir, "metrics.json")
    with open(p, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=2, sort_keys=True)
        fh.write("\n")
    paths["metrics"] = p
    if figures:
        host = (None if data.late_tick_ns is None else
                after_late(data.t_ns, data.late_tick_ns, late_window))
        for key, fig in make_figures(data, boundary_layer=boundary_layer, host=host).items():
            p = os.path.join(out_dir, FIGURE_FILES[key])
            fig.savefig(p, dpi=110)
            paths[key] = p
    return paths


def xy_joints(joints, wanted: str | None = None) -> tuple:
    """The X and Y joints of ``joints``: ``wanted`` (``"X,Y"``), else ``x`` and ``y`` when
    both are there, else the first two; :class:`AnalysisError` for a name not among them."""
    joints = list(joints)
    if wanted:
        pair = tuple(p.strip() for p in wanted.split(","))
        bad = [p for p in pair if p not in joints]
        if len(pair) != 2 or bad or pair[0] == pair[1]:
            raise AnalysisError(f"--xy {wanted}: two distinct joints of the loop, 'X,Y' "
                                f"(joints: {', '.join(joints)})")
        return pair
    return ("x", "y") if {"x", "y"} <= set(joints) else tuple(joints[:2])


def analyze_joints(datas: dict, out_dir: str, *, xy_pair=None, figures: bool = True,
                   boundary_layer: float = PAPER_BOUNDARY_LAYER, v_min: float = DEFAULT_V_MIN,
                   v_max: float = DEFAULT_V_MAX, late_window: float = DEFAULT_WINDOW_S,
                   xy_start_ns: int | None = None) -> dict:
    """Analyse every joint of ``datas`` (``{joint: BagData}``, :func:`load_joints`) into
    ``out_dir/<joint>/`` and the XY path of ``xy_pair`` (default :func:`xy_joints`) into
    ``out_dir/xy_path.png``; write ``out_dir/metrics.json``. Returns ``{"joints": {joint:
    metrics}, "xy": the path (``xy.xy_path``) or None, "paths": {name: file}}``."""
    os.makedirs(out_dir, exist_ok=True)
    metrics, paths = {}, {}
    for j, d in datas.items():
        metrics[j] = compute_metrics(d, boundary_layer=boundary_layer, v_min=v_min,
                                     v_max=v_max, late_window=late_window)
        metrics[j]["joint"] = j
        write_outputs(d, metrics[j], os.path.join(out_dir, j), boundary_layer=boundary_layer,
                      figures=figures, late_window=late_window)
    pair = tuple(xy_pair) if xy_pair else xy_joints(datas)
    path = None
    if len(pair) == 2:
        start = xy_start_ns if xy_start_ns is not None else xy.motion_start_ns(datas.values())
        path = xy.xy_path(datas[pair[0]], datas[pair[1]], start)
        path["joints"] = pair
        paths["xy"] = os.path.join(out_dir, "xy_path.png")
        xy.xy_figure(path, paths["xy"], pair)
    first = next(iter(datas.values()))
    doc = {"bag": os.path.abspath(first.bag), "joints": {
        j: {k: _jsonable(v) for k, v in m.items()} for j, m in metrics.items()},
        "xy": None if path is None else dict(
            {k: _jsonable(v) for k, v in xy.numbers(path).items()}, joints=list(pair))}
    paths["metrics"] = os.path.join(out_dir, "metrics.json")
    with open(paths["metrics"], "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=2, sort_keys=True)
        fh.write("\n")
    return {"joints": metrics, "xy": path, "paths": paths}


def default_out_dir(bag: str) -> str:
    """``<bag>_analysis`` beside the bag folder (never inside it: it stays a clean rosbag2)."""
    p = Path(bag).resolve()
    if p.is_file():
        p = p.parent
    return str(p.parent / f"{p.name}_analysis")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="analyze", description=__doc__.splitlines()[0],
        epilog="Exit code 2 (one line on stderr) when the bag cannot be analysed.")
    parser.add_argument("bag", help="rosbag2 folder (or its .mcap file)")
    parser.add_argument("--out", default=None,
                        help="output folder for metrics.json and the figures "
                        "(default: BAG_analysis beside the bag)")
    parser.add_argument("--namespace", default=None,
                        help="axis to analyse when the bag holds several (e.g. /x)")
    parser.add_argument("--boundary-layer", type=float, default=PAPER_BOUNDARY_LAYER,
                        metavar="DELTA", help="controller's boundary layer Δ in m/s for Fig. 5 "
                        "(not in the bag; default: the paper's 0.16)")
    parser.add_argument("--v-min", type=float, default=DEFAULT_V_MIN,
                        help="output limit (V) for counting saturated samples without state")
    parser.add_argument("--v-max", type=float, default=DEFAULT_V_MAX,
                        help="output limit (V) for counting saturated samples without state")
    parser.add_argument("--late-window", type=float, default=DEFAULT_WINDOW_S * 1e3,
                        metavar="MS", help="real-time loop: the host's window after each late "
                        "tick, in ms (the late tick and this long after it; default 10)")
    parser.add_argument("--no-figures", action="store_true", help="metrics only")
    parser.add_argument("--joint", default=None,
                        help="a loop of several joints: analyse this one only, as a one-joint "
                        "bag")
    parser.add_argument("--xy", default=None, metavar="X,Y",
                        help="a loop of several joints: the joints of the XY path (default x,y "
                        "when the loop has both, else its first two)")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.boundary_layer) and args.boundary_layer > 0):
        print(f"analyze: error: --boundary-layer={args.boundary_layer}: must be > 0",
              file=sys.stderr)
        return 2
    if not (math.isfinite(args.late_window) and args.late_window >= 0):
        print(f"analyze: error: --late-window={args.late_window}: must be >= 0 ms",
              file=sys.stderr)
        return 2
    late_window = args.late_window * 1e-3
    try:
        datas = None if args.joint else load_joints(args.bag, args.namespace)
        if datas is not None and None not in datas:
            return _main_joints(args, datas, late_window)
        data = datas[None] if datas else load_bag(args.bag, args.namespace, args.joint)
        metrics = compute_metrics(data, boundary_layer=args.boundary_layer,
                                  v_min=args.v_min, v_max=args.v_max, late_window=late_window)
        out = args.out or default_out_dir(args.bag)
        paths = write_outputs(data, metrics, out, boundary_layer=args.boundary_layer,
                              figures=not args.no_figures, late_window=late_window)
    except AnalysisError as exc:
        print(f"analyze: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"analyze: error: cannot write the outputs: {exc}", file=sys.stderr)
        return 2
    _print_joint(data, metrics)
    print(f"output: {os.path.abspath(out)}")
    for key in ("metrics",) + tuple(FIGURE_FILES):
        if key in paths:
            print(f"  {os.path.basename(paths[key])}")
    return 0


def _main_joints(args, datas: dict, late_window: float) -> int:
    """``main`` for a loop of several joints: every joint, then the XY path."""
    out = args.out or default_out_dir(args.bag)
    try:
        res = analyze_joints(datas, out, xy_pair=xy_joints(datas, args.xy),
                             figures=not args.no_figures, boundary_layer=args.boundary_layer,
                             v_min=args.v_min, v_max=args.v_max, late_window=late_window)
    except AnalysisError as exc:
        print(f"analyze: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"analyze: error: cannot write the outputs: {exc}", file=sys.stderr)
        return 2
    for j, d in datas.items():
        print(f"joint {j}:")
        _print_joint(d, res["joints"][j])
        print()
    path = res["xy"]
    if path is not None:
        x, y = path["joints"]
        print(f"XY path ({x}, {y}), {path['samples']} samples from the first motion on: max "
              f"|error| {path['max_xy_error_um']:.4f} um, RMS {path['rms_xy_error_um']:.4f} um")
    print(f"output: {os.path.abspath(out)} (metrics.json, xy_path.png, "
          f"{', '.join(j + '/' for j in datas)})")
    return 0


def _print_joint(data: BagData, metrics: dict) -> None:
    """One joint's (or axis's) table and notes."""
    print(format_table(metrics))
    print(f"position from {data.x_source}, control input from {data.voltage_source or 'nothing'}"
          f", {len(data.t)} samples, namespace {data.topics.namespace}")
    if "true_samples" in metrics:
        um = {k: "n/a" if math.isnan(metrics[k]) else f"{metrics[k] * 1e6:.4f} um"
              for k in ("max_abs_error_motion_true_m", "max_abs_error_steady_true_m")}
        print(f"true position at {metrics['true_samples']} of them: max |error| "
              f"{um['max_abs_error_motion_true_m']} during motion, "
              f"{um['max_abs_error_steady_true_m']} at steady state")
    for line in summary_lines(metrics):
        print(line)
    for note in data.notes:
        print(f"note: {note}")


if __name__ == "__main__":
    sys.exit(main())

"""Turn a recorded bag into the paper's metrics and figures (Section VII, Figs. 3-6).

    analyze BAG [--out DIR] [--namespace NS] [--boundary-layer DELTA] [--v-min V] [--v-max V]
    python -m piezo_control.analysis.analyze BAG ...

``BAG`` is a rosbag2 folder (or its ``.mcap`` file) written by the ``recorder`` node or by
``ros2 bag record``. The samples are rebuilt from the message stamps:

* desired motion ``x_d, dx_d, ddx_d``: every point of the ``setpoint`` messages, at the
  stamp ``header.stamp + time_from_start`` (the time the point is for); in real time, where
  setpoint and sample stamps differ, the latest setpoint extrapolated to the sample's stamp
  as the controller does;
* position: the plant's ``~/ground_truth`` ``x`` when the bag has it (simulator), else the
  measured ``position`` (a real stage); both keyed by ``header.stamp``;
* controller terms (``sigma``, ``x_dot_hat``, ``v_in``, ``saturated``, ...): the controller's
  ``~/state``, keyed by the stamp of the measurement it answered;
* control input: ``v_in`` of the state when present, else the ``voltage`` topic (one command
  per measurement, in order; or, if the counts differ, the last measurement received before it).

In lockstep a sample is a stamp with both a position and a setpoint. The metrics are
``piezo_control.core.metrics.tracking_metrics`` of those samples, the very function the in-process
runner uses, so a lockstep bag and ``piezo_sim.core.loop.run`` of the same config give the same
numbers. They are printed as a table beside the paper's figures and written to
``DIR/metrics.json``; the figures go to ``DIR/fig3_desired_trajectory.png`` ... ``fig6_*.png``.

The boundary layer Delta of Fig. 5 is a controller parameter, not recorded in the bag: pass
``--boundary-layer`` when the controller ran with another value than the paper's 0.16 m/s.

Exit codes: 0 success, 2 for a path that is no bag, a bag without the needed topics, an empty
bag or no sample to analyse (one line on stderr, no traceback).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from piezo_control.core.metrics import format_table, tracking_metrics
from piezo_control.interfaces.messages import BadInput, parse_position, parse_setpoints
from piezo_control.core.timebase import seconds, stamp_ns

PAPER_BOUNDARY_LAYER = 0.16  # Delta (m/s), Section VI
DEFAULT_V_MIN = -20.0        # amplifier output range (V), Section VI
DEFAULT_V_MAX = 120.0

JOINT_STATE = "sensor_msgs/msg/JointState"
TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
FLOAT64 = "std_msgs/msg/Float64"

FIGURE_FILES = {
    "fig3": "fig3_desired_trajectory.png",
    "fig4": "fig4_position_velocity.png",
    "fig5": "fig5_sigma_error.png",
    "fig6": "fig6_control_input.png",
}
# Axes per figure (the tests count them): Fig. 3 position/velocity/acceleration; Fig. 4 position
# and velocity; Fig. 5 sigma and error; Fig. 6 control input and actual against desired.
FIGURE_AXES = {"fig3": 3, "fig4": 2, "fig5": 2, "fig6": 2}


class AnalysisError(ValueError):
    """The bag cannot be analysed; the message is the one line the command prints."""


@dataclass
class Topics:
    """The topics of one axis, as found in the bag (None when absent)."""

    namespace: str
    position: str | None = None
    setpoint: str | None = None
    voltage: str | None = None
    state: str | None = None
    ground_truth: str | None = None


@dataclass
class BagData:
    """Per-sample arrays rebuilt from a bag (one entry per sample, sorted by stamp)."""

    bag: str
    topics: Topics
    t_ns: np.ndarray
    t: np.ndarray              # s, timebase.seconds(t_ns)
    x_d: np.ndarray            # m
    x_d_dot: np.ndarray        # m/s
    x_d_ddot: np.ndarray       # m/s^2
    x: np.ndarray              # m, the position the error is taken of (true when available)
    x_source: str              # "ground_truth" or "measured"
    x_measured: np.ndarray | None = None
    x_true: np.ndarray | None = None
    x_dot_true: np.ndarray | None = None
    voltage: np.ndarray | None = None
    voltage_source: str | None = None
    terms: dict = field(default_factory=dict)   # controller state name -> array
    notes: list = field(default_factory=list)

    @property
    def error(self) -> np.ndarray:
        """Position tracking error e_p = x - x_d (m), the error of the paper's Fig. 5."""
        return self.x - self.x_d


# --- reading -----------------------------------------------------------------------------------

def _open_reader(path: str):
    from rosbags.rosbag2 import Reader

    p = Path(path)
    if not p.exists():
        raise AnalysisError(f"{path}: no such file or folder")
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        raise AnalysisError(f"{path}: not a rosbag2 bag (no metadata.yaml)")
    if p.is_file() and p.suffix not in (".mcap", ".db3"):
        raise AnalysisError(f"{path}: not a rosbag2 bag "
                            "(a folder with metadata.yaml or an .mcap file)")
    try:
        reader = Reader(p)
        reader.open()
    except Exception as exc:  # rosbags raises several types for a damaged or foreign file
        raise AnalysisError(f"{path}: not a readable rosbag2 bag ({exc})") from None
    return reader


def _namespace_of(topic: str, levels: int) -> str:
    """The namespace of ``topic`` after dropping its last ``levels`` name components."""
    parts = topic.strip("/").split("/")
    ns = "/".join(parts[:-levels]) if len(parts) > levels else ""
    return "/" + ns if ns else "/"


def find_topics(topic_types: dict, namespace: str | None = None) -> Topics:
    """Pick one axis' topics from ``{topic: msgtype}`` (several axes: ``namespace`` chooses).

    Roles are recognised by name and type: ``<ns>/position`` (JointState), ``<ns>/setpoint``
    (JointTrajectory), ``<ns>/voltage`` (Float64), ``<ns>/<controller>/state`` and
    ``<ns>/<plant>/ground_truth`` (JointState).
    """
    by_ns: dict = {}

    def put(ns, role, topic):
        entry = by_ns.setdefault(ns, Topics(ns))
        if getattr(entry, role) is None or topic.endswith("robust_adaptive_controller/state"):
            setattr(entry, role, topic)

    for topic, msgtype in sorted(topic_types.items()):
        name = topic.rsplit("/", 1)[-1]
        if name == "position" and msgtype == JOINT_STATE:
            put(_namespace_of(topic, 1), "position", topic)
        elif name == "setpoint" and msgtype == TRAJECTORY:
            put(_namespace_of(topic, 1), "setpoint", topic)
        elif name == "voltage" and msgtype == FLOAT64:
            put(_namespace_of(topic, 1), "voltage", topic)
        elif name == "state" and msgtype == JOINT_STATE and topic.count("/") >= 2:
            put(_namespace_of(topic, 2), "state", topic)
        elif name == "ground_truth" and msgtype == JOINT_STATE and topic.count("/") >= 2:
            put(_namespace_of(topic, 2), "ground_truth", topic)

    if namespace is not None:
        ns = "/" + namespace.strip("/") if namespace.strip("/") else "/"
        if ns not in by_ns:
            known = ", ".join(sorted(by_ns)) or "none"
            raise AnalysisError(f"no topics of namespace {ns} in the bag "
                                f"(namespaces found: {known})")
        return by_ns[ns]
    axes = [t for t in by_ns.values() if t.setpoint or t.position or t.ground_truth]
    if len(axes) > 1:
        raise AnalysisError("the bag holds several axes (" + ", ".join(t.namespace for t in axes)
                            + "): choose one with --namespace")
    return axes[0] if axes else Topics("/")


def _check_needed(topics: Topics, path: str, topic_types: dict) -> None:
    missing = []
    if topics.setpoint is None:
        missing.append("setpoint (trajectory_msgs/msg/JointTrajectory)")
    if topics.position is None and topics.ground_truth is None:
        missing.append("position (sensor_msgs/msg/JointState) or the plant's ground_truth")
    if missing:
        have = ", ".join(sorted(topic_types)) or "no topics"
        raise AnalysisError(f"{path}: bag lacks the topics needed for the analysis: "
                            + "; ".join(missing) + f" (it has: {have})")


def load_bag(path: str, namespace: str | None = None, joint: str | None = None) -> BagData:
    """Read ``path`` and rebuild the per-sample arrays; raise :class:`AnalysisError` if it can't."""
    from rosbags.typesys import Stores, get_typestore

    reader = _open_reader(path)
    try:
        topic_types = {name: info.msgtype for name, info in reader.topics.items()}
        topics = find_topics(topic_types, namespace)
        _check_needed(topics, path, topic_types)
        if reader.message_count == 0:
            raise AnalysisError(f"{path}: the bag is empty (0 messages)")
        store = get_typestore(Stores.ROS2_JAZZY)
        deser = store.deserialize_cdr
        roles = {topics.position: "position", topics.setpoint: "setpoint",
                 topics.voltage: "voltage", topics.state: "state",
                 topics.ground_truth: "ground_truth"}
        roles.pop(None, None)
        conns = [c for c in reader.connections if c.topic in roles]
        position: dict = {}     # stamp -> measured x
        position_order: list = []  # (bag time, stamp) in reception order
        truth_order: list = []     # the same for the ground truth (when there is no position)
        setpoint: dict = {}     # stamp -> (x_d, v, a)
        state: dict = {}        # stamp -> values
        state_names: tuple = ()
        truth: dict = {}        # stamp -> (x, x_dot)
        voltage: list = []      # (bag time, volts)
        duplicates = 0
        ignored = 0             # position/setpoint messages the controller would ignore
        parsers = {"position": parse_position, "setpoint": parse_setpoints}
        for conn, bag_t, raw in reader.messages(connections=conns):
            role = roles[conn.topic]
            msg = deser(raw, conn.msgtype)
            if role in parsers:
                try:     # the controller's rules: what it ignored is no sample here either
                    got = parsers[role](msg, joint)    # joint None: the one joint there is
                except BadInput:
                    ignored += 1
                    continue
                if role == "position":
                    k = got[0]
                    duplicates += k in position
                    position.setdefault(k, got[1])
                    position_order.append((bag_t, k))
                else:    # every point of the message (several when sent ahead)
                    for sp in got:
                        setpoint.setdefault(sp[0], sp[1:])
            elif role == "state":
                names = tuple(msg.name)
                if not state_names:
                    state_names = names
                if names == state_names:
                    state.setdefault(stamp_ns(msg.header.stamp),
                                     np.array(msg.position, dtype=float))
            elif role == "ground_truth":
                names = list(msg.name)
                if "x" in names:
                    i = names.index("x")
                    j = names.index("x_dot") if "x_dot" in names else None
                    k = stamp_ns(msg.header.stamp)
                    truth.setdefault(k, (float(msg.position[i]),
                                         float(msg.position[j]) if j is not None else math.nan))
                    truth_order.append((bag_t, k))
            else:
                voltage.append((bag_t, float(msg.data)))
    finally:
        reader.close()
    return _assemble(path, topics, position, position_order or truth_order, setpoint, state,
                     state_names, truth, voltage, duplicates, ignored)


def _assemble(path, topics, position, position_order, setpoint, state, state_names, truth,
              voltage, duplicates, ignored) -> BagData:
    notes = []
    source = truth if truth else position
    x_source = "ground_truth" if truth else "measured"
    if not truth:
        notes.append("no ground truth in the bag: the error is taken of the measured position")
    stamps, sp = _references(source, setpoint, notes)
    if not stamps:
        raise AnalysisError(
            f"{path}: no sample to analyse: no {('ground_truth' if truth else 'position')} "
            f"stamp at or after the first setpoint ({len(source)} positions, "
            f"{len(setpoint)} setpoints)")
    if duplicates:
        notes.append(f"{duplicates} position messages repeat an earlier stamp (first one kept)")
    if ignored:
        notes.append(f"{ignored} position/setpoint messages ignored (empty, non-finite, several "
                     "joints: the controller ignores them too)")
    t_ns = np.array(stamps, dtype=np.int64)
    # Time from the first sample (lockstep starts at 0, so this is the runner's own time base;
    # a real-time bag's stamps are epoch times, which make unreadable axes).
    t = np.array([seconds(k - stamps[0]) for k in stamps])
    if truth:
        tr = np.array([truth[k] for k in stamps])
        x_true, x_dot_true = tr[:, 0], tr[:, 1]
        x = x_true
    else:
        x_true = x_dot_true = None
        x = np.array([position[k] for k in stamps])
    x_measured = (np.array([position.get(k, math.nan) for k in stamps]) if position else None)

    terms: dict = {}
    if state:
        rows = [state.get(k) for k in stamps]
        have = sum(r is not None for r in rows)
        if have:
            nan_row = np.full(len(state_names), math.nan)
            mat = np.array([r if r is not None else nan_row for r in rows])
            terms = {name: mat[:, i] for i, name in enumerate(state_names)}
        if have < len(stamps):
            notes.append(f"controller state missing for {len(stamps) - have} of "
                         f"{len(stamps)} samples")
    else:
        notes.append("no controller state in the bag: sigma and the estimated velocity are not "
                     "shown, the control input comes from the voltage topic")

    v = None
    v_source = None
    if "v_in" in terms and not np.isnan(terms["v_in"]).any():
        v, v_source = terms["v_in"], "state v_in"
    elif voltage:
        v, v_source = _voltage_per_sample(stamps, position_order, voltage)
    if v is None:
        notes.append("no control input in the bag (no voltage topic, no controller state)")
    return BagData(path, topics, t_ns, t, sp[:, 0], sp[:, 1], sp[:, 2], x, x_source,
                   x_measured=x_measured, x_true=x_true, x_dot_true=x_dot_true,
                   voltage=v, voltage_source=v_source, terms=terms, notes=notes)


def _references(source: dict, setpoint: dict, notes: list) -> tuple:
    """Sample stamps and the reference ``(x_d, dx_d, ddx_d)`` at each.

    Lockstep: every sample stamp has a setpoint of the same stamp (the graph evaluates the
    trajectory at the measurement's stamp) and the samples are exactly those. Real time (or
    a real stage): stamps differ; each sample at or after the first setpoint takes the latest
    setpoint at or before it, evaluated at the sample's stamp the way the controller does
    (``trajectory.reference_at``: constant acceleration within two sample periods, held
    beyond).
    """
    exact = sorted(set(source) & set(setpoint))
    sp_stamps = sorted(setpoint)
    if not sp_stamps:
        return [], np.empty((0, 3))
    inside = [k for k in source if sp_stamps[0] <= k <= sp_stamps[-1]]
    if exact and len(exact) == len(inside):
        return exact, np.array([setpoint[k] for k in exact], dtype=float)
    from piezo_control.core.joint_trajectory import reference_of_points

    stamps = sorted(k for k in source if k >= sp_stamps[0])
    if len(stamps) < 2:
        return [], np.empty((0, 3))
    ref = reference_of_points((k, *setpoint[k]) for k in sp_stamps)
    refs = [ref.sample(k)[:3] for k in stamps]
    notes.append("setpoint stamps differ from the sample stamps (real time, or a planner's "
                 "knots): the reference at each sample interpolates the points with "
                 "joint_trajectory_controller's rules, as the controller does")
    return stamps, np.array(refs, dtype=float)


def _voltage_per_sample(stamps, position_order, voltage):
    """Map Float64 commands (no stamp) onto samples: in order when there is one per measurement,
    else the command received after a measurement answers it (zero-order hold until the next)."""
    volts = [v for _, v in voltage]
    received = [k for _, k in position_order]
    if len(volts) == len(received) and len(set(received)) == len(received):
        by_stamp = dict(zip(received, volts))
        return np.array([by_stamp.get(k, math.nan) for k in stamps]), "voltage topic (in order)"
    # Reception-time mapping: the latest measurement received at or before each command.
    pos_t = np.array([bt for bt, _ in position_order], dtype=np.int64)
    pos_k = [k for _, k in position_order]
    answer: dict = {}
    for bt, value in voltage:
        i = int(np.searchsorted(pos_t, bt, side="right")) - 1
        if i >= 0:
            answer[pos_k[i]] = value
    out = np.full(len(stamps), math.nan)
    last = math.nan
    for n, k in enumerate(stamps):
        last = answer.get(k, last)
        out[n] = last
    return out, "voltage topic (by reception time)"


# --- metrics -----------------------------------------------------------------------------------

def compute_metrics(data: BagData, *, boundary_layer: float = PAPER_BOUNDARY_LAYER,
                    v_min: float = DEFAULT_V_MIN, v_max: float = DEFAULT_V_MAX) -> dict:
    """``tracking_metrics`` of the samples (same definitions as the in-process runner) plus
    where each signal came from and, with the controller state, sigma against Delta."""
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
    m["voltage_source"] = data.voltage_source
    m["namespace"] = data.topics.namespace
    m["boundary_layer_m_s"] = boundary_layer
    sigma = data.terms.get("sigma")
    if sigma is not None and not np.isnan(sigma).all():
        s = np.abs(sigma[~np.isnan(sigma)])
        m["max_abs_sigma_m_s"] = float(s.max())
        m["share_within_boundary_layer"] = float(np.mean(s <= boundary_layer))
    return m


# --- figures -----------------------------------------------------------------------------------

UM, MM_S = 1e6, 1e3


def _note(ax, text):
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=9,
            color="0.35", wrap=True)


def make_figures(data: BagData, *, boundary_layer: float = PAPER_BOUNDARY_LAYER) -> dict:
    """The paper's Figs. 3-6 as matplotlib figures ``{"fig3": Figure, ...}`` (Agg backend).

    Every figure always has the axes listed in ``FIGURE_AXES``; a signal the bag lacks is
    replaced by what it has (true or desired velocity for the estimate) or by a note saying so.
    """
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure  # no pyplot: no global state, no display

    t = data.t
    figs = {}

    # Fig. 3: desired motion trajectory.
    f = Figure(figsize=(7, 7), layout="constrained")
    ax = f.subplots(3, 1, sharex=True)
    ax[0].plot(t, data.x_d * UM)
    ax[0].set_ylabel("desired position (µm)")
    ax[1].plot(t, data.x_d_dot * MM_S)
    ax[1].set_ylabel("desired velocity (mm/s)")
    ax[2].plot(t, data.x_d_ddot)
    ax[2].set_ylabel("desired acceleration (m/s²)")
    ax[2].set_xlabel("time (s)")
    f.suptitle("Fig. 3  Desired motion trajectory")
    figs["fig3"] = f

    # Fig. 4: actual positions and estimated velocities.
    f = Figure(figsize=(7, 6), layout="constrained")
    ax = f.subplots(2, 1, sharex=True)
    ax[0].plot(t, data.x_d * UM, "--", label="desired")
    label = "actual (true)" if data.x_source == "ground_truth" else "actual (measured)"
    ax[0].plot(t, data.x * UM, label=label)
    ax[0].set_ylabel("position (µm)")
    ax[0].legend(loc="best")
    ax[1].plot(t, data.x_d_dot * MM_S, "--", label="desired")
    if "x_dot_hat" in data.terms:
        ax[1].plot(t, data.terms["x_dot_hat"] * MM_S, label="estimated")
    if data.x_dot_true is not None:
        ax[1].plot(t, data.x_dot_true * MM_S, ":", label="true")
    if "x_dot_hat" not in data.terms:
        ax[1].set_title("no controller state in the bag: estimated velocity not available",
                        fontsize=9)
    ax[1].set_ylabel("velocity (mm/s)")
    ax[1].set_xlabel("time (s)")
    ax[1].legend(loc="best")
    f.suptitle("Fig. 4  Actual positions and estimated velocities")
    figs["fig4"] = f

    # Fig. 5: switching function sigma within +-Delta, and the position tracking error.
    f = Figure(figsize=(7, 6), layout="constrained")
    ax = f.subplots(2, 1, sharex=True)
    if "sigma" in data.terms:
        ax[0].plot(t, data.terms["sigma"] * MM_S, label="σ")
        ax[0].axhline(boundary_layer * MM_S, color="r", ls="--", lw=1, label="±Δ")
        ax[0].axhline(-boundary_layer * MM_S, color="r", ls="--", lw=1)
        ax[0].legend(loc="best")
    else:
        _note(ax[0], "no controller state in the bag: σ not available")
    ax[0].set_ylabel("σ (mm/s)")
    ax[1].plot(t, data.error * UM)
    for bound in (0.5, -0.5):
        ax[1].axhline(bound, color="0.6", ls=":", lw=1)
    ax[1].set_ylabel("position error (µm)")
    ax[1].set_xlabel("time (s)")
    f.suptitle(f"Fig. 5  Switching function (Δ = {boundary_layer:g} m/s) and position error")
    figs["fig5"] = f

    # Fig. 6: control input, and actual against desired position.
    f = Figure(figsize=(7, 7), layout="constrained")
    ax = f.subplots(2, 1)
    if data.voltage is not None:
        ax[0].plot(t, data.voltage)
    else:
        _note(ax[0], "no control input in the bag")
    ax[0].set_ylabel("control input (V)")
    ax[0].set_xlabel("time (s)")
    ax[1].plot(data.x_d * UM, data.x * UM, label=label)
    lo, hi = float(np.min(data.x_d)) * UM, float(np.max(data.x_d)) * UM
    ax[1].plot([lo, hi], [lo, hi], "k:", lw=1, label="ideal (actual = desired)")
    ax[1].set_xlabel("desired position (µm)")
    ax[1].set_ylabel("actual position (µm)")
    ax[1].legend(loc="best")
    f.suptitle("Fig. 6  Control input and actual against desired position")
    figs["fig6"] = f
    return figs


# --- outputs -----------------------------------------------------------------------------------

def _jsonable(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN: "nothing to report" becomes null
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return _jsonable(value.item())
    return value


def write_outputs(data: BagData, metrics: dict, out_dir: str, *,
                  boundary_layer: float = PAPER_BOUNDARY_LAYER, figures: bool = True) -> dict:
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
        for key, fig in make_figures(data, boundary_layer=boundary_layer).items():
            p = os.path.join(out_dir, FIGURE_FILES[key])
            fig.savefig(p, dpi=110)
            paths[key] = p
    return paths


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
    parser.add_argument("--no-figures", action="store_true", help="metrics only")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.boundary_layer) and args.boundary_layer > 0):
        print(f"analyze: error: --boundary-layer={args.boundary_layer}: must be > 0",
              file=sys.stderr)
        return 2
    try:
        data = load_bag(args.bag, args.namespace)
        metrics = compute_metrics(data, boundary_layer=args.boundary_layer,
                                  v_min=args.v_min, v_max=args.v_max)
        out = args.out or default_out_dir(args.bag)
        paths = write_outputs(data, metrics, out, boundary_layer=args.boundary_layer,
                              figures=not args.no_figures)
    except AnalysisError as exc:
        print(f"analyze: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"analyze: error: cannot write the outputs: {exc}", file=sys.stderr)
        return 2
    print(format_table(metrics))
    print(f"position from {data.x_source}, control input from {data.voltage_source or 'nothing'}"
          f", {len(data.t)} samples, namespace {data.topics.namespace}")
    for note in data.notes:
        print(f"note: {note}")
    print(f"output: {os.path.abspath(out)}")
    for key in ("metrics",) + tuple(FIGURE_FILES):
        if key in paths:
            print(f"  {os.path.basename(paths[key])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

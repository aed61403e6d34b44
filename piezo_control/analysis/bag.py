"""Reading a recorded bag into per-sample arrays: the samples the controller took, rebuilt from the
message stamps (no ROS import; rosbags only).

Roles are found by name and type (``names.POSITION`` JointState, ``names.SETPOINT``
JointTrajectory, ``names.VOLTAGE`` Float64, ``<controller>/state``, ``<plant>/ground_truth``;
several axes: one namespace). Position and setpoint messages are decoded with the controller's
own rules (:mod:`piezo_control.interfaces.messages`): every setpoint point at
``header.stamp + time_from_start``, what the controller ignores is no sample here either. In
lockstep a sample is a stamp with both a position and a setpoint; in real time each sample takes
the latest setpoint extrapolated as the controller does. The samples are the ground truth's
unless it is thinned against the positions (:func:`truth_is_thinned`), and the error is then of
the true position (lockstep; real time with ``ground_truth_publish_rate`` >= fs); when it is
thinned (real time's default) the samples are the positions' and the error is of the measured
position (``x_source`` "measured"), ``x_true`` NaN where the truth is missing. Controller
state terms are NaN at the samples without a ``~/state``. The control input is the state's
``v_in`` at every sample, else the ``voltage`` topic (in order, or by reception time). A bag
that cannot be analysed raises :class:`AnalysisError` with the one line to print. A bag of the
real-time loop (``<controller>/samples``) is read from that record of every sample instead
(:mod:`piezo_control.analysis.samples`); a loop of several joints gives one ``BagData`` per
joint (:mod:`piezo_control.analysis.joints`; :func:`load_bag` with ``joint``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from piezo_control.core.metrics import windows_from_setpoints
from piezo_control.core.timebase import seconds, stamp_ns
from piezo_control.core.joint_trajectory import reference_of_trajectories
from piezo_control.interfaces import names
from piezo_control.interfaces.messages import (BadInput, parse_position, parse_trajectory,
                                               setpoints_of)

_TYPES = dict(names.RECORDED)
JOINT_STATE = _TYPES[names.POSITION]
TRAJECTORY = _TYPES[names.SETPOINT]
FLOAT64 = _TYPES[names.VOLTAGE]
PREFERRED_STATE = f"{names.CONTROLLER}/{names.STATE}"   # when several nodes publish a state
STATE_NAME = names.STATE
# (role, last name component, type, name components below the namespace)
_ROLES = (("position", names.POSITION, JOINT_STATE, 1),
          ("setpoint", names.SETPOINT, TRAJECTORY, 1),
          ("voltage", names.VOLTAGE, FLOAT64, 1),
          ("state", names.STATE, JOINT_STATE, 2),
          ("ground_truth", names.GROUND_TRUTH, JOINT_STATE, 2))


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
    x: np.ndarray              # m, the position the error is taken of (true at every sample
    x_source: str              # when the bag has it): "ground_truth" or "measured"
    x_measured: np.ndarray | None = None
    x_true: np.ndarray | None = None       # NaN at the samples without a ground truth
    x_dot_true: np.ndarray | None = None
    voltage: np.ndarray | None = None
    voltage_source: str | None = None
    terms: dict = field(default_factory=dict)   # controller state name -> array
    notes: list = field(default_factory=list)
    # the real-time loop's ticks more than a period late (their stamps), None when the bag
    # does not say (over topics, or an older bag)
    late_tick_ns: np.ndarray | None = None

    @property
    def error(self) -> np.ndarray:
        """Position tracking error e_p = x - x_d (m), the error of the paper's Fig. 5."""
        return self.x - self.x_d


# --- reading -----------------------------------------------------------------------------------

_MCAP_MAGIC = b"\x89MCAP0\r\n"


def _not_closed(p: Path) -> list:
    """The ``.mcap`` files of a bag (folder or file) that do not end with MCAP's closing magic:
    cut off by a recorder that died before closing them."""
    files = sorted(p.glob("*.mcap")) if p.is_dir() else [p] if p.suffix == ".mcap" else []
    cut = []
    for f in files:
        try:
            with open(f, "rb") as fh:
                fh.seek(max(0, f.stat().st_size - len(_MCAP_MAGIC)))
                if fh.read() != _MCAP_MAGIC:
                    cut.append(f.name)
        except OSError:
            cut.append(f.name)
    return cut


def _open_reader(path: str):
    from rosbags.rosbag2 import Reader

    p = Path(path)
    if not p.exists():
        raise AnalysisError(f"{path}: no such file or folder")
    folder = p if p.is_dir() else p.parent
    if _not_closed(p) or (p.is_dir() and not (p / "metadata.yaml").is_file()
                          and any(p.glob("*.mcap"))):
        # a recorder killed mid-run (SIGKILL, power loss): the one command that recovers it
        raise AnalysisError(f"{path}: the bag was not closed (its recorder died?): recover "
                            f"it with `reindex {folder}`, then analyze it again")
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
        if getattr(entry, role) is None or topic.endswith(PREFERRED_STATE):
            setattr(entry, role, topic)

    for topic, msgtype in sorted(topic_types.items()):
        name = topic.rsplit("/", 1)[-1]
        for role, last, role_type, levels in _ROLES:
            if name == last and msgtype == role_type and topic.count("/") >= levels:
                put(_namespace_of(topic, levels), role, topic)
                break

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

    from piezo_control.analysis import samples as loop_samples
    from piezo_control.analysis.joints import read_loop

    reader = _open_reader(path)
    try:
        topic_types = {name: info.msgtype for name, info in reader.topics.items()}
        topics = find_topics(topic_types, namespace)
        loop_topic = loop_samples.samples_topic(topic_types, namespace)
        if loop_topic is not None:    # the real-time loop's own record of every sample
            loop = read_loop(reader, topic_types, topics, loop_topic)
            joints = loop_samples.joints_of(loop[1])
            if joints is None:
                return loop_samples.bag_data(path, topics, *loop[:4])
            if joint is None:
                raise AnalysisError(f"{path}: the loop drives several joints "
                                    f"({', '.join(joints)}): choose one with --joint")
            return loop_samples.bag_data(path, topics, *loop[:4], joint=joint, start_ns=loop[4])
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
        trajectories: list = []  # the setpoint messages in reception order
        state: dict = {}        # stamp -> values
        state_names: tuple = ()
        truth: dict = {}        # stamp -> (x, x_dot)
        voltage: list = []      # (bag time, volts)
        duplicates = 0
        ignored = 0             # position/setpoint messages the controller would ignore
        parsers = {"position": parse_position, "setpoint": parse_trajectory}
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
                    trajectories.append(got)
                    for sp in setpoints_of(got):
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
    return _assemble(path, topics, position, position_order or truth_order, setpoint,
                     trajectories, state, state_names, truth, voltage, duplicates, ignored)


def _assemble(path, topics, position, position_order, setpoint, trajectories, state,
              state_names, truth, voltage, duplicates, ignored) -> BagData:
    notes = []
    # the ground truth is the sample source unless it is thinned (ground_truth_publish_rate <
    # fs): then it would analyse a subsample of the run
    use_truth = bool(truth) and not truth_is_thinned(truth, position)
    source = truth if use_truth else position
    x_source = "ground_truth" if use_truth else "measured"
    if not truth:
        notes.append("no ground truth in the bag: the error is taken of the measured position")
    stamps, sp = _references(source, setpoint, trajectories, notes)
    if not stamps:
        raise AnalysisError(
            f"{path}: no sample to analyse: no {('ground_truth' if use_truth else 'position')} "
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
    x_measured = (np.array([position.get(k, math.nan) for k in stamps]) if position else None)
    if use_truth:
        tr = np.array([truth[k] for k in stamps])
        x_true, x_dot_true = tr[:, 0], tr[:, 1]
        x = x_true
    elif truth:
        tr = np.array([truth.get(k, (math.nan, math.nan)) for k in stamps])
        x_true, x_dot_true = tr[:, 0], tr[:, 1]
        x = x_measured
        notes.append(f"ground truth at {int(np.isfinite(x_true).sum())} of {len(stamps)} samples "
                     "(thinned: ground_truth_publish_rate < fs): the samples are the position "
                     "samples, the error is of the measured position; the true position's "
                     "error at the samples that have it is *_true_m")
    else:
        x_true = x_dot_true = None
        x = x_measured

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
                         f"{len(stamps)} samples (thinned: state_publish_rate < fs, or samples "
                         "the controller did not take): its terms are NaN there, sigma's "
                         "figures are of the samples that have it")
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


def truth_is_thinned(truth_ns, position_ns) -> bool:
    """Whether the ground truth's stamps are thinned against the positions': its median stamp
    interval over 1.5 times theirs (every round(fs/rate)-th sample), not a few messages lost
    (a real-time recorder behind drops some of each topic: that stays the truth's samples)."""
    if len(position_ns) < 2:
        return False
    if len(truth_ns) < 2:
        return True

    def median_dt(stamps):
        return float(np.median(np.diff(np.sort(np.fromiter(stamps, dtype=np.int64)))))
    return median_dt(truth_ns) > 1.5 * median_dt(position_ns)


def true_error_metrics(t, x_true, x_d, x_d_dot, x_d_ddot) -> dict:
    """The true position's error at the samples that have one (``x_true`` finite: a thinned
    ``~/ground_truth``), in the motion/steady windows of all the samples: keys
    ``max_abs_error_motion_true_m``, ``rms_error_motion_true_m``, ``max_abs_error_steady_true_m``,
    ``rms_error_steady_true_m`` (NaN for an empty window) and ``true_samples``."""
    x_true = np.asarray(x_true, dtype=float)
    have = np.isfinite(x_true)
    motion, steady = windows_from_setpoints(t, x_d_dot, x_d_ddot)
    e = x_true - np.asarray(x_d, dtype=float)
    out = {"true_samples": int(have.sum())}
    for name, mask in (("motion", motion & have), ("steady", steady & have)):
        out[f"max_abs_error_{name}_true_m"] = (float(np.max(np.abs(e[mask]))) if mask.any()
                                               else math.nan)
        out[f"rms_error_{name}_true_m"] = (float(np.sqrt(np.mean(e[mask] ** 2))) if mask.any()
                                           else math.nan)
    return out


def _references(source: dict, setpoint: dict, trajectories: list, notes: list) -> tuple:
    """Sample stamps and the reference ``(x_d, dx_d, ddx_d)`` at each.

    Lockstep: every sample stamp has a setpoint of the same stamp (the graph evaluates the
    trajectory at the measurement's stamp) and the samples are exactly those. Real time (or
    a real stage, or a planner's knots): stamps differ; the points are interpolated at each
    sample's stamp with joint_trajectory_controller's rules, as the controller does
    (``core.joint_trajectory``).
    """
    exact = sorted(set(source) & set(setpoint))
    sp_stamps = sorted(setpoint)
    if not sp_stamps:
        return [], np.empty((0, 3))
    inside = [k for k in source if sp_stamps[0] <= k <= sp_stamps[-1]]
    if exact and len(exact) == len(inside):
        return exact, np.array([setpoint[k] for k in exact], dtype=float)

    stamps = sorted(k for k in source if k >= sp_stamps[0])
    if len(stamps) < 2:
        return [], np.empty((0, 3))
    ref = reference_of_trajectories(trajectories)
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



"""A bag of the real-time loop read from its ``~/samples``: every sample the loop made, exactly.

The loop publishes every sample in batches on ``<controller>/samples``
(``std_msgs/Float64MultiArray``, one row per tick, the columns named in ``layout.dim[1].label``:
``piezo_control.realtime.handover.SAMPLE_FIELDS``). A bag that holds it needs no rebuilding
from stamps: :func:`read_rows` gives the rows in order (with the columns, and how many batches
were missing by the ticks' count), :func:`bag_data` the :class:`~piezo_control.analysis.bag.
BagData` the analysis takes: one entry per tick that had a new sample, the error of the true
position where the driver knows it (the ``sim`` driver) and of the measured one otherwise,
``t`` the controller's own time. Ticks without a sample (a stale or failed read) are counted in
``notes``. The controller's ``~/state`` (:func:`read_states`, thinned to
``state_publish_rate``) gives the terms (sigma for Fig. 5, the estimated velocity) at the
samples of the same stamp, NaN between; the rows' ``late_us`` give the ticks more than a period
late (:func:`late_ticks`), whose windows :mod:`piezo_control.analysis.host` separates. A bag
older than either column or topic is read without it.

A loop of several joints names its columns ``<joint>.<field>``
(``piezo_control.realtime.handover.sample_fields``) and its state ``<joint>.<term>``:
:func:`joints_of` gives the joints, and :func:`bag_data` with ``joint`` reads one of them as a
one-joint loop's bag (its own columns and flags, the shared instant and timing), from
``start_ns`` on (the trajectory's start: before it the controller has no reference, and its
hold would join the first dwell's rest window) and from the first row the controller followed
a reference (:func:`following`). No ROS import; rosbags only.
"""

from __future__ import annotations

import numpy as np

from piezo_control.interfaces import names

SAMPLES_TYPE = "std_msgs/msg/Float64MultiArray"
NO_SAMPLE_BITS = 8 | 16      # handover.DRIVER_ERROR | handover.NO_SAMPLE


def samples_topic(topic_types: dict, namespace: str | None = None) -> str | None:
    """The loop's ``<ns>/<controller>/samples`` topic of the bag, or None."""
    found = [t for t, ty in sorted(topic_types.items())
             if ty == SAMPLES_TYPE and t.endswith(f"/{names.SAMPLES}")]
    if namespace is not None:
        ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
        found = [t for t in found if t.rsplit("/", 2)[0] == ns]
    return found[0] if len(found) == 1 else None


def read_rows(reader, topic: str) -> tuple:
    """``(rows, columns)`` of every ``~/samples`` message of ``topic`` in an open rosbags
    reader, in order."""
    from rosbags.typesys import Stores, get_typestore

    deser = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr
    conns = [c for c in reader.connections if c.topic == topic]
    batches, columns = [], ()
    for conn, _t, raw in reader.messages(connections=conns):
        msg = deser(raw, conn.msgtype)
        dims = msg.layout.dim
        if len(dims) != 2 or dims[0].size * dims[1].size != len(msg.data):
            continue
        columns = tuple(dims[1].label.split(","))
        batches.append(np.asarray(msg.data, dtype=float).reshape(dims[0].size, dims[1].size))
    rows = np.concatenate(batches) if batches else np.empty((0, len(columns)))
    return rows, columns


def read_states(reader, topic: str | None) -> tuple:
    """``({stamp ns: values}, names)`` of the ``~/state`` messages of ``topic`` (the first
    message's names; a message with other names is skipped, the first of a stamp kept)."""
    if topic is None:
        return {}, ()
    from rosbags.typesys import Stores, get_typestore

    from piezo_control.core.timebase import stamp_ns

    deser = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr
    conns = [c for c in reader.connections if c.topic == topic]
    state, names = {}, ()
    for conn, _t, raw in reader.messages(connections=conns):
        msg = deser(raw, conn.msgtype)
        these = tuple(msg.name)
        names = names or these
        if these == names:
            state.setdefault(stamp_ns(msg.header.stamp), np.array(msg.position, dtype=float))
    return state, names


def period_ns(t_ns: np.ndarray) -> int | None:
    """The loop's period from its samples' stamps (their median interval), or None."""
    if len(t_ns) < 2:
        return None
    return int(np.median(np.diff(t_ns)))


def late_ticks(rows, col: dict, period: int | None) -> np.ndarray | None:
    """The stamps of the ticks more than ``period`` late, as the loop counts its late ticks
    (every tick, with a new sample or without), or None when the rows have no lateness."""
    if "late_us" not in col or period is None:
        return None
    late_ns = np.rint(rows[:, col["late_us"]] * 1e3)
    return np.sort(stamps(rows, col)[late_ns > period])


def stamps(rows, col: dict) -> np.ndarray:
    return rows[:, col["sec"]].astype(np.int64) * 1_000_000_000 + \
        rows[:, col["nanosec"]].astype(np.int64)


def joints_of(columns) -> tuple | None:
    """The joints of a several-joint loop's columns (``<joint>.x``, in their order), or None
    for a one-joint loop's."""
    joints = tuple(c[:-2] for c in columns if c.endswith(".x"))
    return joints or None


def following(rows, col: dict, start_ns: int) -> np.ndarray:
    """Which rows are of the trajectory that started at ``start_ns``: from that instant on, and
    from the first row with a controller time on (``t`` is NaN until the controller first had a
    reference: the message may reach it ticks after its start, and until then it holds the safe
    voltage with no reference, ``x_d`` 0)."""
    keep = stamps(rows, col) >= start_ns
    timed = np.isfinite(rows[:, col["t"]])
    first = np.argmax(keep & timed) if (keep & timed).any() else len(rows)
    keep[:first] = False
    return keep


def joint_columns(columns, joint: str | None) -> dict:
    """Column name -> index, with ``joint``'s ``<joint>.<field>`` columns under their plain
    names (``joint`` None: the columns as they are)."""
    col = {n: i for i, n in enumerate(columns)}
    if joint is None:
        return col
    pre = f"{joint}."
    return dict({n: i for n, i in col.items() if "." not in n},
                **{n[len(pre):]: i for n, i in col.items() if n.startswith(pre)})


def joint_state(state: dict, names: tuple, joint: str | None) -> tuple:
    """``(state, names)`` of one joint of a several-joint controller's ``~/state``
    (``<joint>.<term>``, the prefix dropped); ``joint`` None: as they are."""
    if joint is None or not names:
        return state, names
    pre = f"{joint}."
    idx = [i for i, n in enumerate(names) if n.startswith(pre)]
    return ({k: v[idx] for k, v in state.items() if len(v) == len(names)},
            tuple(names[i][len(pre):] for i in idx))


def bag_data(path: str, topics, rows, columns, state: dict | None = None,
             state_names: tuple = (), joint: str | None = None, start_ns: int | None = None):
    """The :class:`BagData` of the loop's rows and, with it, of its ``~/state`` (``state``:
    :func:`read_states`'s); see the module docstring. ``joint``: that joint of a several-joint
    loop; ``start_ns``: the rows from that instant on."""
    from piezo_control.analysis.bag import AnalysisError, BagData

    col = joint_columns(columns, joint)
    if joint is not None:
        if "x" not in col:
            raise AnalysisError(f"{path}: the loop's ~/samples has no joint {joint!r} "
                                f"(joints: {', '.join(joints_of(columns) or ())})")
        state, state_names = joint_state(state or {}, state_names, joint)
    late_start = None
    if start_ns is not None and len(rows):
        first = int(stamps(rows[:1], col)[0])
        period = period_ns(stamps(rows, col)) or 0
        if first - start_ns > period:
            late_start = (first - start_ns) * 1e-9
        rows = rows[following(rows, col, start_ns)]
    if not len(rows):
        raise AnalysisError(f"{path}: the loop's ~/samples holds no sample"
                            + (" after the trajectory's start" if start_ns is not None else ""))
    flags = rows[:, col["flags"]].astype(np.int64)
    sampled = (flags & NO_SAMPLE_BITS) == 0
    ticks = len(rows)
    every = rows
    rows = rows[sampled]
    t_ns = stamps(rows, col)
    x_true = rows[:, col["x_true"]]
    x_meas = rows[:, col["x"]]
    has_truth = bool(np.isfinite(x_true).all())
    notes = [f"real-time loop: {ticks} ticks, {ticks - len(rows)} without a new sample"
             + (f" (joint {joint}, from the trajectory's start on)" if start_ns is not None
                else f" (joint {joint})" if joint is not None else "")]
    if late_start is not None:
        notes.append(f"the bag begins {late_start:.3f} s after the trajectory's start: its "
                     "first part is not in the bag (the recorder came late)")
    late = late_ticks(every, col, period_ns(t_ns))
    if late is None:
        notes.append("no tick lateness in ~/samples (an older bag): the host's share of the "
                     "error is not separated")
    terms = _terms(t_ns, state or {}, state_names, notes)
    return BagData(bag=path, topics=topics, t_ns=t_ns, t=rows[:, col["t"]],
                   x_d=rows[:, col["x_d"]], x_d_dot=rows[:, col["x_d_dot"]],
                   x_d_ddot=rows[:, col["x_d_ddot"]], x=x_true if has_truth else x_meas,
                   x_source="ground_truth" if has_truth else "measured", x_measured=x_meas,
                   x_true=x_true, x_dot_true=np.full(len(rows), np.nan),
                   voltage=rows[:, col["v_in"]], voltage_source="samples", terms=terms,
                   notes=notes, late_tick_ns=late)


def _terms(t_ns, state: dict, names: tuple, notes: list) -> dict:
    """The state's terms at the samples of the same stamp (NaN at the others)."""
    if not state:
        notes.append("no controller state in the bag: sigma and the estimated velocity are not "
                     "shown")
        return {}
    index = {int(k): i for i, k in enumerate(t_ns.tolist())}
    mat = np.full((len(t_ns), len(names)), np.nan)
    have = 0
    for k, values in state.items():
        i = index.get(k)
        if i is not None and len(values) == len(names):
            mat[i] = values
            have += 1
    if have < len(t_ns):
        notes.append(f"controller state at {have} of {len(t_ns)} samples (state_publish_rate "
                     "< fs): its terms are NaN between, sigma's figures are of the samples "
                     "that have it")
    return {name: mat[:, i] for i, name in enumerate(names)}


__all__ = ["bag_data", "following", "joint_columns", "joint_state", "joints_of", "late_ticks", "period_ns",
           "read_rows", "read_states", "samples_topic", "stamps"]

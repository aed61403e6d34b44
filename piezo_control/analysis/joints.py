"""A bag of one real-time loop of several joints: a :class:`~piezo_control.analysis.bag.
BagData` per joint, read from the loop's ``~/samples`` once.

The columns ``<joint>.<field>`` and the state's ``<joint>.<term>`` are taken apart by
:mod:`piezo_control.analysis.samples`; here the bag is opened, the trajectory's start found
(:func:`trajectory_start_ns`: the analysis begins there, since before it the controller has no
reference and its hold would join the first dwell's rest window) and each joint built
(:func:`load_joints`). :func:`until` cuts a run's tail. No ROS import; rosbags only.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from piezo_control.analysis import samples as loop_samples
from piezo_control.analysis.bag import (JOINT_STATE, STATE_NAME, BagData, Topics, _open_reader,
                                        find_topics, load_bag)
from piezo_control.core.timebase import stamp_ns
from piezo_control.interfaces import names

TIME = "builtin_interfaces/msg/Time"


def load_joints(path: str, namespace: str | None = None) -> dict:
    """``{joint: BagData}`` of every joint of a several-joint real-time loop's bag (its
    ``~/samples`` read once, each joint from the trajectory's start on:
    :func:`trajectory_start_ns`); any other bag: ``{None: load_bag(path, namespace)}``."""
    reader = _open_reader(path)
    try:
        topic_types = {name: info.msgtype for name, info in reader.topics.items()}
        topics = find_topics(topic_types, namespace)
        loop_topic = loop_samples.samples_topic(topic_types, namespace)
        loop = (None if loop_topic is None
                else read_loop(reader, topic_types, topics, loop_topic))
    finally:
        reader.close()
    if loop is None:
        return {None: load_bag(path, namespace)}
    joints = loop_samples.joints_of(loop[1])
    if joints is None:       # read as load_bag reads it
        return {None: loop_samples.bag_data(path, topics, *loop[:4])}
    return {j: loop_samples.bag_data(path, topics, *loop[:4], joint=j, start_ns=loop[4])
            for j in joints}


def read_loop(reader, topic_types: dict, topics: Topics, loop_topic: str) -> tuple:
    """``(rows, columns, state, state_names, start_ns)`` of the loop's ``~/samples`` and the
    state of the same controller (``<ns>/<controller>/state`` beside them); ``start_ns`` only
    for a several-joint loop (:func:`trajectory_start_ns`), None for one joint, whose bag is
    read from its first row as it always was."""
    rows, columns = loop_samples.read_rows(reader, loop_topic)
    beside = loop_topic.rsplit("/", 1)[0] + "/" + STATE_NAME
    state_topic = beside if topic_types.get(beside) == JOINT_STATE else topics.state
    state, state_names = loop_samples.read_states(reader, state_topic)
    start = (trajectory_start_ns(reader, topic_types, topics)
             if loop_samples.joints_of(columns) else None)
    return rows, columns, state, state_names, start


def trajectory_start_ns(reader, topic_types: dict, topics: Topics) -> int | None:
    """When the trajectory the run followed started, from an open rosbags reader: the first
    ``setpoint`` message stamped at or after the last ``<ns>/<trajectory_publisher>/origin``
    in the bag (the trajectory in force, after a ``~/restart``; its knots start there, or its
    ``start_time`` later), that origin if none is; without an origin the first ``setpoint``
    message's ``header.stamp`` (its reception when the stamp is 0: joint_trajectory_controller's
    "start now"); None without either."""
    from rosbags.typesys import Stores, get_typestore

    deser = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr
    last = last_origin_ns(reader, topic_types, topics)
    if last is not None:
        first = [s for s in _setpoint_stamps(reader, deser, topics) if s >= last]
        return min(first) if first else last
    for stamp in _setpoint_stamps(reader, deser, topics):
        return stamp
    return None


def last_origin_ns(reader, topic_types: dict, topics: Topics) -> int | None:
    """The last ``<ns>/<trajectory_publisher>/origin`` (builtin_interfaces/Time) in an open
    rosbags reader, or None where the bag has none."""
    from rosbags.typesys import Stores, get_typestore

    ns = "" if topics.namespace == "/" else topics.namespace
    origin = f"{ns}/{names.TRAJECTORY}/{names.ORIGIN}"
    if topic_types.get(origin) != TIME:
        return None
    deser = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr
    last = None
    for conn, _t, raw in reader.messages(
            connections=[c for c in reader.connections if c.topic == origin]):
        last = stamp_ns(deser(raw, conn.msgtype))
    return last


def _setpoint_stamps(reader, deser, topics: Topics):
    """The ``header.stamp`` of each ``setpoint`` message in the bag, in order (its reception
    when the stamp is 0)."""
    if topics.setpoint is None:
        return
    conns = [c for c in reader.connections if c.topic == topics.setpoint]
    for conn, bag_t, raw in reader.messages(connections=conns):
        stamp = stamp_ns(deser(raw, conn.msgtype).header.stamp)
        yield stamp if stamp else int(bag_t)


def until(data: BagData, end_ns: int) -> BagData:
    """``data`` up to the sample at ``end_ns`` (a run's end: a recorder keeps recording the
    rest after it, which would lengthen the last rest window and move its steady half)."""
    keep = data.t_ns <= end_ns

    def cut(a):
        return a[keep] if isinstance(a, np.ndarray) and a.shape[:1] == keep.shape else a
    late = data.late_tick_ns
    return dataclasses.replace(
        data, **{f.name: cut(getattr(data, f.name)) for f in dataclasses.fields(data)
                 if f.name not in ("terms", "late_tick_ns")},
        terms={k: cut(v) for k, v in data.terms.items()},
        late_tick_ns=None if late is None else late[late <= end_ns])


__all__ = ["last_origin_ns", "load_joints", "read_loop", "trajectory_start_ns", "until"]

"""A recorded response from a bag: the commanded ``voltage`` and the measured ``position`` per
sample, read with rosbags (no rclpy, no analysis); :class:`IdentificationError` naming what is
missing when the bag cannot give them.

Position samples are keyed by their stamp (a repeated stamp keeps the first); the commands
(``std_msgs/Float64``, no stamp) are matched in order when there is one per sample (lockstep,
or the identify node's own bag), else each takes the latest sample received before it
(zero-order hold). A command matched in order takes effect at its log time when that is after
its sample's stamp (the identify node's bag logs each command at the instant it was written:
its sample's stamp over topics and in lockstep, later when the real-time loop's tick was late),
else at the stamp.

:func:`on_grid` puts such a response on the sample grid, as the fit wants it: one row per grid
instant ``t_0 + k T``; the position is NaN where the stage's sample was not read (a skipped
tick: the fit drives the model through it and leaves it out); each command holds from the
instant it took effect until the next command's, so the voltage over the samples the loop slept
through is the one the stage held; ``v`` per row is the command in effect at the end of its
interval, and beside it every command at the instant it took effect
(:class:`~piezo_control.identification.model.Commands`: the interval, the instant inside it),
as many as took effect in an interval (a tick woken near the end of its interval writes into
the next, which the next tick writes into too), which the fit models exactly
(``fit(commands=...)``, :class:`~piezo_control.identification.model.Simulator`): rounded to the
grid, or held from the grid plus the median delay, the jitter of the real clock's wake-ups
weighed down the high frequencies and the fit took it for mass (``doc/identification.md``,
"Late ticks"). A lockstep response is unchanged, bit for bit: every command at its interval's
start.
"""

from __future__ import annotations

import bisect
import math
import os

import numpy as np

from piezo_control.identification.fit import IdentificationError
from piezo_control.identification.model import Commands
from piezo_control.interfaces import names
from piezo_control.interfaces.messages import BadInput, parse_position

POSITION_TYPE = "sensor_msgs/msg/JointState"
VOLTAGE_TYPE = "std_msgs/msg/Float64"


def _find(topics: dict, leaf: str, msgtype: str, path: str):
    found = [t for t, ty in topics.items() if ty == msgtype and t.rsplit("/", 1)[-1] == leaf]
    if len(found) > 1:
        raise IdentificationError(f"{path}: several '{leaf}' topics ({', '.join(found)}): "
                                  "record one stage per bag")
    return found[0] if found else None


def load_response(path: str, joint: str | None = None) -> tuple:
    """``(t, v, x, commands)`` (s from the first sample, V, m; the commands at their instants)
    of a bag with ``position`` and ``voltage`` (:func:`on_grid`)."""
    from pathlib import Path

    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    if not os.path.isdir(path):
        raise IdentificationError(f"{path}: no such bag folder")
    try:
        reader = Reader(Path(path))
        reader.open()
        deser = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr
    except Exception as exc:  # noqa: BLE001 - an unreadable bag is bad input, said plainly
        raise IdentificationError(f"{path}: cannot read the bag ({exc}); identification needs "
                                  f"the '{names.POSITION}' and '{names.VOLTAGE}' topics") from None
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        pos_t = _find(topics, names.POSITION, POSITION_TYPE, path)
        volt_t = _find(topics, names.VOLTAGE, VOLTAGE_TYPE, path)
        missing = [f"'{n}' ({ty})" for n, ty, t in ((names.POSITION, POSITION_TYPE, pos_t),
                                                    (names.VOLTAGE, VOLTAGE_TYPE, volt_t))
                   if t is None]
        if missing:
            raise IdentificationError(f"{path}: the bag lacks {' and '.join(missing)}; it has: "
                                      f"{', '.join(sorted(topics)) or 'no topics'}")
        position, order, volts = {}, [], []
        conns = [c for c in reader.connections if c.topic in (pos_t, volt_t)]
        for conn, bag_t, raw in reader.messages(connections=conns):
            msg = deser(raw, conn.msgtype)
            if conn.topic == pos_t:
                try:
                    k, xk = parse_position(msg, joint)
                except BadInput:
                    continue
                if k not in position:
                    position[k] = xk
                    order.append((bag_t, k))
            else:
                volts.append((bag_t, float(msg.data)))
    finally:
        reader.close()
    if not position or not volts:
        raise IdentificationError(f"{path}: {len(position)} position samples and {len(volts)} "
                                  "voltage commands: the response is empty")
    stamps = sorted(position)
    effect = {}
    if len(volts) == len(order):
        by_stamp = {k: v for (_, k), (_, v) in zip(order, volts)}
        effect = {k: max(k, bag_t) for (_, k), (bag_t, _) in zip(order, volts)}
    else:   # each command answers the latest sample received before it
        rx = [b for b, _ in order]
        by_stamp = {}
        for bag_t, v in volts:
            i = bisect.bisect_right(rx, bag_t) - 1
            if i >= 0:
                by_stamp[order[i][1]] = v
    v = np.array([by_stamp.get(k, math.nan) for k in stamps])
    if np.isnan(v[0]):
        v[0] = 0.0
    for i in range(1, len(v)):          # a sample no command answered: the previous one holds
        if np.isnan(v[i]):
            v[i] = v[i - 1]
    x = np.array([position[k] for k in stamps])
    stamps = np.array(stamps, dtype=np.int64)
    period = int(np.median(np.diff(stamps))) if len(stamps) > 1 else 1
    eff = np.array([effect.get(k, k) for k in stamps.tolist()], dtype=np.int64)
    return on_grid(stamps, x, v, eff, period)


def on_grid(stamps_ns, x, v, effect_ns, period_ns: int) -> tuple:
    """``(t, v, x, commands)`` on the grid ``stamps_ns[0] + k period_ns`` (see the module
    docstring): ``stamps_ns`` the samples' instants (increasing), ``x`` their positions, ``v``
    the command each sample got and ``effect_ns`` the instant it took effect (before its stamp:
    at the stamp). Row ``k`` is interval ``[t_k, t_k + T)``: ``v[k]`` the last command that took
    effect by its end; ``commands`` (:class:`~piezo_control.identification.model.Commands`)
    every command with the interval it took effect in and when inside it. Samples off the grid
    by more than 1 % of a period are refused."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    x, v = np.asarray(x, dtype=float), np.asarray(v, dtype=float)
    if len(stamps) == 0:
        raise IdentificationError("no samples")
    T = int(period_ns)
    off = stamps - stamps[0]
    k = (off + T // 2) // T
    if T <= 0 or np.any(np.abs(off - k * T) > T // 100) or np.any(np.diff(k) <= 0):
        raise IdentificationError(f"the samples are not on a grid of {T} ns (missing, repeated "
                                  "or unevenly spaced samples: is fs the stage's?)")
    n = int(k[-1]) + 1
    xg = np.full(n, math.nan)
    xg[k] = x
    # each command from the instant it took effect (never before its own sample), in order
    eff = np.maximum.accumulate(np.maximum(np.asarray(effect_ns, dtype=np.int64), stamps)
                                - stamps[0])
    j = eff // T                       # the interval it took effect in
    inside = j < n                     # (one after the last sample changes none of them)
    commands = Commands(j[inside], (eff - j * T)[inside] * 1e-9, v[inside])
    held = np.searchsorted(j, np.arange(n), side="right") - 1   # the last one by then
    vg = v[np.maximum(held, 0)]
    return (np.arange(n, dtype=np.int64) * T) * 1e-9, vg, xg, commands

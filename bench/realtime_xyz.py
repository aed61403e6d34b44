"""The whole stage's parts of the real-time benchmark (``bench.realtime``'s ``xyz`` modes).

:func:`xyz_figures` / :func:`xyz_from_bag`: the figures of a run of the loop of x, y and z from
its bag (per joint, the worst joint, the XY path, the ticks); :func:`travel_check`: the
out-of-travel setpoints sent to that loop in process, under the ideal clock, refused with the
stage bit for bit where it was without them.
"""

from __future__ import annotations

import math

import numpy as np

from bench.realtime import JOINTS, PAPER, errors, safe_entries


def xyz_figures(datas: dict, rows, columns, cfg, xy_start_ns: int, end_ns: int) -> dict:
    """The figures of a run of the loop of several joints: ``datas`` its joints' samples
    (``{joint: BagData}``, from the trajectory's start, up to ``end_ns``), ``rows`` / ``columns``
    every tick of its ``~/samples``. Per joint the :func:`errors` of its samples
    (``joint_errors``), ``errors`` the worst joint's of each (the largest), ``worst_joint`` the
    joint of the largest error in motion, ``xy`` the XY path's numbers (joints ``x`` and ``y``,
    from ``xy_start_ns`` on), ``timing`` :func:`~piezo_sim.graph.results.loop_timing` of the
    ticks from the first sample to ``end_ns``, ``safe_entries_in_rows`` the most of any joint,
    ``span_ns`` the first and last sample analysed."""
    from piezo_control.analysis import samples, xy
    from piezo_sim.graph.results import loop_timing
    col = {n: i for i, n in enumerate(columns)}
    per = {j: errors(d.t, d.x, d.x_d, d.x_d_dot, d.x_d_ddot) for j, d in datas.items()}
    worst = {}
    for k in ("max_motion_um", "p999_motion_um", "rms_motion_um", "max_rest_um",
              "p999_rest_um"):
        vals = [e[k] for e in per.values()]
        worst[k] = math.nan if any(not math.isfinite(v) for v in vals) else max(vals)
    first = next(iter(per.values()))
    worst.update({k: first[k] for k in ("samples", "motion_samples", "rest_samples")})
    d0 = next(iter(datas.values()))
    start = min(int(d.t_ns[0]) for d in datas.values())
    stamps = samples.stamps(rows, col)
    ticks = rows[(stamps >= start) & (stamps <= end_ns)]
    path = xy.xy_path(datas["x"], datas["y"], xy_start_ns)
    return {"source": "bag", "joints": list(datas), "joint_errors": per, "errors": worst,
            "worst_joint": max(per, key=lambda j: per[j]["max_motion_um"]),
            "xy": xy.numbers(path), "x_source": d0.x_source,
            "timing": loop_timing(ticks, col, d0.t_ns, cfg),
            "safe_entries_in_rows": max(safe_entries(ticks[:, col[f"{j}.flags"]])
                                        for j in datas),
            "span_ns": [start, max(int(d.t_ns[-1]) for d in datas.values())]}


def xyz_from_bag(bag: str, cfg, cycles: int) -> dict:
    """:func:`xyz_figures` of an ``xyz`` run's bag (``cycles`` of the planner's path)."""
    from rosbags.rosbag2 import Reader

    from piezo_control.analysis import samples
    from piezo_sim.examples import xyz
    datas = xyz.load_path(bag, cycles)         # the path and its tail, as the example cuts it
    with Reader(bag) as reader:
        topic = samples.samples_topic({c.topic: c.msgtype for c in reader.connections})
        rows, columns = samples.read_rows(reader, topic)
    return xyz_figures(datas, rows, columns, cfg, xyz._xy_start(datas["x"], datas["y"]),
                       xyz.path_end_ns(datas, cycles))


T_NS = 400_000
TRAVEL_HOLD_M = 5e-6                  # where every joint holds (the paper pattern's start)
TRAVEL_TICKS = 1500                   # 0.6 s: settled at 0.4 s, the setpoints, 0.2 s on
#: (tick, label, {joint: position m}): 100 um and 30 (metres, a units slip) on every joint, and
#: -50 um on z with x and y in travel (refused as a whole: x and y stay too)
TRAVEL_GOALS = ((1000, "100 um", {"x": 100e-6, "y": 100e-6, "z": 100e-6}),
                (1100, "30 m", {"x": 30.0, "y": 30.0, "z": 30.0}),
                (1200, "-50 um on z, x and y 10 um", {"x": 10e-6, "y": 10e-6, "z": -50e-6}))


def _travel_loop(bad: bool):
    """The loop of three joints (the paper's gains and stage, ``sim``) under the ideal clock,
    holding :data:`TRAVEL_HOLD_M`; ``bad``: with the :data:`TRAVEL_GOALS` posted at their
    ticks, each a move there in 50 ms. ``(rows, columns, refused)``."""
    from piezo_control.core.joint_trajectory import JointTrajectory, Point
    from piezo_control.core.joints import JointCycles
    from piezo_control.core.schemas import CONTROLLER as SCHEMA
    from piezo_control.realtime.clock import IdealClock
    from piezo_control.realtime.handover import SampleRing, sample_fields
    from piezo_control.realtime.loop import RealtimeLoop
    from piezo_sim.core.loop import Config
    from piezo_sim.core.schema import PLANT
    from piezo_sim.drivers.sim import SimDriver
    cfg = Config.from_yaml(PAPER)
    due = {tick * T_NS: goal for tick, _, goal in TRAVEL_GOALS} if bad else {}
    box = []

    def on_sleep(t_ns):        # the goal reaches the loop before the tick of its deadline
        goal = due.pop(t_ns, None)
        if goal is not None:
            box[0].post(("setpoint", {j: JointTrajectory(t_ns, [Point(0, TRAVEL_HOLD_M),
                                                                Point(50_000_000, x)])
                                      for j, x in goal.items()}))
    clock = IdealClock(0, on_sleep=on_sleep)
    cv = SCHEMA.validate({**cfg.controller_values, "joints": list(JOINTS), "stage_driver": "sim"})
    pv = PLANT.validate({**cfg.plant_values, "joints": list(JOINTS)})
    fields = sample_fields(JOINTS)
    loop = RealtimeLoop(SimDriver(pv, clock), JointCycles(cv, origin_ns=None), T_NS, clock,
                        max_ticks=TRAVEL_TICKS,
                        ring=SampleRing(TRAVEL_TICKS + 16, width=len(fields)))
    box.append(loop)
    loop.post(("setpoint", {j: JointTrajectory(0, [Point(0, TRAVEL_HOLD_M)]) for j in JOINTS}))
    loop.run()
    refused = []
    while (item := loop.refused.take()) is not None:
        refused.append(item)
    return loop.ring.read(0)[0], fields, refused


def travel_check() -> dict:
    """Out-of-travel setpoints sent to the loop of three joints, in process under the ideal
    clock (:data:`TRAVEL_GOALS`, the default travel limits: the sensor's 0..45 um): each
    refusal (reason, detail) and how far the stage moved for them: the largest difference of
    any joint's true position (and voltage) from the same run without them (0: bit for bit),
    and the hold's own range after the first of them (the loop's noise, not the setpoints).
    ``met``: every one refused and the stage bit for bit where it was without them.
    test/test_joints.py tests the limits at the boundary +- 1 nm."""
    bad, cols, refused = _travel_loop(True)
    good, _, none = _travel_loop(False)
    col = {n: i for i, n in enumerate(cols)}
    k0 = TRAVEL_GOALS[0][0]
    moved = {j: float(np.max(np.abs(bad[:, col[f"{j}.x_true"]] - good[:, col[f"{j}.x_true"]])))
             for j in JOINTS}
    volts = max(float(np.max(np.abs(bad[:, col[f"{j}.v_in"]] - good[:, col[f"{j}.v_in"]])))
                for j in JOINTS)
    hold = {j: float(np.ptp(bad[k0:, col[f"{j}.x_true"]])) for j in JOINTS}
    return {"goals": [{"tick": k, "setpoint": label, "positions_m": goal}
                      for k, label, goal in TRAVEL_GOALS],
            "refused": [{"reason": r, "detail": d} for r, d in refused],
            "refused_without": len(none), "ticks": int(len(bad)),
            "moved_um": {j: v * 1e6 for j, v in moved.items()},
            "voltage_difference_v": volts,
            "hold_range_um": {j: v * 1e6 for j, v in hold.items()},
            "met": bool(len(refused) == len(TRAVEL_GOALS) and not none
                        and np.array_equal(bad, good, equal_nan=True))}


__all__ = ["TRAVEL_GOALS", "travel_check", "xyz_figures", "xyz_from_bag"]

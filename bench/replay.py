"""In-process replay of a recorded run: ``python -m bench.replay BAG``.

Reads the controller's own record of what it computed with (``~/state``: per sample its stamp,
the measured ``x``, the reference ``x_d, x_d_dot, x_d_ddot`` it used, ``enabled`` and its
output ``v_in``), feeds exactly that sequence into the pure law
(:class:`piezo_control.core.law.RobustAdaptiveController`, built from the bag's gains or the
config's), switching it off and on where the node did (a hold), and compares the law's output
with the node's sample by sample. The reference is checked too: the setpoint messages of the bag
rebuilt in order into a :class:`~piezo_control.core.joint_trajectory.Reference`, sampled at the
state's stamps. It then lists the largest output jumps with the sample intervals (dt) and
the terms around them, so a jump can be traced to a term. Needs ``~/state`` at every sample
the controller computed (``state_publish_rate`` >= fs; real time thins it by default): a bag
whose state is thinned (fewer state rows than voltage commands) is refused with how to record
one. ``--closed-loop`` also runs the in-process loop sampled
at the run's intervals, with and without the law's adaptation step limit, which separates
what irregular sampling costs from the machine's load. No ROS import (rosbags only).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CONFIG = os.path.join(ROOT, "config", "paper.yaml")


def read(bag: str) -> dict:
    """The bag's controller state rows (by stamp), position stamps and setpoint messages (in
    the order received)."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from piezo_control.analysis.bag import find_topics
    from piezo_control.core.timebase import stamp_ns
    from piezo_control.interfaces.messages import BadInput, parse_position, parse_trajectory

    store = get_typestore(Stores.ROS2_JAZZY)
    state, names, positions, trajectories, arrivals = {}, None, [], [], []
    with Reader(bag) as reader:
        topics = find_topics({c.topic: c.msgtype for c in reader.connections})
        roles = {topics.state: "state", topics.position: "position",
                 topics.setpoint: "setpoint"}
        counts = {c.topic: c.msgcount for c in reader.connections}
        thinned(counts.get(topics.state, 0), counts.get(topics.voltage, 0), bag)
        conns = [c for c in reader.connections if c.topic in roles]
        for conn, bag_t, raw in reader.messages(connections=conns):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            role = roles[conn.topic]
            if role == "state":
                names = tuple(msg.name)
                state.setdefault(stamp_ns(msg.header.stamp), np.array(msg.position))
            elif role == "position":
                try:
                    t_ns, x = parse_position(msg, None)
                except BadInput:
                    continue
                positions.append((bag_t, t_ns, x))
            else:
                try:
                    traj = parse_trajectory(msg, None)
                except BadInput:
                    continue
                arrivals.append((bag_t, len(traj.points)))
                trajectories.append(traj)
    if names is None:
        raise SystemExit(f"{bag}: no controller ~/state in the bag")
    stamps = sorted(state)
    rows = np.array([state[k] for k in stamps])
    return {"names": names, "t_ns": np.array(stamps, dtype=np.int64), "rows": rows,
            "positions": positions, "trajectories": trajectories, "setpoint_messages": arrivals}


THINNED_SHARE = 0.9   # fewer state rows than this share of the voltage commands: thinned


def thinned(states: int, commands: int, bag: str) -> None:
    """Refuse (SystemExit, one line) a bag whose ``~/state`` is thinned: the controller publishes
    one ``voltage`` per sample it computes, and at ``state_publish_rate`` >= fs one state row
    with it (a few may be lost), so far fewer rows than commands mean a thinned state, on which
    the replay would resync at every row and compare nothing."""
    if commands and states < THINNED_SHARE * commands:
        every = commands / max(1, states)
        raise SystemExit(
            f"{bag}: ~/state holds {states} rows for {commands} voltage commands (about every "
            f"{every:.0f}th sample: state_publish_rate < fs, real time's default); the replay "
            "needs the controller's state at every sample: record the run with "
            "robust_adaptive_controller state_publish_rate >= fs (e.g. python -m "
            "bench.realtime_topics --keep --set robust_adaptive_controller.state_publish_rate=2500)")


def gains_from(config: str):
    """The law's gains of the controller in ``config`` (a ROS parameter file)."""
    import yaml

    from piezo_control.core.schemas import CONTROLLER, controller_gains_from
    with open(config, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    values = dict(CONTROLLER.defaults())
    for key, node in doc.items():
        if "robust_adaptive_controller" in key or key == "/**":
            values.update(node.get("ros__parameters", {}))
    return controller_gains_from(values)


def replay(data: dict, gains) -> dict:
    """Feed the state's inputs into the pure law as the node does; the law's outputs."""
    from piezo_control.core.law import RobustAdaptiveController
    from piezo_control.core.timebase import seconds

    col = {n: i for i, n in enumerate(data["names"])}
    rows = data["rows"]

    def fresh(r):
        # the state of a row as phi_hat(0): that row is then a first update (no step)
        phi = tuple(float(r[col[n]]) for n in ("phi_hat_m", "phi_hat_b", "phi_hat_k",
                                                "phi_hat_dc"))
        return RobustAdaptiveController(dataclasses.replace(gains, phi_hat_0=phi))

    out = np.full(len(rows), math.nan)
    terms = {}
    errors = 0
    frozen_rows, resyncs = [], []
    # whether the node computed a sample frozen (a hold's first sample back: the law disabled
    # at the held output, re-enabled bumplessly after it) depends on its wall-clock watchdog,
    # which the bag does not hold: both are tried at every sample and the hypotheses that
    # reproduce the node's v_in_unsat, phi_hat_dc and v_in exactly are kept (an anti-windup
    # step can look frozen, so a tie is resolved by the samples after it). Where none does,
    # the bag lacks some of the node's samples (its ~/state lost while the recorder lagged,
    # or the bag begins after the node's first sample): the replay starts again from that
    # row's state (a resync, counted).
    beams = []                          # (controller, frozen rows)
    for j, (t_ns, r) in enumerate(zip(data["t_ns"], rows)):
        inputs = (seconds(int(t_ns)), r[col["x"]], r[col["x_d"]], r[col["x_d_dot"]],
                  r[col["x_d_ddot"]])
        want = (r[col["v_in_unsat"]], r[col["phi_hat_dc"]], r[col["v_in"]])
        exact = []
        for base, fz in beams:
            for frozen in (False, True):
                c = copy.deepcopy(base)
                if frozen:
                    c.set_enabled(False, c.last_output)
                try:
                    v = c.update(*inputs)
                except ValueError:
                    errors += 1
                    v = c.last_output
                tm = c.terms()
                if frozen:
                    c.set_enabled(True)     # the node re-enables after the thawed sample
                if (tm["v_in_unsat"], tm["phi_hat_dc"], v) == want:
                    exact.append((c, fz + [j] if frozen else fz, v, tm))
        if not exact:
            resyncs.append(j)
            c = fresh(r)
            try:
                c.update(*inputs)
            except ValueError:
                errors += 1
            exact = [(c, beams[0][1] if beams else [], float(r[col["v_in"]]), c.terms())]
        exact.sort(key=lambda g: len(g[1]))
        beams = [(g[0], g[1]) for g in exact[:4]]
        _, _, v, tm = exact[0]
        out[j] = v
        for name, value in tm.items():
            terms.setdefault(name, []).append(value)
    frozen_rows = beams[0][1]
    return {"v_in": out, "terms": {k: np.array(v) for k, v in terms.items()},
            "errors": errors, "frozen_rows": frozen_rows, "resyncs": resyncs}


def setpoint_trajectories(bag: str) -> list:
    """The bag's setpoint messages parsed as the controller parses them, in order (those it
    refuses left out)."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from piezo_control.analysis.bag import find_topics
    from piezo_control.core.joint_trajectory import Refused
    from piezo_control.interfaces.messages import parse_trajectory

    store = get_typestore(Stores.ROS2_JAZZY)
    trajs = []
    with Reader(bag) as reader:
        topic = find_topics({c.topic: c.msgtype for c in reader.connections}).setpoint
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, _, raw in reader.messages(connections=conns):
            try:
                trajs.append(parse_trajectory(store.deserialize_cdr(raw, conn.msgtype), None))
            except Refused:
                continue
    return trajs


def run_start_ns(trajs, origin_ns: int | None = None) -> int:
    """The start of the run a bag's setpoint messages (in order) make: the last one's, or, when
    it continues earlier ones (a long run is sent in blocks of cycles, each starting before the
    previous one ends), the first block's of that chain; never before ``origin_ns``, the
    trajectory publisher's last ``~/origin`` (a ``~/restart`` also starts a trajectory within
    the last one's span, and is a new run, not a block)."""
    start = trajs[-1].start_ns
    for prev in reversed(trajs[:-1]):
        if not prev.start_ns < start <= prev.start_ns + prev.points[-1].t_ns:
            break
        start = prev.start_ns
    return start if origin_ns is None else max(start, int(origin_ns))


def last_origin_ns(bag: str) -> int | None:
    """The last ``~/origin`` of the bag's trajectory publisher, or None where the bag has
    none (:func:`piezo_control.analysis.joints.last_origin_ns`)."""
    from rosbags.rosbag2 import Reader

    from piezo_control.analysis import joints
    from piezo_control.analysis.bag import find_topics
    with Reader(bag) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        return joints.last_origin_ns(reader, types, find_topics(types))


def controller_reference(bag: str, t_ns) -> tuple:
    """``(ref, start_ns)``: ``ref[i] = (x_d, x_d_dot, x_d_ddot)`` at ``t_ns[i]`` as the
    controller builds its reference -- the bag's setpoint messages accepted in order (a later
    trajectory replaces an earlier one from its start, joint_trajectory_controller's rule),
    not the union of all their points -- and the start of the last trajectory (the one the run
    followed; before it the controller may not have run yet)."""
    from piezo_control.core.joint_trajectory import reference_of_trajectories

    trajs = setpoint_trajectories(bag)
    ref = reference_of_trajectories(trajs)
    start = trajs[-1].start_ns if trajs else None
    return np.array([ref.sample(int(k))[:3] for k in t_ns], dtype=float), start


def reference_check(data: dict) -> float:
    """Max |x_d(state) - x_d(the setpoint messages rebuilt, in order)| over the samples (m)."""
    from piezo_control.core.joint_trajectory import reference_of_trajectories
    trajs = data["trajectories"]
    if not trajs:
        return math.nan
    ref = reference_of_trajectories(trajs)
    col = {n: i for i, n in enumerate(data["names"])}
    first = min(t.start_ns + t.points[0].t_ns for t in trajs)
    worst = 0.0
    for t_ns, r in zip(data["t_ns"], data["rows"]):
        if t_ns < first:
            continue
        worst = max(worst, abs(ref.sample(int(t_ns))[0] - r[col["x_d"]]))
    return worst


def report(data: dict, rep: dict, gains, top: int = 8, around: int = 3) -> str:
    """The comparison, the sample intervals, and the largest output jumps traced to terms."""
    col = {n: i for i, n in enumerate(data["names"])}
    rows, t_ns = data["rows"], data["t_ns"]
    node_v = rows[:, col["v_in"]]
    law_v = rep["v_in"]
    dt = np.diff(t_ns) / 1e3                       # us
    period = float(np.min(dt))
    lines = [f"samples the controller took: {len(rows)}, intervals: min {period:.0f} us, median "
             f"{np.median(dt):.0f} us, p99 {np.percentile(dt, 99):.0f} us, max {dt.max():.0f} us; "
             f"over 1.5 times the shortest: {100 * np.mean(dt > 1.5 * period):.1f} %",
             f"pure law vs node: {len(rows) - len(rep['resyncs'])} of {len(rows)} samples "
             f"reproduced exactly (v_in_unsat, phi_hat_dc, v_in), {len(rep['frozen_rows'])} of "
             f"them computed frozen (a hold); {len(rep['resyncs'])} resyncs where the bag lacks "
             f"the node's samples (the first row, lost ~/state); law errors {rep['errors']}",
             f"reference: max |x_d(state) - x_d(setpoints rebuilt)| = {reference_check(data):.3g} m"]
    # each sample's output change split into the adaptation (v_hat_in) and the rest
    dv = np.diff(node_v)
    dhat = np.diff(rows[:, col["v_hat_in"]])
    ddc = np.diff(rows[:, col["phi_hat_dc"]])
    K3 = gains.K_inv[3]
    rect = -K3 * (dt * 1e-6) * rows[1:, col["sigma"]]   # the rectangle rule over the interval
    big = np.abs(dv) > 10.0
    lines.append(f"output steps > 10 V: {int(big.sum())}; of their size, the adaptive "
                 f"feed-forward v_hat_in carries {100 * np.sum(np.abs(dhat[big])) / max(1e-300, np.sum(np.abs(dv[big]))):.0f} %"
                 if big.any() else "no output step > 10 V")
    j = int(np.argmax(np.abs(ddc)))
    lines.append(f"largest phi_hat_dc step: {ddc[j]:+.2f} V at sample {j + 1}, interval "
                 f"{dt[j]:.0f} us, sigma {rows[j + 1, col['sigma']]:.4g} m/s: -K_inv[3] dt sigma "
                 f"= {rect[j]:+.2f} V")
    jumps = np.abs(dv)
    order = np.argsort(jumps)[::-1][:top]
    show = ("e_p", "e_p_dot", "sigma", "v_p", "v_v", "v_eq", "v_s", "v_d", "v_hat_in",
            "phi_hat_dc", "v_in")
    lines.append("largest output jumps (node), with the interval and terms around them "
                 "(-K3 dt sigma: the phi_hat_dc step the rectangle rule gives):")
    for j in sorted(order):
        lines.append(f"-- {node_v[j]:.2f} -> {node_v[j + 1]:.2f} V at sample {j + 1}")
        lines.append("    k  dt(us) -K3dtsig " + " ".join(f"{n:>10}" for n in show))
        for i in range(max(1, j + 1 - around), min(len(rows), j + 2 + around)):
            vals = " ".join(f"{rows[i, col[n]]:10.4g}" for n in show)
            lines.append(f"{i:5d} {dt[i - 1]:7.0f} {rect[i - 1]:8.3g} {vals}")
    return "\n".join(lines)


def closed_loop(intervals, gains, config: str = CONFIG) -> dict:
    """The in-process loop (the paper's stage and trajectory) sampled as a recorded run was:
    the controller takes a sample, then the stage runs ``intervals[i]`` periods with that
    command held (ZOH), repeating the sequence. No latency beyond the hold: what the irregular
    sampling alone costs. Returns the tracking metrics."""
    from piezo_control.core.law import RobustAdaptiveController
    from piezo_control.core.metrics import tracking_metrics
    from piezo_control.core.timebase import seconds
    from piezo_sim.core.loop import Config
    from piezo_sim.core.plant import Stage

    cfg = Config.from_yaml(config)
    stage = Stage(cfg.stage)
    ctrl = RobustAdaptiveController(gains)
    sample = cfg.trajectory.sample
    t, x, ref = [], [], []
    k = i = 0
    steps = cfg.default_steps()
    while k < steps:
        v = ctrl.update(seconds(stage.t_ns), stage.measure(), *sample(seconds(stage.t_ns)))
        for _ in range(int(intervals[i % len(intervals)])):
            tk = seconds(stage.t_ns)
            t.append(tk)
            x.append(stage.x)
            ref.append(sample(tk))
            stage.step(v)
        k += int(intervals[i % len(intervals)])
        i += 1
    ref = np.array(ref)
    return tracking_metrics(np.array(t), np.array(x), ref[:, 0], ref[:, 1], ref[:, 2])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.replay", description=__doc__.split(
        "\n\n")[0])
    ap.add_argument("bag", help="a recorded bag folder (with the controller's ~/state)")
    ap.add_argument("--config", default=CONFIG, help="ROS parameter file of the run's gains")
    ap.add_argument("--max-adaptation-step", type=float, default=None, metavar="S",
                    help="the law's max_adaptation_step of the run (0: none, as before it "
                         "existed); default: the config's")
    ap.add_argument("--top", type=int, default=8, help="how many jumps to list")
    ap.add_argument("--closed-loop", action="store_true",
                    help="also run the in-process loop sampled at the run's intervals, with "
                         "and without the adaptation step limit")
    args = ap.parse_args(argv)
    data = read(args.bag)
    gains = gains_from(args.config)
    if args.max_adaptation_step is not None:
        gains = dataclasses.replace(gains, max_adaptation_step=args.max_adaptation_step)
    rep = replay(data, gains)
    print(report(data, rep, gains, args.top))
    if args.closed_loop:
        period = int(np.min(np.diff(data["t_ns"])))
        intervals = [max(1, round(int(d) / period)) for d in np.diff(data["t_ns"])]
        print(f"in process, sampled at this run's intervals (mean {np.mean(intervals):.2f} "
              "periods), the paper pattern, max / RMS error in motion, max / RMS at rest (um):")
        for limit in (0.0, gains.max_adaptation_step or 0.0):
            m = closed_loop(intervals, dataclasses.replace(gains, max_adaptation_step=limit))
            print(f"  max_adaptation_step = {limit:g} s: "
                  f"{m['max_abs_error_motion_m'] * 1e6:.3f} / {m['rms_error_motion_m'] * 1e6:.3f}, "
                  f"{m['max_abs_error_steady_m'] * 1e6:.3f} / {m['rms_error_steady_m'] * 1e6:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

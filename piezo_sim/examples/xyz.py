"""An XYZ stage in one command: three axes, a planner's three-joint trajectory, the XY path.

    python -m piezo_sim.examples.xyz --config config/paper.yaml --out runs/xyz
    python -m piezo_sim.examples.xyz --config config/paper.yaml --out runs/xyz --realtime

Starts, per axis ``x``, ``y``, ``z`` (namespace and joint name alike), a plant, a controller
(``joint_name`` = the axis) and a recorder, and one ``xyz_planner``
(:mod:`piezo_control.examples.planner`) that sends one JointTrajectory of the three joints to
the three ``setpoint`` topics; each controller follows its own joint. Lockstep by default (each
plant steps on its controller's answer; the planner's stamp 0 starts every axis at its first
sample), ``--realtime`` at the configured rate (the planner stamps its path 0.2 s ahead). When
the run is over the bags are analysed (``piezo_control.analysis.analyze``: per-axis figures
and ``metrics.json`` in ``OUT/<axis>_analysis``) and ``OUT/xy_path.png`` draws the XY path,
desired against actual. Exit code 0 when every node exited 0 and the analysis ran.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

from piezo_control.examples.path import JOINTS, LEG_S, SETTLE_S, square_path
from piezo_control.examples.path import NODE_NAME as PLANNER_NAME
from piezo_sim.graph.children import Child, stop_all
from piezo_sim.graph.commands import child_env, node_command

PLANT, CONTROLLER = "piezo_sim.nodes.plant", "piezo_control.nodes.controller"
RECORDER, PLANNER = "piezo_control.nodes.recorder", "piezo_control.examples.planner"
TAIL_S = 0.05          # run on past the path's end (the axes at goal)


def _duration() -> float:
    return square_path()[-1][0] + TAIL_S


def run(config: str, out: str, realtime: bool = False, timeout: float = 600.0,
        figures: bool = True) -> dict:
    """Run the example; return ``{"codes": {node: exit code}, "metrics": {axis: ...},
    "xy_png": path}`` (``figures=False``: each axis's analysis without its PNGs, the XY path
    still drawn)."""
    from piezo_control.analysis import analyze
    from piezo_sim.core.loop import Config

    cfg = Config.from_yaml(config)
    steps = int(round(_duration() * cfg.stage.fs)) + 1
    lockstep = not realtime
    env = child_env()
    logs = tempfile.mkdtemp(prefix="piezo_xyz_")
    os.makedirs(out, exist_ok=True)
    children = []
    files = [os.path.abspath(config)]
    for a in JOINTS:
        ns = f"/{a}"
        remaps = [("/clock", f"{ns}/clock")] if lockstep else []
        bag = os.path.join(out, a)
        joint = {"joint_name": f"'{a}'"}       # quoted: YAML reads y as true
        children.append(Child(f"{ns}/recorder", node_command(
            RECORDER, [], ns, lockstep, {"output": bag, "nice_middleware": lockstep}, remaps),
            env, logs))
        children.append(Child(f"{ns}/controller", node_command(
            CONTROLLER, files, ns, lockstep,
            dict(joint, **({"clock_from_position": True} if lockstep else {})),
            remaps), env, logs))
        children.append(Child(f"{ns}/plant", node_command(
            PLANT, files, ns, lockstep,
            dict(joint, **({"lockstep": True, "steps": steps} if lockstep else {})),
            remaps), env, logs))
    children.append(Child("/planner", node_command(
        PLANNER, [], "", False, {"start_delay": 0.0 if lockstep else 0.2,
                                 "min_subscribers": 2}), env, logs))   # controller, recorder
    codes = {}
    try:
        _wait_done(children, lockstep, steps, timeout)
    finally:
        stop_all(children, codes)
    metrics, data = {}, {}
    for a in JOINTS:
        d = analyze.load_bag(os.path.join(out, a), joint=a)
        m = analyze.compute_metrics(d)
        analyze.write_outputs(d, m, os.path.join(out, f"{a}_analysis"), figures=figures)
        data[a], metrics[a] = d, m
    png = os.path.join(out, "xy_path.png")
    xy = xy_figure(data["x"], data["y"], png)
    return {"codes": codes, "metrics": metrics, "xy": xy, "xy_png": png, "logs": logs}


def _wait_done(children, lockstep: bool, steps: int, timeout: float) -> None:
    """Lockstep: until every plant's latched ``~/done`` and every recorder's ``~/recorded``
    counts hold the ``steps`` positions and commands of its axis; real time: the path's
    duration after the planner has sent it (its ``~/done``), plus a margin, and a second for
    the recorders (their counts cannot be checked against a number of samples there)."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Bool, UInt64MultiArray

    from piezo_control.interfaces import messages, names

    rclpy.init()
    node = rclpy.create_node("xyz_example")
    latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    done, counts = set(), {}
    topics = ([f"/{a}/{names.PLANT}/{names.DONE}" for a in JOINTS] if lockstep
              else [f"/{PLANNER_NAME}/{names.DONE}"])
    for t in topics:
        node.create_subscription(Bool, t, lambda m, t=t: m.data and done.add(t), latched)
    for a in JOINTS:
        node.create_subscription(
            UInt64MultiArray, f"/{a}/{names.RECORDER}/{names.RECORDED_COUNTS}",
            lambda m, a=a: counts.__setitem__(a, messages.recorded_counts(m)), latched)

    def recorded() -> bool:
        return all(min(counts.get(a, {}).get(t, 0) for t in (names.POSITION, names.VOLTAGE))
                   >= steps for a in JOINTS)
    end = time.monotonic() + timeout
    try:
        def spin_until(condition, what):
            while not condition():
                if time.monotonic() > end or any(not c.alive() for c in children):
                    raise RuntimeError(f"the run did not finish ({what}; done: {sorted(done)}, "
                                       f"recorded: {counts}); logs: {children[0].err_path}")
                rclpy.spin_once(node, timeout_sec=0.1)
        spin_until(lambda: len(done) == len(topics), "waiting for ~/done")
        if lockstep:
            spin_until(recorded, "waiting for the recorders")
        else:
            t_end = time.monotonic() + _duration() + 0.5
            spin_until(lambda: time.monotonic() > t_end, "running")
            time.sleep(1.0)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def xy_figure(dx, dy, path: str) -> dict:
    """The XY path, desired against actual, as a PNG; its numbers (max and RMS XY error in µm,
    from the end of the settling dwell on)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    # x's samples from the end of the settling dwell on; y at the same instants (lockstep:
    # the same stamps; real time: the two stages' own clocks, y interpolated)
    t0 = max(dx.t_ns[0], dy.t_ns[0]) + int(SETTLE_S * 1e9)
    keep = (dx.t_ns >= t0) & (dx.t_ns <= dy.t_ns[-1])
    tx = dx.t_ns[keep].astype(float)
    ty = dy.t_ns.astype(float)
    xd, xa = dx.x_d[keep] * 1e6, dx.x[keep] * 1e6
    yd, ya = np.interp(tx, ty, dy.x_d) * 1e6, np.interp(tx, ty, dy.x) * 1e6
    common = tx
    err = np.hypot(xa - xd, ya - yd)
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    ax.plot(xd, yd, "k--", lw=1.0, label="desired")
    ax.plot(xa, ya, "C0", lw=1.2, label="actual")
    ax.set_xlabel("x (µm)")
    ax.set_ylabel("y (µm)")
    ax.set_aspect("equal")
    rms = float(np.sqrt(np.mean(err ** 2)))
    ax.set_title(f"XY path: max |error| {err.max():.3f} µm, RMS {rms:.3f} µm")
    ax.legend(loc="center")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"samples": len(common), "max_xy_error_um": float(err.max()),
            "rms_xy_error_um": rms, "leg_s": LEG_S}


def main(argv=None) -> int:
    """Entry point of ``piezo_xyz``."""
    ap = argparse.ArgumentParser(prog="piezo_xyz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="config/paper.yaml")
    ap.add_argument("--out", default="runs/xyz")
    ap.add_argument("--realtime", action="store_true", help="real time instead of lockstep")
    ap.add_argument("--timeout", type=float, default=600.0, help="wall seconds at most")
    args = ap.parse_args(argv)
    try:
        res = run(args.config, args.out, args.realtime, args.timeout)
    except (RuntimeError, OSError) as exc:
        print(f"piezo_xyz: {exc}", file=sys.stderr)
        return 1
    summary = {"xy": res["xy"], "xy_png": res["xy_png"], "exit_codes": res["codes"],
               "axes": {a: {k: res["metrics"][a].get(k) for k in
                            ("max_abs_error_motion_m", "max_abs_error_steady_m", "samples")
                            if k in res["metrics"][a]} for a in JOINTS}}
    print(json.dumps(summary, indent=2, default=str))
    return 0 if all(c == 0 for c in res["codes"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())

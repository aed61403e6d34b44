"""The controller from outside, as a ROS planner drives it: plain rclpy, no project helpers.

A stand-in stage (this test) publishes ``position`` samples and reads ``voltage`` and the
controller's ``~/state`` (``x_d``, ``x_d_dot``: the reference it used); a stand-in planner
publishes ``setpoint`` trajectories the way MoveIt, teleop or a scripted sequence would. Each
case of joint_trajectory_controller's semantics is checked in lockstep (sim time) and in real
time (the stage's stamps are its own clock): stamp 0, a future stamp, a single point with
time_from_start, replacement, several joints, a multi-joint ``position``, at goal, bad input.
"""

import os
import subprocess
import sys
import time

import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.context import Context                                   # noqa: E402
from rclpy.executors import SingleThreadedExecutor                  # noqa: E402
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,  # noqa: E402
                       ReliabilityPolicy)
from rclpy.signals import SignalHandlerOptions                      # noqa: E402
from builtin_interfaces.msg import Duration                         # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray                     # noqa: E402
from sensor_msgs.msg import JointState                              # noqa: E402
from std_msgs.msg import Float64                                    # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

P = 400_000              # 2.5 kHz sample period (ns)
MS = 1_000_000
BASE = 1_000 * 1_000_000_000   # the stage's clock starts at 1000 s (stamps are never 0)


class Rig:
    """A stage, a planner and an observer in one plain rclpy node; the controller a process."""

    def __init__(self, sim: bool, tmp_path, domain: int, joint="y", extra=()):
        self.sim = sim
        self.domain = domain
        env = dict(os.environ, ROS_DOMAIN_ID=str(self.domain),
                   ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
        args = ["-p", f"use_sim_time:={'true' if sim else 'false'}",
                "-p", f"joint_name:='{joint}'",          # quoted: YAML reads y as true
                "-p", "sensor_timeout:=10.0", "-p", "setpoint_timeout:=10.0",
                "-p", "diagnostics_period:=0.1", "-p", "bumpless_start:=false",
                "-p", "state_publish_rate:=2500.0"]     # real time: ~/state at every sample
        for e in extra:
            args += ["-p", e]
        self.log = open(tmp_path / "controller.log", "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "piezo_control.nodes.controller", "--ros-args", *args],
            env=env, stdout=self.log, stderr=subprocess.STDOUT)
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=self.domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("planner_test", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self.pub_pos = self.node.create_publisher(JointState, "position", qos)
        self.pub_sp = self.node.create_publisher(JointTrajectory, "setpoint", 10)   # a planner's
        self.states, self.voltages, self.diags = {}, [], []
        self.node.create_subscription(JointState, "robust_adaptive_controller/state",
                                      self._on_state, qos)
        self.node.create_subscription(Float64, "voltage", lambda m: self.voltages.append(m.data),
                                      qos)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.spin_until(lambda: self.pub_pos.get_subscription_count() >= 1
                        and self.pub_sp.get_subscription_count() >= 1
                        and len(self.node.get_publishers_info_by_topic(
                            "/robust_adaptive_controller/state")) >= 1,
                        180.0, "the controller")      # (a loaded machine starts slowly)
        self.spin(0.3)
        self.joint = joint

    def _on_state(self, m):
        t = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        self.states[t] = dict(zip(m.name, m.position))

    def _on_diag(self, m):
        for st in m.status:
            if "robust_adaptive_controller" in st.name:
                level = st.level[0] if isinstance(st.level, bytes) else int(st.level)
                self.diags.append((level, st.message, {kv.key: kv.value for kv in st.values}))

    def spin(self, s):
        end = time.monotonic() + s
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)

    def spin_until(self, pred, timeout=60.0, what="condition"):
        end = time.monotonic() + timeout
        while not pred():
            assert time.monotonic() < end, f"timed out waiting for {what}"
            assert self.proc.poll() is None, f"the controller exited ({self.proc.returncode})"
            self.ex.spin_once(timeout_sec=0.01)

    def send(self, stamp_ns, points, names=None):
        """``points``: (time_from_start ns, positions, velocities, accelerations) per point."""
        m = JointTrajectory()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        m.joint_names = list(names or [self.joint])
        for tfs, pos, vel, acc in points:
            p = JointTrajectoryPoint()
            p.positions, p.velocities, p.accelerations = list(pos), list(vel), list(acc)
            p.time_from_start = Duration(sec=tfs // 1_000_000_000, nanosec=tfs % 1_000_000_000)
            m.points.append(p)
        self.pub_sp.publish(m)
        self.spin(0.2)

    def position(self, t_ns, x=0.0, names=None, positions=None):
        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
        m.name = list(names or [self.joint])
        m.position = list(positions if positions is not None else [x])
        self.pub_pos.publish(m)

    def sample(self, t_ns, x=0.0, names=None, positions=None):
        """Publish the position sample stamped ``t_ns``; the state that answered it."""
        n = len(self.voltages)
        self.position(t_ns, x, names, positions)
        self.spin_until(lambda: len(self.voltages) > n, what=f"the answer to {t_ns}")
        self.spin_until(lambda: t_ns in self.states or self.voltages[-1] == 0.0, 2.0,
                        f"the state of {t_ns}")
        return self.states.get(t_ns)

    def ref(self, t_ns, **kw):
        s = self.sample(t_ns, **kw)
        return None if s is None else (s["x_d"], s["x_d_dot"])

    def diag(self, pred, what, since=None):
        """The first report from now on (or from ``self.diags[since]``) that meets ``pred``."""
        n = len(self.diags) if since is None else since
        self.spin_until(lambda: any(pred(*d) for d in self.diags[n:]), 60.0, what)
        return next(d for d in self.diags[n:] if pred(*d))

    def close(self):
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
        self.log.close()


@pytest.fixture(params=[True, False], ids=["lockstep", "real_time"])
def rig(request, tmp_path, ros_domain):
    r = Rig(request.param, tmp_path, ros_domain)      # (the suite's domain for this test)
    yield r
    r.close()


def approx(v, w, tol=1e-12):
    return v is not None and all(abs(a - b) <= tol for a, b in zip(v, w))


def test_stamp_zero_starts_now_and_a_single_point_is_a_move(rig):
    # nothing yet: real time answers the safe voltage, lockstep waits for a trajectory
    rig.position(BASE, x=2e-6)
    if not rig.sim:    # (a loaded machine can take a while to answer)
        rig.spin_until(lambda: rig.voltages, what="the safe voltage")
    rig.spin(0.3)
    assert rig.states == {} and len(rig.voltages) == (0 if rig.sim else 1)
    # stamp 0 = now (the first sample from here: lockstep the waiting one, real time the
    # next); one point 0.1 s from start: a move from where the stage is (2 um), linear
    # (positions only): 2 -> 12 um over 0.1 s, 100 um/s
    rig.send(0, [(100 * MS, [12e-6], [], [])])
    if rig.sim:
        rig.spin_until(lambda: BASE in rig.states, what="the waiting sample")
        assert approx((rig.states[BASE]["x_d"], rig.states[BASE]["x_d_dot"]), (2e-6, 1e-4))
        t0 = BASE
    else:
        t0 = BASE + 10 * P
        assert approx(rig.ref(t0, x=2e-6), (2e-6, 1e-4))
    assert approx(rig.ref(t0 + 125 * P, x=2e-6), (7e-6, 1e-4), 1e-11)   # half way (50 ms)
    assert approx(rig.ref(t0 + 250 * P, x=2e-6), (12e-6, 0.0))          # there: held
    assert approx(rig.ref(t0 + 400 * P, x=2e-6), (12e-6, 0.0))
    level, message, _ = rig.diag(lambda lv, m, v: m == "at goal", "at goal")
    assert level == 0          # OK, not "setpoint stale"


def test_a_future_stamp_holds_until_then_and_replacement_splices(rig):
    rig.send(BASE, [(0, [5e-6], [0.0], []), (100 * MS, [5e-6], [0.0], [])])   # hold 5 um
    assert approx(rig.ref(BASE + P), (5e-6, 0.0))
    # a future stamp (BASE + 0.2 s): 5 -> 10 um by 0.1 s later, cubic rest to rest
    rig.send(BASE + 200 * MS, [(100 * MS, [10e-6], [0.0], [])])
    assert approx(rig.ref(BASE + 400 * P), (5e-6, 0.0))               # 0.16 s: still held
    assert approx(rig.ref(BASE + 625 * P), (7.5e-6, 7.5e-5))          # 0.25 s: half way
    # replacement from 0.27 s on: the rest of the cubic goes; from its state there to 20 um
    rig.send(BASE + 270 * MS, [(100 * MS, [20e-6], [0.0], [])])
    s = rig.ref(BASE + 676 * P)                                      # 0.2704 s: the new one
    assert s is not None and s[1] > 6.3e-5     # heads for 20 um (it left the old at 6.3e-5)
    assert approx(rig.ref(BASE + 1000 * P), (20e-6, 0.0))             # 0.4 s: at goal
    # stamp 0 after stamped messages is taken (it used to be locked out)
    rig.send(0, [(40 * MS, [4e-6], [], [])])
    s = rig.ref(BASE + 1001 * P)
    assert s is not None and s[0] == pytest.approx(20e-6, abs=1e-12) and s[1] < 0.0


def test_several_joints_the_controller_takes_its_own(rig):
    rig.send(BASE, [(0, [1e-6, 2e-6, 3e-6], [0.0] * 3, []),
                    (10 * MS, [4e-6, 5e-6, 6e-6], [0.0] * 3, [])], names=["x", "y", "z"])
    assert approx(rig.ref(BASE + 25 * P), (5e-6, 0.0))                # y: 2 -> 5 um, at goal
    # a three-joint position (an XYZ stage driver): its joint by name
    s = rig.sample(BASE + 26 * P, names=["x", "y", "z"], positions=[9e-6, 4.5e-6, 1e-6])
    assert s is not None and s["x"] == 4.5e-6


def test_a_message_without_its_joint_or_with_bad_values_is_refused_whole(rig):
    rig.send(BASE, [(0, [3e-6], [0.0], [0.0])])
    assert approx(rig.ref(BASE + P), (3e-6, 0.0))
    bad = [
        ([(0, [1e-6, 2e-6], [], [])], ["x", "z"]),                     # its joint missing
        ([(0, [float("nan")], [], [])], None),                          # non-finite
        ([(0, [1e-6, 2e-6], [], [])], ["y"]),                          # lengths differ
        ([(10 * MS, [1e-6], [], []), (5 * MS, [2e-6], [], [])], None),  # out of time order
    ]
    for points, names in bad:
        rig.send(BASE + 2 * P, points, names)
    # the reference in force stays
    assert approx(rig.ref(BASE + 3 * P), (3e-6, 0.0))
    _, _, values = rig.diag(lambda lv, m, v: v.get("bad_setpoint") == "4", "4 refusals")
    for reason in ("joint mismatch", "non-finite setpoint",
                   "positions must hold one value per joint", "points not in time order"):
        assert f"setpoint {reason}" in values["rejects"], values["rejects"]
    # positions without its joint: refused, and /diagnostics is WARN while most are refused
    # (the report may come while they are still being sent: looked for from their start on)
    before = len(rig.diags)
    for k in range(4, 40):
        rig.position(BASE + k * P, names=["x", "z"], positions=[1e-6, 2e-6])
        rig.spin(0.01)
    level, message, _ = rig.diag(lambda lv, m, v: lv == 1 and "refused" in m, "WARN while blind",
                                 since=before)
    assert "another joint" in message

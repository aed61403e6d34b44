"""The graph runner's subscriptions for one axis: every sample of the loop, keyed by stamp, and
the latched facts the runner waits on.

Samples: ``~/ground_truth`` (in order), ``position`` and ``setpoint`` decoded by
:mod:`piezo_control.interfaces.messages` (the controller's rules: what it ignores is no sample
here either; a setpoint message gives one sample per point, at ``header.stamp +
time_from_start``), the controller's ``~/state`` (``v_in``) and ``voltage`` (no stamp: in order
of arrival). Readers are reliable with a deep history, transient-local in lockstep, where the
writers keep their history for readers that matched late. Latched: the plant's ``~/done``
(std_msgs/Bool), the trajectory's ``~/origin`` (builtin_interfaces/Time) and, when recording,
the recorder's ``~/recorded`` counts (std_msgs/UInt64MultiArray) and ``~/ready``
(std_msgs/Bool: every topic subscribed and matched). With the real-time loop
(``loop``), also its ``~/samples`` (every sample, in batches). A loop of several joints
(``joints``): the first joint's position, setpoint, state and voltage stand for the stamps;
``~/samples`` has every joint.
"""

from __future__ import annotations

import time

from piezo_control.core.timebase import seconds, stamp_ns
from piezo_control.interfaces import messages, names
from piezo_control.interfaces.messages import (BadInput, parse_position, parse_trajectory,
                                               setpoints_of)
from piezo_sim.graph.commands import lockstep_setpoints


class Collector:
    """The runner's subscriptions for one axis (namespace ``ns``, ``/x`` style or ``""``)."""

    def __init__(self, node, ns: str, depth: int, durable: bool, record: bool = False,
                 loop: bool = False, joints=()):
        from builtin_interfaces.msg import Time
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, Float64, Float64MultiArray, UInt64MultiArray
        from trajectory_msgs.msg import JointTrajectory

        from piezo_control.ros.qos import latched_qos
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if durable
                         else DurabilityPolicy.VOLATILE)
        self.ns = ns
        # a loop of several joints: position, setpoint and ~/state name them all, voltage is a
        # Float64MultiArray; the first joint stands for the stamps (the same points on each)
        self.many = len(joints) > 1
        self.joint = joints[0] if self.many else None
        # by stamp: in lockstep the plant may send sample 0 again (see plant_node), the
        # trajectory then publishes its point again and the controller answers it again
        self.truth: list = []      # (t_ns, [x, x_dot, ...])
        self.position: dict = {}   # t_ns -> y
        self.setpoint: dict = {}   # t_ns -> (x, v, a)
        self.trajectories: list = []   # the setpoint messages in arrival order
        self.state: dict = {}      # t_ns -> v_in of the controller's ~/state
        self.voltage: list = []    # in order of arrival (no stamp)
        self._v_in_index = None
        self.done = False
        self.truth_names: tuple = ()
        self.first_wall = None
        self.done_wall = None
        self.origin_ns = None      # the trajectory's time origin (~/origin), when one came
        self.origins = 0           # ~/origin messages received
        self.recorded = None       # the recorder's last ~/recorded message
        self.recorder_ready = not record   # the recorder's ~/ready said true (or none)
        self.restart_ns = 0        # real time: samples before the trajectory's restart are dropped
        self.restart_wall = None
        self.samples: list = []    # the real-time loop's ~/samples batches (rows arrays)
        self.sample_names: tuple = ()

        def sub(msg_type, topic, callback, profile=qos):
            return node.create_subscription(msg_type, topic, callback, profile)
        plant = names.PLANT
        self.subs = {
            names.GROUND_TRUTH: sub(JointState, names.node_topic(ns, plant, names.GROUND_TRUTH),
                                    self._on_truth),
            names.POSITION: sub(JointState, names.topic(ns, names.POSITION), self._on_position),
            names.SETPOINT: sub(JointTrajectory, names.topic(ns, names.SETPOINT),
                                self._on_setpoint),
            names.VOLTAGE: sub(Float64MultiArray if self.many else Float64,
                               names.topic(ns, names.VOLTAGE), self._on_voltage),
            names.STATE: sub(JointState, names.node_topic(ns, names.CONTROLLER, names.STATE),
                             self._on_state),
            names.DONE: sub(Bool, names.node_topic(ns, plant, names.DONE), self._on_done,
                            latched_qos()),
            names.ORIGIN: sub(Time, names.node_topic(ns, names.TRAJECTORY, names.ORIGIN),
                              self._on_origin, latched_qos()),
        }
        if loop:
            self.subs[names.SAMPLES] = sub(
                Float64MultiArray, names.node_topic(ns, names.CONTROLLER, names.SAMPLES),
                self._on_samples)
        if record:
            self.subs[names.RECORDED_COUNTS] = sub(
                UInt64MultiArray, names.node_topic(ns, names.RECORDER, names.RECORDED_COUNTS),
                self._on_recorded, latched_qos())
            self.subs[names.READY] = sub(
                Bool, names.node_topic(ns, names.RECORDER, names.READY), self._on_ready,
                latched_qos())

    def matched(self, *topics) -> bool:
        """Every named subscription (keys of ``subs``) has matched a publisher."""
        return all(self.subs[n].get_publisher_count() >= 1 for n in topics)

    def _on_truth(self, msg):
        if self.first_wall is None:
            self.first_wall = time.monotonic()
            self.truth_names = tuple(msg.name)
        self.truth.append((stamp_ns(msg.header.stamp), msg.position.tolist()))

    def _on_position(self, msg):
        try:
            t_ns, x = parse_position(msg, self.joint)
        except BadInput:
            return
        self.position.setdefault(t_ns, x)

    def _on_setpoint(self, msg):
        try:
            traj = parse_trajectory(msg, self.joint)
        except BadInput:
            return
        self.trajectories.append(traj)
        for t_ns, x, v, a in setpoints_of(traj):
            self.setpoint.setdefault(t_ns, (x, v, a))

    def _on_state(self, msg):
        if self._v_in_index is None:
            self._v_in_index = list(msg.name).index(
                f"{self.joint}.v_in" if self.many else "v_in")
        self.state.setdefault(stamp_ns(msg.header.stamp), float(msg.position[self._v_in_index]))

    def _on_samples(self, msg):
        try:
            rows = messages.sample_rows(msg)
        except BadInput:
            return
        self.sample_names = messages.sample_columns(msg)
        self.samples.append(rows)

    def _on_voltage(self, msg):
        self.voltage.append(float(msg.data[0]) if self.many else float(msg.data))

    def _on_done(self, msg):
        if msg.data and not self.done:
            self.done = True
            self.done_wall = time.monotonic()

    def _on_origin(self, msg):
        self.origin_ns = stamp_ns(msg)
        self.origins += 1

    def _on_recorded(self, msg):
        self.recorded = msg

    def _on_ready(self, msg):
        self.recorder_ready = self.recorder_ready or bool(msg.data)

    def complete(self, steps: int) -> bool:
        """Lockstep: the plant is done and every sample of the run is here."""
        return (self.done and len(self.truth) >= steps and len(self.position) >= steps
                and len(self.setpoint) >= lockstep_setpoints(steps)[1] and len(self.state) >= steps
                and len(self.voltage) >= steps)

    def counts(self) -> dict:
        """Samples per topic (distinct stamps; voltage: messages)."""
        return {"ground_truth": len(self.truth), "position": len(self.position),
                "setpoint": len(self.setpoint), "state": len(self.state),
                "voltage": len(self.voltage)}

    def last_t(self) -> float:
        return seconds(self.truth[-1][0]) if self.truth else 0.0


def unrecorded(c: Collector, steps: int) -> dict:
    """Topic -> (recorded, expected) of what the axis's recorder (its last ``~/recorded``) does
    not hold yet of what this runner received; ``{}`` when it holds everything."""
    expected = {names.POSITION: len(c.position), names.VOLTAGE: len(c.voltage),
                f"{names.CONTROLLER}/{names.STATE}": len(c.state),
                f"{names.PLANT}/{names.GROUND_TRUTH}": len(c.truth),
                names.SETPOINT: lockstep_setpoints(steps)[0]}   # messages, several points each
    got = messages.recorded_counts(c.recorded) if c.recorded is not None else {}
    return {t: (got.get(t, 0), n) for t, n in expected.items() if got.get(t, 0) < n}

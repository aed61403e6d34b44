"""The ROS side of the real-time loop: what the controller node holds when ``stage_driver`` is set.

:class:`RealtimeShell` loads the stage driver by name (``piezo_control.realtime.driver``),
declares the driver's parameters on a parameter node of its own beside the controller
(:class:`DriverNode`: for ``sim`` that is ``piezo_plant`` with the plant's schema, so the same
params file sets the stage either way) and starts the loop: in a process of its own
(``loop_process``, :class:`~piezo_control.realtime.process.LoopProcess`, which builds the
driver and the cycle there) or as a :class:`~piezo_control.realtime.loop.RealtimeLoop` thread
around the node's :class:`~piezo_control.core.cycle.ControlCycle`; both have one interface. The ROS side then works at its own pace, as ros2_control's does around its loop:
setpoints, gains, enable and reset go in through the loop's mailbox (the node's callbacks post
them), and a timer at ``loop_publish_rate`` takes out what the loop made -- the newest sample
as ``position`` and ``voltage`` (live views: ``ros2 topic echo position`` shows the stage),
every sample since the last batch as one ``~/samples`` message (``std_msgs/Float64MultiArray``,
rows of :data:`~piezo_control.realtime.handover.SAMPLE_FIELDS`, the record), ``~/state`` at
``state_publish_rate`` and the driver's ground truth, and writes the loop's queued log lines.
The same timer reads the loop's counters into a
:class:`~piezo_control.realtime.health.TimingHealth` (late ticks and skipped deadlines per
second, the host starving the loop, latched stalls: ``/diagnostics`` and a log line at each
change). Nothing here runs in the loop's thread; nothing the loop's thread runs waits for this.
"""

from __future__ import annotations

import math
import sys
import time
from array import array

import numpy as np
from builtin_interfaces.msg import Time
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension

from piezo_control.core.params import ParamError
from piezo_control.core.schemas import CONTROLLER
from piezo_control.interfaces import names
from piezo_control.realtime import driver as drivers
from piezo_control.realtime.clock import MonotonicClock
from piezo_control.realtime.handover import SampleRing, sample_fields, state_values
from piezo_control.realtime.health import TimingHealth
from piezo_control.realtime.process import LoopProcess, LoopSpec
from piezo_control.realtime.loop import RealtimeLoop
from piezo_control.ros.diagnostics import LatencyHistogram, guarded, log_at
from piezo_control.ros.parameters import SchemaParameters, StartupError
from piezo_control.ros.qos import OBSERVE_DEPTH, loop_qos, observe_qos

RING_SECONDS = 2.0             # the ring holds this much of the loop: the ROS side's slack
# A thread that wants the GIL waits up to the switch interval (5 ms by default) for the thread
# holding it; the ROS side must hand it to the woken loop thread sooner than that
GIL_SWITCH_S = 100e-6


class DriverNode(Node):
    """The stage driver's parameters (its ``SCHEMA``, taken at start) and its ground truth."""

    def __init__(self, name: str, schema, host_schema, **kwargs):
        super().__init__(name, **kwargs)
        # a -p reaches every node of the process: the controller's names are not typos here
        self.params = SchemaParameters(self, schema, check=self._refuse_changes,
                                       others=[p.name for p in host_schema])
        self._started = True

    def _refuse_changes(self, values: dict) -> None:
        changed = [k for k, v in values.items() if v != self.params.values.get(k)] \
            if hasattr(self, "_started") else []
        if changed:
            raise ParamError(changed[0], values[changed[0]], "the stage driver takes its "
                             "parameters at start (restart the controller with the new value)")


def open_driver_parameters(node, name: str) -> tuple:
    """The stage driver ``name``'s factory, with its parameters on a parameter node of its own
    beside ``node`` (:class:`DriverNode`): ``(factory, [that node], its values)``; a driver
    that cannot be found, or parameters it refuses, are a :class:`StartupError` in one line."""
    try:
        factory = drivers.load(name)
    except drivers.DriverError as exc:
        raise StartupError(str(exc)) from None
    schema = getattr(factory, "SCHEMA", None)
    if schema is None:
        return factory, [], {}
    node_name = getattr(factory, "NODE_NAME", name)
    try:
        params = DriverNode(node_name, schema, node.params.schema,
                            namespace=node.get_namespace(), context=node.context)
    except StartupError as exc:
        raise StartupError(f"stage driver {name!r} (its node {node_name}): {exc}") from None
    return factory, [params], params.params.values


class RealtimeShell:
    """The loop and its ROS side, a member of the controller node (see the module docstring)."""

    def __init__(self, node, values: dict, cycle):
        self.node = node
        name = values["stage_driver"]
        factory, self.companions, dvalues = open_driver_parameters(node, name)
        self.driver_node = self.companions[0] if self.companions else None
        spin_ns = int(values["spin_before_deadline"] * 1e9)
        fs = values["fs"]
        if "fs" in dvalues and dvalues["fs"] != fs:    # (identify refuses it alike)
            for n in self.companions:
                n.destroy_node()
            raise StartupError(f"stage driver {name!r}: fs = {fs:g} Hz here, {dvalues['fs']:g} "
                               "Hz on the stage driver: one tick per sample, so they must be "
                               "the same")
        self.joint = values["joint_name"]
        joints = CONTROLLER.joints(values)
        self.joints = joints if len(joints) > 1 else (self.joint,)
        self.fields = sample_fields(joints if len(joints) > 1 else None)
        self.col = {name: i for i, name in enumerate(self.fields)}
        # each joint's x and v_in columns (one joint: the plain names)
        pre = [f"{j}." for j in joints] if len(joints) > 1 else [""]
        self._x_cols = [self.col[p + "x"] for p in pre]
        self._v_cols = [self.col[p + "v_in"] for p in pre]
        # ROS time = the monotonic clock + a fixed offset: stamps on the system clock's epoch, a
        # grid no clock step bends (CLOCK_MONOTONIC is the same in a child process)
        epoch = node.get_clock().now().nanoseconds - time.monotonic_ns()
        state_every = max(1, round(fs / values["state_publish_rate"]))
        capacity = max(1024, math.ceil(RING_SECONDS * fs))
        sched = {"priority": values["thread_priority"], "cpus": values["cpu_affinity"],
                 "lock_memory": values["lock_memory"]}
        stall_ns = int(values["late_tick_error"] * 1e9)
        self.health = TimingHealth(node.period_ns, values["late_tick_warn_rate"], stall_ns)
        try:
            if values["loop_process"]:
                self.loop = LoopProcess(LoopSpec(
                    name, dict(dvalues), dict(values), node.period_ns, epoch, state_every,
                    capacity, sched, spin_ns, bool(values["bumpless_start"]), stall_ns))
            else:
                clock = MonotonicClock(spin_ns)
                driver = factory(dvalues, clock)
                drivers.check_joint_limits(driver, values)
                self.loop = RealtimeLoop(driver, cycle, node.period_ns, clock, epoch_ns=epoch,
                                         state_every=state_every,
                                         ring=SampleRing(capacity, width=len(self.fields)),
                                         sched=sched, stall_ns=stall_ns)
        except Exception as exc:   # a driver that cannot be built: one line, exit 2
            for n in self.companions:
                n.destroy_node()
            raise StartupError(f"stage driver {name!r}: {exc}") from None
        self.ring_read = 0            # rows taken from the ring so far
        self.lost = 0                 # rows the loop overwrote before they were taken
        self.lateness = LatencyHistogram()
        self.work = LatencyHistogram()
        self._last_state = self._last_gt = None
        self.pub_gt = None            # the driver's ground truth, at the rate it snapshots it
        qos = loop_qos(values["qos_reliability"], values["qos_depth"])
        self.pub_position = node.create_publisher(JointState, names.POSITION, qos)
        # one joint: std_msgs/Float64; several: one Float64MultiArray, a value per joint in
        # the order its layout's label names (as forward_command_controller's commands)
        self.many = len(self.joints) > 1
        self.pub_voltage = node.create_publisher(Float64MultiArray if self.many else Float64,
                                                 names.VOLTAGE, qos)
        self.pub_state = node.create_publisher(JointState, names.private(names.STATE),
                                               observe_qos(OBSERVE_DEPTH))
        self.pub_samples = None
        if values["record_samples"]:
            self.pub_samples = node.create_publisher(Float64MultiArray, names.private(names.SAMPLES),
                                                     observe_qos(OBSERVE_DEPTH))
        if self.driver_node is not None and hasattr(factory, "ground_truth_sample"):
            self.pub_gt = self.driver_node.create_publisher(
                JointState, names.private(names.GROUND_TRUTH), observe_qos(OBSERVE_DEPTH))
        self._pmsg = JointState(name=list(self.joints))
        if self.many:
            self._vmsg = Float64MultiArray()
            self._vmsg.layout.dim = [MultiArrayDimension(label=",".join(self.joints),
                                                         size=len(self.joints), stride=1)]
        else:
            self._vmsg = Float64()
        state_names = list(node.state_names())
        self._smsg = JointState(name=[f"{j}.{n}" for j in self.joints for n in state_names]
                                if self.many else state_names)
        self._gmsg = JointState(name=list(getattr(factory, "GROUND_TRUTH_NAMES", ())))
        self._samples_msg = Float64MultiArray()
        self._timer = node.create_timer(1.0 / values["loop_publish_rate"],
                                        guarded(node, self.publish))
        sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_S))
        try:
            self.loop.start()
        except drivers.DriverError as exc:
            for n in self.companions:
                n.destroy_node()
            raise StartupError(str(exc)) from None

    # -- the ROS side's timer -------------------------------------------------------------------
    def publish(self) -> None:
        """Take what the loop made since the last call and publish it; write its log lines."""
        self._write_logs()
        while len(self.loop.refused):
            self.node.bad_setpoint(*self.loop.refused.take())
        rows, self.ring_read, lost = self.loop.ring.read(self.ring_read)
        self.lost += lost
        state = self.loop.state.get()
        if state is not None and state is not self._last_state:
            self._last_state = state
            self._publish_state(state)
        self._judge_timing(rows)
        if not len(rows):
            return
        col = self.col
        for late, work in zip(rows[:, col["late_us"]].tolist(),
                              rows[:, col["work_us"]].tolist()):
            self.lateness.add(int(late * 1e3))
            self.work.add(int(work * 1e3))
        newest = rows[-1]
        stamp = self._stamp(newest)
        p = self._pmsg
        p.header.stamp = stamp
        p.position = [float(newest[i]) for i in self._x_cols]
        self.pub_position.publish(p)
        if self.many:
            self._vmsg.data = [float(newest[i]) for i in self._v_cols]
        else:
            self._vmsg.data = float(newest[self._v_cols[0]])
        self.pub_voltage.publish(self._vmsg)
        if self.pub_samples is not None:
            m = self._samples_msg
            n = len(rows)
            w = len(self.fields)
            m.layout.dim = [MultiArrayDimension(label="samples", size=n, stride=n * w),
                            MultiArrayDimension(label=",".join(self.fields), size=w, stride=w)]
            data = array("d")
            data.frombytes(np.ascontiguousarray(rows).tobytes())
            m.data = data
            self.pub_samples.publish(m)
        if self.pub_gt is not None:
            value = self.loop.ground_truth_sample()
            if value is not None and value is not self._last_gt:
                self._last_gt = value
                t_ns, values = value
                g = self._gmsg
                g.header.stamp = self._stamp_ns(t_ns + self.loop.epoch_ns)
                g.position = values
                self.pub_gt.publish(g)

    def _judge_timing(self, rows) -> None:
        """The loop's counters into the timing health; its log lines written."""
        c = getattr(self.loop, "counters", None) or vars(self.loop)   # process: one status
        worst = int(rows[:, self.col["late_us"]].max() * 1e3) if len(rows) else 0
        log = self.node.get_logger()
        for level, text in self.health.update(c["ticks"], c["late_ticks"], c["skipped"],
                                              c["stalls"], worst):
            log_at(log, level, text)

    def _publish_state(self, state) -> None:
        vals = array("d")
        for one in (state if self.many else (state,)):      # a joint's, each in turn
            stamp_ns, values = state_values(one)
            vals.extend(values)
        s = self._smsg
        s.header.stamp = self._stamp_ns(stamp_ns)
        s.position = vals
        self.pub_state.publish(s)

    def _write_logs(self) -> None:
        log = self.node.get_logger()
        while len(self.loop.logs):
            log_at(log, *self.loop.logs.take())

    @staticmethod
    def _stamp(row):
        return Time(sec=int(row[0]), nanosec=int(row[1]))       # sample_fields: sec, nanosec

    @staticmethod
    def _stamp_ns(t_ns: int):
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        return Time(sec=sec, nanosec=nsec)

    # -- figures and the end ------------------------------------------------------------------
    def report_values(self) -> list:
        loop = self.loop
        return [
            ("stage_driver", self.node.params["stage_driver"]), ("loop_running", loop.running),
            ("ticks", loop.ticks), ("late_ticks", loop.late_ticks),
            ("skipped_deadlines", loop.skipped),
            ("tick_lateness_p99_us", self.lateness.percentile_us(99)),
            ("tick_lateness_max_us", loop.max_late_ns / 1000.0),
            ("loop_work_p50_us", self.work.percentile_us(50)),
            ("loop_cpu_per_tick_us", loop.cpu_per_tick_us),
            ("driver_errors", loop.driver_errors), ("driver_error", loop.error or ""),
            ("samples_lost_to_ros_side", self.lost),
        ] + self.health.values()

    def close(self) -> None:
        """Stop the loop (it ramps to the safe voltage and writes it), then its last logs."""
        ok = self.loop.stop(timeout=2.0)
        self._write_logs()
        if not ok:
            self.node.get_logger().error("the real-time loop did not stop within 2 s")
        self.node.get_logger().info(
            f"real-time loop stopped: {self.loop.ticks} ticks, {self.loop.late_ticks} late by "
            f"more than a period, {self.loop.stalls} stalls, {self.loop.skipped} deadlines "
            f"skipped, {self.loop.cpu_per_tick_us:.1f} us of CPU per tick; "
            f"stage left at {self._left()}")

    def _left(self) -> str:
        vs = getattr(self.loop, "vs", None) or [self.loop.v]
        if not self.many:
            return f"{vs[0]:g} V"
        return ", ".join(f"{j} {v:g} V" for j, v in zip(self.joints, vs))


__all__ = ["DriverNode", "RealtimeShell", "open_driver_parameters"]

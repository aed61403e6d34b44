"""The controller node's setpoint input: ``setpoint`` messages decoded for the node's joint
and applied to its :class:`~piezo_control.core.joint_trajectory.Reference` (joint_trajectory_
controller's rules), and the reference each position sample is computed with. In lockstep a
sample waits until its reference can no longer change (no trajectory yet, or a per-sample
stream whose next point has not come), so the arrival order of the two topics never changes
the result. In real time a second, transient-local reader also takes a latched trajectory
sent before the controller's readers matched; a message that comes on both is taken once. A
mixin of :class:`piezo_control.nodes.controller.ControllerNode`, which holds the state it uses.
"""

from __future__ import annotations

from collections import deque

from rclpy.event_handler import SubscriptionEventCallbacks
from trajectory_msgs.msg import JointTrajectory

from piezo_control.core.joint_trajectory import AT_GOAL, MOVING, NONE, Refused
from piezo_control.core.timebase import stamp_ns
from piezo_control.core.schemas import TRAJECTORY
from piezo_control.interfaces.messages import parse_trajectory
from piezo_control.ros.diagnostics import guarded
from piezo_control.ros.qos import latched_qos

# room for two of the largest bursts of a publisher that sends each point of its window
# (lead_samples + 1, and the same again on a repeated tick) as a message of its own
SETPOINT_READER_DEPTH = 2 * (int(TRAJECTORY.by_name["lead_samples"].high) + 1)
SAME_MESSAGE_NS = 1_000_000_000   # real time: one message on both setpoint readers, at most


class BothReaders:
    """Which messages of two readers of one topic are the second copy of one message: a
    message that came on reader ``r`` is one the other reader already had, with the same
    stamp, joints and last point, within ``SAME_MESSAGE_NS``. Only the other reader's copy
    counts, and once: a writer that sends the same message twice (a teleop node repeating a
    "start now" goal) means it twice."""

    def __init__(self, size: int = 8):
        self._seen = deque(maxlen=size)        # (key, reader, receive time ns)

    @staticmethod
    def _key(msg) -> tuple:
        pts = msg.points
        last = pts[-1] if pts else None
        return (stamp_ns(msg.header.stamp), len(pts), tuple(msg.joint_names),
                None if last is None else (stamp_ns(last.time_from_start), tuple(last.positions),
                                           tuple(last.velocities), tuple(last.accelerations)))

    def second(self, msg, reader: int, now_ns: int) -> bool:
        key = self._key(msg)
        for entry in self._seen:
            k, r, t = entry
            if k == key and r != reader and now_ns - t < SAME_MESSAGE_NS:
                self._seen.remove(entry)
                return True
        self._seen.append((key, reader, now_ns))
        return False


class SetpointInput:
    """Setpoint handling of the controller node (see the module docstring)."""

    _both = None        # real time: BothReaders of the two setpoint readers

    def _refuse_position(self, reason: str, detail: str) -> None:
        self._period_bad += 1
        self._period_reason = reason
        self.bad_position(reason, detail)

    def _must_wait(self, t_ns: int) -> bool:
        """Sync mode: the sample's reference may still come (see the module docstring)."""
        ref = self.ref
        if ref.empty:
            return True
        return self._stream and ref.last_point_ns is not None and t_ns > ref.last_point_ns

    def _now_ns(self) -> int:
        """"Now" for a trajectory: the last sample's stamp, in the time base the reference is
        evaluated in (simulated time in lockstep, the stage's clock in real time)."""
        return 0 if self._last_t_ns is None else self._last_t_ns

    def _listen_latched_setpoints(self) -> None:
        """Real time: a second, transient-local reader of ``setpoint``. A trajectory is sent
        once and latched; the volatile reader (which any writer matches) gets nothing that was
        published before it matched, and on a loaded machine discovery can finish after the
        trajectory went out: the controller then published the safe voltage for the whole
        run. This reader matches only latched writers and gets their last messages; a message
        that comes on both readers is taken once (:class:`BothReaders`). Its incompatible-QoS
        events (volatile writers) are not logged: the other reader serves those."""
        self._both = BothReaders()
        self.create_subscription(
            JointTrajectory, "setpoint", guarded(self, self._on_latched_setpoint),
            latched_qos(SETPOINT_READER_DEPTH),
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=lambda _e: None))

    def _on_latched_setpoint(self, msg) -> None:
        if not self._both.second(msg, 1, self.get_clock().now().nanoseconds):
            self._take_setpoint(msg)

    def _on_setpoint(self, msg) -> None:
        if self._both is None or not self._both.second(msg, 0,
                                                       self.get_clock().now().nanoseconds):
            self._take_setpoint(msg)

    def _take_setpoint(self, msg) -> None:
        try:
            traj = parse_trajectory(msg, self.joint)
            current = None if self._last_x is None else (self._last_x, 0.0, 0.0)
            self.ref.accept(traj, self._now_ns(), current)
        except Refused as exc:           # BadInput too: refused whole, the reference stays
            self.bad_setpoint(exc.reason, exc.detail)
            return
        pts = traj.points
        gap = self.ref.last_gap_ns
        # a stream of per-sample points: its last two points one sample apart (in one message
        # or across), or a first single point at stamp 0 (a lockstep stream's first tick)
        self._stream = (gap == self.period_ns) if gap is not None else (
            len(pts) == 1 and pts[0].t_ns == 0 and traj.start_ns == 0)
        pend = self._pending
        if self.sync and pend is not None and not self._must_wait(pend[0]):
            self._pending = None
            self._compute_at(pend[0], pend[1], pend[2])

    def _compute_at(self, t_ns: int, x: float, stamp) -> None:
        """The law at ``t_ns`` with the reference in force then (safe voltage before any)."""
        x_d, x_d_dot, x_d_ddot, status = self.ref.sample(t_ns)
        if status is AT_GOAL and t_ns == self.ref.last_point_ns:
            status = MOVING            # on its last point (a stream of points): following it
        self._status = status
        if status is NONE:
            self.no_setpoint += 1
            self._publish_safe()
            self._last_t_ns = t_ns
            return
        if status is AT_GOAL and not self.sync:
            stale = ((x_d_dot != 0.0 or x_d_ddot != 0.0)
                     and t_ns - self.ref.last_point_ns > self._setpoint_timeout_ns)
            if stale:
                self.stale_samples += 1
                if not self._setpoint_stale:
                    self.get_logger().warning(
                        f"no setpoint for more than {self.params['setpoint_timeout']:g} s in the "
                        f"middle of a motion: holding x_d = {x_d:.6g} m with zero velocity and "
                        "acceleration")
                x_d_dot = x_d_ddot = 0.0
            self._setpoint_stale = stale
        else:
            self._setpoint_stale = False
        self._compute(t_ns, x, stamp, (x_d, x_d_dot, x_d_ddot))

    def _compute_pending_fallback(self) -> None:
        """Sync mode: the pending sample's own setpoint did not come; use the reference in
        force."""
        pend, self._pending = self._pending, None
        self.unmatched += 1
        self._compute_at(pend[0], pend[1], pend[2])

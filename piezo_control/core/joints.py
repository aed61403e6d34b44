"""Several joints in one controller: one :class:`~piezo_control.core.cycle.ControlCycle` each,
and what concerns them together. No ROS, no clock of its own.

:class:`JointCycles` holds the cycles of a controller's ``joints`` (each built from its own
values: the flat parameters with that joint's ``gains.<joint>.*`` and ``limits.<joint>.*``
entries in place, ``schemas.CONTROLLER.values_for``), in the order of ``joints``, and answers
what the ROS side asks of the controller as a whole, as joint_trajectory_controller does for
its joints:

* :meth:`JointCycles.accept` -- a goal, ``{joint: JointTrajectory}`` (``interfaces.messages.
  parse_goal`` has applied the message rules: no joint it does not own, all of them unless
  ``allow_partial_joints_goal``), is taken whole or refused whole: every joint's travel limits
  and reference are tried before any reference changes;
* gains, enable, reset and parameter changes reach every joint (each with its own values);
  ``snapshot`` is every joint's.

The real-time loop (:mod:`piezo_control.realtime.loop`) runs ``cycles`` in one tick and puts
every joint in the safe state when one of them is. One joint is the one-joint controller's
cycle exactly.
"""

from __future__ import annotations

import copy

from piezo_control.core.cycle import ControlCycle, check_gains_transfer
from piezo_control.core.joint_trajectory import Refused
from piezo_control.core.schemas import CONTROLLER


def _no_log(level: str, text: str) -> None:
    return None


class JointCycles:
    """The cycles of a controller's joints (see the module docstring). ``values``: a validated
    set of the controller's parameters (``schemas.CONTROLLER``)."""

    def __init__(self, values: dict, origin_ns: int | None = None, log=_no_log):
        self.joints = CONTROLLER.joints(values)
        self.cycles = [ControlCycle(CONTROLLER.values_for(values, j), origin_ns, log, joint=j)
                       for j in self.joints]
        self.index = {j: i for i, j in enumerate(self.joints)}

    def __len__(self) -> int:
        return len(self.cycles)

    @property
    def ctrl(self):
        """The first joint's controller (every joint runs the same kind: law or PID)."""
        return self.cycles[0].ctrl

    @property
    def safe_voltage(self) -> float:
        return self.cycles[0].safe_voltage

    @property
    def log(self):
        return self.cycles[0].log

    @log.setter
    def log(self, fn) -> None:
        for c in self.cycles:
            c.log = fn

    # -- setpoints ------------------------------------------------------------------------------
    def accept(self, goal: dict) -> None:
        """``{joint: JointTrajectory}``, every joint's reference spliced in, or ``Refused`` (the
        references stay): the limits of each, then each reference tried on a copy."""
        tried = {}
        for j, traj in goal.items():
            cycle = self.cycles[self.index[j]]
            cycle.check_limits(traj)
            ref = copy.deepcopy(cycle.ref)
            now = 0 if cycle.last_t_ns is None else cycle.last_t_ns
            current = None if cycle.last_x is None else (cycle.last_x, 0.0, 0.0)
            try:
                ref.accept(traj, now, current)
            except Refused as exc:
                raise Refused(exc.reason, f"joint {j!r}: {exc.detail}") from None
            tried[j] = ref
        for j, ref in tried.items():
            self.cycles[self.index[j]].ref = ref

    # -- what the ROS side asks of every joint ----------------------------------------------
    def set_enabled(self, enabled: bool) -> str:
        return "; ".join(f"{j}: {c.set_enabled(enabled)}" for j, c in zip(self.joints,
                                                                          self.cycles))

    def reset(self) -> str:
        texts = {c.reset() for c in self.cycles}
        return "every joint: " + "; ".join(sorted(texts))

    def start_from_safe_voltage(self) -> None:
        for c in self.cycles:
            c.start_from_safe_voltage()

    def set_gains(self, values: dict) -> None:
        for j, c in zip(self.joints, self.cycles):
            c.set_gains(CONTROLLER.values_for(values, j))

    def check_gains(self, old: dict, values: dict) -> None:
        for j, c in zip(self.joints, self.cycles):
            check_gains_transfer(c.ctrl, CONTROLLER.values_for(old, j),
                                 CONTROLLER.values_for(values, j))

    def apply(self, values: dict, changed: dict, gains_changed: bool, start_pending: bool) -> None:
        for j, c in zip(self.joints, self.cycles):
            vj = CONTROLLER.values_for(values, j)
            mine = {k: v for k, v in changed.items() if "." not in k or f".{j}." in k}
            c.apply(vj, mine, gains_changed and bool(mine), start_pending)

    def begin_stop(self, now_ns: int) -> None:
        for c in self.cycles:
            c.begin_stop(now_ns)

    def snapshot(self) -> tuple:
        """Every joint's :class:`~piezo_control.core.cycle.CycleStatus`, in ``joints`` order."""
        return tuple(c.snapshot() for c in self.cycles)




def cycle_for(values: dict, origin_ns: int | None = None, log=_no_log):
    """The controller's computation for ``values``: a :class:`~piezo_control.core.cycle.
    ControlCycle` for one joint (the one-joint controller exactly), :class:`JointCycles` for
    several."""
    if len(CONTROLLER.joints(values)) == 1:
        return ControlCycle(values, origin_ns, log)
    return JointCycles(values, origin_ns, log)


__all__ = ["JointCycles", "cycle_for"]

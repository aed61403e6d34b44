"""The XYZ example's path and its planner's parameters, without ROS: the schema of
``xyz_planner`` (:data:`PLANNER`, ``doc/parameters.md``) and the path it sends (:func:`square_path`)."""

from __future__ import annotations

from piezo_control.core.params import Param, Schema

NODE_NAME = "xyz_planner"
PLANNER = Schema(NODE_NAME, [
    Param("topics", ("/x/setpoint", "/y/setpoint", "/z/setpoint"),
          "the setpoint topics the path is sent on: one per controller (each takes its joint), "
          "or the one topic of a controller of the three joints",
          min_length=1, read_only=True),
    Param("start_delay", 0.0, "the path is stamped now + this; 0: stamp 0, start now",
          unit="s", low=0.0, high=3600.0, read_only=True),
    Param("min_subscribers", 1, "send when every topic has this many subscribers",
          low=1, high=1000, read_only=True),
    Param("cycles", 1, "times the approach, square and retract are run after the first dwell "
          "(each cycle 6 legs; the path ends where it started, so the next one follows on): "
          "a benchmark's minute of the stage in one message",
          low=1, high=2000, read_only=True),
], build=dict, description="A planner stand-in: one three-joint JointTrajectory, as MoveIt "
   "would send it.")
JOINTS = ("x", "y", "z")
LEG_S = 0.05                 # each leg (s)
SETTLE_S = 0.1               # the dwell at the first point (s)
LOW, HIGH = 5e-6, 25e-6      # square corners in XY (m)
Z_UP, Z_DOWN = 5e-6, 15e-6   # Z retracted / approached (m)


def square_path(cycles: int = 1) -> list:
    """``[(time_from_start s, (x, y, z))]``: the dwell, then ``cycles`` times the approach,
    the square and the retract, all legs of LEG_S."""
    corners = [(LOW, LOW, Z_UP), (LOW, LOW, Z_DOWN), (HIGH, LOW, Z_DOWN), (HIGH, HIGH, Z_DOWN),
               (LOW, HIGH, Z_DOWN), (LOW, LOW, Z_DOWN), (LOW, LOW, Z_UP)]
    legs = corners[:1] + corners[1:] * int(cycles)     # each cycle ends at the first corner
    return [(0.0, corners[0])] + [(SETTLE_S + i * LEG_S, c) for i, c in enumerate(legs)]


def cycle_s() -> float:
    """The duration of one cycle of :func:`square_path` after the dwell (s)."""
    return (len(square_path(1)) - 2) * LEG_S

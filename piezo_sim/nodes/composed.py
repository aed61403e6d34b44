"""One axis's loop -- controller, trajectory publisher, plant -- as three nodes in one process
(``piezo_loop``), on one executor: the rclpy counterpart of a component container.

    piezo_loop --ros-args --params-file config/paper.yaml                       # real time
    piezo_loop --ros-args --params-file config/paper.yaml --params-file lockstep.yaml \\
        -r __ns:=/x -r /clock:=/x/clock -p use_sim_time:=true                   # lockstep

with ``lockstep.yaml`` holding each node's lockstep parameters (``piezo_sim.graph.commands``'s
``lockstep_params``; ``python -m piezo_sim.graph --composed`` writes and uses one)::

    /**/piezo_plant: {ros__parameters: {lockstep: true, steps: 1506}}
    /**/trajectory_publisher: {ros__parameters: {lead_samples: 16, points_per_message: 8}}
    /**/robust_adaptive_controller: {ros__parameters: {clock_from_position: true}}

The nodes are the same classes, with the same names, topics, parameters and behaviour as when
each runs in a process of its own (``piezo_plant``, ``trajectory_publisher``,
``robust_adaptive_controller``); ``python -m piezo_sim.graph --composed`` runs each axis this
way. The arguments are shared, as for any ROS process holding several nodes:

* a params file gives each node its own section (``/**/piezo_plant: ros__parameters: ...``);
* ``-p name:=value`` is for *every* node, so a name one of them does not have is refused at
  start ("unknown parameter of this node", exit 2); ``-p node_name:name:=value`` is for one,
  but rcl matches it only in the root namespace (with ``__ns:=/x`` it reaches no node: checked
  here), so per-node values belong in a params file;
* remappings and ``__ns`` apply to all three (``-r /clock:=/x/clock`` moves the axis's clock).

Why: on this machine a lockstep step across three processes costs two inter-process hops and
the wake-ups of three processes' middleware threads on two cores; in one process the same
messages are delivered between endpoints of one DDS participant, and the step is one executor
thread's work. Measured in ``python -m bench`` (BENCHMARKS.md, "Lockstep throughput").

A node that cannot start (a bad parameter) ends the process with one line naming it, exit 2.
SIGINT/SIGTERM end it with code 0 and each node's exit report (``ros_support.main``).
"""

from __future__ import annotations

import sys

from piezo_control.nodes.controller import NODE_NAME as CONTROLLER_NAME, ControllerNode
from piezo_control.ros.support import StartupError, main as run_main
from piezo_control.nodes.trajectory import NODE_NAME as TRAJECTORY_NAME, TrajectoryNode
from piezo_control.interfaces.names import COMPOSED as PROCESS_NAME
from piezo_sim.nodes.plant import NODE_NAME as PLANT_NAME, PlantNode

# Built in this order: the plant last, as the graph starts it last (it samples at once;
# controller and trajectory must be there to listen).
LOOP_NODES = ((CONTROLLER_NAME, ControllerNode), (TRAJECTORY_NAME, TrajectoryNode),
              (PLANT_NAME, PlantNode))


def build_nodes() -> list:
    """The loop's nodes; a :class:`StartupError` of one names it, the others are destroyed."""
    nodes = []
    for name, cls in LOOP_NODES:
        try:
            nodes.append(cls())
        except StartupError as exc:
            for n in nodes:
                n.destroy_node()
            raise StartupError(f"{name}: {exc}") from None
    return nodes


def main(args=None) -> int:
    """Entry point of ``piezo_loop``."""
    return run_main(build_nodes, PROCESS_NAME, args)


if __name__ == "__main__":
    sys.exit(main())

"""The names of the package's ROS graph: nodes, topics and services, built in one place.

Every node, the graph runner, the recorder's defaults, the analysis, the bench and the tests
take their names from here. Relative names (``position``) resolve in the node's namespace, so
remapping (``-r position:=/stage/x/position``) and namespaces (``--ros-args -r __ns:=/x``) work
as ROS users expect; private names (``~/state``) belong to their node. :func:`topic` and
:func:`node_topic` give the fully qualified name an outside observer subscribes to.
"""

from __future__ import annotations

# nodes (their default names; a launch file or ``-r __node:=...`` may rename them)
PLANT = "piezo_plant"
CONTROLLER = "robust_adaptive_controller"
TRAJECTORY = "trajectory_publisher"
RECORDER = "recorder"
COMPOSED = "piezo_loop"          # the process that holds plant, controller and trajectory

# the loop's topics, relative to the node's namespace
POSITION = "position"            # sensor_msgs/JointState, plant -> controller
VOLTAGE = "voltage"              # std_msgs/Float64, controller -> plant
SETPOINT = "setpoint"            # trajectory_msgs/JointTrajectory, planner -> controller
CLOCK = "/clock"                 # rosgraph_msgs/Clock, the plant's sample clock in lockstep
DIAGNOSTICS = "/diagnostics"     # diagnostic_msgs/DiagnosticArray, every node

# private topics and services (``~/name``: under the node's own name)
STATE = "state"                  # the controller's per-sample terms, sensor_msgs/JointState
GROUND_TRUTH = "ground_truth"    # the simulated stage's true state, sensor_msgs/JointState
DONE = "done"                    # the plant's finite run is over, std_msgs/Bool, latched
READY = "ready"                  # the recorder's subscriptions exist, std_msgs/Bool, latched
RECORDED_COUNTS = "recorded"     # the recorder's messages written per topic, UInt64MultiArray
SAMPLES = "samples"              # the real-time loop's every sample, std_msgs/Float64MultiArray
RESET = "reset"                  # std_srvs/Trigger (controller, plant)
ENABLE = "enable"                # std_srvs/SetBool (controller)
RESTART = "restart"              # std_srvs/Trigger (trajectory)
ORIGIN = "origin"                # the trajectory's time origin, builtin_interfaces/Time, latched


# The SROS2 enclave (the identity DDS Security checks) each executable runs in, by executable
# name: one per process, as every node of a process shares it. config/sros2/policy.xml grants
# each one its privileges; doc/security.md says how to start a process in it (--enclave).
ENCLAVES = {
    CONTROLLER: "/piezo_control/controller",
    PLANT: "/piezo_control/plant",
    TRAJECTORY: "/piezo_control/trajectory",
    COMPOSED: "/piezo_control/loop",
    RECORDER: "/piezo_control/recorder",
    "identify": "/piezo_control/identify",
    "xyz_planner": "/piezo_control/planner",
}
OPERATOR_ENCLAVE = "/piezo_control/operator"  # ros2 param set / service call: acts on the loop
MONITOR_ENCLAVE = "/piezo_control/monitor"    # a viewer: reads topics and parameters only


def private(name: str) -> str:
    """``~/name``: a topic or service of the node itself."""
    return "~/" + name


def topic(namespace: str, name: str) -> str:
    """The fully qualified name of a loop topic in ``namespace`` ('' or '/x')."""
    if name.startswith("/"):
        return name
    ns = namespace.rstrip("/")
    return f"{ns}/{name}" if ns else f"/{name}"


def node_topic(namespace: str, node: str, name: str) -> str:
    """The fully qualified name of ``node``'s private topic or service ``name``."""
    return topic(namespace, f"{node}/{name}")


# every topic a recorder of one axis takes by default: (name relative to the namespace, type)
RECORDED = (
    (POSITION, "sensor_msgs/msg/JointState"),
    (VOLTAGE, "std_msgs/msg/Float64"),
    (SETPOINT, "trajectory_msgs/msg/JointTrajectory"),
    (f"{CONTROLLER}/{STATE}", "sensor_msgs/msg/JointState"),
    (f"{PLANT}/{GROUND_TRUTH}", "sensor_msgs/msg/JointState"),
)

"""The closed loop: simulated stage, trajectory publisher and robust adaptive controller.

    ros2 launch piezo_control closed_loop.launch.py                       # real time
    ros2 launch piezo_control closed_loop.launch.py lockstep:=true        # deterministic
    ros2 launch piezo_control closed_loop.launch.py namespace:=x lockstep:=true steps:=1506
    ros2 launch piezo_control closed_loop.launch.py params_file:=/path/to/my.yaml
    ros2 launch piezo_control closed_loop.launch.py lockstep:=true composed:=true  # 1 process

Arguments: ``namespace`` (default: none), ``use_sim_time`` (default: follows ``lockstep``),
``lockstep`` (default false), ``steps`` (lockstep: stop after that many samples, 0 = forever),
``params_file`` (default: the installed ``config/paper.yaml``). Lockstep sets the parameters of
``piezo_sim.graph.runner.lockstep_params`` (the trajectory's ``lead_samples`` and
``points_per_message``, the controller's ``clock_from_position``, the plant's ``lockstep`` and
``steps``). In lockstep a namespaced axis gets its own clock (``/clock`` remapped to
``<namespace>/clock``), as ``python -m piezo_sim.graph`` does, so several axes can run side by
side in one domain. ``composed`` (default false) runs the three nodes in one process
(``piezo_loop``, ``piezo_sim.nodes.composed``), each node's own parameters in a section of a
generated params file, as ``python -m piezo_sim.graph --composed`` does.
"""

import os
import tempfile

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "piezo_control"


def _truthy(text: str) -> bool:
    return text.strip().lower() in ("true", "1", "yes", "on")


def _nodes(context, *args, **kwargs):
    namespace = LaunchConfiguration("namespace").perform(context).strip("/")
    lockstep = _truthy(LaunchConfiguration("lockstep").perform(context))
    sim_text = LaunchConfiguration("use_sim_time").perform(context).strip()
    use_sim_time = lockstep if sim_text == "" else _truthy(sim_text)
    steps = int(LaunchConfiguration("steps").perform(context) or 0)
    params_file = LaunchConfiguration("params_file").perform(context)
    remappings = [("/clock", f"/{namespace}/clock")] if (lockstep and namespace) else []
    common = {"use_sim_time": use_sim_time}

    def node(executable, extra=None):
        return Node(package=PACKAGE, executable=executable, namespace=namespace or None,
                    parameters=[params_file, dict(common, **(extra or {}))],
                    remappings=remappings, output="screen", emulate_tty=True)

    if lockstep:   # the parameters python -m piezo_sim.graph starts a lockstep loop with
        from piezo_sim.graph.runner import lockstep_params
        extra = lockstep_params(steps)
    else:
        extra = {"piezo_plant": {"lockstep": False, "steps": steps}}
    if _truthy(LaunchConfiguration("composed").perform(context)):
        # one process: a dict would reach all three nodes, so each gets a section of a file
        from piezo_sim.graph.runner import params_file as write_params_file
        fd, own = tempfile.mkstemp(prefix="piezo_loop_", suffix=".yaml")
        os.close(fd)
        write_params_file(extra, own)
        return [Node(package=PACKAGE, executable="piezo_loop", namespace=namespace or None,
                     parameters=[params_file, own, common], remappings=remappings,
                     output="screen", emulate_tty=True)]
    return [node(executable, extra.get(executable))
            for executable in ("piezo_plant", "trajectory_publisher",
                               "robust_adaptive_controller")]


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory(PACKAGE), "config", "paper.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value="",
                              description="namespace of this axis (e.g. x)"),
        DeclareLaunchArgument("lockstep", default_value="false",
                              description="plant advances only when the command answering the "
                                          "previous sample arrived; publishes /clock"),
        DeclareLaunchArgument("use_sim_time", default_value="",
                              description="use /clock (default: same as lockstep)"),
        DeclareLaunchArgument("steps", default_value="0",
                              description="lockstep: stop after this many samples (0 = forever)"),
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="ROS parameter file of the three nodes"),
        DeclareLaunchArgument("composed", default_value="false",
                              description="the three nodes in one process (piezo_loop)"),
        OpaqueFunction(function=_nodes),
    ])

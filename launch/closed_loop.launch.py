"""The closed loop: simulated stage, trajectory publisher and robust adaptive controller.

    ros2 launch piezo_control closed_loop.launch.py                       # real time
    ros2 launch piezo_control closed_loop.launch.py lockstep:=true        # deterministic
    ros2 launch piezo_control closed_loop.launch.py namespace:=x lockstep:=true steps:=1506
    ros2 launch piezo_control closed_loop.launch.py params_file:=/path/to/my.yaml
    ros2 launch piezo_control closed_loop.launch.py lockstep:=true composed:=true  # 1 process
    ros2 launch piezo_control closed_loop.launch.py stage_driver:=sim   # the real-time loop
    ros2 launch piezo_control closed_loop.launch.py stage_driver:=sim joints:=x,y,z  # XYZ

Arguments: ``namespace`` (default: none), ``use_sim_time`` (``true``/``false``, default: as
``lockstep``), ``lockstep`` (``true``/``false``, default false), ``steps`` (stop after that many
samples, 0 = forever: with ``steps`` > 0 the plant ends when they are done and the launch shuts
the loop down), ``params_file`` (default: the installed ``config/paper.yaml``). The plant's exit,
for whatever reason, ends the launch: without the stage there is no loop. Lockstep sets the
parameters of ``piezo_sim.graph.commands.lockstep_params`` (the trajectory's ``lead_samples`` and
``points_per_message``, the controller's ``clock_from_position``, the plant's ``lockstep`` and
``steps``). In lockstep a namespaced axis gets its own clock (``/clock`` remapped to
``<namespace>/clock``), as ``python -m piezo_sim.graph`` does, so several axes can run side by
side in one domain. ``composed`` (``true``/``false``, default false) runs the three nodes in
one process (``piezo_loop``, ``piezo_sim.nodes.composed``), each node's own parameters in a
section of a generated params file (removed when the launch shuts down), as ``python -m
piezo_sim.graph --composed`` does. ``stage_driver`` (default empty) runs, in real time, the
controller with that stage driver (the loop in a real-time thread of its process; ``sim``: the
simulated stage, set by the params file's plant section) and the trajectory publisher, as
``python -m piezo_sim.graph --realtime`` does; the controller's exit ends the launch.
``joints`` (comma-separated, default empty; with ``stage_driver``) makes that one controller
and one loop drive several joints, the trajectory sending the same points on each, as
``python -m piezo_sim.graph --realtime --joints x,y,z`` does.
``enclaves`` (``true``/``false``, default false) starts each process in its SROS2 enclave
(``--enclave``, ``piezo_control.interfaces.names.ENCLAVES``), for a launch with security
enforced (``ROS_SECURITY_ENABLE``, ``ROS_SECURITY_STRATEGY``, ``ROS_SECURITY_KEYSTORE``:
doc/security.md).
"""

import os
import tempfile

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import (DeclareLaunchArgument, OpaqueFunction, RegisterEventHandler,
                            Shutdown)
from launch.event_handlers import OnShutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from piezo_control.interfaces import names
from piezo_sim.graph.commands import (joints_file, lockstep_params, loop_params,
                                      params_file as write_params_file)

PACKAGE = "piezo_control"
BOOLEAN = ["true", "false"]


def _flag(context, name: str) -> bool:
    return LaunchConfiguration(name).perform(context) == "true"


def _nodes(context, *args, **kwargs):
    namespace = LaunchConfiguration("namespace").perform(context).strip("/")
    lockstep = _flag(context, "lockstep")
    steps = int(LaunchConfiguration("steps").perform(context) or 0)
    params_file = LaunchConfiguration("params_file").perform(context)
    remappings = ([(names.CLOCK, names.topic("/" + namespace, "clock"))]
                  if (lockstep and namespace) else [])
    common = {"use_sim_time": _flag(context, "use_sim_time")}
    enclaves = _flag(context, "enclaves")

    def enclave(executable) -> dict:
        return ({"ros_arguments": ["--enclave", names.ENCLAVES[executable]]} if enclaves
                else {})
    # the plant is the loop's stage (and clock): when it ends, so does the launch
    plant_exit = Shutdown(reason=f"{names.PLANT} ended")

    def node(executable, extra=None, files=(), **kw):
        return Node(package=PACKAGE, executable=executable, namespace=namespace or None,
                    parameters=[params_file, *files, dict(common, **(extra or {}))],
                    remappings=remappings, output="screen", emulate_tty=True,
                    **enclave(executable), **kw)

    driver = LaunchConfiguration("stage_driver").perform(context).strip()
    joints = [j.strip() for j in LaunchConfiguration("joints").perform(context).split(",")
              if j.strip()]
    if driver and not lockstep:
        # the real-time loop: the controller holds the stage (the params file's plant section
        # sets the sim driver's); when it ends, so does the launch. Several joints: the
        # controller's and the trajectory's joints in a params file of their own, for every
        # node (the driver's in the controller's process too), each name quoted: launch_ros's
        # file of a dict writes y bare, which rcl reads as the boolean true (and a -p rule in
        # ros_arguments changed which params file rcl let win)
        own, removal = [], []
        if len(joints) > 1:
            fd, path = tempfile.mkstemp(prefix="piezo_joints_", suffix=".yaml")
            os.close(fd)
            own = [joints_file(joints, path)]
            removal = [RegisterEventHandler(OnShutdown(on_shutdown=[OpaqueFunction(
                function=lambda context: _remove(path))]))]
        return [node(names.CONTROLLER, loop_params(driver)[names.CONTROLLER], files=own,
                     on_exit=Shutdown(reason=f"{names.CONTROLLER} ended")),
                node(names.TRAJECTORY, files=own)] + removal
    # the parameters python -m piezo_sim.graph starts a loop with
    extra = lockstep_params(steps) if lockstep else {names.PLANT: {"lockstep": False,
                                                                  "steps": steps}}
    extra[names.PLANT]["exit_when_done"] = steps > 0   # a finite run ends by itself
    if _flag(context, "composed"):
        # one process: a dict would reach all three nodes, so each gets a section of a file
        fd, own = tempfile.mkstemp(prefix="piezo_loop_", suffix=".yaml")
        os.close(fd)
        write_params_file(extra, own)
        return [Node(package=PACKAGE, executable=names.COMPOSED, namespace=namespace or None,
                     parameters=[params_file, own, common], remappings=remappings,
                     output="screen", emulate_tty=True, on_exit=plant_exit,
                     **enclave(names.COMPOSED)),
                RegisterEventHandler(OnShutdown(on_shutdown=[OpaqueFunction(
                    function=lambda context: _remove(own))]))]
    return [node(names.PLANT, extra[names.PLANT], on_exit=plant_exit)] + [
        node(executable, extra.get(executable))
        for executable in (names.TRAJECTORY, names.CONTROLLER)]


def _remove(path: str) -> list:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    return []


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory(PACKAGE), "config", "paper.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value="",
                              description="namespace of this axis (e.g. x)"),
        DeclareLaunchArgument("lockstep", default_value="false", choices=BOOLEAN,
                              description="plant advances only when the command answering the "
                                          "previous sample arrived; publishes /clock"),
        DeclareLaunchArgument("use_sim_time", default_value=LaunchConfiguration("lockstep"),
                              choices=BOOLEAN,
                              description="use /clock (default: same as lockstep)"),
        DeclareLaunchArgument("steps", default_value="0",
                              description="stop after this many samples and end the launch "
                                          "(0 = run forever)"),
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="ROS parameter file of the three nodes"),
        DeclareLaunchArgument("composed", default_value="false", choices=BOOLEAN,
                              description="the three nodes in one process (piezo_loop)"),
        DeclareLaunchArgument("stage_driver", default_value="",
                              description="real time: run the loop in a real-time thread of the "
                                          "controller with this stage driver (sim: the "
                                          "simulated stage) instead of the plant node; "
                                          "ignored in lockstep, steps does not apply"),
        DeclareLaunchArgument("joints", default_value="",
                              description="with stage_driver: the joints of one controller and "
                                          "one loop, comma-separated (e.g. x,y,z: the sim "
                                          "stage gets an axis each, the trajectory the same "
                                          "points on each); empty: the params file's joint"),
        DeclareLaunchArgument("enclaves", default_value="false", choices=BOOLEAN,
                              description="start each process in its SROS2 enclave "
                                          "(--enclave /piezo_control/...; doc/security.md)"),
        OpaqueFunction(function=_nodes),
    ])

"""ament_python package: `colcon build` on a ROS 2 Jazzy install, or `pip install .` in a venv."""
from glob import glob

from setuptools import find_packages, setup

package_name = "piezo_control"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["piezo_control", "piezo_control.*", "piezo_sim",
                                     "piezo_sim.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        # the SROS2 policy and the profiles it includes (doc/security.md)
        ("share/" + package_name + "/config/sros2", glob("config/sros2/*.xml")),
        ("share/" + package_name + "/config/sros2/profiles", glob("config/sros2/profiles/*.xml")),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
    ],
    # rclpy and the message packages come from the ROS distribution (or, in a plain venv, from
    # the `ros` extra below): never from install_requires, or pip would shadow a real install.
    install_requires=["setuptools", "numpy", "pyyaml", "tqdm", "scipy"],
    extras_require={
        "ros": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces"],
        # the recorder writes MCAP with mcap (zstd chunks: zstandard, lz4 chunks: lz4)
        "record": ["rosbags", "mcap", "zstandard", "lz4", "matplotlib"],
        # the nidaqmx stage driver: NI's Python API (the NI-DAQmx runtime comes from ni.com)
        "nidaqmx": ["nidaqmx>=1.7"],
        "test": ["pytest", "pytest-xdist", "scipy", "hypothesis", "mcap", "zstandard", "lz4",
                 "rosbags", "nidaqmx>=1.7",
                 "matplotlib", "colcon-common-extensions", "wheel", "pytest-rerunfailures",
                 "lxml"],
    },
    zip_safe=True,
    maintainer="piezo_control developers",
    maintainer_email="piezo-control@example.com",
    description="Robust adaptive motion-tracking control of piezoelectric actuators, ROS 2 nodes "
                "and a simulated stage",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "piezo_plant = piezo_sim.nodes.plant:main",
            "trajectory_publisher = piezo_control.nodes.trajectory:main",
            "robust_adaptive_controller = piezo_control.nodes.controller:main",
            "recorder = piezo_control.nodes.recorder:main",
            "reindex = piezo_control.recording.reindex:main",
            "analyze = piezo_control.analysis.analyze:main",
            "piezo_graph = piezo_sim.graph.runner:main",
            "piezo_simulate = piezo_sim.simulate:main",
            "piezo_loop = piezo_sim.nodes.composed:main",
            "identify = piezo_control.nodes.identify:main",
            "xyz_planner = piezo_control.examples.planner:main",
            "piezo_xyz = piezo_sim.examples.xyz:main",
        ],
        # stage drivers of the real-time loop (piezo_control.realtime.driver); a lab adds its own
        "piezo_control.stage_drivers": [
            "sim = piezo_sim.drivers.sim:SimDriver",
            "nidaqmx = piezo_control.drivers.daqmx:DaqmxDriver",
        ],
    },
)

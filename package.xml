<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>piezo_control</name>
  <version>0.1.0</version>
  <description>
    Robust adaptive motion-tracking control of piezoelectric actuators (the paper's eq. 46) as
    ROS 2 nodes, with a simulated piezo stage (eq. 2, Bouc-Wen hysteresis, amplifier, 16-bit
    D/A and A/D, strain-gauge noise), quintic trajectories, lockstep simulation, recording and analysis.
  </description>
  <maintainer email="piezo-control@example.com">piezo_control developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- rosbags and mcap (recorder, analyze, reindex) have no rosdep key: pip install rosbags mcap zstandard lz4 -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <exec_depend>python3-scipy</exec_depend>
  <test_depend>python3-hypothesis</test_depend>
  <!-- the SROS2 policy's check expands its XIncludes as sros2 does (lxml) -->
  <test_depend>python3-lxml</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>

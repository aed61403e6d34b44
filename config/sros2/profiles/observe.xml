<?xml version="1.0" encoding="UTF-8"?>
<!-- Every topic the package's nodes publish, to read: what an operator or a monitor (a viewer,
     ros2 topic echo, rqt) may subscribe to. -->
<profile>
  <topics subscribe="ALLOW">
    <topic>position</topic>
    <topic>voltage</topic>
    <topic>setpoint</topic>
    <topic>/clock</topic>
    <topic>clock</topic>
    <topic>/diagnostics</topic>
    <topic>/rosout</topic>
    <topic>/parameter_events</topic>
    <topic>robust_adaptive_controller/state</topic>
    <topic>robust_adaptive_controller/samples</topic>
    <topic>piezo_plant/ground_truth</topic>
    <topic>piezo_plant/done</topic>
    <topic>trajectory_publisher/origin</topic>
    <topic>recorder/ready</topic>
    <topic>recorder/recorded</topic>
    <topic>xyz_planner/done</topic>
  </topics>
</profile>

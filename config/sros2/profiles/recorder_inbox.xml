<?xml version="1.0" encoding="UTF-8"?>
<!-- recorder_inbox: the recorder's second node, which holds the recorded subscriptions (no
     rosout, no parameter services). It may only subscribe: to the recorder's default topics,
     the real-time loop's ~/samples, the trajectory's ~/origin (where the run a bag of the loop
     is analysed from starts) and the clock it stamps by in sim time. A recorder given
     other topics (its topics parameter) needs them added here. -->
<profile>
  <topics publish="ALLOW">
    <topic>/parameter_events</topic>
  </topics>
  <services reply="ALLOW">
    <service>~/get_type_description</service>
  </services>
  <topics subscribe="ALLOW">
    <topic>position</topic>
    <topic>voltage</topic>
    <topic>setpoint</topic>
    <topic>robust_adaptive_controller/state</topic>
    <topic>robust_adaptive_controller/samples</topic>
    <topic>trajectory_publisher/origin</topic>
    <topic>piezo_plant/ground_truth</topic>
    <topic>/diagnostics</topic>
    <topic>/clock</topic>
    <topic>clock</topic>
  </topics>
</profile>

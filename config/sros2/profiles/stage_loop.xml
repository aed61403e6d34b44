<?xml version="1.0" encoding="UTF-8"?>
<!-- robust_adaptive_controller with stage_driver set: the loop runs in its process, and its
     ROS side publishes the newest sample as position (a live view) and every sample as
     ~/samples. -->
<profile>
  <topics publish="ALLOW">
    <topic>position</topic>
    <topic>~/samples</topic>
  </topics>
</profile>

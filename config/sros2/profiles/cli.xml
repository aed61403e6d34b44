<?xml version="1.0" encoding="UTF-8"?>
<!-- The ros2 command line's own node (_ros2cli_<pid>, _ros2cli_requester_..., the daemon's):
     its log, its parameter events and the type-description service rclpy gives it (it starts
     no parameter services). -->
<profile>
  <topics publish="ALLOW">
    <topic>/rosout</topic>
    <topic>/parameter_events</topic>
  </topics>
  <services reply="ALLOW">
    <service>~/get_type_description</service>
  </services>
</profile>

<?xml version="1.0" encoding="UTF-8"?>
<!-- What every rclpy node of the package has: its log (/rosout), its parameter events and
     the parameter and type-description services it serves (rclpy creates them; replying to
     them lets others read and set this node's parameters, which their own enclaves decide). -->
<profile>
  <topics publish="ALLOW">
    <topic>/rosout</topic>
    <topic>/parameter_events</topic>
  </topics>
  <services reply="ALLOW">
    <service>~/describe_parameters</service>
    <service>~/get_parameter_types</service>
    <service>~/get_parameters</service>
    <service>~/list_parameters</service>
    <service>~/set_parameters</service>
    <service>~/set_parameters_atomically</service>
    <service>~/get_type_description</service>
  </services>
</profile>

<?xml version="1.0" encoding="UTF-8"?>
<!-- The operator (ros2 param set, ros2 service call, a supervisor such as the graph runner):
     the only enclave that may enable, disable and reset the loop, restart the trajectory and
     set parameters (the controller's gains among them) of any node; it reads every topic. It
     sends no setpoints and no voltage. -->
<profile xmlns:xi="http://www.w3.org/2001/XInclude">
  <xi:include href="cli.xml" xpointer="xpointer(/profile/*)"/>
  <xi:include href="observe.xml" xpointer="xpointer(/profile/*)"/>
  <services request="ALLOW">
    <service>robust_adaptive_controller/enable</service>
    <service>robust_adaptive_controller/reset</service>
    <service>piezo_plant/reset</service>
    <service>trajectory_publisher/restart</service>
    <service>*/describe_parameters</service>
    <service>*/get_parameter_types</service>
    <service>*/get_parameters</service>
    <service>*/list_parameters</service>
    <service>*/set_parameters</service>
    <service>*/set_parameters_atomically</service>
    <service>*/get_type_description</service>
  </services>
</profile>

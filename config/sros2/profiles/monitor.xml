<?xml version="1.0" encoding="UTF-8"?>
<!-- A monitor (a viewer, ros2 topic echo, ros2 param get, rqt): reads every topic and every
     node's parameters; it may not set a parameter, call a service that acts, or publish
     anything but its own log. -->
<profile xmlns:xi="http://www.w3.org/2001/XInclude">
  <xi:include href="cli.xml" xpointer="xpointer(/profile/*)"/>
  <xi:include href="observe.xml" xpointer="xpointer(/profile/*)"/>
  <services request="ALLOW">
    <service>*/describe_parameters</service>
    <service>*/get_parameter_types</service>
    <service>*/get_parameters</service>
    <service>*/list_parameters</service>
    <service>*/get_type_description</service>
  </services>
</profile>

<?xml version="1.0" encoding="UTF-8"?>
<!-- xyz_planner: sends setpoints (its topics parameter: setpoint in each axis's namespace)
     and its latched ~/done. -->
<profile xmlns:xi="http://www.w3.org/2001/XInclude">
  <xi:include href="node.xml" xpointer="xpointer(/profile/*)"/>
  <topics publish="ALLOW">
    <topic>setpoint</topic>
    <topic>~/done</topic>
  </topics>
</profile>

<?xml version="1.0" encoding="UTF-8"?>
<!-- trajectory_publisher: sends setpoints (in lockstep, on each clock tick) and serves
     ~/restart. -->
<profile xmlns:xi="http://www.w3.org/2001/XInclude">
  <xi:include href="node.xml" xpointer="xpointer(/profile/*)"/>
  <topics publish="ALLOW">
    <topic>setpoint</topic>
    <topic>~/origin</topic>
    <topic>/diagnostics</topic>
  </topics>
  <topics subscribe="ALLOW">
    <topic>/clock</topic>
    <topic>clock</topic>
  </topics>
  <services reply="ALLOW">
    <service>~/restart</service>
  </services>
</profile>

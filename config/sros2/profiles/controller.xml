<?xml version="1.0" encoding="UTF-8"?>
<!-- robust_adaptive_controller: the node that writes the amplifier's command (voltage) in
     the closed loop. It takes setpoints and positions, serves ~/enable and ~/reset and
     publishes its state (with stage_driver set, also stage_loop.xml). -->
<profile xmlns:xi="http://www.w3.org/2001/XInclude">
  <xi:include href="node.xml" xpointer="xpointer(/profile/*)"/>
  <topics publish="ALLOW">
    <topic>voltage</topic>
    <topic>~/state</topic>
    <topic>/diagnostics</topic>
  </topics>
  <topics subscribe="ALLOW">
    <topic>position</topic>
    <topic>setpoint</topic>
  </topics>
  <services reply="ALLOW">
    <service>~/enable</service>
    <service>~/reset</service>
  </services>
</profile>

<?xml version="1.0" encoding="UTF-8"?>
<!-- identify: drives the stage open loop, so it writes voltage as the controller does. Over
     the topics it also opens both ends of setpoint (the lockstep plant waits for them; it
     sends nothing there) and, in lockstep (use_sim_time), follows /clock. -->
<profile xmlns:xi="http://www.w3.org/2001/XInclude">
  <xi:include href="node.xml" xpointer="xpointer(/profile/*)"/>
  <topics publish="ALLOW">
    <topic>voltage</topic>
    <topic>setpoint</topic>
  </topics>
  <topics subscribe="ALLOW">
    <topic>position</topic>
    <topic>setpoint</topic>
    <topic>/clock</topic>
  </topics>
</profile>

<?xml version="1.0" encoding="UTF-8"?>
<!-- piezo_plant: the simulated stage over topics. It takes voltage, publishes position (and,
     in lockstep, the clock: /clock, or clock in an axis's namespace as the graph runner
     remaps it), and in a recorded lockstep run waits for the recorder's ~/ready. -->
<profile xmlns:xi="http://www.w3.org/2001/XInclude">
  <xi:include href="node.xml" xpointer="xpointer(/profile/*)"/>
  <topics publish="ALLOW">
    <topic>position</topic>
    <topic>~/ground_truth</topic>
    <topic>~/done</topic>
    <topic>/clock</topic>
    <topic>clock</topic>
    <topic>/diagnostics</topic>
  </topics>
  <topics subscribe="ALLOW">
    <topic>voltage</topic>
    <topic>recorder/ready</topic>
  </topics>
  <services reply="ALLOW">
    <service>~/reset</service>
  </services>
</profile>

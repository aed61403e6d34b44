<?xml version="1.0" encoding="UTF-8"?>
<!-- The sim stage driver's parameter node (piezo_plant) in the controller's process, with
     stage_driver: sim. It holds the stage's parameters and publishes the simulated stage's
     ground truth; the loop itself has no ROS endpoints. -->
<profile xmlns:xi="http://www.w3.org/2001/XInclude">
  <xi:include href="node.xml" xpointer="xpointer(/profile/*)"/>
  <topics publish="ALLOW">
    <topic>~/ground_truth</topic>
  </topics>
</profile>

<?xml version="1.0" encoding="UTF-8"?>
<!-- recorder: publishes only its own ~/ready, ~/recorded and diagnostics; it takes nothing in
     itself (its subscriptions are its inbox node's, recorder_inbox.xml). -->
<profile xmlns:xi="http://www.w3.org/2001/XInclude">
  <xi:include href="node.xml" xpointer="xpointer(/profile/*)"/>
  <topics publish="ALLOW">
    <topic>~/ready</topic>
    <topic>~/recorded</topic>
    <topic>/diagnostics</topic>
  </topics>
</profile>

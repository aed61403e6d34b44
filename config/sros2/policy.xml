<?xml version="1.0" encoding="UTF-8"?>
<!-- Who may move the stage: the SROS2 access-control policy of the package's processes.
     One enclave per process (an enclave is the identity DDS Security checks: every node of a
     process shares it); in each, one profile per node for the root namespace (ns="/") and one
     for any axis namespace (ns="/*": /x, /y, /stage/x, ...), both of the same privileges
     (profiles/). Give it to `ros2 security create_permission KEYSTORE /piezo_control/NAME
     config/sros2/policy.xml` (doc/security.md); test/test_security.py checks it against the
     endpoints the running nodes have. ros_discovery_info is not listed: create_permission
     adds it for Fast DDS. -->
<policy version="0.2.0" xmlns:xi="http://www.w3.org/2001/XInclude">
  <enclaves>
    <enclave path="/piezo_control/controller">
      <!-- the controller, robust_adaptive_controller; with stage_driver: sim, also the sim
           driver's parameter node (piezo_plant) -->
      <profiles>
        <profile ns="/" node="robust_adaptive_controller">
          <xi:include href="profiles/controller.xml" xpointer="xpointer(/profile/*)"/>
          <xi:include href="profiles/stage_loop.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="robust_adaptive_controller">
          <xi:include href="profiles/controller.xml" xpointer="xpointer(/profile/*)"/>
          <xi:include href="profiles/stage_loop.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/" node="piezo_plant">
          <xi:include href="profiles/stage_driver.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="piezo_plant">
          <xi:include href="profiles/stage_driver.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/piezo_control/plant">
      <!-- the simulated stage over topics, piezo_plant -->
      <profiles>
        <profile ns="/" node="piezo_plant">
          <xi:include href="profiles/plant.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="piezo_plant">
          <xi:include href="profiles/plant.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/piezo_control/trajectory">
      <!-- the trajectory publisher -->
      <profiles>
        <profile ns="/" node="trajectory_publisher">
          <xi:include href="profiles/trajectory.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="trajectory_publisher">
          <xi:include href="profiles/trajectory.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/piezo_control/loop">
      <!-- piezo_loop: controller, trajectory and plant of one axis in one process -->
      <profiles>
        <profile ns="/" node="robust_adaptive_controller">
          <xi:include href="profiles/controller.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="robust_adaptive_controller">
          <xi:include href="profiles/controller.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/" node="trajectory_publisher">
          <xi:include href="profiles/trajectory.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="trajectory_publisher">
          <xi:include href="profiles/trajectory.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/" node="piezo_plant">
          <xi:include href="profiles/plant.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="piezo_plant">
          <xi:include href="profiles/plant.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/piezo_control/recorder">
      <!-- the recorder and its inbox node -->
      <profiles>
        <profile ns="/" node="recorder">
          <xi:include href="profiles/recorder.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="recorder">
          <xi:include href="profiles/recorder.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/" node="recorder_inbox">
          <xi:include href="profiles/recorder_inbox.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="recorder_inbox">
          <xi:include href="profiles/recorder_inbox.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/piezo_control/identify">
      <!-- identify; with stage_driver: sim, also the sim driver's parameter node -->
      <profiles>
        <profile ns="/" node="identify">
          <xi:include href="profiles/identify.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="identify">
          <xi:include href="profiles/identify.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/" node="piezo_plant">
          <xi:include href="profiles/node.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="piezo_plant">
          <xi:include href="profiles/node.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/piezo_control/planner">
      <!-- the XYZ example's planner, xyz_planner -->
      <profiles>
        <profile ns="/" node="xyz_planner">
          <xi:include href="profiles/planner.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="xyz_planner">
          <xi:include href="profiles/planner.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/piezo_control/operator">
      <!-- the ros2 command line of whoever runs the stage: enable, reset, restart, parameters -->
      <profiles>
        <profile ns="/" node="_ros2cli_*">
          <xi:include href="profiles/operator.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="_ros2cli_*">
          <xi:include href="profiles/operator.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/piezo_control/monitor">
      <!-- the ros2 command line or a viewer that only reads -->
      <profiles>
        <profile ns="/" node="_ros2cli_*">
          <xi:include href="profiles/monitor.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
        <profile ns="/*" node="_ros2cli_*">
          <xi:include href="profiles/monitor.xml" xpointer="xpointer(/profile/*)"/>
        </profile>
      </profiles>
    </enclave>
  </enclaves>
</policy>

"""The real-time loop: read -> update -> write in one thread, as ros2_control's controller_manager
runs it. ``driver`` (the hardware interface a stage driver implements, one channel or several,
and how one is found by name), ``handover`` (what crosses between the loop's thread and the ROS
side without a lock the ROS side can hold), ``clock`` (the monotonic clock, and an ideal one for
tests), ``sched`` (the loop thread's own scheduling), ``loop`` (the loop), ``process`` (the loop
in a process of its own), ``health`` (the ROS side's verdicts on the loop's timing),
``starvation`` (the loop under injected late ticks, against the oracle that holds its course),
``host`` (the host's steal and load), ``measure`` and ``check`` (the preflight: ``python -m
piezo_control.realtime.check``). No rclpy anywhere in this package."""

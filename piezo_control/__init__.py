"""piezo_control: the robust adaptive motion-tracking law for piezoelectric actuators.

The algorithm modules (``law``, ``velocity``, ``trajectory``, ``params``, ``schemas``) are plain
Python with no ROS import, so they run in a unit test, a notebook or against real hardware;
the ``*_node`` modules are the thin rclpy shells around them.
"""

"""Stage drivers shipped with the package: the real-time loop's hardware interfaces
(:mod:`piezo_control.realtime.driver`), found by their entry points. No rclpy."""

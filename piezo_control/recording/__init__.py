"""Writing rosbag2 bags: the recorder's schema, the bag writer and the recording thread (no rclpy)."""

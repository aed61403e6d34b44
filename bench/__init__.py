"""Benchmarks of piezo_control: baselines, robustness, tuning, ROS loop timing (python -m bench)."""

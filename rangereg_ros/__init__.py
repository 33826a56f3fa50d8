"""rangereg_ros: range-scan registration for ROS 2 (the core never imports ROS)."""

__version__ = '0.1.0'

"""The rclpy layer: thin nodes and message conversions over rangereg_ros.core."""

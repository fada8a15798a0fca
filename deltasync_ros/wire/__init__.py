"""rclpy-free wire data: topic names and layouts, QoS descriptions."""

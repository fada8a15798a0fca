"""No rclpy: topic names and layouts, QoS descriptions, the one CDR codec, the .msg texts and
the packed telemetry row, shared by the ROS nodes and the bag (docs/wire-format.md)."""

"""The ROS 2 layer of deltasync_ros: the only part of the package that imports rclpy.

- ``agent_node``: ``AgentNode`` (one agent's parameters and topics) and ``AgentHost`` (the
  lock-step loop of the agents one process hosts); console script ``agent_node``.
- ``supervisor_node``: the clock, disturbance injection, bag and verdict of a run; console
  script ``supervisor_node``.
- ``qos``: the rclpy QoS profiles of ``deltasync_ros.wire.topics``, the serialized JointState wire
  format of the hot topics and the wait-set loop the nodes use instead of an executor.

``deltasync_ros.ros.launcher`` spawns and watches these processes (``deltasync launch``).
"""

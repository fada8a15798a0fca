"""The ROS 2 layer: the only part of the package that imports rclpy.

The nodes (``agent_node``, ``supervisor_node``) and their shared parts (``process``, ``params``,
``qos``, ``inbox``, ``checks``, ``faults``); ``launcher`` spawns and watches them.
"""

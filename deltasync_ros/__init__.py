"""deltasync_ros: scale-free delta-level coherent output synchronization, as ROS 2 software.

Reference implementation of Stoorvogel, Saberi and Nojavanzadeh, "Scale-free delta-level
coherent output synchronization of multi-agent systems with adaptive protocols and bounded
disturbances". The numerical core never imports rclpy; only ``deltasync_ros.ros`` does.
"""

__version__ = "0.1.0"

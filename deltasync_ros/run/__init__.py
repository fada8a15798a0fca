"""In-process engines: the lock-step reference (the ROS runtime's exact twin) and solve_ivp."""

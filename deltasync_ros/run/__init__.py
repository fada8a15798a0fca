"""Running a scenario in one process: the lock-step reference engine (the ROS runtime's exact
twin), the continuous solve_ivp engine, the graph wiring, and the run summary."""

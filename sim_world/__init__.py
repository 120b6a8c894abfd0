"""Grid world of DHC: instances, heuristic channels, observations and collision rules.

Pure numpy, no ROS: everything here is testable without a graph, and both the
centralized runner and the ROS world node are thin layers over it.
"""

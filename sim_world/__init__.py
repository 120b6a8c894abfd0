"""Grid world of DHC: instances, collision rules, the world, and sensing (window, heuristic, neighbours).

Pure numpy, no ROS and no torch: everything here is testable without a graph, and both the
centralized runner and the ROS world node (`sim_world.node`) are thin layers over it.
"""

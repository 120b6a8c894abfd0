"""Ways to run episodes: the centralized runner (the reference) and real ROS processes."""

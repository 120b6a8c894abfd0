"""DHC policy, checkpoints, runners, ROS agent node, scripts, tools and trainer."""

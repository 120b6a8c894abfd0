"""One agent: its tick logic without ROS (`core`) and the thin node that adapts it to topics."""

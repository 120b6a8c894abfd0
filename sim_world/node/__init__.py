"""The world as ROS sees it: the world node, its event-driven core and the comm relay.

Apart from the pure grid world above it on purpose: this part adapts the world to topics and
may use the message package; the pure part imports neither ROS nor the agent's package.
"""

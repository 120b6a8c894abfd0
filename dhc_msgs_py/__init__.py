"""Messages of the dhc_ros stack: topic names, QoS profiles and codecs over standard ROS types.

Every project value travels in a std_msgs / nav_msgs type; `codecs` holds the one
description of each layout and validates everything it decodes. Nothing here needs
a running ROS graph, so the codecs are tested from hand-made messages.
"""

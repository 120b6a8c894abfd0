"""Messages of the dhc_ros stack: plain values, their ROS codecs, the CDR fast path, topics, QoS.

`values` holds the plain types (no ROS import), so the pure cores use them without rclpy;
`codecs` holds the one description of each layout over standard ROS types and validates
everything it decodes; `cdr` reads and writes the serialized multi-arrays directly. Nothing
here needs a running ROS graph, so the codecs are tested from hand-made messages.
"""

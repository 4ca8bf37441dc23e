"""ROS 2 glue shared by every node of the piezo graph (one home for QoS, names, conversions)."""

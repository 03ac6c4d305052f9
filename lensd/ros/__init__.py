"""ROS 2 formats (CDR, type hashes, keys) and positions from ROS 2 topics; no ROS install needed."""

"""The daemon: the loop, the localiser, its outputs (pose, ROS 2, teach) and service plumbing."""

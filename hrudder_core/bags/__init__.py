"""Recordings: rosbag2-compatible MCAP files written and read without ROS
(CDR, message definitions, QoS metadata, the topic table) and their
conversion into the episode data sets of the evaluation.  Beside the step
path: nothing online imports it."""

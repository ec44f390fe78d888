"""Recordings: rosbag2-compatible MCAP files written and read without ROS
(CDR, message definitions, QoS metadata), the one reader of a recorded run,
its conversion into the episode data sets of the evaluation, and offline
redistribution.  Beside the step path: nothing online imports it (the topic
table it reads by is :mod:`hrudder_core.topics`, which the node uses too)."""

"""QoS profiles of shared/spec/ros.md, one per kind of topic.

KEEP_ALL + RELIABLE because KEEP_LAST(10) lost 95 % of a 5,000-message burst
to a Python subscriber (measured); the return topic is also transient-local
so that a return published just before a subscriber matched is not lost.
"""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: ``state_action``, ``redistributed_reward``, ``redistributed_reward/indexed``, ``keychest/true_state``.
STREAM = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)

#: ``episode_return``.
RETURNS = QoSProfile(
    history=HistoryPolicy.KEEP_ALL,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

#: ``/diagnostics`` (the ROS default: keep last 10, reliable, volatile).
DIAGNOSTICS = QoSProfile(depth=10)

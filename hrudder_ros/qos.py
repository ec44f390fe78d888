"""QoS profiles of shared/spec/ros.md, one per QoS kind of the topic table
(:mod:`hrudder_core.topics`).

KEEP_ALL + RELIABLE because KEEP_LAST(10) lost 95 % of a 5,000-message burst
to a Python subscriber (measured); the return topic is also transient-local
so that a return published just before a subscriber matched is not lost.
"""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from hrudder_core.topics import Topic

#: Kind ``stream``: ``state_action``, ``redistributed_reward``, ``redistributed_reward/indexed``, ``keychest/true_state``.
STREAM = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)

#: Kind ``returns``: ``episode_return``, ``keychest/config``.
RETURNS = QoSProfile(
    history=HistoryPolicy.KEEP_ALL,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

#: Kind ``diagnostics``: ``/diagnostics`` (the ROS default: keep last 10, reliable, volatile).
DIAGNOSTICS = QoSProfile(depth=10)

PROFILES = {"stream": STREAM, "returns": RETURNS, "diagnostics": DIAGNOSTICS}


def of(topic: Topic) -> QoSProfile:
    """The profile of ``topic``'s QoS kind."""
    return PROFILES[topic.qos]

"""The recorder node ``hrudder_recorder``: chosen topics into one
rosbag2-compatible ``.mcap`` (shared/spec/ros.md, "MCAP files"; the file
conventions are :mod:`hrudder_core.bags.mcap`'s).

    python -m hrudder_ros.record --ros-args -p output:=run.mcap [-p topics:=[state_action,episode_return]]

Every subscription is ``raw=True``: the CDR bytes are written as they
arrive, never deserialised.  The hrudder and key-chest topics of the spec's
table (:data:`KNOWN`) are subscribed at once with their type and the
spec's QoS, so that nothing published after the recorder started is missed
(with ``-p recorders:=1`` the simulator waits for it; the log line
``matched TOPIC: N publisher(s)`` tells a launcher when a publisher is heard).  Other topics are
discovered from the ROS graph (``ros2cli`` is not on PyPI): every
``discovery_period_s`` the node looks for wanted topics with a publisher
and subscribes with a QoS that matches what the publishers offer: reliable
unless one offers best effort, transient-local when all offer it, always
keep-all (KEEP_LAST lost 95 % of a burst, spec).  A topic's channel is
written with its first message, with the publishers' offered profiles
(``offered_qos_profiles``) as the graph reports them then.
``log_time`` is the middleware's receive time, ``publish_time`` the
publisher's source time (ns since the epoch).

A chunk is written as soon as it holds ``chunk_size`` bytes, and at the
latest ``flush_period_s`` after its first message, so a recorder killed
with SIGKILL leaves a file readable up to its last complete chunk
(``python -m hrudder_core.bag info FILE --recover``).  SIGINT/SIGTERM finish
the file: the ``rosbag2`` metadata record and the summary.
"""

from __future__ import annotations

import importlib
import sys
import time
from collections import Counter
from datetime import datetime

from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from hrudder_core.bags import msgdefs
from hrudder_core.bags.mcap import COMPRESSIONS, BagWriter
from hrudder_core.bags.qos import INFINITE_NS, Qos
from hrudder_core.topics import TABLE
from hrudder_ros import qos
from hrudder_ros.params import Param, declare_all
from hrudder_ros.spin import run_node

#: The hrudder and key-chest topics (the table of :mod:`hrudder_core.topics`), relative to the node's namespace.
DEFAULT_TOPICS = [t.name for t in TABLE]
#: Queued messages taken in one callback at most (see hrudder_ros.spin.take_queued).
DRAIN_MAX = 256

PARAMS = [
    Param("output", "", "the .mcap file to write (replaced); '' = hrudder_YYYYmmdd_HHMMSS.mcap here"),
    Param("topics", DEFAULT_TOPICS, "topics to record (relative names resolve in the node's namespace)"),
    Param("chunk_size", 1024 * 1024, "write a chunk once it holds this many bytes", 1, 2**31 - 1),
    Param("compression", "zstd", "chunk compression", choices=tuple(COMPRESSIONS)),
    Param("flush_period_s", 1.0, "also write the chunk in progress this long after its first message; 0 = only when full",
          0.0, 86_400.0),
    Param("discovery_period_s", 0.1, "look for the wanted topics this often", 0.01, 60.0),
    Param("max_duration_s", 0.0, "stop by itself after this long; 0 = until SIGINT/SIGTERM", 0.0, 1e9),
]


def _duration_ns(duration) -> int:
    ns = duration.nanoseconds
    return INFINITE_NS if ns <= 0 or ns >= INFINITE_NS else ns


def offered_qos(profile: QoSProfile) -> Qos:
    """An rclpy profile in rosbag2's vocabulary (enum names in lower case)."""
    return Qos(
        history=profile.history.name.lower(),
        depth=profile.depth,
        reliability=profile.reliability.name.lower(),
        durability=profile.durability.name.lower(),
        deadline_ns=_duration_ns(profile.deadline),
        lifespan_ns=_duration_ns(profile.lifespan),
        liveliness=profile.liveliness.name.lower(),
        liveliness_lease_duration_ns=_duration_ns(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=profile.avoid_ros_namespace_conventions,
    )


def subscription_qos(offered: list[QoSProfile]) -> QoSProfile:
    """Keep-all; reliable and transient-local only where every publisher offers it."""
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


#: Type and subscription QoS of the table's topics (relative names as the nodes use them by default):
#: subscribed as to publishers that offer the spec's QoS, so ``/diagnostics`` too is kept whole.
KNOWN = {t.name: (t.type_name, subscription_qos([qos.of(t)])) for t in TABLE}


def message_class(type_name: str):
    pkg, typ = msgdefs.split_name(type_name)
    return getattr(importlib.import_module(f"{pkg}.msg"), typ)


class Recorder(Node):
    """See the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("hrudder_recorder", **{"start_parameter_services": False, **kwargs})
        try:
            p = declare_all(self, PARAMS)
            output = p["output"] or datetime.now().strftime("hrudder_%Y%m%d_%H%M%S.mcap")
            self.wanted = {self.resolve_topic_name(t) for t in p["topics"]}
            self.writer = BagWriter(output, chunk_size=p["chunk_size"], compression=p["compression"])
        except (ValueError, OSError) as err:
            self.destroy_node()
            raise ValueError(str(err)) from None
        self.p = p
        self.subs = {}
        self.types: dict[str, str] = {}
        self.counts: Counter[str] = Counter()
        self.skipped: set[str] = set()
        self.started = time.monotonic()
        self.unflushed_since: float | None = None
        self.create_timer(p["discovery_period_s"], self.discover)
        if p["flush_period_s"] > 0:
            self.create_timer(min(p["flush_period_s"], 1.0) / 2, self.flush_if_due)
        self.get_logger().info(f"recording {', '.join(sorted(self.wanted))} to {output}")
        for name, (type_name, profile) in KNOWN.items():
            topic = self.resolve_topic_name(name)
            if topic in self.wanted:
                self._subscribe(topic, type_name, profile)
        self.discover()

    @property
    def done(self) -> bool:
        limit = self.p["max_duration_s"]
        return bool(limit) and time.monotonic() - self.started > limit

    def discover(self) -> None:
        try:
            graph = self.get_topic_names_and_types()
        except RuntimeError:  # rclpy's RCLError
            if self.context.ok():
                raise
            return  # the context was shut down (SIGINT) during this callback
        for topic, types in graph:
            if topic not in self.wanted or topic in self.subs or topic in self.skipped:
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue  # a subscriber only: the offered QoS is not known yet
            if len(types) != 1:
                self.get_logger().error(f"not recording {topic}: published with several types {types}")
                self.skipped.add(topic)
                continue
            self._subscribe(topic, types[0], subscription_qos([info.qos_profile for info in publishers]))

    def _subscribe(self, topic: str, type_name: str, profile: QoSProfile) -> None:
        try:
            msgdefs.load(type_name)  # fail now, not at the first message
            msg_type = message_class(type_name)
        except (FileNotFoundError, ImportError, AttributeError, ValueError) as err:
            self.get_logger().error(f"not recording {topic}: {err}")
            self.skipped.add(topic)
            return
        self.types[topic] = type_name
        self.subs[topic] = self.create_subscription(
            msg_type, topic, lambda data, info, topic=topic: self.on_message(topic, data, info), profile, raw=True,
            event_callbacks=SubscriptionEventCallbacks(matched=lambda status, topic=topic: self._matched(topic, status)),
        )
        self.get_logger().info(f"subscribed to {topic} ({type_name})")

    def _matched(self, topic: str, status) -> None:
        """Logged, so that a launcher can wait for a publisher to be heard before it starts the run."""
        if status.current_count_change > 0:
            self.get_logger().info(f"matched {topic}: {status.current_count} publisher(s)")

    def on_message(self, topic: str, data: bytes, info) -> None:
        """One message, then those already queued behind it on the same topic."""
        if topic not in self.writer.topics:
            offered = [offered_qos(i.qos_profile) for i in self.get_publishers_info_by_topic(topic)]
            self.writer.add_topic(topic, msgdefs.load(self.types[topic]), offered or [offered_qos(self.subs[topic].qos_profile)])
        self._write(topic, data, info)
        sub = self.subs[topic]
        for _ in range(DRAIN_MAX):
            with sub.handle:
                taken = sub.handle.take_message(sub.msg_type, True)
            if taken is None:
                break
            self._write(topic, *taken)

    def _write(self, topic: str, data: bytes, info) -> None:
        received = info.get("received_timestamp") or time.time_ns()
        self.writer.write(topic, data, received, info.get("source_timestamp") or received)
        self.counts[topic] += 1
        if self.unflushed_since is None:
            self.unflushed_since = time.monotonic()

    def flush_if_due(self) -> None:
        if self.unflushed_since is not None and time.monotonic() - self.unflushed_since >= self.p["flush_period_s"]:
            self.writer.flush()
            self.unflushed_since = None

    def close(self) -> None:
        self.writer.close()
        total = sum(self.counts.values())
        detail = ", ".join(f"{t} {n}" for t, n in sorted(self.counts.items()))
        # print, not the logger: after SIGINT/SIGTERM the context (and /rosout) is gone already
        print(f"[hrudder_recorder] wrote {self.writer.path}: {total} messages ({detail or 'none'})", file=sys.stderr)


def main(args=None) -> int:
    return run_node(Recorder, "hrudder_recorder", args, done=lambda node: node.done, before_destroy=Recorder.close)[0]


if __name__ == "__main__":
    sys.exit(main())

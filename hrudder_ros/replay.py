"""The replay node ``hrudder_replay``: publishes a recorded ``.mcap`` again,
the CDR bytes as they are (``Publisher.publish`` takes serialised bytes).

    python -m hrudder_ros.replay RUN.mcap [--ros-args -p mode:=lockstep -p rate:=2.0 -p topics:=[/state_action]]

Messages go out in log-time order on their recorded (fully qualified)
topics, each with a publisher of its recorded offered QoS (reliability and
durability; always keep-all).  Nothing goes out before every topic of
``wait_for`` that the bag holds has a subscriber (a message published
before matching is lost, spec) and, in lockstep, the redistributor's two
reward topics have a publisher, at most ``match_timeout_s``.

``mode``:

* ``timed``: the recorded spacing divided by ``rate`` (1 = original timing);
* ``lockstep``: as fast as the redistributor keeps up: after each
  ``state_action`` wait for its ``redistributed_reward``, after each
  ``episode_return`` for the episode-end message on
  ``redistributed_reward/indexed`` (so a fresh node sees the inputs in the
  recorded order), each at most ``reward_timeout_s`` (then counted missed).

The default ``topics`` are the robot's side of a key-chest run (what a
fresh redistributor needs, and the true state for scoring); ``[all]``
replays every recorded topic (recorded names are fully qualified, so no
topic is called ``all``).
"""

from __future__ import annotations

import sys
import time

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from std_msgs.msg import Float32, Float64MultiArray

from hrudder_core import topics
from hrudder_core.bags import cdr
from hrudder_core.bags.mcap import BagContents, read_messages
from hrudder_core.bags.qos import parse_qos_yaml
from hrudder_ros import qos
from hrudder_ros.params import Param, declare_all
from hrudder_ros.record import message_class
from hrudder_ros.spin import run_node

MODES = ("timed", "lockstep")
#: After the last message, keep the publishers alive this long so reliable delivery completes.
LINGER_S = 1.0

#: Recorded (fully qualified) names of the table's topics, as the nodes write them at the root.
SA, RET, TRUE, CONFIG, REWARD, INDEXED = (t.under("/") for t in (
    topics.STATE_ACTION, topics.EPISODE_RETURN, topics.TRUE_STATE, topics.CONFIG, topics.REWARD, topics.INDEXED))

PARAMS = [
    Param("file", "", "the .mcap to replay (or give it as the first argument)"),
    Param("topics", [SA, RET, TRUE, CONFIG], "recorded topics to publish; [all] = every one"),
    Param("mode", "timed", "timed (recorded spacing / rate) or lockstep (wait for each reward)", choices=MODES),
    Param("rate", 1.0, "timed: speed-up factor of the recorded timing", 1e-6, 1e6),
    Param("reward_timeout_s", 10.0, "lockstep: give up waiting for an answer after this long", 0.001, 3600.0),
    Param("wait_for", [SA, RET], "topics that must have a subscriber before the start"),
    Param("match_timeout_s", 60.0, "give up when the subscribers of wait_for do not match within this long", 0.1, 3600.0),
    Param("reward_topic", REWARD, "lockstep: the redistributor's Float32 rewards"),
    Param("indexed_topic", INDEXED, "lockstep: its indexed rewards (episode ends)"),
    Param("state_action_topic", SA, "lockstep: the recorded steps"),
    Param("episode_return_topic", RET, "lockstep: the recorded returns"),
]


def profile_of(offered_yaml: str) -> QoSProfile:
    """Keep-all with the recorded publishers' reliability and durability (the spec's stream QoS if none)."""
    offered = parse_qos_yaml(offered_yaml) if offered_yaml else []
    if not offered:
        return qos.STREAM
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL,
        reliability=ReliabilityPolicy.BEST_EFFORT if offered[0].reliability == "best_effort" else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if offered[0].durability == "transient_local" else DurabilityPolicy.VOLATILE,
    )


class Replay(Node):
    """See the module docstring."""

    def __init__(self, path: str = "", **kwargs):
        super().__init__("hrudder_replay", **{"start_parameter_services": False, **kwargs})
        try:
            p = declare_all(self, PARAMS)
            path = p["file"] or path
            if not path:
                raise ValueError("no file to replay: python -m hrudder_ros.replay FILE.mcap")
            contents = BagContents()
            self.messages = read_messages(path, contents=contents)
            self.next = next(self.messages, None)  # the definitions are known from here on
        except (ValueError, OSError) as err:
            self.destroy_node()
            raise ValueError(str(err)) from None
        self.p = p
        chosen = set(contents.definitions) if p["topics"] == ["all"] else set(p["topics"]) & set(contents.definitions)
        self.pubs = {
            t: self.create_publisher(message_class(contents.definitions[t].name), t, profile_of(contents.qos[t]))
            for t in sorted(chosen)
        }
        self.waited = [self.pubs[t] for t in p["wait_for"] if t in self.pubs]
        self.rewards = 0
        self.indexed: set[tuple[int, int]] = set()  # (episode_id, step) answered on the indexed topic
        # lockstep: the answers are volatile, so a reward the node publishes before its publisher and our
        # subscription matched is lost and the wait for it times out; wait for both directions to match
        self.answers = [] if p["mode"] != "lockstep" else [
            self.create_subscription(Float32, p["reward_topic"], self._on_reward, qos.of(topics.REWARD)),
            self.create_subscription(Float64MultiArray, p["indexed_topic"], self._on_indexed, qos.of(topics.INDEXED)),
        ]
        self.started_at = time.monotonic()
        self.t0: int | None = None  # first log time
        self.wall0 = 0.0
        self.awaiting = None  # lockstep: (what, value, deadline)
        self.published = self.missed = 0
        self.finished_at: float | None = None
        self.get_logger().info(f"replaying {', '.join(sorted(chosen)) or 'nothing'} of {path} ({p['mode']})")

    def _on_reward(self, msg: Float32) -> None:
        self.rewards += 1

    def _on_indexed(self, msg: Float64MultiArray) -> None:
        if len(msg.data) == topics.INDEXED.size:
            self.indexed.add((int(msg.data[0]), int(msg.data[1])))

    # ------------------------------------------------------------------ the loop

    def _skip_unchosen(self) -> None:
        while self.next is not None and self.next.topic not in self.pubs:
            self.next = next(self.messages, None)

    def _answered(self) -> bool:
        what, value, deadline = self.awaiting
        if (what == "reward" and self.rewards >= value) or (what == "end" and value in self.indexed):
            return True
        if time.monotonic() > deadline:
            self.missed += 1
            self.get_logger().warning(f"no {what} within {self.p['reward_timeout_s']} s (after message {self.published})")
            return True
        return False

    def advance(self) -> bool:
        """Publish what is due; True once everything went out (and lingered)."""
        if self.finished_at is not None:
            return time.monotonic() - self.finished_at > LINGER_S
        if self.t0 is None:
            if not (all(pub.get_subscription_count() > 0 for pub in self.waited)
                    and all(sub.get_publisher_count() > 0 for sub in self.answers)):
                if time.monotonic() - self.started_at > self.p["match_timeout_s"]:
                    raise TimeoutError(f"no subscriber on {', '.join(p.topic_name for p in self.waited)} or no "
                                       f"publisher on {', '.join(s.topic_name for s in self.answers) or '-'} "
                                       f"within {self.p['match_timeout_s']} s")
                return False
            self._skip_unchosen()
            self.t0, self.wall0 = (self.next.log_time if self.next else 0), time.monotonic()
        while True:
            self._skip_unchosen()
            if self.awaiting is not None:
                if not self._answered():
                    return False
                self.awaiting = None
            msg = self.next
            if msg is None:
                self.finished_at = time.monotonic()
                self.get_logger().info(f"published {self.published} messages in {self.finished_at - self.wall0:.1f} s"
                                       f" ({self.missed} answers missed)")
                return False
            if self.p["mode"] == "timed" and self.seconds_to_next() > 0:
                return False
            self.pubs[msg.topic].publish(bytes(msg.data))
            self.published += 1
            self.next = next(self.messages, None)
            if self.p["mode"] == "lockstep":
                deadline = time.monotonic() + self.p["reward_timeout_s"]
                if msg.topic == self.p["state_action_topic"]:
                    self.awaiting = ("reward", self.rewards + 1, deadline)
                elif msg.topic == self.p["episode_return_topic"]:
                    values = cdr.decode_float64_multiarray(msg.data)[1]
                    if values.size == topics.EPISODE_RETURN.size:  # the end message is [episode_id, length, ...]
                        self.awaiting = ("end", (int(values[0]), int(values[2])), deadline)

    def seconds_to_next(self) -> float:
        if self.next is None or self.t0 is None:
            return 0.0
        return self.wall0 + (self.next.log_time - self.t0) * 1e-9 / self.p["rate"] - time.monotonic()

    def wait_s(self) -> float:
        """How long the executor may wait before :meth:`advance` is due again."""
        if self.t0 is None or self.p["mode"] == "lockstep" or self.awaiting is not None:
            return 0.01 if self.t0 is not None else 0.05
        return min(0.1, max(0.0, self.seconds_to_next()))


def main(args=None) -> int:
    argv = remove_ros_args(args if args is not None else sys.argv)[1:]
    path = argv[0] if argv else ""
    try:
        code, node = run_node(lambda: Replay(path), "hrudder_replay", args, done=Replay.advance, wait_s=Replay.wait_s)
    except TimeoutError as err:
        print(f"hrudder_replay: {err}", file=sys.stderr)
        return 1
    return code


if __name__ == "__main__":
    sys.exit(main())

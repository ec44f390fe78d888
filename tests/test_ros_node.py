"""The node with the real middleware, in-process: a private Context, a
SingleThreadedExecutor, the node and a probe node that plays the robot."""

import math

import numpy as np
import pytest
from conftest import spin_until

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_msgs.msg import Float32, Float64MultiArray  # noqa: E402

from hrudder_core.datasets import sample_random_episodes, state_action_pairs  # noqa: E402
from hrudder_core.envs import make_config  # noqa: E402
from hrudder_core.online import OnlineRedistributor  # noqa: E402
from hrudder_ros import packing, qos  # noqa: E402
from hrudder_ros.node import HrudderNode, online_config  # noqa: E402

ENV = make_config("pomdp-k1-p0-r0")
K = ENV.pattern_dim
PARAMS = {"action_slice": [K - 2, K], "n_actions": 2, "retrain_every": 0, "diagnostics_period_s": 0.2}


@pytest.fixture(scope="module")
def episodes():
    eps = sample_random_episodes(ENV, 8, np.random.default_rng(5))
    u, _ = state_action_pairs(eps.obs, eps.actions)
    returns = eps.returns.copy()
    returns[:2] = [1.0, 0.0]
    return u, returns


class Probe(Node):
    """Publishes inputs and collects everything the node says."""

    def __init__(self, context):
        super().__init__("probe", context=context)
        self.sa = self.create_publisher(Float64MultiArray, "state_action", qos.STREAM)
        self.ret = self.create_publisher(Float64MultiArray, "episode_return", qos.RETURNS)
        self.rewards, self.indexed, self.diagnostics = [], [], []
        self.subs = [
            self.create_subscription(Float32, "redistributed_reward", lambda m: self.rewards.append(m.data), qos.STREAM),
            self.create_subscription(
                Float64MultiArray, "redistributed_reward/indexed", lambda m: self.indexed.append(list(m.data)), qos.STREAM
            ),
        ]
        self.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, qos.DIAGNOSTICS)

    def matched(self) -> bool:
        return (
            self.sa.get_subscription_count() > 0
            and self.ret.get_subscription_count() > 0
            and all(s.get_publisher_count() > 0 for s in self.subs)
        )

    def ends(self):
        return [m for m in self.indexed if m[1] == ENV.horizon]


def make(context, **params):
    overrides = [Parameter(k, value=v) for k, v in {**PARAMS, **params}.items()]
    node = HrudderNode(context=context, parameter_overrides=overrides)
    probe = Probe(context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(probe)
    spin_until(executor, probe.matched, what="the node and the probe to match")
    return node, probe, executor


def send_episode(probe, executor, e, u, ret):
    for t in range(u.shape[1]):
        probe.sa.publish(packing.state_action(e, t, u[e, t]))
    probe.ret.publish(packing.episode_return(e, ret, u.shape[1]))
    n = len(probe.ends())
    spin_until(executor, lambda: len(probe.ends()) > n, what=f"the end of episode {e}")


@pytest.mark.parametrize("method", ["hopfield:reset-max:linear", "uniform:none"])
def test_one_reward_per_step_in_order_equal_to_the_offline_redistributor(ros_context, episodes, method):
    u, returns = episodes
    node, probe, executor = make(ros_context, method=method)
    try:
        for e in range(6):
            send_episode(probe, executor, e, u, returns[e])
        offline = OnlineRedistributor(online_config(node.params))
        expected = []
        for e in range(6):
            expected += [offline.step(e, t, u[e, t]) for t in range(u.shape[1])]
            offline.end_episode(e, returns[e], u.shape[1])
        steps = [m for m in probe.indexed if m[1] < ENV.horizon]
        assert len(probe.rewards) == len(steps) == 6 * ENV.horizon  # exactly one per step
        assert [(m[0], m[1]) for m in steps] == [(e, t) for e in range(6) for t in range(ENV.horizon)]  # in order
        np.testing.assert_array_equal(np.float32(probe.rewards), np.float32([s.reward for s in expected]))
        np.testing.assert_array_equal([m[3] for m in steps], [s.g_hat for s in expected])
        np.testing.assert_array_equal([m[4] for m in steps], [s.g_hat_alt for s in expected])
        for e, end in enumerate(probe.ends()):
            rewards = [m[2] for m in steps if m[0] == e]
            assert math.isclose(math.fsum(rewards) + end[2], returns[e], abs_tol=1e-9)
    finally:
        node.destroy_node()
        probe.destroy_node()


def test_bad_input_is_counted_dropped_and_the_node_keeps_working(ros_context, episodes):
    u, returns = episodes
    node, probe, executor = make(ros_context, episode_timeout_s=0.5)
    try:
        send_episode(probe, executor, 0, u, returns[0])
        send_episode(probe, executor, 1, u, returns[1])
        before = node.core.store.contents()
        bad = [
            packing.state_action(5, 0, u[5, 0][:-1]),  # wrong length
            packing.state_action(5, 0, np.where(np.arange(K) == 0, np.nan, u[5, 0])),  # NaN
            packing.state_action(5, 0, np.where(np.arange(K) == 0, np.inf, u[5, 0])),  # inf
            packing.state_action(6, 3, u[6, 3]),  # an episode that began before the node was ready
            packing.state_action(7, 0, u[7, 0]),  # this episode never ends (timeout) ...
            packing.state_action(7, 0, u[7, 0]),  # ... and sends a duplicate
            packing.state_action(7, 2, u[7, 2]),  # ... and skips a step
            packing.state_action(0, 0, u[0, 0]),  # a step of a finished episode
        ]
        for msg in bad:
            probe.sa.publish(msg)
        probe.ret.publish(packing.episode_return(42, 1.0, 32))  # unknown episode
        probe.ret.publish(Float64MultiArray(data=[1.0, 2.0]))  # wrong length
        expected = {
            "dropped.wrong_length": 2,
            "dropped.non_finite": 2,
            "dropped.missed_start": 1,
            "dropped.duplicate_step": 1,
            "dropped.out_of_order": 1,
            "dropped.finished_episode": 1,
            "dropped.unknown_episode": 1,
            "dropped.timeout": 1,
        }
        spin_until(
            executor,
            lambda: all(node.counts[k] >= v for k, v in expected.items()),
            what=f"the drop counters {expected} (have {dict(node.counts)})",
        )
        assert {k: node.counts[k] for k in expected} == expected
        assert node.core.store.contents() == before and node.core.open == {}  # memory untouched
        def latest() -> dict[str, str]:
            return {kv.key: kv.value for kv in probe.diagnostics[-1].status[0].values} if probe.diagnostics else {}

        # A diagnostics message already in flight may predate the last drop: wait for one that does not.
        spin_until(executor, lambda: "dropped.timeout" in latest(), what="diagnostics with the timeout count")
        values = latest()
        assert values["dropped.timeout"] == "1" and values["episodes_stored"] == "2"
        n_rewards = len(probe.rewards)
        send_episode(probe, executor, 3, u, returns[3])  # still working
        assert len(probe.rewards) == n_rewards + ENV.horizon
    finally:
        node.destroy_node()
        probe.destroy_node()


@pytest.mark.parametrize(
    "params,message",
    [
        ({"capacity": 0}, "capacity"),
        ({"eviction": "lru"}, "eviction"),
        ({"method": "hopfield:bogus:linear"}, "unknown history"),
        ({"action_slice": [9, 11], "n_actions": 3}, "n_actions"),
        ({"checkpoint": "/nonexistent/model.safetensors"}, "does not exist"),
        ({"method": "lstm-rudder:none", "beta": 1.0}, "only Hopfield-RUDDER"),
    ],
)
def test_a_bad_parameter_is_refused_with_a_reason(ros_context, params, message):
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    with pytest.raises(ValueError, match=message):
        HrudderNode(context=ros_context, parameter_overrides=overrides)


def test_the_online_parameters_are_generated_from_their_one_declaration():
    from hrudder_core.online.config import online_parameters
    from hrudder_ros.node import PARAMS

    by_name = {p.name: p for p in PARAMS}
    assert len(by_name) == len(PARAMS)  # each declared once
    for p in online_parameters():
        q = by_name[p.name]
        assert (q.low, q.high, q.choices, q.type in (p.type, list)) == (p.low, p.high, p.choices, True)


def test_batched_rows_get_one_reply_in_row_order(ros_context, episodes):
    """Four episodes in lock-step, one message of rows per step with a bad row in it: one reply
    per message, row i for row i (NaN where dropped), the rewards of the per-step path, and
    each episode's end on the indexed topic with rewards + residual = the return."""
    u, returns = episodes
    node, probe, executor = make(ros_context)
    replies = []
    sub = probe.create_subscription(Float64MultiArray, "redistributed_reward/batch",
                                    lambda m: replies.append(packing.unpack_reward_batch(m)), qos.STREAM)
    batch = probe.create_publisher(Float64MultiArray, "state_action/batch", qos.STREAM)
    try:
        spin_until(executor, lambda: sub.get_publisher_count() > 0 and batch.get_subscription_count() > 0,
                   what="the batch topics to match")
        for e in range(2):
            send_episode(probe, executor, e, u, returns[e])
        ids = [2, 3, 4, 5]
        for e in ids:
            probe.ret.publish(packing.episode_return(e, returns[e], ENV.horizon))
        for t in range(ENV.horizon):
            batch.publish(packing.state_action_batch([*ids, 1e300], [t] * 5, u[[*ids, 2], t]))
        spin_until(executor, lambda: len(replies) == ENV.horizon and len(probe.ends()) == 6, what="every reply")
        offline = OnlineRedistributor(online_config(node.params))
        for e in range(2):
            [offline.step(e, t, u[e, t]) for t in range(ENV.horizon)]
            offline.end_episode(e, returns[e], ENV.horizon)
        for e in ids:  # early, as the node got them: an episode completes at its last row
            offline.end_episode(e, returns[e], ENV.horizon)
        for t, reply in enumerate(replies):
            assert reply[:, 0].tolist() == [*ids, 1e300] and (reply[:, 1] == t).all() and np.isnan(reply[4, 2:]).all()
            expected = [offline.step(e, t, u[e, t]) for e in ids]
            np.testing.assert_allclose(reply[:4, 2], [s.reward for s in expected], rtol=1e-4, atol=1e-5)
        for end in probe.ends()[2:]:
            e = int(end[0])
            rewards = [reply[ids.index(e), 2] for reply in replies]
            assert math.isclose(math.fsum(rewards) + end[2], returns[e], abs_tol=1e-9)
        assert node.counts["dropped.bad_episode_id"] == ENV.horizon
    finally:
        node.destroy_node()
        probe.destroy_node()


def test_under_backlog_returns_are_drained_in_turn_with_steps(ros_context, episodes):
    """Eight episodes (steps, then their return) queued before the node runs: each end
    follows its episode's last step at once (returns once waited behind 64 steps each)."""
    import time

    u, returns = episodes
    node, probe, executor = make(ros_context)
    try:
        for e in range(8):
            for t in range(ENV.horizon):
                probe.sa.publish(packing.state_action(e, t, u[e, t]))
            probe.ret.publish(packing.episode_return(e, returns[e], ENV.horizon))
        time.sleep(1.0)  # all of it delivered to the node's queues before it runs
        spin_until(executor, lambda: len(probe.ends()) == 8, what="all episode ends")
        order = [(int(m[0]), int(m[1])) for m in probe.indexed]
        for e in range(8):
            assert order.index((e, ENV.horizon)) == order.index((e, ENV.horizon - 1)) + 1, order
        assert node.counts["dropped.timeout"] == 0 and len(probe.rewards) == 8 * ENV.horizon
    finally:
        node.destroy_node()
        probe.destroy_node()

"""The key-chest simulator node ``keychest_sim``: drives the redistributor
with episodes of any key-chest version and scores its rewards live.

    python -m hrudder_ros.keychest_sim --ros-args -p version:=pomdp-k1-p0-r0 -p episodes:=300

Per step it publishes ``keychest/true_state`` ``[episode_id, step, pos, keys,
opened]`` and ``state_action`` ``[episode_id, step, o_t ++ one_hot(a_t)]``
(so the node's ``action_slice`` is ``[n_features, n_features + 2]``); after
the last step ``episode_return`` ``[episode_id, G, T]``.  Once, transient-local
(so a recorder that joins late still gets it), ``keychest/config``: a
``std_msgs/String`` with the JSON ``{"version", "env": {every environment
parameter}, "policy", "epsilon", "seed"}``, which makes a recorded run
scorable offline (``python -m hrudder_core.bag to-dataset``).

Policy ``q-learning`` is the RL benchmark's learner (:mod:`hrudder_core.agents`:
tabular Q-learning on the hidden ``(pos, keys, opened)``, α = 0.1, γ = 0.99,
ε = ``epsilon``), learning after each episode, in step order, from
``reward_source``: ``redistributed``, the node's rewards of the indexed topic
with the return-equivalent residual added to the last step (so they sum to
``G``, as :class:`hrudder_core.wrappers.RewardRedistribution` does), or
``delayed``, the environment's own reward (``G`` at the last step).  Every
``score_every`` episodes it logs the success rate of the episodes it ran and
that of :data:`GREEDY_ROLLOUTS` greedy rollouts on a private environment.

Pacing ``lockstep`` (default) publishes a step, waits for its reward (at most
``reward_timeout_s``), and starts the next episode once the node confirmed
the previous one (its episode-end indexed message), so the node sees every
input in one well-defined order; ``rate`` publishes ``rate_hz`` steps per
second regardless.

The *live rr_score* (evaluation spec §4) of every episode is computed from
the indexed topic's ``ĝ_t(a_t)``, ``ĝ_t(ā_t)`` and the true state's q* labels;
every ``score_every`` episodes the node logs the mean over the last
``score_every`` episodes and over all, beside the perfect-predictor ceiling.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from std_msgs.msg import Float32, Float64MultiArray, String

from hrudder_core.agents import GAMMA, act, epsilon_greedy, greedy_success, learn_episode
from hrudder_core.envs.keychest import (
    N_ACTIONS,
    VERSIONS,
    encode,
    initial_state,
    make_config,
    parse_override,
    transition,
)
from hrudder_core.evaluation.live_score import episode_scores
from hrudder_core.files import write_json
from hrudder_core.scoring import q_star
from hrudder_core.seeding import derive_seed
from hrudder_core.topics import (
    CONFIG,
    DIAGNOSTICS,
    EPISODE_RETURN,
    INDEXED,
    REWARD,
    STATE_ACTION,
    TRUE_STATE,
    is_redistributor_status,
)
from hrudder_ros import packing, qos
from hrudder_ros.params import Param, declare_all
from hrudder_ros.spin import run_node

POLICIES = ("random", "epsilon-optimal", "q-learning")
REWARD_SOURCES = ("redistributed", "delayed")
#: Greedy episodes rolled out (off the wire) for q-learning's success rate per window.
GREEDY_ROLLOUTS = 20
#: At the end, wait at most this long for diagnostics that count every episode.
FRESH_DIAGNOSTICS_WAIT_S = 3.0
PACINGS = ("lockstep", "rate")

PARAMS = [
    Param("version", "pomdp-k1-p0-r0", "key-chest version name", choices=tuple(VERSIONS)),
    Param("set", "", "environment parameter overrides, comma-separated NAME=VALUE (e.g. n_positions=11,chest_pos=10)"),
    Param("policy", "random", "random (uniform), epsilon-optimal (greedy on q*, random with probability epsilon) "
          "or q-learning (tabular, learning after each episode from reward_source)", choices=POLICIES),
    Param("epsilon", 0.2, "exploration of epsilon-optimal and q-learning (the RL benchmark's q-learning: 0.1)", 0.0, 1.0),
    Param("reward_source", "redistributed", "what q-learning learns from: the node's redistributed rewards "
          "(+ the residual at the last step) or the environment's delayed reward", choices=REWARD_SOURCES),
    Param("episodes", 0, "episodes to run; 0 = forever", 0, 10**12),
    Param("pacing", "lockstep", "lockstep (wait for each reward) or rate (rate_hz steps per second)", choices=PACINGS),
    Param("rate_hz", 200.0, "steps per second with pacing rate", 0.1, 100_000.0),
    Param("reward_timeout_s", 10.0, "lockstep: give up waiting for a reward after this long", 0.001, 3600.0),
    Param("match_timeout_s", 120.0, "wait at most this long for the redistributor to match before starting", 0.1, 3600.0),
    Param("recorders", 0, "also wait for this many recorders (subscribers beside the redistributor) on every topic", 0, 100),
    Param("score_every", 20, "log the live rr_score every this many episodes", 1, 1_000_000),
    Param("first_episode_id", 0, "id of the first episode (ids then count up)", 0, 2**52),
    Param("seed", 0, "seed of the policy, key losses and random features", 0, 2**62),
    Param("summary_file", "", "write the final summary as JSON here; '' = none"),
    Param("state_action_topic", STATE_ACTION.name, "output: [episode_id, step, o_t ++ one_hot(a_t)]"),
    Param("episode_return_topic", EPISODE_RETURN.name, f"output: {EPISODE_RETURN.packing}"),
    Param("true_state_topic", TRUE_STATE.name, f"output: {TRUE_STATE.packing}"),
    Param("config_topic", CONFIG.name, "output (transient-local, once): the environment as JSON, for recordings"),
    Param("reward_topic", REWARD.name, "input: the node's Float32 rewards"),
    Param("indexed_topic", INDEXED.name, f"input: {INDEXED.packing}"),
    Param("diagnostics_topic", DIAGNOSTICS.name, "input: the node's diagnostics (memory size for the log)"),
]


@dataclass
class EpisodeRecord:
    """What the simulator knows of one episode, and what the node answered."""

    actions: np.ndarray  # (T,)
    pos: np.ndarray
    keys: np.ndarray
    opened: np.ndarray
    g_hat: np.ndarray  # (T,) filled from the indexed topic
    g_hat_alt: np.ndarray
    rewards: list[float] = field(default_factory=list)
    received: int = 0
    ret: float = 0.0
    residual: float = float("nan")
    step_rewards: np.ndarray | None = None  # (T,) the node's rewards by step, for q-learning


class KeyChestSim(Node):
    """See the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("keychest_sim", **kwargs)
        try:
            p = declare_all(self, PARAMS)
            overrides = dict(parse_override(t) for t in p["set"].split(",") if t.strip())
            self.cfg = make_config(p["version"], **overrides)
        except ValueError:
            self.destroy_node()
            raise
        self.p = p
        self.rng = np.random.default_rng(p["seed"])
        self.q = q_star(self.cfg)
        self.q_learnt: dict = {}  # q-learning's table, state -> (2,) values
        self.eval_rng = np.random.default_rng(derive_seed("keychest-sim-greedy", p["seed"]))
        self.successes: list[float] = []  # q-learning: per episode learnt, chest opened
        self.success_windows: list[float] = []  # per score_every episodes: of the episodes run
        self.greedy_windows: list[float] = []  # and of greedy rollouts
        self.unlearnt = 0  # episodes q-learning could not learn from (a reward missing)
        self.sa_pub = self.create_publisher(Float64MultiArray, p["state_action_topic"], qos.of(STATE_ACTION))
        self.ret_pub = self.create_publisher(Float64MultiArray, p["episode_return_topic"], qos.of(EPISODE_RETURN))
        self.true_pub = self.create_publisher(Float64MultiArray, p["true_state_topic"], qos.of(TRUE_STATE))
        self.config_pub = self.create_publisher(String, p["config_topic"], qos.of(CONFIG))  # transient-local
        self.config_pub.publish(String(data=json.dumps({
            "version": p["version"], "env": self.cfg.to_dict(), "policy": p["policy"], "epsilon": p["epsilon"],
            "seed": p["seed"], **({"reward_source": p["reward_source"]} if p["policy"] == "q-learning" else {}),
        }, sort_keys=True)))
        self.reward_sub = self.create_subscription(Float32, p["reward_topic"], self.on_reward, qos.of(REWARD))
        self.indexed_sub = self.create_subscription(Float64MultiArray, p["indexed_topic"], self.on_indexed, qos.of(INDEXED))
        self.create_subscription(DiagnosticArray, p["diagnostics_topic"], self.on_diagnostics, qos.of(DIAGNOSTICS))
        self.records: dict[int, EpisodeRecord] = {}
        self.scores: list[float] = []
        self.ceilings: list[float] = []
        self.round_trips: list[float] = []
        self.node_stats: dict[str, str] = {}
        self.steps_sent = self.rewards_received = self.missed = 0
        self.equivalence_error = 0.0
        self.episode_id = p["first_episode_id"] - 1
        self.t = self.cfg.horizon  # no episode running yet
        self.sent_at = 0.0
        self.waiting = False  # lockstep: a reward (or an episode end) is awaited
        self.deadline = 0.0
        self.done = False
        self.finishing_since: float | None = None
        self.started = time.monotonic()
        self.started_run = None
        self._match_timer = self.create_timer(0.05, self._wait_for_match)
        self.create_timer(0.1, self._check_timeout)
        self.get_logger().info(f"{p['version']} ({self.cfg.to_json()}), policy {p['policy']}, pacing {p['pacing']}")

    # ------------------------------------------------------------------ start-up

    def _wait_for_match(self) -> None:
        """Start once the node listens and talks: messages sent before matching are lost."""
        r = self.p["recorders"]
        matched = (
            self.sa_pub.get_subscription_count() > r
            and self.ret_pub.get_subscription_count() > r
            and self.true_pub.get_subscription_count() >= r
            and self.config_pub.get_subscription_count() >= r
            and self.reward_sub.get_publisher_count() > 0
            and self.indexed_sub.get_publisher_count() > 0
            # a recorder of the node's outputs: seen in the graph (their matching is not ours to see)
            and self.count_subscribers(self.p["reward_topic"]) > r
            and self.count_subscribers(self.p["indexed_topic"]) > r
        )
        if not matched:
            if time.monotonic() - self.started > self.p["match_timeout_s"]:
                self.get_logger().error(f"no redistributor matched within {self.p['match_timeout_s']} s; giving up")
                self.done = True
            return
        self._match_timer.cancel()
        self.started_run = time.monotonic()
        self.get_logger().info(f"redistributor matched after {self.started_run - self.started:.2f} s; starting")
        if self.p["pacing"] == "rate":
            self.create_timer(1.0 / self.p["rate_hz"], self._send_step)
        else:
            self._send_step()

    # ------------------------------------------------------------------ episodes

    def _new_episode(self) -> bool:
        if self.p["episodes"] and self.episode_id - self.p["first_episode_id"] + 1 >= self.p["episodes"]:
            return False
        self.episode_id += 1
        self.t = 0
        self.state = initial_state(self.cfg)
        horizon = self.cfg.horizon
        self.records[self.episode_id] = EpisodeRecord(
            actions=np.zeros(horizon, np.int8),
            pos=np.zeros(horizon, np.int16),
            keys=np.zeros(horizon, np.int16),
            opened=np.zeros(horizon, bool),
            g_hat=np.full(horizon, np.nan),
            g_hat_alt=np.full(horizon, np.nan),
            step_rewards=np.full(horizon, np.nan),
        )
        return True

    def _action(self) -> int:
        pos, keys, opened = (int(x) for x in self.state)
        if self.p["policy"] == "q-learning":
            return act(self.q_learnt, (pos, keys, opened), self.p["epsilon"], self.rng)
        if self.p["policy"] == "random":
            return int(self.rng.integers(N_ACTIONS))
        return epsilon_greedy(self.q[pos, keys, opened], self.p["epsilon"], self.rng)

    def _send_step(self) -> None:
        if self.done or (self.p["pacing"] == "lockstep" and self.waiting):
            return
        if self.t >= self.cfg.horizon and not self._new_episode():
            self._finish_when_scored()
            return
        eid, t, rec = self.episode_id, self.t, self.records[self.episode_id]
        pos, keys, opened = self.state
        bits = self.rng.integers(0, 2, size=self.cfg.n_random)
        obs = encode(self.cfg, pos, keys, opened, bits)
        action = self._action()
        rec.actions[t], rec.pos[t], rec.keys[t], rec.opened[t] = action, pos, keys, opened
        self.true_pub.publish(packing.true_state(eid, t, int(pos), int(keys), bool(opened)))
        features = np.concatenate([obs, np.eye(N_ACTIONS)[action]])
        self.waiting, self.deadline = True, time.monotonic() + self.p["reward_timeout_s"]
        self.sent_at = time.perf_counter()
        self.sa_pub.publish(packing.state_action(eid, t, features))
        self.steps_sent += 1
        self.state = transition(self.cfg, *self.state, np.asarray(action), np.asarray(self.rng.random()))
        self.t += 1
        if self.t == self.cfg.horizon:
            rec.ret = float(self.state[2])
            self.ret_pub.publish(packing.episode_return(eid, rec.ret, self.cfg.horizon))
            if self.p["policy"] == "q-learning" and self.p["reward_source"] == "delayed":
                self._learn(rec, np.eye(self.cfg.horizon)[-1] * rec.ret)

    def _check_timeout(self) -> None:
        if self.finishing_since is not None and not self.done:
            self._summarise_when_fresh()
        if self.p["pacing"] == "lockstep" and self.waiting and time.monotonic() > self.deadline:
            self.missed += 1
            self.get_logger().warning(
                f"no answer for episode {self.episode_id} step {self.t - 1} within {self.p['reward_timeout_s']} s"
            )
            self.waiting = False
            self._send_step()

    # ------------------------------------------------------------------ answers

    def on_reward(self, msg: Float32) -> None:
        self.rewards_received += 1
        self.round_trips.append(time.perf_counter() - self.sent_at)
        # Lockstep: the next step goes out now, except after an episode's last
        # step, where the node's episode-end message releases it.
        if self.p["pacing"] == "lockstep" and self.t < self.cfg.horizon:
            self.waiting = False
            self._send_step()

    def on_indexed(self, msg: Float64MultiArray) -> None:
        eid, step, value, g, g_alt = packing.unpack_indexed(msg)
        rec = self.records.get(int(eid))
        if rec is None:
            return
        step = int(step)
        if step < self.cfg.horizon:
            rec.g_hat[step], rec.g_hat_alt[step] = g, g_alt
            rec.step_rewards[step] = value
            rec.rewards.append(value)
            rec.received += 1
            return
        rec.residual = value
        # Return equivalence: the rewards plus the residual must give back G.
        self.equivalence_error = max(self.equivalence_error, abs(sum(rec.rewards) + value - rec.ret))
        self._score(int(eid), rec)
        if self.p["policy"] == "q-learning" and self.p["reward_source"] == "redistributed":
            self._learn(rec, rec.step_rewards + np.eye(self.cfg.horizon)[-1] * value)
        if self.p["pacing"] == "lockstep" and int(eid) == self.episode_id:
            self.waiting = False
            self._send_step()

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if is_redistributor_status(status.name, self.get_namespace()):
                self.node_stats = {kv.key: kv.value for kv in status.values}
        if self.finishing_since is not None and not self.done:
            self._summarise_when_fresh()

    # ------------------------------------------------------------------ scoring

    def _score(self, eid: int, rec: EpisodeRecord) -> None:
        score, ceiling = episode_scores(self.cfg, *(a[None] for a in (
            rec.g_hat, rec.g_hat_alt, rec.actions, rec.pos, rec.keys, rec.opened)))
        self.scores.append(float(score[0]))
        self.ceilings.append(float(ceiling[0]))
        n = len(self.scores)
        if n % self.p["score_every"] == 0:
            k = self.p["score_every"]
            self.get_logger().info(
                f"episode {n:5d}: live rr_score {100 * np.mean(self.scores[-k:]):5.1f} % (last {k}), "
                f"{100 * np.mean(self.scores):5.1f} % (all); ceiling {100 * np.mean(self.ceilings[-k:]):5.1f} %; "
                f"memory {self.node_stats.get('patterns_stored', '?')} patterns, "
                f"model v{self.node_stats.get('model_version', '?')}"
            )

    # ------------------------------------------------------------------ q-learning

    def _learn(self, rec: EpisodeRecord, rewards: np.ndarray) -> None:
        """Q-learn the ended episode ``rec`` with ``rewards`` (T,), then log the success rates per window."""
        if np.isnan(rewards).any():
            self.unlearnt += 1
            self.get_logger().warning(f"an episode with {int(np.isnan(rewards).sum())} rewards missing: not learnt")
            return
        states = [(int(p), int(k), int(o)) for p, k, o in zip(rec.pos, rec.keys, rec.opened)]
        horizon = self.cfg.horizon
        learn_episode(self.q_learnt, [
            (states[t], int(rec.actions[t]), float(rewards[t]), states[min(t + 1, horizon - 1)], t == horizon - 1)
            for t in range(horizon)
        ], gamma=GAMMA)
        self.successes.append(float(rec.ret > 0))
        k = self.p["score_every"]
        if len(self.successes) % k == 0:
            self.success_windows.append(float(np.mean(self.successes[-k:])))
            self.greedy_windows.append(greedy_success(self.q_learnt, self.cfg, GREEDY_ROLLOUTS, self.eval_rng))
            self.get_logger().info(
                f"episode {len(self.successes):5d}: q-learning on {self.p['reward_source']} reward: success "
                f"{100 * self.success_windows[-1]:5.1f} % (last {k}, epsilon {self.p['epsilon']}), greedy "
                f"{100 * self.greedy_windows[-1]:5.1f} % ({GREEDY_ROLLOUTS} rollouts)"
            )

    def _finish_when_scored(self) -> None:
        pending = [e for e, r in self.records.items() if np.isnan(r.residual)]
        in_flight = time.monotonic() - self.deadline < 0  # deadline = last send + reward_timeout_s
        if pending and self.p["pacing"] == "rate" and in_flight:
            return  # the timer comes back; the last answers are still in flight
        if self.finishing_since is None:
            self.finishing_since = time.monotonic()
        self._summarise_when_fresh()

    def _summarise_when_fresh(self) -> None:
        """Summarise once the node's diagnostics count every episode (they come at
        their own period), or after :data:`FRESH_DIAGNOSTICS_WAIT_S`."""
        fresh = int(self.node_stats.get("episodes", -1)) >= len(self.scores)
        if fresh or time.monotonic() - self.finishing_since > FRESH_DIAGNOSTICS_WAIT_S:
            self.summary()
            self.done = True

    def summary(self) -> dict:
        k = self.p["score_every"]
        rt = np.asarray(self.round_trips) * 1e3
        summary = {
            "episodes": len(self.scores),
            "steps_sent": self.steps_sent,
            "rewards_received": self.rewards_received,
            "missed": self.missed,
            "return_equivalence_error": self.equivalence_error,
            "rr_score_last": float(np.mean(self.scores[-k:])) if self.scores else float("nan"),
            "rr_score_all": float(np.mean(self.scores)) if self.scores else float("nan"),
            "ceiling": float(np.mean(self.ceilings)) if self.ceilings else float("nan"),
            "round_trip_p50_ms": float(np.percentile(rt, 50)) if rt.size else float("nan"),
            "round_trip_p99_ms": float(np.percentile(rt, 99)) if rt.size else float("nan"),
            "wall_s": time.monotonic() - (self.started_run or self.started),
            "node": self.node_stats,
        }
        if self.p["policy"] == "q-learning":
            summary.update(reward_source=self.p["reward_source"], success_windows=self.success_windows,
                           greedy_windows=self.greedy_windows, unlearnt=self.unlearnt)
        self.get_logger().info(
            f"done: {summary['episodes']} episodes, {self.steps_sent} steps, {self.rewards_received} rewards "
            f"({self.missed} missed) in {summary['wall_s']:.1f} s; final live rr_score "
            f"{100 * summary['rr_score_last']:.1f} % (last {k}) vs ceiling {100 * summary['ceiling']:.1f} %; "
            f"memory {self.node_stats.get('patterns_stored', '?')} patterns in "
            f"{self.node_stats.get('episodes_stored', '?')} episodes; step compute p50/p99 "
            f"{self.node_stats.get('step_latency_p50_ms', '?')}/{self.node_stats.get('step_latency_p99_ms', '?')} ms; "
            f"publish->reward p50/p99 {summary['round_trip_p50_ms']:.2f}/{summary['round_trip_p99_ms']:.2f} ms"
        )
        if self.p["summary_file"]:
            write_json(self.p["summary_file"], summary)
        return summary


def main(args=None) -> int:
    return run_node(KeyChestSim, "keychest_sim", args, done=lambda node: node.done)[0]


if __name__ == "__main__":
    sys.exit(main())

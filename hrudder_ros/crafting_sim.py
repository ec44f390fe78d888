"""The crafting simulator node ``crafting_sim``: drives the redistributor with
demonstrations of the ObtainDiamond crafting chain and measures live where
its rewards land.

    python -m hrudder_ros.crafting_sim --ros-args -p episodes:=20 -p seed:=0
    python -m hrudder_ros.node --ros-args -p action_slice:=[16,33] -p n_actions:=17 -p method:=hopfield:reset-max:mlp

Each episode is one demonstration of the scripted demonstrator
(:func:`hrudder_core.envs.crafting_demos.demonstrate`, drawn from ``seed``);
per step it publishes ``state_action`` ``[episode_id, step, o_t ++
one_hot(a_t, n_actions)]`` (inventory, distractors, then the action: the
node's ``action_slice`` is ``[n_features, n_features + n_actions]``), after
the last step ``episode_return`` ``[episode_id, G, L]`` with the episode's own
length ``L`` (the diamond ends an episode early).  Pacing is lockstep: a step
waits for its reward (at most ``reward_timeout_s``), the next episode for the
node's episode-end message.  The first acquisitions stay here (the node never
sees them): at the end the node's rewards are measured as the offline table
measures them (:func:`hrudder_core.evaluation.crafting.measure`: the share
of positive reward within ``±window`` steps of a first acquisition of the
chain's items in successful episodes, against the share of such steps) and
written, with the message counts, to the log and ``summary_file``.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float32, Float64MultiArray

from hrudder_core.envs.crafting import CraftingConfig, parse_override
from hrudder_core.envs.crafting_demos import Demonstrations, DemonstratorConfig, demonstrate
from hrudder_core.evaluation.crafting import measure
from hrudder_core.files import write_json
from hrudder_core.topics import EPISODE_RETURN, INDEXED, REWARD, STATE_ACTION
from hrudder_ros import packing, qos
from hrudder_ros.params import Param, declare_all
from hrudder_ros.spin import run_node

_DEMO = DemonstratorConfig()
PARAMS = [
    Param("set", "", "crafting environment overrides, comma-separated NAME=VALUE (e.g. max_steps=200)"),
    Param("p_mistake", _DEMO.p_mistake, "demonstrator: a random craft or smelt per step", 0.0, 1.0),
    Param("p_distraction", _DEMO.p_distraction, "demonstrator: a no-op or dirt per step", 0.0, 1.0),
    Param("p_give_up", _DEMO.p_give_up, "demonstrator: giving up for good per step", 0.0, 1.0),
    Param("episodes", 10, "demonstrations to run", 1, 10**9),
    Param("first_episode_id", 0, "id of the first episode (ids then count up)", 0, 2**52),
    Param("seed", 0, "seed of the demonstrations", 0, 2**62),
    Param("window", 1, "steps either side of a first acquisition that count as near it", 0, 1000),
    Param("reward_timeout_s", 10.0, "give up waiting for a reward after this long", 0.001, 3600.0),
    Param("match_timeout_s", 120.0, "wait at most this long for the redistributor to match", 0.1, 3600.0),
    Param("summary_file", "", "write the final summary as JSON here; '' = none"),
    Param("state_action_topic", STATE_ACTION.name, "output: [episode_id, step, o_t ++ one_hot(a_t)]"),
    Param("episode_return_topic", EPISODE_RETURN.name, f"output: {EPISODE_RETURN.packing}"),
    Param("reward_topic", REWARD.name, "input: the node's Float32 rewards"),
    Param("indexed_topic", INDEXED.name, f"input: {INDEXED.packing}"),
]


class CraftingSim(Node):
    """See the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("crafting_sim", **kwargs)
        try:
            p = declare_all(self, PARAMS)
            self.cfg = CraftingConfig(**dict(parse_override(t) for t in p["set"].split(",") if t.strip()))
            self.demo = DemonstratorConfig(p["p_mistake"], p["p_distraction"], p["p_give_up"])
        except ValueError:
            self.destroy_node()
            raise
        self.p = p
        self.rng = np.random.default_rng(p["seed"])
        self.eye = np.eye(self.cfg.n_actions)
        self.sa_pub = self.create_publisher(Float64MultiArray, p["state_action_topic"], qos.of(STATE_ACTION))
        self.ret_pub = self.create_publisher(Float64MultiArray, p["episode_return_topic"], qos.of(EPISODE_RETURN))
        self.reward_sub = self.create_subscription(Float32, p["reward_topic"], self.on_reward, qos.of(REWARD))
        self.indexed_sub = self.create_subscription(Float64MultiArray, p["indexed_topic"], self.on_indexed, qos.of(INDEXED))
        self.records: list[Demonstrations] = []
        self.g: list[np.ndarray] = []
        self.r: list[np.ndarray] = []
        self.steps_sent = self.rewards_received = self.missed = 0
        self.equivalence_error = 0.0
        self.t = 0
        self.waiting = False
        self.deadline = 0.0
        self.done = False
        self.started = time.monotonic()
        self._match_timer = self.create_timer(0.05, self._wait_for_match)
        self.create_timer(0.1, self._check_timeout)
        self.get_logger().info(f"crafting {self.cfg.to_json()}, demonstrator {self.demo.to_dict()}")

    @property
    def episode_id(self) -> int:
        return self.p["first_episode_id"] + len(self.records) - 1

    def _wait_for_match(self) -> None:
        matched = (self.sa_pub.get_subscription_count() > 0 and self.ret_pub.get_subscription_count() > 0
                   and self.reward_sub.get_publisher_count() > 0 and self.indexed_sub.get_publisher_count() > 0)  # fmt: skip
        if not matched:
            if time.monotonic() - self.started > self.p["match_timeout_s"]:
                self.get_logger().error(f"no redistributor matched within {self.p['match_timeout_s']} s; giving up")
                self.done = True
            return
        self._match_timer.cancel()
        self._new_episode()

    def _new_episode(self) -> None:
        if len(self.records) >= self.p["episodes"]:
            self.summary()
            self.done = True
            return
        record = demonstrate(self.cfg, self.demo, self.rng)
        self.records.append(record)
        self.g.append(np.full(record.horizon, np.nan))
        self.r.append(np.full(record.horizon, np.nan))
        self.t = 0
        self._send_step()

    def _send_step(self) -> None:
        record, t = self.records[-1], self.t
        features = np.concatenate([record.obs[0, t], self.eye[record.actions[0, t]]])
        self.waiting, self.deadline = True, time.monotonic() + self.p["reward_timeout_s"]
        self.sa_pub.publish(packing.state_action(self.episode_id, t, features))
        self.steps_sent += 1
        self.t += 1
        if self.t == record.lengths[0]:
            self.ret_pub.publish(packing.episode_return(self.episode_id, float(record.returns[0]), self.t))

    def _check_timeout(self) -> None:
        if self.waiting and not self.done and time.monotonic() > self.deadline:
            self.missed += 1
            self.get_logger().warning(f"no answer for episode {self.episode_id} step {self.t - 1}")
            self.waiting = False
            self._advance()

    def _advance(self) -> None:
        if self.t < self.records[-1].lengths[0]:
            self._send_step()
        else:
            self._new_episode()

    def on_reward(self, msg: Float32) -> None:
        self.rewards_received += 1
        if self.records and self.t < self.records[-1].lengths[0]:  # after the last step the end message releases
            self.waiting = False
            self._send_step()

    def on_indexed(self, msg: Float64MultiArray) -> None:
        eid, step, value, g, _ = packing.unpack_indexed(msg)
        index = int(eid) - self.p["first_episode_id"]
        if not 0 <= index < len(self.records):
            return
        record, step = self.records[index], int(step)
        if step < record.lengths[0]:
            self.g[index][step], self.r[index][step] = g, value
            return
        # The episode-end message: rewards plus residual give back the return.
        self.equivalence_error = max(self.equivalence_error, abs(np.nansum(self.r[index]) + value - record.returns[0]))
        if index == len(self.records) - 1 and not self.done:
            self.waiting = False
            self._new_episode()

    def summary(self) -> dict:
        demos = Demonstrations.concatenate(self.records)
        won = int((demos.returns > 0.5).sum())
        measured = measure(np.stack(self.g), np.stack(self.r), demos, self.p["window"]) if 0 < won < len(demos) else {}
        summary = {
            "episodes": len(demos), "successes": won, "steps_sent": self.steps_sent,
            "rewards_received": self.rewards_received, "missed": self.missed,
            "return_equivalence_error": float(self.equivalence_error), "wall_s": time.monotonic() - self.started,
            **measured,
        }  # fmt: skip
        self.get_logger().info(f"done: {json.dumps(summary, sort_keys=True)}")
        if self.p["summary_file"]:
            write_json(self.p["summary_file"], summary)
        return summary


def main(args=None) -> int:
    return run_node(CraftingSim, "crafting_sim", args, done=lambda node: node.done)[0]


if __name__ == "__main__":
    sys.exit(main())

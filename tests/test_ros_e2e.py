"""Two processes, the real middleware: the simulator drives the node; and a
node killed with SIGKILL mid-run comes back from its state file."""

import json
import re
import signal
import subprocess
import time

import pytest

pytest.importorskip("rclpy")

from hrudder_core.envs import make_config  # noqa: E402
from hrudder_core.online import checkpoint  # noqa: E402
from hrudder_core.train import main as train_main  # noqa: E402
from hrudder_ros.processes import ros_env, start, stop  # noqa: E402

#: The action one-hot closes the simulator's default version's pattern u_t = o_t ++ one_hot(a_t).
K = make_config("pomdp-k1-p0-r0").pattern_dim
NODE_PARAMS = {"action_slice": [K - 2, K], "n_actions": 2, "method": "hopfield:max:none", "retrain_every": 0}


@pytest.fixture
def env(ros_domain, tmp_path):
    return ros_env(ros_domain, tmp_path / "log")


def run_sim(procs, env, tmp_path, name, **params):
    summary = tmp_path / f"{name}.json"
    sim = start("hrudder_ros.keychest_sim", {"summary_file": str(summary), **params}, env)
    procs.append(sim)
    assert sim.wait(timeout=300) == 0
    return json.loads(summary.read_text())


def test_simulator_and_node_processes(procs, env, tmp_path):
    """Exactly one reward per step, return equivalence, and a live rr_score
    well above 50 with a memory warm-started from an offline checkpoint."""
    model = tmp_path / "model.safetensors"
    assert train_main(["--method", "hopfield:max:none", "--train-size", "32", "--with-memory", "--out", str(model)]) == 0
    procs.append(start("hrudder_ros.node", {**NODE_PARAMS, "checkpoint": str(model)}, env))
    s = run_sim(procs, env, tmp_path, "sim", episodes=40, score_every=10, seed=3)
    assert s["episodes"] == 40 and s["missed"] == 0
    assert s["rewards_received"] == s["steps_sent"] == 40 * 32
    assert s["return_equivalence_error"] < 1e-6
    assert s["rr_score_all"] > 0.65, s


def test_rate_pacing_and_epsilon_optimal_policy(procs, env, tmp_path):
    """A fixed-rate stream (no waiting for rewards) on another version still
    gets exactly one reward per step; the near-optimal agent opens the chest."""
    k = make_config("mdp-k1-p0-r0").pattern_dim
    procs.append(start("hrudder_ros.node", {**NODE_PARAMS, "action_slice": [k - 2, k], "feature_dim": k}, env))
    s = run_sim(
        procs, env, tmp_path, "rate", version="mdp-k1-p0-r0", policy="epsilon-optimal", epsilon=0.1,
        pacing="rate", rate_hz=300.0, episodes=6, seed=6,
    )
    assert s["episodes"] == 6 and s["rewards_received"] == s["steps_sent"] == 6 * 32
    assert s["return_equivalence_error"] < 1e-6


def test_sigkill_then_restart_keeps_the_saved_episodes(procs, env, tmp_path):
    state = tmp_path / "state.safetensors"
    params = {**NODE_PARAMS, "state_file": str(state), "save_every": 1}
    node = start("hrudder_ros.node", params, env)
    procs.append(node)
    sim = start("hrudder_ros.keychest_sim", {"episodes": 0, "seed": 4}, env)  # runs until stopped
    procs.append(sim)
    deadline = time.monotonic() + 240
    while not (state.exists() and len(checkpoint.load(state).episodes) >= 5):
        assert time.monotonic() < deadline, "the node saved no state"
        time.sleep(0.2)
    node.send_signal(signal.SIGKILL)  # mid-run: the simulator is still sending
    node.wait(timeout=30)
    stop(sim)
    survivors = [e.episode_id for e in checkpoint.load(state).episodes]
    # Completed episodes survive, in order, from the first on; the one in flight is lost.
    assert survivors == list(range(len(survivors))) and len(survivors) >= 5

    log = tmp_path / "restart.log"
    with open(log, "w") as out:
        again = start("hrudder_ros.node", params, env, stdout=out, stderr=subprocess.STDOUT)
        procs.append(again)
        s = run_sim(procs, env, tmp_path, "after", episodes=3, first_episode_id=1000, seed=5)
        assert s["missed"] == 0 and s["rewards_received"] == 3 * 32
        assert stop(again) == 0
    text = log.read_text()
    assert re.search(rf"{len(survivors)} episodes \(\d+ patterns\) in memory", text), text
    after = [e.episode_id for e in checkpoint.load(state).episodes]
    assert after == survivors + [1000, 1001, 1002]


def test_q_learning_simulator_learns_from_the_redistributed_reward(procs, env, tmp_path):
    """The demo's learner over DDS: tabular Q-learning on the node's rewards (+ the residual)
    opens the chest more often while acting in its last window of episodes than in its first, and
    its greedy policy ends at >= 90 % and no worse than after the first window (on an idle machine
    the node keeps up and the greedy policy can already be perfect after 25 episodes)."""
    k = make_config("mdp-k1-p0-r0").pattern_dim
    procs.append(start("hrudder_ros.node", {"feature_dim": k, "action_slice": [k - 2, k], "n_actions": 2,
                                            "retrain_every": 0}, env))  # fmt: skip
    s = run_sim(procs, env, tmp_path, "learner", version="mdp-k1-p0-r0", policy="q-learning",
                reward_source="redistributed", epsilon=0.1, episodes=100, score_every=25, seed=1)  # fmt: skip
    assert s["reward_source"] == "redistributed" and s["unlearnt"] == 0 and s["missed"] == 0
    assert s["return_equivalence_error"] < 1e-6
    assert len(s["greedy_windows"]) == len(s["success_windows"]) == 4
    assert s["greedy_windows"][-1] >= max(0.9, s["greedy_windows"][0]), s
    assert s["success_windows"][-1] > s["success_windows"][0], s

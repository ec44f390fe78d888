"""The crafting chain through the unchanged node, two processes over DDS: the
crafting simulator streams demonstrations (inventory ++ action one-hot), the
redistributor answers every step, and the rewards it gave measure exactly as
the same redistributor fed the same demonstrations in this process."""

import json

import numpy as np
import pytest

pytest.importorskip("rclpy")

from hrudder_core.envs.crafting_demos import Demonstrations, demonstrate  # noqa: E402
from hrudder_core.evaluation.crafting import Arm, Protocol, fit, measure, to_checkpoint, training_set  # noqa: E402
from hrudder_core.online import OnlineConfig, OnlineRedistributor, checkpoint  # noqa: E402
from hrudder_ros.processes import ros_env, start  # noqa: E402


def test_crafting_simulator_drives_the_node(procs, ros_domain, tmp_path):
    protocol = Protocol()
    env = protocol.env
    train = training_set(protocol, 20, seed=0)
    model = fit(Arm("hopfield:max:none", 20), env, [train], [0])[0]
    path = tmp_path / "crafting.safetensors"
    checkpoint.save(path, to_checkpoint(model, train, env))
    ros = ros_env(ros_domain, tmp_path / "log")
    node_params = {"checkpoint": str(path), "method": "hopfield:max:none", "retrain_every": 0,
                   "action_slice": [env.n_features, env.pattern_dim], "n_actions": env.n_actions}  # fmt: skip
    procs.append(start("hrudder_ros.node", node_params, ros))
    summary = tmp_path / "sim.json"
    sim = start("hrudder_ros.crafting_sim", {"episodes": 6, "seed": 5, "summary_file": str(summary)}, ros)
    procs.append(sim)
    assert sim.wait(timeout=300) == 0
    s = json.loads(summary.read_text())

    rng = np.random.default_rng(5)  # the simulator's demonstrations, drawn again
    demos = Demonstrations.concatenate([demonstrate(env, protocol.demonstrator, rng) for _ in range(6)])
    assert s["episodes"] == 6 and s["missed"] == 0
    assert s["rewards_received"] == s["steps_sent"] == int(demos.lengths.sum())
    assert s["return_equivalence_error"] < 1e-6
    assert 0 < s["successes"] < 6, s  # seed 5 draws both kinds
    g, r = replay(path, demos, env, node_params)
    offline = measure(g, r, demos, 1)
    for name in ("reward_share", "step_share", "consume_mean", "g_last_success", "g_last_failure"):
        assert s[name] == pytest.approx(offline[name], abs=1e-9), name


def replay(path, demos, env, node_params):
    """The node's computation in this process: a redistributor from the same checkpoint and
    parameters, fed the same steps and returns (its memory grows with every episode, as the node's)."""
    config = OnlineConfig(method=node_params["method"], action_slice=tuple(node_params["action_slice"]),
                          n_actions=env.n_actions, background=False)  # fmt: skip
    online = OnlineRedistributor(config, checkpoint.load(path))
    u = demos.patterns(env.n_actions)
    g, r = np.full(demos.actions.shape, np.nan), np.full(demos.actions.shape, np.nan)
    for e, length in enumerate(demos.lengths):
        for t in range(length):
            step = online.step(e, t, u[e, t].astype(np.float64))
            r[e, t], g[e, t] = step.reward, step.g_hat
        online.end_episode(e, float(demos.returns[e]), int(length))
    return g, r

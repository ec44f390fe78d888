"""bench/rl_speedup.py end to end on a small budget: runs, the table, and the learning figure; the wrapped
env under stable-baselines3's DQN."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from gymnasium.wrappers import RecordEpisodeStatistics

from hrudder_core.agents import act, epsilon_greedy
from hrudder_core.envs import make_config
from hrudder_core.envs.keychest import KeyChestEnv
from hrudder_core.plot import main as plot_main
from hrudder_core.wrappers import RewardRedistribution

BENCH = Path(__file__).resolve().parents[1] / "bench" / "rl_speedup.py"


def bench(*args: str) -> str:
    return subprocess.run([sys.executable, str(BENCH), *args], check=True, capture_output=True, text=True).stdout


def test_epsilon_greedy_is_greedy_explores_and_breaks_ties_at_random():
    rng = np.random.default_rng(0)
    assert {epsilon_greedy(np.array([0.2, 0.7]), 0.0, rng) for _ in range(50)} == {1}
    assert {epsilon_greedy(np.array([0.5, 0.5]), 0.0, rng) for _ in range(50)} == {0, 1}
    assert {epsilon_greedy(None, 0.0, rng) for _ in range(50)} == {0, 1}
    explored = [epsilon_greedy(np.array([0.9, 0.1]), 0.5, rng) for _ in range(2000)]
    assert abs(np.mean(explored) - 0.25) < 0.05  # half the steps explore, half of those pick action 1
    # the tabular learner's act is the same rule on q[s], draw for draw
    q = {(3, 0, 0): np.array([0.1, 0.4])}
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    assert [act(q, (3, 0, 0), 0.3, a) for _ in range(100)] == [
        epsilon_greedy(q[(3, 0, 0)], 0.3, b) for _ in range(100)
    ]


def test_runs_resume_tabulate_and_plot(tmp_path):
    out = tmp_path / "runs.jsonl"
    common = ["--tasks", "mdp", "--seeds", "0-1", "--budget", "20", "--out", str(out)]
    bench("run", "--rewards", "delayed", "uniform", "hopfield", "--retrain-every", "5", "--online", "train_updates=5",
          *common)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert sorted((r["reward"], r["seed"]) for r in rows) == sorted(
        (w, s) for w in ("delayed", "uniform", "hopfield") for s in (0, 1))
    hopfield = [r for r in rows if r["reward"] == "hopfield"]
    assert all(r["model_version"] >= 1 and r["options"]["train_updates"] == 5 for r in hopfield)
    assert all(len(r["greedy_success"]) == r["stopped_at"] // 5 for r in rows)
    bench("run", "--rewards", "delayed", *common)  # resumed: nothing new
    assert len(out.read_text().splitlines()) == 6
    table = bench("table", "--out", str(out))
    assert table.count("| mdp (5.5 %) |") == 3 and "| hopfield | 2 |" in table
    figure = tmp_path / "rl.png"
    assert plot_main(["learning", str(out), "--task", "mdp", "--out", str(figure)]) == 0 and figure.stat().st_size > 0


def test_a_wrapped_env_trains_with_stable_baselines3():
    sb3 = pytest.importorskip("stable_baselines3")
    cfg = make_config("mdp-k1-p0-r0")
    inner = RecordEpisodeStatistics(KeyChestEnv(cfg))  # the environment's own (delayed) returns
    env = RewardRedistribution(inner, retrain_every=4, train_updates=5, background=False)
    model = sb3.DQN("MlpPolicy", env, learning_starts=64, seed=0, device="cpu")
    model.learn(total_timesteps=12 * cfg.horizon)
    assert model.num_timesteps == 12 * cfg.horizon and env.redistributor.model_version >= 1
    paid = model.replay_buffer.rewards[: 12 * cfg.horizon, 0].reshape(12, cfg.horizon)
    np.testing.assert_allclose(paid.sum(1), list(inner.return_queue)[-12:], atol=1e-5)  # what DQN learnt sums to G


def test_the_bench_runs_dqn_and_refuses_it_the_hindsight_reward(tmp_path):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "dqn.jsonl"
    bench("run", "--agent", "dqn", "--tasks", "mdp", "--rewards", "delayed", "ircr", "--seeds", "0", "--budget", "10",
          "--out", str(out))
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["agent"], r["reward"], len(r["returns"]), len(r["greedy_success"])) for r in rows] == [
        ("dqn", "delayed", 10, 2), ("dqn", "ircr", 10, 2)]
    assert "| mdp (5.5 %) | dqn: ircr | 1 |" in bench("table", "--out", str(out))
    refused = subprocess.run([sys.executable, str(BENCH), "run", "--agent", "dqn", "--rewards", "uniform"],
                             capture_output=True, text=True)
    assert refused.returncode == 2 and "hindsight" in refused.stderr

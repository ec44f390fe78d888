"""The uniform (IRCR) redistribution: its formula against a brute-force count over the
stored episodes, online = offline, a retrain and a checkpoint change nothing, the wrapper."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from hrudder_core.envs import make_config
from hrudder_core.envs.keychest import KeyChestEnv
from hrudder_core.models import build_redistributor
from hrudder_core.online import OnlineConfig, OnlineRedistributor
from hrudder_core.online.checkpoint import load
from hrudder_core.wrappers import RewardRedistribution

K, SLICE = 6, (4, 6)


def random_episodes(n: int, seed: int = 0, lengths=(3, 6)) -> list[tuple[np.ndarray, float]]:
    """``n`` episodes of one-hot observations (4) and actions (2), lengths in ``lengths``, returns 0 or 1."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        u = np.zeros((int(rng.integers(*lengths)), K), np.float32)
        u[np.arange(len(u)), rng.integers(4, size=len(u))] = 1
        u[np.arange(len(u)), 4 + rng.integers(2, size=len(u))] = 1
        out.append((u, float(rng.integers(2))))
    return out


def brute_force(stored: list[tuple[np.ndarray, float]], v: np.ndarray) -> float:
    """``r_g(v)``: the mean ``G / T`` over stored steps equal to ``v``, else ``Σ G / Σ T``."""
    credits = [g / len(u) for u, g in stored for row in u if np.array_equal(row, v)]
    if credits:
        return float(np.mean(credits))
    steps = sum(len(u) for u, _ in stored)
    return sum(g for _, g in stored) / steps if steps else 0.0


def flip(v: np.ndarray) -> np.ndarray:
    alt = v.copy()
    alt[SLICE[0] :] = alt[SLICE[0] :][::-1]
    return alt


def online(method: str = "uniform:none", **options) -> OnlineRedistributor:
    config = {"method": method, "background": False, "action_slice": SLICE, "n_actions": 2, **options}
    return OnlineRedistributor(OnlineConfig(**config))


def play(r: OnlineRedistributor, eid: int, u: np.ndarray, g: float | None):
    """One episode's steps (and its end when ``g`` is given): the step results, the end."""
    steps = [r.step(eid, t, u[t]) for t in range(len(u))]
    return steps, (None if g is None else r.end_episode(eid, g))


def test_each_reward_is_the_mean_credit_of_past_episodes_and_the_residual_makes_the_return():
    r, stored = online(), []
    for eid, (u, g) in enumerate(random_episodes(30)):
        steps, end = play(r, eid, u, g)
        for t, s in enumerate(steps):
            assert s.reward == pytest.approx(brute_force(stored, u[t]), abs=1e-6)
            g_prev = sum(x.reward for x in steps[:t])
            assert s.g_hat_alt == pytest.approx(g_prev + brute_force(stored, flip(u[t])), abs=1e-6)
        assert sum(s.reward for s in steps) + end.residual == pytest.approx(g, abs=1e-9)
        stored.append((u, g))
    assert len({round(s.reward, 6) for s in steps}) > 1  # the memory tells the patterns apart


@pytest.mark.parametrize("method", ["uniform:none", "uniform:max"])
def test_online_rewards_equal_the_offline_prediction(method):
    memory = random_episodes(12, seed=1, lengths=(5, 6))
    query = random_episodes(3, seed=2, lengths=(5, 6))
    offline = build_redistributor(method, K, torch.Generator())
    offline.remember(torch.from_numpy(np.stack([u for u, _ in memory])), torch.tensor([g for _, g in memory]))
    u = torch.from_numpy(np.stack([u for u, _ in query]))
    g, g_alt = offline.predict_patterns(u, torch.from_numpy(np.stack([[flip(x) for x in e] for e, _ in query])), None)
    r = online(method)
    for eid, (x, ret) in enumerate(memory):
        play(r, eid, x, ret)
    for i, (x, _) in enumerate(query):
        steps, _ = play(r, 100 + i, x, None)
        np.testing.assert_allclose([s.g_hat for s in steps], g[i].numpy(), atol=1e-6)
        np.testing.assert_allclose([s.g_hat_alt for s in steps], g_alt[i].numpy(), atol=1e-6)


def test_a_retrain_and_a_checkpoint_change_no_reward(tmp_path):
    episodes = random_episodes(16, seed=3, lengths=(6, 7))
    u = episodes[0][0]
    frozen, retrained = online("uniform:max"), online("uniform:max", retrain_every=1)
    for r in (frozen, retrained):  # an episode in flight, paid already, while others end (and retrain)
        for eid, (x, g) in enumerate(episodes[:10]):
            play(r, eid, x, g)
            if eid == 4:
                head = [r.step(999, t, u[t]) for t in range(3)]
        assert any(s.reward != 0 for s in head)
    assert retrained.model_version >= 4 and frozen.model_version == 0
    frozen.save(tmp_path / "state.pt")
    restored = OnlineRedistributor(frozen.config, load(tmp_path / "state.pt"))
    tails = [[r.step(999, t, u[t]) for t in range(3, len(u))] for r in (frozen, retrained)]
    for other in tails[1:]:
        assert [s.reward for s in other] == pytest.approx([s.reward for s in tails[0]], abs=1e-9)
    for eid, (x, g) in enumerate(episodes[10:], start=10):  # a restored memory pays as the original does
        a, _ = play(frozen, eid, x, g)
        b, _ = play(restored, eid, x, g)
        assert [s.reward for s in a] == [s.reward for s in b]


def test_the_wrapper_runs_it_and_each_episode_sums_to_its_return():
    env = RewardRedistribution(KeyChestEnv(make_config("mdp-k1-p0-r0")), method="uniform:none", background=False)
    check_env(env, skip_render_check=True)
    env.action_space.seed(0)
    totals, early = [], []
    for e in range(40):
        env.reset(seed=e)
        rewards, done = [], False
        while not done:
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            rewards.append(reward)
            done = terminated or truncated
        totals.append((sum(rewards), info["episode_return"]))
        early += rewards[:-1]
    assert all(s == pytest.approx(g, abs=1e-6) for s, g in totals)
    assert any(g > 0 for _, g in totals) and any(r > 0 for r in early)  # successes paid before the end


def test_a_background_retrain_brings_back_a_store_of_the_same_credits():
    episodes = random_episodes(8, seed=4)
    frozen, retrained = online(), online(retrain_every=3, background=True)
    for r in (frozen, retrained):
        for eid, (u, g) in enumerate(episodes):
            play(r, eid, u, g)
            if r is retrained:
                r.wait_for_training()  # lands before the next episode: the same memory either way
    assert retrained.model_version >= 2
    a, b = retrained.store.contents(), frozen.store.contents()
    assert a.keys() == b.keys()
    assert all(a[k][0] == b[k][0] and a[k][1] == pytest.approx(b[k][1], abs=1e-9) for k in a)  # k and Σ G/T

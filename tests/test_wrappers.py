"""The gymnasium wrappers: env checker, return equivalence, vector-env episode ids, episodes of any length."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from hrudder_core.envs import make_config
from hrudder_core.envs.keychest import KeyChestEnv
from hrudder_core.wrappers import RewardRedistribution, StepFeatures, VectorRewardRedistribution

ONLINE = {"background": False, "retrain_every": 10, "train_updates": 20}


def keychest(version: str = "mdp-k1-p0-r0", **overrides) -> KeyChestEnv:
    return KeyChestEnv(make_config(version, **overrides))


def run_episodes(env, n: int, seed: int = 0):
    """``n`` episodes of a random policy: per episode the rewards and the last info."""
    env.action_space.seed(seed)
    out = []
    for e in range(n):
        env.reset(seed=seed + e)
        rewards, done = [], False
        while not done:
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            rewards.append(reward)
            done = terminated or truncated
        out.append((rewards, info))
    return out


@pytest.mark.parametrize("env_id", ["keychest", "FrozenLake-v1"])
def test_the_env_checker_passes(env_id):
    env = keychest() if env_id == "keychest" else gymnasium.make(env_id).unwrapped
    check_env(RewardRedistribution(env, background=False), skip_render_check=True)


def test_rewards_plus_residual_sum_to_the_return_while_the_model_learns():
    env = RewardRedistribution(keychest(), method="hopfield:reset-max:linear", **ONLINE)
    episodes = run_episodes(env, 40)
    for rewards, info in episodes:
        assert sum(rewards) == pytest.approx(info["episode_return"], abs=1e-6)
    assert episodes[-1][1]["model_version"] >= 2  # retrained on the way
    assert any(abs(r) > 1e-6 for rewards, _ in episodes[-10:] for r in rewards[:-1])  # rewards before the end
    # Without the residual the last step is the plain difference; the residual is in info.
    plain = RewardRedistribution(keychest(), method="hopfield:max:none", add_residual=False, background=False)
    for rewards, info in run_episodes(plain, 15):
        assert sum(rewards) + info["residual"] == pytest.approx(info["episode_return"], abs=1e-6)


def test_features_are_one_hots_and_flat_vectors_of_the_spaces():
    f = StepFeatures(spaces.Discrete(3), spaces.Discrete(2))
    assert f(2, 0).tolist() == [0, 0, 1, 1, 0]
    assert f.online_options() == {"feature_dim": 5, "action_slice": (3, 5), "n_actions": 2}
    f = StepFeatures(spaces.Box(-1, 1, (2, 2)), spaces.Discrete(3))
    assert f(np.full((2, 2), 0.5, np.float32), 2).tolist() == [0.5] * 4 + [0, 0, 1]
    f = StepFeatures(spaces.MultiBinary(3), spaces.Discrete(2))
    assert f(np.array([1, 0, 1], np.int8), 1).tolist() == [1, 0, 1, 0, 1]
    with pytest.raises(ValueError, match="Text"):
        StepFeatures(spaces.Text(4), spaces.Discrete(2))
    # The user's own features, and the counterfactual's slice given with them.
    env = RewardRedistribution(keychest(), features=lambda o, a: np.r_[o[:2], a == 0, a == 1],
                               action_slice=(2, 4), n_actions=2, background=False)
    env.reset(seed=0)
    info = env.step(1)[-1]
    assert env.redistributor.pattern_dim == 4 and np.isfinite(info["g_hat_alt"])


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_gives_every_sub_env_episode_its_own_id(mode):
    # Sub-environments of different horizons: their episodes end at different steps.
    fns = [lambda h=h: keychest(horizon=h) for h in (6, 9, 14)]
    # LSTM-RUDDER trains on one return level too (the random agent never opens the chest here).
    envs = VectorRewardRedistribution(SyncVectorEnv(fns, autoreset_mode=mode), method="lstm-rudder:none", **ONLINE)
    envs.reset(seed=0)
    envs.action_space.seed(0)
    steps: dict[int, list[float]] = {}
    returns: dict[int, float] = {}
    for _ in range(80):
        _, rewards, terminated, truncated, info = envs.step(envs.action_space.sample())
        for i, eid in enumerate(info["episode_id"]):
            if eid >= 0:
                steps.setdefault(int(eid), []).append(float(rewards[i]))
                if terminated[i] or truncated[i]:
                    returns[int(eid)] = float(info["env_reward"][i])
    lengths = {eid: len(r) for eid, r in steps.items() if eid in returns}
    assert set(lengths.values()) == {6, 9, 14}
    assert len(returns) == envs.redistributor.episodes_seen >= 10
    for eid in returns:  # delayed reward: the last env reward is the return
        assert sum(steps[eid]) == pytest.approx(returns[eid], abs=1e-6)
    assert envs.redistributor.model_version >= 1  # retrained on episodes of three lengths
    envs.close()


@pytest.mark.parametrize("method", ["hopfield:reset-max:linear", "lstm-rudder:none"])
def test_a_variable_length_task_retrains(method):
    # CartPole under a random policy: episodes of 8 to ~60 steps, return = length.
    env = RewardRedistribution(gymnasium.make("CartPole-v1"), method=method, **ONLINE)
    episodes = run_episodes(env, 25)
    assert len({len(r) for r, _ in episodes}) > 5
    assert episodes[-1][1]["model_version"] == 2
    losses = env.redistributor.redistributor.losses
    assert len(losses) == 20 and np.isfinite(losses).all()
    for rewards, info in episodes:
        assert sum(rewards) == pytest.approx(info["episode_return"], abs=1e-4)

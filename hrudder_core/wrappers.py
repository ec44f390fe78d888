"""Gymnasium wrappers that hand an agent the redistributed reward of an
:class:`hrudder_core.online.OnlineRedistributor` instead of the environment's.

For step ``t`` of an episode the wrapper builds the state-action features
``u_t = [flatten(o_t) ; one_hot(a_t)]`` (``o_t`` the observation the action
was taken in; :class:`StepFeatures`), and the agent receives

    r_t = ĝ_t − ĝ_{t−1}                       (+ G − Σ_t r_t at the last step)

where the return-equivalence residual ``G − Σ_t r_t`` (``G`` the sum of the
environment's rewards) is added to the last step unless
``add_residual=False``: the rewards of an episode then sum to its return
exactly.  ``info`` carries ``env_reward``, ``g_hat``, ``g_hat_alt`` and
``model_version`` on every step, and ``residual`` on the last.  The
episode joins the memory when it terminates or is truncated (an episode cut
short by ``reset`` is dropped), so episodes of any length are learned from.

:class:`VectorRewardRedistribution` does the same for a ``gymnasium.vector``
environment: one redistributor, one episode id per sub-environment episode.

Example:
    >>> from hrudder_core.envs import make_config
    >>> from hrudder_core.envs.keychest import KeyChestEnv
    >>> env = RewardRedistribution(KeyChestEnv(make_config("mdp-k1-p0-r0")), background=False)
    >>> obs, info = env.reset(seed=0)
    >>> rewards, done = [], False
    >>> while not done:
    ...     obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    ...     rewards.append(reward)
    ...     done = terminated or truncated
    >>> [k for k in ("env_reward", "g_hat", "g_hat_alt", "model_version", "residual") if k in info]
    ['env_reward', 'g_hat', 'g_hat_alt', 'model_version', 'residual']
    >>> round(sum(rewards), 6) == info["episode_return"]  # rewards + residual = the return
    True
"""

from __future__ import annotations

from typing import Any, Callable

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from hrudder_core.online import OnlineConfig, OnlineRedistributor

#: Observation and action spaces :class:`StepFeatures` flattens (``Discrete``/``MultiDiscrete`` as one-hots).
SUPPORTED_SPACES = (spaces.Discrete, spaces.MultiDiscrete, spaces.Box, spaces.MultiBinary)
#: ``features(obs, action) -> (K,)`` float array: the user's own state-action features.
FeatureFn = Callable[[Any, Any], np.ndarray]


class StepFeatures:
    """``u_t = [flatten(o_t) ; flatten(a_t)]`` for an environment's spaces, or the user's ``features``.

    ``gymnasium.spaces.flatten`` makes a ``Discrete`` (and each ``MultiDiscrete``
    entry) a one-hot and a ``Box``/``MultiBinary`` a flat float vector; a
    ``Discrete`` action's one-hot is where the counterfactual ``ĝ_t(ā_t)``
    flips it (:meth:`online_options`).  With a user ``features`` function the
    counterfactual needs ``action_slice`` and ``n_actions`` among the online options.

    Example:
        >>> f = StepFeatures(spaces.MultiDiscrete([3, 2]), spaces.Discrete(2))
        >>> f(np.array([2, 0]), 1).tolist(), f.online_options()
        ([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0], {'feature_dim': 7, 'action_slice': (5, 7), 'n_actions': 2})
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space, features: FeatureFn | None = None):
        self.observation_space, self.action_space, self.user = observation_space, action_space, features
        if features is None:
            for role, space in (("observation", observation_space), ("action", action_space)):
                if not isinstance(space, SUPPORTED_SPACES):
                    raise ValueError(
                        f"{role} space {space} is not one of {', '.join(s.__name__ for s in SUPPORTED_SPACES)}: "
                        "give features(obs, action)"
                    )

    def online_options(self) -> dict[str, Any]:
        """``feature_dim`` and, for a ``Discrete`` action, its ``action_slice`` and ``n_actions``."""
        if self.user is not None:
            return {}
        n_obs = spaces.flatdim(self.observation_space)
        options: dict[str, Any] = {"feature_dim": n_obs + spaces.flatdim(self.action_space)}
        if isinstance(self.action_space, spaces.Discrete) and self.action_space.n >= 2:
            options.update(action_slice=(n_obs, n_obs + int(self.action_space.n)), n_actions=int(self.action_space.n))
        return options

    def __call__(self, obs: Any, action: Any) -> np.ndarray:
        """The features of taking ``action`` in ``obs``.

        Shape:
            out: ``(K,)`` float32.
        """
        if self.user is not None:
            return np.asarray(self.user(obs, action), dtype=np.float32)
        o = spaces.flatten(self.observation_space, obs)
        a = spaces.flatten(self.action_space, action)
        return np.concatenate([np.ravel(o), np.ravel(a)]).astype(np.float32)


def make_redistributor(features: StepFeatures, online_options: dict[str, Any]) -> OnlineRedistributor:
    """An :class:`OnlineRedistributor` configured from the features' options, then the user's."""
    return OnlineRedistributor(OnlineConfig.from_mapping({**features.online_options(), **online_options}))


class _Episodes:
    """The episodes in flight of one redistributor: per slot (sub-environment) its id, step,
    observation and return so far, and the step of one arriving transition."""

    def __init__(self, redistributor: OnlineRedistributor, features: StepFeatures, add_residual: bool, n: int):
        self.redistributor, self.features, self.add_residual = redistributor, features, add_residual
        self.ids = np.full(n, -1, dtype=np.int64)
        self.t = np.zeros(n, dtype=np.int64)
        self.ret = np.zeros(n)
        self.obs: list[Any] = [None] * n
        self.next_id = 0

    def start(self, slot: int, obs: Any) -> None:
        """A new episode in ``slot`` from observation ``obs``; an unfinished one there is dropped."""
        self.abandon(slot)
        self.ids[slot], self.t[slot], self.ret[slot], self.obs[slot] = self.next_id, 0, 0.0, obs
        self.next_id += 1

    def abandon(self, slot: int) -> None:
        eid = int(self.ids[slot])
        if eid >= 0 and eid in self.redistributor.open:
            self.redistributor.book.drop(eid, "abandoned")
        self.ids[slot] = -1

    def transition(self, slot: int, action: Any, obs: Any, env_reward: float, done: bool) -> tuple[float, dict]:
        """The redistributed reward of ``action`` taken in ``slot``'s observation, and its info."""
        eid = int(self.ids[slot])
        if eid < 0:
            raise RuntimeError("step() before reset(), or after the episode ended: call reset()")
        result = self.redistributor.step(eid, int(self.t[slot]), self.features(self.obs[slot], action))
        self.t[slot] += 1
        self.ret[slot] += env_reward
        self.obs[slot] = obs
        reward = result.reward
        info = {"env_reward": float(env_reward), "g_hat": result.g_hat, "g_hat_alt": result.g_hat_alt,
                "model_version": self.redistributor.model_version}
        if done:
            end = self.redistributor.end_episode(eid, float(self.ret[slot]))
            info.update(residual=end.residual, episode_return=end.ret)
            if self.add_residual:
                reward += end.residual
            self.ids[slot] = -1
        return float(reward), info


class RewardRedistribution(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """``env`` with its reward replaced by the redistributed one (see the module docstring).

    Args:
        env: any ``gymnasium.Env`` whose spaces :class:`StepFeatures` supports, or any with ``features``.
        features: ``features(obs, action) -> (K,)``, instead of flattening the spaces.
        add_residual: add ``G − Σ_t r_t`` to the last step (the rewards then sum to the return).
        **online_options: fields of :class:`hrudder_core.online.OnlineConfig` (``method``,
            ``retrain_every``, ``background``, ``seed``, ...), validated there.

    Example:
        >>> from gymnasium.utils.env_checker import check_env
        >>> env = RewardRedistribution(gymnasium.make("FrozenLake-v1").unwrapped, retrain_every=20)
        >>> env.redistributor.config.action_slice  # 16 one-hot states, then the 4 actions
        (16, 20)
        >>> check_env(env, skip_render_check=True)  # passes (it warns that env is a wrapper)
        >>> env.reset(seed=0)[0], env.step(1)[-1]["model_version"]
        (0, 0)
    """

    def __init__(self, env: gymnasium.Env, features: FeatureFn | None = None, add_residual: bool = True,
                 **online_options: Any):
        gymnasium.utils.RecordConstructorArgs.__init__(self, features=features, add_residual=add_residual,
                                                       **online_options)
        gymnasium.Wrapper.__init__(self, env)
        self.step_features = StepFeatures(env.observation_space, env.action_space, features)
        self.redistributor = make_redistributor(self.step_features, online_options)
        self._episodes = _Episodes(self.redistributor, self.step_features, add_residual, 1)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._episodes.start(0, obs)
        return obs, info

    def step(self, action):
        obs, env_reward, terminated, truncated, info = self.env.step(action)
        reward, extra = self._episodes.transition(0, action, obs, float(env_reward), terminated or truncated)
        return obs, reward, terminated, truncated, {**info, **extra}

    def close(self):
        self.redistributor.wait_for_training()
        super().close()


class VectorRewardRedistribution(VectorWrapper):
    """A ``gymnasium.vector`` environment with the redistributed reward: one redistributor
    learns from the episodes of every sub-environment, each episode under its own id.

    The ``info`` entries are arrays over the sub-environments (``episode_id`` −1 and
    NaN predictions where a sub-environment was resetting).  Both autoreset modes
    with automatic resets (``NextStep``, ``SameStep``) are followed.

    Example:
        >>> from hrudder_core.envs import make_config
        >>> from hrudder_core.envs.keychest import KeyChestEnv
        >>> envs = gymnasium.vector.SyncVectorEnv([lambda: KeyChestEnv(make_config("mdp-k1-p0-r0"))] * 2)
        >>> envs = VectorRewardRedistribution(envs, background=False)
        >>> obs, info = envs.reset(seed=0)
        >>> obs, rewards, terminated, truncated, info = envs.step(envs.action_space.sample())
        >>> info["episode_id"].tolist(), rewards.shape
        ([0, 1], (2,))
    """

    def __init__(self, env: VectorEnv, features: FeatureFn | None = None, add_residual: bool = True,
                 **online_options: Any):
        super().__init__(env)
        self.autoreset_mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        if self.autoreset_mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode={self.autoreset_mode!r}: only NextStep and SameStep are followed")
        self.step_features = StepFeatures(env.single_observation_space, env.single_action_space, features)
        self.redistributor = make_redistributor(self.step_features, online_options)
        self._episodes = _Episodes(self.redistributor, self.step_features, add_residual, env.num_envs)
        self._resetting = np.zeros(env.num_envs, dtype=bool)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        for i in range(self.num_envs):
            self._episodes.start(i, obs[i])
        self._resetting[:] = False
        return obs, info

    def step(self, actions):
        obs, env_rewards, terminated, truncated, info = self.env.step(actions)
        done = np.logical_or(terminated, truncated)
        rewards = np.zeros(self.num_envs)
        keys = ("env_reward", "g_hat", "g_hat_alt", "residual")
        extra = {k: np.full(self.num_envs, np.nan) for k in keys}
        extra["model_version"] = np.full(self.num_envs, self.redistributor.model_version)
        extra["episode_id"] = np.full(self.num_envs, -1)
        same_step = self.autoreset_mode == AutoresetMode.SAME_STEP
        for i in range(self.num_envs):
            if self._resetting[i]:  # NextStep: this step reset sub-environment i, the action was ignored
                self._episodes.start(i, obs[i])
                self._resetting[i] = False
                extra["env_reward"][i] = env_rewards[i]
                continue
            # SameStep: obs is already the next episode's first; the last one is in info["final_obs"].
            last_obs = info["final_obs"][i] if same_step and done[i] else obs[i]
            extra["episode_id"][i] = self._episodes.ids[i]
            rewards[i], step_info = self._episodes.transition(i, actions[i], last_obs, float(env_rewards[i]),
                                                              bool(done[i]))
            for key in extra:
                if key in step_info:
                    extra[key][i] = step_info[key]
            if done[i]:
                if same_step:
                    self._episodes.start(i, obs[i])
                else:
                    self._resetting[i] = True
        return obs, rewards, terminated, truncated, {**info, **extra}

    def close(self, **kwargs):
        self.redistributor.wait_for_training()
        return super().close(**kwargs)

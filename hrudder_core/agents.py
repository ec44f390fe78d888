"""Tabular Q-learning on the key-chest's hidden state, the learner of the RL
benchmark (``bench/rl_speedup.py``) and of the simulator's ``policy:=q-learning``.

The state is the hidden ``(pos, keys, opened)`` (a tabular learner needs a
Markov state).  Actions are ε-greedy over the two actions, ties broken at
random.  Once an episode has ended its transitions are learnt in step order:

    Q(s_t, a_t) ← Q(s_t, a_t) + α (r_t + γ max_a Q(s_{t+1}, a) − Q(s_t, a_t))

(no bootstrap after the terminal step), whatever the reward ``r_t`` is: the
environment's delayed reward, a redistributed one, or ``G / T``.

Example:
    >>> import numpy as np
    >>> from hrudder_core.envs import make_config
    >>> q, rng = {}, np.random.default_rng(0)
    >>> learn_episode(q, [((1, 0, 0), 1, 0.0, (2, 0, 0), False), ((2, 0, 0), 1, 1.0, (3, 0, 0), True)])
    >>> [round(float(v), 3) for v in q[(2, 0, 0)]]
    [0.0, 0.1]
    >>> act(q, (2, 0, 0), 0.0, rng)
    1
    >>> 0.0 <= greedy_success(q, make_config("mdp-k1-p0-r0"), 5, rng) <= 1.0
    True
"""

from __future__ import annotations

import numpy as np

from hrudder_core.envs.keychest import KeyChestEnv

ALPHA, GAMMA, EPSILON = 0.1, 0.99, 0.1

#: One step to learn from: ``(s_t, a_t, r_t, s_{t+1}, terminated)``.
Transition = tuple[tuple, int, float, tuple, bool]


def agent_state(info: dict) -> tuple:
    """The hidden state ``(pos, keys, opened)`` from a :class:`KeyChestEnv` ``info``."""
    return info["pos"], info["keys"], info["opened"]


def epsilon_greedy(values, epsilon: float, rng: np.random.Generator) -> int:
    """ε-greedy over two action ``values`` (``None``: not seen yet), ties broken at random.

    With probability ``epsilon``, or where ``values`` is ``None`` or tied, a
    uniform action; otherwise ``argmax values``.  One draw of ``rng.random()``
    precedes the uniform draw, so a policy's stream is reproducible from its seed.

    Shape:
        values: (2,) or None
    """
    if values is None or rng.random() < epsilon or values[0] == values[1]:
        return int(rng.integers(2))
    return int(np.argmax(values))


def act(q: dict, s: tuple, epsilon: float, rng: np.random.Generator) -> int:
    """:func:`epsilon_greedy` on the learnt ``q[s]`` (unseen states act at random)."""
    return epsilon_greedy(q.get(s), epsilon, rng)


def learn_episode(q: dict, steps: list[Transition], alpha: float = ALPHA, gamma: float = GAMMA) -> None:
    """The Q-updates of one ended episode's ``steps``, in step order (``q`` is updated in place)."""
    for s, a, reward, s2, terminated in steps:
        target = reward + (0.0 if terminated else gamma * max(q.get(s2, (0.0, 0.0))))
        values = q.setdefault(s, np.zeros(2))
        values[a] += alpha * (target - values[a])


def greedy_success(q: dict, cfg, rollouts: int, rng: np.random.Generator) -> float:
    """The fraction of ``rollouts`` greedy episodes (ε = 0) on a plain environment that open the chest."""
    env = KeyChestEnv(cfg)
    wins = 0
    for _ in range(rollouts):
        _, info = env.reset(seed=int(rng.integers(2**31)))
        s, done = agent_state(info), False
        while not done:
            _, reward, done, _, info = env.step(act(q, s, 0.0, rng))
            s = agent_state(info)
        wins += reward > 0
    return wins / rollouts

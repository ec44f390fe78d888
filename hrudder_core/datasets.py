"""Episode data sets (evaluation spec §2): a container, the balanced
random-agent sampler and plain ``.npz`` files.

Shapes: ``E`` episodes, ``T`` steps, ``F`` observation features.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from hrudder_core.envs.keychest import N_ACTIONS, KeyChestConfig, encode, initial_state, transition


@dataclass(frozen=True)
class Episodes:
    """A batch of equal-length episodes.

    Attributes:
        obs: ``(E, T, F)`` float32, ``o_t`` (random features included).
        actions: ``(E, T)`` int8, ``a_t``.
        pos, keys: ``(E, T)`` int16, hidden state when ``o_t`` was observed.
        opened: ``(E, T)`` bool, likewise.
        returns: ``(E,)`` float32, the episode returns.
    """

    obs: np.ndarray
    actions: np.ndarray
    pos: np.ndarray
    keys: np.ndarray
    opened: np.ndarray
    returns: np.ndarray

    def __post_init__(self) -> None:
        if self.obs.ndim != 3:
            raise ValueError(f"obs must be (episodes, time, features), got shape {self.obs.shape}")
        e, t = self.obs.shape[:2]
        for name in ("actions", "pos", "keys", "opened"):
            if getattr(self, name).shape != (e, t):
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected {(e, t)}")
        if self.returns.shape != (e,):
            raise ValueError(f"returns has shape {self.returns.shape}, expected {(e,)}")
        bad = (self.actions < 0) | (self.actions >= N_ACTIONS)
        if bad.any():
            raise ValueError(f"actions must be 0 or 1, found {self.actions[bad][0]}")

    def __len__(self) -> int:
        return self.obs.shape[0]

    @property
    def horizon(self) -> int:
        return self.obs.shape[1]

    @property
    def n_features(self) -> int:
        return self.obs.shape[2]

    def __getitem__(self, index) -> "Episodes":
        index = np.arange(len(self))[index] if isinstance(index, slice) else np.asarray(index)
        return Episodes(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @staticmethod
    def concatenate(parts: list["Episodes"]) -> "Episodes":
        return Episodes(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Episodes)})

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def save(self, path) -> None:
        np.savez_compressed(path, **self.arrays())

    @classmethod
    def load(cls, path) -> "Episodes":
        with np.load(path, allow_pickle=False) as data:
            missing = {f.name for f in fields(cls)} - set(data.files)
            if missing:
                raise ValueError(f"{path}: not an episode data set, missing arrays {sorted(missing)}")
            return cls(
                obs=data["obs"].astype(np.float32),
                actions=data["actions"].astype(np.int8),
                pos=data["pos"].astype(np.int16),
                keys=data["keys"].astype(np.int16),
                opened=data["opened"].astype(bool),
                returns=data["returns"].astype(np.float32),
            )


def sample_random_episodes(cfg: KeyChestConfig, n: int, rng: np.random.Generator) -> Episodes:
    """``n`` episodes of a uniform random agent, simulated together::

        a_t ~ U{0, 1},   x_{t+1} = transition(x_t, a_t, u_t),   u_t ~ U[0, 1),   G = 1[chest opened by step T]

    All randomness of the batch (actions, loss draws, random features) is drawn
    up front, in that order; the loop runs over time only, each step
    vectorised over episodes.

    Shape:
        Output: :class:`Episodes` of ``E = n`` episodes of ``T = horizon``
        steps, ``obs`` ``(n, T, n_features)``.
    """
    t_max = cfg.horizon
    actions = rng.integers(0, N_ACTIONS, size=(n, t_max), dtype=np.int8)
    loss_draws = rng.random((n, t_max))
    bits = rng.integers(0, 2, size=(n, t_max, cfg.n_random), dtype=np.int8)
    pos = np.empty((n, t_max), dtype=np.int16)
    keys = np.empty((n, t_max), dtype=np.int16)
    opened = np.empty((n, t_max), dtype=bool)
    state = initial_state(cfg, (n,))
    for t in range(t_max):
        pos[:, t], keys[:, t], opened[:, t] = state
        state = transition(cfg, *state, actions[:, t], loss_draws[:, t])
    returns = state[2].astype(np.float32)
    return Episodes(encode(cfg, pos, keys, opened, bits), actions, pos, keys, opened, returns)


def sample_balanced(cfg: KeyChestConfig, n: int, rng: np.random.Generator, batch: int | None = None) -> Episodes:
    """A balanced set: exactly ``n/2`` episodes with return 1 and ``n/2`` with 0.

    Episodes are sampled in batches (:func:`sample_random_episodes`) and kept,
    in the order drawn, until each half is full; successes come first, then
    failures.  Raises if ``n`` is odd, or if one kind of episode never occurs
    in 200 batches (a layout a random agent cannot solve, or cannot fail,
    within the horizon).

    Shape:
        Output: :class:`Episodes` of ``E = n`` episodes of ``T = horizon``
        steps, ``obs`` ``(n, T, n_features)``, ``returns`` ``(n,)``.

    Example:
        >>> from hrudder_core.envs.keychest import make_config
        >>> train = sample_balanced(make_config("pomdp-k1-p0-r0"), 8, np.random.default_rng(0))
        >>> train.obs.shape, train.returns.tolist()
        ((8, 32, 3), [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2 or n % 2:
        raise ValueError(f"a balanced data set needs an even size >= 2, got {n!r}")
    half = n // 2
    batch = batch or max(256, 4 * n)
    wins: list[Episodes] = []
    losses: list[Episodes] = []
    n_win = n_loss = 0
    draws = 0
    while n_win < half or n_loss < half:
        chunk = sample_random_episodes(cfg, batch, rng)
        draws += batch
        won = chunk.returns > 0.5
        if n_win < half and won.any():
            take = np.flatnonzero(won)[: half - n_win]
            wins.append(chunk[take])
            n_win += take.size
        if n_loss < half and (~won).any():
            take = np.flatnonzero(~won)[: half - n_loss]
            losses.append(chunk[take])
            n_loss += take.size
        if draws >= 200 * batch and (n_win == 0 or n_loss == 0):
            raise ValueError(
                f"no {'successful' if n_win == 0 else 'failed'} episode in {draws} random episodes "
                f"of {cfg.to_json()}: cannot build a balanced set"
            )
    return Episodes.concatenate(wins + losses)


def state_action_pairs(obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The state-action patterns and their counterfactuals::

        u_t = o_t ++ one_hot(a_t, 2),   ū_t = o_t ++ one_hot(1 − a_t, 2)

    Shape:
        Inputs: ``obs`` ``(..., T, F)`` observations; ``actions`` ``(..., T)`` in {0, 1}.
        Output: ``(u, u_alt)``, both ``(..., T, F + 2)`` float32.

    Example:
        >>> u, u_alt = state_action_pairs(np.zeros((1, 2, 3)), np.array([[0, 1]]))
        >>> u[0].tolist(), u_alt[0, 0].tolist()
        ([[0.0, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0]], [0.0, 0.0, 0.0, 0.0, 1.0])
    """
    eye = np.eye(N_ACTIONS, dtype=np.float32)
    actions = np.asarray(actions, dtype=np.intp)
    obs = np.asarray(obs, dtype=np.float32)
    return (
        np.concatenate([obs, eye[actions]], axis=-1),
        np.concatenate([obs, eye[1 - actions]], axis=-1),
    )

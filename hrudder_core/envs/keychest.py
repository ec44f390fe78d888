"""The 1D key-chest environment (evaluation spec §1).

Positions ``0 .. n_positions-1`` on a line; the agent starts at ``start_pos``
(which is also where keys may be lost), must collect ``n_keys`` keys at
``key_pos`` and then open the chest at ``chest_pos``.  The hidden state is
``x = (pos, keys, opened)``; actions are ``0 = left`` and ``1 = right``.

The transition is written once, vectorised over any batch shape, in
:func:`transition`; the gymnasium wrapper :class:`KeyChestEnv` and the data-set
sampler in :mod:`hrudder_core.datasets` both call it, so there is a single
definition of the dynamics.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any, Mapping

import gymnasium
import numpy as np

LEFT, RIGHT = 0, 1
N_ACTIONS = 2
OBSERVABILITIES = ("mdp", "pomdp")
#: How the position enters the observation (spec §1): ``onehot`` = ``one_hot(pos)``,
#: ``landmarks`` = ``[pos == k, pos == s, pos == c]``, ``both`` = the two concatenated.
OBS_ENCODINGS = ("onehot", "landmarks", "both")
#: When a key is collected or lost: ``enter`` = on entering ``k`` / ``s`` (a wall bump
#: enters nothing), ``occupy`` = on every step that ends there, bumps included.
KEY_RULES = ("enter", "occupy")


@dataclass(frozen=True)
class KeyChestConfig:
    """Every parameter of the key-chest environment, under its spec name.

    The defaults are the spec's.  The 16 paper versions (:data:`VERSIONS`)
    set ``n_keys``, ``p_loss``, ``observability`` and ``n_random``, and take
    ``obs_encoding``, ``key_rule`` and ``horizon`` from the calibrated
    reconstruction of the paper's missing appendix (:data:`RECONSTRUCTION`).
    """

    n_positions: int = 9
    key_pos: int = 0
    start_pos: int = 4
    chest_pos: int = 8
    n_keys: int = 1
    p_loss: float = 0.0
    horizon: int = 32
    observability: str = "pomdp"
    n_random: int = 0
    gamma: float = 0.99
    obs_encoding: str = "onehot"
    key_rule: str = "enter"

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"key-chest parameter {name}={getattr(self, name)!r}: {why}")

        for name in ("n_positions", "key_pos", "start_pos", "chest_pos", "n_keys", "horizon", "n_random"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise bad(name, "must be an integer")
        if self.n_positions < 3:
            raise bad("n_positions", "must be >= 3")
        for name in ("key_pos", "start_pos", "chest_pos"):
            if not 0 <= getattr(self, name) < self.n_positions:
                raise bad(name, f"must be a position in [0, {self.n_positions - 1}]")
        if self.start_pos in (self.key_pos, self.chest_pos):
            raise bad("start_pos", "must differ from key_pos and chest_pos")
        if self.chest_pos == self.key_pos:
            raise bad("chest_pos", "must differ from key_pos")
        if self.n_keys < 1:
            raise bad("n_keys", "must be >= 1")
        if not (isinstance(self.p_loss, (int, float)) and 0.0 <= self.p_loss <= 1.0):
            raise bad("p_loss", "must be a probability in [0, 1]")
        if self.horizon < 1:
            raise bad("horizon", "must be >= 1")
        if self.observability not in OBSERVABILITIES:
            raise bad("observability", f"must be one of {OBSERVABILITIES}")
        if self.n_random < 0:
            raise bad("n_random", "must be >= 0")
        if not (isinstance(self.gamma, (int, float)) and 0.0 < self.gamma < 1.0):
            raise bad("gamma", "must lie in the open interval (0, 1)")
        if self.obs_encoding not in OBS_ENCODINGS:
            raise bad("obs_encoding", f"must be one of {OBS_ENCODINGS}")
        if self.key_rule not in KEY_RULES:
            raise bad("key_rule", f"must be one of {KEY_RULES}")

    @property
    def n_obs(self) -> int:
        """Features of the observation without the random ones."""
        n_pos = {"onehot": self.n_positions, "landmarks": 3, "both": self.n_positions + 3}[self.obs_encoding]
        if self.observability == "mdp":
            return n_pos + self.n_keys + 2
        return n_pos

    @property
    def n_features(self) -> int:
        """Length of ``o_t``, random features included."""
        return self.n_obs + self.n_random

    @property
    def pattern_dim(self) -> int:
        """Length of the state-action pattern ``u_t = o_t ++ one_hot(a_t, 2)``."""
        return self.n_features + N_ACTIONS

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "KeyChestConfig":
        unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown key-chest parameter(s): {sorted(unknown)}")
        return cls(**values)

    def replace(self, **changes: Any) -> "KeyChestConfig":
        return self.from_dict({**self.to_dict(), **changes})


# --------------------------------------------------------------------------
# The 16 paper versions.

#: Horizon ``T`` of the paper versions, by ``(n_keys, p_loss)``, in spec §1's table.
HORIZONS: dict[tuple[int, float], int] = {(1, 0.0): 32, (1, 0.5): 64, (3, 0.0): 100, (3, 0.5): 148}
#: The horizons the 16 versions use: spec §1's but ``T = 128`` for one key with key loss, the
#: calibration's best fit (``results/calibration.md``; spec §1 lets a calibrated default replace its table).
CALIBRATED_HORIZONS: dict[tuple[int, float], int] = {**HORIZONS, (1, 0.5): 128}


@dataclass(frozen=True)
class Reconstruction:
    """The parameters of the 16 paper versions that the paper's missing App. A1
    would fix, chosen by the calibration against the paper's training-free
    columns (``python -m hrudder_core.evaluate calibrate``, ``results/calibration.md``).

    Attributes:
        obs_encoding: one of :data:`OBS_ENCODINGS`.
        key_rule: one of :data:`KEY_RULES`.
        horizons: ``T`` by ``(n_keys, p_loss)``.
    """

    obs_encoding: str
    key_rule: str
    horizons: tuple[tuple[tuple[int, float], int], ...]

    def horizon(self, n_keys: int, p_loss: float) -> int:
        return dict(self.horizons)[(n_keys, p_loss)]


#: The reconstruction the 16 versions use (the calibration's best fit; see the README).
RECONSTRUCTION = Reconstruction("landmarks", "enter", tuple(CALIBRATED_HORIZONS.items()))


@dataclass(frozen=True)
class Version:
    """A named paper version.  ``random_features == "n_obs"`` means
    ``n_random = n_obs``, resolved *after* any override of the layout, so that
    ``pomdp-k1-p0-rn`` with ``n_positions=11`` still has as many random
    features as observation features.  ``horizon`` stays the version's unless
    it is overridden itself."""

    name: str
    observability: str
    n_keys: int
    p_loss: float
    random_features: str  # "none" or "n_obs"

    def config(self, reconstruction: Reconstruction | None = None, **overrides: Any) -> KeyChestConfig:
        """The version under ``reconstruction`` (default :data:`RECONSTRUCTION`), then ``overrides``."""
        rec = reconstruction or RECONSTRUCTION
        base = KeyChestConfig(
            observability=self.observability,
            n_keys=self.n_keys,
            p_loss=self.p_loss,
            horizon=rec.horizon(self.n_keys, self.p_loss),
            obs_encoding=rec.obs_encoding,
            key_rule=rec.key_rule,
        )
        cfg = base.replace(**{k: v for k, v in overrides.items() if k != "n_random"})
        if "n_random" in overrides:
            return cfg.replace(n_random=overrides["n_random"])
        return cfg.replace(n_random=cfg.n_obs if self.random_features == "n_obs" else 0)


def _version_name(obs: str, n_keys: int, p_loss: float, rnd: str) -> str:
    return f"{obs}-k{n_keys}-p{round(100 * p_loss)}-{'rn' if rnd == 'n_obs' else 'r0'}"


VERSIONS: dict[str, Version] = {
    _version_name(obs, k, p, r): Version(_version_name(obs, k, p, r), obs, k, p, r)
    for obs in ("pomdp", "mdp")
    for k in (1, 3)
    for p in (0.0, 0.5)
    for r in ("none", "n_obs")
}


def make_config(version: str, reconstruction: Reconstruction | None = None, **overrides: Any) -> KeyChestConfig:
    """The configuration of a paper version by name under ``reconstruction``
    (default :data:`RECONSTRUCTION`), with parameter overrides.

    Example:
        >>> cfg = make_config("mdp-k3-p50-rn", n_positions=11, chest_pos=10)
        >>> cfg.horizon, cfg.obs_encoding, cfg.n_obs, cfg.n_random, cfg.n_features  # landmarks + keys + opened
        (148, 'landmarks', 8, 8, 16)
        >>> make_config("mdp-k3-p50-rn", obs_encoding="onehot").n_obs  # the spec's default encoding
        14
    """
    try:
        spec = VERSIONS[version]
    except KeyError:
        raise ValueError(f"unknown key-chest version {version!r}; known: {', '.join(VERSIONS)}") from None
    return spec.config(reconstruction, **overrides)


_PARAM_TYPES = {f.name: f.type for f in dataclasses.fields(KeyChestConfig)}


def parse_override(text: str) -> tuple[str, Any]:
    """Parse one ``PARAM=VALUE`` override as given on a command line, typed by the parameter.

    Example:
        >>> parse_override("p_loss=0.5"), parse_override("horizon=40")
        (('p_loss', 0.5), ('horizon', 40))
    """
    name, sep, raw = text.partition("=")
    name = name.strip()
    if not sep:
        raise ValueError(f"override {text!r} is not of the form PARAM=VALUE")
    if name not in _PARAM_TYPES:
        raise ValueError(f"unknown key-chest parameter {name!r}; known: {', '.join(_PARAM_TYPES)}")
    kind = _PARAM_TYPES[name]
    try:
        if kind == "int":
            value: Any = int(raw)
        elif kind == "float":
            value = float(raw)
        else:
            value = raw.strip()
    except ValueError:
        raise ValueError(f"key-chest parameter {name}={raw!r}: not a valid {kind}") from None
    return name, value


# --------------------------------------------------------------------------
# Dynamics and observations, vectorised over any batch shape.


def initial_state(cfg: KeyChestConfig, shape: tuple[int, ...] = ()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``x_0 = (start_pos, 0, False)`` broadcast to ``shape``.

    Shape:
        Output: ``(pos, keys, opened)``, each ``shape`` (int16, int16, bool).
    """
    return (
        np.full(shape, cfg.start_pos, dtype=np.int16),
        np.zeros(shape, dtype=np.int16),
        np.zeros(shape, dtype=bool),
    )


def transition(
    cfg: KeyChestConfig,
    pos: np.ndarray,
    keys: np.ndarray,
    opened: np.ndarray,
    actions: np.ndarray,
    loss_draw: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of spec §1 (items 2-6), elementwise over equal-shaped arrays::

        pos' = clip(pos ∓ 1, 0, n_positions − 1)                          (left / right)
        keys' = min(keys + 1, n_keys)   on entering key_pos
        keys' = 0                       on entering start_pos with keys > 0, if loss_draw < p_loss

    where *entering* means ``pos' != pos`` (``key_rule = enter``) or any step
    that ends there (``key_rule = occupy``).
        opened' = opened or (pos' = chest_pos and keys' >= n_keys)

    ``loss_draw`` holds uniform [0, 1) numbers; taking the draws as an argument
    keeps this function pure.

    Shape:
        Inputs: ``pos``, ``keys``, ``opened``, ``actions``, ``loss_draw``: any equal shape ``(*batch)``.
        Output: ``(pos', keys', opened')``, each ``(*batch)`` (int16, int16, bool).

    Example:
        >>> cfg = KeyChestConfig()
        >>> transition(cfg, np.array([1, 8]), np.array([0, 0]), np.array([False, False]),
        ...            np.array([LEFT, RIGHT]), np.array([0.5, 0.5]))
        (array([0, 8], dtype=int16), array([1, 0], dtype=int16), array([False, False]))
    """
    new = np.clip(np.where(actions == LEFT, pos - 1, pos + 1), 0, cfg.n_positions - 1).astype(np.int16)
    # key_rule "occupy": ending a step at k or s counts as entering it, wall bumps included.
    entered = (new != pos) | (cfg.key_rule == "occupy")
    keys = np.where(entered & (new == cfg.key_pos), np.minimum(keys + 1, cfg.n_keys), keys).astype(np.int16)
    lost = entered & (new == cfg.start_pos) & (keys > 0) & (loss_draw < cfg.p_loss)
    keys = np.where(lost, 0, keys).astype(np.int16)
    opened = opened | ((new == cfg.chest_pos) & (keys >= cfg.n_keys))
    return new, keys, opened


def random_agent_success(cfg: KeyChestConfig) -> float:
    """The exact probability that a uniform random agent opens the chest within ``horizon`` steps::

        P_0 = δ(start_pos, 0, False),   P_{t+1}(x') = Σ_{x, a, loss} P_t(x) · ½ · p(loss) · [transition(x, a, loss) = x']

    over the hidden states ``x = (pos, keys, opened)``, with the loss outcome
    drawn with probability ``p_loss`` (the same :func:`transition` as the
    sampler, so it holds for every ``key_rule``).

    Example:
        >>> round(100 * random_agent_success(KeyChestConfig(horizon=32)), 2)
        5.53
    """
    pos, keys, opened = (a.ravel() for a in np.meshgrid(
        np.arange(cfg.n_positions), np.arange(cfg.n_keys + 1), np.array([False, True]), indexing="ij"))  # fmt: skip
    index = lambda p, k, o: (p * (cfg.n_keys + 1) + k) * 2 + o.astype(int)  # noqa: E731
    prob = np.zeros(pos.size)
    prob[index(np.array(cfg.start_pos), np.array(0), np.array(False))] = 1.0
    moves = []
    for action in (LEFT, RIGHT):
        for draw, p_draw in ((0.0, cfg.p_loss), (1.0, 1.0 - cfg.p_loss)):
            nxt = transition(cfg, pos, keys, opened, np.full(pos.shape, action), np.full(pos.shape, draw))
            moves.append((index(*nxt), 0.5 * p_draw))
    for _ in range(cfg.horizon):
        new = np.zeros_like(prob)
        for target, weight in moves:
            np.add.at(new, target, prob * weight)
        prob = new
    return float(prob[opened].sum())


def encode(
    cfg: KeyChestConfig,
    pos: np.ndarray,
    keys: np.ndarray,
    opened: np.ndarray,
    random_bits: np.ndarray | None = None,
) -> np.ndarray:
    """Observation ``o_t`` of the state before the step::

        mdp:    o_t = p(pos) ++ one_hot(keys, n_keys + 1) ++ [opened] ++ random_bits
        pomdp:  o_t = p(pos) ++ random_bits

    with ``p(pos)`` by ``obs_encoding``: ``one_hot(pos)`` (``onehot``),
    ``[pos == k, pos == s, pos == c]`` (``landmarks``) or both concatenated,
    and ``n_random`` coin flips in ``random_bits``.

    Shape:
        Inputs: ``pos``, ``keys``, ``opened``: ``(*batch)``; ``random_bits``: ``(*batch, n_random)``.
        Output: ``(*batch, n_features)`` float32.
    """
    parts = []
    if cfg.obs_encoding in ("onehot", "both"):
        parts.append(np.eye(cfg.n_positions, dtype=np.float32)[pos])
    if cfg.obs_encoding in ("landmarks", "both"):
        landmarks = (cfg.key_pos, cfg.start_pos, cfg.chest_pos)
        parts.append(np.stack([np.asarray(pos) == x for x in landmarks], axis=-1).astype(np.float32))
    if cfg.observability == "mdp":
        parts.append(np.eye(cfg.n_keys + 1, dtype=np.float32)[keys])
        parts.append(np.asarray(opened, dtype=np.float32)[..., None])
    if cfg.n_random:
        if random_bits is None or random_bits.shape[-1] != cfg.n_random:
            raise ValueError(f"encode needs random_bits with {cfg.n_random} features")
        parts.append(random_bits.astype(np.float32))
    return np.concatenate(parts, axis=-1)


# --------------------------------------------------------------------------
# gymnasium interface.


class KeyChestEnv(gymnasium.Env):
    """The key-chest environment as a ``gymnasium.Env``.

    Rewards are delayed: 0 on every step except step ``T-1``, which carries the
    return (1 if the chest was opened).  The episode *terminates* after
    exactly ``horizon`` steps; the fixed length belongs to the task, so it is
    not reported as a truncation.  ``info`` holds the hidden state
    ``(pos, keys, opened)`` of the returned observation.

    Shape:
        Observations: ``(n_features,)`` float32; actions: ``0`` (left) or ``1`` (right).

    Example:
        >>> env = KeyChestEnv(make_config("pomdp-k1-p0-r0"))
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, info
        ((3,), {'pos': 4, 'keys': 0, 'opened': False, 't': 0})
        >>> for action in [LEFT] * 4 + [RIGHT] * 8:  # fetch the key, then open the chest
        ...     obs, reward, terminated, truncated, info = env.step(action)
        >>> env.render(), reward
        ('k...s...@  keys=1 t=12', 0.0)
        >>> while not terminated:  # the return arrives at the last step only
        ...     obs, reward, terminated, truncated, info = env.step(RIGHT)
        >>> info["t"], reward
        (32, 1.0)
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, config: KeyChestConfig | None = None, render_mode: str | None = None, **params: Any):
        cfg = config or KeyChestConfig()
        self.config = cfg = cfg.replace(**params) if params else cfg
        self.observation_space = gymnasium.spaces.Box(0.0, 1.0, shape=(cfg.n_features,), dtype=np.float32)
        self.action_space = gymnasium.spaces.Discrete(N_ACTIONS)
        self.render_mode = render_mode
        self._state = initial_state(cfg)
        self._t = 0

    def _observe(self) -> tuple[np.ndarray, dict[str, Any]]:
        pos, keys, opened = self._state
        bits = self.np_random.integers(0, 2, size=self.config.n_random)
        obs = encode(self.config, pos, keys, opened, bits)
        return obs, {"pos": int(pos), "keys": int(keys), "opened": bool(opened), "t": self._t}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._state = initial_state(self.config)
        self._t = 0
        return self._observe()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"invalid key-chest action {action!r}: must be 0 (left) or 1 (right)")
        if self._t >= self.config.horizon:
            raise RuntimeError("step() called after the episode ended; call reset()")
        draw = self.np_random.random()
        self._state = transition(self.config, *self._state, np.asarray(action), np.asarray(draw))
        self._t += 1
        done = self._t == self.config.horizon
        reward = float(self._state[2]) if done else 0.0
        obs, info = self._observe()
        return obs, reward, done, False, info

    def render(self):
        pos, keys, opened = (int(v) for v in self._state)
        cells = ["."] * self.config.n_positions
        cells[self.config.key_pos] = "k"
        cells[self.config.start_pos] = "s"
        cells[self.config.chest_pos] = "C" if opened else "c"
        cells[pos] = "@"
        return f"{''.join(cells)}  keys={keys} t={self._t}"


def register_versions() -> None:
    """Register the 16 paper versions with gymnasium, both as ``NAME`` and as
    ``hrudder/NAME``; ``gymnasium.make(NAME, **overrides)`` builds one."""
    for name in VERSIONS:
        for env_id in (name, f"hrudder/{name}"):
            if env_id not in gymnasium.registry:
                gymnasium.register(
                    id=env_id,
                    entry_point="hrudder_core.envs.keychest:make_version_env",
                    kwargs={"version": name},
                )


def make_version_env(version: str, render_mode: str | None = None, **overrides: Any) -> KeyChestEnv:
    """gymnasium entry point: the paper version ``version`` with parameter overrides."""
    return KeyChestEnv(make_config(version, **overrides), render_mode=render_mode)

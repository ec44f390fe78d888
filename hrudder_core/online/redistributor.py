"""Online reward redistribution: one reward per arriving step, a memory that
grows with every finished episode (no ROS here; :mod:`hrudder_ros.node` is a
thin adapter around :class:`OnlineRedistributor`).

For step ``t`` of an episode, with ``u_t`` its ``K`` state-action features:

    v_h_t = history.step(v_h_{t-1}, u_{t-1}, u_t)        (O(1) per step)
    ĝ_t   = softmax(β · m(v_t) · m(Y)ᵀ + log k) · G      (eq. 1, v_t = [v_h_t ; u_t])
    r_t   = ĝ_t − ĝ_{t−1},   ĝ_{−1} = mean return of the memory at step 0

and ``ĝ_t(ā_t)`` the same with the other action at step ``t`` (real history
before it) when the action's one-hot position is known (``action_slice``),
else NaN.  When the episode's return ``G`` arrives, its patterns join the
memory (:mod:`hrudder_core.online.store`) and the *return-equivalence
residual* ``G − Σ_t r_t = G − ĝ_{T−1} + ĝ_{−1}`` is reported, so that the
rewards plus the residual sum to ``G`` exactly.

Cold start: while the memory does not hold two different returns (or an
LSTM-RUDDER model is still untrained) every reward is 0 and ``ĝ_t = ĝ_{t-1}``;
:attr:`OnlineRedistributor.cold_reason` says why.

The model is either given (a checkpoint, frozen when ``retrain_every = 0``)
or retrained every ``retrain_every`` finished episodes on a snapshot of the
memory, in a background thread; the finished model and its merged store are
swapped in at the start of the next call, after the episodes that arrived or
left since the snapshot are applied to it, so a step never waits for training.

Everything is a deterministic function of the inputs and ``seed``, except
*when* a background retrain lands (``background=False`` trains inline, for
tests); :attr:`OnlineRedistributor.model_version` tells which model made a
reward.  Bad input raises :class:`InvalidInput` naming the value and a short
``reason`` code, and leaves every state unchanged.
"""

from __future__ import annotations

import json
import math
import threading
from collections import Counter, OrderedDict, deque
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from hrudder_core.models import Method, resolve_configs
from hrudder_core.models.hopfield import HopfieldConfig, HopfieldRUDDER
from hrudder_core.models.lstm import LSTMRudder, LSTMRudderConfig
from hrudder_core.models.training import TrainConfig, train_ensemble
from hrudder_core.online import checkpoint
from hrudder_core.online.episodes import InvalidInput
from hrudder_core.online.store import EVICTIONS, EpisodeMemory, MergedStore, StoredEpisode
from hrudder_core.seeding import derive_seed

#: How many finished episode ids are remembered, to tell a late duplicate from an unknown id.
FINISHED_IDS_KEPT = 10_000
#: Returns that arrived before any step of their episode, kept (oldest out) until it starts.
EARLY_RETURNS_KEPT = 1_000


@dataclass(frozen=True)
class OnlineConfig:
    """Configuration of :class:`OnlineRedistributor` (JSON-serialisable).

    Attributes:
        method: any method of :class:`hrudder_core.models.Method`.
        feature_dim: ``K``, features per step; 0 = from the first step.
        action_slice: ``(start, stop)`` of the action's one-hot in the
            features, ``()`` if unknown (then ``ĝ_t(ā_t)`` is NaN).
        n_actions: actions in that one-hot (``stop − start``); the
            counterfactual of action ``a`` is ``(a + 1) mod n_actions``, the
            other action when there are two.
        beta: inverse temperature; 0 = the method's default.
        capacity: memory bound, in stored patterns (steps).
        eviction: ``fifo`` or ``balanced`` (see :mod:`hrudder_core.online.store`).
        retrain_every: retrain after this many finished episodes; 0 = never.
        train_updates: Adam updates per retrain; 0 = the method's default.
        background: retrain in a thread (True) or inline (deterministic).
        seed: seeds model initialisation and training.
    """

    method: str = "hopfield:reset-max:linear"
    feature_dim: int = 0
    action_slice: tuple[int, ...] = ()
    n_actions: int = 0
    beta: float = 0.0
    capacity: int = 100_000
    eviction: str = "balanced"
    retrain_every: int = 0
    train_updates: int = 0
    background: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        Method.parse(self.method)  # raises with the reason
        object.__setattr__(self, "action_slice", tuple(int(a) for a in self.action_slice))
        if self.feature_dim < 0:
            raise ValueError(f"feature_dim={self.feature_dim!r} must be >= 0 (0 = from the first message)")
        if self.action_slice:
            if len(self.action_slice) != 2 or not 0 <= self.action_slice[0] < self.action_slice[1]:
                raise ValueError(f"action_slice={list(self.action_slice)!r} must be [start, stop) with 0 <= start < stop")
            if self.action_slice[1] - self.action_slice[0] != self.n_actions or self.n_actions < 2:
                raise ValueError(
                    f"n_actions={self.n_actions!r} must be >= 2 and equal the action_slice width "
                    f"{self.action_slice[1] - self.action_slice[0]}"
                )
            if self.feature_dim and self.action_slice[1] > self.feature_dim:
                raise ValueError(f"action_slice={list(self.action_slice)!r} reaches past feature_dim={self.feature_dim}")
        elif self.n_actions not in (0,):
            raise ValueError(f"n_actions={self.n_actions!r} needs an action_slice (or set n_actions to 0)")
        if self.beta < 0 or not math.isfinite(self.beta):
            raise ValueError(f"beta={self.beta!r} must be finite and >= 0 (0 = method default)")
        if self.capacity < 1:
            raise ValueError(f"capacity={self.capacity!r} must be >= 1 pattern")
        if self.eviction not in EVICTIONS:
            raise ValueError(f"eviction={self.eviction!r}: must be one of {', '.join(EVICTIONS)}")
        if self.retrain_every < 0 or self.train_updates < 0:
            raise ValueError(f"retrain_every={self.retrain_every!r} and train_updates={self.train_updates!r} must be >= 0")

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "OnlineConfig":
        return cls(**json.loads(text))


class StepResult(NamedTuple):
    reward: float
    g_hat: float
    g_hat_alt: float


@dataclass(frozen=True)
class EpisodeEnd:
    """A finished episode: ``residual = G − Σ_t r_t`` (the return-equivalence term)."""

    episode_id: int
    length: int
    ret: float
    residual: float
    g_last: float
    g_first: float
    evicted: int


@dataclass
class _Open:
    """An episode whose steps are arriving."""

    episode_id: int
    g_first: float  # ĝ_{-1}
    g_prev: float
    last_seen: float
    u: list[np.ndarray] = field(default_factory=list)
    v_h_prev: Tensor | None = None
    reward_sum: float = 0.0  # float64 accumulation of r_t
    pending: tuple[float, int] | None = None  # (G, length) of a return that arrived before its last step


def build_model(method: Method, pattern_dim: int, cfg: OnlineConfig, version: int):
    """A fresh model for ``method`` on ``pattern_dim`` features, initialised
    from a generator seeded by ``(seed, version)``; and its training configuration."""
    model_over = {"beta": cfg.beta} if cfg.beta > 0 and method.family == "hopfield" else {}
    train_over = {"updates": cfg.train_updates} if cfg.train_updates > 0 else {}
    model_cfg, train_cfg = resolve_configs(method, model_over, train_over)
    gen = torch.Generator().manual_seed(derive_seed("online-init", cfg.seed, version))
    cls = HopfieldRUDDER if isinstance(model_cfg, HopfieldConfig) else LSTMRudder
    model = cls(model_cfg, pattern_dim, gen)
    model.eval()
    return model, train_cfg


def model_from_checkpoint(ckpt: checkpoint.Checkpoint):
    """``(method, model in eval mode, training configuration)`` of a checkpoint."""
    method = Method.parse(ckpt.method)
    if method.family == "hopfield":
        model_cfg = HopfieldConfig(**ckpt.model_config)
        model = HopfieldRUDDER(model_cfg, ckpt.pattern_dim, torch.Generator().manual_seed(0))
    else:
        model_cfg = LSTMRudderConfig(**ckpt.model_config)
        model = LSTMRudder(model_cfg, ckpt.pattern_dim, torch.Generator().manual_seed(0))
    model.load_state_dict(ckpt.model_state)
    model.eval()
    return method, model, TrainConfig(**ckpt.train_config)


class OnlineRedistributor:
    """See the module docstring.  Not thread-safe: call from one thread
    (the background retrain touches only its own snapshot)."""

    def __init__(self, config: OnlineConfig, ckpt: checkpoint.Checkpoint | None = None):
        self.config = config
        self.method = Method.parse(config.method)
        self.memory = EpisodeMemory(config.capacity, config.eviction)
        self.model = None
        self.train_config: TrainConfig | None = None
        self.store: MergedStore | None = None
        self.pattern_dim = config.feature_dim
        self.model_version = 0
        self.trained = False
        self.episodes_seen = 0
        self.open: dict[int, _Open] = {}
        self.finished: OrderedDict[int, None] = OrderedDict()
        self.completed: deque[EpisodeEnd] = deque()
        # Returns travel on their own topic and may overtake their steps when
        # the node lags: they wait here (until expire()) for the episode to start.
        self.early: OrderedDict[int, tuple[float, int, float]] = OrderedDict()
        self.dropped: Counter[str] = Counter()  # episodes dropped (timeouts, bad returns)
        self._since_train = 0
        self._snapshot_seqs: set[int] | None = None
        self._left_since_snapshot: dict[int, StoredEpisode] = {}
        self._pending: tuple[Any, MergedStore | None, int] | None = None
        self._thread: threading.Thread | None = None
        self.restore_skipped = 0  # episodes of a state file that did not fit the capacity
        if ckpt is not None:
            self._restore(ckpt)
        elif self.pattern_dim:
            self._init_model(self.pattern_dim)

    # ------------------------------------------------------------------ model

    def _init_model(self, pattern_dim: int) -> None:
        self.pattern_dim = pattern_dim
        self.model, self.train_config = build_model(self.method, pattern_dim, self.config, 0)
        self.store = self._new_store(self.model, ())

    @property
    def hopfield(self) -> bool:
        return self.method.family == "hopfield"

    def _new_store(self, model, episodes) -> MergedStore | None:
        if not isinstance(model, HopfieldRUDDER):
            return None

        def pattern_fn(u: np.ndarray) -> Tensor:
            return model.patterns(torch.from_numpy(u)[None])[0][0]

        return MergedStore.build(pattern_fn, model.embed, episodes)

    def _restore(self, ckpt: checkpoint.Checkpoint) -> None:
        method, model, train_cfg = model_from_checkpoint(ckpt)
        if str(method) != str(self.method):
            raise ValueError(f"checkpoint method {ckpt.method!r} differs from the configured method {self.config.method!r}")
        if self.config.feature_dim and self.config.feature_dim != ckpt.pattern_dim:
            raise ValueError(f"checkpoint has {ckpt.pattern_dim} features, feature_dim={self.config.feature_dim}")
        self.model, self.pattern_dim = model, ckpt.pattern_dim
        self.train_config = train_cfg if self.config.train_updates == 0 else build_model(
            method, ckpt.pattern_dim, self.config, 0
        )[1]
        self.model_version = ckpt.model_version
        self.trained = ckpt.model_version > 0 or not model.trainable
        self.episodes_seen = ckpt.episodes_seen
        # A smaller capacity than the file was saved with keeps the newest episodes that fit.
        kept, room = [], self.config.capacity
        for episode in reversed(ckpt.episodes):
            if len(episode) > room:
                break
            kept.append(episode)
            room -= len(episode)
        self.restore_skipped = len(ckpt.episodes) - len(kept)
        for episode in reversed(kept):
            self.memory.restore(episode)
        self.store = self._new_store(model, list(self.memory))
        for eid in ckpt.finished_ids[-FINISHED_IDS_KEPT:]:
            self.finished[eid] = None

    def checkpoint(self) -> checkpoint.Checkpoint:
        """Model, memory and counters as a :class:`hrudder_core.online.checkpoint.Checkpoint`."""
        if self.model is None:
            raise ValueError("no model yet (feature_dim unknown until the first step)")
        return checkpoint.Checkpoint(
            method=str(self.method),
            pattern_dim=self.pattern_dim,
            model_config=self.model.cfg.to_dict(),
            train_config=self.train_config.to_dict(),
            model_state=self.model.state_dict(),
            episodes=list(self.memory),
            finished_ids=list(self.finished),
            model_version=self.model_version,
            episodes_seen=self.episodes_seen,
            online=json.loads(self.config.to_json()),
        )

    def save(self, path) -> None:
        checkpoint.save(path, self.checkpoint())

    @classmethod
    def from_file(cls, config: OnlineConfig, path) -> "OnlineRedistributor":
        return cls(config, checkpoint.load(path))

    # ------------------------------------------------------------------ status

    @property
    def cold_reason(self) -> str:
        """Why rewards are 0 now ('' when warm)."""
        if self.model is None:
            return "no model yet: feature_dim unknown until the first step"
        if not self.hopfield:
            return "" if self.trained else "LSTM-RUDDER model not trained yet"
        if len(self.memory) == 0:
            return "memory empty"
        if not self.memory.has_both_levels():
            return "memory holds a single return level"
        return ""

    @property
    def training(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stats(self) -> dict[str, Any]:
        return {
            "episodes_stored": len(self.memory),
            "patterns_stored": self.memory.n_patterns,
            "distinct_patterns": 0 if self.store is None else len(self.store),
            "episodes_open": len(self.open),
            "returns_waiting": len(self.early),
            "episodes_seen": self.episodes_seen,
            "model_version": self.model_version,
            "training": self.training,
            "cold_reason": self.cold_reason,
            "mean_return": self.memory.mean_return(),
        }

    # ------------------------------------------------------------------ steps

    def _check_features(self, features) -> np.ndarray:
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 1:
            raise InvalidInput("wrong_length", f"features must be a flat vector, got shape {x.shape}")
        if self.pattern_dim and x.size != self.pattern_dim:
            raise InvalidInput("wrong_length", f"{x.size} features, expected feature_dim={self.pattern_dim}")
        if x.size == 0:
            raise InvalidInput("wrong_length", "no features")
        if not math.isfinite(x.sum()):  # one reduction on the common path; NaN and ±inf propagate
            i = int(np.flatnonzero(~np.isfinite(x))[0])
            raise InvalidInput("non_finite", f"feature {i} is {x[i]!r}")
        s = self.config.action_slice
        if s:
            if s[1] > x.size:
                raise InvalidInput("wrong_length", f"{x.size} features cannot hold action_slice={list(s)}")
            one_hot = x[s[0] : s[1]]
            if np.count_nonzero(one_hot) != 1 or one_hot.sum() != 1.0:
                raise InvalidInput("bad_action", f"action features {one_hot.tolist()} are not one-hot")
        return x.astype(np.float32)

    def _alternative(self, u: np.ndarray) -> np.ndarray | None:
        s = self.config.action_slice
        if not s:
            return None
        alt = u.copy()
        a = int(np.argmax(u[s[0] : s[1]]))
        alt[s[0] : s[1]] = 0.0
        alt[s[0] + (a + 1) % self.config.n_actions] = 1.0
        return alt

    def _check_id(self, name: str, value) -> int:
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise InvalidInput(f"bad_{name}", f"{name} {value!r} is not a number") from None
        if not math.isfinite(f) or f != int(f) or f < 0:
            raise InvalidInput(f"bad_{name}", f"{name} {value!r} is not a non-negative integer")
        return int(f)

    def step(self, episode_id, step, features, now: float = 0.0) -> StepResult:
        """The reward of step ``step`` of episode ``episode_id`` (``features``: ``(K,)``).

        ``now`` (seconds, any clock) dates the episode's last activity for
        :meth:`expire`.  Raises :class:`InvalidInput` and changes nothing on bad input.
        """
        self.poll()
        eid = self._check_id("episode_id", episode_id)
        t = self._check_id("step", step)
        u = self._check_features(features)
        episode = self.open.get(eid)
        if episode is None:
            if eid in self.finished:
                raise InvalidInput("finished_episode", f"step {t} of episode {eid}, which has already ended")
            if t != 0:
                raise InvalidInput(
                    "missed_start", f"episode {eid} starts at step {t}, not 0 (began before this node was ready?)"
                )
        else:
            expected = len(episode.u)
            if t < expected:
                raise InvalidInput("duplicate_step", f"episode {eid} step {t} again (next expected {expected})")
            if t > expected:
                raise InvalidInput("out_of_order", f"episode {eid} step {t} skips ahead of expected step {expected}")
            if episode.pending is not None and t >= episode.pending[1]:
                raise InvalidInput("past_end", f"episode {eid} step {t} beyond its announced length {episode.pending[1]}")
        if self.model is None:
            self._init_model(u.size)
        if episode is None:
            g0 = self.memory.mean_return()
            episode = self.open[eid] = _Open(eid, g0, g0, now)
            if eid in self.early:
                episode.pending = self.early.pop(eid)[:2]
        result = self._redistribute(episode, u)
        episode.last_seen = now
        if episode.pending is not None and len(episode.u) == episode.pending[1]:
            self._complete(episode, episode.pending[0])
        return result

    def _redistribute(self, episode: _Open, u: np.ndarray) -> StepResult:
        u_alt = self._alternative(u)
        with torch.inference_mode():  # lighter than no_grad: no version counters on the step path
            g, g_alt = self._predict(episode, u, u_alt)
        episode.u.append(u)
        if self.cold_reason:
            reward, g, g_alt = 0.0, episode.g_prev, (episode.g_prev if u_alt is not None else math.nan)
        else:
            reward = g - episode.g_prev
            episode.g_prev = g
        episode.reward_sum += reward
        return StepResult(float(reward), float(g), float(g_alt))

    def _predict(self, episode: _Open, u: np.ndarray, u_alt: np.ndarray | None) -> tuple[float, float]:
        """``ĝ_t(a_t), ĝ_t(ā_t)`` (NaN without a counterfactual); advances the history."""
        ut = torch.from_numpy(u)[None]
        ut_alt = ut if u_alt is None else torch.from_numpy(u_alt)[None]
        model = self.model
        if isinstance(model, HopfieldRUDDER) and model.history.incremental:
            v_h_prev = episode.v_h_prev if episode.v_h_prev is not None else ut.new_zeros(1, model.history.out_features)
            v_o_prev = torch.from_numpy(episode.u[-1])[None] if episode.u else torch.zeros_like(ut)
            v_h, v_h_alt = model.history.step(v_h_prev, v_o_prev, ut, ut_alt)
            episode.v_h_prev = v_h
            queries = torch.cat([torch.cat([v_h, v_h_alt]), torch.cat([ut, ut_alt])], -1)
        else:
            # LSTM histories and LSTM-RUDDER: recompute from the prefix (O(t) per step).
            prefix = torch.from_numpy(np.stack([*episode.u, u]))[None]
            prefix_alt = prefix.clone()
            prefix_alt[0, -1] = ut_alt[0]
            if isinstance(model, LSTMRudder):
                g, g_alt = model(prefix, prefix_alt)
                return float(g[0, -1]), (float(g_alt[0, -1]) if u_alt is not None else math.nan)
            v, v_alt = model.patterns(prefix, prefix_alt)
            queries = torch.stack([v[0, -1], v_alt[0, -1]])
        if len(self.store) == 0:
            return math.nan, math.nan
        if u_alt is None:
            return float(model.retrieve(self.store.memory(), queries[:1])[0]), math.nan
        g = model.retrieve(self.store.memory(), queries)
        return float(g[0]), float(g[1])

    # ------------------------------------------------------------------ episode ends

    def end_episode(self, episode_id, ret, length=None, now: float = 0.0) -> EpisodeEnd | None:
        """The return ``G`` of an episode: it joins the memory.  With ``length``
        given and steps still missing, the return waits for them (steps and
        returns travel on different topics); returns the :class:`EpisodeEnd`
        when it completes now, else None."""
        self.poll()
        eid = self._check_id("episode_id", episode_id)
        try:
            g = float(ret)
        except (TypeError, ValueError):
            raise InvalidInput("bad_return", f"return {ret!r} of episode {eid} is not a number") from None
        if not math.isfinite(g):
            raise InvalidInput("non_finite", f"return {g!r} of episode {eid}")
        if length is not None:
            length = self._check_id("length", length)
        episode = self.open.get(eid)
        if episode is None:
            if eid in self.finished:
                raise InvalidInput("finished_episode", f"a second return for episode {eid}")
            if eid in self.early:
                raise InvalidInput("duplicate_return", f"a second return for episode {eid}")
            if length is None or length < 1:
                raise InvalidInput("unknown_episode", f"return {g} for episode {eid}, of which no step arrived")
            self.early[eid] = (g, length, now)
            while len(self.early) > EARLY_RETURNS_KEPT:
                self.early.popitem(last=False)
                self.dropped["unknown_episode"] += 1
            return None
        if episode.pending is not None:
            raise InvalidInput("duplicate_return", f"a second return for episode {eid}")
        n = len(episode.u)
        if length is not None:
            if length < n:
                self._drop(eid, "length_mismatch")
                raise InvalidInput(
                    "length_mismatch", f"episode {eid} announced {length} steps but {n} arrived; episode dropped"
                )
            if length > n:
                episode.pending = (g, length)
                episode.last_seen = now
                return None
        if n > self.config.capacity:
            self._drop(eid, "too_long")
            raise InvalidInput("too_long", f"episode {eid} has {n} steps, more than capacity={self.config.capacity}")
        return self._complete(episode, g)

    def _complete(self, episode: _Open, g: float) -> EpisodeEnd:
        del self.open[episode.episode_id]
        self._remember_finished(episode.episode_id)
        stored, evicted = self.memory.add(episode.episode_id, np.stack(episode.u), g)
        if self.store is not None:
            self.store.add(stored)
            for old in evicted:
                self.store.remove(old)
        if self._snapshot_seqs is not None:
            for old in evicted:
                self._left_since_snapshot[old.seq] = old
        self.episodes_seen += 1
        self._since_train += 1
        end = EpisodeEnd(
            episode.episode_id, len(episode.u), g, g - episode.reward_sum, episode.g_prev, episode.g_first, len(evicted)
        )
        self.completed.append(end)
        if self.config.retrain_every and self._since_train >= self.config.retrain_every:
            self._start_retrain()
        return end

    def pop_completed(self) -> list[EpisodeEnd]:
        """Episodes finished since the last call (also those completed by a late step)."""
        out = list(self.completed)
        self.completed.clear()
        return out

    def _remember_finished(self, eid: int) -> None:
        self.finished[eid] = None
        while len(self.finished) > FINISHED_IDS_KEPT:
            self.finished.popitem(last=False)

    def _drop(self, eid: int, reason: str) -> None:
        del self.open[eid]
        self._remember_finished(eid)
        self.dropped[reason] += 1

    def expire(self, now: float, timeout_s: float) -> list[InvalidInput]:
        """Drop open episodes idle for more than ``timeout_s`` (reason ``timeout``) and
        returns still waiting for their episode after as long (``unknown_episode``)."""
        dropped = []
        for eid in [eid for eid, e in self.open.items() if now - e.last_seen > timeout_s]:
            self._drop(eid, "timeout")
            dropped.append(InvalidInput("timeout", f"episode {eid} idle > {timeout_s} s; dropped"))
        for eid in [eid for eid, (_, _, seen) in self.early.items() if now - seen > timeout_s]:
            g = self.early.pop(eid)[0]
            self.dropped["unknown_episode"] += 1
            dropped.append(InvalidInput("unknown_episode", f"return {g} for episode {eid}, of which no step arrived"))
        return dropped

    # ------------------------------------------------------------------ retraining

    def _trainable_snapshot(self) -> list[StoredEpisode]:
        """Episodes of the most common length (training batches need equal lengths)."""
        episodes = list(self.memory)
        if not episodes:
            return []
        length = Counter(map(len, episodes)).most_common(1)[0][0]
        return [e for e in episodes if len(e) == length]

    def _start_retrain(self) -> None:
        if self.training or self._pending is not None or self.model is None:
            return
        train_set = self._trainable_snapshot()
        returns = [e.ret for e in train_set]
        if len(train_set) < 2 or (self.hopfield and max(returns) == min(returns)):
            return  # nothing to learn from yet; try again after the next episode
        self._since_train = 0
        everything = list(self.memory)
        self._snapshot_seqs = {e.seq for e in everything}
        self._left_since_snapshot = {}
        version = self.model_version + 1
        if self.config.background:
            self._thread = threading.Thread(
                target=self._retrain, args=(train_set, everything, version), name="hrudder-retrain", daemon=True
            )
            self._thread.start()
        else:
            self._retrain(train_set, everything, version)
            self.poll()

    def _retrain(self, train_set: list[StoredEpisode], everything: list[StoredEpisode], version: int) -> None:
        """Runs in the background thread: touches only its arguments and ``_pending``."""
        model, train_cfg = build_model(self.method, self.pattern_dim, self.config, version)
        u = torch.from_numpy(np.stack([e.u for e in train_set]))
        returns = torch.tensor([e.ret for e in train_set], dtype=torch.float32)
        gen = torch.Generator().manual_seed(derive_seed("online-train", self.config.seed, version))
        train_ensemble([model], [(u, returns)], train_cfg, [gen])
        model.eval()
        store = self._new_store(model, everything)
        self._pending = (model, store, version)  # one assignment: the hand-over is atomic

    def poll(self) -> bool:
        """Swap in a finished retrain (called at the start of every step and return)."""
        pending = self._pending
        if pending is None:
            return False
        model, store, version = pending
        if store is not None:
            # Bring the snapshot's store up to date with what changed since.
            for seq, episode in self._left_since_snapshot.items():
                if seq in store.episodes:
                    store.remove(episode)
            for episode in self.memory:
                if episode.seq not in store.episodes:
                    store.add(episode)
        self.model, self.store, self.model_version, self.trained = model, store, version, True
        self._pending, self._snapshot_seqs, self._left_since_snapshot = None, None, {}
        self._thread = None
        # Open episodes carry history under the old model: recompute it under the new one.
        if isinstance(model, HopfieldRUDDER) and model.history.incremental:
            with torch.no_grad():
                for episode in self.open.values():
                    if episode.u:
                        v, _ = model.patterns(torch.from_numpy(np.stack(episode.u))[None])
                        episode.v_h_prev = v[:, -1, : model.history.out_features]
        return True

    def wait_for_training(self, timeout: float | None = None) -> None:
        """Block until a running retrain finished (tests, shutdown), then swap it in."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout)
        self.poll()

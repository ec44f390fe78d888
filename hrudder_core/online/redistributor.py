"""Online reward redistribution: one reward per arriving step, a memory that
grows with every finished episode (no ROS here; :mod:`hrudder_ros.node` is a
thin adapter around :class:`OnlineRedistributor`).

For step ``t`` of an episode, with ``u_t`` its ``K`` state-action features:

    v_h_t = history.step(v_h_{t-1}, u_{t-1}, u_t)        (O(1) per step)
    ĝ_t   = softmax(β · m(v_t) · m(Y)ᵀ + log k) · G      (eq. 1, v_t = [v_h_t ; u_t])
    r_t   = ĝ_t − ĝ_{t−1},   ĝ_{−1} = mean return of the memory at step 0 (or 0, ``g_first``)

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
or retrained every ``retrain_every`` finished episodes (and, with
``retrain_trigger = new-best``, after a return above every earlier one) on a snapshot of the
memory (:mod:`hrudder_core.online.retrain`); the finished model and its
merged store are swapped in at the start of the next call, so a step never
waits for training.  Parameters given at start hold from the first step:
``beta`` also rescales a restored checkpoint's model.

Everything is a deterministic function of the inputs and ``seed``, except
*when* a background retrain lands (``background=False`` trains inline, for
tests); :attr:`OnlineRedistributor.model_version` tells which model made a
reward.  Bad input raises :class:`InvalidInput` naming the value and a short
``reason`` code, and leaves every state unchanged
(:mod:`hrudder_core.online.episodes`).
"""

from __future__ import annotations

import json
import math
from collections import deque
from typing import Any

import numpy as np
import torch

from hrudder_core.models import Redistributor, load_redistributor, parse_method
from hrudder_core.online import checkpoint, retrain
from hrudder_core.online.config import OnlineConfig
from hrudder_core.online.episodes import (
    FINISHED_IDS_KEPT,
    EpisodeBook,
    EpisodeEnd,
    InvalidInput,
    OpenEpisode,
    StepResult,
    check_features,
    check_id,
    check_return,
    counterfactual,
    counterfactuals,
    passing_rows,
)
from hrudder_core.online.store import EpisodeMemory, MergedStore


class OnlineRedistributor:
    """One reward per arriving step (see the module docstring).  Not thread-safe:
    call from one thread (the background retrain touches only its own snapshot).

    Example:
        >>> import numpy as np
        >>> r = OnlineRedistributor(OnlineConfig(method="hopfield:max:none", background=False))
        >>> u = np.eye(4, dtype=np.float32)  # 4 steps of 4 features
        >>> for eid, ret in ((0, 1.0), (1, 0.0)):  # two return levels: the memory warms up
        ...     _ = [r.step(eid, t, u[t]) for t in range(4)]
        ...     _ = r.end_episode(eid, ret)
        >>> r.cold_reason
        ''
        >>> steps = [r.step(2, t, u[t]) for t in range(4)]
        >>> len(steps)  # one reward per step
        4
        >>> end = r.end_episode(2, 1.0)
        >>> round(sum(s.reward for s in steps) + end.residual, 6)  # rewards + residual = the return
        1.0
    """

    def __init__(self, config: OnlineConfig, ckpt: checkpoint.Checkpoint | None = None):
        self.config = config
        self.method = config.parsed_method
        self.memory = EpisodeMemory(config.capacity, config.eviction)
        self.redistributor: Redistributor | None = None
        self.store: MergedStore | None = None
        self.pattern_dim = config.feature_dim
        self.model_version = 0
        self.trained = False
        self.episodes_seen = 0
        self.book = EpisodeBook()
        self.completed: deque[EpisodeEnd] = deque()
        self.retrainer = retrain.Retrainer(config)
        self._since_train = 0
        self._best_return = -math.inf  # for retrain_trigger = new-best
        self._retrain_wanted = False
        self.restore_skipped = 0  # episodes of a state file that did not fit the capacity
        self._stale: set[int] = set()  # open episodes whose history state predates the model
        if ckpt is not None:
            self._restore(ckpt)
        elif self.pattern_dim:
            self._init_model(self.pattern_dim)

    @property
    def model(self) -> torch.nn.Module | None:
        return None if self.redistributor is None else self.redistributor.model

    @property
    def train_config(self):
        return None if self.redistributor is None else self.redistributor.train_config

    @property
    def open(self) -> dict[int, OpenEpisode]:
        return self.book.open

    @property
    def finished(self):
        return self.book.finished

    @property
    def early(self):
        return self.book.early

    @property
    def dropped(self):
        return self.book.dropped

    def _init_model(self, pattern_dim: int) -> None:
        self.pattern_dim = pattern_dim
        self.redistributor = retrain.build(self.config, pattern_dim, 0)
        self.store = retrain.new_store(self.redistributor, ())

    def _restore(self, ckpt: checkpoint.Checkpoint) -> None:
        if str(parse_method(ckpt.method)) != str(self.method):
            raise ValueError(f"checkpoint method {ckpt.method!r} differs from the configured method {self.config.method!r}")
        if self.config.feature_dim and self.config.feature_dim != ckpt.pattern_dim:
            raise ValueError(f"checkpoint has {ckpt.pattern_dim} features, feature_dim={self.config.feature_dim}")
        # beta applies from the first step: it scales the logits only, so the saved weights stay valid.
        try:
            red = load_redistributor(ckpt.method, ckpt.pattern_dim, ckpt.model_config, ckpt.train_config,
                                     ckpt.model_state, retrain.model_overrides(self.config))
        except (TypeError, RuntimeError, KeyError) as err:  # unknown config fields, state_dict keys or shapes
            raise ValueError(f"the saved model does not fit {ckpt.method}: {' '.join(str(err).split())}") from None
        if self.config.train_updates:
            red.train_config = retrain.train_config(self.config)
        self.redistributor, self.pattern_dim = red, ckpt.pattern_dim
        self.model_version = ckpt.model_version
        self.trained = ckpt.model_version > 0 or not red.trainable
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
        self.store = retrain.new_store(red, list(self.memory))
        for eid in ckpt.finished_ids[-FINISHED_IDS_KEPT :]:
            self.book.remember_finished(eid)

    def checkpoint(self) -> checkpoint.Checkpoint:
        """Model, memory and counters as a :class:`hrudder_core.online.checkpoint.Checkpoint`."""
        if self.redistributor is None:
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

    @property
    def cold_reason(self) -> str:
        """Why rewards are 0 now ('' when warm)."""
        if self.redistributor is None:
            return "no model yet: feature_dim unknown until the first step"
        return self.redistributor.cold_reason(self.trained, len(self.memory), self.memory.has_both_levels())

    @property
    def training(self) -> bool:
        return self.retrainer.running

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

    def step(self, episode_id, step, features, now: float = 0.0) -> StepResult:
        """The reward of step ``step`` of episode ``episode_id``.

        ``now`` (seconds, any clock) dates the episode's last activity for
        :meth:`expire`.  Raises :class:`InvalidInput` and changes nothing on bad input.

        Shape:
            features: ``(K,)``.
        """
        episode, u = self._admit(episode_id, step, features, now)
        result = self._redistribute(episode, u)
        if episode.pending is not None and len(episode.u) == episode.pending[1]:
            self._complete(episode, episode.pending[0])
        return result

    def _redistribute(self, episode: OpenEpisode, u: np.ndarray) -> StepResult:
        """``r_t = ĝ_t − ĝ_{t−1}`` (0 while cold), and the step joins the episode."""
        u_alt = counterfactual(u, self.config.action_slice, self.config.n_actions)
        memory = self.store.memory() if self.store else None  # None when empty: nothing to retrieve from
        with torch.inference_mode():  # lighter than no_grad: no version counters on the step path
            g, g_alt, episode.state = self.redistributor.predict_step(
                episode.u, u, u_alt, self._fresh_state(episode), memory)
        return self._account(episode, u, g, g_alt, u_alt is not None)

    def step_batch(self, episode_ids, steps, features, now: float = 0.0) -> list[StepResult | InvalidInput]:
        """:meth:`step` for each row, in order, with one model evaluation for each run of rows
        of different episodes (a vectorised simulator's batch); a bad row's entry is its
        :class:`InvalidInput` (nothing changed for it) and the others go on.  Equal to
        calling :meth:`step` row by row, up to float rounding of the batched read-out.
        The checks of ids, steps and features run on the whole batch at once; a row they
        do not pass goes through :meth:`step`'s own checks, for its reason.

        Shape:
            episode_ids, steps: ``(R,)``; features: ``(R, K)``.
        """
        ids, ts, x = (np.asarray(a, dtype=np.float64) for a in (episode_ids, steps, features))
        ok, u = passing_rows(ids, ts, x.reshape(len(ids), -1), self.pattern_dim, self.config.action_slice,
                             self.config.max_feature_dim)
        alt = counterfactuals(u, self.config.action_slice, self.config.n_actions)
        out: list[StepResult | InvalidInput | None] = [None] * len(ids)
        group: list[tuple[int, OpenEpisode, np.ndarray, np.ndarray | None]] = []  # rows of different episodes
        in_group: set[int] = set()
        for row, (eid, t) in enumerate(zip(ids.tolist(), ts.tolist())):
            if eid in in_group:
                self._step_group(group, out)
                group, in_group = [], set()
            try:
                if ok[row]:
                    self.poll()
                    episode, x_row = self._open(int(eid), int(t), u[row], now), u[row]
                    alt_row = None if alt is None else alt[row]
                else:
                    episode, x_row = self._admit(eid, t, x[row], now)
                    alt_row = counterfactual(x_row, self.config.action_slice, self.config.n_actions)
            except InvalidInput as err:
                out[row] = err
                continue
            group.append((row, episode, x_row, alt_row))
            in_group.add(episode.episode_id)
            if episode.pending is not None and len(episode.u) + 1 == episode.pending[1]:
                self._step_group(group, out)  # it completes: later rows see it in the memory
                group, in_group = [], set()
        if group:
            self._step_group(group, out)
        return out

    def _admit(self, episode_id, step, features, now: float) -> tuple[OpenEpisode, np.ndarray]:
        """The checks of :meth:`step`, and the episode opened; raises :class:`InvalidInput`."""
        self.poll()
        eid = check_id("episode_id", episode_id)
        t = check_id("step", step)
        u = check_features(features, self.pattern_dim, self.config.action_slice, self.config.max_feature_dim)
        return self._open(eid, t, u, now), u

    def _open(self, eid: int, t: int, u: np.ndarray, now: float) -> OpenEpisode:
        """The episode step ``t`` of ``eid`` continues, or opens (checked against the book)."""
        episode = self.book.check_step(eid, t)
        if episode is None:
            self.book.check_room(eid, self.config.max_open_episodes)
        if self.redistributor is None:
            self._init_model(u.size)
        if episode is None:
            episode = self.book.start(eid, self.memory.mean_return() if self.config.g_first == "mean" else 0.0, now)
        episode.last_seen = now
        return episode

    def _step_group(self, group: list[tuple[int, OpenEpisode, np.ndarray, np.ndarray | None]], out: list) -> None:
        """One step of each (different) episode of ``group``, evaluated together; results into ``out``."""
        u = np.stack([x for _, _, x, _ in group])
        u_alt = None if group[0][3] is None else np.stack([a for _, _, _, a in group])
        memory = self.store.memory() if self.store else None
        with torch.inference_mode():
            g, g_alt, states = self.redistributor.predict_steps(
                [e.u for _, e, _, _ in group], u, u_alt, [self._fresh_state(e) for _, e, _, _ in group], memory
            )
        cold = bool(self.cold_reason)  # the memory changes only at the group's last row, after its account
        for i, (row, episode, x, _) in enumerate(group):
            episode.state = states[i]
            out[row] = self._account(episode, x, float(g[i]), float(g_alt[i]), u_alt is not None, cold)
            if episode.pending is not None and len(episode.u) == episode.pending[1]:
                self._complete(episode, episode.pending[0])

    def _account(self, episode: OpenEpisode, u: np.ndarray, g: float, g_alt: float, has_alt: bool,
                 cold: bool | None = None) -> StepResult:
        """The step joins its episode; ``r_t = ĝ_t − ĝ_{t−1}`` (0 while ``cold``, by default
        while :attr:`cold_reason` says so)."""
        episode.u.append(u)
        if bool(self.cold_reason) if cold is None else cold:
            reward, g, g_alt = 0.0, episode.g_prev, (episode.g_prev if has_alt else math.nan)
        else:
            reward = g - episode.g_prev
            episode.g_prev = g
        episode.reward_sum += reward
        return StepResult(float(reward), float(g), float(g_alt))

    def end_episode(self, episode_id, ret, length=None, now: float = 0.0) -> EpisodeEnd | None:
        """The return ``G`` of an episode: it joins the memory.  With ``length``
        given and steps still missing, the return waits for them (steps and
        returns travel on different topics); returns the :class:`EpisodeEnd`
        when it completes now, else None."""
        self.poll()
        eid = check_id("episode_id", episode_id)
        g = check_return(eid, ret)
        if length is not None:
            length = check_id("length", length)
        episode = self.book.check_return(eid, g, length, now)
        if episode is None:
            return None
        n = len(episode.u)
        if length is not None:
            if length < n:
                self.book.drop(eid, "length_mismatch")
                raise InvalidInput(
                    "length_mismatch", f"episode {eid} announced {length} steps but {n} arrived; episode dropped"
                )
            if length > n:
                episode.pending = (g, length)
                episode.last_seen = now
                return None
        if n > self.config.capacity:
            self.book.drop(eid, "too_long")
            raise InvalidInput("too_long", f"episode {eid} has {n} steps, more than capacity={self.config.capacity}")
        return self._complete(episode, g)

    def _complete(self, episode: OpenEpisode, g: float) -> EpisodeEnd:
        self.book.close(episode.episode_id)
        stored, evicted = self.memory.add(episode.episode_id, np.stack(episode.u), g)
        if self.store is not None:
            self.store.add(stored)
            for old in evicted:
                self.store.remove(old)
        self.retrainer.added(stored)
        self.retrainer.evicted(evicted)
        self.episodes_seen += 1
        self._since_train += 1
        end = EpisodeEnd(
            episode.episode_id, len(episode.u), g, g - episode.reward_sum, episode.g_prev, episode.g_first, len(evicted)
        )
        self.completed.append(end)
        if g > self._best_return:
            self._retrain_wanted |= self.config.retrain_trigger == "new-best" and self._best_return > -math.inf
            self._best_return = g
        if self.config.retrain_every and (self._since_train >= self.config.retrain_every or self._retrain_wanted):
            self._start_retrain()
        return end

    def pop_completed(self) -> list[EpisodeEnd]:
        """Episodes finished since the last call (also those completed by a late step)."""
        out = list(self.completed)
        self.completed.clear()
        return out

    def expire(self, now: float, timeout_s: float | None = None) -> list[InvalidInput]:
        """Drop open episodes idle for more than ``timeout_s`` (default: the configuration's
        ``episode_timeout_s``; reason ``timeout``) and returns still waiting for their
        episode after as long (``unknown_episode``)."""
        return self.book.expire(now, self.config.episode_timeout_s if timeout_s is None else timeout_s)

    def _start_retrain(self) -> None:
        if self.retrainer.busy or self.redistributor is None:
            return
        version = self.model_version + 1
        uses_memory = self.redistributor.uses_memory
        # Reset before an inline retrain swaps itself in; kept when there is nothing to learn from yet.
        since, self._since_train, wanted, self._retrain_wanted = self._since_train, 0, self._retrain_wanted, False
        init = self.model.state_dict() if self.config.retrain_init == "warm" and self.trained else None
        if not self.retrainer.start(self.memory, uses_memory, self.pattern_dim, version, self.poll, init):
            self._since_train, self._retrain_wanted = since, wanted  # try again after the next episode

    def poll(self) -> bool:
        """Swap in a finished retrain (called at the start of every step and return)."""
        landed = self.retrainer.take()
        if landed is None:
            return False
        self.redistributor, self.store, self.model_version = landed
        self.trained = True
        # Open episodes carry history under the old model: each one's is recomputed under the
        # new one at its next step (all at once here would stall this step by one history
        # pass per open episode).
        self._stale = set(self.open)
        return True

    def _fresh_state(self, episode: OpenEpisode):
        """The episode's history state under the current model (see :meth:`poll`)."""
        if episode.episode_id in self._stale:
            self._stale.discard(episode.episode_id)
            if episode.u:
                with torch.no_grad():
                    episode.state = self.redistributor.history_state(episode.u, episode.state)
        return episode.state

    def wait_for_training(self, timeout: float | None = None) -> bool:
        """Block until a running retrain finished (tests, shutdown), swap it in, and wait for its
        thread to end; ``timeout`` bounds the whole. True when no retrain thread is left, the
        condition for the interpreter to exit cleanly (:meth:`Retrainer.join`)."""
        until = retrain.deadline(timeout)
        self.retrainer.wait(timeout)
        self.poll()
        return self.retrainer.join(retrain.time_left(until))


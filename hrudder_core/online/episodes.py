"""Input checks and the bookkeeping of episodes in flight (torch-free).

Steps and returns arrive on different topics, in any interleaving: an
episode is *open* while its steps arrive, its return may come *early*
(before its first step: it waits, oldest out, until the episode starts) or
*pending* (before its last step), and a *finished* id is remembered to tell
a late duplicate from an unknown episode.  :class:`EpisodeBook` keeps these
three tables and checks each arrival against them; :class:`InvalidInput`
names what is wrong with a short ``reason`` code and leaves every table
unchanged.

:class:`InvalidInput` lives here so that the torch-free readers of recorded
runs (topic packing, ``bag info``, ``bag to-dataset``) can raise and catch it
without importing the model code.
"""

from __future__ import annotations

import math
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

#: How many finished episode ids are remembered, to tell a late duplicate from an unknown id.
FINISHED_IDS_KEPT = 10_000
#: Returns that arrived before any step of their episode, kept (oldest out) until it starts.
EARLY_RETURNS_KEPT = 1_000
#: The largest id or step the float64 packing of the topics carries exactly (2^53); beyond it
#: neighbouring integers share one float and an id no longer fits the state file's int64.
MAX_EXACT_INTEGER = 2**53
FLOAT32_MAX = float(np.finfo(np.float32).max)


class InvalidInput(ValueError):
    """Bad input; ``reason`` is a short code (counted in diagnostics)."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class StepResult(NamedTuple):
    """The reward ``r_t`` of one step and the predictions ``ĝ_t(a_t)``, ``ĝ_t(ā_t)`` it came from."""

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
class OpenEpisode:
    """An episode whose steps are arriving."""

    episode_id: int
    g_first: float  # ĝ_{-1}
    g_prev: float
    last_seen: float
    u: list[np.ndarray] = field(default_factory=list)
    state: Any = None  # the model's history state after the last step (Redistributor.predict_step)
    reward_sum: float = 0.0  # float64 accumulation of r_t
    pending: tuple[float, int] | None = None  # (G, length) of a return that arrived before its last step


def check_id(name: str, value) -> int:
    """``value`` as an integer in ``[0, 2^53]`` (``episode_id``, ``step``, ``length``: exactly
    representable in the float64 packing), else :class:`InvalidInput`."""
    try:
        f = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InvalidInput(f"bad_{name}", f"{name} {value!r} is not a number") from None
    if not math.isfinite(f) or f != int(f) or f < 0:
        raise InvalidInput(f"bad_{name}", f"{name} {f!r} is not a non-negative integer")
    if f > MAX_EXACT_INTEGER:
        raise InvalidInput(f"bad_{name}", f"{name} {f!r} is above 2^53, not exact in the float64 packing")
    return int(f)


def check_return(eid: int, ret) -> float:
    """The return ``G`` of episode ``eid`` as a finite float, else :class:`InvalidInput`."""
    try:
        g = float(ret)
    except (TypeError, ValueError):
        raise InvalidInput("bad_return", f"return {ret!r} of episode {eid} is not a number") from None
    if not math.isfinite(g):
        raise InvalidInput("non_finite", f"return {g!r} of episode {eid}")
    if abs(g) > FLOAT32_MAX:  # the memory's values are float32: it would be inf there
        raise InvalidInput("bad_return", f"return {g!r} of episode {eid} is beyond the float32 range")
    return g


def check_features(features, pattern_dim: int, action_slice: tuple[int, ...], max_dim: int = 0) -> np.ndarray:
    """The step's features as float32, checked: flat, ``pattern_dim`` long (0 = any length up to
    ``max_dim``, when given), finite, a one-hot action in ``action_slice`` (when known).

    Shape:
        features: ``(K,)``; out: ``(K,)`` float32.
    """
    x = np.asarray(features, dtype=np.float64)
    if x.ndim != 1:
        raise InvalidInput("wrong_length", f"features must be a flat vector, got shape {x.shape}")
    if pattern_dim and x.size != pattern_dim:
        raise InvalidInput("wrong_length", f"{x.size} features, expected feature_dim={pattern_dim}")
    if not pattern_dim and max_dim and x.size > max_dim:  # K is inferred from this message: bound it first
        raise InvalidInput("wrong_length", f"{x.size} features, more than max_feature_dim={max_dim}")
    if x.size == 0:
        raise InvalidInput("wrong_length", "no features")
    with np.errstate(over="ignore"):  # what is stored: a float64 beyond the float32 range becomes inf here
        u = x.astype(np.float32)
    if not math.isfinite(u.sum(dtype=np.float64)):  # one reduction on the common path; NaN and ±inf propagate
        i = int(np.flatnonzero(~np.isfinite(u))[0])
        raise InvalidInput("non_finite", f"feature {i} is {float(x[i])!r} (not finite as float32)")
    s = action_slice
    if s:
        if s[1] > x.size:
            raise InvalidInput("wrong_length", f"{x.size} features cannot hold action_slice={list(s)}")
        one_hot = x[s[0] : s[1]]
        if np.count_nonzero(one_hot) != 1 or one_hot.sum() != 1.0:
            raise InvalidInput("bad_action", f"action features {one_hot.tolist()} are not one-hot")
    return u


def passing_rows(ids: np.ndarray, steps: np.ndarray, features: np.ndarray, pattern_dim: int,
                 action_slice: tuple[int, ...], max_dim: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The rows of a batch that pass :func:`check_id` (id and step) and :func:`check_features`,
    found with whole-array operations, and every row's features as float32.  It never passes a
    row the scalar checks refuse; a row it does not pass goes through them for its reason.

    Shape:
        ids, steps: ``(R,)`` float64; features: ``(R, K)`` float64; out: ``(R,)`` bool, ``(R, K)`` float32.
    """
    rows, k = features.shape
    with np.errstate(over="ignore", invalid="ignore"):
        u = features.astype(np.float32)
        ok = np.ones(rows, bool)
        for x in (ids, steps):
            ok &= np.isfinite(x) & (x >= 0) & (x <= MAX_EXACT_INTEGER) & (x == np.floor(x))
        if k == 0 or (pattern_dim and k != pattern_dim) or (not pattern_dim and max_dim and k > max_dim):
            return np.zeros(rows, bool), u
        ok &= np.isfinite(u.sum(axis=1, dtype=np.float64))
        if action_slice:
            if action_slice[1] > k:
                return np.zeros(rows, bool), u
            one_hot = features[:, action_slice[0] : action_slice[1]]
            ok &= (np.count_nonzero(one_hot, axis=1) == 1) & (one_hot.sum(axis=1) == 1.0)
    return ok, u


def counterfactuals(u: np.ndarray, action_slice: tuple[int, ...], n_actions: int) -> np.ndarray | None:
    """:func:`counterfactual` of each row (the same numbers), in whole-array operations.

    Shape:
        u: ``(R, K)``; out: ``(R, K)``.
    """
    s = action_slice
    if not s:
        return None
    alt = u.copy()
    a = np.argmax(u[:, s[0] : s[1]], axis=1)
    alt[:, s[0] : s[1]] = 0.0
    alt[np.arange(u.shape[0]), s[0] + (a + 1) % n_actions] = 1.0
    return alt


def counterfactual(u: np.ndarray, action_slice: tuple[int, ...], n_actions: int) -> np.ndarray | None:
    """``u`` with action ``a`` replaced by ``(a + 1) mod n_actions``; None when the slice is unknown.

    Shape:
        u: ``(K,)``; out: ``(K,)``.
    """
    s = action_slice
    if not s:
        return None
    alt = u.copy()
    a = int(np.argmax(u[s[0] : s[1]]))
    alt[s[0] : s[1]] = 0.0
    alt[s[0] + (a + 1) % n_actions] = 1.0
    return alt


class EpisodeBook:
    """The open, early and finished episodes, and the count of dropped ones by reason."""

    def __init__(self) -> None:
        self.open: dict[int, OpenEpisode] = {}
        self.finished: OrderedDict[int, None] = OrderedDict()
        # Returns travel on their own topic and may overtake their steps when
        # the node lags: they wait here (until expire()) for the episode to start.
        self.early: OrderedDict[int, tuple[float, int, float]] = OrderedDict()
        self.dropped: Counter[str] = Counter()  # episodes dropped (timeouts, bad returns)

    def check_step(self, eid: int, t: int) -> OpenEpisode | None:
        """The open episode step ``t`` continues (None: ``t = 0`` starts one); raises on a bad step."""
        episode = self.open.get(eid)
        if episode is None:
            if eid in self.finished:
                raise InvalidInput("finished_episode", f"step {t} of episode {eid}, which has already ended")
            if t != 0:
                raise InvalidInput(
                    "missed_start", f"episode {eid} starts at step {t}, not 0 (began before this node was ready?)"
                )
            return None
        expected = len(episode.u)
        if t < expected:
            raise InvalidInput("duplicate_step", f"episode {eid} step {t} again (next expected {expected})")
        if t > expected:
            raise InvalidInput("out_of_order", f"episode {eid} step {t} skips ahead of expected step {expected}")
        if episode.pending is not None and t >= episode.pending[1]:
            raise InvalidInput("past_end", f"episode {eid} step {t} beyond its announced length {episode.pending[1]}")
        return episode

    def check_room(self, eid: int, max_open: int) -> None:
        """Raise ``too_many_open`` when a new episode ``eid`` would exceed ``max_open`` open episodes."""
        if len(self.open) >= max_open:
            raise InvalidInput("too_many_open", f"episode {eid} would be open episode {max_open + 1}, over max_open_episodes")

    def start(self, eid: int, g_first: float, now: float) -> OpenEpisode:
        """Open episode ``eid`` with ``ĝ_{−1} = g_first``; a return that came early becomes pending."""
        episode = self.open[eid] = OpenEpisode(eid, g_first, g_first, now)
        if eid in self.early:
            episode.pending = self.early.pop(eid)[:2]
        return episode

    def check_return(self, eid: int, g: float, length: int | None, now: float) -> OpenEpisode | None:
        """The open episode a return belongs to; None when it was kept as early.  Raises on a bad return."""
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
        return episode

    def close(self, eid: int) -> None:
        """Episode ``eid`` is finished (completed or dropped)."""
        del self.open[eid]
        self.remember_finished(eid)

    def remember_finished(self, eid: int) -> None:
        self.finished[eid] = None
        while len(self.finished) > FINISHED_IDS_KEPT:
            self.finished.popitem(last=False)

    def drop(self, eid: int, reason: str) -> None:
        self.close(eid)
        self.dropped[reason] += 1

    def expire(self, now: float, timeout_s: float) -> list[InvalidInput]:
        """Drop open episodes idle for more than ``timeout_s`` (reason ``timeout``) and
        returns still waiting for their episode after as long (``unknown_episode``)."""
        dropped = []
        for eid in [eid for eid, e in self.open.items() if now - e.last_seen > timeout_s]:
            self.drop(eid, "timeout")
            dropped.append(InvalidInput("timeout", f"episode {eid} idle > {timeout_s} s; dropped"))
        for eid in [eid for eid, (_, _, seen) in self.early.items() if now - seen > timeout_s]:
            g = self.early.pop(eid)[0]
            self.dropped["unknown_episode"] += 1
            dropped.append(InvalidInput("unknown_episode", f"return {g} for episode {eid}, of which no step arrived"))
        return dropped

"""The online redistributor's memory: finished episodes, bounded in patterns,
and the merged stored patterns of eq. 1 kept up to date incrementally.

Two layers, because they change for different reasons:

* :class:`EpisodeMemory` holds the finished episodes themselves (their
  state-action patterns ``u (T_i, K)`` and return ``G_i``), bounded by
  ``capacity`` patterns ``Σ_i T_i``.  It is what a retrain learns from and
  what a state file saves: the raw patterns ``v = [v_h ; u]`` depend on the
  model's learned history, so they are derived, not stored.
* :class:`MergedStore` holds, for one model, the distinct raw patterns of all
  stored episodes with ``k`` (copies) and ``Σ G`` (float64), and their mapped
  keys ``m(v)``.  ``k`` copies with returns ``G_1..G_k`` are one pattern with
  logit bias ``log k`` and value ``mean(G)`` (exact, see
  :func:`hrudder_core.models.memory.merge_identical`).  Adding or evicting an
  episode touches only its ``T_i`` rows, so the store always equals one built
  from scratch from the same episodes (:meth:`MergedStore.build`), which the
  tests check.

Eviction policies (when an episode would exceed ``capacity``):

* ``fifo``: evict the oldest episodes first.
* ``balanced``: split the memory (with the new episode) into *high*
  (``G > mean G``) and *low* returns; evict the oldest episode of the side
  holding more patterns.  Rare successes (5 % under a random key-chest agent)
  then stay while the plentiful failures rotate, so the memory keeps both
  return levels that eq. 1 needs to discriminate.
"""

from __future__ import annotations

from collections import Counter, OrderedDict
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np
import torch
from torch import Tensor

from hrudder_core.models.hopfield import StoredMemory


@dataclass(frozen=True)
class StoredEpisode:
    """A finished episode in the memory.

    Attributes:
        seq: the memory's own running number (unique, increasing).
        episode_id: the id the episode arrived with.
        u: ``(T, K)`` float32 state-action patterns.
        ret: the return ``G``.
    """

    seq: int
    episode_id: int
    u: np.ndarray
    ret: float

    def __len__(self) -> int:
        return self.u.shape[0]


class EpisodeMemory:
    """Finished episodes in arrival order, at most ``capacity`` patterns.

    ``capacity`` and ``eviction`` (one of :data:`hrudder_core.online.config.EVICTIONS`) are validated where
    they are declared, by :class:`hrudder_core.online.config.OnlineConfig`."""

    def __init__(self, capacity: int, eviction: str = "balanced"):
        self.capacity = capacity
        self.eviction = eviction
        self.episodes: OrderedDict[int, StoredEpisode] = OrderedDict()
        self.n_patterns = 0
        self.next_seq = 0
        # Kept up to date on every add/pop, since every step asks for them.
        self._levels: Counter[float] = Counter()
        self._return_sum = 0.0

    def __len__(self) -> int:
        return len(self.episodes)

    def __iter__(self):
        return iter(self.episodes.values())

    def returns(self) -> np.ndarray:
        return np.array([e.ret for e in self.episodes.values()], dtype=np.float64)

    def mean_return(self) -> float:
        """``ĝ_{-1}``: the mean return over stored episodes (0 when empty)."""
        return self._return_sum / len(self.episodes) if self.episodes else 0.0

    def has_both_levels(self) -> bool:
        """Whether the stored returns differ (eq. 1 can only discriminate then)."""
        return len(self._levels) > 1

    def _count(self, episode: StoredEpisode, sign: int) -> None:
        self._levels[episode.ret] += sign
        if self._levels[episode.ret] == 0:
            del self._levels[episode.ret]
        self.n_patterns += sign * len(episode)
        # Re-summed when the memory empties, so float rounding cannot pile up.
        self._return_sum = self._return_sum + sign * episode.ret if self.episodes else 0.0

    def add(self, episode_id: int, u: np.ndarray, ret: float) -> tuple[StoredEpisode, list[StoredEpisode]]:
        """Store an episode; returns it and the episodes evicted to make room."""
        if u.ndim != 2 or u.shape[0] < 1:
            raise ValueError(f"an episode's patterns must be (T >= 1, K), got shape {u.shape}")
        if u.shape[0] > self.capacity:
            raise ValueError(f"an episode of {u.shape[0]} steps exceeds capacity={self.capacity} patterns")
        episode = StoredEpisode(self.next_seq, int(episode_id), np.ascontiguousarray(u, np.float32), float(ret))
        self.next_seq += 1
        evicted = []
        while self.n_patterns + len(episode) > self.capacity:
            evicted.append(self._pop(self._victim(episode)))
        self.episodes[episode.seq] = episode
        self._count(episode, +1)
        return episode, evicted

    def restore(self, episode: StoredEpisode) -> None:
        """Put back an episode loaded from a state file (no eviction: it was within capacity)."""
        self.episodes[episode.seq] = episode
        self._count(episode, +1)
        self.next_seq = max(self.next_seq, episode.seq + 1)

    def _victim(self, incoming: StoredEpisode) -> int:
        oldest = next(iter(self.episodes))
        if self.eviction == "fifo":
            return oldest
        mean = (self.returns().sum() + incoming.ret) / (len(self.episodes) + 1)
        high = [e for e in self.episodes.values() if e.ret > mean]
        low = [e for e in self.episodes.values() if e.ret <= mean]
        n_high = sum(map(len, high)) + (len(incoming) if incoming.ret > mean else 0)
        n_low = sum(map(len, low)) + (len(incoming) if incoming.ret <= mean else 0)
        side = high if n_high > n_low else low
        return side[0].seq if side else oldest

    def _pop(self, seq: int) -> StoredEpisode:
        episode = self.episodes.pop(seq)
        self._count(episode, -1)
        return episode


@dataclass(frozen=True)
class StoreArrays:
    """A :class:`MergedStore` as plain arrays, to cross a process boundary without pickling a model.

    Attributes:
        seqs, lengths: ``(E,)`` int64, the held episodes (in the order they were added) and their lengths.
        raw: ``(Σ T_i, D)`` float32, each held episode's raw patterns, concatenated in ``seqs`` order.
        rows: ``(U, D)`` float32, the distinct raw patterns in row order.
        keys: ``(U, d)`` float32, their mapped keys ``m(v)``.
        counts: ``(U,)`` int64 ``k``; sums: ``(U,)`` float64 ``Σ G`` (of ``value_fn(G, T)`` where the store has one).
    """

    seqs: np.ndarray
    lengths: np.ndarray
    raw: np.ndarray
    rows: np.ndarray
    keys: np.ndarray
    counts: np.ndarray
    sums: np.ndarray


def _row_bytes(rows: np.ndarray) -> list[bytes]:
    """Each row's bytes (``row.tobytes()``), in one call: the key of a raw pattern in the index.

    Shape:
        rows: ``(n, D)`` float32.
    """
    rows = np.ascontiguousarray(rows, np.float32)
    return rows.view(np.dtype((np.void, rows.dtype.itemsize * rows.shape[1]))).ravel().tolist()


def key_buffer(rows: int, dim: int) -> Tensor:
    """Zeros for ``rows`` keys of width ``dim``, laid out key-component-major: a ``(dim, rows)``
    row-major buffer seen as ``(rows, dim)``.

    Why: the online step's eq. 1 product ``q · Kᵀ`` for its two queries then reads ``Kᵀ``
    (``memory().keys.T``, a ``(d, U)`` view with leading dimension ``rows``) as a plain
    row-major matrix.  With row-major keys the GEMM takes its transposed-operand path,
    which at ``M = 2`` queries and ``d = 22`` reads the same bytes 2.5-3 x slower
    (``bench/node_latency.py``, README *Measured*).  The price is paid when an episode is
    filed: each new key is a strided store of ``d`` floats, once, where every step reads
    every key.

    Shape:
        out: ``(rows, dim)`` with strides ``(1, rows)``.
    """
    return torch.zeros(dim, rows).T


#: ``(T, K) -> (T, D)`` raw patterns of one episode under the current model.
PatternFn = Callable[[np.ndarray], Tensor]
#: ``(n, D) -> (n, d)`` mapped keys ``m(v)``.
EmbedFn = Callable[[Tensor], Tensor]
#: ``(G, T) -> the value each of an episode's patterns carries`` (None: ``G``).
ValueFn = Callable[[float, int], float]


class MergedStore:
    """Distinct raw patterns with multiplicity and return sum, plus their
    mapped keys, in growable buffers (amortised O(1) per added pattern).

    ``memory()`` is a :class:`StoredMemory` view of the first ``U`` rows,
    which :meth:`hrudder_core.models.hopfield.HopfieldRUDDER.retrieve` reads.
    """

    def __init__(self, pattern_fn: PatternFn, embed_fn: EmbedFn, value_fn: ValueFn | None = None):
        self.pattern_fn = pattern_fn
        self.embed_fn = embed_fn
        self.value_fn = value_fn
        self.index: dict[bytes, int] = {}
        self.rows: list[bytes] = []
        self.counts = np.zeros(0, dtype=np.int64)
        self.sums = np.zeros(0, dtype=np.float64)
        self.keys: Tensor | None = None
        self.values = torch.zeros(0)
        self.log_counts = torch.zeros(0)
        self.episodes: set[int] = set()  # seqs of the episodes it holds
        # Each held episode's raw patterns, so that evicting it does not run the history again
        # (a Python loop over its steps for reset-max: ~2 ms for 32 steps).
        self._raw: dict[int, np.ndarray] = {}

    @classmethod
    def build(cls, pattern_fn: PatternFn, embed_fn: EmbedFn, episodes: Iterable[StoredEpisode],
              value_fn: ValueFn | None = None) -> "MergedStore":
        store = cls(pattern_fn, embed_fn, value_fn)
        for episode in episodes:
            store.add(episode)
        return store

    def to_arrays(self) -> StoreArrays:
        """Everything the store holds, as arrays (:meth:`from_arrays` is the inverse)."""
        u = len(self.rows)
        seqs = np.fromiter(self._raw, np.int64, len(self._raw))
        raws = list(self._raw.values())
        dim = raws[0].shape[1] if raws else 0
        return StoreArrays(
            seqs=seqs,
            lengths=np.array([r.shape[0] for r in raws], np.int64),
            raw=np.concatenate(raws) if raws else np.zeros((0, dim), np.float32),
            rows=np.frombuffer(b"".join(self.rows), np.float32).reshape(u, dim),
            keys=np.zeros((0, 0), np.float32) if self.keys is None else self.keys[:u].numpy().copy(),
            counts=self.counts[:u].copy(),
            sums=self.sums[:u].copy(),
        )

    @classmethod
    def from_arrays(cls, pattern_fn: PatternFn, embed_fn: EmbedFn, arrays: StoreArrays,
                    value_fn: ValueFn | None = None) -> "MergedStore":
        """The store ``arrays`` describe, for the model whose functions are given (the one that
        made them: the rows are not recomputed; ``value_fn`` as it was built with).  A few
        whole-array calls and no Python loop over patterns, so that a thread building it barely
        holds the GIL."""
        store = cls(pattern_fn, embed_fn, value_fn)
        u, dim = arrays.rows.shape
        if u == 0:
            return store
        store.rows = _row_bytes(arrays.rows)
        store.index = dict(zip(store.rows, range(u)))
        store.reserve(u, arrays.keys.shape[1])
        store.keys[:u] = torch.from_numpy(arrays.keys)
        store.counts[:u], store.sums[:u] = arrays.counts, arrays.sums
        store._refresh(np.arange(u))
        ends = np.cumsum(arrays.lengths)[:-1]
        store._raw = dict(zip(arrays.seqs.tolist(), np.split(arrays.raw, ends)))
        store.episodes = set(store._raw)
        return store

    def __len__(self) -> int:
        return len(self.rows)

    def memory(self) -> StoredMemory:
        """The first ``U`` rows as eq. 1's memory: keys ``m(y_u)``, values ``Σ G / k``, logit bias ``log k``
        (and the live index of the raw patterns' bytes).

        Shape:
            keys: ``(U, d)``; values, log_counts: ``(U,)``.

        Raises ``ValueError`` before the first pattern is added: until then the key width ``d``
        is unknown (a store emptied again keeps its width and gives ``U = 0``).
        """
        if self.keys is None:
            raise ValueError("the store has never held a pattern, so it has no memory yet (key width unknown)")
        u = len(self.rows)
        return StoredMemory(self.keys[:u], self.values[:u], self.log_counts[:u], self.index)

    def reserve(self, needed: int, dim: int | None = None) -> None:
        """Room for ``needed`` rows in every buffer (capacity doubles); ``dim``: the key width,
        which the first keys fix (until then the store holds no key buffer)."""
        size = self.counts.shape[0]
        if needed > size:
            new = max(needed, 2 * size, 64)
            self.counts = np.concatenate([self.counts, np.zeros(new - size, np.int64)])
            self.sums = np.concatenate([self.sums, np.zeros(new - size, np.float64)])
            values, log_counts = torch.zeros(new), torch.zeros(new)
            values[:size], log_counts[:size] = self.values, self.log_counts
            self.values, self.log_counts = values, log_counts
            if self.keys is not None:
                keys = key_buffer(new, self.keys.shape[1])
                keys[:size] = self.keys
                self.keys = keys
        if self.keys is None and dim is not None:
            self.keys = key_buffer(self.counts.shape[0], dim)

    def _refresh(self, rows: np.ndarray) -> None:
        """Recompute value and logit bias of ``rows`` exactly as ``merge_identical`` does."""
        counts = torch.from_numpy(self.counts[rows])
        self.values[rows] = torch.from_numpy(self.sums[rows] / self.counts[rows]).float()
        self.log_counts[rows] = counts.float().log()

    def _value(self, episode: StoredEpisode) -> float:
        return episode.ret if self.value_fn is None else self.value_fn(episode.ret, len(episode))

    def _rows_of(self, episode: StoredEpisode, raw: np.ndarray | None) -> tuple[Tensor, list[bytes]]:
        if raw is None:
            with torch.no_grad():
                v = self.pattern_fn(episode.u).contiguous()
        else:
            v = torch.from_numpy(np.ascontiguousarray(raw, np.float32))
        return v, _row_bytes(v.numpy())

    def add(self, episode: StoredEpisode, raw: np.ndarray | None = None) -> None:
        """Count the episode's ``T`` raw patterns in; embed only the new distinct ones.
        ``raw``: its raw patterns ``(T, D)`` when computed elsewhere by ``pattern_fn``'s model
        (the retraining process), else they are computed here."""
        v, rows = self._rows_of(episode, raw)
        value = self._value(episode)
        # The new distinct patterns are embedded and checked before anything is counted in, so
        # that a bad key width leaves the store as it was.
        fresh_at: dict[bytes, int] = {}  # each new distinct pattern's first step, in step order
        for j, key in enumerate(rows):
            if key not in self.index:
                fresh_at.setdefault(key, j)
        first = len(self.rows)
        if fresh_at:
            with torch.no_grad():
                new_keys = self.embed_fn(v[list(fresh_at.values())])
            if self.keys is not None and self.keys.shape[1] != new_keys.shape[1]:
                if first:
                    raise ValueError(
                        f"embed_fn gave keys of width {new_keys.shape[1]}; the store's keys have {self.keys.shape[1]}"
                    )
                self.keys = None  # an emptied store takes the width of its next keys
            self.rows.extend(fresh_at)
            self.index.update(zip(fresh_at, range(first, len(self.rows))))
            self.reserve(len(self.rows), new_keys.shape[1])
            self.keys[first : len(self.rows)] = new_keys
        touched = set()
        for key in rows:
            i = self.index[key]
            self.counts[i] += 1
            self.sums[i] += value
            touched.add(i)
        self._refresh(np.fromiter(touched, np.int64))
        self.episodes.add(episode.seq)
        self._raw[episode.seq] = v.numpy()

    def remove(self, episode: StoredEpisode) -> None:
        """Count the episode's patterns out; rows left with ``k = 0`` go."""
        if episode.seq not in self.episodes:
            raise KeyError(f"episode seq {episode.seq} is not in the store")
        rows = _row_bytes(self._raw.pop(episode.seq))
        value = self._value(episode)
        for key in rows:
            i = self.index[key]
            self.counts[i] -= 1
            self.sums[i] -= value
        self.episodes.discard(episode.seq)
        # Swap-remove from the highest index down, so a moved row is never one still to remove.
        for i in sorted({self.index[key] for key in set(rows) if self.counts[self.index[key]] == 0}, reverse=True):
            self._swap_remove(i)
        alive = np.array(sorted({self.index[key] for key in set(rows) if key in self.index}), dtype=np.int64)
        if alive.size:
            self._refresh(alive)

    def _swap_remove(self, i: int) -> None:
        last = len(self.rows) - 1
        del self.index[self.rows[i]]
        if i != last:
            moved = self.rows[last]
            self.rows[i] = moved
            self.index[moved] = i
            self.counts[i], self.sums[i] = self.counts[last], self.sums[last]
            self.keys[i], self.values[i], self.log_counts[i] = self.keys[last], self.values[last], self.log_counts[last]
        self.rows.pop()
        self.counts[last], self.sums[last] = 0, 0.0

    def contents(self) -> dict[bytes, tuple[int, float]]:
        """``raw pattern bytes -> (k, Σ G)``: what a from-scratch build must equal."""
        return {row: (int(self.counts[i]), float(self.sums[i])) for i, row in enumerate(self.rows)}


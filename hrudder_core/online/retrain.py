"""Retraining the online model on a snapshot of its memory, and the swap.

Every ``retrain_every`` finished episodes a fresh model (initialised from
``derive_seed("online-init", seed, version)``, or warm from the running
model's weights) is trained on every episode of the memory (of any length:
zero-padded, with a mask of the real steps, see
:mod:`hrudder_core.models.padding`), with minibatches from
``derive_seed("online-train", seed, version)``, and its merged store is
built from the snapshot.  In the background all of it runs in a spawned
process (:class:`TrainingProcess`, at a lower CPU priority than the node):
the snapshot (:class:`MemorySnapshot`) and any warm-start weights go there
as arrays; the trained ``state_dict`` and the merged store
(:class:`hrudder_core.online.store.StoreArrays`) come back as arrays; no model
is pickled.  The process then files, on request, the raw patterns of the
episodes that arrived since the snapshot under the new model.  A thread of
the caller only waits, ships arrays and rebuilds the store from its arrays
in a few whole-array calls, so the step path shares neither a core nor, for
more than moments, the GIL with retraining.  The caller swaps the result in
with :meth:`Retrainer.take`, which first applies to the new store the
episodes that arrived (with the patterns the process filed) or left since the
snapshot, so a step never waits for training.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from hrudder_core.models import Redistributor, build_redistributor, resolve_configs
from hrudder_core.models.padding import pad_episodes
from hrudder_core.models.training import TrainConfig
from hrudder_core.online.config import OnlineConfig
from hrudder_core.online.store import EpisodeMemory, MergedStore, StoredEpisode
from hrudder_core.seeding import derive_seed

#: The retraining process runs this much nicer than the node: on a busy machine the step path
#: gets the CPU first (the scheduler's weight for nice 10 is about a tenth of nice 0's).
RETRAIN_NICENESS = 10
#: How long a finished retrain waits for the process to file the episodes that arrived meanwhile;
#: after it, :meth:`Retrainer.take` files one per call itself, so the hand-over always comes
#: (arrivals cannot outpace it: an episode has steps, each a call).
FILING_WAIT_S = 0.5


def deadline(timeout: float | None) -> float | None:
    """``timeout`` seconds from now on the monotonic clock; None (no bound) for None."""
    return None if timeout is None else time.monotonic() + timeout


def time_left(deadline: float | None) -> float | None:
    """Seconds until ``deadline``, never negative; None (no bound) for None."""
    return None if deadline is None else max(0.0, deadline - time.monotonic())


def model_overrides(config: OnlineConfig) -> dict:
    """The architecture fields the online configuration sets (``beta``; 0 = the method's default)."""
    return {"beta": config.beta} if config.beta > 0 else {}


def train_overrides(config: OnlineConfig) -> dict:
    """The training fields the online configuration sets (``updates``; 0 = the method's default)."""
    return {"updates": config.train_updates} if config.train_updates > 0 else {}


def build(config: OnlineConfig, pattern_dim: int, version: int) -> Redistributor:
    """A fresh model of the configured method on ``pattern_dim`` features, in eval mode,
    initialised from a generator seeded by ``(seed, version)``."""
    gen = torch.Generator().manual_seed(derive_seed("online-init", config.seed, version))
    red = build_redistributor(config.parsed_method, pattern_dim, gen, model_overrides(config), train_overrides(config))
    red.model.eval()
    return red


def train_config(config: OnlineConfig) -> TrainConfig:
    """The training configuration of the configured method with the online overrides."""
    return resolve_configs(config.parsed_method, model_overrides(config), train_overrides(config))[1]


def new_store(red: Redistributor, episodes) -> MergedStore | None:
    """The merged store of ``episodes`` under ``red``'s model; None for a model without memory."""
    functions = red.store_functions()
    return None if functions is None else MergedStore.build(*functions, episodes, red.pattern_value)


def trainable_snapshot(memory: EpisodeMemory) -> list[StoredEpisode]:
    """The episodes a retrain learns from: all of the memory, of any length."""
    return list(memory)


@dataclass(frozen=True)
class TrainingArrays:
    """What a retrain learns from, as plain arrays.

    Attributes:
        u: ``(E, T, K)`` the episodes' patterns, zero-padded to the longest.
        mask: ``(E, T)`` bool, the real steps; None when all episodes have length T.
        returns: ``(E,)`` float32.
        init_state: a warm start's ``state_dict`` as arrays; None for a fresh initialisation.
    """

    u: np.ndarray
    mask: np.ndarray | None
    returns: np.ndarray
    init_state: dict[str, np.ndarray] | None = None


@dataclass(frozen=True)
class MemorySnapshot:
    """The memory's episodes as a few flat arrays (cheap to take and to send: one
    concatenation, no per-episode objects), from which the retraining process rebuilds them.

    Attributes:
        seqs, episode_ids, lengths: ``(E,)`` int64.
        patterns: ``(Σ T_i, K)`` float32, the episodes' patterns concatenated in order.
        returns: ``(E,)`` float64.
    """

    seqs: np.ndarray
    episode_ids: np.ndarray
    lengths: np.ndarray
    patterns: np.ndarray
    returns: np.ndarray

    @classmethod
    def of(cls, episodes: list[StoredEpisode]) -> "MemorySnapshot":
        return cls(
            seqs=np.array([e.seq for e in episodes], np.int64),
            episode_ids=np.array([e.episode_id for e in episodes], np.int64),
            lengths=np.array([len(e) for e in episodes], np.int64),
            patterns=np.concatenate([e.u for e in episodes]),
            returns=np.array([e.ret for e in episodes], np.float64),
        )

    def episodes(self) -> list[StoredEpisode]:
        parts = np.split(self.patterns, np.cumsum(self.lengths)[:-1])
        return [StoredEpisode(int(s), int(i), u, float(g))
                for s, i, u, g in zip(self.seqs, self.episode_ids, parts, self.returns)]

    def training_arrays(self, init_state: dict[str, np.ndarray] | None = None) -> TrainingArrays:
        """All episodes, zero-padded with a mask (:func:`hrudder_core.models.padding.pad_episodes`)."""
        u, mask = pad_episodes([torch.from_numpy(e.u) for e in self.episodes()])
        return TrainingArrays(u.numpy(), None if mask is None else mask.numpy(),
                              self.returns.astype(np.float32), init_state)


def train_model(config: OnlineConfig, arrays: TrainingArrays, pattern_dim: int, version: int) -> Redistributor:
    """Retrain ``version``: a model, fresh or warm from ``arrays.init_state``, trained on ``arrays``."""
    red = build(config, pattern_dim, version)
    if arrays.init_state is not None:
        red.model.load_state_dict({name: torch.from_numpy(a) for name, a in arrays.init_state.items()})
    gen = torch.Generator().manual_seed(derive_seed("online-train", config.seed, version))
    mask = None if arrays.mask is None else torch.from_numpy(arrays.mask)
    red.train(torch.from_numpy(arrays.u), torch.from_numpy(arrays.returns), gen, mask)
    red.model.eval()
    return red


def retrain_snapshot(config: OnlineConfig, snapshot: MemorySnapshot, pattern_dim: int, version: int,
                     init_state: dict[str, np.ndarray] | None = None) -> tuple[Redistributor, MergedStore | None]:
    """Retrain ``version`` on every episode of ``snapshot``, and the merged store of them under it."""
    red = train_model(config, snapshot.training_arrays(init_state), pattern_dim, version)
    return red, new_store(red, snapshot.episodes())


def _raw_patterns(red: Redistributor, patterns: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The raw patterns of concatenated episodes under ``red``, each computed as the store does."""
    pattern_fn = red.store_functions()[0]
    with torch.no_grad():
        return np.concatenate([pattern_fn(u).contiguous().numpy()
                               for u in np.split(patterns, np.cumsum(lengths)[:-1])])


def _train_child(conn, config_json: str, snapshot: MemorySnapshot, init_state, pattern_dim: int,
                 version: int) -> None:
    """The spawned process: retrain and build the store, send both back as arrays, then file the
    raw patterns of the episodes it is sent (``(patterns, lengths)``) until it is sent None."""
    torch.set_num_threads(1)  # the other core is the step path's
    red, store = retrain_snapshot(OnlineConfig.from_json(config_json), snapshot, pattern_dim, version, init_state)
    try:
        conn.send(({name: t.detach().numpy() for name, t in red.model.state_dict().items()},
                   None if store is None else store.to_arrays()))
        while (request := conn.recv()) is not None:
            conn.send(_raw_patterns(red, *request))
    except (BrokenPipeError, EOFError):  # the node shut down meanwhile and closed its end: nobody wants more
        pass
    finally:
        conn.close()


class TrainingProcess:
    """A retrain in a spawned process (:func:`_train_child`), niced by ``RETRAIN_NICENESS``."""

    def __init__(self, config: OnlineConfig, snapshot: MemorySnapshot, pattern_dim: int, version: int,
                 init_state: dict[str, np.ndarray] | None = None):
        self.config, self.pattern_dim, self.version = config, pattern_dim, version
        context = multiprocessing.get_context("spawn")
        self.conn, child = context.Pipe()
        self.process = context.Process(
            target=_train_child, args=(child, config.to_json(), snapshot, init_state, pattern_dim, version),
            name="hrudder-retrain", daemon=True)
        self.process.start()
        child.close()
        try:
            os.setpriority(os.PRIO_PROCESS, self.process.pid, RETRAIN_NICENESS)
        except OSError:  # a platform without it: the process still runs, at the node's priority
            pass

    def result(self) -> tuple[Redistributor, MergedStore | None] | None:
        """Wait for the trained model and its store (None when the process ended without them)."""
        try:
            state, store = self.conn.recv()
        except EOFError:  # ended (at shutdown) or crashed
            return None
        red = build(self.config, self.pattern_dim, self.version)
        red.model.load_state_dict({name: torch.from_numpy(a) for name, a in state.items()})
        red.model.eval()
        functions = red.store_functions()
        return red, (None if store is None else MergedStore.from_arrays(*functions, store, red.pattern_value))

    def raw_patterns(self, episodes: list[StoredEpisode]) -> list[np.ndarray] | None:
        """The raw patterns of ``episodes`` under the new model, computed there (None once it ended)."""
        lengths = np.array([len(e) for e in episodes], np.int64)
        try:
            self.conn.send((np.concatenate([e.u for e in episodes]), lengths))
            raw = self.conn.recv()
        except (EOFError, BrokenPipeError, OSError):
            return None
        return np.split(raw, np.cumsum(lengths)[:-1])

    def close(self) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.conn.close()
        self.process.join()


def train_in_process(config: OnlineConfig, snapshot: MemorySnapshot, pattern_dim: int, version: int
                     ) -> tuple[Redistributor, MergedStore | None] | None:
    """:func:`retrain_snapshot` in a spawned process; None when it ended without a result."""
    child = TrainingProcess(config, snapshot, pattern_dim, version)
    try:
        return child.result()
    finally:
        child.close()


class Retrainer:
    """One retrain at a time: the snapshot, the (background) training, the hand-over.

    While a retrain runs, the episodes that arrive (:meth:`added`) and leave (:meth:`evicted`)
    are tracked; the background thread has the training process file the arrivals' raw
    patterns, and :meth:`take` applies both to the new store before handing it over."""

    def __init__(self, config: OnlineConfig):
        self.config = config
        self.tracking = False
        self.left_since_snapshot: dict[int, StoredEpisode] = {}
        self.arrived: OrderedDict[int, StoredEpisode] = OrderedDict()  # not yet in the new store
        self.pending: tuple[Redistributor, MergedStore | None, int] | None = None
        self.thread: threading.Thread | None = None
        self._ending: threading.Thread | None = None  # handed over, still closing its process
        self.process: multiprocessing.Process | None = None
        self._to_file: queue.SimpleQueue[StoredEpisode] = queue.SimpleQueue()  # for the thread
        self._filed: dict[int, np.ndarray] = {}  # seq -> raw patterns, written by the thread
        self._handed_over = threading.Event()
        self._waiting_since: float | None = None  # when take() first found the result

    @property
    def running(self) -> bool:
        return self.thread is not None and self.thread.is_alive()

    @property
    def busy(self) -> bool:
        return self.running or self.pending is not None

    def added(self, episode: StoredEpisode) -> None:
        """An episode joined the memory (the running retrain's store must gain it too)."""
        if self.tracking:
            self.arrived[episode.seq] = episode
            self._to_file.put(episode)

    def evicted(self, episodes: list[StoredEpisode]) -> None:
        """Episodes that left the memory (the running retrain's store must lose them too)."""
        if self.tracking:
            for old in episodes:
                if self.arrived.pop(old.seq, None) is None:  # in the snapshot, or filed already
                    self.left_since_snapshot[old.seq] = old
                self._filed.pop(old.seq, None)

    def start(self, memory: EpisodeMemory, uses_memory: bool, pattern_dim: int, version: int,
              landed: Callable[[], None], init_state: dict[str, torch.Tensor] | None = None) -> bool:
        """Start retrain ``version`` on a snapshot of ``memory``; False when there is nothing
        to learn from yet (under two episodes, or one return level for a model with memory).
        ``init_state``: warm start from these weights (a ``state_dict``) instead of a fresh initialisation.
        Inline (``background=False``) it trains now and calls ``landed`` to swap it in."""
        train_set = trainable_snapshot(memory)
        returns = [e.ret for e in train_set]
        if len(train_set) < 2 or (uses_memory and max(returns) == min(returns)):
            return False
        self.tracking, self.left_since_snapshot, self.arrived, self._filed = True, {}, OrderedDict(), {}
        self._to_file, self._handed_over = queue.SimpleQueue(), threading.Event()
        if init_state is not None:  # the running model keeps training: copy its weights
            init_state = {k: v.detach().clone().numpy() for k, v in init_state.items()}
        args = (train_set, pattern_dim, version, init_state)
        if self.config.background:
            self.thread = threading.Thread(target=self._retrain, args=args, name="hrudder-retrain", daemon=True)
            self.thread.start()
        else:
            self.pending = (*retrain_snapshot(self.config, MemorySnapshot.of(train_set), *args[1:]), version)
            landed()
        return True

    def _retrain(self, train_set: list[StoredEpisode], pattern_dim: int, version: int,
                 init_state: dict[str, np.ndarray] | None) -> None:
        """The background thread: touches only its arguments, ``process``, ``pending`` and this
        retrain's filing queue, slots and hand-over flag (taken now: a later retrain gets new ones)."""
        to_file, filed, handed_over = self._to_file, self._filed, self._handed_over
        child = TrainingProcess(self.config, MemorySnapshot.of(train_set), pattern_dim, version, init_state)
        self.process = child.process
        try:
            result = child.result()
            if result is None:
                return
            self.pending = (*result, version)  # one assignment: the hand-over is atomic
            while result[1] is not None and not handed_over.is_set():
                try:
                    batch = [to_file.get(timeout=0.01)]
                except queue.Empty:
                    continue
                while not to_file.empty():
                    batch.append(to_file.get())
                raws = child.raw_patterns(batch)
                if raws is None:
                    return
                for episode, raw in zip(batch, raws):
                    filed[episode.seq] = raw
        finally:
            child.close()

    def stop(self) -> None:
        """End a running training process (shutdown); its retrain is dropped."""
        proc = self.process
        if proc is not None and proc.is_alive():
            proc.terminate()  # by its own handle: the process this retrainer started

    def take(self) -> tuple[Redistributor, MergedStore | None, int] | None:
        """A finished retrain, its store brought up to date with the memory (the episodes that
        :meth:`added` and :meth:`evicted` reported); None while none is ready (also while the
        training process is still filing the arrivals' patterns)."""
        pending = self.pending
        if pending is None:
            return None
        _, store, _ = pending
        if store is not None:
            for seq, episode in self.left_since_snapshot.items():
                if seq in store.episodes:
                    store.remove(episode)
            self.left_since_snapshot = {}
            if self._waiting_since is None:
                self._waiting_since = time.monotonic()
            lagging = time.monotonic() - self._waiting_since > FILING_WAIT_S
            while self.arrived:
                seq, episode = next(iter(self.arrived.items()))
                raw = self._filed.pop(seq, None)
                if raw is None and self.running and not lagging:
                    return None  # still being filed: the next call goes on
                store.add(episode, raw)  # computed here when the process is gone or lags behind
                del self.arrived[seq]
                if raw is None:
                    return None  # one history pass per call at most
        self._handed_over.set()
        self.pending, self.tracking, self.arrived, self._filed = None, False, OrderedDict(), {}
        self._waiting_since = None
        self._ending, self.thread = self.thread, None
        return pending

    def wait(self, timeout: float | None = None) -> None:
        """Block until a running retrain can be taken: trained, and every arrival filed (or
        its thread ended; tests, shutdown)."""
        until = deadline(timeout)
        while self.running and (self.pending is None or any(seq not in self._filed for seq in self.arrived)):
            if time_left(until) == 0.0:
                return
            time.sleep(0.005)

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the retrain threads to end: the running one (it ends once its result is taken
        or its process stopped, :meth:`stop`) and the last one taken (after its hand-over it still
        closes its process). True when none is left.

        The interpreter must not exit while one is alive: a daemon thread that frees a tensor
        made from a numpy array after finalisation began asks for the GIL, Python ends it by a
        forced unwind, and the unwind through torch's ``noexcept`` deleter aborts the process
        ("terminate called without an active exception"; 3 exits in 13 of ``bench/rl_speedup.py overhead``)."""
        until = deadline(timeout)
        for thread in (self._ending, self.thread):
            if thread is not None:
                thread.join(time_left(until))
        return not any(t is not None and t.is_alive() for t in (self._ending, self.thread))

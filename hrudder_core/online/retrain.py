"""Retraining the online model on a snapshot of its memory, and the swap.

Every ``retrain_every`` finished episodes a fresh model (initialised from
``derive_seed("online-init", seed, version)``, or warm from the running
model's weights) is trained on every episode of the memory (of any length:
zero-padded, with a mask of the real steps, see
:mod:`hrudder_core.models.padding`), with minibatches from
``derive_seed("online-train", seed, version)``, and its merged store is
built from the snapshot.  In the background the training itself runs in a
spawned process (:func:`train_in_process`: the snapshot and any warm-start
weights go there as arrays, the trained ``state_dict`` comes back as arrays;
no model is pickled), so it shares neither the GIL nor a core with the step
path; a thread waits for it and builds the store, touching only its
arguments and one hand-over slot.  The caller swaps the result in with
:meth:`Retrainer.take`, which first applies to the new store the episodes
that arrived or left since the snapshot, so a step never waits for training.
"""

from __future__ import annotations

import multiprocessing
import threading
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
    """What a retrain learns from, as plain arrays (they cross into the spawned process).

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


def _train_child(conn, config_json: str, arrays: TrainingArrays, pattern_dim: int, version: int) -> None:
    """The spawned process: train, send the ``state_dict`` back as numpy arrays."""
    torch.set_num_threads(1)  # the other core is the step path's
    red = train_model(OnlineConfig.from_json(config_json), arrays, pattern_dim, version)
    try:
        conn.send({name: t.detach().numpy() for name, t in red.model.state_dict().items()})
    except BrokenPipeError:  # the node shut down meanwhile and closed its end: nobody wants the result
        pass
    finally:
        conn.close()


def train_in_process(config: OnlineConfig, arrays: TrainingArrays, pattern_dim: int, version: int,
                     started: Callable[[multiprocessing.Process], None] = lambda proc: None) -> Redistributor | None:
    """:func:`train_model` in a spawned process (``started`` gets it, e.g. to end it at shutdown);
    None when the process ended without a result."""
    context = multiprocessing.get_context("spawn")
    receive, send = context.Pipe(duplex=False)
    proc = context.Process(target=_train_child, args=(send, config.to_json(), arrays, pattern_dim, version),
                           name="hrudder-retrain", daemon=True)
    proc.start()
    send.close()
    started(proc)
    try:
        state = receive.recv()
    except EOFError:  # ended (at shutdown) or crashed
        return None
    finally:
        receive.close()
        proc.join()
    red = build(config, pattern_dim, version)
    red.model.load_state_dict({name: torch.from_numpy(a) for name, a in state.items()})
    red.model.eval()
    return red


class Retrainer:
    """One retrain at a time: the snapshot, the (background) training, the hand-over."""

    def __init__(self, config: OnlineConfig):
        self.config = config
        self.snapshot_seqs: set[int] | None = None
        self.left_since_snapshot: dict[int, StoredEpisode] = {}
        self.pending: tuple[Redistributor, MergedStore | None, int] | None = None
        self.thread: threading.Thread | None = None
        self.process: multiprocessing.Process | None = None

    @property
    def running(self) -> bool:
        return self.thread is not None and self.thread.is_alive()

    @property
    def busy(self) -> bool:
        return self.running or self.pending is not None

    def evicted(self, episodes: list[StoredEpisode]) -> None:
        """Episodes that left the memory (the running retrain's store must lose them too)."""
        if self.snapshot_seqs is not None:
            for old in episodes:
                self.left_since_snapshot[old.seq] = old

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
        everything = list(memory)
        self.snapshot_seqs = {e.seq for e in everything}
        self.left_since_snapshot = {}
        if init_state is not None:  # the running model keeps training: copy its weights
            init_state = {k: v.detach().clone() for k, v in init_state.items()}
        args = (train_set, everything, pattern_dim, version, init_state)
        if self.config.background:
            self.thread = threading.Thread(target=self._retrain, args=args, name="hrudder-retrain", daemon=True)
            self.thread.start()
        else:
            self._retrain(*args)
            landed()
        return True

    def _retrain(self, train_set: list[StoredEpisode], everything: list[StoredEpisode], pattern_dim: int,
                 version: int, init_state: dict[str, torch.Tensor] | None = None) -> None:
        """Runs in the background thread (or inline): touches only its arguments, ``process`` and ``pending``."""
        u, mask = pad_episodes([torch.from_numpy(e.u) for e in train_set])
        returns = np.array([e.ret for e in train_set], dtype=np.float32)
        arrays = TrainingArrays(u.numpy(), None if mask is None else mask.numpy(), returns,
                                None if init_state is None else {k: v.numpy() for k, v in init_state.items()})
        if self.config.background:
            red = train_in_process(self.config, arrays, pattern_dim, version, self._started)
            if red is None:
                return
        else:
            red = train_model(self.config, arrays, pattern_dim, version)
        store = new_store(red, everything)
        self.pending = (red, store, version)  # one assignment: the hand-over is atomic

    def _started(self, proc: multiprocessing.Process) -> None:
        self.process = proc

    def stop(self) -> None:
        """End a running training process (shutdown); its retrain is dropped."""
        proc = self.process
        if proc is not None and proc.is_alive():
            proc.terminate()  # by its own handle: the process this retrainer started

    def take(self, memory: EpisodeMemory) -> tuple[Redistributor, MergedStore | None, int] | None:
        """A finished retrain, its store brought up to date with ``memory``; None while none is ready."""
        pending = self.pending
        if pending is None:
            return None
        _, store, _ = pending
        if store is not None:
            for seq, episode in self.left_since_snapshot.items():
                if seq in store.episodes:
                    store.remove(episode)
            for episode in memory:
                if episode.seq not in store.episodes:
                    store.add(episode)
        self.pending, self.snapshot_seqs, self.left_since_snapshot = None, None, {}
        self.thread = None
        return pending

    def wait(self, timeout: float | None = None) -> None:
        """Block until a running retrain finished (tests, shutdown)."""
        thread = self.thread
        if thread is not None:
            thread.join(timeout)

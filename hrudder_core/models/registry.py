"""The model families behind one seam: method grammar, defaults, build, fit,
predict, inference store and checkpoint round trip.

A *method* names a model family and its variant:

* ``hopfield:HISTORY:MAPPING`` (e.g. ``hopfield:reset-max:linear``),
* ``lstm-rudder:HISTORY`` (``none`` or ``reset-max``),
* ``uniform:HISTORY`` (``none`` or ``max``: IRCR's uniform credit smoothed over
  past episodes, :mod:`hrudder_core.models.uniform`; nothing to train),

each with an optional ``@lr`` (e.g. ``lstm-rudder:none@1e-4``).  Each family
is one :class:`Family` row of :data:`REGISTRY`: its configuration and model
classes, its grammar (histories, mappings), whether it has an inverse
temperature, its training objective and its :class:`Redistributor` (fit,
predict, the per-step prediction and the merged-store functions the online
path uses).  :func:`family_of` is the one place a family is looked up;
everything family-specific is a field of the row or a method of its
:class:`Redistributor`.  The registry registers both families itself, not
the family modules: :mod:`hrudder_core.models.hopfield` and
:mod:`hrudder_core.models.lstm` stay free of the seam (no import-time side
effects, no cycle through :mod:`hrudder_core.models.training`), and one
table shows every family at a glance.  (Likewise :mod:`hrudder_core.models.uniform`.)

:func:`make_redistributor` builds a :class:`Redistributor` from a method with
the hyper-parameters of :data:`DEFAULT_HYPERPARAMETERS` (chosen on validation
data; see the README), which any caller may override;
:func:`load_redistributor` rebuilds one from a checkpoint's parts.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass, fields, replace
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from hrudder_core.datasets import Episodes, state_action_pairs
from hrudder_core.models.history import HISTORIES
from hrudder_core.models.hopfield import MAPPINGS, HopfieldConfig, HopfieldRUDDER, StoredMemory
from hrudder_core.models.lstm import LSTM_HISTORIES, LSTMRudder, LSTMRudderConfig
from hrudder_core.models.training import (
    Checkpoint,
    ObjectiveFn,
    TrainConfig,
    hopfield_objective,
    lstm_objective,
    train_ensemble,
)
from hrudder_core.models.uniform import UNIFORM_HISTORIES, UniformConfig, UniformCredit, no_objective


@dataclass(frozen=True)
class Method:
    """A parsed method name: family, history, mapping (``none`` where the family has none), ``@lr``."""

    family: str
    history: str
    mapping: str = "none"
    lr: float | None = None

    @classmethod
    def parse(cls, text: str) -> "Method":
        """``FAMILY:HISTORY[:MAPPING][@LR]``; raises ``ValueError`` with the reason."""
        name, _, lr_text = text.strip().partition("@")
        lr = None
        if lr_text:
            try:
                lr = float(lr_text)
            except ValueError:
                raise ValueError(f"method {text!r}: learning rate {lr_text!r} is not a number") from None
            if not lr > 0:
                raise ValueError(f"method {text!r}: learning rate must be > 0")
        parts = name.split(":")
        family = REGISTRY.get(parts[0])
        if family is None or len(parts) != (3 if family.mappings else 2):
            raise ValueError(f"unknown method {text!r}: expected {' or '.join(f.grammar for f in REGISTRY.values())}, optionally @LR")
        return family.check(cls(family.name, parts[1], parts[2] if family.mappings else "none", lr), text)

    def with_variant(self, history: str = "", mapping: str = "") -> "Method":
        """This method with its HISTORY and/or MAPPING replaced ('' keeps it); raises with the reason."""
        if not (history or mapping):
            return self
        family = family_of(self)
        if mapping and not family.mappings:
            raise ValueError(f"mapping={mapping!r} does not apply to {str(self)!r}")
        changed = Method(self.family, history or self.history, mapping or self.mapping, self.lr)
        return family.check(changed, str(changed))

    def __str__(self) -> str:
        base = f"{self.family}:{self.history}" + (f":{self.mapping}" if family_of(self).mappings else "")
        return base if self.lr is None else f"{base}@{format_lr(self.lr)}"


def parse_method(method: Method | str) -> Method:
    """``method`` parsed if it is a string."""
    return Method.parse(method) if isinstance(method, str) else method


def format_lr(lr: float) -> str:
    """The paper's spelling of a learning rate: ``1e-4``, ``3e-3``, ``1.5e-3``."""
    mantissa, exponent = f"{lr:e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"


def json_key(value: Any) -> str:
    """A canonical JSON spelling, for comparing nested hyper-parameter dicts."""
    return json.dumps(value, sort_keys=True)


#: Hyper-parameters by family (and mapping; refined per method), chosen on validation data drawn
#: from a stream separate from every test set (``python -m
#: hrudder_core.evaluate validate``, 500 validation episodes, sizes 8/32/128,
#: on pomdp-k1-p0-r0 and pomdp-k3-p0-r0); the README lists the grids and
#: their scores.  Learning rates are the paper's (1e-3).
DEFAULT_HYPERPARAMETERS: dict[str, dict[str, Any]] = {
    # Unmapped: beta over {0.3, 0.5, 1}; trained only where a history has parameters.  Under the
    # calibrated reconstruction beta = 1, the calibration's best fit to the paper's training-free
    # columns (validation stream, 7 sizes x 3 folds, 1,000 episodes: RMSE 11.68 at 1, 11.73 at 0.5,
    # 12.78 at 2; max:none on pomdp-k1-p0-r0 90.9 at 1 vs 85.4 at 0.5; results/calibration.md).
    "hopfield:none": {"model": {"beta": 1.0}, "train": {"lr": 1e-3, "updates": 200}},
    # Mapped: beta over {0.1, 0.3, 0.6, 1, 3}, updates over {0, 50, 200, 400, 600, 1000};
    # longer training lowers the leave-one-out loss but overfits the mapping.  Under the
    # calibrated landmark encoding beta over {0.3, 1, 3} again (validation, sizes 8/32/128,
    # 2 folds, pomdp-k1-p0-r0 and pomdp-k3-p0-r0): 76.1 / 77.9 / 75.3; and beta = 0.3 turns
    # systematically wrong on an unbalanced (random-agent) memory, as the live node has
    # (31 % vs 99 % untrained, see the README).  The reset gate starts at b = 10 (σ(b) ≈ 1:
    # untrained, reset-max is the running max) instead of 3 (a 5 % decay per step): trained
    # reset-max:linear on validation (8 folds, 500 episodes), b = 3 -> 10, n = 8 / 32:
    # k1-p0 72.6 -> 80.7 / 87.2 -> 88.6, k3-p0 60.2 -> 63.9 / 66.4 -> 71.1, k1-p50 (at its former T = 64)
    # 65.9 -> 72.8 / 76.2 -> 78.2.
    # Shrinkage toward the untrained model over {0, 0.01, 0.1, 1} (8 folds, 300 episodes, n = 8 / 32 / 128):
    # 0.1 keeps the trained model at or above the untrained max:none where plain training fell below it
    # (k1-p0-r0 n = 8: 80.2 -> 84.4, max:none 84.7) and keeps what training gains elsewhere; README, *Training*.
    "hopfield:linear": {
        "model": {"beta": 1.0, "gate_bias": 10.0},
        "train": {"lr": 1e-3, "updates": 200, "shrinkage": 0.1},
    },
    # The LSTM histories start from random weights, so shrinkage toward θ₀ would pin a random
    # feature extractor, not an untrained model worth keeping.  λ = 0 against the family's 0.1
    # (validation, 8 folds, 300 episodes, n = 8 / 32 / 128; pomdp-k1-p0-r0, -k3-p0-r0, -k1-p50-r0,
    # -k3-p50-r0): lstm-full:linear mean 59.1 vs 52.5 (k1-p0 60.5 / 77.1 / 83.9 vs 44.1 / 51.8 /
    # 49.7, the other rows within ±1.9), lstm-sparse:linear 59.7 vs 56.3 (k1-p0 53.4 / 69.5 / 78.8
    # vs 49.0 / 58.6 / 59.8; k1-p50 -0.7 to -2.0, inside fold noise).  The cost, measured after the
    # choice: on mdp-k1-p0-r0 the freed mapping overfits at n = 8 (LSTMf 65.2 vs 87.4, LSTMs 81.3 vs
    # 87.4); over the 15 cells λ = 0 still leads (63.7 vs 60.4, 65.5 vs 63.4); README, *Training*.
    "hopfield:lstm-full:linear": {"train": {"shrinkage": 0.0}},
    "hopfield:lstm-sparse:linear": {"train": {"shrinkage": 0.0}},
    "hopfield:mlp": {"model": {"beta": 0.3}, "train": {"lr": 1e-3, "updates": 200}},
    # LSTM-RUDDER: batch over {8 (the tutorial's), 32}; 32 is better at both rates.  Updates
    # where the held-out score has stopped rising (evaluate convergence, validation stream,
    # pomdp-k1-p0-r0, sizes 8/32/128/512 x 3 folds; results/convergence/): the mean over sizes
    # at 2k / 4k / 8k / 16k updates, lr 1e-3: none 64.0 / 69.3 / 74.4 / 74.9, reset-max 58.9 / 64.8 /
    # 73.3 / 75.1; at 4k / 8k / 16k / 32k, lr 1e-4: none 55.8 / 62.3 / 70.5 / 72.5, reset-max 52.0 /
    # 57.9 / 66.7 / 70.4.  The earlier 3,000 / 10,000 stopped on the rise.  Entries "FAMILY@LR"
    # refine the family's defaults for that learning rate.
    "lstm-rudder": {"model": {"n_units": 16}, "train": {"lr": 1e-3, "updates": 16000, "batch_episodes": 32}},
    "lstm-rudder@1e-4": {"train": {"updates": 32000}},
}


def _to_tensor(x: np.ndarray) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


class Redistributor:
    """A model plus what it needs to redistribute: ``fit`` on training episodes,
    then ``predict`` ``ĝ_t(a_t)`` and ``ĝ_t(ā_t)`` for every step; ``predict_step``
    for one arriving step (the online path).  One subclass per family."""

    #: Whether predictions read a memory of stored episodes (then they need two return levels).
    uses_memory = False

    def __init__(self, method: Method, model: torch.nn.Module, train: TrainConfig):
        self.method = method
        self.model = model
        self.train_config = train
        self.losses: list[float] = []

    @property
    def family(self) -> "Family":
        return family_of(self.method)

    @property
    def trainable(self) -> bool:
        """Whether the model has parameters to learn (else it is ready as built)."""
        return any(p.requires_grad for p in self.model.parameters())

    def hyperparameters(self) -> dict[str, Any]:
        return {"model": self.model.cfg.to_dict(), "train": self.train_config.to_dict()}

    def fit(self, episodes: Episodes, generator: torch.Generator) -> list[float]:
        """Train on ``episodes`` (minibatches drawn from ``generator``); the loss of every update."""
        return fit_ensemble([self], [episodes], [generator])[0]

    def train(self, u: Tensor, returns: Tensor, generator: torch.Generator, mask: Tensor | None = None) -> list[float]:
        """Train on patterns ``u`` with returns ``returns`` only (no inference memory); the losses.
        ``mask`` marks the real steps of episodes zero-padded to ``T`` (None: all are real).

        Shape:
            u: ``(E, T, K)``; returns: ``(E,)``; mask: ``(E, T)`` bool.
        """
        masks = None if mask is None else [mask]
        self.losses = train_ensemble(
            [self.model], [(u, returns)], self.train_config, [generator], self.family.objective, masks
        )[0]
        return self.losses

    def ensemble_key(self, n_episodes: int, horizon: int) -> Any:
        """Models whose keys are equal train as one batched model."""
        return None

    def remember(self, u: Tensor, returns: Tensor) -> None:
        """Keep what prediction needs of the training episodes (run by :func:`fit_ensemble`
        after training; nothing for a model without memory).

        Shape:
            u: ``(E, T, K)``; returns: ``(E,)``.
        """

    def predict(
        self, obs: np.ndarray, actions: np.ndarray, relevant: np.ndarray | None = None, batch: int = 256
    ) -> tuple[np.ndarray, np.ndarray]:
        """``ĝ_t(a_t)`` and ``ĝ_t(ā_t)`` of every step, in batches of ``batch`` episodes.

        ``relevant`` marks the steps whose predictions are needed; a model may
        leave the others NaN when that saves work (the score of an irrelevant
        step is 0 whatever the predictions are).

        Shape:
            obs: ``(E, T, F)``; actions, relevant: ``(E, T)``; out: ``(E, T)`` float32 each.
        """
        g, g_alt = [], []
        with torch.no_grad():
            for start in range(0, obs.shape[0], batch):
                rows = slice(start, start + batch)
                u, u_alt = (_to_tensor(x) for x in state_action_pairs(obs[rows], actions[rows]))
                mask = None if relevant is None else torch.from_numpy(np.asarray(relevant[rows], dtype=bool))
                a, b = self.predict_patterns(u, u_alt, mask)
                g.append(a.numpy())
                g_alt.append(b.numpy())
        return np.concatenate(g).astype(np.float32), np.concatenate(g_alt).astype(np.float32)

    def predict_patterns(self, u: Tensor, u_alt: Tensor, relevant: Tensor | None) -> tuple[Tensor, Tensor]:
        """``ĝ_t(a_t), ĝ_t(ā_t)`` from state-action patterns.

        Shape:
            u, u_alt: ``(B, T, K)``; relevant: ``(B, T)`` bool; out: ``(B, T)`` each.
        """
        raise NotImplementedError

    def predict_step(
        self, prefix: list[np.ndarray], u: np.ndarray, u_alt: np.ndarray | None, state: Tensor | None,
        memory: StoredMemory | None,
    ) -> tuple[float, float, Tensor | None]:
        """``ĝ_t(a_t), ĝ_t(ā_t)`` (NaN without ``u_alt``) of step ``t`` after the ``prefix`` of
        steps ``< t``, and the history state to pass at ``t + 1`` (``state`` is the one of step
        ``t − 1``, None at ``t = 0``).  ``memory`` is the merged store (None when empty).

        Shape:
            prefix: ``t`` arrays ``(K,)``; u, u_alt: ``(K,)``; state: ``(1, J)``.
        """
        raise NotImplementedError

    def predict_steps(
        self, prefixes: list[list[np.ndarray]], u: np.ndarray, u_alt: np.ndarray | None, states: list,
        memory: StoredMemory | None,
    ) -> tuple[np.ndarray, np.ndarray, list]:
        """:meth:`predict_step` for one step of each of ``B`` different episodes at once (a batch
        of a vectorised simulator): ``ĝ_t(a_t)``, ``ĝ_t(ā_t)`` and the new states.  This
        default runs them one by one; a family with an O(1) history batches them.

        Shape:
            u, u_alt: ``(B, K)``; out: ``(B,)``, ``(B,)`` and ``B`` states.
        """
        rows = [self.predict_step(p, u[i], None if u_alt is None else u_alt[i], s, memory)
                for i, (p, s) in enumerate(zip(prefixes, states))]
        return np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), [r[2] for r in rows]

    def history_state(self, prefix: list[np.ndarray], state: Any = None) -> Tensor | None:
        """The state :meth:`predict_step` carries after ``prefix`` (None where it carries none),
        for episodes in flight when a retrained model is swapped in; ``state`` is the one
        the previous model carried.

        Shape:
            prefix: ``t`` arrays ``(K,)``; out: ``(1, J)``.
        """
        return None

    def pattern_value(self, episode_return: float, length: int) -> float:
        """The value each pattern of a finished episode carries into the merged store: its return ``G``."""
        return episode_return

    def store_functions(self) -> tuple[Callable[[np.ndarray], Tensor], Callable[[Tensor], Tensor]] | None:
        """``(raw patterns of one episode (T, K) -> (T, D), embedding (n, D) -> (n, d))``
        for a merged store of eq. 1 (:class:`hrudder_core.online.store.MergedStore`); None without memory.

        Shape:
            pattern function: ``(T, K) -> (T, D)``; embedding: ``(n, D) -> (n, d)``.
        """
        return None

    def cold_reason(self, trained: bool, n_episodes: int, both_levels: bool) -> str:
        """Why predictions are meaningless now ('' when they are not)."""
        return "" if trained else f"{self.family.title} model not trained yet"


def fit_ensemble(
    redistributors: list[Redistributor],
    episodes: list[Episodes],
    generators: list[torch.Generator],
    checkpoint: Checkpoint | None = None,
) -> list[list[float]]:
    """Fit redistributors of one method and hyper-parameters, each on its own
    episodes with its own generator, batched as few models as shapes allow
    (:func:`hrudder_core.models.training.train_ensemble`); the losses of every update, per model.

    ``checkpoint = (at, fn)`` calls ``fn(update, indices)`` after each update
    count in ``at`` with the indices (into ``redistributors``) of those now at
    that update, ready to predict; it does not change the training."""
    if not (len(redistributors) == len(episodes) == len(generators)):
        raise ValueError("need one episode set and one generator per redistributor")
    settings = {(str(r.method), json_key(r.hyperparameters())) for r in redistributors}
    if len(settings) != 1:
        raise ValueError(f"fit_ensemble needs one method with one set of hyper-parameters, got {sorted(settings)}")
    data = []
    for ep in episodes:
        u, _ = state_action_pairs(ep.obs, ep.actions)
        data.append((_to_tensor(u), _to_tensor(ep.returns)))
    groups: dict[Any, list[int]] = defaultdict(list)
    for i, (r, (u, _)) in enumerate(zip(redistributors, data)):
        groups[(tuple(u.shape[1:]), r.ensemble_key(*u.shape[:2]))].append(i)
    first = redistributors[0]
    for members in groups.values():
        losses = train_ensemble(
            [redistributors[i].model for i in members],
            [data[i] for i in members],
            first.train_config,
            [generators[i] for i in members],
            first.family.objective,
            checkpoint=None if checkpoint is None else (checkpoint[0], _ready(checkpoint[1], members, redistributors, data)),
        )
        for i, loss in zip(members, losses):
            redistributors[i].losses = loss
    for r, (u, returns) in zip(redistributors, data):
        r.remember(u, returns)
    return [r.losses for r in redistributors]


def _ready(fn, members: list[int], redistributors: list[Redistributor], data) -> Callable[[int, list[int]], None]:
    """``fn`` of a checkpoint, called with indices into all redistributors once the members in question remember."""

    def call(update: int, within: list[int]) -> None:
        chosen = [members[j] for j in within]
        for i in chosen:
            redistributors[i].remember(*data[i])
        fn(update, chosen)

    return call


#: Up to this many queries a batch of online steps uses the exact read-out
#: (:func:`hrudder_core.models.memory.retrieve`); above, the bounded one.
EXACT_QUERIES = 8


class MemoryRedistributor(Redistributor):
    """A family whose predictions read a memory of its training episodes: ``fit``
    stores them (``remember``) in ``memory``."""

    uses_memory = True

    def __init__(self, method: Method, model: torch.nn.Module, train: TrainConfig):
        super().__init__(method, model, train)
        self.memory: StoredMemory | None = None

    def fitted_memory(self) -> StoredMemory:
        """The stored memory; raises before ``fit``."""
        if self.memory is None:
            raise RuntimeError("fit() the model before predict()")
        return self.memory


class HopfieldRedistributor(MemoryRedistributor):
    """Hopfield-RUDDER: the training episodes are the stored-pattern memory."""

    model: HopfieldRUDDER

    def ensemble_key(self, n_episodes, horizon):
        # One memory size per update and batch.
        return self.train_config.hopfield_episodes(n_episodes, horizon)

    def remember(self, u, returns):
        with torch.no_grad():
            self.memory = self.model.store(u, returns)

    def predict_patterns(self, u, u_alt, relevant):
        return self.model.predict(self.fitted_memory(), u, u_alt, relevant)

    def predict_step(self, prefix, u, u_alt, state, memory):
        model = self.model
        ut = torch.from_numpy(u)[None]
        ut_alt = ut if u_alt is None else torch.from_numpy(u_alt)[None]
        if model.history.incremental:  # O(1) per step
            v_h_prev = state if state is not None else ut.new_zeros(1, model.history.out_features)
            v_o_prev = torch.from_numpy(prefix[-1])[None] if prefix else torch.zeros_like(ut)
            v_h, v_h_alt = model.history.step(v_h_prev, v_o_prev, ut, ut_alt)
            state = v_h
            queries = torch.cat([torch.cat([v_h, v_h_alt]), torch.cat([ut, ut_alt])], -1)
        else:  # LSTM histories: recompute from the prefix (O(t) per step)
            v, v_alt = model.patterns(*_prefixes(prefix, u, ut_alt))
            queries = torch.stack([v[0, -1], v_alt[0, -1]])
        if memory is None:
            return math.nan, math.nan, state
        # One or two queries: the exact read-out (a bound would not pay for its copy of the keys).
        if u_alt is None:
            return float(model.retrieve(memory, queries[:1], exact=True)[0]), math.nan, state
        g = model.retrieve(memory, queries, exact=True)
        return float(g[0]), float(g[1]), state

    def predict_steps(self, prefixes, u, u_alt, states, memory):
        model = self.model
        if not model.history.incremental or len(prefixes) < 2:
            return super().predict_steps(prefixes, u, u_alt, states, memory)
        ut = torch.from_numpy(u)
        ut_alt = ut if u_alt is None else torch.from_numpy(u_alt)
        j = model.history.out_features
        v_h_prev = torch.cat([s if s is not None else ut.new_zeros(1, j) for s in states])
        v_o_prev = torch.from_numpy(np.stack([p[-1] if p else np.zeros_like(u[0]) for p in prefixes]))
        v_h, v_h_alt = model.history.step(v_h_prev, v_o_prev, ut, ut_alt)
        new_states = list(v_h.clone().split(1))  # (1, J) each, as predict_step carries them
        nan = np.full(len(prefixes), math.nan)
        if memory is None:
            return nan, nan.copy(), new_states
        n = len(prefixes) if u_alt is None else 2 * len(prefixes)
        queries = torch.cat([torch.cat([v_h, v_h_alt]), torch.cat([ut, ut_alt])], -1)[:n]
        # Few queries: exact (as one step); many: the bounded read-out, whose key copy they share.
        g = model.retrieve(memory, queries, exact=n <= EXACT_QUERIES).double().numpy()
        return g[: len(prefixes)], (nan if u_alt is None else g[len(prefixes) :]), new_states

    def history_state(self, prefix, state=None):  # recomputed: the history may have been retrained
        model = self.model
        if not (prefix and model.history.incremental):
            return None
        v, _ = model.patterns(torch.from_numpy(np.stack(prefix))[None])
        return v[:, -1, : model.history.out_features]

    def store_functions(self):
        model = self.model

        def pattern_fn(u: np.ndarray) -> Tensor:
            return model.patterns(torch.from_numpy(u)[None])[0][0]

        return pattern_fn, model.embed

    def cold_reason(self, trained, n_episodes, both_levels):
        if n_episodes == 0:
            return "memory empty"
        return "" if both_levels else "memory holds a single return level"


def _prefixes(prefix: list[np.ndarray], u: np.ndarray, ut_alt: Tensor) -> tuple[Tensor, Tensor]:
    """The episode so far with step ``t`` real and counterfactual: ``(1, t + 1, K)`` each."""
    real = torch.from_numpy(np.stack([*prefix, u]))[None]
    alt = real.clone()
    alt[0, -1] = ut_alt[0]
    return real, alt


class LSTMRedistributor(Redistributor):
    """LSTM-RUDDER (cheap to evaluate: always predicts every step)."""

    def predict_patterns(self, u, u_alt, relevant):
        return self.model(u, u_alt)

    def predict_step(self, prefix, u, u_alt, state, memory):
        ut_alt = torch.from_numpy(u if u_alt is None else u_alt)[None]
        g, g_alt = self.model(*_prefixes(prefix, u, ut_alt))
        return float(g[0, -1]), (float(g_alt[0, -1]) if u_alt is not None else math.nan), None


class UniformRedistributor(MemoryRedistributor):
    """Uniform credit ``G / T`` smoothed over the stored episodes (IRCR's guidance reward,
    :mod:`hrudder_core.models.uniform`): a memory, no parameters."""

    model: UniformCredit

    def remember(self, u, returns):
        self.memory = self.model.store(u, returns)

    def predict_patterns(self, u, u_alt, relevant):
        return self.model.predict(self.fitted_memory(), u, u_alt)

    def predict_step(self, prefix, u, u_alt, state, memory):
        return self.model.step(prefix[-1] if prefix else None, u, u_alt, state, memory)

    def history_state(self, prefix, state=None):  # nothing learned in it: it carries over unchanged
        return state

    def pattern_value(self, episode_return, length):
        return self.model.step_credit(episode_return, length)

    def store_functions(self):
        model = self.model

        def pattern_fn(u: np.ndarray) -> Tensor:
            return model.patterns(torch.from_numpy(u)[None])[0][0]

        return pattern_fn, lambda v: v  # keys are the raw patterns: the read-out matches them exactly

    def cold_reason(self, trained, n_episodes, both_levels):
        # One return level is fine: every pattern then gets that level's G / T.
        return "memory empty" if n_episodes == 0 else ""


@dataclass(frozen=True)
class Family:
    """One model family: everything the rest of the code asks of it.

    Attributes:
        name: the method prefix (``hopfield``).
        title: the paper's name, for messages.
        config_cls: the frozen architecture dataclass (``history``, ``mapping`` where it has one).
        model_cls: ``model_cls(config, n_features K, generator)``.
        redistributor_cls: its :class:`Redistributor`.
        histories: the HISTORY names of its grammar.
        mappings: the MAPPING names; empty = the grammar has no MAPPING part.
        has_beta: whether it has an inverse temperature ``β`` (a ``beta`` field).
        objective: its training objective (:mod:`hrudder_core.models.training`).
    """

    name: str
    title: str
    config_cls: type
    model_cls: type
    redistributor_cls: type[Redistributor]
    histories: tuple[str, ...]
    mappings: tuple[str, ...]
    has_beta: bool
    objective: ObjectiveFn

    @property
    def grammar(self) -> str:
        return f"{self.name}:HISTORY" + (":MAPPING" if self.mappings else "")

    def check(self, method: Method, text: str) -> Method:
        """``method`` if its variant exists; else ``ValueError`` naming the bad part of ``text``."""
        if method.history not in self.histories:
            raise ValueError(
                f"method {text!r}: unknown history {method.history!r}; "
                f"{self.title} history must be one of {', '.join(self.histories)}"
            )
        if self.mappings and method.mapping not in self.mappings:
            raise ValueError(f"method {text!r}: unknown mapping {method.mapping!r}; known: {', '.join(self.mappings)}")
        return method

    def defaults(self, method: Method) -> dict[str, dict[str, Any]]:
        """The family's defaults (``FAMILY:MAPPING``, or ``FAMILY`` where it has no
        mappings), refined by the method's own entry (``FAMILY:HISTORY[:MAPPING]``)
        and then by the ``FAMILY[:MAPPING]@LR`` entry, where there are such entries."""
        key = f"{self.name}:{method.mapping}" if self.mappings else self.name
        own = str(replace(method, lr=None))
        merged = {"model": {}, "train": {}}
        for entry in (key, own, f"{key}@{format_lr(method.lr)}" if method.lr is not None else None):
            for part, values in DEFAULT_HYPERPARAMETERS.get(entry, {}).items():
                merged[part].update(values)
        return merged

    def config(self, method: Method, values: dict[str, Any]):
        """The architecture of ``method`` with ``values`` (unknown names raise ``ValueError``)."""
        variant = {"history": method.history, **({"mapping": method.mapping} if self.mappings else {})}
        return self.config_cls(**variant, **_checked("model", self.config_cls, values, tuple(variant)))


#: The model families by method prefix.
REGISTRY: dict[str, Family] = {
    family.name: family
    for family in (
        Family("hopfield", "Hopfield-RUDDER", HopfieldConfig, HopfieldRUDDER, HopfieldRedistributor,
               HISTORIES, MAPPINGS, has_beta=True, objective=hopfield_objective),
        Family("lstm-rudder", "LSTM-RUDDER", LSTMRudderConfig, LSTMRudder, LSTMRedistributor,
               LSTM_HISTORIES, (), has_beta=False, objective=lstm_objective),
        Family("uniform", "uniform redistribution (IRCR)", UniformConfig, UniformCredit, UniformRedistributor,
               UNIFORM_HISTORIES, (), has_beta=False, objective=no_objective),
    )
}  # fmt: skip


def family_of(method: Method | str) -> Family:
    """The :class:`Family` of ``method``: the one place a family is dispatched."""
    return REGISTRY[parse_method(method).family]


def _checked(kind: str, cls, values: dict[str, Any], fixed: tuple[str, ...] = ()) -> dict[str, Any]:
    known = {f.name for f in fields(cls)} - set(fixed)
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {kind} hyper-parameter(s) {unknown}; known: {', '.join(sorted(known))}")
    return values


def resolve_configs(
    method: Method | str,
    model_overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
) -> tuple[HopfieldConfig | LSTMRudderConfig, TrainConfig]:
    """The model and training configuration of ``method``: the defaults of
    :data:`DEFAULT_HYPERPARAMETERS`, then the overrides, then the method's ``@lr``."""
    method = parse_method(method)
    family = family_of(method)
    defaults = family.defaults(method)
    train_kw = {**defaults["train"], **(train_overrides or {})}
    if method.lr is not None:
        train_kw["lr"] = method.lr
    train = TrainConfig(**_checked("training", TrainConfig, train_kw))
    return family.config(method, {**defaults["model"], **(model_overrides or {})}), train


def build_redistributor(
    method: Method | str,
    pattern_dim: int,
    generator: torch.Generator,
    model_overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
) -> Redistributor:
    """An untrained :class:`Redistributor` on ``pattern_dim`` (K) features per step,
    weights initialised from ``generator``."""
    method = parse_method(method)
    family = family_of(method)
    cfg, train = resolve_configs(method, model_overrides, train_overrides)
    return family.redistributor_cls(method, family.model_cls(cfg, pattern_dim, generator), train)


def make_redistributor(
    method: Method | str,
    n_features: int,
    generator: torch.Generator,
    model_overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
) -> Redistributor:
    """An untrained :class:`Redistributor` for observations of ``n_features``
    features (``u_t = o_t ++ one_hot(a_t)``: K = n_features + 2).

    Example:
        >>> import numpy as np, torch
        >>> from hrudder_core.datasets import sample_balanced
        >>> from hrudder_core.envs import make_config
        >>> env = make_config("pomdp-k1-p0-r0")
        >>> train = sample_balanced(env, 4, np.random.default_rng(0))
        >>> gen = torch.Generator().manual_seed(0)
        >>> model = make_redistributor("hopfield:max:none", env.n_features, gen)
        >>> model.fit(train, gen)  # no parameters to train: the episodes are the memory
        []
        >>> g, g_alt = model.predict(train.obs, train.actions)
        >>> g.shape == g_alt.shape == train.actions.shape
        True
    """
    return build_redistributor(method, n_features + 2, generator, model_overrides, train_overrides)


def load_redistributor(
    method: Method | str,
    pattern_dim: int,
    model_config: dict[str, Any],
    train_config: dict[str, Any],
    model_state: dict[str, Tensor],
    model_overrides: dict[str, Any] | None = None,
) -> Redistributor:
    """A saved model (its configuration and ``state_dict``) as a :class:`Redistributor`
    in eval mode; ``model_overrides`` replace configuration fields that are not
    parameters (``beta``), so they hold from the first prediction.

    Shape:
        model_state: as the model's ``state_dict()`` for ``pattern_dim`` features.
    """
    method = parse_method(method)
    family = family_of(method)
    cfg = family.config_cls(**{**model_config, **(model_overrides or {})})
    model = family.model_cls(cfg, pattern_dim, torch.Generator().manual_seed(0))
    model.load_state_dict(model_state)
    model.eval()
    return family.redistributor_cls(method, model, TrainConfig(**train_config))


"""Reward-redistribution models behind one interface.

A *method* names a model family and its variant:

* ``hopfield:HISTORY:MAPPING`` (e.g. ``hopfield:reset-max:linear``),
* ``lstm-rudder:HISTORY`` (``none`` or ``reset-max``),

each with an optional ``@lr`` (e.g. ``lstm-rudder:none@1e-4``).
:func:`make_redistributor` builds a :class:`Redistributor` from a method with
the hyper-parameters of :data:`DEFAULT_HYPERPARAMETERS` (chosen on validation
data; see the README), which any caller may override.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from hrudder_core.datasets import Episodes, state_action_pairs
from hrudder_core.models.history import HISTORIES
from hrudder_core.models.hopfield import MAPPINGS, HopfieldConfig, HopfieldRUDDER, StoredMemory
from hrudder_core.models.lstm import LSTM_HISTORIES, LSTMRudder, LSTMRudderConfig
from hrudder_core.models.training import TrainConfig, train_ensemble

FAMILIES = ("hopfield", "lstm-rudder")


@dataclass(frozen=True)
class Method:
    """A parsed method name."""

    family: str
    history: str
    mapping: str = "none"
    lr: float | None = None

    @classmethod
    def parse(cls, text: str) -> "Method":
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
        family = parts[0]
        if family == "hopfield" and len(parts) == 3:
            history, mapping = parts[1], parts[2]
            if history not in HISTORIES:
                raise ValueError(f"method {text!r}: unknown history {history!r}; known: {', '.join(HISTORIES)}")
            if mapping not in MAPPINGS:
                raise ValueError(f"method {text!r}: unknown mapping {mapping!r}; known: {', '.join(MAPPINGS)}")
            return cls(family, history, mapping, lr)
        if family == "lstm-rudder" and len(parts) == 2:
            if parts[1] not in LSTM_HISTORIES:
                raise ValueError(f"method {text!r}: LSTM-RUDDER history must be one of {', '.join(LSTM_HISTORIES)}")
            return cls(family, parts[1], "none", lr)
        raise ValueError(
            f"unknown method {text!r}: expected hopfield:HISTORY:MAPPING or lstm-rudder:HISTORY, optionally @LR"
        )

    def __str__(self) -> str:
        base = f"hopfield:{self.history}:{self.mapping}" if self.family == "hopfield" else f"lstm-rudder:{self.history}"
        return base if self.lr is None else f"{base}@{format_lr(self.lr)}"


def format_lr(lr: float) -> str:
    """The paper's spelling of a learning rate: ``1e-4``, ``3e-3``, ``1.5e-3``."""
    mantissa, exponent = f"{lr:e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"


#: Hyper-parameters by family (and mapping), chosen on validation data drawn
#: from a stream separate from every test set (``python -m
#: hrudder_core.evaluate validate``, 500 validation episodes, sizes 8/32/128,
#: on pomdp-k1-p0-r0 and pomdp-k3-p0-r0); the README lists the grids and
#: their scores.  Learning rates are the paper's (1e-3).
DEFAULT_HYPERPARAMETERS: dict[str, dict[str, Any]] = {
    # Unmapped: beta over {0.3, 0.5, 1}; trained only where a history has parameters.
    "hopfield:none": {"model": {"beta": 0.5}, "train": {"lr": 1e-3, "updates": 200}},
    # Mapped: beta over {0.1, 0.3, 0.6, 1, 3}, updates over {0, 50, 200, 400, 600, 1000};
    # longer training lowers the leave-one-out loss but overfits the mapping.
    "hopfield:linear": {"model": {"beta": 0.3}, "train": {"lr": 1e-3, "updates": 200}},
    "hopfield:mlp": {"model": {"beta": 0.3}, "train": {"lr": 1e-3, "updates": 200}},
    # LSTM-RUDDER: updates over {300, 1000, 3000} at lr 1e-3 and {3000, 10000} at
    # lr 1e-4, batch over {8 (the tutorial's), 32}; 32 is better at both rates.
    # Entries "FAMILY@LR" refine the family's defaults for that learning rate.
    "lstm-rudder": {"model": {"n_units": 16}, "train": {"lr": 1e-3, "updates": 3000, "batch_episodes": 32}},
    "lstm-rudder@1e-4": {"train": {"updates": 10000}},
}


def _defaults(method: Method) -> dict[str, dict[str, Any]]:
    """The family's defaults, refined by its ``FAMILY@LR`` entry if there is one."""
    key = f"hopfield:{method.mapping}" if method.family == "hopfield" else "lstm-rudder"
    merged = {"model": {}, "train": {}}
    for entry in (key, f"{key}@{format_lr(method.lr)}" if method.lr is not None else None):
        for part, values in DEFAULT_HYPERPARAMETERS.get(entry, {}).items():
            merged[part].update(values)
    return merged


def _checked(kind: str, cls, values: dict[str, Any], fixed: tuple[str, ...] = ()) -> dict[str, Any]:
    known = {f.name for f in fields(cls)} - set(fixed)
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {kind} hyper-parameter(s) {unknown}; known: {', '.join(sorted(known))}")
    return values


def _to_tensor(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


class Redistributor:
    """A model plus what it needs to redistribute: ``fit`` on training episodes,
    then ``predict`` ``ĝ_t(a_t)`` and ``ĝ_t(ā_t)`` for every step."""

    def __init__(self, method: Method, model: torch.nn.Module, train: TrainConfig):
        self.method = method
        self.model = model
        self.train_config = train
        self.losses: list[float] = []

    def hyperparameters(self) -> dict[str, Any]:
        return {"model": self.model.cfg.to_dict(), "train": self.train_config.to_dict()}

    def fit(self, episodes: Episodes, generator: torch.Generator) -> list[float]:
        """Train on ``episodes`` (minibatches drawn from ``generator``); the loss of every update."""
        return fit_ensemble([self], [episodes], [generator])[0]

    def _ensemble_key(self, n_episodes: int, horizon: int) -> Any:
        """Models whose keys are equal train as one batched model."""
        return None

    def _fitted(self, u: torch.Tensor, returns: torch.Tensor) -> None:
        """Hook run after training with the training data."""

    def predict(
        self, obs: np.ndarray, actions: np.ndarray, relevant: np.ndarray | None = None, batch: int = 256
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(E, T, F), (E, T) -> g_hat, g_hat_alt``, both ``(E, T)`` float32.

        ``relevant`` (``(E, T)`` bool) marks the steps whose predictions are
        needed; a model may leave the others NaN when that saves work (the
        score of an irrelevant step is 0 whatever the predictions are)."""
        g, g_alt = [], []
        with torch.no_grad():
            for start in range(0, obs.shape[0], batch):
                rows = slice(start, start + batch)
                u, u_alt = (_to_tensor(x) for x in state_action_pairs(obs[rows], actions[rows]))
                mask = None if relevant is None else torch.from_numpy(np.asarray(relevant[rows], dtype=bool))
                a, b = self._predict(u, u_alt, mask)
                g.append(a.numpy())
                g_alt.append(b.numpy())
        return np.concatenate(g).astype(np.float32), np.concatenate(g_alt).astype(np.float32)

    def _predict(
        self, u: torch.Tensor, u_alt: torch.Tensor, relevant: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError


def fit_ensemble(
    redistributors: list[Redistributor], episodes: list[Episodes], generators: list[torch.Generator]
) -> list[list[float]]:
    """Fit redistributors of one method and hyper-parameters, each on its own
    episodes with its own generator, batched as few models as shapes allow
    (:func:`hrudder_core.models.training.train_ensemble`); the losses of every update, per model."""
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
        groups[(tuple(u.shape[1:]), r._ensemble_key(*u.shape[:2]))].append(i)
    for members in groups.values():
        losses = train_ensemble(
            [redistributors[i].model for i in members],
            [data[i] for i in members],
            redistributors[members[0]].train_config,
            [generators[i] for i in members],
        )
        for i, loss in zip(members, losses):
            redistributors[i].losses = loss
    for r, (u, returns) in zip(redistributors, data):
        r._fitted(u, returns)
    return [r.losses for r in redistributors]


def json_key(value: Any) -> str:
    """A canonical JSON spelling, for comparing nested hyper-parameter dicts."""
    return json.dumps(value, sort_keys=True)


class HopfieldRedistributor(Redistributor):
    """Hopfield-RUDDER: the training episodes are the stored-pattern memory."""

    model: HopfieldRUDDER

    def __init__(self, method: Method, model: HopfieldRUDDER, train: TrainConfig):
        super().__init__(method, model, train)
        self.memory: StoredMemory | None = None

    def _ensemble_key(self, n_episodes, horizon):
        # One memory size per update and batch.
        return self.train_config.hopfield_episodes(n_episodes, horizon)

    def _fitted(self, u, returns):
        with torch.no_grad():
            self.memory = self.model.store(u, returns)

    def _predict(self, u, u_alt, relevant):
        if self.memory is None:
            raise RuntimeError("fit() the model before predict()")
        return self.model.predict(self.memory, u, u_alt, relevant)


class LSTMRedistributor(Redistributor):
    """LSTM-RUDDER (cheap to evaluate: always predicts every step)."""


    def _predict(self, u, u_alt, relevant):
        return self.model(u, u_alt)


def resolve_configs(
    method: Method | str,
    model_overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
) -> tuple[HopfieldConfig | LSTMRudderConfig, TrainConfig]:
    """The model and training configuration of ``method``: the defaults of
    :data:`DEFAULT_HYPERPARAMETERS`, then the overrides, then the method's ``@lr``."""
    method = Method.parse(method) if isinstance(method, str) else method
    defaults = _defaults(method)
    train_kw = {**defaults["train"], **(train_overrides or {})}
    if method.lr is not None:
        train_kw["lr"] = method.lr
    train = TrainConfig(**_checked("training", TrainConfig, train_kw))
    model_kw = {**defaults["model"], **(model_overrides or {})}
    if method.family == "hopfield":
        model_kw = _checked("model", HopfieldConfig, model_kw, fixed=("history", "mapping"))
        return HopfieldConfig(history=method.history, mapping=method.mapping, **model_kw), train
    return LSTMRudderConfig(
        history=method.history, **_checked("model", LSTMRudderConfig, model_kw, ("history",))
    ), train


def make_redistributor(
    method: Method | str,
    n_features: int,
    generator: torch.Generator,
    model_overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
) -> Redistributor:
    """Build an untrained :class:`Redistributor` for observations of
    ``n_features`` features; weights are initialised from ``generator``."""
    method = Method.parse(method) if isinstance(method, str) else method
    cfg, train = resolve_configs(method, model_overrides, train_overrides)
    k = n_features + 2  # u_t = o_t ++ one_hot(a_t)
    if isinstance(cfg, HopfieldConfig):
        return HopfieldRedistributor(method, HopfieldRUDDER(cfg, k, generator), train)
    return LSTMRedistributor(method, LSTMRudder(cfg, k, generator), train)


__all__ = [
    "DEFAULT_HYPERPARAMETERS",
    "FAMILIES",
    "HopfieldRedistributor",
    "LSTMRedistributor",
    "Method",
    "Redistributor",
    "fit_ensemble",
    "make_redistributor",
    "resolve_configs",
]

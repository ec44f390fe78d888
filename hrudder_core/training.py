"""Training loops (Adam) for Hopfield-RUDDER and LSTM-RUDDER.

Both take state-action patterns ``u (E, T, K)`` and returns ``(E,)`` as
tensors and an explicit ``torch.Generator`` for minibatch sampling, and return
the loss of every update so that convergence can be checked.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable, Iterator

import torch
from torch import Tensor

from hrudder_core.memory import retrieve
from hrudder_core.models.hopfield import HopfieldRUDDER
from hrudder_core.models.lstm import LSTMRudder


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation of one model.

    Attributes:
        lr: Adam learning rate.
        updates: number of Adam updates.
        batch_episodes: query episodes per update (Hopfield) or the batch size (LSTM).
        memory_episodes: Hopfield only: episodes whose patterns form the
            memory of an update (the query episodes among them, each masked
            out for its own queries).  Small sets train on all episodes.
        last_step_weight: Hopfield only: weight of the last step in the MSE
            over steps (1 = plain mean over all steps).
        weight_decay: Adam's L2 penalty.
    """

    lr: float = 1e-3
    updates: int = 200
    batch_episodes: int = 32
    memory_episodes: int = 128
    last_step_weight: float = 1.0
    weight_decay: float = 0.0

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ValueError(f"lr={self.lr!r} must be > 0")
        if self.updates < 0:
            raise ValueError(f"updates={self.updates!r} must be >= 0")
        if self.batch_episodes < 1 or self.memory_episodes < 2:
            raise ValueError(
                f"batch_episodes={self.batch_episodes!r} must be >= 1 and memory_episodes={self.memory_episodes!r} >= 2"
            )

    def to_dict(self) -> dict:
        return asdict(self)


def _step_weights(horizon: int, last_step_weight: float) -> Tensor:
    w = torch.ones(horizon)
    w[-1] = last_step_weight
    return w / w.sum()


def _adam(model: torch.nn.Module, cfg: TrainConfig, minibatch_loss: Callable[[], Tensor]) -> list[float]:
    """``cfg.updates`` Adam steps on ``minibatch_loss()``; the loss of each step."""
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    losses = []
    model.train()
    for _ in range(cfg.updates):
        loss = minibatch_loss()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    model.eval()
    return losses


def train_hopfield(
    model: HopfieldRUDDER, u: Tensor, returns: Tensor, cfg: TrainConfig, generator: torch.Generator
) -> list[float]:
    """Fit the learned parts of Hopfield-RUDDER (mapping, reset gate, LSTM history).

    Each update draws ``memory_episodes`` episodes (all of them if fewer) as
    the memory and the first ``batch_episodes`` of those as queries; every
    query's own episode is masked out (leave-one-episode-out).  Loss:
    ``Σ_t w_t (ĝ_t - G)²`` averaged over query episodes, ``w`` uniform over
    steps except ``last_step_weight``.
    """
    n_episodes, horizon = u.shape[:2]
    if n_episodes < 2:
        raise ValueError(f"leave-one-episode-out training needs >= 2 episodes, got {n_episodes}")
    if not model.trainable:
        return []
    weights = _step_weights(horizon, cfg.last_step_weight)
    n_mem = min(n_episodes, cfg.memory_episodes)
    n_query = min(n_mem, cfg.batch_episodes)
    groups = torch.arange(n_mem).repeat_interleave(horizon)
    q = n_query * horizon

    def minibatch_loss() -> Tensor:
        chosen = torch.randperm(n_episodes, generator=generator)[:n_mem]
        v, _ = model.patterns(u[chosen])
        keys = model.embed(v).reshape(n_mem * horizon, -1)
        values = returns[chosen].repeat_interleave(horizon)
        g = retrieve(keys[:q], keys, values, model.cfg.beta, None, groups[:q], groups)
        err = (g - values[:q]).reshape(n_query, horizon) ** 2
        return (err * weights).sum(dim=1).mean()

    return _adam(model, cfg, minibatch_loss)


def _shuffled_batches(n: int, batch: int, generator: torch.Generator) -> Iterator[Tensor]:
    """Endless minibatches of indices, without replacement within each pass."""
    while True:
        order = torch.randperm(n, generator=generator)
        for start in range(0, n - batch + 1, batch):
            yield order[start : start + batch]


def train_lstm(
    model: LSTMRudder, u: Tensor, returns: Tensor, cfg: TrainConfig, generator: torch.Generator
) -> list[float]:
    """Fit LSTM-RUDDER with its RUDDER loss on minibatches of ``batch_episodes``
    episodes drawn without replacement within each pass over the data."""
    batches = _shuffled_batches(u.shape[0], min(cfg.batch_episodes, u.shape[0]), generator)

    def minibatch_loss() -> Tensor:
        idx = next(batches)
        return model.loss(u[idx], returns[idx])

    return _adam(model, cfg, minibatch_loss)

"""Training (Adam) of Hopfield-RUDDER and LSTM-RUDDER, one model or an
ensemble of R models at once.

The entry point is :func:`train_ensemble`: R models of one configuration,
each with its own data set (state-action patterns ``u (E_r, T, K)``, returns
``(E_r,)``) and its own ``torch.Generator`` for minibatch draws, trained as
one batched model.  A single model (R = 1) skips the batching; a run trained
alone and the same run trained in a batch agree to rounding (tested).
Every update's loss is returned so that convergence can be checked.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from typing import Callable, Collection, Iterator

import torch
from torch import Tensor, nn
from torch.func import functional_call, stack_module_state, vmap

from hrudder_core.models.hopfield import HopfieldRUDDER
from hrudder_core.models.lstm import LSTMRudder
from hrudder_core.models.memory import leave_one_out_bias, retrieve
from hrudder_core.models.padding import masked_step_weights


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation of one model.

    Attributes:
        lr: Adam learning rate.
        updates: number of Adam updates.
        batch_episodes: LSTM only: the minibatch size in episodes.
        memory_steps: Hopfield only: the memory of an update holds the
            patterns of ``max(2, memory_steps // T)`` episodes (all of them in
            small sets), so its cost does not grow with the horizon T.
        query_steps: Hopfield only: the first ``max(1, query_steps // T)``
            of those episodes are the queries, each masked out for its own
            queries (leave-one-episode-out).
        last_step_weight: Hopfield only: weight of the last step in the MSE
            over steps (1 = plain mean over all steps).
        weight_decay: Adam's L2 penalty (toward 0).
        shrinkage: ``λ`` of the penalty ``λ Σ_θ ‖θ - θ₀‖²`` toward the
            initialisation ``θ₀``, summed over the trainable tensors: for
            Hopfield-RUDDER, toward the identity mapping and the open reset
            gate, i.e. toward the untrained model, which a small training
            set then has to out-argue.  It would hold an LSTM history at
            its random draw too, so the LSTM histories' defaults leave it
            at 0.  0 turns it off.
    """

    lr: float = 1e-3
    updates: int = 200
    batch_episodes: int = 32
    memory_steps: int = 4096
    query_steps: int = 256
    last_step_weight: float = 1.0
    weight_decay: float = 0.0
    shrinkage: float = 0.0

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ValueError(f"lr={self.lr!r} must be > 0")
        if not self.shrinkage >= 0:
            raise ValueError(f"shrinkage={self.shrinkage!r} must be >= 0")
        if self.updates < 0:
            raise ValueError(f"updates={self.updates!r} must be >= 0")
        for name in ("batch_episodes", "memory_steps", "query_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 1")

    def hopfield_episodes(self, n_episodes: int, horizon: int) -> tuple[int, int]:
        """Hopfield: ``(memory, query)`` episodes per update for a training
        set of ``n_episodes`` episodes of ``horizon`` steps."""
        n_mem = min(n_episodes, max(2, self.memory_steps // horizon))
        return n_mem, min(n_mem, max(1, self.query_steps // horizon))

    def to_dict(self) -> dict:
        return asdict(self)


def step_weights(horizon: int, last_step_weight: float) -> Tensor:
    """Hopfield: the weights ``w_t`` of the MSE over steps, ``w = (1, …, 1, last_step_weight) / Σ``.

    Shape:
        out: ``(T,)``.
    """
    w = torch.ones(horizon)
    w[-1] = last_step_weight
    return w / w.sum()


def hopfield_loss(
    model: HopfieldRUDDER, u: Tensor, returns: Tensor, loo: Tensor, weights: Tensor, mask: Tensor | None = None
) -> Tensor:
    """Leave-one-episode-out loss of one update: the episodes ``u`` form the
    memory, the first ``Q`` of them are the queries, each blind to its own
    episode's patterns by the logit bias ``loo``
    (:func:`hrudder_core.models.memory.leave_one_out_bias`):
    ``mean_e Σ_t w_t (ĝ_t - G_e)²``.  With ``mask`` (padded episodes) the
    padding is no stored pattern and ``weights`` are per episode
    (:func:`masked_step_weights`).

    Shape:
        u: ``(E, T, K)``; returns: ``(E,)``; loo: ``(Q·T, E·T)``; weights: ``(T,)`` or ``(Q, T)``;
        mask: ``(E, T)`` bool; out: ``()``.
    """
    n_mem, horizon = u.shape[:2]
    q = loo.shape[0]
    v, _ = model.patterns(u)
    keys = model.embed(v).reshape(n_mem * horizon, -1)
    values = returns.repeat_interleave(horizon)
    if mask is not None:  # the histories are causal: padding at the end changes no real step
        loo = loo.masked_fill(~mask.reshape(1, -1), float("-inf"))
    g = retrieve(keys[:q], keys, values, model.cfg.beta, loo)
    err = (g - values[:q]).reshape(q // horizon, horizon) ** 2
    return (err * weights).sum(dim=1).mean()


def episode_draws(n: int, size: int, generator: torch.Generator) -> Iterator[tuple[Tensor, None]]:
    """Hopfield: a fresh random subset of ``size`` of ``n`` episodes per update.

    Shape:
        indices: ``(size,)``; no row weights.
    """
    while True:
        yield torch.randperm(n, generator=generator)[:size], None


def shuffled_batches(n: int, batch: int, generator: torch.Generator) -> Iterator[tuple[Tensor, Tensor]]:
    """LSTM: endless minibatches ``(indices, weights)`` of ``batch`` rows,
    without replacement within each pass.  A set smaller than ``batch`` is
    one batch of all its episodes, padded to ``batch`` rows of weight 0, so
    that models of every training size share one batch shape.

    Shape:
        indices, weights: ``(batch,)`` each.
    """
    size = min(n, batch)
    pad = batch - size
    weights = torch.cat([torch.ones(size), torch.zeros(pad)])
    while True:
        order = torch.randperm(n, generator=generator)
        for start in range(0, n - size + 1, size):
            yield torch.cat([order[start : start + size], order.new_zeros(pad)]), weights


Data = list[tuple[Tensor, Tensor]]
#: ``loss(model, u (B, T, K), returns (B,), row weights (B,) or None, step mask (B, T) or None) -> ()``.
LossFn = Callable[[nn.Module, Tensor, Tensor, "Tensor | None", "Tensor | None"], Tensor]


@dataclass(frozen=True)
class Objective:
    """What one family's training needs: per model, endless minibatch draws
    ``(indices, row weights or None)``, and the loss of one minibatch."""

    draws: list[Iterator[tuple[Tensor, Tensor | None]]]
    loss: LossFn
    weighted: bool  # whether the draws carry row weights


#: ``(template model, data, cfg, generators) -> Objective``, or None when there is nothing to train.
ObjectiveFn = Callable[[nn.Module, Data, TrainConfig, list], "Objective | None"]
#: ``(update counts, fn(update, member indices))``: see :func:`train_ensemble`.
Checkpoint = tuple[Collection[int], Callable[[int, list[int]], None]]


def hopfield_objective(template: HopfieldRUDDER, data: Data, cfg: TrainConfig, generators: list) -> Objective | None:
    """Leave-one-episode-out retrieval (:func:`hopfield_loss`) on random episode subsets;
    None for a model without parameters (its training episodes are all it needs)."""
    if not template.trainable:
        return None
    horizon = data[0][0].shape[1]
    if min(u.shape[0] for u, _ in data) < 2:
        raise ValueError("leave-one-episode-out training needs >= 2 episodes per model")
    sizes = {cfg.hopfield_episodes(u.shape[0], horizon) for u, _ in data}
    if len(sizes) != 1:
        raise ValueError(f"an ensemble of Hopfield models needs one memory size per update, got {sorted(sizes)}")
    n_mem, n_query = sizes.pop()
    weights = step_weights(horizon, cfg.last_step_weight)
    draws = [episode_draws(u.shape[0], n_mem, g) for (u, _), g in zip(data, generators)]
    groups = torch.arange(n_mem).repeat_interleave(horizon)
    loo = leave_one_out_bias(groups[: n_query * horizon], groups)

    def loss(module, u, returns, _, mask):
        if mask is None:
            return hopfield_loss(module, u, returns, loo, weights)
        return hopfield_loss(module, u, returns, loo, masked_step_weights(mask[:n_query], cfg.last_step_weight), mask)

    return Objective(draws, loss, weighted=False)


def lstm_objective(template: LSTMRudder, data: Data, cfg: TrainConfig, generators: list) -> Objective:
    """LSTM-RUDDER's own loss (:meth:`hrudder_core.models.lstm.LSTMRudder.loss`) on shuffled minibatches."""
    draws = [shuffled_batches(u.shape[0], cfg.batch_episodes, g) for (u, _), g in zip(data, generators)]

    def loss(module, u, returns, weights, mask):
        return module.loss(u, returns, weights, mask)

    return Objective(draws, loss, weighted=True)


def _check_ensemble(models: list[nn.Module], data: Data, generators: list) -> None:
    if not models or not (len(models) == len(data) == len(generators)):
        raise ValueError(f"need one data set and generator per model: {len(models)} models, {len(data)} data sets, {len(generators)} generators")
    shapes = {(type(m), m.cfg, tuple(u.shape[1:])) for m, (u, _) in zip(models, data)}
    if len(shapes) != 1:
        raise ValueError(f"an ensemble needs models of one configuration and data of one (T, K); got {len(shapes)} kinds")


class _LossOf(nn.Module):
    """``forward(u, returns) = loss(model, u, returns)``, so that
    ``functional_call`` can run a loss that uses any of the model's methods."""

    def __init__(self, model: nn.Module, loss):
        super().__init__()
        self.model = model
        self.loss = loss

    def forward(self, u: Tensor, returns: Tensor, weights: Tensor | None, mask: Tensor | None) -> Tensor:
        return self.loss(self.model, u, returns, weights, mask)


def train_ensemble(
    models: list[nn.Module],
    data: Data,
    cfg: TrainConfig,
    generators: list[torch.Generator],
    objective: ObjectiveFn,
    masks: list[Tensor] | None = None,
    checkpoint: Checkpoint | None = None,
) -> list[list[float]]:
    """Train R models of one configuration, each on its own data set, as one
    batched model.

    The parameters of the R models are stacked along a leading model axis and
    the per-model loss is ``torch.func.vmap``-ed over it, so each update costs
    one pass of batched operations instead of R passes: the recurrent
    histories and LSTM-RUDDER are sequential over time and cost Python
    overhead per step, which the batch shares.  The summed loss has each
    model's own gradient in its slice, and Adam is elementwise, so every
    model follows the same trajectory as if trained alone (up to the
    rounding of batched kernels).

    Args:
        models: R untrained models of one family, configuration and input width.
        data: per model ``(u (E_r, T, K), returns (E_r,))``; ``E_r`` may differ.
        cfg: optimisation, shared by all.
        generators: per model, the minibatch draws (each model's draws are
            its own, so its trajectory does not depend on its companions).
        objective: the family's draws and loss (:func:`hopfield_objective`,
            :func:`lstm_objective`; the registry names each family's).
        masks: per model, the real steps ``(E_r, T)`` of episodes zero-padded to ``T``
            (:func:`pad_episodes`); None: every step is real.
        checkpoint: ``(at, fn)``: after each update count in ``at`` the models'
            parameters are written back and ``fn(update, members)`` is called
            with the indices of the models now at that update (all of them,
            or one at a time where a family cannot be batched), e.g. to score
            a held-out set along training.  It observes only: the trajectory
            is the one trained without it.

    Returns:
        The loss of every update, per model.
    """
    _check_ensemble(models, data, generators)
    template = models[0]
    setup = objective(template, data, cfg, generators)
    if setup is None:
        return [[] for _ in models]
    if len(models) > 1 and not _vmappable(template):  # aten::lstm (lstm-full) has no vmap batching rule
        masks_or_none = masks or [None] * len(models)
        return [train_ensemble([m], [d], cfg, [g], objective, None if k is None else [k], _one(checkpoint, i))[0]
                for i, (m, d, g, k) in enumerate(zip(models, data, generators, masks_or_none))]
    # One padded tensor per input, so a whole update is gathered by one index.
    n_max = max(u.shape[0] for u, _ in data)
    u_all = torch.stack([nn.functional.pad(u, (0, 0, 0, 0, 0, n_max - u.shape[0])) for u, _ in data])
    r_all = torch.stack([nn.functional.pad(r, (0, n_max - r.shape[0])) for _, r in data])
    m_all = None if masks is None else torch.stack([nn.functional.pad(m, (0, 0, 0, n_max - m.shape[0])) for m in masks])
    params, batched_loss, trainable = _batched(models, setup)
    optimiser = torch.optim.Adam(trainable, lr=cfg.lr, weight_decay=cfg.weight_decay)
    # Stacked parameters keep each model's penalty in its own slice, as the loss does.
    anchors = [p.detach().clone() for p in trainable] if cfg.shrinkage else []
    rows = torch.arange(len(models))[:, None]
    history = torch.empty(cfg.updates, len(models))
    for step in range(cfg.updates):
        idx, row_weights = zip(*(next(d) for d in setup.draws))
        idx = torch.stack(idx)
        row_weights = None if row_weights[0] is None else torch.stack(row_weights)
        per_model = batched_loss(u_all[rows, idx], r_all[rows, idx], row_weights, None if m_all is None else m_all[rows, idx])
        optimiser.zero_grad(set_to_none=True)
        total = per_model.sum()
        if anchors:
            total = total + cfg.shrinkage * sum(((p - a) ** 2).sum() for p, a in zip(trainable, anchors))
        total.backward()
        optimiser.step()
        history[step] = per_model.detach()
        if checkpoint is not None and step + 1 in checkpoint[0]:
            if params is not None:
                _unstack(params, models)
            checkpoint[1](step + 1, list(range(len(models))))
    if params is not None:
        _unstack(params, models)
    return history.T.tolist()


def _one(checkpoint: Checkpoint | None, index: int) -> Checkpoint | None:
    """``checkpoint`` for a lone member ``index`` of an ensemble trained one model at a time."""
    if checkpoint is None:
        return None
    at, fn = checkpoint
    return at, lambda update, _: fn(update, [index])


def _batched(models: list[nn.Module], setup: Objective):
    """``(stacked parameters or None, loss of all models (R,), trainable tensors)``."""
    template = models[0]
    loss = setup.loss
    if len(models) == 1:  # nothing to batch: skip vmap's per-operation cost
        batched_loss = lambda u, returns, w, m: loss(  # noqa: E731
            template, u[0], returns[0], None if w is None else w[0], None if m is None else m[0]
        )[None]
        return None, batched_loss, [p for p in template.parameters() if p.requires_grad]
    params, buffers = stack_module_state(models)
    wrapper = _LossOf(copy.deepcopy(template).to("meta"), loss)
    prefix = lambda state: {f"model.{name}": t for name, t in state.items()}  # noqa: E731

    def model_loss(p, b, u, returns, weights, mask):
        return functional_call(wrapper, (prefix(p), prefix(b)), (u, returns, weights, mask))

    # Draws without row weights (None) are not mapped over; nor is a missing mask.
    def batched_loss(u, returns, weights, mask):
        in_dims = (0, 0, 0, 0, 0 if setup.weighted else None, None if mask is None else 0)
        return vmap(model_loss, in_dims=in_dims)(params, buffers, u, returns, weights, mask)

    return params, batched_loss, [p for p in params.values() if p.requires_grad]


def _vmappable(module: nn.Module) -> bool:
    return not any(isinstance(m, nn.LSTM) for m in module.modules())


@torch.no_grad()
def _unstack(params: dict[str, Tensor], models: list[nn.Module]) -> None:
    """Copy slice r of every stacked parameter back into model r."""
    for r, model in enumerate(models):
        for name, param in model.named_parameters():
            param.copy_(params[name][r])

"""The one-model-at-a-time baselines the bench scripts time hrudder against.

Each is what a straightforward implementation does: autograd through a
per-step LSTM loop, one Adam run per model, and for Hopfield-RUDDER's
evaluation ``softmax(β Q Kᵀ) G`` of every step and both actions against every
stored (unmerged) pattern, in blocks of 256 queries.  Same models, same
hyper-parameters, same data: only the implementation differs.
"""

from __future__ import annotations

import numpy as np
import torch

from hrudder_core.datasets import Episodes, state_action_pairs
from hrudder_core.models import Redistributor
from hrudder_core.models.training import episode_draws, shuffled_batches, step_weights


def _tensor(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


def lstm_forward(model, u: torch.Tensor, u_alt: torch.Tensor | None = None):
    """LSTM-RUDDER's forward with autograd recording every step (``(B, T, K) -> (B, T)``)."""
    v_h, v_h_alt = model.history(u, u_alt)
    z = torch.tanh(torch.cat([v_h, u], -1) @ model.w_z.T + model.b_z)
    z_alt = None if u_alt is None else torch.tanh(torch.cat([v_h_alt, u_alt], -1) @ model.w_z.T + model.b_z)
    c = u.new_zeros(u.shape[0], model.cfg.n_units)
    cells, alts = [], []
    for t in range(u.shape[1]):
        i = torch.sigmoid(c @ model.r_i.T + model.b_i)
        if z_alt is not None:
            alts.append(c + i * z_alt[:, t])
        c = c + i * z[:, t]
        cells.append(c)
    g = model.head(torch.stack(cells, 1)).squeeze(-1)
    return g, (None if z_alt is None else model.head(torch.stack(alts, 1)).squeeze(-1))


def fit(red: Redistributor, episodes: Episodes, generator: torch.Generator) -> None:
    """One model, one Adam run, plain autograd."""
    u, _ = state_action_pairs(episodes.obs, episodes.actions)
    u, returns = _tensor(u), _tensor(episodes.returns)
    cfg, model = red.train_config, red.model
    params = [p for p in model.parameters() if p.requires_grad]
    if params:
        optimiser = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        draws, loss_of = NAIVE[red.family.name][0](model, cfg, u, returns, generator)
        for _ in range(cfg.updates):
            loss = loss_of(*next(draws))
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    red.train_u, red.train_returns = u, returns


def _hopfield_setup(model, cfg, u, returns, generator):
    n_mem, n_query = cfg.hopfield_episodes(*u.shape[:2])
    draws = episode_draws(u.shape[0], n_mem, generator)
    weights = step_weights(u.shape[1], cfg.last_step_weight)
    return draws, lambda idx, _: _hopfield_loss(model, u[idx], returns[idx], n_query, weights)  # masks with masked_fill


def _lstm_setup(model, cfg, u, returns, generator):
    def loss(idx, rows):
        g, _ = lstm_forward(model, u[idx])
        err = (g[:, -1] - returns[idx]) ** 2 + model.cfg.aux_weight * torch.mean((g - returns[idx][:, None]) ** 2, 1)
        return (err * rows).sum() / rows.sum()

    return shuffled_batches(u.shape[0], cfg.batch_episodes, generator), loss


def _hopfield_loss(model, u, returns, n_query, weights):
    n_mem, horizon = u.shape[:2]
    v, _ = model.patterns(u)
    keys = model.embed(v).reshape(n_mem * horizon, -1)
    values = returns.repeat_interleave(horizon)
    groups = torch.arange(n_mem).repeat_interleave(horizon)
    q = n_query * horizon
    logits = model.cfg.beta * keys[:q] @ keys.T
    logits = logits.masked_fill(groups[:q, None] == groups[None, :], float("-inf"))
    g = torch.softmax(logits, dim=-1) @ values
    return (((g - values[:q]).reshape(n_query, horizon) ** 2) * weights).sum(1).mean()


@torch.no_grad()
def predict(red: Redistributor, obs: np.ndarray, actions: np.ndarray, block: int = 256):
    """``ĝ_t(a_t), ĝ_t(ā_t)`` of every step, ``(E, T)`` each."""
    u, u_alt = (_tensor(x) for x in state_action_pairs(obs, actions))
    return NAIVE[red.family.name][1](red, u, u_alt, block)


def _lstm_predict(red, u, u_alt, block):
    g, g_alt = lstm_forward(red.model, u, u_alt)
    return g.numpy(), g_alt.numpy()


def _hopfield_predict(red, u, u_alt, block):
    model = red.model
    v, _ = model.patterns(red.train_u)
    keys = model.embed(v)
    keys = keys.reshape(-1, keys.shape[-1])
    values = red.train_returns.repeat_interleave(red.train_u.shape[1])
    v, v_alt = model.patterns(u, u_alt)
    queries = model.embed(torch.cat([v, v_alt])).reshape(-1, keys.shape[1])
    out = torch.cat(
        [torch.softmax(model.cfg.beta * q @ keys.T, dim=-1) @ values for q in queries.split(block)]
    ).reshape(2, *u.shape[:2])
    return out[0].numpy(), out[1].numpy()


#: The naive implementation of each family: (training setup, prediction).
NAIVE = {"hopfield": (_hopfield_setup, _hopfield_predict), "lstm-rudder": (_lstm_setup, _lstm_predict)}

"""Training on episodes of any length: the padding changes no loss, and equal lengths take the unpadded path."""

from __future__ import annotations

import pytest
import torch

from hrudder_core.models import build_redistributor
from hrudder_core.models.padding import pad_episodes, step_mask
from hrudder_core.models.training import TrainConfig, hopfield_objective, lstm_objective


def episodes(lengths, k=5, seed=0):
    gen = torch.Generator().manual_seed(seed)
    eps = [torch.rand(t, k, generator=gen) for t in lengths]
    returns = torch.tensor([float(i % 2) for i in range(len(lengths))])
    return eps, returns


def full_batch_loss(method, u, returns, mask):
    """The family's loss of one update over all episodes (memory = queries = every episode)."""
    red = build_redistributor(method, u.shape[-1], torch.Generator().manual_seed(1))
    cfg = TrainConfig(memory_steps=10_000, query_steps=10_000, batch_episodes=len(returns), last_step_weight=3.0)
    objective = (hopfield_objective if method.startswith("hopfield") else lstm_objective)(
        red.model, [(u, returns)], cfg, [torch.Generator()]
    )
    weights = None if method.startswith("hopfield") else torch.ones(len(returns))
    return objective.loss(red.model, u, returns, weights, mask)


@pytest.mark.parametrize("method", ["hopfield:reset-max:linear", "lstm-rudder:reset-max"])
def test_padding_changes_no_loss(method):
    eps, returns = episodes([7, 3, 5, 7, 2, 6])
    u, mask = pad_episodes(eps)
    longer = torch.nn.functional.pad(u, (0, 0, 0, 4))  # four more steps of padding
    a = full_batch_loss(method, u, returns, mask)
    b = full_batch_loss(method, longer, returns, step_mask(mask.sum(1), 11))
    assert torch.isfinite(a) and a.item() == pytest.approx(b.item(), rel=1e-5)
    # Equal lengths: no mask, and a mask of all real steps gives the same loss.
    eps, returns = episodes([6] * 4)
    u, mask = pad_episodes(eps)
    assert mask is None
    unmasked = full_batch_loss(method, u, returns, None)
    assert unmasked.item() == pytest.approx(full_batch_loss(method, u, returns, step_mask(torch.full((4,), 6), 6)).item(), rel=1e-6)


def test_a_short_episode_is_scored_at_its_own_last_step():
    # LSTM-RUDDER's main term reads ĝ at each episode's last real step, not at the padded end.
    eps, returns = episodes([2, 6])
    u, mask = pad_episodes(eps)
    red = build_redistributor("lstm-rudder:none", 5, torch.Generator().manual_seed(1))
    g, _ = red.model(u)
    aux = red.model.cfg.aux_weight
    expected = sum(
        (g[i, n - 1] - returns[i]) ** 2 + aux * ((g[i, :n] - returns[i]) ** 2).mean() for i, n in enumerate((2, 6))
    ) / 2
    assert red.model.loss(u, returns, None, mask).item() == pytest.approx(expected.item(), rel=1e-6)

"""Episodes of any length in one batch: zero padding at the end and a mask of the real steps.

Every history and LSTM-RUDDER is causal, so padding after an episode's last
step changes none of its real steps; the losses only have to leave the
padding out (:func:`hrudder_core.models.training.hopfield_loss`,
:meth:`hrudder_core.models.lstm.LSTMRudder.loss`).

Example:
    >>> import torch
    >>> u, mask = pad_episodes([torch.ones(3, 2), torch.ones(1, 2)])
    >>> u.shape, mask.tolist()
    (torch.Size([2, 3, 2]), [[True, True, True], [True, False, False]])
    >>> last_step(mask).tolist()
    [[False, False, True], [True, False, False]]
    >>> pad_episodes([torch.ones(3, 2)] * 2)[1] is None  # equal lengths: no mask, the unpadded path
    True
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def step_mask(lengths: Tensor, horizon: int) -> Tensor:
    """``mask[e, t] = t < T_e``: the real steps of episodes zero-padded to ``horizon`` steps.

    Shape:
        lengths: ``(E,)`` integer; out: ``(E, horizon)`` bool.
    """
    return torch.arange(horizon)[None, :] < lengths[:, None]


def pad_episodes(episodes: list[Tensor]) -> tuple[Tensor, Tensor | None]:
    """Episodes of any length as one zero-padded batch and its :func:`step_mask`; the mask is
    None when all lengths are equal, so that equal-length training is the unpadded path, bit for bit.

    Shape:
        episodes: ``E`` tensors ``(T_e, K)``; out: ``(E, max T_e, K)`` and ``(E, max T_e)`` bool or None.
    """
    lengths = torch.tensor([e.shape[0] for e in episodes])
    horizon = int(lengths.max())
    u = torch.stack([nn.functional.pad(e, (0, 0, 0, horizon - e.shape[0])) for e in episodes])
    return u, (None if bool((lengths == horizon).all()) else step_mask(lengths, horizon))


def last_step(mask: Tensor) -> Tensor:
    """``mask`` reduced to each episode's last real step.

    Shape:
        mask: ``(E, T)`` bool; out: ``(E, T)`` bool.
    """
    return mask & ~torch.cat([mask[:, 1:], mask.new_zeros(mask.shape[0], 1)], dim=1)


def masked_step_weights(mask: Tensor, last_step_weight: float) -> Tensor:
    """:func:`hrudder_core.models.training.step_weights` per episode over its real steps: ``w_{e,t} ∝ mask_{e,t}``, its last step
    ``last_step_weight``, each row summing to 1.

    Shape:
        mask: ``(E, T)`` bool; out: ``(E, T)``.
    """
    w = torch.where(last_step(mask), last_step_weight, mask.float())
    return w / w.sum(dim=1, keepdim=True)

"""Weight initialisation drawn only from explicit generators (no global RNG).

Every model of :mod:`hrudder_core.models` starts from these helpers, so a run
is a function of its seed alone; the order in which a model calls them is its
RNG draw order, which stored runs depend on (bit for bit).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def uniform(shape: tuple[int, ...], bound: float, generator: torch.Generator) -> Tensor:
    """``U(-bound, bound)`` as ``(rand · 2 − 1) · bound``.

    Shape:
        out: ``shape``.
    """
    return (torch.rand(shape, generator=generator) * 2.0 - 1.0) * bound


def xavier_normal(fan_out: int, fan_in: int, generator: torch.Generator) -> Tensor:
    """Xavier-normal weights ``N(0, 1) · sqrt(2 / (fan_in + fan_out))``.

    Shape:
        out: ``(fan_out, fan_in)``.
    """
    return torch.randn(fan_out, fan_in, generator=generator) * math.sqrt(2.0 / (fan_in + fan_out))


def uninitialised(module_cls: type[nn.Module], *args, **kwargs) -> nn.Module:
    """A module with allocated but unset parameters: built on the meta device,
    so PyTorch's default initialisation never draws from the global RNG.  The
    caller sets every parameter."""
    return module_cls(*args, device="meta", **kwargs).to_empty(device="cpu")


def kaiming_linear(fan_in: int, fan_out: int, generator: torch.Generator) -> nn.Linear:
    """A ReLU layer's ``Linear``: Kaiming-uniform weights ``U(±sqrt(6 / fan_in))``,
    then bias ``U(±1 / sqrt(fan_in))``, both from ``generator``.

    Shape:
        weight: ``(fan_out, fan_in)``; bias: ``(fan_out,)``.
    """
    layer = uninitialised(nn.Linear, fan_in, fan_out)
    with torch.no_grad():
        layer.weight.copy_(uniform(layer.weight.shape, math.sqrt(6.0 / fan_in), generator))
        layer.bias.copy_(uniform(layer.bias.shape, 1.0 / math.sqrt(fan_in), generator))
    return layer


def semi_orthogonal(d_in: int, d_out: int, generator: torch.Generator) -> Tensor:
    """A random semi-orthogonal matrix (``Q`` of the QR of a Gaussian ``max × min`` draw),
    which keeps pattern geometry when a linear map changes the width.

    Shape:
        out: ``(d_out, d_in)``.
    """
    q, _ = torch.linalg.qr(torch.randn(max(d_in, d_out), min(d_in, d_out), generator=generator))
    return q if d_out > d_in else q.T

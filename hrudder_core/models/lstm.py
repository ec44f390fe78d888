"""LSTM-RUDDER, the baseline, built as the original authors' RUDDER tutorial
builds it (Arjona-Medina et al., 2019; the tutorial's ``widis-lstm-tools``
``LSTMLayer`` configuration):

* one LSTM layer **without forget and output gates** and with an identity
  output activation, so the cell state is an accumulator;
* the cell input sees the current input only (no recurrent weights), the
  input gate sees the previous hidden state only (no forward weights):

      z_t = tanh(W_z x_t + b_z)
      i_t = σ(R_i h_{t-1} + b_i)
      c_t = c_{t-1} + i_t ⊙ z_t,   h_t = c_t,   ĝ_t = w · h_t + b

* a linear head predicting the return at every step;
* loss: the main loss on the last step plus 0.5 × an auxiliary loss on every
  step, each a true mean of squared errors (the tutorial squares the mean
  error instead; we take the mean of the squares).

The input is ``x_t = u_t`` (history ``none``) or ``[v_h_t ; u_t]`` with
learned reset-max history features (history ``reset-max``).  Because ``i_t``
depends on ``h_{t-1}`` only, the counterfactual ``ĝ_t(ā_t)`` is one extra
cell-input evaluation per step: ``c_{t-1} + i_t ⊙ tanh(W_z x̄_t + b_z)``.

Weights start Xavier-normal, ``b_z ~ N(0, 1)`` and ``b_i ~ N(input_gate_bias, 1)``,
``input_gate_bias = -1`` (the input gate starts mostly closed), all drawn from an explicit generator.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from hrudder_core.models.history import make_history
from hrudder_core.models.init import uninitialised, xavier_normal
from hrudder_core.models.padding import last_step

LSTM_HISTORIES = ("none", "reset-max")


@dataclass(frozen=True)
class LSTMRudderConfig:
    """Architecture of LSTM-RUDDER.

    Attributes:
        history: ``none`` or ``reset-max`` history features in the input.
        n_units: LSTM cells (the tutorial uses 16).
        gate_bias: initial reset-gate bias of the ``reset-max`` features.
        aux_weight: weight of the every-step auxiliary loss.
        input_gate_bias: mean of the input gate's initial bias ``b_i``.  The cell
            accumulates ``Σ_t i_t z_t``, so its initial predictions grow with the
            horizon: over the crafting chain's 250 steps ``-1`` starts them at
            ``|ĝ|`` ~ 50 (a first loss in the thousands), ``-5`` near 1.
    """

    history: str = "none"
    n_units: int = 16
    gate_bias: float = 3.0
    aux_weight: float = 0.5
    input_gate_bias: float = -1.0

    def __post_init__(self) -> None:
        if self.history not in LSTM_HISTORIES:
            raise ValueError(f"LSTM-RUDDER history {self.history!r} unsupported; use one of {LSTM_HISTORIES}")
        if self.n_units < 1:
            raise ValueError(f"n_units={self.n_units!r} must be >= 1")

    def to_dict(self) -> dict:
        return asdict(self)


class AccumulatorLSTM(torch.autograd.Function):
    """The tutorial LSTM's recurrence with a hand-written backward pass.

    Forward, for cell inputs ``z (..., B, T, H)`` and ``R_i (..., H, H)``,
    ``b_i (..., H)`` (leading dims: an ensemble of models):

        i_t = σ(c_{t-1} R_iᵀ + b_i),   c_t = c_{t-1} + i_t ⊙ z_t,   c_{-1} = 0

    returning ``c`` and ``i``, both ``(..., B, T, H)``.  Backward, with
    ``δc_t = ∂L/∂c_t`` accumulated from the last step down:

        δpre_t  = (δc_t ⊙ z_t + ∂L/∂i_t) ⊙ i_t (1 - i_t)
        δc_{t-1} += δc_t + δpre_t R_i,   ∂L/∂z_t = δc_t ⊙ i_t
        ∂L/∂R_i = Σ_t δpre_tᵀ c_{t-1},   ∂L/∂b_i = Σ_t δpre_t

    The loop over time is the cost of LSTM-RUDDER: autograd would record about
    ten operations per step, this runs three per step each way, and the weight
    gradients are one contraction after the loop.  Under ``torch.func.vmap``
    the whole ensemble goes through one call on stacked tensors (the ``vmap``
    rule below) instead of a batching rule per operation and step.
    """

    @staticmethod
    def forward(z: Tensor, r_i: Tensor, b_i: Tensor) -> tuple[Tensor, Tensor]:
        """The forward recursion of the class docstring.

        Shape:
            z: ``(..., B, T, H)``; r_i: ``(..., H, H)``; b_i: ``(..., H)``; out: ``(..., B, T, H)`` each.
        """
        c = z.new_zeros(*z.shape[:-2], z.shape[-1])
        r_t, bias = r_i.mT, b_i.unsqueeze(-2)
        cells, gates = [], []
        for t in range(z.shape[-2]):
            i = torch.sigmoid(torch.matmul(c, r_t) + bias)
            c = torch.addcmul(c, i, z[..., t, :])
            cells.append(c)
            gates.append(i)
        return torch.stack(cells, -2), torch.stack(gates, -2)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        z, r_i, _ = inputs
        cells, gates = output
        ctx.save_for_backward(z, r_i, cells, gates)

    @staticmethod
    def backward(ctx, d_cells: Tensor, d_gates: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The backward recursion of the class docstring.

        Shape:
            d_cells, d_gates: ``(..., B, T, H)``; out: as ``z``, ``r_i``, ``b_i``.
        """
        z, r_i, cells, gates = ctx.saved_tensors
        slope = gates * (1.0 - gates)
        d_pre_from_c = z * slope
        d_pre_from_i = d_gates * slope
        dc = torch.zeros_like(d_cells[..., 0, :])
        d_c_steps, d_pre_steps = [], []
        for t in range(z.shape[-2] - 1, -1, -1):
            dc = dc + d_cells[..., t, :]
            d_pre = torch.addcmul(d_pre_from_i[..., t, :], dc, d_pre_from_c[..., t, :])
            d_c_steps.append(dc)
            d_pre_steps.append(d_pre)
            dc = dc + torch.matmul(d_pre, r_i)
        d_c = torch.stack(d_c_steps[::-1], -2)
        d_pre = torch.stack(d_pre_steps[::-1], -2)
        c_prev = torch.cat([torch.zeros_like(cells[..., :1, :]), cells[..., :-1, :]], -2)
        d_r = torch.einsum("...bth,...btk->...hk", d_pre, c_prev)
        return d_c * gates, d_r, d_pre.sum((-3, -2))

    @staticmethod
    def vmap(info, in_dims, z, r_i, b_i):
        def front(x, dim):
            return x.unsqueeze(0).expand(info.batch_size, *x.shape) if dim is None else x.movedim(dim, 0)

        args = [front(x, d) for x, d in zip((z, r_i, b_i), in_dims)]
        return AccumulatorLSTM.apply(*args), (0, 0)


class LSTMRudder(nn.Module):
    """The LSTM-RUDDER return predictor; see the module docstring."""

    def __init__(self, cfg: LSTMRudderConfig, n_features: int, generator: torch.Generator):
        super().__init__()
        self.cfg = cfg
        self.history = make_history(cfg.history, n_features, generator, cfg.gate_bias)
        d_in = self.history.out_features + n_features
        h = cfg.n_units
        self.w_z = nn.Parameter(xavier_normal(h, d_in, generator))
        self.b_z = nn.Parameter(torch.randn(h, generator=generator))
        self.r_i = nn.Parameter(xavier_normal(h, h, generator))
        self.b_i = nn.Parameter(torch.randn(h, generator=generator) + cfg.input_gate_bias)
        self.head = uninitialised(nn.Linear, h, 1)
        with torch.no_grad():
            self.head.weight.copy_(xavier_normal(1, h, generator))
            self.head.bias.zero_()

    def forward(self, u: Tensor, u_alt: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """Return predictions ``ĝ_t(a_t) = w · c_t + b`` and, with ``u_alt``,
        ``ĝ_t(ā_t) = w · (c_{t-1} + i_t ⊙ tanh(W_z x̄_t + b_z)) + b``.

        Shape:
            u, u_alt: ``(B, T, K)``; out: ``(B, T)`` each.
        """
        v_h, v_h_alt = self.history(u, u_alt)
        # The cell input has no recurrent weights: compute it for all steps at once.
        z = torch.tanh(torch.cat([v_h, u], -1) @ self.w_z.T + self.b_z)
        z_alt = None if u_alt is None else torch.tanh(torch.cat([v_h_alt, u_alt], -1) @ self.w_z.T + self.b_z)
        cells, gates = AccumulatorLSTM.apply(z, self.r_i, self.b_i)
        g = self.head(cells).squeeze(-1)
        if z_alt is None:
            return g, None
        # The counterfactual step t: the real c_{t-1} and i_t (i_t depends on c_{t-1} only).
        c_prev = torch.cat([torch.zeros_like(cells[:, :1]), cells[:, :-1]], 1)
        return g, self.head(c_prev + gates * z_alt).squeeze(-1)

    def loss(self, u: Tensor, returns: Tensor, weights: Tensor | None = None, mask: Tensor | None = None) -> Tensor:
        """``mean_b((ĝ_{T-1} - G)²) + aux_weight · mean_b mean_t((ĝ_t - G)²)``
        over the batch ``u (B, T, K)``, ``returns (B,)``; with ``weights (B,)``
        the means over ``b`` are weighted (0 drops a padding row); with ``mask``
        (episodes zero-padded at the end) ``T-1`` is each episode's last real
        step and the mean over ``t`` runs over its real steps.

        Shape:
            u: ``(B, T, K)``; returns, weights: ``(B,)``; mask: ``(B, T)`` bool; out: ``()``.
        """
        g, _ = self(u)
        if mask is None:
            g_last, aux = g[:, -1], torch.mean((g - returns[:, None]) ** 2, dim=1)
        else:  # the LSTM is causal: the padding changes no real step
            real = mask.to(g.dtype)
            g_last = (g * last_step(mask)).sum(dim=1)
            aux = (((g - returns[:, None]) ** 2) * real).sum(dim=1) / real.sum(dim=1)
        per_episode = (g_last - returns) ** 2 + self.cfg.aux_weight * aux
        if weights is None:
            return per_episode.mean()
        return (per_episode * weights).sum() / weights.sum()

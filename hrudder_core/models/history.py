"""History compression (eq. 4-5 and the alternatives of method.md).

``v_o_t`` are the K features of pair t; ``v_h_t`` summarises the pairs
``i < t`` only (J features), with ``v_h_0 = 0``; the pattern is
``v_t = [v_h_t ; v_o_t]``.

Every module maps ``v_o (B, T, K)`` and the counterfactual pairs
``v_o_alt (B, T, K)`` (the other action at step t, the real history before
it) to ``v_h, v_h_alt``, both ``(B, T, J)``, in one pass.  Only ``reset-max``
looks at the current pair (its gate reads ``v_o_t``), so only there do the
two histories differ.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hrudder_core.models.init import uniform, uninitialised

HISTORIES = ("none", "max", "sum", "reset-max", "lstm-full", "lstm-sparse")


def _shift(v: Tensor) -> Tensor:
    """``out_t = v_{t-1}``, ``out_0 = 0``: the history sees pairs ``< t`` only."""
    return torch.cat([torch.zeros_like(v[:, :1]), v[:, :-1]], dim=1)


class History(nn.Module):
    """Base class: ``forward(v_o, v_o_alt) -> (v_h, v_h_alt)``."""

    def __init__(self, n_features: int, out_features: int):
        super().__init__()
        self.n_features = n_features
        self.out_features = out_features

    def forward(self, v_o: Tensor, v_o_alt: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """``v_h, v_h_alt`` of every step (the same unless the history reads ``v_o_t``).

        Shape:
            v_o, v_o_alt: ``(B, T, K)``; out: ``(B, T, J)`` each.
        """
        v_h = self.summarise(v_o)
        return v_h, (None if v_o_alt is None else v_h)

    def summarise(self, v_o: Tensor) -> Tensor:
        """``v_h_t`` from the pairs ``< t`` (each subclass's formula is in its docstring).

        Shape:
            v_o: ``(B, T, K)``; out: ``(B, T, J)``.
        """
        raise NotImplementedError

    #: Whether :meth:`step` carries the history in O(1) per step (else the
    #: caller recomputes it from the prefix).
    incremental = False

    def step(
        self, v_h_prev: Tensor, v_o_prev: Tensor, v_o_t: Tensor, v_o_alt_t: Tensor
    ) -> tuple[Tensor, Tensor]:
        """One step of the recursion for the online redistributor:
        ``(B, J), (B, K), (B, K), (B, K) -> v_h_t, v_h_alt_t``, both ``(B, J)``,
        from ``v_h_{t-1}``, ``v_o_{t-1}`` (zeros at ``t = 0``), ``v_o_t`` and its
        counterfactual.  Equal to row ``t`` of :meth:`forward` on the whole prefix.

        Shape:
            v_h_prev: ``(B, J)``; v_o_prev, v_o_t, v_o_alt_t: ``(B, K)``; out: ``(B, J)`` each.
        """
        raise NotImplementedError(f"{type(self).__name__} has no O(1) step; recompute from the prefix")


class NoHistory(History):
    """``none``: J = 0."""

    def __init__(self, n_features: int):
        super().__init__(n_features, 0)

    def summarise(self, v_o: Tensor) -> Tensor:
        return v_o.new_zeros(*v_o.shape[:2], 0)

    incremental = True

    def step(self, v_h_prev, v_o_prev, v_o_t, v_o_alt_t):
        return v_h_prev, v_h_prev


class MaxHistory(History):
    """``max`` (eq. 4 without reset): ``v_h_t = max(v_h_{t-1}, v_o_{t-1})``, a
    running maximum over ``{0, v_o_0 .. v_o_{t-1}}``."""

    def __init__(self, n_features: int):
        super().__init__(n_features, n_features)

    def summarise(self, v_o: Tensor) -> Tensor:
        return torch.cummax(_shift(v_o).clamp_min(0.0), dim=1).values

    incremental = True

    def step(self, v_h_prev, v_o_prev, v_o_t, v_o_alt_t):
        v_h = torch.maximum(v_h_prev, v_o_prev)  # v_h_0 = 0 makes this the clamp at 0
        return v_h, v_h


class SumHistory(History):
    """``sum``: ``v_h_t = v_h_{t-1} + v_o_{t-1}``, a running sum."""

    def __init__(self, n_features: int):
        super().__init__(n_features, n_features)

    def summarise(self, v_o: Tensor) -> Tensor:
        return torch.cumsum(_shift(v_o), dim=1)

    incremental = True

    def step(self, v_h_prev, v_o_prev, v_o_t, v_o_alt_t):
        v_h = v_h_prev + v_o_prev
        return v_h, v_h


class ResetMaxHistory(History):
    """``reset-max`` (eq. 4-5, written recursively so that a reset persists):

        v_h_t = max(v_h_{t-1}, v_o_{t-1}) ⊙ σ(W [v_h_{t-1} ; v_o_t] + b)

    with ``W ∈ R^{J×(J+K)}`` learned, J = K.  ``W`` starts at 0 and ``b`` at
    ``gate_bias`` so the gate starts near 1 (a plain running max).  Setting
    ``force_gate`` to a float fixes the gate (1.0 gives eq. 4's running max);
    it exists for tests and ablations.  The counterfactual history at step t
    uses the same ``v_h_{t-1}`` and ``v_o_{t-1}`` but the alternative pair
    ``v_o_alt_t`` in the gate.
    """

    def __init__(self, n_features: int, gate_bias: float = 3.0):
        super().__init__(n_features, n_features)
        self.gate = uninitialised(nn.Linear, 2 * n_features, n_features)
        nn.init.zeros_(self.gate.weight)
        nn.init.constant_(self.gate.bias, gate_bias)
        self.force_gate: float | None = None

    def _gate(self, v_h_prev: Tensor, v_o_t: Tensor) -> Tensor:
        if self.force_gate is not None:
            return torch.full_like(v_h_prev, self.force_gate)
        # F.linear is what the module's forward runs; called directly it skips the module call,
        # a third of a step's cost in the online store's one-episode passes (same numbers).
        gate = self.gate
        return torch.sigmoid(nn.functional.linear(torch.cat([v_h_prev, v_o_t], dim=-1), gate.weight, gate.bias))

    def forward(self, v_o: Tensor, v_o_alt: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """The recursion of the class docstring over all steps, real and counterfactual.

        Shape:
            v_o, v_o_alt: ``(B, T, K)``; out: ``(B, T, J)`` each.
        """
        batch, horizon, k = v_o.shape
        v_h_prev = v_o.new_zeros(batch, k)
        v_o_prev = v_o.new_zeros(batch, k)
        real, alt = [], []
        for t in range(horizon):
            peak = torch.maximum(v_h_prev, v_o_prev)
            v_h = peak * self._gate(v_h_prev, v_o[:, t])
            if v_o_alt is not None:
                alt.append(peak * self._gate(v_h_prev, v_o_alt[:, t]))
            real.append(v_h)
            v_h_prev, v_o_prev = v_h, v_o[:, t]
        return torch.stack(real, 1), (torch.stack(alt, 1) if v_o_alt is not None else None)

    incremental = True

    def step(self, v_h_prev, v_o_prev, v_o_t, v_o_alt_t):
        # One iteration of forward's loop, with the real and the counterfactual
        # pair stacked into one gate evaluation (half the small ops per step).
        # torch.cat([x, x]) is x.repeat(2, 1), the same numbers, at a seventh of repeat's cost.
        peak = torch.maximum(v_h_prev, v_o_prev)
        both = torch.cat([v_o_t, v_o_alt_t])
        v_h = torch.cat([peak, peak]) * self._gate(torch.cat([v_h_prev, v_h_prev]), both)
        n = v_o_t.shape[0]
        return v_h[:n], v_h[n:]


class FullLSTMHistory(History):
    """``lstm-full`` (LSTMf): the hidden state of a fully connected LSTM with
    J = K units after the pairs ``< t``; PyTorch's initialisation
    ``U(-1/sqrt(J), 1/sqrt(J))``, drawn from ``generator``."""

    def __init__(self, n_features: int, generator: torch.Generator):
        super().__init__(n_features, n_features)
        self.lstm = uninitialised(nn.LSTM, n_features, n_features, batch_first=True)
        with torch.no_grad():
            for param in self.lstm.parameters():
                param.copy_(uniform(param.shape, n_features**-0.5, generator))

    def summarise(self, v_o: Tensor) -> Tensor:
        out, _ = self.lstm(v_o)
        return _shift(out)


class SparseLSTMHistory(History):
    """``lstm-sparse`` (LSTMs): J = K independent one-unit LSTMs, unit j sees
    feature j only, i.e. an LSTM whose input and recurrent weights are
    diagonal.  Gates ``i, f, o`` and cell input ``z`` per unit:
    ``g = w_g · x_j + r_g · h_j + b_g``; ``c = f·c + i·tanh(z)``; ``h = o·tanh(c)``.
    Weights start ``U(-1, 1)`` (fan-in 1), the forget-gate bias at 1 so that
    early features are kept, as is common for LSTMs."""

    def __init__(self, n_features: int, generator: torch.Generator):
        super().__init__(n_features, n_features)
        self.w_in = nn.Parameter(uniform((4, n_features), 1.0, generator))
        self.w_rec = nn.Parameter(uniform((4, n_features), 1.0, generator))
        bias = torch.zeros(4, n_features)
        bias[1] = 1.0
        self.bias = nn.Parameter(bias)

    def summarise(self, v_o: Tensor) -> Tensor:
        batch, horizon, k = v_o.shape
        h = v_o.new_zeros(batch, k)
        c = v_o.new_zeros(batch, k)
        out = []
        for t in range(horizon):
            g = v_o[:, t, None, :] * self.w_in + h[:, None, :] * self.w_rec + self.bias  # (B, 4, K)
            i, f, o = torch.sigmoid(g[:, :3]).unbind(1)
            c = f * c + i * torch.tanh(g[:, 3])
            h = o * torch.tanh(c)
            out.append(h)
        return _shift(torch.stack(out, 1))


def make_history(name: str, n_features: int, generator: torch.Generator, gate_bias: float = 3.0) -> History:
    """The history module called ``name`` (one of :data:`HISTORIES`); random
    initial weights come from ``generator``."""
    if name == "none":
        return NoHistory(n_features)
    if name == "max":
        return MaxHistory(n_features)
    if name == "sum":
        return SumHistory(n_features)
    if name == "reset-max":
        return ResetMaxHistory(n_features, gate_bias)
    if name == "lstm-full":
        return FullLSTMHistory(n_features, generator)
    if name == "lstm-sparse":
        return SparseLSTMHistory(n_features, generator)
    raise ValueError(f"unknown history {name!r}; known: {', '.join(HISTORIES)}")

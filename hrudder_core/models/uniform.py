"""Uniform redistribution smoothed over past episodes: the guidance reward of
IRCR (Gangwani et al., 2020, "Learning Guidance Rewards with Trajectory-space
Smoothing"), computed online from the memory of finished episodes.

Each stored episode ``i`` (return ``G_i``, length ``T_i``) credits every one
of its steps uniformly with ``G_i / T_i``.  The guidance reward of a pattern
``v`` is the mean credit over the stored steps with that exact pattern:

    r_g(v) = Σ_{(i,t): v_{i,t} = v} (G_i / T_i)  /  #{(i,t): v_{i,t} = v}

and, for a pattern no stored step has, the memory's mean credit per step
``Σ_i G_i / Σ_i T_i`` (0 when the memory is empty): neutral, neither a bonus
nor a penalty against what the memory has seen.  The pattern is
``v_t = u_t`` (history ``none``: IRCR's state-action pair) or
``v_t = [v_h_t ; u_t]`` with the running max ``v_h_t = max(0, u_0..u_{t−1})``
(history ``max``, for observations that hide the past).  Online,

    ĝ_t = Σ_{τ ≤ t} r_g(v_τ),    ĝ_t(ā_t) = ĝ_{t−1} + r_g(v̄_t)

so ``r_t = ĝ_t − ĝ_{t−1} = r_g(v_t)`` (with ``g_first = zero``) and the
return-equivalence residual ``G − Σ_t r_g(v_t)`` goes to the last step, as for
every method.  Unlike the bench's hindsight ``G/T`` of the episode's own return,
``r_g`` is known at every step: it reads only episodes that already ended.
The step being rewarded is not yet in the memory, so a pattern's first visit
gets the memory's mean.  There is nothing to train: a "retrain" leaves the
model as it is, and the memory is the merged store of
:mod:`hrudder_core.online.store` with each pattern's value ``G / T``
(:meth:`UniformCredit.step_credit`).  Lookups are exact (a hash of the
pattern's float32 bytes), so continuous features rarely match and then get
the mean; IRCR's own nearest-neighbour smoothing and its min-max
normalisation of ``r_g`` are not reproduced.

Shape:
    a memory of ``E`` episodes ``(T_i, K)`` holds ``U`` distinct patterns ``(U, D)``,
    ``D = J + K``; one step costs a hash lookup of ``D`` floats, plus ``O(U)`` for an unseen pattern.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor, nn

from hrudder_core.models.history import make_history
from hrudder_core.models.hopfield import StoredMemory
from hrudder_core.models.memory import merge_identical

#: The histories of the pattern (parameter-free, so that an episode's patterns do not change with the model).
UNIFORM_HISTORIES = ("none", "max")


@dataclass(frozen=True)
class UniformConfig:
    """Architecture of the uniform (IRCR) redistribution.

    Attributes:
        history: one of :data:`UNIFORM_HISTORIES`.
    """

    history: str = "none"

    def __post_init__(self) -> None:
        if self.history not in UNIFORM_HISTORIES:
            raise ValueError(f"unknown history {self.history!r}; known: {', '.join(UNIFORM_HISTORIES)}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class UniformState:
    """What one episode in flight carries from step to step: ``v_h_t`` and ``ĝ_t``.

    Shape:
        v_h: ``(1, J)``.
    """

    v_h: Tensor
    g: float


def pattern_key(v: np.ndarray) -> bytes:
    """The exact-match key of one raw pattern (float32 bytes).

    Shape:
        v: ``(D,)`` float32.
    """
    return np.ascontiguousarray(v, dtype=np.float32).tobytes()


def no_objective(template: nn.Module, data, cfg, generators) -> None:
    """The training objective of a model without parameters: nothing to train."""
    return None


class UniformCredit(nn.Module):
    """``r_g`` and ``ĝ`` of the module docstring.  It has no parameters.

    Example:
        >>> u = torch.eye(3).repeat(2, 1, 1)  # 2 episodes, the same 3 one-hot steps
        >>> model = UniformCredit(UniformConfig(), 3, torch.Generator())
        >>> memory = model.store(u, torch.tensor([3.0, 0.0]))  # each step's credit: 3/3 and 0/3
        >>> g, _ = model.predict(memory, u[:1], u[:1])
        >>> g.tolist()  # ĝ_t = Σ_τ≤t r_g(u_τ) with r_g = mean(1, 0) = 0.5 on every step
        [[0.5, 1.0, 1.5]]
    """

    def __init__(self, cfg: UniformConfig, n_features: int, generator: torch.Generator):
        super().__init__()
        self.cfg = cfg
        self.history = make_history(cfg.history, n_features, generator)
        self.pattern_dim = self.history.out_features + n_features

    def patterns(self, u: Tensor, u_alt: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """Raw patterns ``v_t = [v_h_t ; u_t]`` (``+ 0.0`` makes ``−0.0`` and ``0.0`` one key),
        and the counterfactual ones when ``u_alt`` is given.

        Shape:
            u, u_alt: ``(B, T, K)``; out: ``(B, T, D)`` each.
        """
        v_h, v_h_alt = self.history(u, u_alt)
        v = torch.cat([v_h, u], dim=-1) + 0.0
        return v, (None if u_alt is None else torch.cat([v_h_alt, u_alt], dim=-1) + 0.0)

    @staticmethod
    def step_credit(episode_return: float, length: int) -> float:
        """The uniform credit ``G / T`` of each step of an episode."""
        return episode_return / length

    def store(self, u: Tensor, returns: Tensor) -> StoredMemory:
        """The memory of episodes ``u (E, T, K)`` with returns ``(E,)``: the distinct patterns,
        each with the mean credit ``G / T`` of its copies and an exact-match index.

        Shape:
            u: ``(E, T, K)``; returns: ``(E,)``; out: keys ``(U, D)``, values and log counts ``(U,)``.
        """
        v, _ = self.patterns(u)
        flat = v.reshape(-1, v.shape[-1])
        credits = (returns.to(torch.float64) / u.shape[1]).repeat_interleave(u.shape[1])
        merged = merge_identical(flat, credits)
        index = {pattern_key(row): i for i, row in enumerate(merged.patterns.numpy())}
        return StoredMemory(merged.patterns, merged.values, merged.log_counts, index)

    def credit(self, memory: StoredMemory | None, v: Tensor) -> Tensor:
        """``r_g`` of each pattern (the memory's mean credit per step where no stored step matches).

        Shape:
            v: ``(N, D)``; out: ``(N,)`` float64.
        """
        if memory is None or len(memory) == 0:
            return torch.zeros(v.shape[0], dtype=torch.float64)
        if memory.index is None:
            raise ValueError("the uniform redistribution needs a memory with an exact-match index")
        rows = torch.tensor([memory.index.get(pattern_key(row), -1) for row in v.detach().numpy()])
        seen = rows >= 0
        out = torch.zeros(v.shape[0], dtype=torch.float64)
        out[seen] = memory.values[rows[seen]].double()
        if not bool(seen.all()):
            counts = memory.log_counts.double().exp()
            out[~seen] = float((memory.values.double() * counts).sum() / counts.sum())
        return out

    @torch.no_grad()
    def predict(self, memory: StoredMemory, u: Tensor, u_alt: Tensor) -> tuple[Tensor, Tensor]:
        """``ĝ_t(a_t)`` and ``ĝ_t(ā_t)`` of every step of ``u, u_alt (B, T, K)``.

        Shape:
            u, u_alt: ``(B, T, K)``; out: ``(B, T)`` float32 each.
        """
        v, v_alt = self.patterns(u, u_alt)
        r = self.credit(memory, v.reshape(-1, v.shape[-1])).reshape(u.shape[:2])
        r_alt = self.credit(memory, v_alt.reshape(-1, v.shape[-1])).reshape(u.shape[:2])
        g = torch.cumsum(r, dim=1)
        return g.float(), (g - r + r_alt).float()

    @torch.no_grad()
    def step(
        self, u_prev: np.ndarray | None, u: np.ndarray, u_alt: np.ndarray | None, state: UniformState | None,
        memory: StoredMemory | None,
    ) -> tuple[float, float, UniformState]:
        """``ĝ_t(a_t)``, ``ĝ_t(ā_t)`` (NaN without ``u_alt``) and the state of step ``t``, from
        ``u_{t−1}`` (None at ``t = 0``) and the state of step ``t − 1`` (None at ``t = 0``).

        Shape:
            u_prev, u, u_alt: ``(K,)``.
        """
        ut = torch.from_numpy(u)[None]
        ut_alt = ut if u_alt is None else torch.from_numpy(u_alt)[None]
        v_h_prev = ut.new_zeros(1, self.history.out_features) if state is None else state.v_h
        v_o_prev = torch.zeros_like(ut) if u_prev is None else torch.from_numpy(u_prev)[None]
        v_h, v_h_alt = self.history.step(v_h_prev, v_o_prev, ut, ut_alt)
        queries = torch.cat([torch.cat([v_h, v_h_alt]), torch.cat([ut, ut_alt])], -1) + 0.0
        r = self.credit(memory, queries if u_alt is not None else queries[:1])
        g_prev = 0.0 if state is None else state.g
        g = g_prev + float(r[0])
        return g, (g_prev + float(r[1]) if u_alt is not None else math.nan), UniformState(v_h, g)


__all__ = ["UNIFORM_HISTORIES", "UniformConfig", "UniformCredit", "UniformState", "no_objective",
           "pattern_key"]

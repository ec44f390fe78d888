"""Hopfield-RUDDER: eq. 1 over history-augmented state-action patterns.

For a pair ``u_t`` (K features) the raw pattern is ``v_t = [v_h_t ; u_t]``
(D = J + K features, :mod:`hrudder_core.models.history`); state and stored patterns
share one map ``m = mapping ∘ normalise`` (``m_state = m_stored``), and

    ĝ_t = softmax(β · m(v_t) · m(Y)ᵀ + log k) · G

over the stored patterns ``Y`` of past episodes (:func:`hrudder_core.models.memory.retrieve`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hrudder_core.models.history import HISTORIES, make_history
from hrudder_core.models.init import kaiming_linear, semi_orthogonal, uninitialised
from hrudder_core.models.memory import merge_identical, retrieve

MAPPINGS = ("none", "linear", "mlp")
NORMALIZATIONS = ("layernorm", "l2", "none")


@dataclass(frozen=True)
class HopfieldConfig:
    """Architecture of a Hopfield-RUDDER model.

    Attributes:
        history: one of :data:`hrudder_core.models.history.HISTORIES`.
        mapping: ``none`` (identity), ``linear`` (a learned ``D × dim`` matrix,
            started at the identity when ``dim == D`` so that training starts
            from the unmapped model) or ``mlp`` (2 hidden ReLU layers).
        normalization: applied to raw patterns before the mapping:
            ``layernorm`` (over features, no affine parameters, as Hopfield
            layers do), ``l2`` or ``none``.
        beta: inverse temperature of the softmax.
        dim: output width of ``linear``/``mlp``; 0 means D.
        mlp_hidden: width of the two hidden layers of ``mlp``.
        gate_bias: initial bias ``b`` of the reset gate (σ(3) ≈ 0.95).
    """

    history: str = "reset-max"
    mapping: str = "linear"
    normalization: str = "layernorm"
    beta: float = 1.0
    dim: int = 0
    mlp_hidden: int = 64
    gate_bias: float = 3.0

    def __post_init__(self) -> None:
        if self.history not in HISTORIES:
            raise ValueError(f"unknown history {self.history!r}; known: {', '.join(HISTORIES)}")
        if self.mapping not in MAPPINGS:
            raise ValueError(f"unknown mapping {self.mapping!r}; known: {', '.join(MAPPINGS)}")
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"unknown normalization {self.normalization!r}; known: {', '.join(NORMALIZATIONS)}")
        if not self.beta > 0:
            raise ValueError(f"beta={self.beta!r} must be > 0")
        if self.dim < 0 or self.mlp_hidden < 1:
            raise ValueError(f"dim={self.dim!r} must be >= 0 and mlp_hidden={self.mlp_hidden!r} >= 1")

    def to_dict(self) -> dict:
        return asdict(self)


def _make_mapping(cfg: HopfieldConfig, d_in: int, generator: torch.Generator) -> nn.Module:
    d_out = cfg.dim or d_in
    if cfg.mapping == "none":
        return nn.Identity()
    if cfg.mapping == "linear":
        layer = uninitialised(nn.Linear, d_in, d_out, bias=False)
        with torch.no_grad():
            if d_out == d_in:
                layer.weight.copy_(torch.eye(d_in))
            else:
                layer.weight.copy_(semi_orthogonal(d_in, d_out, generator))
        return layer
    return nn.Sequential(
        kaiming_linear(d_in, cfg.mlp_hidden, generator),
        nn.ReLU(),
        kaiming_linear(cfg.mlp_hidden, cfg.mlp_hidden, generator),
        nn.ReLU(),
        kaiming_linear(cfg.mlp_hidden, d_out, generator),
    )


@dataclass(frozen=True)
class StoredMemory:
    """Mapped, merged stored patterns ready for eq. 1 at inference.

    Attributes:
        keys: ``(U, d)`` ``m(Y)`` of the distinct raw patterns.
        values: ``(U,)`` mean return ``G`` of each one's copies.
        log_counts: ``(U,)`` logit bias ``log k`` of ``k`` merged copies.
        index: raw pattern bytes -> row, for an exact-match read-out (the uniform
            redistribution, :mod:`hrudder_core.models.uniform`); None where eq. 1 reads it.
    """

    keys: Tensor
    values: Tensor
    log_counts: Tensor
    index: dict[bytes, int] | None = None

    def __len__(self) -> int:
        return self.keys.shape[0]


class HopfieldRUDDER(nn.Module):
    """Return decomposition by a modern Hopfield network (eq. 1-5)."""

    def __init__(self, cfg: HopfieldConfig, n_features: int, generator: torch.Generator):
        super().__init__()
        self.cfg = cfg
        self.history = make_history(cfg.history, n_features, generator, cfg.gate_bias)
        self.pattern_dim = self.history.out_features + n_features
        self.mapping = _make_mapping(cfg, self.pattern_dim, generator)

    @property
    def trainable(self) -> bool:
        return any(p.requires_grad for p in self.parameters())

    def patterns(self, u: Tensor, u_alt: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """Raw patterns ``v_t = [v_h_t ; u_t]``, and the counterfactual
        ``[v_h_alt_t ; ū_t]`` when ``u_alt`` is given.

        Shape:
            u, u_alt: ``(B, T, K)``; out: ``(B, T, D)`` each, ``D = J + K``.
        """
        v_h, v_h_alt = self.history(u, u_alt)
        v = torch.cat([v_h, u], dim=-1)
        return v, (None if u_alt is None else torch.cat([v_h_alt, u_alt], dim=-1))

    def embed(self, v: Tensor) -> Tensor:
        """``m(v) = mapping(normalise(v))``.

        Shape:
            v: ``(..., D)``; out: ``(..., d)``.
        """
        if self.cfg.normalization == "layernorm":
            v = F.layer_norm(v, v.shape[-1:])
        elif self.cfg.normalization == "l2":
            v = F.normalize(v, dim=-1)
        return self.mapping(v)

    def store(self, u: Tensor, returns: Tensor) -> StoredMemory:
        """The inference memory of episodes ``u (E, T, K)`` with returns ``(E,)``:
        identical raw patterns are merged exactly (logit bias ``log k``, mean
        return) before mapping.  Training builds its own, unmerged memory,
        since leave-one-out needs each pattern's episode.

        Shape:
            u: ``(E, T, K)``; returns: ``(E,)``; out: keys ``(U, d)``, values and log counts ``(U,)``.
        """
        v, _ = self.patterns(u)
        flat = v.reshape(-1, v.shape[-1])
        merged = merge_identical(flat, returns.to(flat.dtype).repeat_interleave(u.shape[1]))
        return StoredMemory(self.embed(merged.patterns), merged.values, merged.log_counts)

    def retrieve(
        self, memory: StoredMemory, v: Tensor, logits_dtype: torch.dtype = torch.float32, exact: bool = False
    ) -> Tensor:
        """``ĝ = softmax(β · m(v) · keysᵀ + log k) · values`` (eq. 1) against ``memory``
        (``exact``: the read-out for a few queries, see :func:`hrudder_core.models.memory.retrieve`).

        Shape:
            v: ``(M, D)``; out: ``(M,)``.
        """
        return retrieve(
            self.embed(v), memory.keys, memory.values, self.cfg.beta, memory.log_counts, logits_dtype=logits_dtype,
            exact=exact,
        )

    @torch.no_grad()
    def predict(
        self,
        memory: StoredMemory,
        u: Tensor,
        u_alt: Tensor,
        relevant: Tensor | None = None,
        logits_dtype: torch.dtype = torch.float32,
    ) -> tuple[Tensor, Tensor]:
        """``ĝ_t(a_t)`` and ``ĝ_t(ā_t)`` for every step of ``u, u_alt (B, T, K)``,
        both ``(B, T)``, in one pass.  Identical query patterns are looked up
        once (the read-out is a pure function of the pattern); with
        ``relevant`` only those steps are looked up, the others are NaN.

        Shape:
            u, u_alt: ``(B, T, K)``; relevant: ``(B, T)`` bool; out: ``(B, T)`` each.
        """
        v, v_alt = self.patterns(u, u_alt)
        if relevant is None:
            relevant = torch.ones(u.shape[:2], dtype=torch.bool)
        queries = torch.cat([v[relevant], v_alt[relevant]])
        unique, inverse = torch.unique(queries, dim=0, return_inverse=True)
        found = self.retrieve(memory, unique, logits_dtype)[inverse].reshape(2, -1)
        g = torch.full((2, *u.shape[:2]), float("nan"), dtype=found.dtype)
        g[:, relevant] = found
        return g[0], g[1]

"""The modern-Hopfield return decomposition of eq. 1.

    Ĝ = softmax(β · m(U) · m(Y)ᵀ + b) · G

``U`` are the (mapped) state patterns, one query per row, ``Y`` the stored
patterns with the returns ``G`` of the episodes they came from, and ``b`` an
optional per-stored-pattern logit bias (``log k`` for a pattern that stands for
``k`` merged identical copies).  Leave-one-episode-out masking removes, for
each query, the stored patterns of its own episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

#: Queries per block of the chunked read-out: bounds the logits held at once to
#: ``chunk × N`` instead of ``M × N``.
DEFAULT_CHUNK = 256


def retrieve(
    state: Tensor,
    stored: Tensor,
    values: Tensor,
    beta: float | Tensor,
    logit_bias: Tensor | None = None,
    state_groups: Tensor | None = None,
    stored_groups: Tensor | None = None,
    chunk: int = DEFAULT_CHUNK,
    logits_dtype: torch.dtype = torch.float32,
    exact: bool = False,
) -> Tensor:
    """Eq. 1 as a chunked, numerically stable softmax read-out.

    Args:
        state: ``(M, d)`` state patterns (already mapped and normalised).
        stored: ``(N, d)`` stored patterns.
        values: ``(N,)`` return of each stored pattern.
        beta: inverse temperature (scalar or 0-d tensor).
        logit_bias: ``(N,)`` or ``(M, N)`` added to the logits, e.g. ``log``
            multiplicities, or a precomputed :func:`leave_one_out_bias`.
        state_groups, stored_groups: ``(M,)`` and ``(N,)`` integer episode ids;
            where they are equal the stored pattern is masked out
            (leave-one-episode-out).  Both or neither.
        chunk: queries per block.
        logits_dtype: inference only: the dtype of the matrix product that
            makes the logits (``torch.bfloat16`` uses the CPU's AMX/AVX-512
            BF16 units; ``bench/bf16.py`` measures what it does to scores).
        exact: inference only, for a handful of queries (the online step's
            ``(a_t, ā_t)``): the plain stable softmax of :func:`_exact_readout`,
            which reads the keys where they lie instead of building the
            bounded read-out's augmented copy of them.

    Returns:
        ``ĝ = softmax(β · state · storedᵀ + logit_bias) · values``, one per query.
        A query that sees no stored pattern at all (every pattern masked) is an
        error, not a silent NaN.

    Shape:
        state: ``(M, d)``; stored: ``(N, d)``; values: ``(N,)``;
        logit_bias: ``(N,)`` or ``(M, N)``; state_groups: ``(M,)``; stored_groups: ``(N,)``; out: ``(M,)``.
    """
    logit_bias = _checked_bias(state, stored, values, logit_bias, state_groups, stored_groups)
    values = values.to(state.dtype)
    state = state * beta  # scaling the M x d queries is cheaper than the M x N logits
    # Under torch.func.vmap a tensor's requires_grad is not visible, so the
    # fused path is taken only where autograd is off (all inference).
    if not torch.is_grad_enabled() and (logit_bias is None or logit_bias.ndim == 1):
        if exact:
            return _exact_readout(state, stored, values, logit_bias)
        return _bounded_readout(state, stored, values, logit_bias, logits_dtype)
    stored_t = stored.transpose(0, 1)
    outputs = []
    for start in range(0, state.shape[0], chunk):
        block = state[start : start + chunk]
        if logit_bias is None:
            logits = block @ stored_t
        else:
            logits = torch.addmm(logit_bias if logit_bias.ndim == 1 else logit_bias[start : start + chunk], block, stored_t)
        outputs.append(torch.softmax(logits, dim=-1) @ values)
    return torch.cat(outputs) if outputs else state.new_zeros(0)


def _checked_bias(state, stored, values, logit_bias, state_groups, stored_groups) -> Tensor | None:
    """:func:`retrieve`'s arguments checked; the logit bias with the leave-one-out mask folded in."""
    if state.ndim != 2 or stored.ndim != 2 or state.shape[1] != stored.shape[1]:
        raise ValueError(f"state {tuple(state.shape)} and stored {tuple(stored.shape)} must be (M, d) and (N, d)")
    if values.shape != stored.shape[:1]:
        raise ValueError(f"values {tuple(values.shape)} must be ({stored.shape[0]},)")
    if stored.shape[0] == 0:
        raise ValueError("the Hopfield memory is empty")
    if (state_groups is None) != (stored_groups is None):
        raise ValueError("give both state_groups and stored_groups, or neither")
    if state_groups is not None:
        loo = leave_one_out_bias(state_groups, stored_groups).to(state.dtype)
        logit_bias = loo if logit_bias is None else loo + logit_bias
    if logit_bias is not None and logit_bias.shape not in (stored.shape[:1], (state.shape[0], stored.shape[0])):
        raise ValueError(f"logit_bias {tuple(logit_bias.shape)} must be (N,) or (M, N)")
    return logit_bias


def leave_one_out_bias(state_groups: Tensor, stored_groups: Tensor) -> Tensor:
    """``(M, N)`` logit bias: ``-inf`` where query and stored pattern come from
    the same episode (ids ``(M,)``, ``(N,)``), else 0.  Training reuses one for
    every update, since the grouping of an update's memory never changes.

    Shape:
        state_groups: ``(M,)``; stored_groups: ``(N,)``; out: ``(M, N)``.
    """
    same = state_groups[:, None] == stored_groups[None, :]
    if bool(same.all(dim=1).any()):
        raise ValueError("leave-one-episode-out masked every stored pattern of a query")
    return torch.zeros(same.shape).masked_fill_(same, float("-inf"))


#: Queries per block of the inference read-out: small blocks keep the logits
#: of a block near the cache, which bounds this memory-bound kernel.
INFERENCE_CHUNK = 64
#: A softmax denominator below this (relative to the bound) means the bound
#: was so loose that ``exp`` may have lost precision: such queries are redone
#: with their exact maximum.
_UNDERFLOW = 1e-30


#: Stored patterns per column block of the streamed read-out: a block of the
#: step's ``2 × 65,536`` float32 logits (512 KiB) stays in a core's L2 cache
#: while it is exponentiated and summed.
STREAM_BLOCK = 65_536
#: Up to this many stored patterns the step's whole ``(2, N)`` row of logits
#: fits the cache anyway and one pass is faster than a loop over blocks.
STREAM_ABOVE = 2 * STREAM_BLOCK
#: Streamed only for up to this many queries (one online step's ``a_t, ā_t``).
#: At N = 1e6 and 2 queries the streamed read-out's step was 7-9 % faster at
#: the median and 30-40 % at p99 (``bench/node_latency.py``); at 8 queries the
#: one-pass one was faster (13.2 against 14.3 ms, one thread, load 2).
STREAM_QUERIES = 2


def _exact_readout(state: Tensor, stored: Tensor, values: Tensor, logit_bias: Tensor | None) -> Tensor:
    """Eq. 1 for a few queries: ``softmax(state · storedᵀ + b) · values`` with the exact row maximum.

    For ``M`` queries against ``N × d`` keys the product reads the keys once
    (``storedᵀ`` is a view: no copy) and the softmax makes three passes over
    ``M × N`` logits; for ``M = 2`` that is a small fraction of the key
    traffic, so a bound (which needs an augmented ``(d + 2) × N`` copy of the
    keys, or one kept beside them) saves nothing.  The product is fastest
    when ``storedᵀ`` is row-major, which the online store's keys are
    (:func:`hrudder_core.online.store.key_buffer`).  For one step's two
    queries above :data:`STREAM_ABOVE` patterns, where the logits would leave
    the cache, the read-out is :func:`_streamed_readout`.

    Shape:
        state: ``(M, d)``; stored: ``(N, d)``; values, logit_bias: ``(N,)``; out: ``(M,)``.
    """
    if stored.shape[0] > STREAM_ABOVE and state.shape[0] <= STREAM_QUERIES:
        return _streamed_readout(state, stored, values, logit_bias)
    logits = state @ stored.T if logit_bias is None else torch.addmm(logit_bias.to(state.dtype), state, stored.T)
    return torch.softmax(logits, dim=-1) @ values


def _streamed_readout(
    state: Tensor, stored: Tensor, values: Tensor, logit_bias: Tensor | None, block: int = STREAM_BLOCK
) -> Tensor:
    """Eq. 1 over column blocks ``B_i`` of the keys, each with its own maximum
    ``μ_i = max_{j∈B_i} s_qj`` of the logits ``s_qj = q·k_j + b_j``::

        n_i = Σ_{j∈B_i} exp(s_qj − μ_i) · G_j,    d_i = Σ_{j∈B_i} exp(s_qj − μ_i)
        ĝ = Σ_i w_i n_i / Σ_i w_i d_i,             w_i = exp(μ_i − max_i μ_i)

    the softmax with the exact maximum, summed in another order (it agrees
    with the one-pass read-out to float32 rounding).  A block's logits are
    written, exponentiated and summed while they lie in the cache, and one
    buffer serves every block.

    Shape:
        state: ``(M, d)``; stored: ``(N, d)``; values, logit_bias: ``(N,)``; out: ``(M,)``.
    """
    m, n = state.shape[0], stored.shape[0]
    keys_t = stored.T
    bias = state.new_zeros(n) if logit_bias is None else logit_bias.to(state.dtype)
    blocks = -(-n // block)
    tops, nums, dens = (state.new_empty(blocks, m) for _ in range(3))
    logits = state.new_empty(m, min(block, n))
    for i, start in enumerate(range(0, n, block)):
        cols = slice(start, min(start + block, n))
        s = torch.addmm(bias[cols], state, keys_t[:, cols], out=logits[:, : cols.stop - start])
        torch.amax(s, dim=1, out=tops[i])
        s.sub_(tops[i][:, None]).exp_()
        torch.mv(s, values[cols], out=nums[i])
        torch.sum(s, dim=1, out=dens[i])
    weights = (tops - tops.amax(dim=0)).exp_()
    return (weights * nums).sum(dim=0) / (weights * dens).sum(dim=0)


def _bounded_readout(
    state: Tensor, stored: Tensor, values: Tensor, logit_bias: Tensor | None, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Eq. 1 for inference in three passes over each block of logits instead of six.

    A softmax is invariant to a per-query shift, and Cauchy-Schwarz gives one
    that is never exceeded: ``s_qj = q·k_j + b_j <= |q| max_j |k_j| + max_j b_j = m_q``.
    With ``m_q`` folded into the matrix product as an extra column
    (``[q, 1, -m_q] · [k_j, b_j, 1]``), one GEMM writes ``s_qj - m_q <= 0``,
    one in-place ``exp`` cannot overflow, and one product with
    ``[G_j, 1]`` gives numerator and denominator together.  The row
    maximum (two more passes) is needed only for queries whose bound is so
    loose that the denominator underflows; those are recomputed exactly.

    Shape:
        state: ``(M, d)``; stored: ``(N, d)``; values, logit_bias: ``(N,)``; out: ``(M,)``.
    """
    m, n = state.shape[0], stored.shape[0]
    bias = state.new_zeros(n) if logit_bias is None else logit_bias.to(state.dtype)
    bound = state.norm(dim=1) * stored.norm(dim=1).max() + bias.max()
    ones = state.new_ones(n, 1)
    keys = torch.cat([stored, bias[:, None], ones], 1).T.contiguous().to(dtype)  # (d + 2, N)
    numerator_and_denominator = torch.cat([values[:, None], ones], 1)  # (N, 2)
    queries = torch.cat([state, state.new_ones(m, 1), -bound[:, None]], 1).to(dtype)
    out = state.new_empty(m)
    # One (block, N) buffer for every block, not a fresh one per block: blocks
    # of a few MiB freed between small allocations that outlive them fragment
    # glibc's heap, and a worker's RSS grew to 15 GiB at N = 75,776 (LSTMf,
    # n = 512, T = 148) where the live tensors hold under 0.4 GiB.
    logits = queries.new_empty(min(m, INFERENCE_CHUNK), n)
    weights = logits if dtype == torch.float32 else torch.empty(logits.shape, dtype=torch.float32)
    for start in range(0, m, INFERENCE_CHUNK):
        block = queries[start : start + INFERENCE_CHUNK]
        s = torch.matmul(block, keys, out=logits[: block.shape[0]])
        w = s if weights is logits else weights[: block.shape[0]].copy_(s)
        nd = w.exp_() @ numerator_and_denominator
        g = torch.div(nd[:, 0], nd[:, 1], out=out[start : start + block.shape[0]])
        loose = nd[:, 1] < _UNDERFLOW
        if bool(loose.any()):
            rows = torch.nonzero(loose).squeeze(1) + start
            exact = torch.addmm(bias, state[rows], stored.T)
            exact = exact.sub_(exact.amax(dim=1, keepdim=True)).exp_()
            g[loose] = (exact @ values) / exact.sum(dim=1)
    return out


@dataclass(frozen=True)
class MergedPatterns:
    """Distinct stored patterns with the mean return and the multiplicity of
    their copies.  ``k`` copies with returns ``G_1..G_k`` contribute
    ``k·exp(s)·mean(G) = exp(s + log k)·mean(G)`` to eq. 1: merging is exact."""

    patterns: Tensor  # (U, D)
    values: Tensor  # (U,)
    log_counts: Tensor  # (U,)


def merge_identical(patterns: Tensor, values: Tensor) -> MergedPatterns:
    """Merge identical rows of ``patterns`` with returns ``values``: each distinct row
    ``y_u`` with its ``k_u`` copies gets value ``mean(G)`` and logit bias ``log k_u``.

    Shape:
        patterns: ``(N, D)``; values: ``(N,)``; out: ``(U, D)``, ``(U,)``, ``(U,)``.
    """
    unique, inverse, counts = torch.unique(patterns, dim=0, return_inverse=True, return_counts=True)
    sums = torch.zeros(unique.shape[0], dtype=torch.float64).index_add_(0, inverse, values.to(torch.float64))
    mean = (sums / counts).to(patterns.dtype)
    return MergedPatterns(unique, mean, counts.to(patterns.dtype).log())

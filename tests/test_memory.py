"""Eq. 1, merging, leave-one-out masking and the history compressions."""

import pytest
import torch

from hrudder_core.models import memory
from hrudder_core.models.history import HISTORIES, MaxHistory, ResetMaxHistory, make_history
from hrudder_core.models.memory import STREAM_ABOVE, STREAM_QUERIES, _streamed_readout, merge_identical, retrieve


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_retrieve_equals_closed_form_softmax_in_every_chunking():
    g = gen()
    state, stored = torch.randn(37, 5, generator=g), torch.randn(53, 5, generator=g)
    values, bias = torch.rand(53, generator=g), torch.randn(53, generator=g)
    beta = 0.7
    logits = beta * state.double() @ stored.double().T + bias.double()
    expected = (torch.exp(logits) / torch.exp(logits).sum(1, keepdim=True)) @ values.double()
    for chunk in (1, 8, 37, 1000):
        out = retrieve(state, stored, values, beta, bias, chunk=chunk)
        torch.testing.assert_close(out.double(), expected, rtol=1e-5, atol=1e-6)


def test_inference_and_differentiable_paths_agree():
    g = gen(5)
    state, stored = torch.randn(40, 3, generator=g), torch.randn(70, 3, generator=g)
    values = torch.rand(70, generator=g)
    fast = retrieve(state, stored, values, 2.0, chunk=16)
    state.requires_grad_(True)
    slow = retrieve(state, stored, values, 2.0, chunk=16)
    slow.sum().backward()
    torch.testing.assert_close(fast, slow.detach())
    assert state.grad is not None and torch.isfinite(state.grad).all()


def test_inference_is_exact_where_the_logit_bound_is_loose():
    # |q| max|k| = 900 while the best logit is 0: exp(s - bound) underflows and
    # the read-out must fall back to the exact row maximum.
    state = torch.tensor([[30.0, 0.0], [0.0, 1.0]])
    stored = torch.tensor([[0.0, 30.0], [-1.0, 0.0], [0.0, -30.0]])
    values = torch.tensor([1.0, 0.0, 0.5])
    logits = state.double() @ stored.double().T
    expected = torch.softmax(logits, dim=1) @ values.double()
    with torch.no_grad():
        out = retrieve(state, stored, values, beta=1.0, logit_bias=torch.tensor([0.0, 0.0, 0.5]))
    expected_biased = torch.softmax(logits + torch.tensor([0.0, 0.0, 0.5]).double(), dim=1) @ values.double()
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out.double(), expected_biased, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(expected, expected_biased)  # the bias took part


def test_inference_read_out_over_many_blocks_in_both_logit_dtypes():
    # 150 queries: two full blocks of INFERENCE_CHUNK and a partial one, all
    # through the one reused logits buffer; bf16 logits within their precision.
    g = gen(7)
    state, stored = torch.randn(150, 6, generator=g), torch.randn(300, 6, generator=g)
    values, bias = torch.rand(300, generator=g), torch.randn(300, generator=g)
    logits = 0.5 * state.double() @ stored.double().T + bias.double()
    expected = torch.softmax(logits, dim=1) @ values.double()
    with torch.no_grad():
        fp32 = retrieve(state, stored, values, 0.5, bias)
        bf16 = retrieve(state, stored, values, 0.5, bias, logits_dtype=torch.bfloat16)
        empty = retrieve(state[:0], stored, values, 0.5, bias)
    torch.testing.assert_close(fp32.double(), expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(bf16.double(), expected, rtol=0, atol=0.05)
    assert fp32.dtype == bf16.dtype == torch.float32 and empty.shape == (0,)


def test_few_query_read_out_streams_large_memories_over_key_blocks():
    # Above STREAM_ABOVE patterns the exact read-out runs over column blocks,
    # each with its own maximum.  The largest logit sits in the last, ragged block (the
    # earlier blocks' sums must be rescaled) and the logits span 1,000, where a
    # plain exp would overflow.
    g = gen(8)
    n = STREAM_ABOVE + 1_000
    stored = torch.randn(n, 4, generator=g)
    values, bias = torch.rand(n, generator=g), torch.rand(n, generator=g).log()
    stored[-1] = torch.tensor([50.0, 0.0, 0.0, 0.0])
    state = torch.tensor([[20.0, 0.0, 0.0, 0.0], [0.0, 0.5, -0.5, 1.0]])
    with torch.no_grad():
        for b in (bias, None):
            logits = state.double() @ stored.double().T + (0.0 if b is None else b.double())
            expected = torch.softmax(logits, dim=1) @ values.double()
            out = retrieve(state, stored, values, 1.0, b, exact=True)
            torch.testing.assert_close(out.double(), expected, rtol=1e-5, atol=1e-6)
            blocks = _streamed_readout(state, stored, values, b, block=4_096)
            torch.testing.assert_close(blocks.double(), expected, rtol=1e-5, atol=1e-6)
    assert expected[0].item() == pytest.approx(values[-1].item(), abs=1e-6)


def test_only_one_steps_queries_against_a_large_memory_take_the_streamed_read_out(monkeypatch):
    # The streamed read-out was slower at 8 queries and at N = 1e5 (see
    # STREAM_QUERIES, STREAM_ABOVE): the routing is part of its contract.
    calls = []

    def spy(*args, **kwargs):
        calls.append(args[0].shape[0])
        return _streamed_readout(*args, **kwargs)

    monkeypatch.setattr(memory, "_streamed_readout", spy)
    g = gen(9)
    stored = torch.randn(STREAM_ABOVE + 1, 3, generator=g)
    values, bias = torch.rand(STREAM_ABOVE + 1, generator=g), torch.zeros(STREAM_ABOVE + 1)
    with torch.no_grad():
        for queries, n in ((STREAM_QUERIES, STREAM_ABOVE + 1), (STREAM_QUERIES + 1, STREAM_ABOVE + 1), (1, STREAM_ABOVE)):
            state = torch.randn(queries, 3, generator=g)
            retrieve(state, stored[:n], values[:n], 1.0, bias[:n], exact=True)
            retrieve(state, stored[:n], values[:n], 1.0, bias[:n])  # the bounded read-out never streams
    assert calls == [STREAM_QUERIES]


def test_retrieve_is_stable_for_huge_logits():
    state = torch.tensor([[1000.0, 0.0]])
    stored = torch.tensor([[1000.0, 0.0], [999.0, 0.0]])
    out = retrieve(state, stored, torch.tensor([1.0, 0.0]), beta=1.0)
    assert torch.isfinite(out).all() and out.item() == pytest.approx(1.0)


def test_one_hot_keys_with_large_beta_retrieve_exact_returns():
    stored = torch.eye(6)
    returns = torch.tensor([0.0, 1.0, 0.25, 0.5, 0.75, 1.0])
    out = retrieve(torch.eye(6)[[3, 1, 0, 4]], stored, returns, beta=100.0)
    torch.testing.assert_close(out, returns[[3, 1, 0, 4]])


def test_leave_one_episode_out_never_reads_the_own_episode():
    g = gen(1)
    stored = torch.randn(12, 4, generator=g)
    episode = torch.arange(4).repeat_interleave(3)
    values = torch.zeros(12)
    values[episode == 2] = 1e6  # poison episode 2
    out = retrieve(stored[episode == 2], stored, values, 1.0, None, episode[episode == 2], episode)
    assert out.abs().max() < 1e-3
    # Without masking the poison shows.
    assert retrieve(stored[episode == 2], stored, values, 1.0).abs().min() > 1.0
    with pytest.raises(ValueError, match="masked every stored pattern"):
        retrieve(stored[:3], stored[:3], values[:3], 1.0, None, episode[:3], episode[:3])


def test_merging_identical_patterns_is_exact():
    g = gen(2)
    base = torch.randint(0, 2, (6, 4), generator=g).float()
    patterns = base[torch.randint(0, 6, (200,), generator=g)]
    values = torch.rand(200, generator=g)
    merged = merge_identical(patterns, values)
    assert merged.patterns.shape[0] == torch.unique(base, dim=0).shape[0]
    state = torch.randn(9, 4, generator=g)
    torch.testing.assert_close(
        retrieve(state, merged.patterns, merged.values, 1.3, merged.log_counts),
        retrieve(state, patterns, values, 1.3),
    )


def test_reset_max_with_gate_forced_to_one_is_the_running_max():
    g = gen(3)
    v_o = torch.rand(3, 10, 5, generator=g)
    history = ResetMaxHistory(5)
    history.force_gate = 1.0
    v_h, _ = history(v_o)
    expected = torch.zeros_like(v_o)
    for t in range(1, 10):
        expected[:, t] = torch.maximum(expected[:, t - 1], v_o[:, t - 1])
    torch.testing.assert_close(v_h, expected)
    torch.testing.assert_close(MaxHistory(5)(v_o)[0], expected)


def test_reset_persists_and_the_gate_reads_the_current_pair():
    history = ResetMaxHistory(2)
    with torch.no_grad():
        history.gate.weight.zero_()
        history.gate.bias.fill_(20.0)
        history.gate.weight[:, 3] = -40.0  # feature 1 of the current pair closes the gate
    v_o = torch.tensor([[[1.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0]]])
    v_alt = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 1.0], [0.0, 0.0]]])
    v_h, v_h_alt = history(v_o, v_alt)
    assert v_h[0, :, 0].round().tolist() == [0.0, 1.0, 0.0, 0.0, 0.0]  # reset at t=2, and it persists
    assert v_h[0, 3].round().tolist() == [0.0, 1.0]  # the pair seen at t=2 enters the max afterwards
    # Counterfactual: the real history before t, the alternative pair in the gate at t only.
    assert v_h_alt[0, 1].round().tolist() == [0.0, 0.0] and v_h_alt[0, 2].round().tolist() == [1.0, 0.0]


@pytest.mark.parametrize("name", HISTORIES)
def test_histories_are_causal(name):
    """v_h_t may depend on pairs < t (and, for reset-max's gate, on pair t) only."""
    g = gen(4)
    history = make_history(name, 4, g)
    v_o = torch.rand(2, 8, 4, generator=g)
    changed = v_o.clone()
    changed[:, 5:] = torch.rand(2, 3, 4, generator=g)
    a, _ = history(v_o)
    b, _ = history(changed)
    last_equal = 5 if name == "reset-max" else 6  # reset-max's gate at t=5 reads pair 5
    torch.testing.assert_close(a[:, :last_equal], b[:, :last_equal])
    assert a.shape == (2, 8, history.out_features)
    assert torch.all(a[:, 0] == 0)


def test_unknown_history():
    with pytest.raises(ValueError, match="unknown history 'foo'"):
        make_history("foo", 3, gen())

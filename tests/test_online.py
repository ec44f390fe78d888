"""OnlineRedistributor without ROS: causality and equality with the batched
model, return equivalence, cold start, bad input, memory consistency under
eviction and retraining, and state files."""

import math
import threading
from dataclasses import replace

import numpy as np
import pytest
import torch

from hrudder_core.datasets import sample_random_episodes, state_action_pairs
from hrudder_core.envs import make_config
from hrudder_core.models.hopfield import HopfieldRUDDER
from hrudder_core.online import InvalidInput, OnlineConfig, OnlineRedistributor, checkpoint
from hrudder_core.online.store import EpisodeMemory, MergedStore
from hrudder_core.train import main as train_main

ENV = make_config("pomdp-k1-p50-rn")  # key loss and random features: every code path
K = ENV.pattern_dim


@pytest.fixture(scope="module")
def episodes():
    eps = sample_random_episodes(ENV, 24, np.random.default_rng(3))
    u, _ = state_action_pairs(eps.obs, eps.actions)
    returns = eps.returns.copy()
    returns[:3] = [1.0, 0.0, 1.0]  # both return levels early, so the memory warms up
    return u, returns


def config(**kw):
    base = dict(action_slice=(K - 2, K), n_actions=2, background=False)
    return OnlineConfig(**{**base, **kw})


def feed(r, u, returns, episodes=range(4)):
    out = []
    for e in episodes:
        out.append([r.step(e, t, u[e, t]) for t in range(u.shape[1])])
        r.end_episode(e, returns[e], u.shape[1])
    return out


@pytest.mark.parametrize("method", ["hopfield:reset-max:linear", "hopfield:max:none", "hopfield:lstm-sparse:none"])
def test_online_steps_equal_the_batched_model(method, episodes):
    """ĝ_t and ĝ_t(ā_t) computed one step at a time (O(1) history) equal
    HopfieldRUDDER.predict over the whole episode against the same memory."""
    u, returns = episodes
    r = OnlineRedistributor(config(method=method))
    feed(r, u, returns)
    e = 10
    online = [r.step(e, t, u[e, t]) for t in range(u.shape[1])]
    u_alt = u[e].copy()
    u_alt[:, -2:] = u_alt[:, ::-1][:, :2]
    g, g_alt = r.model.predict(r.store.memory(), torch.from_numpy(u[e])[None], torch.from_numpy(u_alt)[None])
    np.testing.assert_allclose([s.g_hat for s in online], g[0].numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([s.g_hat_alt for s in online], g_alt[0].numpy(), rtol=1e-5, atol=1e-6)


def test_rewards_plus_residual_sum_to_the_return_and_cold_start_is_zero(episodes):
    u, returns = episodes
    r = OnlineRedistributor(config())
    first = [r.step(0, t, u[0, t]) for t in range(u.shape[1])]
    assert r.cold_reason == "memory empty"
    assert all(s.reward == 0.0 for s in first)
    end = r.end_episode(0, returns[0], u.shape[1])
    assert end.residual == returns[0]
    assert r.cold_reason == "memory holds a single return level"
    for e in range(1, 6):
        rewards = [r.step(e, t, u[e, t]).reward for t in range(u.shape[1])]
        end = r.end_episode(e, returns[e], u.shape[1])
        assert math.isclose(math.fsum(rewards) + end.residual, returns[e], abs_tol=1e-9)
        assert math.isclose(end.residual, returns[e] - end.g_last + end.g_first, abs_tol=1e-6)
    assert r.cold_reason == "" and any(x != 0.0 for x in rewards)


def test_no_counterfactual_without_action_slice(episodes):
    u, returns = episodes
    r = OnlineRedistributor(OnlineConfig(background=False))
    feed(r, u, returns, range(3))
    assert math.isnan(r.step(5, 0, u[5, 0]).g_hat_alt)


def test_identical_inputs_give_identical_rewards(episodes):
    u, returns = episodes
    a = feed(OnlineRedistributor(config(retrain_every=3, train_updates=3)), u, returns, range(8))
    b = feed(OnlineRedistributor(config(retrain_every=3, train_updates=3)), u, returns, range(8))
    assert a == b


BAD_STEPS = [
    ("wrong_length", lambda u: (9, 0, u[:-1])),
    ("non_finite", lambda u: (9, 0, np.where(np.arange(K) == 1, np.nan, u))),
    ("non_finite", lambda u: (9, 0, np.where(np.arange(K) == 1, np.inf, u))),
    ("bad_action", lambda u: (9, 0, np.concatenate([u[:-2], [1.0, 1.0]]))),
    ("missed_start", lambda u: (9, 4, u)),
    ("bad_step", lambda u: (9, 1.5, u)),
    ("bad_episode_id", lambda u: (-1, 0, u)),
    ("bad_episode_id", lambda u: (1e300, 0, u)),  # once broke every later save (int64 overflow)
    ("bad_episode_id", lambda u: (2.0**53 + 2, 0, u)),  # integral, but not exact in the float64 packing
    ("bad_step", lambda u: (9, 2.0**60, u)),
    ("non_finite", lambda u: (9, 0, np.where(np.arange(K) == 1, 1e300, u))),  # finite in float64, inf as float32
]


@pytest.mark.parametrize("reason,make", BAD_STEPS, ids=[f"{r}-{i}" for i, (r, _) in enumerate(BAD_STEPS)])
def test_bad_steps_raise_with_reason_and_change_nothing(reason, make, episodes):
    u, returns = episodes
    r = OnlineRedistributor(config())
    feed(r, u, returns, range(3))
    before = (r.stats(), r.store.contents())
    with pytest.raises(InvalidInput) as err:
        r.step(*make(u[9, 0]))
    assert err.value.reason == reason
    assert (r.stats(), r.store.contents()) == before


def test_out_of_order_duplicate_unknown_and_finished(episodes):
    u, returns = episodes
    r = OnlineRedistributor(config())
    feed(r, u, returns, range(3))
    r.step(7, 0, u[7, 0])
    r.step(7, 1, u[7, 1])
    for args, reason in [((7, 1, u[7, 1]), "duplicate_step"), ((7, 3, u[7, 3]), "out_of_order"), ((0, 0, u[0, 0]), "finished_episode")]:
        with pytest.raises(InvalidInput) as err:
            r.step(*args)
        assert err.value.reason == reason
    for args, reason in [((99, 1.0), "unknown_episode"), ((0, 1.0, 32), "finished_episode"), ((7, math.nan, 32), "non_finite")]:
        with pytest.raises(InvalidInput) as err:
            r.end_episode(*args)
        assert err.value.reason == reason
    # A return whose steps are still missing waits for them, then completes.
    assert r.end_episode(7, 1.0, 4) is None
    r.step(7, 2, u[7, 2])
    r.step(7, 3, u[7, 3])
    assert [e.episode_id for e in r.pop_completed()][-1] == 7
    # An announced length shorter than what arrived drops the episode.
    r.step(8, 0, u[8, 0])
    r.step(8, 1, u[8, 1])
    with pytest.raises(InvalidInput) as err:
        r.end_episode(8, 1.0, 1)
    assert err.value.reason == "length_mismatch" and 8 not in r.open
    # A return that overtook its steps (another topic) waits for them, or times out as unknown.
    assert r.end_episode(99, 1.0, 32, now=0.0) is None and r.end_episode(98, 1.0, 1, now=0.0) is None
    r.step(98, 0, u[9, 0], now=1.0)
    assert [e.episode_id for e in r.pop_completed()][-1] == 98
    assert [e.reason for e in r.expire(now=100.0, timeout_s=10.0)] == ["unknown_episode"]


def test_episode_timeout_drops_stale_episodes(episodes):
    u, _ = episodes
    r = OnlineRedistributor(config())
    r.step(1, 0, u[1, 0], now=0.0)
    r.step(2, 0, u[2, 0], now=5.0)
    assert [e.reason for e in r.expire(now=8.0, timeout_s=4.0)] == ["timeout"]
    assert r.dropped["timeout"] == 1 and set(r.open) == {2}


@pytest.mark.parametrize("eviction", ["fifo", "balanced"])
def test_memory_stays_within_capacity_and_equals_a_rebuild(eviction, episodes):
    """After adds and evictions the incremental merged store holds exactly
    the patterns, multiplicities and return sums of a store built from scratch
    from the episodes still in memory, and reads out the same ĝ as the model's own store()."""
    u, returns = episodes
    cap = 5 * u.shape[1] + 7
    r = OnlineRedistributor(config(capacity=cap, eviction=eviction))
    feed(r, u, returns, range(20))
    assert r.memory.n_patterns <= cap and len(r.memory) == 5
    fresh = MergedStore.build(r.store.pattern_fn, r.store.embed_fn, list(r.memory))
    assert fresh.contents() == r.store.contents()
    kept = list(r.memory)
    reference = r.model.store(torch.from_numpy(np.stack([e.u for e in kept])), torch.tensor([e.ret for e in kept]))
    assert len(reference) == len(r.store)
    q = torch.randn(6, r.model.pattern_dim, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(r.model.retrieve(r.store.memory(), q), r.model.retrieve(reference, q))
    if eviction == "balanced":
        assert r.memory.has_both_levels()


def test_store_keys_stay_key_component_major_through_growth_and_round_trip(episodes):
    """The step reads ``memory().keys.T`` as a row-major ``(d, U)`` matrix (see
    :func:`hrudder_core.online.store.key_buffer`): every buffer the store makes, when it
    grows, learns the key width, or is rebuilt from its arrays, keeps that layout and the keys."""
    u, returns = episodes
    r = OnlineRedistributor(config())
    feed(r, u, returns, range(12))  # several doublings of the buffers
    rebuilt = MergedStore.from_arrays(r.store.pattern_fn, r.store.embed_fn, r.store.to_arrays())
    for store in (r.store, rebuilt):
        keys_t = store.memory().keys.T
        assert store.keys.stride(0) == 1 and keys_t.stride(1) == 1, store.keys.stride()
    torch.testing.assert_close(rebuilt.memory().keys, r.store.memory().keys, rtol=0, atol=0)


def test_a_key_of_another_width_is_refused_and_leaves_the_store_as_it_was(episodes):
    u, returns = episodes
    r = OnlineRedistributor(config())
    feed(r, u, returns, range(3))
    before, memory_before = r.store.contents(), r.store.memory().keys.clone()
    embed = r.store.embed_fn
    r.store.embed_fn = lambda v: torch.cat([embed(v), torch.zeros(v.shape[0], 1)], 1)
    episode = list(r.memory)[0]
    unseen = replace(episode, seq=99, u=np.ascontiguousarray(episode.u[::-1]) + 0.5)
    width = r.store.keys.shape[1]
    with pytest.raises(ValueError, match=f"width {width + 1}; the store's keys have {width}"):
        r.store.add(unseen)
    assert r.store.contents() == before and 99 not in r.store.episodes
    torch.testing.assert_close(r.store.memory().keys, memory_before, rtol=0, atol=0)


def test_a_store_that_never_held_a_pattern_says_so_and_one_emptied_again_keeps_its_width(episodes):
    u, returns = episodes
    r = OnlineRedistributor(config())
    feed(r, u, returns, range(2))
    with pytest.raises(ValueError, match="never held a pattern"):
        MergedStore(r.store.pattern_fn, r.store.embed_fn).memory()
    width = r.store.keys.shape[1]
    for episode in list(r.memory):
        r.store.remove(episode)
    assert len(r.store) == 0 and r.store.memory().keys.shape == (0, width)


def test_balanced_eviction_keeps_the_rare_return():
    m = EpisodeMemory(capacity=4, eviction="balanced")
    u = np.zeros((1, 3), np.float32)
    m.add(0, u, 1.0)  # the one success
    for i in range(1, 10):
        m.add(i, u, 0.0)
    assert 1.0 in m.returns() and len(m) == 4
    f = EpisodeMemory(capacity=4, eviction="fifo")
    f.add(0, u, 1.0)
    for i in range(1, 10):
        f.add(i, u, 0.0)
    assert 1.0 not in f.returns()


def test_background_retrain_swaps_and_keeps_the_store_consistent(episodes, monkeypatch):
    """The training process also builds the store and files the raw patterns of the episodes
    that arrived meanwhile: the hand-over runs no history pass in this thread."""
    u, returns = episodes
    r = OnlineRedistributor(config(retrain_every=3, train_updates=2, background=True, capacity=6 * u.shape[1]))
    feed(r, u, returns, range(3))  # starts a retrain on a snapshot of 3 episodes
    feed(r, u, returns, range(3, 10))  # episodes arrive and leave while it runs
    assert r.retrainer.arrived  # some are still in the memory, to be filed
    computed_here = []
    add = MergedStore.add
    monkeypatch.setattr(MergedStore, "add", lambda store, e, raw=None: (computed_here.append(raw is None),
                                                                        add(store, e, raw))[1])
    r.wait_for_training(120)
    assert r.model_version >= 1 and not r.training
    assert computed_here and not any(computed_here)
    fresh = MergedStore.build(r.store.pattern_fn, r.store.embed_fn, list(r.memory))
    assert fresh.contents() == r.store.contents()


def test_wait_for_training_leaves_no_retrain_thread_behind(episodes):
    """After its hand-over a retrain's thread still closes its training process; an interpreter
    exiting meanwhile aborted inside torch (about 1 exit in 5). Waiting includes that thread."""
    u, returns = episodes
    r = OnlineRedistributor(config(retrain_every=3, train_updates=2, background=True))
    feed(r, u, returns, range(3))
    assert r.training
    assert r.wait_for_training(120) and r.model_version == 1
    assert not [t.name for t in threading.enumerate() if t.name == "hrudder-retrain" and t.is_alive()]


def test_state_file_round_trip_restores_memory_and_rewards(episodes, tmp_path):
    u, returns = episodes
    r = OnlineRedistributor(config(retrain_every=3, train_updates=2))
    feed(r, u, returns, range(5))
    path = tmp_path / "state.safetensors"
    r.save(path)
    again = OnlineRedistributor.from_file(config(retrain_every=3, train_updates=2), path)
    assert [e.episode_id for e in again.memory] == [e.episode_id for e in r.memory]
    assert again.model_version == r.model_version and again.store.contents() == r.store.contents()
    assert [again.step(12, t, u[12, t]) for t in range(5)] == [r.step(12, t, u[12, t]) for t in range(5)]
    with pytest.raises(InvalidInput) as err:
        again.step(0, 0, u[0, 0])  # known as finished after the restart too
    assert err.value.reason == "finished_episode"
    with open(path, "rb") as f:
        assert b"pickle" not in f.read(4096)
    smaller = OnlineRedistributor.from_file(config(capacity=2 * u.shape[1]), path)
    assert [e.episode_id for e in smaller.memory] == [3, 4] and smaller.restore_skipped == 3


def test_train_cli_writes_a_checkpoint_the_redistributor_loads(tmp_path):
    out = tmp_path / "model.safetensors"
    argv = ["--env", "pomdp-k1-p0-r0", "--method", "hopfield:max:none", "--train-size", "4", "--with-memory", "--out", str(out)]
    assert train_main(argv) == 0
    ckpt = checkpoint.load(out)
    k = make_config("pomdp-k1-p0-r0").pattern_dim
    r = OnlineRedistributor(OnlineConfig(method="hopfield:max:none", action_slice=(k - 2, k), n_actions=2), ckpt)
    assert len(r.memory) == 4 and r.cold_reason == "" and ckpt.pattern_dim == k
    assert r.step(0, 0, np.eye(k)[0] + np.eye(k)[k - 1]).g_hat == pytest.approx(0.5, abs=0.5)


def test_a_file_that_is_not_a_checkpoint_is_refused(tmp_path):
    bad = tmp_path / "x.safetensors"
    bad.write_bytes(b"\x80\x04not a safetensors file")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        checkpoint.load(bad)


def test_beta_given_at_start_applies_from_the_first_step_of_a_restored_checkpoint(episodes, tmp_path):
    """A checkpoint saved at β = 0.5 restored with beta=2.0 predicts at 2.0 from step 0
    (it used to run at 0.5 until the first retrain), and the saved state says 2.0."""
    u, returns = episodes
    r = OnlineRedistributor(config(method="hopfield:max:none", beta=0.5))
    feed(r, u, returns, range(6))
    assert r.model.cfg.beta == 0.5
    path = tmp_path / "state.safetensors"
    r.save(path)
    hot = OnlineRedistributor.from_file(config(method="hopfield:max:none", beta=2.0, retrain_every=3, train_updates=2), path)
    assert hot.model.cfg.beta == 2.0 and hot.checkpoint().model_config["beta"] == 2.0
    e = 12
    online = [hot.step(e, t, u[e, t]) for t in range(u.shape[1])]
    u_alt = u[e].copy()
    u_alt[:, -2:] = u_alt[:, ::-1][:, :2]
    reference = HopfieldRUDDER(replace(r.model.cfg, beta=2.0), K, torch.Generator().manual_seed(0))
    reference.load_state_dict(r.model.state_dict())
    g, g_alt = reference.predict(hot.store.memory(), torch.from_numpy(u[e])[None], torch.from_numpy(u_alt)[None])
    np.testing.assert_allclose([s.g_hat for s in online], g[0].numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([s.g_hat_alt for s in online], g_alt[0].numpy(), rtol=1e-5, atol=1e-6)
    cold = [r.step(e, t, u[e, t]).g_hat for t in range(u.shape[1])]  # the same steps at β = 0.5 differ
    assert not np.allclose(cold, [s.g_hat for s in online])


def test_a_parameter_that_does_not_apply_is_refused_with_the_reason():
    with pytest.raises(ValueError, match="only Hopfield-RUDDER has an inverse temperature"):
        OnlineConfig(method="lstm-rudder:none", beta=1.0)
    with pytest.raises(ValueError, match="mapping='linear' does not apply"):
        OnlineConfig(method="lstm-rudder:none", mapping="linear")
    with pytest.raises(ValueError, match=r"capacity=0 must be in \[1, "):
        OnlineConfig(capacity=0)
    assert str(OnlineConfig(method="hopfield:max:none@1e-2", history="sum", mapping="mlp").parsed_method) == (
        "hopfield:sum:mlp@1e-2"
    )


@pytest.mark.parametrize("method", ["hopfield:reset-max:linear", "hopfield:lstm-sparse:none", "lstm-rudder:none"])
def test_a_batch_of_rows_equals_the_same_steps_one_by_one(method, episodes):
    """8 episodes in lock-step (returns of half sent before their steps, so they complete
    inside a batch), one bad row per batch: the same rewards as row by row, in order."""
    u, returns = episodes
    one, batched = OnlineRedistributor(config(method=method)), OnlineRedistributor(config(method=method))
    for r in (one, batched):
        feed(r, u, returns, range(3))
        for e in range(3, 11, 2):
            r.end_episode(e, returns[e], u.shape[1])
    for t in range(u.shape[1]):
        ids = list(range(3, 11))
        rows = batched.step_batch([*ids[:4], 99, *ids[4:]], [t] * 4 + [5] + [t] * 4, u[[*ids[:4], 3, *ids[4:]], t])
        assert isinstance(rows.pop(4), InvalidInput) and rows[4] is not None
        expected = [one.step(e, t, u[e, t]) for e in ids]
        np.testing.assert_allclose([r.g_hat for r in rows], [s.g_hat for s in expected], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose([r.reward for r in rows], [s.reward for s in expected], rtol=1e-4, atol=1e-5)
    assert [e.episode_id for e in batched.memory] == [e.episode_id for e in one.memory] == [0, 1, 2, 3, 5, 7, 9]


def test_a_batch_refuses_each_bad_row_as_a_single_step_would(episodes):
    """The batch's whole-array checks pass exactly the rows the single-step checks pass, and a
    bad row gets the single step's reason; the good rows and the memory are untouched by them."""
    u, returns = episodes
    batched, one = (OnlineRedistributor(config(method="hopfield:max:none")) for _ in range(2))
    for r in (batched, one):
        feed(r, u, returns, range(3))
    x = np.repeat(u[3:4, 0], 12, axis=0).astype(np.float64)
    ids = np.arange(3, 15, dtype=np.float64)
    steps = np.zeros(12)
    ids[1], ids[2], ids[3] = 1e300, -1.0, 2.5  # bad_episode_id
    steps[4], steps[5] = np.nan, 2**53 + 2  # bad_step
    x[6, 1] = np.inf  # non_finite
    x[7, 1] = 1e300  # finite as float64, inf as float32: non_finite
    x[8, K - 2 :] = [1.0, 1.0]  # bad_action
    x[9, K - 2 :] = [0.5, 0.0]  # bad_action
    steps[10] = 3  # missed_start (checked by the book, after the array checks)
    rows = batched.step_batch(ids, steps, x)
    for i in range(12):
        try:
            expected = one.step(ids[i], steps[i], x[i])
        except InvalidInput as err:
            assert isinstance(rows[i], InvalidInput) and rows[i].reason == err.reason and str(rows[i]) == str(err)
        else:
            assert rows[i] == pytest.approx(expected, rel=1e-5, abs=1e-6)
    assert [isinstance(r, InvalidInput) for r in rows] == [False] + [True] * 10 + [False]
    assert sorted(batched.open) == sorted(one.open) == [3, 14]


def test_training_in_a_spawned_process_gives_the_inline_model(episodes):
    """The background retrain trains in a process from arrays and hands back arrays: the same
    weights, bit for bit, as training inline from the same seed."""
    from hrudder_core.online import retrain

    u, returns = episodes
    cfg = config(train_updates=3)
    memory = EpisodeMemory(capacity=1000)
    for i in range(4):
        memory.add(i, u[i], float(returns[i]))
    snapshot = retrain.MemorySnapshot.of(list(memory))
    inline, inline_store = retrain.retrain_snapshot(cfg, snapshot, K, 1)
    spawned, spawned_store = retrain.train_in_process(cfg, snapshot, K, 1)
    inline, spawned = inline.model.state_dict(), spawned.model.state_dict()
    assert inline.keys() == spawned.keys()
    assert all(torch.equal(inline[k], spawned[k]) for k in inline)
    # The store came back as arrays: equal to the inline one, and it works on (adds, evicts).
    assert spawned_store.contents() == inline_store.contents()
    assert torch.equal(spawned_store.memory().keys, inline_store.memory().keys)
    first, extra = memory.episodes[0], memory.add(4, u[4], float(returns[4]))[0]
    for store in (inline_store, spawned_store):
        store.remove(first)
        store.add(extra)
    assert spawned_store.contents() == inline_store.contents()

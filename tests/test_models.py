"""Every model's one-pass counterfactual, method parsing, and real (small) training."""

import numpy as np
import pytest
import torch

from hrudder_core.datasets import sample_balanced
from hrudder_core.envs import make_config
from hrudder_core.models import Method, make_redistributor
from hrudder_core.models.history import HISTORIES

ALL_METHODS = [f"hopfield:{h}:{m}" for h in HISTORIES for m in ("none", "linear", "mlp")] + [
    "lstm-rudder:none",
    "lstm-rudder:reset-max",
]


@pytest.fixture(scope="module")
def data():
    cfg = make_config("pomdp-k1-p50-rn")  # random features and key loss: every code path
    return cfg, sample_balanced(cfg, 6, np.random.default_rng(0)), sample_balanced(cfg, 4, np.random.default_rng(1))


@pytest.mark.parametrize("method", ALL_METHODS)
def test_counterfactual_equals_prediction_with_the_action_flipped(method, data):
    """ĝ_t(ā_t) of the batched call equals ĝ_t of the same episode with only
    action t flipped: the real history before t, the other action at t."""
    cfg, train, test = data
    gen = torch.Generator().manual_seed(0)
    model = make_redistributor(method, cfg.n_features, gen, train_overrides={"updates": 2})
    model.fit(train, gen)
    g, g_alt = model.predict(test.obs, test.actions)
    assert g.shape == g_alt.shape == test.actions.shape and g.dtype == np.float32
    for t in (0, 7, 40, 63):
        flipped = test.actions.copy()
        flipped[:, t] = 1 - flipped[:, t]
        g_flip, _ = model.predict(test.obs, flipped)
        np.testing.assert_allclose(g_flip[:, t], g_alt[:, t], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(g_flip[:, :t], g[:, :t], rtol=1e-5, atol=1e-6)  # causal


def test_untrainable_variants_are_not_trained(data):
    cfg, train, _ = data
    gen = torch.Generator().manual_seed(0)
    for method in ("hopfield:none:none", "hopfield:max:none", "hopfield:sum:none"):
        assert make_redistributor(method, cfg.n_features, gen).fit(train, gen) == []
    assert (
        len(
            make_redistributor("hopfield:reset-max:none", cfg.n_features, gen, train_overrides={"updates": 3}).fit(
                train, gen
            )
        )
        == 3
    )


def test_method_parsing():
    m = Method.parse("lstm-rudder:none@1e-4")
    assert (m.family, m.history, m.lr, str(m)) == ("lstm-rudder", "none", 1e-4, "lstm-rudder:none@1e-4")
    assert str(Method.parse("lstm-rudder:none@0.0015")) == "lstm-rudder:none@1.5e-3"
    assert str(Method.parse("hopfield:reset-max:linear")) == "hopfield:reset-max:linear"
    for bad, message in [
        ("hopfield:reset:linear", "unknown history 'reset'"),
        ("hopfield:max:conv", "unknown mapping 'conv'"),
        ("lstm-rudder:max", "must be one of none, reset-max"),
        ("transformer", "unknown method 'transformer'"),
        ("lstm-rudder:none@fast", "learning rate 'fast'"),
    ]:
        with pytest.raises(ValueError, match=message):
            Method.parse(bad)


def test_training_reduces_the_loss_and_is_reproducible():
    cfg = make_config("pomdp-k1-p0-r0", obs_encoding="onehot")  # nine position features: a loss with room to fall
    train = sample_balanced(cfg, 16, np.random.default_rng(3))
    runs = []
    for _ in range(2):
        gen = torch.Generator().manual_seed(7)
        model = make_redistributor(
            "hopfield:reset-max:linear", cfg.n_features, gen,
            train_overrides={"updates": 60, "query_steps": 512, "shrinkage": 0.0},  # the objective alone
        )  # fmt: skip
        losses = model.fit(train, gen)
        runs.append((losses, model.predict(train.obs[:2], train.actions[:2])[0]))
    assert np.mean(runs[0][0][-5:]) < 0.8 * np.mean(runs[0][0][:5])
    assert runs[0][0] == runs[1][0]
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    gen = torch.Generator().manual_seed(7)
    lstm = make_redistributor("lstm-rudder:none@1e-2", cfg.n_features, gen, train_overrides={"updates": 150})
    losses = lstm.fit(train, gen)
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])


def test_building_and_training_leave_the_global_torch_rng_alone():
    cfg = make_config("pomdp-k1-p0-r0")
    train = sample_balanced(cfg, 4, np.random.default_rng(0))
    before = torch.random.get_rng_state()
    for method in ALL_METHODS:
        gen = torch.Generator().manual_seed(0)
        make_redistributor(method, cfg.n_features, gen, train_overrides={"updates": 1}).fit(train, gen)
    assert torch.equal(before, torch.random.get_rng_state())


def test_learning_rate_specific_defaults_refine_the_family():
    from hrudder_core.models import resolve_configs

    assert resolve_configs("lstm-rudder:none@1e-4")[1].updates == 32_000
    assert resolve_configs("lstm-rudder:none@1e-3")[1].updates == 16_000
    assert resolve_configs("lstm-rudder:none@1e-4", train_overrides={"updates": 5})[1].updates == 5
    assert resolve_configs("lstm-rudder:reset-max@1e-4")[1].lr == 1e-4


def test_method_specific_defaults_refine_the_family_and_yield_to_overrides():
    from hrudder_core.models import resolve_configs

    # The linear mapping shrinks toward the untrained model, except over the random LSTM histories.
    assert resolve_configs("hopfield:reset-max:linear")[1].shrinkage == 0.1
    assert resolve_configs("hopfield:lstm-full:linear")[1].shrinkage == 0.0
    assert resolve_configs("hopfield:lstm-sparse:linear")[1].shrinkage == 0.0
    assert resolve_configs("hopfield:lstm-full:linear@3e-3")[1].lr == 3e-3
    assert resolve_configs("hopfield:lstm-full:linear", train_overrides={"shrinkage": 0.5})[1].shrinkage == 0.5
    # The family's other defaults still reach the refined method.
    model, train = resolve_configs("hopfield:lstm-full:linear")
    assert (model.beta, train.updates) == (1.0, 200)


def test_the_hand_written_lstm_backward_equals_autograd_also_under_vmap():
    from torch.func import vmap

    from hrudder_core.models.lstm import AccumulatorLSTM

    g = torch.Generator().manual_seed(0)
    z, r, b = (torch.randn(*s, generator=g, dtype=torch.float64, requires_grad=True) for s in ((3, 6, 4), (4, 4), (4,)))
    assert torch.autograd.gradcheck(AccumulatorLSTM.apply, (z, r, b))
    zs, rs, bs = (torch.randn(*s, generator=g, requires_grad=True) for s in ((2, 3, 6, 4), (2, 4, 4), (2, 4)))
    vmap(lambda z, r, b: AccumulatorLSTM.apply(z, r, b)[0].square().sum())(zs, rs, bs).sum().backward()
    batched = [t.grad.clone() for t in (zs, rs, bs)]
    for t in (zs, rs, bs):
        t.grad = None
    sum(AccumulatorLSTM.apply(zs[k], rs[k], bs[k])[0].square().sum() for k in range(2)).backward()
    for got, want in zip(batched, (zs.grad, rs.grad, bs.grad)):
        torch.testing.assert_close(got, want)


@pytest.mark.parametrize("method", ["hopfield:reset-max:linear", "lstm-rudder:reset-max@1e-3", "hopfield:lstm-full:none"])
def test_an_ensemble_trains_each_model_as_if_it_were_alone(method):
    from hrudder_core.models import fit_ensemble

    cfg = make_config("pomdp-k1-p0-r0")
    sizes = [4, 8, 8, 16]  # two ensemble groups for Hopfield's memory size, one minibatch size for the LSTM
    data = [sample_balanced(cfg, n, np.random.default_rng(i)) for i, n in enumerate(sizes)]

    def build():
        models = [make_redistributor(method, cfg.n_features, torch.Generator().manual_seed(i),
                                     train_overrides={"updates": 8, "batch_episodes": 4, "memory_steps": 256})
                  for i in range(len(sizes))]  # fmt: skip
        return models, [torch.Generator().manual_seed(100 + i) for i in range(len(sizes))]

    together, gens = build()
    losses = fit_ensemble(together, data, gens)
    alone, gens = build()
    test = data[-1]
    for model, episodes, gen, loss, batched in zip(alone, data, gens, losses, together):
        np.testing.assert_allclose(model.fit(episodes, gen), loss, rtol=1e-4, atol=1e-6)
        for a, b in zip(model.predict(test.obs, test.actions), batched.predict(test.obs, test.actions)):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="one method"):
        fit_ensemble([together[0], make_redistributor("hopfield:max:none", cfg.n_features, gens[0])], data[:2], gens[:2])


def test_scoring_only_relevant_steps_leaves_the_others_nan():
    cfg = make_config("pomdp-k1-p0-r0")
    train = sample_balanced(cfg, 8, np.random.default_rng(0))
    gen = torch.Generator().manual_seed(0)
    model = make_redistributor("hopfield:max:none", cfg.n_features, gen)
    model.fit(train, gen)
    relevant = np.zeros(train.actions.shape, dtype=bool)
    relevant[:, :5] = True
    g, g_alt = model.predict(train.obs, train.actions, relevant)
    full, full_alt = model.predict(train.obs, train.actions)
    assert np.isnan(g[~relevant]).all() and np.isnan(g_alt[~relevant]).all()
    np.testing.assert_array_equal(g[relevant], full[relevant])
    np.testing.assert_array_equal(g_alt[relevant], full_alt[relevant])


def test_shrinkage_holds_the_parameters_at_their_initialisation_and_ensembles_keep_it_per_model():
    from hrudder_core.models import fit_ensemble
    from hrudder_core.models.training import TrainConfig

    with pytest.raises(ValueError, match="shrinkage=-1"):
        TrainConfig(shrinkage=-1.0)
    cfg = make_config("pomdp-k1-p0-r0", obs_encoding="onehot")
    data = [sample_balanced(cfg, 8, np.random.default_rng(i)) for i in range(2)]

    def drift(shrinkage: float, together: bool) -> list[float]:
        overrides = {"updates": 40, "lr": 1e-2, "shrinkage": shrinkage}
        models = [make_redistributor("hopfield:reset-max:linear", cfg.n_features, torch.Generator().manual_seed(i),
                                     train_overrides=overrides) for i in range(2)]  # fmt: skip
        start = [[p.detach().clone() for p in m.model.parameters()] for m in models]
        gens = [torch.Generator().manual_seed(10 + i) for i in range(2)]
        if together:
            fit_ensemble(models, data, gens)
        else:
            for m, d, g in zip(models, data, gens):
                m.fit(d, g)
        return [sum(float((p.detach() - p0).square().sum()) for p, p0 in zip(m.model.parameters(), s0))
                for m, s0 in zip(models, start)]  # fmt: skip

    free, held = drift(0.0, together=False), drift(100.0, together=False)
    assert all(h < 0.05 * f for h, f in zip(held, free)), (held, free)
    np.testing.assert_allclose(drift(100.0, together=True), held, rtol=1e-3, atol=1e-7)

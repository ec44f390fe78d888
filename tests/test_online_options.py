"""Where ĝ₋₁ goes, when retraining starts, and warm-started retraining."""

from __future__ import annotations

import numpy as np
import pytest

from hrudder_core.datasets import sample_random_episodes, state_action_pairs
from hrudder_core.envs import make_config
from hrudder_core.online import OnlineConfig, OnlineRedistributor

ENV = make_config("pomdp-k1-p0-r0", horizon=12)  # short episodes: a fast test
K = ENV.pattern_dim


@pytest.fixture(scope="module")
def episodes():
    eps = sample_random_episodes(ENV, 30, np.random.default_rng(5))
    u, _ = state_action_pairs(eps.obs, eps.actions)
    returns = np.zeros(30, dtype=np.float32)
    returns[[1, 3]] = 1.0  # both return levels early, so the memory warms up
    return u, returns


def redistributor(**kw) -> OnlineRedistributor:
    return OnlineRedistributor(OnlineConfig(action_slice=(K - 2, K), n_actions=2, background=False, **kw))


def feed(r, u, returns, episodes):
    ends = []
    for e in episodes:
        steps = [r.step(e, t, u[e, t]) for t in range(u.shape[1])]
        ends.append((steps, r.end_episode(e, float(returns[e]))))
    return ends


def test_g_first_zero_pays_the_first_prediction_at_step_0(episodes):
    u, returns = episodes
    mean, zero = redistributor(g_first="mean"), redistributor(g_first="zero")
    for r in (mean, zero):
        feed(r, u, returns, range(4))
    (m_steps, m_end), = feed(mean, u, returns, [4])
    (z_steps, z_end), = feed(zero, u, returns, [4])
    assert [s.g_hat for s in m_steps] == [s.g_hat for s in z_steps]  # the same model and memory
    assert z_steps[0].reward == pytest.approx(z_steps[0].g_hat)
    assert m_steps[0].reward == pytest.approx(z_steps[0].g_hat - m_end.g_first) and m_end.g_first > 0
    assert z_end.g_first == 0.0 and z_end.residual == pytest.approx(returns[4] - z_steps[-1].g_hat)


def test_a_new_best_return_starts_a_retrain(episodes):
    u, _ = episodes
    returns = np.zeros(len(u), dtype=np.float32)
    returns[[12, 20]] = 1.0  # failures, then the first success at episode 12
    every, best = redistributor(retrain_every=100, train_updates=5), redistributor(
        retrain_every=100, train_updates=5, retrain_trigger="new-best")
    for r in (every, best):
        feed(r, u, returns, range(12))
        assert r.model_version == 0
        feed(r, u, returns, [12])  # the first success
    assert (every.model_version, best.model_version) == (0, 1)
    feed(best, u, returns, range(13, 22))  # a success again is no new best
    assert best.model_version == 1


def test_a_warm_retrain_starts_from_the_current_model(episodes):
    u, returns = episodes
    losses = {}
    for init in ("fresh", "warm"):
        r = redistributor(retrain_every=8, train_updates=40, retrain_init=init)
        feed(r, u, returns, range(16))
        assert r.model_version == 2
        losses[init] = r.redistributor.losses
    # Warm, the second retrain's first loss is near where the first retrain ended, below a fresh start's.
    assert losses["warm"][0] < losses["fresh"][0]

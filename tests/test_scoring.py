"""q*, step labels and rr_score (evaluation spec §3-4)."""

import numpy as np
import pytest

from hrudder_core.datasets import sample_balanced
from hrudder_core.envs import LEFT, RIGHT, KeyChestConfig, make_config
from hrudder_core.scoring import IRRELEVANT, ceiling, q_star, rr_score, step_labels


@pytest.mark.parametrize("n_keys,p_loss", [(1, 0.0), (1, 0.5), (3, 0.0), (3, 0.5)])
def test_q_star_goes_to_the_key_then_to_the_chest(n_keys, p_loss):
    cfg = KeyChestConfig(n_keys=n_keys, p_loss=p_loss)
    q = q_star(cfg)
    best = q.argmax(-1)
    for pos in range(1, 9):  # without enough keys: left, towards k
        for keys in range(n_keys):
            assert best[pos, keys, 0] == LEFT, (pos, keys)
        assert best[pos, n_keys, 0] == RIGHT  # with all keys: right, towards c
    # At k without enough keys, leaving (right) to re-enter beats bumping the wall.
    assert best[0, 0, 0] == RIGHT
    assert np.all(q[:, :, 1] == 0.0)  # opened states have value 0
    # At the chest's neighbour with all keys the chest opens at once: reward 1.
    assert q[7, n_keys, 0, RIGHT] == pytest.approx(1.0)
    assert q[6, n_keys, 0, RIGHT] == pytest.approx(cfg.gamma)


def test_q_star_discounted_path_lengths_without_loss():
    cfg = KeyChestConfig()
    # From the start without a key: 4 steps to k, 8 to c, opening on the 12th step.
    assert q_star(cfg)[4, 0, 0].max() == pytest.approx(cfg.gamma**11)


def test_labels_mark_steps_after_opening_irrelevant():
    cfg = KeyChestConfig()
    labels = step_labels(cfg, np.array([3, 3, 3]), np.array([0, 1, 1]), np.array([False, False, True]))
    assert labels.tolist() == [LEFT, RIGHT, IRRELEVANT]


def _perfect(labels, actions):
    """ĝ(correct) = 1, ĝ(incorrect) = 0 on relevant steps, 0.5 elsewhere."""
    correct = actions == labels
    g = np.where(correct, 1.0, 0.0).astype(np.float32)
    g[labels == IRRELEVANT] = 0.5
    return g, np.where(labels == IRRELEVANT, 0.5, 1.0 - g).astype(np.float32)


def test_rr_score_of_perfect_constant_and_inverted_predictors():
    cfg = make_config("pomdp-k3-p50-r0")
    eps = sample_balanced(cfg, 40, np.random.default_rng(0))
    labels = step_labels(cfg, eps.pos, eps.keys, eps.opened)
    top = ceiling(labels)
    g, g_alt = _perfect(labels, eps.actions)
    np.testing.assert_allclose(rr_score(g, g_alt, eps.actions, labels), top)
    const = np.full(g.shape, 0.3, np.float32)
    np.testing.assert_allclose(rr_score(const, const, eps.actions, labels), 0.5)
    np.testing.assert_allclose(rr_score(g_alt, g, eps.actions, labels), 1.0 - top)
    # Differences within 1e-6 count as ties.
    np.testing.assert_allclose(rr_score(const + 5e-7 * (labels == eps.actions), const, eps.actions, labels), 0.5)
    assert 0.88 < top.mean() < 0.91  # the spec's "about 90.1" for (3, 0.5), on a balanced set


def test_rr_score_single_episode_by_hand():
    labels = np.array([[LEFT, RIGHT, IRRELEVANT, LEFT]])
    actions = np.array([[LEFT, LEFT, RIGHT, RIGHT]])
    g = np.array([[1.0, 1.0, 0.0, 0.2]])
    g_alt = np.array([[0.0, 0.0, 1.0, 0.2]])
    # step 0: taken correct, d = +1 -> +1; step 1: taken wrong, d = 0 - 1 -> -1; 2 irrelevant; 3 tie.
    assert rr_score(g, g_alt, actions, labels).tolist() == [0.5]
    g[0, 1] = -1.0
    assert rr_score(g, g_alt, actions, labels).tolist() == [0.5 + 2 / 8]

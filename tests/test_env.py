"""The key-chest environment of evaluation spec §1 and the sampler of §2."""

import gymnasium
import numpy as np
import pytest

from hrudder_core.datasets import Episodes, sample_balanced, sample_random_episodes, state_action_pairs
from hrudder_core.envs import VERSIONS, KeyChestConfig, KeyChestEnv, encode, make_config, transition


def step(cfg, pos, keys, opened, action, draw=0.99):
    out = transition(cfg, np.array(pos), np.array(keys), np.array(opened), np.array(action), np.array(draw))
    return tuple(v.item() for v in out)


def test_keys_only_on_entering_the_key_position():
    cfg = KeyChestConfig(n_keys=3)
    assert step(cfg, 1, 0, False, 0) == (0, 1, False)  # entering k
    assert step(cfg, 0, 1, False, 0) == (0, 1, False)  # bumping the wall at k: no key
    assert step(cfg, 0, 1, False, 1) == (1, 1, False)  # leaving k: no key
    assert step(cfg, 1, 3, False, 0) == (0, 3, False)  # capped at n_keys


def test_key_loss_only_when_entering_start_with_keys():
    cfg = KeyChestConfig(p_loss=0.5)
    assert step(cfg, 3, 1, False, 1, draw=0.2) == (4, 0, False)  # entered s, draw < p_l: lost
    assert step(cfg, 3, 1, False, 1, draw=0.7) == (4, 1, False)  # draw >= p_l: kept
    assert step(cfg, 5, 1, False, 0, draw=0.2) == (4, 0, False)  # from the other side too
    assert step(cfg, 4, 1, False, 1, draw=0.2) == (5, 1, False)  # leaving s: nothing


def test_key_loss_happens_at_rate_p_loss():
    cfg = KeyChestConfig(p_loss=0.3)
    rng = np.random.default_rng(0)
    n = 200_000
    _, keys, _ = transition(cfg, np.full(n, 3), np.ones(n, int), np.zeros(n, bool), np.ones(n, int), rng.random(n))
    assert abs((keys == 0).mean() - 0.3) < 0.005


def test_chest_opens_with_enough_keys_and_stays_open():
    cfg = KeyChestConfig(n_keys=3)
    assert step(cfg, 7, 2, False, 1) == (8, 2, False)  # too few keys
    assert step(cfg, 7, 3, False, 1) == (8, 3, True)
    assert step(cfg, 8, 3, True, 0) == (7, 3, True)


def test_random_agent_success_rates_match_the_spec_table():
    # spec §1: 5.5 %, 6.1 %, 31.3 %, 9.8 % at its horizons (exact values, within sampling error of 100k episodes)
    from hrudder_core.envs import HORIZONS

    expected = {"pomdp-k1-p0-r0": 0.055, "pomdp-k1-p50-r0": 0.061, "pomdp-k3-p0-r0": 0.313, "pomdp-k3-p50-r0": 0.098}
    for name, rate in expected.items():
        version = VERSIONS[name]
        cfg = make_config(name, horizon=HORIZONS[(version.n_keys, version.p_loss)])
        eps = sample_random_episodes(cfg, 100_000, np.random.default_rng(1))
        assert abs(eps.returns.mean() - rate) < 0.004, name


def test_the_versions_use_the_calibrated_horizons():
    from hrudder_core.envs import CALIBRATED_HORIZONS, random_agent_success

    for name, version in VERSIONS.items():
        assert make_config(name).horizon == CALIBRATED_HORIZONS[(version.n_keys, version.p_loss)], name
    assert make_config("mdp-k1-p50-rn").horizon == 128
    assert round(100 * random_agent_success(make_config("pomdp-k1-p50-r0")), 2) == 14.57


def test_observation_encodings():
    mdp = KeyChestConfig(observability="mdp", n_keys=3)
    o = encode(mdp, np.array(2), np.array(1), np.array(True))
    assert o.dtype == np.float32 and o.shape == (mdp.n_obs,) == (9 + 3 + 2,)
    assert np.flatnonzero(o).tolist() == [2, 9 + 1, 13]
    pomdp = KeyChestConfig(n_random=4)
    bits = np.array([1, 0, 0, 1])
    o = encode(pomdp, np.array(5), np.array(1), np.array(False), bits)
    assert o.shape == (13,) and np.flatnonzero(o).tolist() == [5, 9, 12]


def test_versions_and_overrides():
    assert len(VERSIONS) == 16
    assert make_config("mdp-k3-p50-rn").horizon == 148
    assert make_config("mdp-k3-p50-rn", obs_encoding="onehot").n_random == 14  # n_obs of the MDP with 3 keys
    assert make_config("mdp-k3-p50-rn", obs_encoding="landmarks").n_random == 8
    assert make_config("pomdp-k1-p0-rn", n_positions=11, chest_pos=10, obs_encoding="onehot").n_random == 11
    assert make_config("pomdp-k1-p0-rn", n_random=3).n_random == 3
    with pytest.raises(ValueError, match="unknown key-chest version 'pomdp-k2'"):
        make_config("pomdp-k2")
    with pytest.raises(ValueError, match=r"p_loss=1.5"):
        make_config("pomdp-k1-p0-r0", p_loss=1.5)
    with pytest.raises(ValueError, match=r"start_pos=0"):
        KeyChestConfig(start_pos=0)
    with pytest.raises(ValueError, match=r"chest_pos=9"):
        KeyChestConfig(chest_pos=9)


def test_gymnasium_registration_and_delayed_reward():
    for name in VERSIONS:
        assert name in gymnasium.registry and f"hrudder/{name}" in gymnasium.registry
    env = gymnasium.make("pomdp-k1-p0-r0")
    obs, info = env.reset(seed=3)
    assert obs.shape == (make_config("pomdp-k1-p0-r0").n_features,) and info["pos"] == 4
    # Walk to the key, then to the chest: the return comes on the last step only.
    plan = [0] * 4 + [1] * 8 + [0, 1] * 10
    rewards = []
    for t, a in enumerate(plan):
        obs, r, terminated, truncated, info = env.step(a)
        rewards.append(r)
        assert terminated == (t == 31) and not truncated
    assert info["opened"] and rewards[-1] == 1.0 and sum(rewards[:-1]) == 0.0
    with pytest.raises(ValueError, match="invalid key-chest action"):
        KeyChestEnv(make_config("pomdp-k1-p0-r0")).step(2)


def test_gymnasium_env_checker_passes():
    from gymnasium.utils.env_checker import check_env

    check_env(gymnasium.make("mdp-k3-p50-rn", n_positions=11, chest_pos=10).unwrapped)


def test_balanced_sampler_records_consistent_hidden_state():
    cfg = make_config("mdp-k3-p50-rn")
    eps = sample_balanced(cfg, 16, np.random.default_rng(5))
    assert len(eps) == 16 and (eps.returns == 1).sum() == 8
    assert eps.obs.shape == (16, 148, cfg.n_features) and eps.actions.dtype == np.int8
    # The MDP observation encodes the recorded hidden state ...
    plain = cfg.replace(n_random=0)
    np.testing.assert_array_equal(eps.obs[..., : cfg.n_obs], encode(plain, eps.pos, eps.keys, eps.opened))
    # ... and the recorded states follow the dynamics (up to the unobserved loss draws).
    nxt = transition(
        cfg, eps.pos[:, :-1], eps.keys[:, :-1], eps.opened[:, :-1], eps.actions[:, :-1], np.ones((16, 147))
    )
    np.testing.assert_array_equal(nxt[0], eps.pos[:, 1:])
    assert np.all((eps.keys[:, 1:] == nxt[1]) | (eps.keys[:, 1:] == 0))
    assert np.all(eps.returns == eps.opened[:, -1] | _opens_on_last_step(cfg, eps))


def _opens_on_last_step(cfg, eps):
    return transition(cfg, eps.pos[:, -1], eps.keys[:, -1], eps.opened[:, -1], eps.actions[:, -1], np.ones(len(eps)))[2]


def test_sampler_is_deterministic_and_validates_size(tmp_path):
    cfg = make_config("pomdp-k1-p50-rn")
    a = sample_balanced(cfg, 8, np.random.default_rng(9))
    b = sample_balanced(cfg, 8, np.random.default_rng(9))
    for key, value in a.arrays().items():
        np.testing.assert_array_equal(value, b.arrays()[key])
    a.save(tmp_path / "eps.npz")
    np.testing.assert_array_equal(Episodes.load(tmp_path / "eps.npz").obs, a.obs)
    with pytest.raises(ValueError, match="even size >= 2, got 7"):
        sample_balanced(cfg, 7, np.random.default_rng(0))


def test_state_action_pairs():
    obs = np.zeros((1, 2, 3), np.float32)
    u, u_alt = state_action_pairs(obs, np.array([[0, 1]]))
    assert u[0, :, 3:].tolist() == [[1, 0], [0, 1]] and u_alt[0, :, 3:].tolist() == [[0, 1], [1, 0]]


def test_key_rule_occupy_counts_wall_bumps_and_stays():
    occupy = KeyChestConfig(n_keys=3, p_loss=1.0, key_rule="occupy")
    assert step(occupy, 0, 1, False, 0) == (0, 2, False)  # bumping the wall at k collects a key
    assert step(occupy, 1, 1, False, 0) == (0, 2, False)  # entering k as before
    assert step(occupy, 3, 2, False, 1, draw=0.0) == (4, 0, False)  # ending at s may lose the keys
    enter = KeyChestConfig(n_keys=3, key_rule="enter")
    assert step(enter, 0, 1, False, 0) == (0, 1, False)


def test_position_encodings():
    cfg = KeyChestConfig(obs_encoding="landmarks")
    o = encode(cfg, np.array([0, 4, 8, 2]), np.zeros(4, int), np.zeros(4, bool))
    assert cfg.n_obs == 3 and o.shape == (4, 3)
    assert o.tolist() == [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]]
    both = KeyChestConfig(obs_encoding="both", observability="mdp")
    o = encode(both, np.array(8), np.array(1), np.array(True))
    assert both.n_obs == 9 + 3 + 2 + 1 and np.flatnonzero(o).tolist() == [8, 9 + 2, 12 + 1, 14]
    assert make_config("pomdp-k1-p0-rn", obs_encoding="landmarks").n_random == 3  # n_random = n_obs
    with pytest.raises(ValueError, match="obs_encoding='grid'"):
        KeyChestConfig(obs_encoding="grid")
    with pytest.raises(ValueError, match="key_rule='visit'"):
        KeyChestConfig(key_rule="visit")


@pytest.mark.parametrize("rule", ["enter", "occupy"])
def test_exact_random_agent_success_agrees_with_the_sampler(rule):
    from hrudder_core.envs import random_agent_success

    cfg = KeyChestConfig(n_keys=3, p_loss=0.5, horizon=60, key_rule=rule)
    sampled = sample_random_episodes(cfg, 100_000, np.random.default_rng(2)).returns.mean()
    exact = random_agent_success(cfg)
    assert abs(sampled - exact) < 0.004 and exact > 0.01


def test_versions_carry_the_reconstruction():
    from hrudder_core.envs import RECONSTRUCTION, Reconstruction

    cfg = make_config("pomdp-k3-p50-r0")
    assert (cfg.obs_encoding, cfg.key_rule) == (RECONSTRUCTION.obs_encoding, RECONSTRUCTION.key_rule)
    assert cfg.horizon == RECONSTRUCTION.horizon(3, 0.5)
    other = Reconstruction("both", "occupy", (((1, 0.0), 40), ((1, 0.5), 64), ((3, 0.0), 100), ((3, 0.5), 150)))
    cfg = make_config("pomdp-k1-p0-rn", other)
    assert (cfg.obs_encoding, cfg.key_rule, cfg.horizon, cfg.n_random) == ("both", "occupy", 40, 12)
    assert make_config("pomdp-k1-p0-r0", other, horizon=33).horizon == 33  # overrides win

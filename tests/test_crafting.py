"""The crafting chain of ObtainDiamond: recipes, tools, delays, events,
the gymnasium interface, the demonstrator and the balanced sampler."""

import gymnasium
import numpy as np
import pytest

from hrudder_core.envs.crafting import (
    CHAIN,
    INDEX,
    ITEMS,
    N_ITEMS,
    CraftingConfig,
    CraftingEnv,
    CraftingState,
    action_names,
    initial_state,
    parse_override,
    transition,
)
from hrudder_core.envs.crafting_demos import (
    DemonstratorConfig,
    sample_balanced_demonstrations,
    sample_demonstrations,
)

NAMES = action_names()
ATOMIC = CraftingConfig(craft_delay=0)


def holding(**counts) -> CraftingState:
    inv = [0] * N_ITEMS
    for item, n in counts.items():
        inv[INDEX[item]] = n
    return CraftingState(tuple(inv), ever=frozenset(i for i, n in enumerate(inv) if n))


def act(state, name, cfg=ATOMIC, draw=0.0):
    nxt, first = transition(cfg, state, NAMES.index(name), draw)
    return {ITEMS[i]: n for i, n in enumerate(nxt.inventory) if n}, first


@pytest.mark.parametrize("start,action,after", [
    ({"log": 1}, "craft:planks", {"planks": 4}),
    ({"planks": 2}, "craft:stick", {"stick": 4}),
    ({"planks": 4}, "craft:crafting_table", {"crafting_table": 1}),
    ({"planks": 3, "stick": 2, "crafting_table": 1}, "craft:wooden_pickaxe", {"crafting_table": 1, "wooden_pickaxe": 1}),
    ({"planks": 5, "stick": 3, "crafting_table": 1}, "craft:wooden_axe", {"planks": 2, "stick": 1, "crafting_table": 1, "wooden_axe": 1}),
    ({"cobblestone": 3, "stick": 2, "crafting_table": 1}, "craft:stone_pickaxe", {"crafting_table": 1, "stone_pickaxe": 1}),
    ({"cobblestone": 8, "crafting_table": 1}, "craft:furnace", {"crafting_table": 1, "furnace": 1}),
    ({"iron_ore": 1, "coal": 1, "planks": 1, "furnace": 1}, "smelt:iron_ingot", {"planks": 1, "furnace": 1, "iron_ingot": 1}),
    ({"iron_ore": 1, "planks": 1, "furnace": 1}, "smelt:iron_ingot", {"furnace": 1, "iron_ingot": 1}),
    ({"iron_ingot": 3, "stick": 2, "crafting_table": 1}, "craft:iron_pickaxe", {"crafting_table": 1, "iron_pickaxe": 1}),
])  # fmt: skip
def test_recipes_take_minecrafts_quantities(start, action, after):
    assert act(holding(**start), action)[0] == after


@pytest.mark.parametrize("start,action", [
    ({"planks": 1}, "craft:stick"),  # too few planks
    ({"planks": 3, "stick": 2}, "craft:wooden_pickaxe"),  # no crafting table
    ({"cobblestone": 7, "crafting_table": 1}, "craft:furnace"),
    ({"iron_ore": 1, "furnace": 1}, "smelt:iron_ingot"),  # no fuel
    ({"iron_ore": 1, "coal": 1}, "smelt:iron_ingot"),  # no furnace
    ({}, "gather:cobblestone"),  # bare hands
    ({"wooden_pickaxe": 1}, "gather:iron_ore"),
    ({"stone_pickaxe": 1}, "gather:diamond"),
])  # fmt: skip
def test_an_action_without_its_requirements_does_nothing(start, action):
    assert act(holding(**start), action) == (dict(start), ())


def test_mining_by_pickaxe_tier_and_gather_probability():
    assert act(holding(wooden_pickaxe=1), "gather:cobblestone")[0]["cobblestone"] == 1
    assert act(holding(iron_pickaxe=1), "gather:cobblestone")[0]["cobblestone"] == 1  # a higher tier serves
    assert act(holding(stone_pickaxe=1), "gather:iron_ore")[0]["iron_ore"] == 1
    assert act(holding(iron_pickaxe=1), "gather:diamond")[0]["diamond"] == 1
    cfg = CraftingConfig(p_log=0.3)
    assert act(initial_state(), "gather:log", cfg, draw=0.29)[0] == {"log": 1}
    assert act(initial_state(), "gather:log", cfg, draw=0.31)[0] == {}


def test_products_arrive_after_the_delay_and_events_mark_first_acquisitions():
    cfg = CraftingConfig(craft_delay=2)
    state = holding(log=2)
    state, first = transition(cfg, state, NAMES.index("craft:planks"), 0.0)
    assert state.inventory[INDEX["log"]] == 1 and state.inventory[INDEX["planks"]] == 0 and first == ()
    state, first = transition(cfg, state, NAMES.index("noop"), 0.0)
    assert state.inventory[INDEX["planks"]] == 0 and first == ()
    state, first = transition(cfg, state, NAMES.index("craft:planks"), 0.0)  # the first batch lands now
    assert state.inventory[INDEX["planks"]] == 4 and first == ("planks",)
    for _ in range(2):
        state, first = transition(cfg, state, NAMES.index("noop"), 0.0)
    assert state.inventory[INDEX["planks"]] == 8 and first == ()  # a second acquisition is no event


def test_the_gymnasium_episode_ends_at_the_diamond_or_the_budget():
    env = gymnasium.make("hrudder/crafting-diamond", max_steps=5, n_random=3)
    obs, info = env.reset(seed=0)
    assert obs.shape == (N_ITEMS + 3,) and info["acquired"] == ()
    for t in range(5):
        obs, reward, terminated, truncated, info = env.step(0)
        assert reward == 0.0 and not terminated and truncated == (t == 4)
    env = CraftingEnv()
    env.reset(seed=0)
    env.unwrapped.state = holding(iron_pickaxe=1)
    while True:
        obs, reward, terminated, truncated, info = env.step(NAMES.index("gather:diamond"))
        if terminated:
            break
        assert reward == 0.0
    assert reward == 1.0 and info["inventory"]["diamond"] == 1 and "diamond" in info["acquired"]
    assert obs[INDEX["diamond"]] == np.float32(np.log1p(1))  # count_encoding log1p
    with pytest.raises(RuntimeError, match="ended"):
        env.step(0)
    with pytest.raises(ValueError, match="invalid crafting action 17"):
        CraftingEnv().step(17)


@pytest.mark.parametrize("name,value", [("max_steps", 0), ("craft_delay", -1), ("n_noops", 1.5), ("p_diamond", 0.0),
                                        ("p_log", 1.2), ("n_random", True)])  # fmt: skip
def test_bad_parameters_are_refused_by_name(name, value):
    with pytest.raises(ValueError, match=f"{name}={value!r}"):
        CraftingConfig(**{name: value})


def test_parse_override_types_and_refuses():
    assert parse_override("n_noops=3") == ("n_noops", 3)
    with pytest.raises(ValueError, match="max_steps='x'"):
        parse_override("max_steps=x")
    with pytest.raises(ValueError, match="PARAM=VALUE"):
        parse_override("horizon=3")
    with pytest.raises(ValueError, match="demonstrator parameter p_give_up=2"):
        DemonstratorConfig(p_give_up=2)


def test_demonstrations_record_the_events_the_environment_reports():
    """Replaying a success's actions through the transition (each gather's draw
    set to what the record shows) gives back its inventories and its events."""
    cfg = CraftingConfig(n_random=2)
    d = sample_balanced_demonstrations(cfg, DemonstratorConfig(), 2, np.random.default_rng(3))
    inventory = d.inventory[0]  # row L holds o_L: the padding repeats the final inventory
    state = initial_state()
    for t in range(d.lengths[0]):
        assert state.inventory == tuple(inventory[t].astype(int))
        kind, _, item = NAMES[d.actions[0, t]].partition(":")
        found = kind == "gather" and inventory[t + 1, INDEX[item]] > inventory[t, INDEX[item]]
        state, first = transition(cfg, state, int(d.actions[0, t]), 0.0 if found else 1.0 - 1e-9)
        assert [INDEX[i] for i in first] == np.flatnonzero(d.acquired[0, t]).tolist()
    assert state.done and state.inventory == tuple(inventory[-1].astype(int))


def test_successes_acquire_the_whole_chain_and_failures_run_to_the_budget():
    cfg, demo = CraftingConfig(), DemonstratorConfig()
    d = sample_demonstrations(cfg, demo, 60, np.random.default_rng(0))
    won = d.returns > 0.5
    assert 0.2 < won.mean() < 0.8  # successes and failures interleave
    assert (d.lengths[~won] == cfg.max_steps).all() and (d.lengths[won] < cfg.max_steps).all()
    chain = [INDEX[i] for i in CHAIN]
    assert d.acquired[won][:, :, chain].any(axis=1).all()
    last = d.lengths[won] - 1
    assert d.acquired[won][np.arange(won.sum()), last, INDEX["diamond"]].all()  # the last step mines it
    assert not d.acquired[~won][:, :, INDEX["diamond"]].any()
    valid = d.valid
    assert (d.actions[~valid] == 0).all()  # padding: the no-op in the absorbing state


def test_balanced_sampler_is_reproducible_and_balanced():
    cfg, demo = CraftingConfig(), DemonstratorConfig()
    a = sample_balanced_demonstrations(cfg, demo, 6, np.random.default_rng(7))
    b = sample_balanced_demonstrations(cfg, demo, 6, np.random.default_rng(7))
    assert a.returns.tolist() == [1.0] * 3 + [0.0] * 3
    assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("obs", "actions", "lengths", "acquired"))
    c = sample_balanced_demonstrations(cfg, demo, 6, np.random.default_rng(8))
    assert not np.array_equal(a.actions, c.actions)
    with pytest.raises(ValueError, match="even size"):
        sample_balanced_demonstrations(cfg, demo, 5, np.random.default_rng(0))
    with pytest.raises(ValueError, match="no successful demonstration"):
        sample_balanced_demonstrations(CraftingConfig(max_steps=10), demo, 2, np.random.default_rng(0))

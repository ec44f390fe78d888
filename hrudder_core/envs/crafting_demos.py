"""Demonstrations of the crafting chain (:mod:`hrudder_core.envs.crafting`):
a scripted demonstrator that follows the recipes with human-like noise, the
recorded episodes, and a sampler of balanced sets (the paper trains on 10
successful and 10 unsuccessful MineRL demonstrations).

The demonstrator plans backwards from the diamond (:func:`planned_action`):
to obtain an item it first gets the tool or station it needs, then each
ingredient in recipe order, then gathers, crafts or smelts it; a product
underway counts as held, so it waits for it rather than crafting it twice.
Each step it may instead (:class:`DemonstratorConfig`) make a *mistake* (a
random craft or smelt: wrong products, wasted ingredients), get *distracted*
(a no-op or digging dirt), or *give up* for good (from then on it only idles
until the step budget).  Successes and failures therefore come from one
process and interleave in the stream of demonstrations.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields

import numpy as np

from hrudder_core.envs.crafting import (
    CHAIN,
    GATHERING,
    INDEX,
    ITEMS,
    N_ITEMS,
    PICKAXES,
    RECIPES,
    SMELTING,
    CraftingConfig,
    CraftingState,
    action_names,
    encode,
    initial_state,
    transition,
)


@dataclass(frozen=True)
class DemonstratorConfig:
    """The scripted demonstrator's noise, each a probability per step.

    Attributes:
        p_mistake: a random craft or smelt instead of the plan.
        p_distraction: a random no-op or dirt gather instead of the plan.
        p_give_up: stop for good and idle (no-ops, dirt) until the step budget.
    """

    p_mistake: float = 0.06
    p_distraction: float = 0.25
    p_give_up: float = 0.006

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
                raise ValueError(f"demonstrator parameter {f.name}={value!r}: must be a probability in [0, 1]")
        if self.p_mistake + self.p_distraction > 1.0:
            raise ValueError(f"p_mistake + p_distraction = {self.p_mistake + self.p_distraction!r} must be <= 1")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _held(state: CraftingState) -> np.ndarray:
    """Counts held or underway."""
    have = np.array(state.inventory)
    for _, item, count in state.pending:
        have[item] += count
    return have


def _obtain(item: str, n: int, state: CraftingState, have: np.ndarray) -> str | None:
    """The next action towards holding ``n`` of ``item``; None when held, ``noop`` while it is underway."""
    if state.inventory[INDEX[item]] >= n:
        return None
    if have[INDEX[item]] >= n:
        return "noop"
    if item in GATHERING:
        tier = GATHERING[item]
        tools = [p for p in PICKAXES[max(tier - 1, 0):] if have[INDEX[p]] > 0]
        if tier and not tools:
            return _obtain(PICKAXES[tier - 1], 1, state, have)
        return f"gather:{item}"
    recipe = SMELTING if item == SMELTING.product else RECIPES[item]
    # The chain's order: ingredients before the crafting table (planks, sticks, table, pickaxe);
    # for smelting the ore's pickaxe, the furnace, the ore, then fuel.
    needs = list(recipe.inputs) + ([(recipe.station, 1)] if recipe.station else [])
    if recipe is SMELTING:
        ore = recipe.inputs[0][0]
        needs = [(PICKAXES[GATHERING[ore] - 1], 1), (recipe.station, 1), *recipe.inputs]
        if not (state.inventory[INDEX["coal"]] or state.inventory[INDEX["planks"]]):
            needs.append(("planks", 1))  # fuel
    for ingredient, count in needs:
        step = _obtain(ingredient, count, state, have)
        if step is not None:
            return step
    return ("smelt:" if recipe is SMELTING else "craft:") + item


def planned_action(cfg: CraftingConfig, state: CraftingState) -> int:
    """The noise-free demonstrator's action: the next step of the recipe towards the diamond.

    Example:
        >>> cfg = CraftingConfig()
        >>> action_names()[planned_action(cfg, initial_state())]
        'gather:log'
    """
    name = _obtain("diamond", 1, state, _held(state)) or "noop"
    names = action_names(cfg.n_noops)
    return names.index(name if name != "noop" or cfg.n_noops == 1 else "noop:0")


@dataclass(frozen=True)
class Demonstrations:
    """Recorded episodes of varying length ``L_e``, padded to ``T = max_steps``.

    After its last step an episode is over: the padding repeats the final
    inventory (distractors 0) with the no-op action, the absorbing state, as a
    key-chest record runs on after the chest is open.

    Attributes:
        obs: ``(E, T, F)`` float32, ``o_t``.
        inventory: ``(E, T, N_ITEMS)`` int16, the item counts that ``o_t`` encodes.
        actions: ``(E, T)`` int16, ``a_t``.
        lengths: ``(E,)`` int64, ``L_e``.
        returns: ``(E,)`` float32, 1 for a diamond.
        acquired: ``(E, T, N_ITEMS)`` bool, items first acquired during step ``t`` (auxiliary events).
    """

    obs: np.ndarray
    inventory: np.ndarray
    actions: np.ndarray
    lengths: np.ndarray
    returns: np.ndarray
    acquired: np.ndarray

    def __post_init__(self) -> None:
        e, t = self.actions.shape
        if self.obs.shape[:2] != (e, t) or not self.acquired.shape == self.inventory.shape == (e, t, N_ITEMS):
            raise ValueError(f"obs {self.obs.shape}, inventory {self.inventory.shape} and acquired "
                             f"{self.acquired.shape} disagree with actions {(e, t)}")
        if self.lengths.shape != (e,) or self.returns.shape != (e,):
            raise ValueError(f"lengths {self.lengths.shape} and returns {self.returns.shape} must be {(e,)}")
        if ((self.lengths < 1) | (self.lengths > t)).any():
            raise ValueError(f"lengths must lie in [1, {t}], got {self.lengths.min()}..{self.lengths.max()}")

    def __len__(self) -> int:
        return self.actions.shape[0]

    @property
    def horizon(self) -> int:
        return self.actions.shape[1]

    @property
    def chain_events(self) -> np.ndarray:
        """``(E, T)`` bool: steps that first acquire an item of the chain (MineRL's auxiliary rewards)."""
        return self.acquired[..., [INDEX[i] for i in CHAIN]].any(axis=-1)

    @property
    def valid(self) -> np.ndarray:
        """``(E, T)`` bool: the episode's own steps (not padding)."""
        return np.arange(self.horizon)[None] < self.lengths[:, None]

    def patterns(self, n_actions: int) -> np.ndarray:
        """``u_t = o_t ++ one_hot(a_t, n_actions)``.

        Shape:
            out: ``(E, T, F + n_actions)`` float32.
        """
        return np.concatenate([self.obs, np.eye(n_actions, dtype=np.float32)[self.actions]], axis=-1)

    def __getitem__(self, index) -> "Demonstrations":
        index = np.arange(len(self))[index] if isinstance(index, slice) else np.asarray(index)
        return Demonstrations(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @staticmethod
    def concatenate(parts: list["Demonstrations"]) -> "Demonstrations":
        return Demonstrations(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Demonstrations)})


def _noisy_action(cfg: CraftingConfig, demo: DemonstratorConfig, state: CraftingState, gave_up: bool,
                  rng: np.random.Generator) -> tuple[int, bool]:
    """The demonstrator's action and whether it has given up; three draws per step, always in this order."""
    names = action_names(cfg.n_noops)
    idle = [i for i, a in enumerate(names) if a.startswith("noop") or a == "gather:dirt"]
    crafts = [i for i, a in enumerate(names) if a.startswith(("craft:", "smelt:"))]
    quit_draw, noise_draw, pick = rng.random(), rng.random(), rng.random()
    gave_up = gave_up or quit_draw < demo.p_give_up
    if gave_up or noise_draw < demo.p_distraction:
        return idle[int(pick * len(idle))], gave_up
    if noise_draw < demo.p_distraction + demo.p_mistake:
        return crafts[int(pick * len(crafts))], gave_up
    return planned_action(cfg, state), gave_up


def demonstrate(cfg: CraftingConfig, demo: DemonstratorConfig, rng: np.random.Generator) -> Demonstrations:
    """One demonstration: the noisy demonstrator until the diamond or the step budget::

        a_t = noisy(plan(x_t)),   x_{t+1} = transition(x_t, a_t, u_t),   G = 1[diamond held]

    Per step the draws are: give-up, noise, pick (:func:`_noisy_action`), the
    environment's ``u_t``, then the distractor bits.

    Shape:
        Output: :class:`Demonstrations` of one episode, ``T = max_steps``.
    """
    t_max = cfg.max_steps
    obs = np.zeros((t_max, cfg.n_features), np.float32)
    inventory = np.zeros((t_max, N_ITEMS), np.int16)
    actions = np.zeros(t_max, np.int16)
    acquired = np.zeros((t_max, N_ITEMS), bool)
    state, gave_up, t = initial_state(), False, 0
    while t < t_max and not state.done:
        action, gave_up = _noisy_action(cfg, demo, state, gave_up, rng)
        obs[t] = encode(cfg, state.inventory, rng.integers(0, 2, size=cfg.n_random))
        inventory[t] = state.inventory
        actions[t] = action
        state, first = transition(cfg, state, action, rng.random())
        acquired[t, [INDEX[i] for i in first]] = True
        t += 1
    inventory[t:] = state.inventory  # the absorbing padding
    obs[t:, :N_ITEMS] = encode(cfg.replace(n_random=0), state.inventory)
    won = np.array([float(state.done)], np.float32)
    return Demonstrations(obs[None], inventory[None], actions[None], np.array([t]), won, acquired[None])


def sample_demonstrations(cfg: CraftingConfig, demo: DemonstratorConfig, n: int, rng: np.random.Generator) -> Demonstrations:
    """``n`` demonstrations in the order drawn (successes and failures as they come)."""
    return Demonstrations.concatenate([demonstrate(cfg, demo, rng) for _ in range(n)])


def sample_balanced_demonstrations(
    cfg: CraftingConfig, demo: DemonstratorConfig, n: int, rng: np.random.Generator
) -> Demonstrations:
    """A balanced set: the first ``n/2`` successful and the first ``n/2`` failed
    demonstrations drawn from ``rng``, successes first.  Raises if ``n`` is odd
    or one kind never occurs in ``200 n`` demonstrations.

    Shape:
        Output: :class:`Demonstrations` of ``E = n`` episodes, ``T = max_steps``.

    Example:
        >>> demos = sample_balanced_demonstrations(CraftingConfig(), DemonstratorConfig(), 4, np.random.default_rng(0))
        >>> demos.returns.tolist(), demos.obs.shape
        ([1.0, 1.0, 0.0, 0.0], (4, 250, 16))
        >>> bool(demos.acquired[0, :, ITEMS.index("diamond")].any()), bool(demos.acquired[2, :, ITEMS.index("diamond")].any())
        (True, False)
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2 or n % 2:
        raise ValueError(f"a balanced set of demonstrations needs an even size >= 2, got {n!r}")
    wins: list[Demonstrations] = []
    losses: list[Demonstrations] = []
    for _ in range(200 * n):
        episode = demonstrate(cfg, demo, rng)
        kind = wins if episode.returns[0] > 0.5 else losses
        if len(kind) < n // 2:
            kind.append(episode)
        if len(wins) == len(losses) == n // 2:
            return Demonstrations.concatenate(wins + losses)
    missing = "successful" if not wins else "failed"
    raise ValueError(f"no {missing} demonstration in {200 * n} of {cfg.to_json()} by {demo.to_dict()}")


__all__ = [
    "ITEMS",
    "DemonstratorConfig",
    "Demonstrations",
    "demonstrate",
    "planned_action",
    "sample_balanced_demonstrations",
    "sample_demonstrations",
]

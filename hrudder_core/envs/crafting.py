"""The ObtainDiamond item chain of MineRL (Guss et al., 2019) as a small
gymnasium environment: the task of the paper's Fig. 3, on inventories only.

The agent starts with an empty inventory and must obtain a diamond through the
chain ``log → planks → stick → crafting table → wooden pickaxe → cobblestone →
stone pickaxe → furnace → iron ore → iron ingot → iron pickaxe → diamond``,
with Minecraft's recipe quantities (:data:`RECIPES`):

====================  ==========================================  ================
product (count)       ingredients                                 needs
====================  ==========================================  ================
planks (4)            1 log                                       —
stick (4)             2 planks                                    —
crafting_table (1)    4 planks                                    —
wooden_pickaxe (1)    3 planks + 2 sticks                         crafting table
wooden_axe (1)        3 planks + 2 sticks                         crafting table
stone_pickaxe (1)     3 cobblestone + 2 sticks                    crafting table
stone_axe (1)         3 cobblestone + 2 sticks                    crafting table
furnace (1)           8 cobblestone                               crafting table
iron_pickaxe (1)      3 iron ingots + 2 sticks                    crafting table
iron_ingot (1)        1 iron ore + 1 fuel (coal, else planks)     furnace (smelt)
====================  ==========================================  ================

Gathering (:data:`GATHERING`) succeeds with probability ``p_<item>`` per try
(finding the block); logs and dirt need no tool, cobblestone and coal a
pickaxe, iron ore a stone one, the diamond an iron one (a higher tier always
serves).  The axes, dirt and coal are off the chain, as in MineRL's
inventory: a demonstrator may waste ingredients on them.

Simplifications, each a choice: the crafting table and the furnace only have
to be in the inventory (MineRL places them nearby); one fuel item smelts one
ingot (Minecraft's coal smelts 8, a plank 1.5); and crafted or smelted
products arrive ``craft_delay`` steps after their ingredients leave the
inventory, as MineRL's inventory shows them (the paper's Fig. 3, bottom:
"first, logs are used up ... followed by an increase in planks"); 0 makes
crafting atomic.

Observation ``o_t``: the counts ``c`` of :data:`ITEMS` before step ``t`` as
``c`` or ``log(1 + c)`` (``count_encoding``; float32), then ``n_random`` coin
flips (distractors).  Actions (:func:`action_names`):
``n_noops`` no-ops, then gather, craft and smelt one item each.  The episode
*terminates* when a diamond is in the inventory (reward 1, the delayed return)
and is *truncated* after ``max_steps`` steps (reward 0).  ``info["acquired"]``
names the items that entered the inventory for the first time during the
step; those of :data:`CHAIN` are MineRL's auxiliary rewards, which the models
never see.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any, Mapping

import gymnasium
import numpy as np

#: The chain to the diamond, in order, then the items off it.
CHAIN = (
    "log", "planks", "stick", "crafting_table", "wooden_pickaxe", "cobblestone", "stone_pickaxe", "furnace",
    "iron_ore", "iron_ingot", "iron_pickaxe", "diamond",
)  # fmt: skip
ITEMS = CHAIN + ("dirt", "coal", "wooden_axe", "stone_axe")
N_ITEMS = len(ITEMS)
INDEX = {name: i for i, name in enumerate(ITEMS)}
#: Pickaxes by tier; a gather that needs tier k is served by any pickaxe of tier >= k.
PICKAXES = ("wooden_pickaxe", "stone_pickaxe", "iron_pickaxe")
FUELS = ("coal", "planks")  # smelting burns the first one held
COUNT_ENCODINGS = ("counts", "log1p")


@dataclass(frozen=True)
class Recipe:
    """``count`` of ``product`` from ``inputs`` (item, count) pairs, if ``station`` is held."""

    product: str
    count: int
    inputs: tuple[tuple[str, int], ...]
    station: str = ""


RECIPES: dict[str, Recipe] = {r.product: r for r in (
    Recipe("planks", 4, (("log", 1),)),
    Recipe("stick", 4, (("planks", 2),)),
    Recipe("crafting_table", 1, (("planks", 4),)),
    Recipe("wooden_pickaxe", 1, (("planks", 3), ("stick", 2)), "crafting_table"),
    Recipe("wooden_axe", 1, (("planks", 3), ("stick", 2)), "crafting_table"),
    Recipe("stone_pickaxe", 1, (("cobblestone", 3), ("stick", 2)), "crafting_table"),
    Recipe("stone_axe", 1, (("cobblestone", 3), ("stick", 2)), "crafting_table"),
    Recipe("furnace", 1, (("cobblestone", 8),), "crafting_table"),
    Recipe("iron_pickaxe", 1, (("iron_ingot", 3), ("stick", 2)), "crafting_table"),
)}  # fmt: skip
#: Smelting: one ore and one fuel item (:data:`FUELS`) in a furnace.
SMELTING = Recipe("iron_ingot", 1, (("iron_ore", 1),), "furnace")
#: Gatherable items and the pickaxe tier they need (0 = bare hands).
GATHERING: dict[str, int] = {"log": 0, "dirt": 0, "cobblestone": 1, "coal": 1, "iron_ore": 2, "diamond": 3}


def action_names(n_noops: int = 1) -> tuple[str, ...]:
    """The actions in index order: ``noop`` (× ``n_noops``), ``gather:ITEM``, ``craft:ITEM``, ``smelt:iron_ingot``.

    Example:
        >>> names = action_names()
        >>> len(names), names[:3], names[-1]
        (17, ('noop', 'gather:log', 'gather:dirt'), 'smelt:iron_ingot')
    """
    noops = ("noop",) if n_noops == 1 else tuple(f"noop:{i}" for i in range(n_noops))
    return noops + tuple(f"gather:{i}" for i in GATHERING) + tuple(f"craft:{i}" for i in RECIPES) + ("smelt:iron_ingot",)


@dataclass(frozen=True)
class CraftingConfig:
    """Every parameter of the crafting environment.

    Attributes:
        max_steps: the step budget; the episode is truncated after it.
        n_noops: actions that do nothing (MineRL's camera and movement).
        craft_delay: steps between a craft (or smelt) taking its ingredients and its product appearing.
        p_log, p_dirt, p_cobblestone, p_coal, p_iron_ore, p_diamond: success probability of one gather try.
        n_random: coin-flip distractor features after the inventory.
        count_encoding: ``counts`` (``c``) or ``log1p`` (``log(1 + c)``: dirt dug by the dozen
            does not drown a single pickaxe, and LSTM-RUDDER's accumulating cell sees bounded inputs).
    """

    max_steps: int = 250
    n_noops: int = 1
    craft_delay: int = 1
    p_log: float = 0.3
    p_dirt: float = 0.9
    p_cobblestone: float = 0.4
    p_coal: float = 0.3
    p_iron_ore: float = 0.15
    p_diamond: float = 0.1
    n_random: int = 0
    count_encoding: str = "log1p"

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"crafting parameter {name}={getattr(self, name)!r}: {why}")

        for name, low in (("max_steps", 1), ("n_noops", 1), ("craft_delay", 0), ("n_random", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise bad(name, "must be an integer")
            if value < low:
                raise bad(name, f"must be >= {low}")
        for item in GATHERING:
            p = getattr(self, f"p_{item}")
            if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 < p <= 1.0:
                raise bad(f"p_{item}", "must be a probability in (0, 1]")
        if self.count_encoding not in COUNT_ENCODINGS:
            raise bad("count_encoding", f"must be one of {COUNT_ENCODINGS}")

    @property
    def n_features(self) -> int:
        """Length of ``o_t``: the item counts, then the distractors."""
        return N_ITEMS + self.n_random

    @property
    def n_actions(self) -> int:
        return len(action_names(self.n_noops))

    @property
    def pattern_dim(self) -> int:
        """Length of the state-action pattern ``u_t = o_t ++ one_hot(a_t, n_actions)``."""
        return self.n_features + self.n_actions

    def gather_probability(self, item: str) -> float:
        return getattr(self, f"p_{item}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "CraftingConfig":
        unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown crafting parameter(s): {sorted(unknown)}")
        return cls(**values)

    def replace(self, **changes: Any) -> "CraftingConfig":
        return self.from_dict({**self.to_dict(), **changes})


def parse_override(text: str) -> tuple[str, Any]:
    """One ``PARAM=VALUE`` override of :class:`CraftingConfig`, typed by the parameter.

    Example:
        >>> parse_override("max_steps=200"), parse_override("p_diamond=0.5")
        (('max_steps', 200), ('p_diamond', 0.5))
    """
    types = {f.name: f.type for f in dataclasses.fields(CraftingConfig)}
    name, sep, raw = (part.strip() for part in text.partition("="))
    if not sep or name not in types:
        raise ValueError(f"override {text!r}: expected PARAM=VALUE with PARAM one of {', '.join(types)}")
    try:
        return name, {"int": int, "float": float, "str": str}[types[name]](raw)
    except ValueError:
        raise ValueError(f"crafting parameter {name}={raw!r}: not a valid {types[name]}") from None


# --------------------------------------------------------------------------
# Dynamics: one pure function of the state, the action and one uniform draw.


@dataclass(frozen=True)
class CraftingState:
    """The hidden state: ``inventory`` counts (:data:`ITEMS` order), products
    underway as ``(due step, item index, count)``, the step ``t``, and the items
    ever held (for first acquisitions)."""

    inventory: tuple[int, ...]
    pending: tuple[tuple[int, int, int], ...] = ()
    t: int = 0
    ever: frozenset[int] = frozenset()

    @property
    def done(self) -> bool:
        return self.inventory[INDEX["diamond"]] > 0


def initial_state() -> CraftingState:
    return CraftingState((0,) * N_ITEMS)


def _tier(inventory: tuple[int, ...]) -> int:
    return max((k + 1 for k, p in enumerate(PICKAXES) if inventory[INDEX[p]] > 0), default=0)


def _try_action(cfg: CraftingConfig, inv: list[int], name: str, draw: float) -> tuple[str, int] | None:
    """Apply ``name`` to ``inv`` in place; the product and count it yields (None if none)."""
    kind, _, item = name.partition(":")
    if kind == "gather":
        ok = _tier(tuple(inv)) >= GATHERING[item] and draw < cfg.gather_probability(item)
        return (item, 1) if ok else None
    if kind not in ("craft", "smelt"):
        return None
    recipe = RECIPES[item] if kind == "craft" else SMELTING
    inputs = list(recipe.inputs)
    if kind == "smelt":
        fuel = next((f for f in FUELS if inv[INDEX[f]] > 0), None)
        if fuel is None:
            return None
        inputs.append((fuel, 1))
    if recipe.station and inv[INDEX[recipe.station]] == 0:
        return None
    if any(inv[INDEX[i]] < n for i, n in inputs):
        return None
    for i, n in inputs:
        inv[INDEX[i]] -= n
    return recipe.product, recipe.count


def transition(cfg: CraftingConfig, state: CraftingState, action: int, draw: float) -> tuple[CraftingState, tuple[str, ...]]:
    """One step::

        gather X:  inv[X] += 1  if pickaxe tier >= tier(X) and draw < p_X
        craft X:   inv -= ingredients(X) now,  inv[X] += count(X) at step t + craft_delay  (if held and stations)
        smelt:     likewise with 1 iron ore + 1 fuel, in a furnace

    An action whose requirements are not met does nothing (as in MineRL).
    Products due at this step arrive after the action.  Returns the next state
    and the items acquired for the first time in this step.

    Example:
        >>> cfg = CraftingConfig()
        >>> s, first = transition(cfg, initial_state(), action_names().index("gather:log"), 0.0)
        >>> s.inventory[INDEX["log"]], first
        (1, ('log',))
        >>> s, first = transition(cfg, s, action_names().index("craft:planks"), 0.0)
        >>> s.inventory[INDEX["log"]], s.inventory[INDEX["planks"]], first  # the planks are underway
        (0, 0, ())
        >>> s, first = transition(cfg, s, 0, 0.0)
        >>> s.inventory[INDEX["planks"]], first
        (4, ('planks',))
    """
    names = action_names(cfg.n_noops)
    if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or not 0 <= action < len(names):
        raise ValueError(f"invalid crafting action {action!r}: must be an integer in [0, {len(names) - 1}]")
    inv = list(state.inventory)
    pending = list(state.pending)
    made = _try_action(cfg, inv, names[action], draw)
    if made is not None:
        delay = cfg.craft_delay if not names[action].startswith("gather") else 0
        pending.append((state.t + delay, INDEX[made[0]], made[1]))
    arrived = [p for p in pending if p[0] <= state.t]
    for _, item, count in arrived:
        inv[item] += count
    held = {i for i, n in enumerate(inv) if n > 0}
    first = tuple(ITEMS[i] for i in sorted(held - state.ever))
    nxt = CraftingState(tuple(inv), tuple(p for p in pending if p[0] > state.t), state.t + 1, state.ever | held)
    return nxt, first


def encode(cfg: CraftingConfig, inventory: tuple[int, ...] | np.ndarray, random_bits: np.ndarray | None = None) -> np.ndarray:
    """``o_t = enc(inventory counts) ++ random_bits``, ``enc`` = identity or ``log(1 + c)`` by ``count_encoding``.

    Shape:
        Inputs: ``inventory`` ``(*batch, N_ITEMS)``; ``random_bits`` ``(*batch, n_random)``.
        Output: ``(*batch, n_features)`` float32.
    """
    inv = np.asarray(inventory, dtype=np.float32)
    if cfg.count_encoding == "log1p":
        inv = np.log1p(inv)
    if not cfg.n_random:
        return inv
    if random_bits is None or random_bits.shape[-1] != cfg.n_random:
        raise ValueError(f"encode needs random_bits with {cfg.n_random} features")
    return np.concatenate([inv, random_bits.astype(np.float32)], axis=-1)


# --------------------------------------------------------------------------
# gymnasium interface.


class CraftingEnv(gymnasium.Env):
    """The crafting chain as a ``gymnasium.Env`` (see the module docstring).

    ``info`` holds ``t``, the ``inventory`` as ``{item: count}`` of held items,
    and ``acquired``: the items first acquired during the step (MineRL's
    auxiliary reward events; never part of the observation).

    Shape:
        Observations: ``(n_features,)`` float32; actions: ``0 .. n_actions - 1``.

    Example:
        >>> env = CraftingEnv()
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, int(env.action_space.n)
        ((16,), 17)
        >>> while not info["acquired"]:  # a gather finds a log with probability p_log
        ...     obs, reward, terminated, truncated, info = env.step(action_names().index("gather:log"))
        >>> info["acquired"], info["inventory"], reward, terminated
        (('log',), {'log': 1}, 0.0, False)
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, config: CraftingConfig | None = None, render_mode: str | None = None, **params: Any):
        cfg = config or CraftingConfig()
        self.config = cfg = cfg.replace(**params) if params else cfg
        self.observation_space = gymnasium.spaces.Box(0.0, np.inf, shape=(cfg.n_features,), dtype=np.float32)
        self.action_space = gymnasium.spaces.Discrete(cfg.n_actions)
        self.render_mode = render_mode
        self.state = initial_state()

    def _observe(self, acquired: tuple[str, ...]) -> tuple[np.ndarray, dict[str, Any]]:
        bits = self.np_random.integers(0, 2, size=self.config.n_random)
        inv = self.state.inventory
        info = {"t": self.state.t, "inventory": {ITEMS[i]: n for i, n in enumerate(inv) if n}, "acquired": acquired}
        return encode(self.config, inv, bits), info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.state = initial_state()
        return self._observe(())

    def step(self, action):
        if self.state.done or self.state.t >= self.config.max_steps:
            raise RuntimeError("step() called after the episode ended; call reset()")
        self.state, acquired = transition(self.config, self.state, action, float(self.np_random.random()))
        terminated = self.state.done
        truncated = not terminated and self.state.t >= self.config.max_steps
        obs, info = self._observe(acquired)
        return obs, float(terminated), terminated, truncated, info

    def render(self):
        held = ", ".join(f"{ITEMS[i]}={n}" for i, n in enumerate(self.state.inventory) if n)
        return f"t={self.state.t} [{held}]"


#: The registered gymnasium ids.
ENV_IDS = ("crafting-diamond", "hrudder/crafting-diamond")


def register() -> None:
    """Register the environment with gymnasium as :data:`ENV_IDS`; ``gymnasium.make(ID, **overrides)`` builds one."""
    for env_id in ENV_IDS:
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="hrudder_core.envs.crafting:CraftingEnv")

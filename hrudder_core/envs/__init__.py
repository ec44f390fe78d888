"""Environments.  Importing this package registers the 16 key-chest versions
with gymnasium (``gymnasium.make("pomdp-k1-p0-r0")``, also as ``hrudder/NAME``),
and the crafting chain of ObtainDiamond (:mod:`hrudder_core.envs.crafting`) as
``crafting-diamond`` (also ``hrudder/crafting-diamond``).

Example:
    >>> import gymnasium
    >>> env = gymnasium.make("hrudder/pomdp-k1-p50-r0", n_positions=11, chest_pos=10, obs_encoding="onehot")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, env.unwrapped.config.horizon
    ((11,), 128)
"""

from hrudder_core.envs import crafting
from hrudder_core.envs.crafting import CraftingConfig, CraftingEnv
from hrudder_core.envs.keychest import (
    CALIBRATED_HORIZONS,
    HORIZONS,
    KEY_RULES,
    LEFT,
    N_ACTIONS,
    OBS_ENCODINGS,
    RECONSTRUCTION,
    RIGHT,
    VERSIONS,
    KeyChestConfig,
    KeyChestEnv,
    Reconstruction,
    encode,
    initial_state,
    make_config,
    parse_override,
    random_agent_success,
    register_versions,
    transition,
)

register_versions()
crafting.register()

__all__ = [
    "CraftingConfig",
    "CraftingEnv",
    "CALIBRATED_HORIZONS",
    "HORIZONS",
    "KEY_RULES",
    "LEFT",
    "N_ACTIONS",
    "OBS_ENCODINGS",
    "RECONSTRUCTION",
    "RIGHT",
    "VERSIONS",
    "KeyChestConfig",
    "KeyChestEnv",
    "Reconstruction",
    "encode",
    "initial_state",
    "make_config",
    "parse_override",
    "random_agent_success",
    "register_versions",
    "transition",
]

"""Environments.  Importing this package registers the 16 key-chest versions
with gymnasium (``gymnasium.make("pomdp-k1-p0-r0")``, also as ``hrudder/NAME``).

Example:
    >>> import gymnasium
    >>> env = gymnasium.make("hrudder/pomdp-k1-p50-r0", n_positions=11, chest_pos=10)
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, env.unwrapped.config.horizon
    ((11,), 64)
"""

from hrudder_core.envs.keychest import (
    HORIZONS,
    LEFT,
    N_ACTIONS,
    RIGHT,
    VERSIONS,
    KeyChestConfig,
    KeyChestEnv,
    encode,
    initial_state,
    make_config,
    parse_override,
    register_versions,
    transition,
)

register_versions()

__all__ = [
    "HORIZONS",
    "LEFT",
    "N_ACTIONS",
    "RIGHT",
    "VERSIONS",
    "KeyChestConfig",
    "KeyChestEnv",
    "encode",
    "initial_state",
    "make_config",
    "parse_override",
    "register_versions",
    "transition",
]

"""Environments.  Importing this package registers the 16 key-chest versions
with gymnasium (``gymnasium.make("pomdp-k1-p0-r0")``)."""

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

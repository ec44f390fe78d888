"""Online reward redistribution: one reward per arriving step, a bounded
memory that grows with every finished episode, background retraining and
state files.  No ROS here; :mod:`hrudder_ros.node` is a thin adapter.

This module is the wing's face: it only re-exports names, lazily (PEP 562),
so that ``import hrudder_core.online.episodes`` (the torch-free home of
:class:`InvalidInput`) does not import torch through the model code.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Public name -> the submodule that defines it.
_HOMES = {
    "EpisodeEnd": "episodes",
    "InvalidInput": "episodes",
    "OnlineConfig": "config",
    "OnlineRedistributor": "redistributor",
    "StepResult": "episodes",
    "online_parameters": "config",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str) -> Any:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{home}"), name)


def __dir__() -> list[str]:
    return sorted([*globals(), *_HOMES])

"""Online reward redistribution: one reward per arriving step, a bounded
memory that grows with every finished episode, background retraining and
state files.  No ROS here; :mod:`hrudder_ros.node` is a thin adapter.

This module is the wing's face: it only re-exports names.
"""

from hrudder_core.online.redistributor import (
    EpisodeEnd,
    InvalidInput,
    OnlineConfig,
    OnlineRedistributor,
    StepResult,
)

__all__ = ["EpisodeEnd", "InvalidInput", "OnlineConfig", "OnlineRedistributor", "StepResult"]

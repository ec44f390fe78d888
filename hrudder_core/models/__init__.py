"""Reward-redistribution models: eq. 1 memory, histories, Hopfield-RUDDER,
LSTM-RUDDER and their training, behind one registry of model families.

A *method* names a family and its variant (``hopfield:HISTORY:MAPPING``,
``lstm-rudder:HISTORY``, ``uniform:HISTORY``, each with an optional ``@LR``); see
:mod:`hrudder_core.models.registry`.  This module is the wing's face: it
only re-exports names.
"""

from hrudder_core.models.registry import (
    DEFAULT_HYPERPARAMETERS,
    REGISTRY,
    Family,
    HopfieldRedistributor,
    LSTMRedistributor,
    Method,
    Redistributor,
    UniformRedistributor,
    build_redistributor,
    family_of,
    fit_ensemble,
    format_lr,
    json_key,
    load_redistributor,
    make_redistributor,
    parse_method,
    resolve_configs,
)

__all__ = [
    "DEFAULT_HYPERPARAMETERS",
    "REGISTRY",
    "Family",
    "HopfieldRedistributor",
    "LSTMRedistributor",
    "Method",
    "Redistributor",
    "UniformRedistributor",
    "build_redistributor",
    "family_of",
    "fit_ensemble",
    "format_lr",
    "json_key",
    "load_redistributor",
    "make_redistributor",
    "parse_method",
    "resolve_configs",
]

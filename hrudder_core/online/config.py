"""The online redistributor's parameters, each declared once (torch-free).

Every field of :class:`OnlineConfig` carries its default, range or choices
and description in its dataclass metadata; :func:`online_parameters` returns
them as :class:`Parameter` rows, which the node's parameter table
(:mod:`hrudder_ros.node`) and the bag CLI's ``redistribute`` options are
generated from, and :meth:`OnlineConfig.__post_init__` validates every field
against its row.  Only the cross-checks between fields are written by hand.

A command line gets one option per row, e.g.::

    for p in online_parameters():
        parser.add_argument("--" + p.name.replace("_", "-"), type=p.type, default=p.default,
                            choices=p.choices or None, help=p.description)
    config = OnlineConfig.from_mapping({p.name: getattr(args, p.name) for p in online_parameters()})

(``action_slice`` wants its own parser for ``START,STOP``; :meth:`Parameter.check`
is what the configuration validates each value with.)

This module imports no torch (the bag CLI builds its parser from it; ``bag
info`` must start fast): the method grammar is looked up from
:mod:`hrudder_core.models.registry` only when a configuration is built.

Example:
    >>> [p.name for p in online_parameters()][:4]
    ['method', 'history', 'mapping', 'beta']
    >>> OnlineConfig.from_mapping({"method": "hopfield:max:none", "mapping": "linear"}).parsed_method.mapping
    'linear'
"""

from __future__ import annotations

import json
import numbers
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Mapping

#: Eviction policies of :class:`hrudder_core.online.store.EpisodeMemory`.
EVICTIONS = ("fifo", "balanced")
#: ``ĝ_{−1}``: ``zero`` = 0 (the first reward is ``ĝ_0``, the same as paying ``ĝ_{−1}`` back at step 0),
#: ``mean`` = the memory's mean return (the residual pays it back at the last step, to whatever state the
#: episode ends in).  ``zero`` is the default: on the selection seeds of ``bench/rl_speedup.py`` (README),
#: the only setting whose Q-learner was never slower than on the delayed reward.
G_FIRST = ("zero", "mean")
#: When to retrain besides every ``retrain_every`` episodes: ``every`` = only then,
#: ``new-best`` = also after an episode whose return beats every earlier one (e.g. the first success).
RETRAIN_TRIGGERS = ("every", "new-best")
#: A retrain starts from a ``fresh`` initialisation or from the current model (``warm``).
RETRAIN_INITS = ("fresh", "warm")


@dataclass(frozen=True)
class Parameter:
    """One online parameter: its name, Python type, default, range or choices, description.

    ``low``/``high`` bound numbers (inclusive); ``choices`` lists the allowed
    strings.  A tuple-typed parameter (``action_slice``) has neither.
    """

    name: str
    type: type
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()

    def check(self, value: Any) -> None:
        """Raise ``ValueError`` naming the parameter when ``value`` breaks its range or choices."""
        if self.type in (int, float) and (isinstance(value, bool) or not isinstance(value, numbers.Real)):
            raise ValueError(f"{self.name}={value!r} must be a number")
        if self.type is int and value != int(value):
            raise ValueError(f"{self.name}={value!r} must be an integer")
        if self.low is not None and not self.low <= value <= self.high:  # NaN fails too
            raise ValueError(f"{self.name}={value!r} must be in [{self.low:g}, {self.high:g}]")
        if self.choices and value not in self.choices:
            raise ValueError(f"{self.name}={value!r}: must be one of {', '.join(self.choices)}")


def _param(default: Any, description: str, low=None, high=None, choices: tuple[str, ...] = (), parameter=True):
    """A dataclass field whose metadata is its :class:`Parameter` row (``parameter=False``: a program flag)."""
    meta = {"description": description, "low": low, "high": high, "choices": choices, "parameter": parameter}
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class OnlineConfig:
    """Configuration of :class:`hrudder_core.online.OnlineRedistributor` (JSON-serialisable).

    Each field's default, range and description are in its metadata (see
    :func:`online_parameters`); ``background`` is a program flag, not a
    user parameter (the node always retrains in the background, the bag
    CLI and tests inline).
    """

    method: str = _param(
        "hopfield:reset-max:linear",
        "redistribution method: hopfield:HISTORY:MAPPING, lstm-rudder:HISTORY[@LR] or uniform:HISTORY (IRCR)",
    )
    history: str = _param(
        "", "overrides the method's HISTORY (none, max, sum, reset-max, lstm-full, lstm-sparse); '' keeps it"
    )
    mapping: str = _param("", "overrides the method's MAPPING (none, linear, mlp); '' keeps it")
    beta: float = _param(
        0.0, "inverse temperature of eq. 1 (Hopfield only; applies from the first step); 0 = the method's default",
        0.0, 1e6,
    )
    feature_dim: int = _param(
        0, "features K per step after [episode_id, step]; 0 = from the first message", 0, 1_000_000
    )
    max_feature_dim: int = _param(
        4096, "with feature_dim = 0: K is inferred only from a message of at most this many features", 1, 1_000_000
    )
    action_slice: tuple[int, ...] = _param(
        (), "[start, stop) of the action one-hot in the features, for ĝ_t(ā_t); unset = unknown (ĝ_t(ā_t) is NaN)"
    )
    n_actions: int = _param(
        0, "actions in the one-hot (stop - start); the counterfactual of a is (a + 1) mod n_actions; 0 = unknown",
        0, 1_000_000,
    )
    capacity: int = _param(100_000, "memory bound in stored patterns (steps)", 1, 1_000_000_000)
    eviction: str = _param(
        "balanced", "eviction policy when full: fifo or balanced (return-balanced)", choices=EVICTIONS
    )
    retrain_every: int = _param(
        0, "retrain after this many finished episodes; 0 = never (frozen)", 0, 1_000_000
    )
    train_updates: int = _param(0, "Adam updates per retrain; 0 = the method's default", 0, 1_000_000)
    g_first: str = _param(
        "zero", "ĝ₋₁ of r₀ = ĝ₀ − ĝ₋₁: zero (r₀ = ĝ₀) or mean (the memory's mean return, paid back by the residual)",
        choices=G_FIRST,
    )
    retrain_trigger: str = _param(
        "every", "every (each retrain_every episodes) or new-best (also after a return above all earlier ones)",
        choices=RETRAIN_TRIGGERS,
    )
    retrain_init: str = _param("fresh", "a retrain starts fresh or warm (from the current model)", choices=RETRAIN_INITS)
    episode_timeout_s: float = _param(
        60.0, "drop a buffered episode idle for this long (counted as dropped.timeout)", 0.001, 1e9
    )
    max_open_episodes: int = _param(
        10_000, "at most this many episodes open at once; a step starting one more is dropped.too_many_open",
        1, 10_000_000,
    )
    background: bool = _param(True, "retrain in a spawned process (True) or inline (deterministic)", parameter=False)
    seed: int = _param(0, "seed of model initialisation and retraining", 0, 2**62)

    def __post_init__(self) -> None:
        object.__setattr__(self, "action_slice", tuple(int(a) for a in self.action_slice))
        for p in online_parameters():
            p.check(getattr(self, p.name))
        object.__setattr__(self, "_method", self._resolve_method())
        self._check_action_slice()

    def _resolve_method(self):
        """``method`` with ``history``/``mapping`` put in, parsed (raises with the reason)."""
        # Imported here, not at the top: the registry brings torch, and the
        # parameter table must stay importable without it.
        from hrudder_core.models.registry import family_of, parse_method

        method = parse_method(self.method).with_variant(self.history, self.mapping)
        if self.beta > 0 and not family_of(method).has_beta:
            raise ValueError(f"beta={self.beta!r} does not apply to {method}: only Hopfield-RUDDER has an inverse temperature")
        return method

    def _check_action_slice(self) -> None:
        s, n = self.action_slice, self.n_actions
        if not s:
            if n != 0:
                raise ValueError(f"n_actions={n!r} needs an action_slice (or set n_actions to 0)")
            return
        if len(s) != 2 or not 0 <= s[0] < s[1]:
            raise ValueError(f"action_slice={list(s)!r} must be [start, stop) with 0 <= start < stop")
        if s[1] - s[0] != n or n < 2:
            raise ValueError(f"n_actions={n!r} must be >= 2 and equal the action_slice width {s[1] - s[0]}")
        if self.feature_dim and s[1] > self.feature_dim:
            raise ValueError(f"action_slice={list(s)!r} reaches past feature_dim={self.feature_dim}")

    @property
    def parsed_method(self):
        """The :class:`hrudder_core.models.registry.Method` to run: ``method`` with the overrides applied."""
        return self._method

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "OnlineConfig":
        """A configuration from ``{parameter name: value}`` (a node's parameters, a CLI's options);
        missing names take their defaults, unknown names raise ``ValueError``."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown online parameter(s) {unknown}; known: {', '.join(sorted(known))}")
        return cls(**values)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "OnlineConfig":
        return cls(**json.loads(text))


def online_parameters() -> tuple[Parameter, ...]:
    """The user parameters of :class:`OnlineConfig`, in declaration order, as :class:`Parameter` rows.

    The one table the node's ROS parameters and the bag CLI's options are generated from.
    """
    return tuple(
        Parameter(f.name, _TYPES[f.type], f.default, f.metadata["description"], f.metadata["low"],
                  f.metadata["high"], f.metadata["choices"])
        for f in fields(OnlineConfig)
        if f.metadata["parameter"]
    )


#: Field annotations (strings under ``from __future__ import annotations``) -> types.
_TYPES = {"str": str, "int": int, "float": float, "bool": bool, "tuple[int, ...]": tuple}

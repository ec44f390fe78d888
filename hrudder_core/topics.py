"""The topic table of shared/spec/ros.md: each topic's default name, message
type, QoS kind and packing, and the pure-numpy pack and unpack of each packing.

| topic (default) | type | numbers of ``data`` (``layout.dim`` labels) | QoS kind |
|---|---|---|---|
| ``state_action`` | ``Float64MultiArray`` | ``[episode_id, step, f_1 … f_K]`` (``meta`` 2, ``features`` K) | stream |
| ``episode_return`` | ``Float64MultiArray`` | ``[episode_id, return, length]`` (one dim ``episode_id,return,length``) | returns |
| ``redistributed_reward`` | ``Float32`` | ``r_t`` | stream |
| ``redistributed_reward/indexed`` | ``Float64MultiArray`` | ``[episode_id, step, r_t, ĝ_t, ĝ_t(ā_t)]`` (one dim ``episode_id,step,r_t,g_hat,g_hat_alt``) | stream |
| ``keychest/true_state`` | ``Float64MultiArray`` | ``[episode_id, step, pos, keys, opened]`` (one dim ``episode_id,step,pos,keys,opened``) | stream |
| ``keychest/config`` | ``String`` | the simulator's environment as JSON | returns |
| ``/diagnostics`` | ``DiagnosticArray`` | the node's counters | diagnostics |

QoS kinds: *stream* = reliable, keep-all; *returns* = also transient-local;
*diagnostics* = the ROS default (keep last 10).  Names are relative (but
``/diagnostics``) so that ``__ns`` remapping namespaces a whole setup.

This module is at the top of ``hrudder_core``, not in ``bags/``: the node's
step path packs and unpacks with it, and the step path never imports the
bag code.  It imports neither torch nor ROS (``bag info``/``to-dataset``
start in about a second); :mod:`hrudder_ros.packing` wraps these arrays in
``std_msgs`` messages.  Float64 keeps ids and steps exact up to 2^53.
Unpacking checks only the length; the meaning of the numbers is checked by
:mod:`hrudder_core.online`.

Example:
    >>> STATE_ACTION.under("robot1"), DIAGNOSTICS.under("robot1")
    ('/robot1/state_action', '/diagnostics')
    >>> packed = pack_state_action(7, 0, [0.5, 1.0])
    >>> packed.data.tolist(), packed.dims
    ([7.0, 0.0, 0.5, 1.0], (('meta', 2, 2), ('features', 2, 2)))
    >>> unpack_episode_return([7, 1.0])
    Traceback (most recent call last):
    ...
    hrudder_core.online.episodes.InvalidInput: episode_return with 2 numbers; needs [episode_id, return, length]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from hrudder_core.online.episodes import InvalidInput

FLOAT64_MULTIARRAY = "std_msgs/msg/Float64MultiArray"
FLOAT32 = "std_msgs/msg/Float32"
STRING = "std_msgs/msg/String"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
#: The QoS kinds of the table (profiles: :mod:`hrudder_ros.qos`, :mod:`hrudder_core.bags.qos`).
QOS_KINDS = ("stream", "returns", "diagnostics")


@dataclass(frozen=True)
class Topic:
    """One row of the topic table.

    Attributes:
        name: the default name, relative to the node's namespace (``/diagnostics``: absolute).
        type_name: the message type, ``pkg/msg/Type``.
        qos: the QoS kind, one of :data:`QOS_KINDS`.
        fields: what the numbers of a ``Float64MultiArray`` mean, in order (``f_1 … f_K``: a tail of any
            length); empty for the other types.
        layout: the ``layout.dim`` labels of the packing (empty: no layout).  A fixed-length packing is a 1-D
            array whose one dimension's label names its numbers in order (ASCII: ``g_hat`` for ĝ_t).
        description: what the topic carries.
    """

    name: str
    type_name: str
    qos: str
    fields: tuple[str, ...]
    layout: tuple[str, ...]
    description: str

    def __post_init__(self) -> None:
        if self.qos not in QOS_KINDS:
            raise ValueError(f"topic {self.name!r}: QoS kind {self.qos!r} is not one of {', '.join(QOS_KINDS)}")

    @property
    def packing(self) -> str:
        """The packing as the spec writes it, e.g. ``[episode_id, return, length]`` (else the description)."""
        return f"[{', '.join(self.fields)}]" if self.fields else self.description

    @property
    def size(self) -> int:
        """The number of numbers of a fixed-length packing."""
        return len(self.fields)

    def under(self, namespace: str) -> str:
        """The fully qualified name in ``namespace`` (``/`` or ``""``: the root)."""
        if self.name.startswith("/"):
            return self.name
        ns = namespace.strip("/")
        return f"/{ns}/{self.name}" if ns else f"/{self.name}"


STATE_ACTION = Topic("state_action", FLOAT64_MULTIARRAY, "stream", ("episode_id", "step", "f_1 … f_K"),
                     ("meta", "features"), "one step: its features o_t ++ one_hot(a_t)")
EPISODE_RETURN = Topic("episode_return", FLOAT64_MULTIARRAY, "returns", ("episode_id", "return", "length"),
                       ("episode_id,return,length",),
                       "an episode's return G and length T, once it ended")
REWARD = Topic("redistributed_reward", FLOAT32, "stream", (), (),
               "the redistributed reward r_t, one per received step, in order")
INDEXED = Topic("redistributed_reward/indexed", FLOAT64_MULTIARRAY, "stream",
                ("episode_id", "step", "r_t", "ĝ_t", "ĝ_t(ā_t)"), ("episode_id,step,r_t,g_hat,g_hat_alt",),
                "r_t with its predictions; at the episode end step = length carries the residual")
TRUE_STATE = Topic("keychest/true_state", FLOAT64_MULTIARRAY, "stream", ("episode_id", "step", "pos", "keys", "opened"),
                   ("episode_id,step,pos,keys,opened",), "the hidden key-chest state before step t (scoring and recording only)")
CONFIG = Topic("keychest/config", STRING, "returns", (), (),
               "the simulator's version, environment parameters and policy as JSON (once)")
DIAGNOSTICS = Topic("/diagnostics", DIAGNOSTIC_ARRAY, "diagnostics", (), (),
                    "the node's memory size, episodes, dropped input and latencies (1 Hz)")
#: Every topic of the table, in the spec's order.
TABLE = (STATE_ACTION, EPISODE_RETURN, REWARD, INDEXED, TRUE_STATE, CONFIG, DIAGNOSTICS)


class Packed(NamedTuple):
    """A ``Float64MultiArray``'s content: ``data`` ``(N,)`` float64 and the
    ``layout.dim`` entries ``(label, size, stride)``."""

    data: np.ndarray
    dims: tuple[tuple[str, int, int], ...] = ()


def _numbers(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


def _labelled(topic: Topic, values) -> Packed:
    """A fixed-length packing: ``values`` as a 1-D array, its one dimension labelled with the field names."""
    data = _numbers(values)
    return Packed(data, ((topic.layout[0], data.size, data.size),))


def _fixed(topic: Topic, data) -> np.ndarray:
    data = _numbers(data)
    if data.size != topic.size:
        raise InvalidInput("wrong_length", f"{topic.name} with {data.size} numbers; needs {topic.packing}")
    return data


def pack_state_action(episode_id: int, step: int, features) -> Packed:
    """``[episode_id, step, f_1 … f_K]`` with the layout ``meta`` (2), ``features`` (K).

    Shape:
        features: ``(K,)``; data: ``(2 + K,)`` float64.
    """
    features = _numbers(features)
    data = np.concatenate([[episode_id, step], features])
    return Packed(data, (("meta", 2, 2), ("features", features.size, features.size)))


def unpack_state_action(data) -> tuple[float, float, np.ndarray]:
    """``(episode_id, step, features)``; raises :class:`InvalidInput` (``wrong_length``) below 3 numbers.

    Shape:
        data: ``(2 + K,)``, K ≥ 1; features: ``(K,)`` float64.
    """
    data = _numbers(data)
    if data.size < 3:
        raise InvalidInput("wrong_length", f"state_action with {data.size} numbers; needs {STATE_ACTION.packing}")
    return data[0], data[1], data[2:]


def pack_episode_return(episode_id: int, ret: float, length: int) -> Packed:
    """``[episode_id, return, length]``, its layout labelled ``episode_id,return,length``."""
    return _labelled(EPISODE_RETURN, [episode_id, ret, length])


def unpack_episode_return(data) -> tuple[float, float, float]:
    """``(episode_id, return, length)``; raises :class:`InvalidInput` unless 3 numbers."""
    data = _fixed(EPISODE_RETURN, data)
    return data[0], data[1], data[2]


def pack_indexed(episode_id: int, step: int, reward: float, g_hat: float, g_hat_alt: float) -> Packed:
    """``[episode_id, step, r_t, ĝ_t, ĝ_t(ā_t)]`` (at an episode end ``[episode_id, T, residual, ĝ_{T−1}, ĝ_{−1}]``)."""
    return _labelled(INDEXED, [episode_id, step, reward, g_hat, g_hat_alt])


def unpack_indexed(data) -> np.ndarray:
    """The 5 numbers of :func:`pack_indexed`; raises :class:`InvalidInput` unless 5.

    Shape:
        data: ``(5,)`` float64.
    """
    return _fixed(INDEXED, data)


def pack_true_state(episode_id: int, step: int, pos: int, keys: int, opened: bool) -> Packed:
    """``[episode_id, step, pos, keys, opened]`` (``opened`` as 0.0 or 1.0)."""
    return _labelled(TRUE_STATE, [episode_id, step, pos, keys, float(opened)])


def unpack_true_state(data) -> np.ndarray:
    """The 5 numbers of :func:`pack_true_state`; raises :class:`InvalidInput` unless 5.

    Shape:
        data: ``(5,)`` float64.
    """
    return _fixed(TRUE_STATE, data)


#: The ``DiagnosticStatus.name`` of the releases before per-instance names (still in older recordings).
LEGACY_STATUS_PREFIX = "hrudder"


def redistributor_status(node: str) -> str:
    """The ``/diagnostics`` status name of the redistributor node ``node`` (its fully qualified name):
    one per instance, so that an aggregator keeps two namespaced or renamed instances apart.

    Example:
        >>> redistributor_status("/robot1/hrudder")
        '/robot1/hrudder: redistributor'
    """
    return f"{node}: redistributor"


def is_redistributor_status(name: str, namespace: str | None = None) -> bool:
    """Whether the status ``name`` is a redistributor's, of a node directly in ``namespace`` (None: any).

    Example:
        >>> [is_redistributor_status(n, "/robot1") for n in ("/robot1/hrudder: redistributor",
        ...                                                  "/robot2/hrudder: redistributor", "/hrudder: redistributor")]
        [True, False, False]
        >>> is_redistributor_status("hrudder: redistributor", "/robot1")  # a recording of an older release
        True
    """
    node, sep, role = name.rpartition(": ")
    if not sep or role != "redistributor" or not node.startswith("/"):
        return name.startswith(LEGACY_STATUS_PREFIX)
    return namespace is None or node.rsplit("/", 1)[0].strip("/") == namespace.strip("/")

"""Read a recorded key-chest run from an MCAP bag into per-episode arrays.

The bag holds the topics of ``shared/spec/ros.md`` as ``Float64MultiArray``
(read with :func:`hrudder_core.bags.mcap.read_messages`, CDR decoded by
:mod:`hrudder_core.bags.cdr`, no ROS needed):

| topic (matched by suffix) | data |
|---|---|
| ``state_action`` | ``[episode_id, step, o_t ++ one_hot(a_t)]`` |
| ``keychest/true_state`` | ``[episode_id, step, pos, keys, opened]`` |
| ``redistributed_reward/indexed`` | ``[episode_id, step, r_t, ĝ_t, ĝ_t(ā_t)]``; at the end ``step = length`` (residual) |
| ``diagnostics`` (optional) | ``DiagnosticArray``; the node's ``patterns_stored`` |

An episode counts once the redistributor has ended it (its end message on
the indexed topic), in the order of those end messages, as the simulator
scores them live.  Topic names may carry a namespace: a topic matches when
it equals the name or ends with ``/`` + name.  A file cut short (a recorder
killed) is read with ``recover=True`` up to its last complete record.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from hrudder_core.bags import cdr
from hrudder_core.bags.mcap import BagContents, BagMessage, read_messages
from hrudder_core.envs.keychest import N_ACTIONS, KeyChestConfig

STATE_ACTION = "state_action"
TRUE_STATE = "keychest/true_state"
INDEXED = "redistributed_reward/indexed"
DIAGNOSTICS = "diagnostics"
REQUIRED_TOPICS = (STATE_ACTION, TRUE_STATE, INDEXED)
FLOAT64_MULTIARRAY = "std_msgs/msg/Float64MultiArray"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"


@dataclass(frozen=True)
class RecordedRun:
    """The scored episodes of a run, in the order the redistributor ended them.

    Attributes:
        episode_ids: ``(E,)`` int64.
        actions: ``(E, T)`` int8; pos, keys: ``(E, T)`` int16; opened: ``(E, T)`` bool
            (the true state observed before step ``t``).
        g_hat, g_hat_alt, rewards: ``(E, T)`` float64, NaN where no indexed message arrived.
        memory_episodes, memory_patterns: ``(M,)`` the episodes ended so far and the node's
            ``patterns_stored`` at each diagnostics message (empty without diagnostics).
    """

    episode_ids: np.ndarray
    actions: np.ndarray
    pos: np.ndarray
    keys: np.ndarray
    opened: np.ndarray
    g_hat: np.ndarray
    g_hat_alt: np.ndarray
    rewards: np.ndarray
    memory_episodes: np.ndarray
    memory_patterns: np.ndarray

    def __len__(self) -> int:
        return int(self.episode_ids.size)


def topic_matches(topic: str, name: str, namespace: str | None = None) -> bool:
    """Whether a recorded ``topic`` is ``name`` (under ``namespace`` if given, else any)."""
    if namespace is not None:
        return topic.strip("/") == f"{namespace.strip('/')}/{name}".strip("/")
    return topic.strip("/") == name or topic.endswith("/" + name)


def _resolve_topics(topics: list[str], namespace: str | None) -> dict[str, str | None]:
    resolved: dict[str, str | None] = {}
    for name in (*REQUIRED_TOPICS, DIAGNOSTICS):
        hits = sorted(t for t in topics if topic_matches(t, name, namespace))
        if len(hits) > 1:
            raise ValueError(f"topic {name!r} is ambiguous in the bag: {hits}; choose one with a namespace")
        resolved[name] = hits[0] if hits else None
    missing = [name for name in REQUIRED_TOPICS if resolved[name] is None]
    if missing:
        where = f" under namespace {namespace!r}" if namespace is not None else ""
        raise ValueError(f"the bag lacks topic(s) {missing}{where}; it has {sorted(topics)}")
    return resolved


def _patterns_stored(msg: cdr.DiagnosticArray) -> float | None:
    for status in msg.status:
        if status.name.startswith("hrudder"):
            for key, value in status.values:
                if key == "patterns_stored":
                    return float(value)
    return None


def read_run(
    path: str | os.PathLike, cfg: KeyChestConfig, namespace: str | None = None, recover: bool = False
) -> RecordedRun:
    """The episodes of the run recorded in ``path`` for environment ``cfg``
    (its ``horizon`` and feature layout); raises ``ValueError`` naming a missing
    topic or a message that does not fit ``cfg``.  With ``recover`` a file cut
    short (a recorder killed) is read up to its last complete record."""
    from mcap.exceptions import McapError

    try:
        return _read_run(path, cfg, namespace, recover)
    except McapError as err:
        raise ValueError(f"{path}: not a readable MCAP file ({type(err).__name__}: {err})") from None


def _decoder(topic: str, type_name: str):
    if type_name == FLOAT64_MULTIARRAY:
        return lambda data: cdr.decode_float64_multiarray(data)[1]
    if type_name == DIAGNOSTIC_ARRAY:
        return cdr.decode_diagnostic_array
    raise ValueError(f"{topic}: messages of type {type_name!r}, expected {FLOAT64_MULTIARRAY} or {DIAGNOSTIC_ARRAY}")


def _read_run(path, cfg: KeyChestConfig, namespace: str | None, recover: bool) -> RecordedRun:
    horizon, k = cfg.horizon, cfg.pattern_dim
    actions: dict[int, np.ndarray] = {}
    states: dict[int, np.ndarray] = {}
    preds: dict[int, np.ndarray] = {}
    ended: list[tuple[int, int]] = []  # (log_time, episode_id)
    diagnostics: list[tuple[int, float]] = []

    def rows(store: dict[int, np.ndarray], eid: int, width: int, fill) -> np.ndarray:
        if eid not in store:
            store[eid] = np.full((horizon, width), fill, dtype=np.float64)
        return store[eid]

    # The topics are only all known once read (a file cut short has no summary):
    # keep the messages of every candidate topic, then resolve the names.
    contents = BagContents()
    candidates: dict[str, list[BagMessage]] = {}
    names = (*REQUIRED_TOPICS, DIAGNOSTICS)
    for m in read_messages(path, recover=recover, contents=contents):
        if m.topic not in candidates:
            if not any(topic_matches(m.topic, name, namespace) for name in names):
                continue
            candidates[m.topic] = []
        candidates[m.topic].append(m)
    if contents.truncated and not contents.definitions:
        raise ValueError(f"{path}: not a readable MCAP file (no complete chunk: {contents.error})")
    topic_of = _resolve_topics(sorted(contents.definitions), namespace)
    wanted = {t: name for name, t in topic_of.items() if t is not None}
    messages = sorted((m for t in wanted for m in candidates.get(t, ())), key=lambda m: m.log_time)
    decoders = {t: _decoder(t, contents.definitions[t].name) for t in wanted}
    for message in messages:
        name = wanted[message.topic]
        try:
            data = decoders[message.topic](message.data)
        except cdr.CdrError as err:
            raise ValueError(f"{message.topic}: message at log time {message.log_time}: {err}") from None
        if name == DIAGNOSTICS:
            patterns = _patterns_stored(data)
            if patterns is not None:
                diagnostics.append((message.log_time, patterns))
            continue
        if data.size < 2:
            raise ValueError(f"{message.topic}: message with {data.size} numbers at log time {message.log_time}")
        eid, step = int(data[0]), int(data[1])
        if name == INDEXED and step == horizon:
            ended.append((message.log_time, eid))
            continue
        if not 0 <= step < horizon:
            raise ValueError(
                f"{message.topic}: episode {eid} step {step} outside the horizon {horizon} of the given environment"
            )
        if name == STATE_ACTION:
            if data.size != 2 + k:
                raise ValueError(
                    f"{message.topic}: {data.size - 2} features per step, the given environment has {k} "
                    "(observation + action one-hot); wrong --env or --set?"
                )
            rows(actions, eid, 1, -1)[step, 0] = np.argmax(data[2 + cfg.n_features : 2 + cfg.n_features + N_ACTIONS])
        elif name == TRUE_STATE:
            rows(states, eid, 3, -1)[step] = data[2:5]
        else:
            rows(preds, eid, 3, np.nan)[step] = data[2:5]

    ended.sort()
    ids = [eid for _, eid in ended if eid in actions and eid in states]
    incomplete = [eid for eid in ids if (actions[eid] < 0).any() or (states[eid] < 0).any()]
    if incomplete:
        raise ValueError(f"episodes {incomplete[:10]} ended without every state_action / true_state step recorded")
    if not ids:
        raise ValueError(f"{path}: no episode with an end message on {topic_of[INDEXED]!r} and recorded steps")
    nan = np.full((horizon, 3), np.nan)
    pred = np.stack([preds.get(eid, nan) for eid in ids])
    state = np.stack([states[eid] for eid in ids])
    kept = set(ids)
    end_times = np.array([t for t, eid in ended if eid in kept], dtype=np.int64)
    diag_times = np.array([t for t, _ in diagnostics], dtype=np.int64)
    return RecordedRun(
        episode_ids=np.array(ids, dtype=np.int64),
        actions=np.stack([actions[eid][:, 0] for eid in ids]).astype(np.int8),
        pos=state[..., 0].astype(np.int16),
        keys=state[..., 1].astype(np.int16),
        opened=state[..., 2].astype(bool),
        rewards=pred[..., 0],
        g_hat=pred[..., 1],
        g_hat_alt=pred[..., 2],
        memory_episodes=np.searchsorted(end_times, diag_times, side="right").astype(np.int64),
        memory_patterns=np.array([p for _, p in diagnostics], dtype=np.float64),
    )

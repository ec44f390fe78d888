"""Recorded key-chest runs: the one reader of a run's topics from an MCAP
bag, and the scored episodes of a live run (:func:`read_run`, for ``plot curve``).

The bag holds topics of the table in :mod:`hrudder_core.topics` (read with
:func:`hrudder_core.bags.mcap.read_messages`, CDR decoded by
:mod:`hrudder_core.bags.cdr`, no ROS needed).  The one topic-matching rule
(:func:`topic_matches`), for ``to-dataset`` and ``redistribute`` (whose
``--namespace`` defaults to ``/``) as for ``plot curve`` (no default):

* with a namespace, a topic is the table's name under it, exactly
  (``/`` = the root: ``/state_action``, ``/keychest/true_state``);
* without one (``None``), a topic matches when it is the name or ends with
  ``/`` + name, so a run recorded under any single namespace is found; two
  matches are an error that asks for a namespace.

Names are matched without their leading ``/``, so ``/diagnostics`` is
looked for under the namespace too.  :func:`read_topics` reads the chosen
topics once, in log-time order, and names each message by its table entry;
``to-dataset`` (:mod:`hrudder_core.bags.convert`) and :func:`read_run`
differ only in what they do with bad messages (count and exclude, or refuse).

:func:`read_run`'s episodes: an episode counts once the redistributor has
ended it (its end message on the indexed topic), in the order of those end
messages, as the simulator scores them live.  A file cut short (a recorder
killed) is read with ``recover=True`` up to its last complete record.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np

from hrudder_core import topics
from hrudder_core.bags import cdr
from hrudder_core.bags.mcap import BagContents, read_messages
from hrudder_core.envs.keychest import N_ACTIONS, KeyChestConfig
from hrudder_core.topics import Topic

#: What :func:`read_run` reads; the first three must be in the bag.
RUN_TOPICS = (topics.STATE_ACTION, topics.TRUE_STATE, topics.INDEXED, topics.DIAGNOSTICS)
REQUIRED_TOPICS = RUN_TOPICS[:3]
_DECODERS = {
    topics.FLOAT64_MULTIARRAY: lambda data: cdr.decode_float64_multiarray(data)[1],
    topics.FLOAT32: cdr.decode_float32,
    topics.STRING: cdr.decode_string,
    topics.DIAGNOSTIC_ARRAY: cdr.decode_diagnostic_array,
}


class RecordedMessage(NamedTuple):
    """One message of a run: the table ``entry`` it was read as, its recorded ``topic``, log time and CDR bytes."""

    entry: Topic
    topic: str
    log_time: int
    data: bytes

    def decode(self):
        """The content, by the entry's type: ``(N,)`` float64 numbers, a float, a string or a ``DiagnosticArray``;
        raises :class:`hrudder_core.bags.cdr.CdrError`."""
        return _DECODERS[self.entry.type_name](self.data)


def topic_matches(topic: str, name: str, namespace: str | None = None) -> bool:
    """Whether a recorded ``topic`` is ``name`` (under ``namespace`` if given, else any); see the module docstring."""
    name = name.strip("/")
    if namespace is not None:
        return topic.strip("/") == f"{namespace.strip('/')}/{name}".strip("/")
    return topic.strip("/") == name or topic.endswith("/" + name)


def resolve_topics(recorded: Sequence[str], entries: Sequence[Topic], namespace: str | None) -> dict[Topic, str | None]:
    """The recorded topic of each entry (None if absent); raises ``ValueError`` when one is ambiguous."""
    resolved: dict[Topic, str | None] = {}
    for entry in entries:
        hits = sorted(t for t in recorded if topic_matches(t, entry.name, namespace))
        if len(hits) > 1:
            raise ValueError(f"topic {entry.name!r} is ambiguous in the bag: {hits}; choose one with a namespace")
        resolved[entry] = hits[0] if hits else None
    return resolved


def read_topics(
    path: str | os.PathLike,
    entries: Sequence[Topic],
    namespace: str | None = None,
    recover: bool = False,
    contents: BagContents | None = None,
) -> tuple[dict[Topic, str | None], list[RecordedMessage]]:
    """The recorded topic of each of ``entries`` and their messages in log-time order.

    Raises ``ValueError`` for a file that is not MCAP (or, with ``recover``, has
    no complete chunk), an ambiguous topic, or a topic of another type than the table's.
    """
    from mcap.exceptions import McapError

    contents = contents if contents is not None else BagContents()
    entry_of: dict[str, Topic | None] = {}

    def candidate(topic: str) -> bool:  # asked once per channel
        entry_of[topic] = next((e for e in entries if topic_matches(topic, e.name, namespace)), None)
        return entry_of[topic] is not None

    try:
        messages = [RecordedMessage(entry_of[m.topic], m.topic, m.log_time, m.data)
                    for m in read_messages(path, candidate, recover=recover, contents=contents)]
    except McapError as err:
        raise ValueError(f"{path}: not a readable MCAP file ({type(err).__name__}: {err})") from None
    if contents.truncated and not contents.definitions:
        raise ValueError(f"{path}: not a readable MCAP file (no complete chunk: {contents.error})")
    # A file cut short has no summary: its topics are only all known once read, so resolve them now.
    resolved = resolve_topics(sorted(contents.definitions), entries, namespace)
    for entry, topic in resolved.items():
        recorded = contents.definitions[topic].name if topic is not None else entry.type_name
        if recorded != entry.type_name:
            raise ValueError(f"{topic}: messages of type {recorded!r}, expected {entry.type_name}")
    if recover:  # read in file order (a complete file is read in log-time order already)
        messages.sort(key=lambda m: m.log_time)  # stable: file order among equal times
    return resolved, messages


# ---------------------------------------------------------------------- the scored episodes of a live run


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


def read_run(
    path: str | os.PathLike, cfg: KeyChestConfig, namespace: str | None = None, recover: bool = False
) -> RecordedRun:
    """The episodes of the run recorded in ``path`` for environment ``cfg``
    (its ``horizon`` and feature layout); raises ``ValueError`` naming a missing
    topic or a message that does not fit ``cfg``.  With ``recover`` a file cut
    short (a recorder killed) is read up to its last complete record."""
    contents = BagContents()
    resolved, messages = read_topics(path, RUN_TOPICS, namespace, recover, contents)
    missing = [entry.name for entry in REQUIRED_TOPICS if resolved[entry] is None]
    if missing:
        where = f" under namespace {namespace!r}" if namespace is not None else ""
        raise ValueError(f"the bag lacks topic(s) {missing}{where}; it has {sorted(contents.definitions)}")
    run = _RunBuilder(cfg)
    for message in messages:
        try:
            data = message.decode()
        except cdr.CdrError as err:
            raise ValueError(f"{message.topic}: message at log time {message.log_time}: {err}") from None
        run.add(message, data)
    return run.build(path, resolved[topics.INDEXED])


def _patterns_stored(msg: cdr.DiagnosticArray) -> float | None:
    for status in msg.status:
        if topics.is_redistributor_status(status.name):
            for key, value in status.values:
                if key == "patterns_stored":
                    return float(value)
    return None


@dataclass
class _RunBuilder:
    """Per-episode rows of a run as its messages arrive (see :func:`read_run`)."""

    cfg: KeyChestConfig
    actions: dict[int, np.ndarray] = field(default_factory=dict)  # (T, 1), -1 = not seen
    states: dict[int, np.ndarray] = field(default_factory=dict)  # (T, 3)
    preds: dict[int, np.ndarray] = field(default_factory=dict)  # (T, 3), NaN = not seen
    ended: list[tuple[int, int]] = field(default_factory=list)  # (log_time, episode_id)
    diagnostics: list[tuple[int, float]] = field(default_factory=list)  # (log_time, patterns_stored)

    def _rows(self, store: dict[int, np.ndarray], eid: int, width: int, fill) -> np.ndarray:
        if eid not in store:
            store[eid] = np.full((self.cfg.horizon, width), fill, dtype=np.float64)
        return store[eid]

    def add(self, message: RecordedMessage, data) -> None:
        horizon, entry = self.cfg.horizon, message.entry
        if entry is topics.DIAGNOSTICS:
            patterns = _patterns_stored(data)
            if patterns is not None:
                self.diagnostics.append((message.log_time, patterns))
            return
        if data.size < 2:
            raise ValueError(f"{message.topic}: message with {data.size} numbers at log time {message.log_time}")
        eid, step = int(data[0]), int(data[1])
        if entry is topics.INDEXED and step == horizon:
            self.ended.append((message.log_time, eid))
            return
        if not 0 <= step < horizon:
            raise ValueError(
                f"{message.topic}: episode {eid} step {step} outside the horizon {horizon} of the given environment"
            )
        if entry is topics.STATE_ACTION:
            k, n = self.cfg.pattern_dim, self.cfg.n_features
            if data.size != 2 + k:
                raise ValueError(
                    f"{message.topic}: {data.size - 2} features per step, the given environment has {k} "
                    "(observation + action one-hot); wrong --env or --set?"
                )
            self._rows(self.actions, eid, 1, -1)[step, 0] = np.argmax(data[2 + n : 2 + n + N_ACTIONS])
        elif entry is topics.TRUE_STATE:
            self._rows(self.states, eid, 3, -1)[step] = data[2:5]
        else:
            self._rows(self.preds, eid, 3, np.nan)[step] = data[2:5]

    def build(self, path, indexed_topic: str) -> RecordedRun:
        self.ended.sort()
        ids = [eid for _, eid in self.ended if eid in self.actions and eid in self.states]
        incomplete = [eid for eid in ids if (self.actions[eid] < 0).any() or (self.states[eid] < 0).any()]
        if incomplete:
            raise ValueError(f"episodes {incomplete[:10]} ended without every state_action / true_state step recorded")
        if not ids:
            raise ValueError(f"{path}: no episode with an end message on {indexed_topic!r} and recorded steps")
        nan = np.full((self.cfg.horizon, 3), np.nan)
        pred = np.stack([self.preds.get(eid, nan) for eid in ids])
        state = np.stack([self.states[eid] for eid in ids])
        kept = set(ids)
        end_times = np.array([t for t, eid in self.ended if eid in kept], dtype=np.int64)
        diag_times = np.array([t for t, _ in self.diagnostics], dtype=np.int64)
        return RecordedRun(
            episode_ids=np.array(ids, dtype=np.int64),
            actions=np.stack([self.actions[eid][:, 0] for eid in ids]).astype(np.int8),
            pos=state[..., 0].astype(np.int16),
            keys=state[..., 1].astype(np.int16),
            opened=state[..., 2].astype(bool),
            rewards=pred[..., 0],
            g_hat=pred[..., 1],
            g_hat_alt=pred[..., 2],
            memory_episodes=np.searchsorted(end_times, diag_times, side="right").astype(np.int64),
            memory_patterns=np.array([p for _, p in self.diagnostics], dtype=np.float64),
        )

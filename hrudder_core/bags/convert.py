"""A recorded key-chest run as the episode data set of evaluation spec §2,
and back (``python -m hrudder_core.bag to-dataset``).

:func:`to_dataset` pairs ``state_action`` ``[episode_id, step, o_t ++
one_hot(a_t)]`` with ``keychest/true_state`` ``[episode_id, step, pos, keys,
opened]`` and ``episode_return`` ``[episode_id, G, T]`` into
:class:`hrudder_core.datasets.Episodes` (``(E, T, ·)``; the action one-hot is
the last ``N_ACTIONS`` features, as the simulator packs it), reading the bag
with :func:`hrudder_core.bags.recorded_run.read_topics` (its topic rule; the
default namespace ``/`` means the exact names at the root).  Episodes that
cannot be used are reported with their ids, by reason, and left out: no
return, no or missing steps, steps without a true state, a length other than
the data set's, a bad action one-hot.  :func:`save_dataset` writes the
arrays of ``Episodes.save`` plus ``episode_ids`` (E,) and ``config`` (0-d
JSON string): the simulator's ``keychest/config`` message (version,
environment parameters, policy) when the bag holds one, else ``{}``.

:func:`write_episodes` is the inverse: a bag of a data set, as the simulator
and the recorder would make it, without ROS (tests and benchmarks).
"""

from __future__ import annotations

import json
import os
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import numpy as np

from hrudder_core import topics
from hrudder_core.bags import cdr, msgdefs, qos
from hrudder_core.bags.mcap import BagContents, BagWriter
from hrudder_core.bags.recorded_run import RecordedMessage, read_topics
from hrudder_core.datasets import Episodes
from hrudder_core.envs.keychest import N_ACTIONS
from hrudder_core.online.episodes import InvalidInput

DATASET_TOPICS = (topics.STATE_ACTION, topics.TRUE_STATE, topics.EPISODE_RETURN, topics.CONFIG)


@dataclass
class DatasetReport:
    """Which episodes were left out, and why (reason -> episode ids)."""

    kept: int = 0
    excluded: dict[str, list[int]] = field(default_factory=lambda: defaultdict(list))
    bad_messages: Counter = field(default_factory=Counter)

    def lines(self) -> list[str]:
        out = [f"kept {self.kept} episodes"]
        for reason, ids in sorted(self.excluded.items()):
            shown = ", ".join(map(str, ids[:20])) + (" …" if len(ids) > 20 else "")
            out.append(f"excluded {len(ids)} episodes ({reason}): {shown}")
        for reason, n in sorted(self.bad_messages.items()):
            out.append(f"ignored {n} messages ({reason})")
        return out


def _ids(values: np.ndarray) -> tuple[int, ...] | None:
    """The leading integer fields of a message, or None if they are not non-negative integers."""
    out = []
    for v in values.tolist():  # plain floats: numpy reductions cost more than they save on 2 numbers
        if not (v >= 0 and v.is_integer()):  # NaN fails the comparison, inf fails is_integer
            return None
        out.append(int(v))
    return tuple(out)


@dataclass
class _Collected:
    """The messages of a run by episode, as they arrive; bad ones counted in ``report``."""

    report: DatasetReport = field(default_factory=DatasetReport)
    steps: dict[int, dict[int, np.ndarray]] = field(default_factory=lambda: defaultdict(dict))
    states: dict[int, dict[int, tuple[int, int, int]]] = field(default_factory=lambda: defaultdict(dict))
    returns: dict[int, tuple[float, int]] = field(default_factory=dict)
    duplicates: set[int] = field(default_factory=set)
    config: dict = field(default_factory=dict)

    def add(self, msg: RecordedMessage) -> None:
        try:
            data = msg.decode()
            if msg.entry is topics.CONFIG:
                self.config = json.loads(data)
                return
        except (ValueError, json.JSONDecodeError) as err:
            self.report.bad_messages[f"{msg.topic}: undecodable ({err})"] += 1
            return
        if msg.entry is topics.EPISODE_RETURN:
            self._add_return(msg.topic, data)
            return
        key = _ids(data[:2]) if data.size >= 3 else None
        if key is None:
            self.report.bad_messages[f"{msg.topic}: no [episode_id, step, ...]"] += 1
            return
        eid, t = key
        table = self.steps if msg.entry is topics.STATE_ACTION else self.states
        if t in table[eid]:
            self.duplicates.add(eid)
        if msg.entry is topics.STATE_ACTION:
            self.steps[eid][t] = data[2:]
            return
        try:
            self.states[eid][t] = tuple(int(v) for v in topics.unpack_true_state(data)[2:].tolist())
        except InvalidInput:
            self.report.bad_messages[f"{msg.topic}: not {topics.TRUE_STATE.packing}"] += 1

    def _add_return(self, topic: str, data: np.ndarray) -> None:
        key = _ids(data[:1]) if data.size == topics.EPISODE_RETURN.size else None
        if key is None or not np.isfinite(data[1]) or _ids(data[2:]) is None:
            self.report.bad_messages[f"{topic}: not {topics.EPISODE_RETURN.packing}"] += 1
            return
        if key[0] in self.returns:
            self.duplicates.add(key[0])
        self.returns[key[0]] = (float(data[1]), int(data[2]))

    def complete(self) -> list[int]:
        """The episodes with a return and every step and true state up to its length; the others excluded."""
        excluded, out = self.report.excluded, []
        for eid in sorted(set(self.steps) | set(self.states) | set(self.returns)):
            length = self.returns[eid][1] if eid in self.returns else 0
            if eid in self.duplicates:
                excluded["duplicate message"].append(eid)
            elif eid not in self.returns:
                excluded["no episode_return"].append(eid)
            elif not self.steps.get(eid):
                excluded["no state_action"].append(eid)
            elif sorted(self.steps[eid]) != list(range(length)):
                excluded["steps missing or beyond the returned length"].append(eid)
            elif sorted(self.states.get(eid, {})) != list(range(length)):
                excluded["true_state missing for some steps"].append(eid)
            else:
                out.append(eid)
        return out

    def usable(self, candidates: list[int]) -> list[tuple[int, np.ndarray]]:
        """``(episode_id, u)`` of the candidates of the most common length and width with a one-hot action."""
        horizon = Counter(self.returns[e][1] for e in candidates).most_common(1)[0][0]
        width = Counter(self.steps[e][0].size for e in candidates).most_common(1)[0][0]
        excluded, kept = self.report.excluded, []
        for eid in candidates:
            steps = self.steps[eid]
            u = np.stack([steps[t] for t in range(self.returns[eid][1])]) if self.returns[eid][1] == horizon else None
            if u is None:
                excluded[f"length other than the data set's {horizon}"].append(eid)
            elif any(steps[t].size != width for t in range(horizon)) or width <= N_ACTIONS:
                excluded[f"feature count other than {width}"].append(eid)
            elif not (np.all(np.isin(u[:, -N_ACTIONS:], (0.0, 1.0))) and np.all(u[:, -N_ACTIONS:].sum(1) == 1)):
                excluded["action features not one-hot"].append(eid)
            else:
                kept.append((eid, u))
        return kept


def to_dataset(
    path: str | os.PathLike, namespace: str | None = "/", recover: bool = False
) -> tuple[Episodes, np.ndarray, dict, DatasetReport]:
    """``(episodes, episode_ids, config, report)`` of the key-chest run recorded in ``path``
    (topics under ``namespace``; None: any, by suffix).

    Raises ``ValueError`` when no episode at all can be used.

    Shape:
        episodes: ``(E, T, ·)`` (:class:`hrudder_core.datasets.Episodes`); episode_ids: ``(E,)`` int64.
    """
    contents = BagContents()
    resolved, messages = read_topics(path, DATASET_TOPICS, namespace, recover, contents)
    collected = _Collected()
    for msg in messages:
        collected.add(msg)
    if contents.truncated:
        print(f"{path}: cut short, read up to the last complete chunk ({contents.error})", file=sys.stderr)
    report = collected.report
    candidates = collected.complete()
    if not candidates:
        names = ", ".join(resolved[e] or e.under(namespace or "/") for e in DATASET_TOPICS[:3])
        raise ValueError(f"{path}: no complete episode on {names}")
    kept = collected.usable(candidates)
    if not kept:
        raise ValueError(f"{path}: no usable episode ({'; '.join(report.lines()[1:])})")
    report.kept = len(kept)
    u = np.stack([k[1] for k in kept])
    horizon = u.shape[1]
    hidden = np.array([[collected.states[eid][t] for t in range(horizon)] for eid, _ in kept], dtype=np.int64)
    episodes = Episodes(
        obs=u[..., :-N_ACTIONS].astype(np.float32),
        actions=np.argmax(u[..., -N_ACTIONS:], -1).astype(np.int8),
        pos=hidden[..., 0].astype(np.int16),
        keys=hidden[..., 1].astype(np.int16),
        opened=hidden[..., 2].astype(bool),
        returns=np.array([collected.returns[eid][0] for eid, _ in kept], np.float32),
    )
    return episodes, np.array([eid for eid, _ in kept], np.int64), collected.config, report


def save_dataset(path, episodes: Episodes, episode_ids: np.ndarray, config: dict) -> None:
    """``Episodes.save``'s arrays plus ``episode_ids`` and ``config`` (0-d JSON string), no pickles."""
    np.savez_compressed(path, **episodes.arrays(), episode_ids=episode_ids, config=np.array(json.dumps(config, sort_keys=True)))


def load_dataset_config(path) -> dict:
    """The ``config`` of a data set written by :func:`save_dataset` (``{}`` if it has none)."""
    with np.load(path, allow_pickle=False) as data:
        return json.loads(str(data["config"])) if "config" in data.files else {}


def write_episodes(path, episodes: Episodes, config: dict, skip=(), no_return=(), chunk_size: int = 1 << 20) -> None:
    """A recording of ``episodes`` as the simulator and the recorder would make it,
    without ROS (tests and benchmarks): ``keychest/config`` (``config``), then per
    step ``keychest/true_state`` and ``state_action``, then ``episode_return``;
    ``skip`` = ``(episode, step)`` pairs and ``no_return`` = episodes to leave out,
    to make holes.  Log times are 1 µs apart from 1 s after the epoch.

    Shape:
        episodes: ``(E, T, ·)``; the features written are ``o_t ++ one_hot(a_t)``, ``(E, T, F + N_ACTIONS)``.
    """
    u = np.concatenate([episodes.obs, np.eye(N_ACTIONS)[episodes.actions]], -1).astype(np.float64)
    entries = (topics.CONFIG, topics.TRUE_STATE, topics.STATE_ACTION, topics.EPISODE_RETURN)
    config_topic, true_topic, sa_topic, ret_topic = (entry.under("/") for entry in entries)
    t_ns = 1_000_000_000
    with BagWriter(path, chunk_size=chunk_size) as w:
        for entry in entries:
            w.add_topic(entry.under("/"), msgdefs.load(entry.type_name), [qos.offered(entry)])
        w.write(config_topic, cdr.encode_string(json.dumps(config, sort_keys=True)), t_ns)
        for e in range(len(episodes)):
            for t in range(episodes.horizon):
                t_ns += 1000
                if (e, t) in skip:
                    continue
                state = topics.pack_true_state(e, t, episodes.pos[e, t], episodes.keys[e, t], episodes.opened[e, t])
                w.write(true_topic, cdr.encode_float64_multiarray(*state), t_ns, t_ns - 10)
                w.write(sa_topic, cdr.encode_float64_multiarray(*topics.pack_state_action(e, t, u[e, t])), t_ns + 1, t_ns - 9)
            if e not in no_return:
                t_ns += 1000
                packed = topics.pack_episode_return(e, episodes.returns[e], episodes.horizon)
                w.write(ret_topic, cdr.encode_float64_multiarray(*packed), t_ns)

"""Offline redistribution of a recorded run (``python -m hrudder_core.bag redistribute``).

:func:`redistribute` replays the bag's ``state_action`` and
``episode_return`` messages, in log-time order, through the
:class:`~hrudder_core.online.OnlineRedistributor` the node runs and writes a
copy of every input message plus ``redistributed_reward`` (``Float32``) and
``redistributed_reward/indexed`` (``[episode_id, step, r_t, ĝ_t,
ĝ_t(ā_t)]``, and ``[episode_id, T, residual, ĝ_{T−1}, ĝ_{−1}]`` at each
episode end) at the log time of the message that caused them, packed by
:mod:`hrudder_core.topics`.  Recorded topics of those names are replaced.
Bad input is counted by reason and dropped, as the node does.

torch comes with the redistributor: only this module of ``bags`` imports it,
and only when called (``bag info`` and ``to-dataset`` start 3 s sooner).
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

from hrudder_core import topics
from hrudder_core.bags import cdr, msgdefs
from hrudder_core.bags.mcap import BagMessage, BagWriter, read_messages, scan
from hrudder_core.online.episodes import InvalidInput

if TYPE_CHECKING:
    from hrudder_core.online import OnlineRedistributor

@dataclass
class RedistributeReport:
    """Rewards written, episode ends written, input dropped by reason, recorded topics replaced."""

    steps: int = 0
    episodes: int = 0
    dropped: Counter = field(default_factory=Counter)
    replaced: list[str] = field(default_factory=list)


@dataclass
class _Redistribution:
    """The redistributor between one bag's input messages and the writer of the copy."""

    core: "OnlineRedistributor"
    writer: BagWriter
    reward_topic: str
    indexed_topic: str
    report: RedistributeReport

    def _indexed(self, values: topics.Packed, log_time: int) -> None:
        self.writer.write(self.indexed_topic, cdr.encode_float64_multiarray(*values), log_time)

    def step(self, msg: BagMessage, now: float) -> None:
        eid, step, features = topics.unpack_state_action(cdr.decode_float64_multiarray(msg.data)[1])
        r = self.core.step(eid, step, features, now=now)
        self.writer.write(self.reward_topic, cdr.encode_float32(r.reward), msg.log_time)
        self._indexed(topics.pack_indexed(int(eid), int(step), r.reward, r.g_hat, r.g_hat_alt), msg.log_time)
        self.report.steps += 1

    def end(self, msg: BagMessage, now: float) -> None:
        self.core.end_episode(*topics.unpack_episode_return(cdr.decode_float64_multiarray(msg.data)[1]), now=now)

    def emit_ends(self, log_time: int) -> None:
        for end in self.core.pop_completed():
            self._indexed(topics.pack_indexed(end.episode_id, end.length, end.residual, end.g_last, end.g_first),
                          log_time)
            self.report.episodes += 1


def redistribute(
    path: str | os.PathLike,
    out: str | os.PathLike,
    core: "OnlineRedistributor",
    namespace: str = "/",
    recover: bool = False,
    chunk_size: int = 1024 * 1024,
    compression: str = "zstd",
) -> RedistributeReport:
    """Copy ``path`` to ``out`` with the rewards ``core`` gives its steps (topics
    under ``namespace``, exactly; see the module docstring)."""
    if Path(path).resolve() == Path(out).resolve():
        raise ValueError(f"--out {out} must differ from the input bag")
    sa_topic, ret_topic, reward_topic, indexed_topic = (
        entry.under(namespace) for entry in (topics.STATE_ACTION, topics.EPISODE_RETURN, topics.REWARD, topics.INDEXED))
    contents = scan(path, recover=recover)
    if sa_topic not in contents.definitions:
        raise ValueError(f"{path}: no {sa_topic} topic (topics: {', '.join(contents.definitions) or 'none'})")
    report = RedistributeReport(replaced=[t for t in (reward_topic, indexed_topic) if t in contents.definitions])
    with BagWriter(out, chunk_size=chunk_size, compression=compression) as writer:
        for topic, definition in contents.definitions.items():
            if topic not in report.replaced:
                writer.add_topic(topic, definition, contents.qos[topic])
        float32 = next((d for d in contents.definitions.values() if d.name == topics.FLOAT32), None)
        writer.add_topic(reward_topic, float32 or msgdefs.load(topics.FLOAT32))
        writer.add_topic(indexed_topic, contents.definitions[sa_topic])
        run = _Redistribution(core, writer, reward_topic, indexed_topic, report)
        handlers = {sa_topic: run.step, ret_topic: run.end}
        for msg in read_messages(path, recover=recover):
            if msg.topic in report.replaced:
                continue
            writer.write(msg.topic, msg.data, msg.log_time, msg.publish_time)
            handle = handlers.get(msg.topic)
            if handle is None:
                continue
            now = msg.log_time * 1e-9
            for err in core.expire(now):  # the configuration's episode_timeout_s, as in the node
                report.dropped[err.reason] += 1
            try:
                handle(msg, now)
            except InvalidInput as err:
                report.dropped[err.reason] += 1
            except cdr.CdrError:
                report.dropped["undecodable"] += 1
            run.emit_ends(msg.log_time)
    return report


def load_core(model: str, options: Mapping[str, Any]) -> "OnlineRedistributor":
    """The redistributor the node would build from ``checkpoint:=model`` and the online
    parameters ``options`` (``method`` '' = the checkpoint's), retraining inline."""
    from hrudder_core.online import OnlineConfig, OnlineRedistributor, checkpoint

    ckpt = checkpoint.load(model)
    values = {**options, "method": options.get("method") or ckpt.method}
    config = OnlineConfig.from_mapping({**values, "background": False})  # offline: retrain inline, deterministically
    return OnlineRedistributor(config, ckpt)

"""Recorded runs offline, without ROS: ``python -m hrudder_core.bag COMMAND``.

    python -m hrudder_core.bag info RUN.mcap
    python -m hrudder_core.bag to-dataset RUN.mcap --out episodes.npz
    python -m hrudder_core.bag redistribute RUN.mcap --model model.safetensors --out OUT.mcap \\
        --action-slice 9,11 --n-actions 2

``to-dataset`` pairs ``state_action`` ``[episode_id, step, o_t ++ one_hot(a_t)]``
with ``keychest/true_state`` ``[episode_id, step, pos, keys, opened]`` and
``episode_return`` ``[episode_id, G, T]`` into the episode data set of
evaluation spec §2 (:class:`hrudder_core.datasets.Episodes`, ``(E, T, ·)``;
the action one-hot is the last ``N_ACTIONS`` features, as the simulator
packs it).  Episodes that cannot be used are reported on stderr with their
ids, by reason, and left out: no return, no or missing steps, steps without
a true state, a length other than the data set's, a bad action one-hot.  The
``.npz`` holds the arrays of ``Episodes.save`` plus ``episode_ids`` (E,) and
``config`` (0-d JSON string): the simulator's ``keychest/config`` message
(version, environment parameters, policy) when the bag holds one, else
``{}``.

``redistribute`` replays the bag's ``state_action`` and ``episode_return``
messages, in log-time order, through the :class:`OnlineRedistributor` the
node runs (same configuration: the options mirror the node's parameters
and defaults, except that the method defaults to the checkpoint's and the
model is frozen unless ``--retrain-every`` is given, then retrained inline)
and writes a copy of every input message plus ``redistributed_reward``
(``Float32``) and ``redistributed_reward/indexed`` (``[episode_id, step,
r_t, ĝ_t, ĝ_t(ā_t)]``, and ``[episode_id, T, residual, ĝ_{T−1}, ĝ_{−1}]``
at each episode end) at the log time of the message that caused them.
Recorded topics of those names are replaced.  Bad input is counted by
reason and dropped, as the node does.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hrudder_core.bags import cdr, msgdefs
from hrudder_core.bags.mcap import RETURNS_QOS, BagContents, BagWriter, read_messages, scan
from hrudder_core.datasets import Episodes
from hrudder_core.envs.keychest import N_ACTIONS

if TYPE_CHECKING:  # torch comes with these: only redistribute imports them (info and to-dataset start 3 s sooner)
    from hrudder_core.online import OnlineRedistributor

FLOAT64_MULTIARRAY = "std_msgs/msg/Float64MultiArray"
FLOAT32 = "std_msgs/msg/Float32"
#: The node's default ``episode_timeout_s``.
EPISODE_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class Topics:
    """Fully qualified topic names of a recorded key-chest run (defaults: the nodes' under ``/``)."""

    state_action: str = "/state_action"
    episode_return: str = "/episode_return"
    true_state: str = "/keychest/true_state"
    config: str = "/keychest/config"
    reward: str = "/redistributed_reward"
    indexed: str = "/redistributed_reward/indexed"

    @classmethod
    def under(cls, namespace: str) -> "Topics":
        ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
        return cls(**{name: ns + value for name, value in cls().__dict__.items()})


# ---------------------------------------------------------------------- to-dataset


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


def to_dataset(path, topics: Topics = Topics(), recover: bool = False) -> tuple[Episodes, np.ndarray, dict, DatasetReport]:
    """``(episodes, episode_ids, config, report)`` of the key-chest run recorded in ``path``.

    Raises ``ValueError`` when no episode at all can be used.
    """
    steps: dict[int, dict[int, np.ndarray]] = defaultdict(dict)
    states: dict[int, dict[int, tuple[int, int, int]]] = defaultdict(dict)
    returns: dict[int, tuple[float, int]] = {}
    duplicates: set[int] = set()
    config: dict = {}
    report = DatasetReport()
    contents = BagContents()
    wanted = [topics.state_action, topics.true_state, topics.episode_return, topics.config]
    for msg in read_messages(path, wanted, recover=recover, contents=contents):
        try:
            if msg.topic == topics.config:
                config = json.loads(cdr.decode_string(msg.data))
                continue
            _, data = cdr.decode_float64_multiarray(msg.data)
        except (ValueError, json.JSONDecodeError) as err:
            report.bad_messages[f"{msg.topic}: undecodable ({err})"] += 1
            continue
        if msg.topic == topics.episode_return:
            key = _ids(data[:1]) if data.size == 3 else None
            if key is None or not np.isfinite(data[1]) or _ids(data[2:]) is None:
                report.bad_messages[f"{msg.topic}: not [episode_id, return, length]"] += 1
                continue
            if key[0] in returns:
                duplicates.add(key[0])
            returns[key[0]] = (float(data[1]), int(data[2]))
            continue
        key = _ids(data[:2]) if data.size >= 3 else None
        if key is None:
            report.bad_messages[f"{msg.topic}: no [episode_id, step, ...]"] += 1
            continue
        eid, t = key
        table = steps if msg.topic == topics.state_action else states
        if t in table[eid]:
            duplicates.add(eid)
        if msg.topic == topics.state_action:
            steps[eid][t] = data[2:]
        elif data.size == 5:
            states[eid][t] = tuple(int(v) for v in data[2:].tolist())
        else:
            report.bad_messages[f"{msg.topic}: not [episode_id, step, pos, keys, opened]"] += 1
    if contents.truncated:
        print(f"{path}: cut short, read up to the last complete chunk ({contents.error})", file=sys.stderr)

    candidates = []
    for eid in sorted(set(steps) | set(states) | set(returns)):
        if eid in duplicates:
            report.excluded["duplicate message"].append(eid)
        elif eid not in returns:
            report.excluded["no episode_return"].append(eid)
        elif not steps.get(eid):
            report.excluded["no state_action"].append(eid)
        elif sorted(steps[eid]) != list(range(returns[eid][1])):
            report.excluded["steps missing or beyond the returned length"].append(eid)
        elif sorted(states.get(eid, {})) != list(range(returns[eid][1])):
            report.excluded["true_state missing for some steps"].append(eid)
        else:
            candidates.append(eid)
    if not candidates:
        raise ValueError(f"{path}: no complete episode on {topics.state_action}, {topics.true_state}, {topics.episode_return}")
    horizon = Counter(returns[e][1] for e in candidates).most_common(1)[0][0]
    widths = Counter(steps[e][0].size for e in candidates).most_common(1)[0][0]
    kept = []
    for eid in candidates:
        u = np.stack([steps[eid][t] for t in range(returns[eid][1])]) if returns[eid][1] == horizon else None
        if u is None:
            report.excluded[f"length other than the data set's {horizon}"].append(eid)
        elif any(steps[eid][t].size != widths for t in range(horizon)) or widths <= N_ACTIONS:
            report.excluded[f"feature count other than {widths}"].append(eid)
        elif not (np.all(np.isin(u[:, -N_ACTIONS:], (0.0, 1.0))) and np.all(u[:, -N_ACTIONS:].sum(1) == 1)):
            report.excluded["action features not one-hot"].append(eid)
        else:
            kept.append((eid, u))
    if not kept:
        raise ValueError(f"{path}: no usable episode ({'; '.join(report.lines()[1:])})")
    report.kept = len(kept)
    u = np.stack([k[1] for k in kept])
    hidden = np.array([[states[eid][t] for t in range(horizon)] for eid, _ in kept], dtype=np.int64)
    episodes = Episodes(
        obs=u[..., :-N_ACTIONS].astype(np.float32),
        actions=np.argmax(u[..., -N_ACTIONS:], -1).astype(np.int8),
        pos=hidden[..., 0].astype(np.int16),
        keys=hidden[..., 1].astype(np.int16),
        opened=hidden[..., 2].astype(bool),
        returns=np.array([returns[eid][0] for eid, _ in kept], np.float32),
    )
    return episodes, np.array([eid for eid, _ in kept], np.int64), config, report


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
    to make holes.  Log times are 1 µs apart from 1 s after the epoch."""
    u = np.concatenate([episodes.obs, np.eye(N_ACTIONS)[episodes.actions]], -1).astype(np.float64)
    array, string = msgdefs.load(FLOAT64_MULTIARRAY), msgdefs.load("std_msgs/msg/String")
    topics = Topics()
    t_ns = 1_000_000_000
    with BagWriter(path, chunk_size=chunk_size) as w:
        w.add_topic(topics.config, string, [RETURNS_QOS])
        w.add_topic(topics.true_state, array)
        w.add_topic(topics.state_action, array)
        w.add_topic(topics.episode_return, array, [RETURNS_QOS])
        w.write(topics.config, cdr.encode_string(json.dumps(config, sort_keys=True)), t_ns)
        dims = (("meta", 2, 2), ("features", u.shape[2], u.shape[2]))
        for e in range(len(episodes)):
            for t in range(episodes.horizon):
                t_ns += 1000
                if (e, t) in skip:
                    continue
                state = [e, t, episodes.pos[e, t], episodes.keys[e, t], float(episodes.opened[e, t])]
                w.write(topics.true_state, cdr.encode_float64_multiarray(state), t_ns, t_ns - 10)
                w.write(topics.state_action, cdr.encode_float64_multiarray(np.r_[e, t, u[e, t]], dims), t_ns + 1, t_ns - 9)
            if e not in no_return:
                t_ns += 1000
                w.write(topics.episode_return, cdr.encode_float64_multiarray([e, episodes.returns[e], episodes.horizon]), t_ns)


# ---------------------------------------------------------------------- redistribute


@dataclass
class RedistributeReport:
    steps: int = 0
    episodes: int = 0
    dropped: Counter = field(default_factory=Counter)
    replaced: list[str] = field(default_factory=list)


def redistribute(
    path,
    out,
    core: "OnlineRedistributor",
    topics: Topics = Topics(),
    timeout_s: float = EPISODE_TIMEOUT_S,
    recover: bool = False,
    chunk_size: int = 1024 * 1024,
    compression: str = "zstd",
) -> RedistributeReport:
    """Copy ``path`` to ``out`` with the rewards ``core`` gives its steps (see the module docstring)."""
    from hrudder_core.online import InvalidInput

    if Path(path).resolve() == Path(out).resolve():
        raise ValueError(f"--out {out} must differ from the input bag")
    contents = scan(path, recover=recover)
    if topics.state_action not in contents.definitions:
        raise ValueError(f"{path}: no {topics.state_action} topic (topics: {', '.join(contents.definitions) or 'none'})")
    report = RedistributeReport(replaced=[t for t in (topics.reward, topics.indexed) if t in contents.definitions])
    with BagWriter(out, chunk_size=chunk_size, compression=compression) as writer:
        for topic, definition in contents.definitions.items():
            if topic not in report.replaced:
                writer.add_topic(topic, definition, contents.qos[topic])
        array_def = contents.definitions[topics.state_action]
        float_def = next((d for d in contents.definitions.values() if d.name == FLOAT32), None) or msgdefs.load(FLOAT32)
        writer.add_topic(topics.reward, float_def)
        writer.add_topic(topics.indexed, array_def)

        def emit_ends(log_time: int) -> None:
            for end in core.pop_completed():
                writer.write(topics.indexed, cdr.encode_float64_multiarray(
                    [end.episode_id, end.length, end.residual, end.g_last, end.g_first]), log_time)
                report.episodes += 1

        for msg in read_messages(path, recover=recover):
            if msg.topic in report.replaced:
                continue
            writer.write(msg.topic, msg.data, msg.log_time, msg.publish_time)
            if msg.topic not in (topics.state_action, topics.episode_return):
                continue
            now = msg.log_time * 1e-9
            for err in core.expire(now, timeout_s):
                report.dropped[err.reason] += 1
            try:
                data = cdr.decode_float64_multiarray(msg.data)[1]
                if msg.topic == topics.state_action:
                    if data.size < 3:
                        raise InvalidInput("wrong_length", f"state_action with {data.size} numbers")
                    eid, step = data[0], data[1]
                    r = core.step(eid, step, data[2:], now=now)
                    writer.write(topics.reward, cdr.encode_float32(r.reward), msg.log_time)
                    writer.write(topics.indexed, cdr.encode_float64_multiarray(
                        [int(eid), int(step), r.reward, r.g_hat, r.g_hat_alt]), msg.log_time)
                    report.steps += 1
                else:
                    if data.size != 3:
                        raise InvalidInput("wrong_length", f"episode_return with {data.size} numbers")
                    core.end_episode(data[0], data[1], data[2], now=now)
            except InvalidInput as err:
                report.dropped[err.reason] += 1
            except cdr.CdrError:
                report.dropped["undecodable"] += 1
            emit_ends(msg.log_time)
    return report


def load_core(model: str, args) -> "OnlineRedistributor":
    """The redistributor the node would build from ``checkpoint:=model`` and the same parameters."""
    from hrudder_core.online import OnlineConfig, OnlineRedistributor, checkpoint

    ckpt = checkpoint.load(model)
    action_slice = tuple(args.action_slice) if args.action_slice else ()
    config = OnlineConfig(
        method=args.method or ckpt.method,
        feature_dim=args.feature_dim,
        action_slice=action_slice,
        n_actions=args.n_actions,
        beta=args.beta,
        capacity=args.capacity,
        eviction=args.eviction,
        retrain_every=args.retrain_every,
        train_updates=args.train_updates,
        background=False,  # offline: retrain inline, deterministically
        seed=args.seed,
    )
    return OnlineRedistributor(config, ckpt)


# ---------------------------------------------------------------------- CLI


def _slice(text: str) -> list[int]:
    try:
        start, stop = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--action-slice {text!r}: expected START,STOP") from None
    return [start, stop]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m hrudder_core.bag", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p):
        p.add_argument("bag", help="a .mcap file")
        p.add_argument("--recover", action="store_true", help="read a file cut short (no summary), up to its last chunk")
        p.add_argument("--namespace", default="/", help="the namespace the topics were recorded under")

    p = sub.add_parser("info", help="topics, types, message counts and QoS of a bag")
    common(p)
    p = sub.add_parser("to-dataset", help="the episode data set (evaluation spec §2) of a recorded key-chest run")
    common(p)
    p.add_argument("--out", required=True, help="output .npz")
    p = sub.add_parser("redistribute", help="a copy of the bag with the rewards computed offline")
    common(p)
    p.add_argument("--model", required=True, help="a checkpoint or state file (python -m hrudder_core.train)")
    p.add_argument("--out", required=True, help="output .mcap")
    p.add_argument("--method", default="", help="'' = the checkpoint's method")
    p.add_argument("--feature-dim", type=int, default=0)
    p.add_argument("--action-slice", type=_slice, default=None, metavar="START,STOP")
    p.add_argument("--n-actions", type=int, default=0)
    p.add_argument("--beta", type=float, default=0.0)
    p.add_argument("--capacity", type=int, default=100_000)
    p.add_argument("--eviction", default="balanced")
    p.add_argument("--retrain-every", type=int, default=0, help="0 = frozen (the node's retrains land at times of their own)")
    p.add_argument("--train-updates", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episode-timeout-s", type=float, default=EPISODE_TIMEOUT_S)
    p.add_argument("--compression", default="zstd", choices=("none", "zstd", "lz4"))
    p.add_argument("--torch-threads", type=int, default=1, help="as the node's torch_threads (1: fastest per step)")
    return parser


def cmd_info(args) -> int:
    contents = scan(args.bag, recover=args.recover)
    for topic, d in contents.definitions.items():
        print(f"{topic:40s} {d.name:35s} {contents.counts[topic]:9d} msgs  {d.type_hash[:20]}…")
    print(f"rosbag2 metadata record: {'yes' if contents.serialized_metadata else 'no'}"
          + (f"; cut short ({contents.error})" if contents.truncated else ""))
    return 0


def cmd_to_dataset(args) -> int:
    episodes, ids, config, report = to_dataset(args.bag, Topics.under(args.namespace), args.recover)
    for line in report.lines():
        print(line, file=sys.stderr)
    save_dataset(args.out, episodes, ids, config)
    print(f"wrote {args.out}: {len(episodes)} episodes x {episodes.horizon} steps x {episodes.n_features} features"
          f" ({int(episodes.returns.sum())} with return 1); config {json.dumps(config)[:120]}")
    return 0


def cmd_redistribute(args) -> int:
    import torch

    torch.set_num_threads(args.torch_threads)
    core = load_core(args.model, args)
    report = redistribute(args.bag, args.out, core, Topics.under(args.namespace), args.episode_timeout_s,
                          args.recover, compression=args.compression)
    if report.replaced:
        print(f"replaced the recorded {', '.join(report.replaced)}", file=sys.stderr)
    dropped = ", ".join(f"{k} {v}" for k, v in sorted(report.dropped.items())) or "none"
    print(f"wrote {args.out}: {report.steps} rewards, {report.episodes} episode ends; dropped: {dropped}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    command = {"info": cmd_info, "to-dataset": cmd_to_dataset, "redistribute": cmd_redistribute}[args.command]
    try:
        return command(args)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

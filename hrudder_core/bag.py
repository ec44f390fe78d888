"""Recorded runs (MCAP bags) offline, without ROS.

    hrudder-bag info RUN.mcap
    hrudder-bag to-dataset RUN.mcap --out episodes.npz
    hrudder-bag redistribute RUN.mcap --model model.safetensors --out OUT.mcap --action-slice 3,5 --n-actions 2

(or python -m hrudder_core.bag ...)

info          lists a bag's topics, message types, message counts and type hashes.
to-dataset    turns a recorded key-chest run into an episode data set (.npz) that
              hrudder-train --dataset and hrudder-evaluate score read; episodes that
              cannot be used (cut short, dropped steps) are listed on stderr by reason
              and left out.
redistribute  feeds the bag's state_action and episode_return through the same
              redistributor the ROS node runs and writes a copy of the bag with the
              redistributed_reward and redistributed_reward/indexed topics.  Its options
              are the node's parameters with the node's defaults, except that the
              method defaults to the checkpoint's and the model stays frozen unless
              --retrain-every is given (then it retrains inline, deterministically).

--namespace (default /) is the namespace the run was recorded under.
"""

from __future__ import annotations

import argparse
import json
import sys

from hrudder_core import cli
from hrudder_core.bags.convert import save_dataset, to_dataset
from hrudder_core.bags.mcap import COMPRESSIONS, scan
from hrudder_core.bags.redistribute import load_core, redistribute
from hrudder_core.online.config import online_parameters

#: Imported by ``train`` and ``evaluation.dataset_score`` from here (their import predates ``bags.convert``).
__all__ = ["build_parser", "main"]


def _slice(text: str) -> list[int]:
    try:
        start, stop = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--action-slice {text!r}: expected START,STOP") from None
    return [start, stop]


#: What an option means offline beside its description in the parameter table.
OFFLINE_NOTES = {
    "method": "; '' = the checkpoint's method",
    "action_slice": " (START,STOP)",
    "retrain_every": "; offline the retraining is inline (the node's retrains land at times of their own)",
}


def add_online_options(p: argparse.ArgumentParser) -> None:
    """One option per online parameter (:func:`hrudder_core.online.config.online_parameters`): its
    name, type, default, choices and description; its range is checked by ``OnlineConfig``."""
    for q in online_parameters():
        option = "--" + q.name.replace("_", "-")
        help_text = (q.description + OFFLINE_NOTES.get(q.name, "")).replace("%", "%%")
        if q.type is tuple:
            p.add_argument(option, type=_slice, default=None, metavar="START,STOP", help=help_text)
        else:
            default = "" if q.name == "method" else q.default
            p.add_argument(option, type=q.type, default=default, choices=q.choices or None, help=help_text)


def online_options(args: argparse.Namespace) -> dict:
    """The online parameters given on the command line (``method`` '' = the checkpoint's)."""
    values = {q.name: getattr(args, q.name) for q in online_parameters()}
    values["action_slice"] = tuple(values["action_slice"] or ())
    return values


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=cli.prog("hrudder_core.bag"), description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p):
        p.add_argument("bag", help="a .mcap file")
        p.add_argument("--recover", action="store_true", help="read a file cut short (no summary), up to its last chunk")
        p.add_argument("--namespace", default="/", help="the namespace the topics were recorded under")

    p = sub.add_parser("info", help="topics, types, message counts and QoS of a bag")
    common(p)
    p = sub.add_parser("to-dataset", help="the episode data set (.npz) of a recorded key-chest run")
    common(p)
    p.add_argument("--out", required=True, help="output .npz")
    p = sub.add_parser("redistribute", help="a copy of the bag with the rewards computed offline")
    common(p)
    p.add_argument("--model", required=True, help="a checkpoint or state file (python -m hrudder_core.train)")
    p.add_argument("--out", required=True, help="output .mcap")
    add_online_options(p)
    p.add_argument("--compression", default="zstd", choices=tuple(COMPRESSIONS), help="chunk compression (default zstd)")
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
    episodes, ids, config, report = to_dataset(args.bag, args.namespace, args.recover)
    for line in report.lines():
        print(line, file=sys.stderr)
    save_dataset(args.out, episodes, ids, config)
    print(f"wrote {args.out}: {len(episodes)} episodes x {episodes.horizon} steps x {episodes.n_features} features"
          f" ({int(episodes.returns.sum())} with return 1); config {json.dumps(config)[:120]}")
    return 0


def cmd_redistribute(args) -> int:
    import torch

    torch.set_num_threads(args.torch_threads)
    core = load_core(args.model, online_options(args))
    report = redistribute(args.bag, args.out, core, args.namespace, args.recover, compression=args.compression)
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

"""Train a model offline and write it as a checkpoint for the online node
(hrudder-train, or python -m hrudder_core.train).

    hrudder-train --env pomdp-k1-p0-r0 --method hopfield:reset-max:linear \\
        --train-size 64 --seed 0 --out model.safetensors [--with-memory] [--set NAME=VALUE ...]

The model sees the state-action patterns the key-chest simulator publishes
(observation features followed by the one-hot action, 2 more features), so
the node loads it with checkpoint:=model.safetensors.  With --with-memory the
training episodes are stored too and become the node's initial memory (a warm
start, and what hrudder-evaluate score looks up); otherwise the node's memory
starts empty.

    hrudder-train --dataset episodes.npz --with-memory --out model.safetensors

trains on every episode of a data set instead (hrudder-bag to-dataset of a
recorded run), whatever its balance; --env, --set and --train-size do not
apply then.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from hrudder_core import cli
from hrudder_core.bags.convert import load_dataset_config
from hrudder_core.datasets import Episodes, sample_balanced, state_action_pairs
from hrudder_core.envs import make_config
from hrudder_core.models import Method, make_redistributor
from hrudder_core.online import checkpoint
from hrudder_core.online.store import StoredEpisode
from hrudder_core.seeding import derive_seed


def train_checkpoint(
    env: str,
    method: str,
    train_size: int,
    seed: int,
    overrides: dict,
    with_memory: bool,
    train_overrides: dict | None = None,
) -> checkpoint.Checkpoint:
    """A balanced training set of ``train_size`` episodes drawn from ``seed``, a fitted model, as a checkpoint.

    ``overrides`` are environment parameters; ``train_overrides`` training
    hyper-parameters (e.g. ``{"updates": 5}``) over the method's defaults."""
    cfg = make_config(env, **overrides)
    episodes = sample_balanced(cfg, train_size, np.random.default_rng(derive_seed("train-cli", seed)))
    online = {"env": cfg.to_dict(), "train_size": train_size, "seed": seed}
    return fit_checkpoint(episodes, method, seed, with_memory, online, train_overrides)


def fit_checkpoint(
    episodes: Episodes,
    method: str,
    seed: int,
    with_memory: bool,
    online: dict,
    train_overrides: dict | None = None,
) -> checkpoint.Checkpoint:
    """A model fitted on ``episodes`` (initialised and trained from ``seed``), as a checkpoint."""
    parsed = Method.parse(method)
    gen = torch.Generator().manual_seed(derive_seed("train-cli-model", seed))
    redistributor = make_redistributor(parsed, episodes.n_features, gen, train_overrides=train_overrides)
    redistributor.fit(episodes, gen)
    u, _ = state_action_pairs(episodes.obs, episodes.actions)
    stored = (
        [StoredEpisode(i, i, u[i], float(episodes.returns[i])) for i in range(len(episodes))] if with_memory else []
    )
    return checkpoint.Checkpoint(
        method=str(parsed),
        pattern_dim=episodes.n_features + 2,
        model_config=redistributor.model.cfg.to_dict(),
        train_config=redistributor.train_config.to_dict(),
        model_state=redistributor.model.state_dict(),
        episodes=stored,
        model_version=1,
        online=online,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog=cli.prog("hrudder_core.train"), description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    cli.add_env_options(parser, default="pomdp-k1-p0-r0")
    parser.add_argument("--method", type=cli.method, default="hopfield:reset-max:linear",
                        help="hopfield:HISTORY:MAPPING or lstm-rudder:HISTORY, optionally @LR (default %(default)s)")  # fmt: skip
    parser.add_argument("--train-size", type=cli.train_size, default=64, help="balanced training episodes (even)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the training set and the model")
    parser.add_argument("--with-memory", action="store_true", help="store the training episodes as initial memory")
    parser.add_argument("--dataset", help="train on this data set (.npz) instead of sampling one")
    parser.add_argument("--out", required=True, help="checkpoint path (.safetensors)")
    args = parser.parse_args(argv)
    try:
        if args.dataset:
            episodes = Episodes.load(args.dataset)
            recorded = load_dataset_config(args.dataset)
            online = {"env": recorded.get("env"), "dataset": args.dataset, "train_size": len(episodes), "seed": args.seed}
            ckpt = fit_checkpoint(episodes, args.method, args.seed, args.with_memory, online)
        else:
            ckpt = train_checkpoint(
                args.env, args.method, args.train_size, args.seed, dict(args.overrides), args.with_memory
            )
    except (ValueError, FileNotFoundError) as err:
        parser.error(str(err))
    checkpoint.save(args.out, ckpt)
    print(f"wrote {args.out}: {ckpt.method}, {ckpt.pattern_dim} features, {len(ckpt.episodes)} stored episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())

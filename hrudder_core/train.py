"""Train a model offline and write it as a checkpoint for the online node.

    python -m hrudder_core.train --env pomdp-k1-p0-r0 --method hopfield:reset-max:linear \\
        --train-size 64 --seed 0 --out model.safetensors [--with-memory] [--set NAME=VALUE ...]

The model sees state-action patterns ``u_t = o_t ++ one_hot(a_t)`` (``K =
n_features + 2``), exactly what :mod:`hrudder_ros.keychest_sim` publishes, so
the node can load it with ``checkpoint:=model.safetensors``.  With
``--with-memory`` the training episodes are stored too and become the node's
initial memory (a warm start); otherwise the node's memory starts empty.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from hrudder_core import checkpoint
from hrudder_core.datasets import sample_balanced, state_action_pairs
from hrudder_core.envs import make_config, parse_override
from hrudder_core.models import Method, make_redistributor
from hrudder_core.online_memory import StoredEpisode
from hrudder_core.protocol import derive_seed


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
    parsed = Method.parse(method)
    episodes = sample_balanced(cfg, train_size, np.random.default_rng(derive_seed("train-cli", seed)))
    gen = torch.Generator().manual_seed(derive_seed("train-cli-model", seed))
    redistributor = make_redistributor(parsed, cfg.n_features, gen, train_overrides=train_overrides)
    redistributor.fit(episodes, gen)
    u, _ = state_action_pairs(episodes.obs, episodes.actions)
    stored = (
        [StoredEpisode(i, i, u[i], float(episodes.returns[i])) for i in range(len(episodes))] if with_memory else []
    )
    return checkpoint.Checkpoint(
        method=str(parsed),
        pattern_dim=cfg.pattern_dim,
        model_config=redistributor.model.cfg.to_dict(),
        train_config=redistributor.train_config.to_dict(),
        model_state=redistributor.model.state_dict(),
        episodes=stored,
        model_version=1,
        online={"env": cfg.to_dict(), "train_size": train_size, "seed": seed},
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="pomdp-k1-p0-r0", help="key-chest version name")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="environment parameter override")
    parser.add_argument("--method", default="hopfield:reset-max:linear")
    parser.add_argument("--train-size", type=int, default=64, help="balanced training episodes (even)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--with-memory", action="store_true", help="store the training episodes as initial memory")
    parser.add_argument("--out", required=True, help="checkpoint path (.safetensors)")
    args = parser.parse_args(argv)
    try:
        overrides = dict(parse_override(text) for text in args.set)
        ckpt = train_checkpoint(args.env, args.method, args.train_size, args.seed, overrides, args.with_memory)
    except ValueError as err:
        parser.error(str(err))
    checkpoint.save(args.out, ckpt)
    print(f"wrote {args.out}: {ckpt.method}, {ckpt.pattern_dim} features, {len(ckpt.episodes)} stored episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())

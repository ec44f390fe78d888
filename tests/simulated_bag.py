"""Write the MCAP bag of a simulated key-chest run, without ROS: random-agent
episodes fed step by step to :class:`OnlineRedistributor` (the node's core),
its outputs and the true states written as the topics of ``shared/spec/ros.md``
(``Float64MultiArray`` and ``DiagnosticArray``, CDR by :mod:`hrudder_core.bags.cdr`,
written by :class:`hrudder_core.bags.mcap.BagWriter` as the recorder writes them).

    .venv/bin/python tests/simulated_bag.py --env pomdp-k1-p0-r0 --episodes 300 --out run.mcap

The tests use it to build small bags of a whole run (the redistributor's
outputs and diagnostics too) in a fraction of a second, without ROS.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from hrudder_core import topics as table
from hrudder_core.bags import cdr, msgdefs, qos
from hrudder_core.bags.mcap import BagWriter
from hrudder_core.datasets import sample_random_episodes, state_action_pairs
from hrudder_core.envs.keychest import KeyChestConfig, make_config, parse_override
from hrudder_core.online import OnlineConfig, OnlineRedistributor

SA, RET, INDEXED, TRUE, DIAG = table.STATE_ACTION, table.EPISODE_RETURN, table.INDEXED, table.TRUE_STATE, table.DIAGNOSTICS


def write_simulated_run(
    path,
    cfg: KeyChestConfig,
    episodes: int,
    seed: int = 0,
    retrain_every: int = 25,
    train_updates: int = 0,
    namespace: str = "",
    topics: tuple[str, ...] = (SA.name, RET.name, INDEXED.name, TRUE.name, DIAG.name),
    diagnostics_every: int = 5,
    chunk_size: int = 1 << 20,
) -> None:
    """Simulate ``episodes`` random-agent episodes through a fresh online
    redistributor (retrained inline every ``retrain_every`` episodes) and write
    the chosen ``topics`` to ``path``; log times advance 1 ms per message."""
    rng = np.random.default_rng(seed)
    eps = sample_random_episodes(cfg, episodes, rng)
    u, _ = state_action_pairs(eps.obs, eps.actions)
    k = cfg.pattern_dim
    online = OnlineRedistributor(
        OnlineConfig(feature_dim=k, action_slice=(k - 2, k), n_actions=2, retrain_every=retrain_every,
                     train_updates=train_updates, background=False, seed=seed)  # fmt: skip
    )
    names = {name.strip("/") for name in topics}
    chosen = [entry for entry in table.TABLE if entry.name.strip("/") in names]
    clock = [1_700_000_000_000_000_000]

    with BagWriter(path, chunk_size=chunk_size) as writer:
        for entry in chosen:  # the node's diagnostics stay at the root, as its default /diagnostics
            writer.add_topic(entry.under(namespace), msgdefs.load(entry.type_name), [qos.offered(entry)])

        def put(entry: table.Topic, values) -> None:
            clock[0] += 1_000_000
            if entry in chosen:
                writer.write(entry.under(namespace), cdr.encode_float64_multiarray(values), clock[0])

        for e in range(episodes):
            for t in range(cfg.horizon):
                put(TRUE, [e, t, eps.pos[e, t], eps.keys[e, t], eps.opened[e, t]])
                put(SA, [e, t, *u[e, t]])
                r = online.step(e, t, u[e, t])
                put(INDEXED, [e, t, r.reward, r.g_hat, r.g_hat_alt])
            put(RET, [e, eps.returns[e], cfg.horizon])
            end = online.end_episode(e, float(eps.returns[e]), cfg.horizon)
            put(INDEXED, [e, cfg.horizon, end.residual, end.g_last, end.g_first])
            if DIAG in chosen and (e + 1) % diagnostics_every == 0:
                clock[0] += 1_000_000
                stats = online.stats()
                values = tuple((key, str(stats[key])) for key in ("patterns_stored", "model_version"))
                status = cdr.DiagnosticStatus(0, "hrudder: memory", values=values)
                writer.write(DIAG.name, cdr.encode_diagnostic_array([status], stamp_ns=clock[0]), clock[0])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="pomdp-k1-p0-r0")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--retrain-every", type=int, default=25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    cfg = make_config(args.env, **dict(parse_override(s) for s in args.set))
    write_simulated_run(args.out, cfg, args.episodes, args.seed, args.retrain_every)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

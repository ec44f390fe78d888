"""Write the MCAP bag of a simulated key-chest run, without ROS: random-agent
episodes fed step by step to :class:`OnlineRedistributor` (the node's core),
its outputs and the true states written as the topics of ``shared/spec/ros.md``
(``Float64MultiArray`` and ``DiagnosticArray``, CDR via ``mcap-ros2-support``).

    .venv/bin/python tests/simulated_bag.py --env pomdp-k1-p0-r0 --episodes 300 --out run.mcap

It stands in for a recording of ``make demo`` until the recorder node exists;
the tests use it to build small bags.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from hrudder_core.datasets import sample_random_episodes, state_action_pairs
from hrudder_core.envs.keychest import KeyChestConfig, make_config, parse_override
from hrudder_core.online import OnlineConfig, OnlineRedistributor

RULE = "=" * 80
FLOAT64_MULTIARRAY = f"""MultiArrayLayout  layout
float64[]         data
{RULE}
MSG: std_msgs/MultiArrayDimension
string label
uint32 size
uint32 stride
{RULE}
MSG: std_msgs/MultiArrayLayout
MultiArrayDimension[] dim
uint32 data_offset
"""
DIAGNOSTIC_ARRAY = f"""std_msgs/Header header
DiagnosticStatus[] status
{RULE}
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
{RULE}
MSG: diagnostic_msgs/DiagnosticStatus
byte OK=0
byte WARN=1
byte ERROR=2
byte STALE=3
byte level
string name
string message
string hardware_id
KeyValue[] values
{RULE}
MSG: diagnostic_msgs/KeyValue
string key
string value
{RULE}
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
"""


def write_simulated_run(
    path,
    cfg: KeyChestConfig,
    episodes: int,
    seed: int = 0,
    retrain_every: int = 25,
    train_updates: int = 0,
    namespace: str = "",
    topics: tuple[str, ...] = ("state_action", "episode_return", "redistributed_reward/indexed",
                               "keychest/true_state", "diagnostics"),  # fmt: skip
    diagnostics_every: int = 5,
) -> None:
    """Simulate ``episodes`` random-agent episodes through a fresh online
    redistributor (retrained inline every ``retrain_every`` episodes) and write
    the chosen ``topics`` to ``path``; log times advance 1 ms per message."""
    from mcap_ros2.writer import Writer

    rng = np.random.default_rng(seed)
    eps = sample_random_episodes(cfg, episodes, rng)
    u, _ = state_action_pairs(eps.obs, eps.actions)
    k = cfg.pattern_dim
    online = OnlineRedistributor(
        OnlineConfig(feature_dim=k, action_slice=(k - 2, k), n_actions=2, retrain_every=retrain_every,
                     train_updates=train_updates, background=False, seed=seed)  # fmt: skip
    )
    prefix = f"/{namespace.strip('/')}" if namespace else ""
    clock = [1_700_000_000_000_000_000]

    with open(path, "wb") as f:
        writer = Writer(f)
        array = writer.register_msgdef("std_msgs/msg/Float64MultiArray", FLOAT64_MULTIARRAY)
        diag = writer.register_msgdef("diagnostic_msgs/msg/DiagnosticArray", DIAGNOSTIC_ARRAY)

        def put(topic: str, values) -> None:
            clock[0] += 1_000_000
            if topic in topics:
                msg = {"layout": {"dim": [], "data_offset": 0}, "data": [float(v) for v in values]}
                writer.write_message(f"{prefix}/{topic}", array, msg, log_time=clock[0], publish_time=clock[0])

        for e in range(episodes):
            for t in range(cfg.horizon):
                put("keychest/true_state", [e, t, eps.pos[e, t], eps.keys[e, t], eps.opened[e, t]])
                put("state_action", [e, t, *u[e, t]])
                r = online.step(e, t, u[e, t])
                put("redistributed_reward/indexed", [e, t, r.reward, r.g_hat, r.g_hat_alt])
            put("episode_return", [e, eps.returns[e], cfg.horizon])
            end = online.end_episode(e, float(eps.returns[e]), cfg.horizon)
            put("redistributed_reward/indexed", [e, cfg.horizon, end.residual, end.g_last, end.g_first])
            if "diagnostics" in topics and (e + 1) % diagnostics_every == 0:
                clock[0] += 1_000_000
                stats = online.stats()
                values = [{"key": key, "value": str(stats[key])} for key in ("patterns_stored", "model_version")]
                status = {"level": 0, "name": "hrudder: memory", "message": "", "hardware_id": "", "values": values}
                sec, nsec = divmod(clock[0], 1_000_000_000)
                msg = {"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": ""}, "status": [status]}
                writer.write_message("/diagnostics", diag, msg, log_time=clock[0], publish_time=clock[0])
        writer.finish()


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

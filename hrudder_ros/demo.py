"""The live demo (``make demo``): the redistributor and the key-chest
simulator as two processes on a private ROS domain.

    python -m hrudder_ros.demo [--episodes 300] [--version pomdp-k1-p0-r0] [--retrain-every 25] [--record run.mcap]

The simulator runs random-agent episodes in lockstep and logs the live
rr_score of the node's rewards every 25 episodes while the memory grows;
at the end it prints a summary (episodes, steps, memory size, final live
rr_score vs ceiling, step latency p50/p99), the node is stopped with SIGINT
and both exit.  With ``--record FILE`` a third process, the recorder
(:mod:`hrudder_ros.record`), writes every topic of the run to ``FILE``; the
simulator waits for it before the first step.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from domain_coordinator import domain_id

from hrudder_core import cli, topics
from hrudder_core.envs import make_config
from hrudder_ros.processes import ros_env, start, stop, wait_for_lines


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=cli.prog("hrudder_ros.demo"), description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--version", default="pomdp-k1-p0-r0")
    parser.add_argument("--retrain-every", type=int, default=50)
    parser.add_argument("--score-every", type=int, default=25)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--record", metavar="FILE.mcap", help="also record the run (all hrudder and key-chest topics)")
    return parser


def start_recorder(record: str, env: dict[str, str], tmp: str) -> subprocess.Popen:
    """The recorder writing ``record``, started and heard on the reward topics."""
    log = Path(tmp) / "record.log"
    with open(log, "w") as out:
        recorder = start("hrudder_ros.record", {"output": str(Path(record).resolve())}, env,
                         stdout=out, stderr=subprocess.STDOUT)  # fmt: skip
    # the node's first rewards would be lost to a recorder that does not hear it yet
    try:
        wait_for_lines(log, [f"matched {t.under('/')}:" for t in (topics.REWARD, topics.INDEXED)], recorder)
    except (RuntimeError, TimeoutError):
        stop(recorder)
        raise
    return recorder


def run_simulator(args, env: dict[str, str], summary_file: Path, recording: bool) -> int:
    """The simulator's run to its end (stopped by its pid whatever happens); its exit code."""
    sim = start(
        "hrudder_ros.keychest_sim",
        {
            "version": args.version,
            "episodes": args.episodes,
            "score_every": args.score_every,
            "seed": args.seed,
            "recorders": int(recording),
            "summary_file": str(summary_file),
        },
        env,
    )
    try:
        return sim.wait()
    finally:
        stop(sim)


def summary(s: dict, score_every: int, seconds: float, node_code: int) -> str:
    """The demo's closing report from the simulator's summary file ``s``."""
    n = s["node"]
    return (
        "\n[demo] summary\n"
        f"  episodes            {s['episodes']} ({s['steps_sent']} steps, {s['rewards_received']} rewards, "
        f"{s['missed']} missed)\n"
        f"  memory              {n.get('patterns_stored')} patterns ({n.get('distinct_patterns')} distinct) "
        f"in {n.get('episodes_stored')} episodes, model version {n.get('model_version')}\n"
        f"  live rr_score       {100 * s['rr_score_last']:.1f} % over the last {score_every} episodes "
        f"({100 * s['rr_score_all']:.1f} % over all) vs ceiling {100 * s['ceiling']:.1f} %\n"
        f"  step compute        p50 {n.get('step_latency_p50_ms')} ms, p99 {n.get('step_latency_p99_ms')} ms "
        "(in the node)\n"
        f"  publish -> reward   p50 {s['round_trip_p50_ms']:.2f} ms, p99 {s['round_trip_p99_ms']:.2f} ms "
        "(two processes)\n"
        f"  wall time           {seconds:.0f} s (node exit {node_code})"
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    k = make_config(args.version).n_features
    started = time.monotonic()
    with domain_id() as domain, tempfile.TemporaryDirectory(prefix="hrudder-demo-") as tmp:
        env = ros_env(domain, tmp)
        print(f"[demo] ROS_DOMAIN_ID={domain}, logs in {tmp}; starting the node and the simulator", flush=True)
        node_params = {"feature_dim": k + 2, "action_slice": [k, k + 2], "n_actions": 2,
                       "retrain_every": args.retrain_every, "seed": args.seed}  # fmt: skip
        node = start("hrudder_ros.node", node_params, env)
        recorder = None
        summary_file = Path(tmp) / "summary.json"
        try:
            recorder = start_recorder(args.record, env, tmp) if args.record else None
            sim_code = run_simulator(args, env, summary_file, recorder is not None)
        finally:
            node_code = stop(node)
            if recorder is not None:
                stop(recorder)  # SIGINT: the recorder finishes the file (metadata record, summary)
                print(f"[demo] recorded the run to {args.record}", flush=True)
        if sim_code != 0 or not summary_file.exists():
            print(f"[demo] the simulator failed (exit {sim_code})", file=sys.stderr)
            return 1
        s = json.loads(summary_file.read_text())
    print(summary(s, args.score_every, time.monotonic() - started, node_code))
    return 0


if __name__ == "__main__":
    sys.exit(main())

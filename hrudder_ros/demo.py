"""The live demo (``make demo``): redistributors and key-chest simulators
as processes on a private ROS domain.

    python -m hrudder_ros.demo [--policy q-learning|random] [--episodes 300] [--version pomdp-k1-p0-r0]
                               [--retrain-every 50] [--record run.mcap]

With ``--policy q-learning`` (the default) two node + simulator pairs run
side by side, in the namespaces of :data:`LEARNERS`: in both a tabular
Q-learner acts (:mod:`hrudder_core.agents`, as in the RL benchmark), one
learning from its node's redistributed reward, the other from the
environment's delayed reward; their node is the same, so both also log the
live rr_score.  With ``--policy random`` one pair runs random-agent
episodes (the recordings of ``make bags``).  The simulators run in lockstep
and log the live rr_score of the node's rewards (and the learners their
success rates) every ``--score-every`` episodes; at the end the demo prints
each pair's summary (episodes, steps, memory size, final live rr_score vs
ceiling, step latency p50/p99) and, for the learners, their success rate
per window side by side.  The nodes are stopped with SIGINT.  With
``--record FILE`` (``--policy random`` only) a third process, the recorder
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

#: The learners of ``--policy q-learning``: namespace -> the simulator's ``reward_source``.
LEARNERS = {"/redistributed": "redistributed", "/delayed": "delayed"}
#: A learner "gets there" when its greedy success per window reaches this.
THRESHOLD = 0.9


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=cli.prog("hrudder_ros.demo"), description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--policy", choices=("q-learning", "random"), default="q-learning",
                        help="q-learning: two learners side by side (redistributed vs delayed reward); random: one pair")
    parser.add_argument("--epsilon", type=cli.probability, default=0.1,
                        help="q-learning's exploration, in [0, 1] (default: %(default)s, the RL benchmark's)")
    parser.add_argument("--episodes", type=cli.at_least(1), default=300, help="episodes per simulator (default: %(default)s)")
    parser.add_argument("--version", type=cli.version, default="pomdp-k1-p0-r0",
                        help="key-chest version (default: %(default)s)")  # fmt: skip
    parser.add_argument("--retrain-every", type=cli.at_least(0), default=50,
                        help="the nodes' retrain_every: retrain after this many episodes; 0 = never (default: %(default)s)")
    parser.add_argument("--score-every", type=cli.at_least(1), default=25,
                        help="episodes per window of the live rr_score and success rates (default: %(default)s)")
    parser.add_argument("--seed", type=cli.at_least(0), default=1, help="seed of the nodes and simulators (default: %(default)s)")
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


def run_simulators(args, env: dict[str, str], summary_files: dict[str, Path], recording: bool) -> list[int]:
    """The simulators' runs, one per namespace of ``summary_files``, to their end (each stopped by its
    pid whatever happens); their exit codes."""
    sims = []
    try:
        for namespace, summary_file in summary_files.items():
            params = {"version": args.version, "episodes": args.episodes, "score_every": args.score_every,
                      "seed": args.seed, "recorders": int(recording), "summary_file": str(summary_file)}  # fmt: skip
            if args.policy == "q-learning":
                params.update(policy="q-learning", epsilon=args.epsilon, reward_source=LEARNERS[namespace])
            sims.append(start("hrudder_ros.keychest_sim", params, env, namespace=namespace))
        return [sim.wait() for sim in sims]
    finally:
        for sim in sims:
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


def learning(summaries: dict[str, dict], score_every: int, episodes: int) -> str:
    """The learners' success rates per window side by side, and when each first got to :data:`THRESHOLD`."""
    names = [s["reward_source"] for s in summaries.values()]
    lines = [f"\n[demo] q-learning: success per window of {score_every} episodes, greedy policy "
             "(rollouts) / episodes run (epsilon-greedy)", "  episodes " + "".join(f"{n:>18s}" for n in names)]
    windows = min(len(s["greedy_windows"]) for s in summaries.values())
    for w in range(windows):
        cells = "".join(f"{100 * s['greedy_windows'][w]:9.0f} % /{100 * s['success_windows'][w]:4.0f} %"
                        for s in summaries.values())
        lines.append(f"  {(w + 1) * score_every:8d} {cells}")
    firsts = []
    for name, s in zip(names, summaries.values()):
        first = next((w for w, g in enumerate(s["greedy_windows"]) if g >= THRESHOLD), None)
        firsts.append(f"{name} after {(first + 1) * score_every} episodes" if first is not None
                      else f"{name} not within {episodes}")
    lines.append(f"  greedy success >= {100 * THRESHOLD:.0f} % first: " + ", ".join(firsts))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.record and args.policy != "random":
        parser.error("--record records one pair: use it with --policy random")
    k = make_config(args.version).n_features
    started = time.monotonic()
    namespaces = list(LEARNERS) if args.policy == "q-learning" else [""]
    with domain_id() as domain, tempfile.TemporaryDirectory(prefix="hrudder-demo-") as tmp:
        env = ros_env(domain, tmp)
        print(f"[demo] ROS_DOMAIN_ID={domain}, logs in {tmp}; starting {len(namespaces)} node(s) and simulator(s) "
              f"in {', '.join(ns or '/' for ns in namespaces)}", flush=True)
        node_params = {"feature_dim": k + 2, "action_slice": [k, k + 2], "n_actions": 2,
                       "retrain_every": args.retrain_every, "seed": args.seed}  # fmt: skip
        nodes = [start("hrudder_ros.node", node_params, env, namespace=ns) for ns in namespaces]
        recorder = None
        summary_files = {ns: Path(tmp) / f"summary{ns.replace('/', '-')}.json" for ns in namespaces}
        try:
            recorder = start_recorder(args.record, env, tmp) if args.record else None
            sim_codes = run_simulators(args, env, summary_files, recorder is not None)
        finally:
            node_codes = [stop(node) for node in nodes]
            if recorder is not None:
                stop(recorder)  # SIGINT: the recorder finishes the file (metadata record, summary)
                print(f"[demo] recorded the run to {args.record}", flush=True)
        if any(sim_codes) or not all(f.exists() for f in summary_files.values()):
            print(f"[demo] a simulator failed (exit {sim_codes})", file=sys.stderr)
            return 1
        summaries = {ns: json.loads(f.read_text()) for ns, f in summary_files.items()}
    seconds = time.monotonic() - started
    for (ns, s), node_code in zip(summaries.items(), node_codes):
        print((f"\n[demo] {ns}" if ns else "") + summary(s, args.score_every, seconds, node_code))
    if args.policy == "q-learning":
        print(learning(summaries, args.score_every, args.episodes))
    return 0


if __name__ == "__main__":
    sys.exit(main())

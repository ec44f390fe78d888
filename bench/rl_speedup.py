"""Does an agent learn faster on the redistributed reward?  Tabular Q-learning
on key-chest tasks, one run per (task, reward, seed), against the delayed reward.

    nice -n 10 python bench/rl_speedup.py run --tasks mdp pomdp long --seeds 0-19
    python bench/rl_speedup.py table            # the README table, from the runs so far
    python bench/rl_speedup.py overhead         # the wrapper's cost per step at 10,000 stored patterns
    python -m hrudder_core.plot learning results/rl_speedup.jsonl --task long --out results/figures/rl_long.png

The agent (the issue's loop, :mod:`hrudder_core.agents`): Q-learning, α = 0.1, γ = 0.99, ε = 0.1 on the
hidden state ``(pos, keys, opened)`` (a tabular learner needs a Markov state;
with the keys hidden, states after the chest opened alias those before and
the delayed reward then teaches the agent to run to the chest without the
key).  The tasks differ in what the *redistributor* sees: on ``pomdp`` the
observations hold only the landmarks, so the keys and the opened chest must
come from the history.  Its Q-updates run in step order once the episode has
ended, the same for every reward, so that ``uniform`` (which needs ``G``) is
comparable.  The rewards:

* ``delayed``: the environment's, ``G`` at the last step;
* ``hopfield`` / ``lstm``: :class:`hrudder_core.wrappers.RewardRedistribution`
  with ``hopfield:reset-max:linear`` (the default) / ``lstm-rudder:reset-max``,
  retrained inline every ``--retrain-every`` episodes, the residual on the
  last step (so every reward's episode sums to ``G``);
* ``uniform``: ``G / T`` of the episode's own return on every step, in hindsight
  (known only once the episode has ended: a bench reward, not a method of the core);
* ``ircr``: the core method ``uniform:none`` through the wrapper (IRCR's guidance
  reward, :mod:`hrudder_core.models.uniform`): each step is paid the mean ``G / T``
  of the *earlier* episodes through the same state-action pattern, online, the
  residual on the last step; nothing to retrain;
* ``ircr-pure``: the same without the residual (``add_residual=False``): the
  agent learns from ``r_g`` alone, as IRCR itself does (not return-equivalent).

Every ``--eval-every`` episodes the greedy policy (ties broken at random) is
rolled out ``--eval-rollouts`` times on a plain environment; a run's score is
the first episode count at which its greedy success reaches 90 %, or *never*
within ``--budget``.  A run stops early once its greedy success has held
>= 90 % for ``--patience`` evaluations (the same rule for every reward; its
curve is held at its last value from there).  Each run appends one JSON line to ``--out`` (resumable:
runs already there are skipped).  Wall time per episode is the agent's and
redistributor's, measured in the same process; the machine's load is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from hrudder_core.agents import ALPHA, EPSILON, GAMMA, act, agent_state, greedy_success, learn_episode
from hrudder_core.envs import make_config
from hrudder_core.envs.keychest import KeyChestEnv, random_agent_success
from hrudder_core.seeding import derive_seed
from hrudder_core.wrappers import RewardRedistribution

#: name -> (paper version, overrides, episode budget).
TASKS = {
    "mdp": ("mdp-k1-p0-r0", {}, 300),
    "pomdp": ("pomdp-k1-p0-r0", {}, 300),
    "long": ("mdp-k1-p0-r0", {"n_positions": 13, "start_pos": 6, "chest_pos": 12, "horizon": 48}, 600),
}
#: name -> keyword arguments of the wrapper: online options and add_residual (None: no redistributor).
REWARDS = {
    "delayed": None,
    "hopfield": {"method": "hopfield:reset-max:linear"},
    "lstm": {"method": "lstm-rudder:reset-max", "train_updates": 300},
    "uniform": None,
    "ircr": {"method": "uniform:none", "retrain_every": 0},
    "ircr-pure": {"method": "uniform:none", "retrain_every": 0, "add_residual": False},
}
THRESHOLD = 0.9


def episode(env, q: dict, seed: int, rng: np.random.Generator, uniform: bool) -> tuple[float, int]:
    """One ε-greedy episode, then its Q-updates in step order; ``(G, T)``."""
    _, info = env.reset(seed=seed)
    s, done, steps, ret = agent_state(info), False, [], 0.0
    while not done:
        a = act(q, s, EPSILON, rng)
        _, reward, terminated, truncated, info = env.step(a)
        ret += info.get("env_reward", reward)
        s2 = agent_state(info)
        done = terminated or truncated
        steps.append((s, a, reward, s2, terminated))
        s = s2
    if uniform:
        steps = [(s, a, ret / len(steps), s2, terminated) for s, a, _, s2, terminated in steps]
    learn_episode(q, steps, ALPHA, GAMMA)
    return ret, len(steps)


def task_env(task: str, reward: str, seed: int, args):
    """The task's configuration, its episode budget, the env the agent acts in (a :class:`RewardRedistribution`
    for a redistributed reward) and the wrapper's options (None: the plain env)."""
    version, overrides, budget = TASKS[task]
    cfg = make_config(version, **overrides)
    env = KeyChestEnv(cfg)
    options = REWARDS[reward]
    if options is not None:
        # A reward's own retrain_every (ircr: 0, it has nothing to learn) wins over --retrain-every.
        options = {"retrain_every": args.retrain_every, **options, **dict(args.online), "background": False,
                   "seed": derive_seed("rl-speedup-model", seed) % 2**62}
        env = RewardRedistribution(env, **options)  # add_residual is the wrapper's, the rest OnlineConfig's
    budget = args.budget or budget * (DQN_BUDGET_FACTOR if args.agent == "dqn" else 1)
    return cfg, budget, env, options


def stopped(curve: list[float], patience: int) -> bool:
    """Whether greedy success has held >= 90 % for the last ``patience`` evaluations (0: never stop)."""
    return bool(patience) and len(curve) >= patience and min(curve[-patience:]) >= THRESHOLD


def result(task: str, reward: str, seed: int, args, budget: int, env, options: dict | None, **measured) -> dict:
    """One run's JSON line: the arm, what was measured (``curve``, ``returns``, ``episodes``, ``wall``), the
    redistributor's options and state (``env``: :func:`task_env`'s), the machine's load."""
    curve, e = measured["curve"], measured["episodes"]
    wrapper = env if options is not None else None
    reached = next(((i + 1) * args.eval_every for i, x in enumerate(curve) if x >= THRESHOLD), None)
    return {"task": task, "reward": reward, "seed": seed, "budget": budget, "episodes_to_90": reached,
            "eval_every": args.eval_every, "greedy_success": curve, "returns": measured["returns"], "stopped_at": e,
            "wall_s_per_episode": measured["wall"] / e,
            "model_version": wrapper.redistributor.model_version if wrapper is not None else 0,
            "options": options,
            "config": json.loads(wrapper.redistributor.config.to_json()) if wrapper is not None else None,
            "load": os.getloadavg()[0], "tag": args.tag, "agent": args.agent}


def run(task: str, reward: str, seed: int, args) -> dict:
    """One tabular Q-learning run."""
    cfg, budget, env, options = task_env(task, reward, seed, args)
    rng = np.random.default_rng(derive_seed("rl-speedup-agent", task, seed))
    eval_rng = np.random.default_rng(derive_seed("rl-speedup-eval", task, seed))
    q: dict = {}
    curve, returns = [], []
    start = time.perf_counter()
    e = 0
    while e < budget and not stopped(curve, args.patience):
        e += 1
        ret, _ = episode(env, q, int(rng.integers(2**31)), rng, reward == "uniform")
        returns.append(ret)
        if e % args.eval_every == 0:
            curve.append(greedy_success(q, cfg, args.eval_rollouts, eval_rng))
    return result(task, reward, seed, args, budget, env, options, curve=curve, returns=returns, episodes=e,
                  wall=time.perf_counter() - start)


#: DQN's episode budget in multiples of the tabular one: it starts from ε = 1, annealed over 30 % of its steps.
DQN_BUDGET_FACTOR = 2
#: stable-baselines3 DQN settings for a 2-action task of 32-48 steps (set by hand, not tuned on any seed).
DQN_KWARGS = {"learning_rate": 1e-3, "buffer_size": 50_000, "learning_starts": 500, "batch_size": 64, "gamma": GAMMA,
              "train_freq": 4, "target_update_interval": 500, "exploration_fraction": 0.5,
              "exploration_final_eps": EPSILON, "policy_kwargs": {"net_arch": [64, 64]}}


class AgentState(gymnasium.Wrapper):
    """The deep agent's observation: the tabular agent's hidden state ``(pos, keys, opened)`` as
    ``[one_hot(pos) ; keys / n_keys ; opened]``; a redistributor inside still sees the env's own observations."""

    def __init__(self, env: gymnasium.Env, cfg):
        super().__init__(env)
        self.cfg = cfg
        self.observation_space = spaces.Box(0.0, 1.0, (cfg.n_positions + 2,), np.float32)

    def encode(self, info: dict) -> np.ndarray:
        x = np.zeros(self.observation_space.shape, np.float32)
        x[info["pos"]] = 1.0
        x[-2], x[-1] = info["keys"] / self.cfg.n_keys, float(info["opened"])
        return x

    def reset(self, **kwargs):
        _, info = self.env.reset(**kwargs)
        return self.encode(info), info

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        return self.encode(info), reward, terminated, truncated, info


def dqn_greedy_success(model, cfg, rollouts: int, rng: np.random.Generator) -> float:
    """:func:`hrudder_core.agents.greedy_success` for a stable-baselines3 model (its deterministic action)."""
    env = AgentState(KeyChestEnv(cfg), cfg)
    wins = 0
    for _ in range(rollouts):
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(int(action))
            done = terminated or truncated
        wins += reward > 0
    return wins / rollouts


def run_dqn(task: str, reward: str, seed: int, args) -> dict:
    """One stable-baselines3 DQN run: the env, rewards, evaluation and stopping rule of :func:`run`
    (SB3 seeds the global random state from ``seed``, as it does)."""
    from stable_baselines3 import DQN  # the rl extra
    from stable_baselines3.common.callbacks import BaseCallback

    cfg, budget, env, options = task_env(task, reward, seed, args)
    eval_rng = np.random.default_rng(derive_seed("rl-speedup-eval", task, seed))
    curve, returns, ret = [], [], [0.0]

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            (info,), (done,) = self.locals["infos"], self.locals["dones"]
            ret[0] += info.get("env_reward", float(self.locals["rewards"][0]))
            if done:
                returns.append(ret[0])
                ret[0] = 0.0
                if len(returns) % args.eval_every == 0:
                    curve.append(dqn_greedy_success(self.model, cfg, args.eval_rollouts, eval_rng))
            return not stopped(curve, args.patience)

    model = DQN("MlpPolicy", AgentState(env, cfg), seed=derive_seed("rl-speedup-dqn", task, seed) % 2**31,
                device="cpu", **DQN_KWARGS)
    start = time.perf_counter()
    model.learn(total_timesteps=budget * cfg.horizon, callback=Evaluate())
    return result(task, reward, seed, args, budget, env, options, curve=curve, returns=returns,
                  episodes=len(returns), wall=time.perf_counter() - start)


def parse_seeds(text: str) -> list[int]:
    """``0-19`` or ``0,3,5``."""
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",")]


def parse_option(text: str) -> tuple[str, object]:
    """``NAME=VALUE`` of an online option (JSON value, else the string)."""
    name, _, value = text.partition("=")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value


def cmd_run(args) -> None:
    torch.set_num_threads(1)
    out = Path(args.out)
    done = set()
    if out.exists():
        done = {(r["task"], r["reward"], r["seed"], r["tag"], r.get("agent", "q-learning"))
                for r in map(json.loads, out.read_text().splitlines())}
    print(f"load {os.getloadavg()[0]:.2f} (cores {os.cpu_count()})", flush=True)
    for seed in args.seeds:
        for task in args.tasks:
            for reward in args.rewards:
                if (task, reward, seed, args.tag, args.agent) in done:
                    continue
                row = (run_dqn if args.agent == "dqn" else run)(task, reward, seed, args)
                with out.open("a") as f:
                    f.write(json.dumps(row) + "\n")
                print(f"{task:6s} {reward:9s} {args.agent} seed {seed:3d}: "
                      f"90 % after {row['episodes_to_90']} episodes, "
                      f"{1e3 * row['wall_s_per_episode']:.1f} ms/episode, load {row['load']:.2f}", flush=True)


def summary(rows: list[dict]) -> str:
    """The markdown table: per task, agent and reward, median [IQR] of episodes to 90 %, never, ms per episode
    (against the delayed reward's with the same agent)."""
    lines = ["| task (random agent succeeds) | reward | seeds | episodes to 90 % greedy success: median [IQR] "
             "| never (within budget) | ms / episode | × delayed |", "|---|---|---:|---|---:|---:|---:|"]
    tasks = [t for t in TASKS if any(r["task"] == t for r in rows)]
    for task in tasks:
        version, overrides, _ = TASKS[task]
        chance = 100 * random_agent_success(make_config(version, **overrides))
        arms = dict.fromkeys((agent_of(r), r["reward"], r.get("tag", "")) for r in rows if r["task"] == task)
        for arm in sorted(arms, key=lambda a: (a[0] != "q-learning", a[0], list(REWARDS).index(a[1]), a[2])):
            agent, reward, tag = arm
            sel = [r for r in rows if r["task"] == task and (agent_of(r), r["reward"], r.get("tag", "")) == arm]
            base = [r["wall_s_per_episode"] for r in rows
                    if r["task"] == task and r["reward"] == "delayed" and agent_of(r) == agent]
            # A run that never got there counts as budget + 1: the median is then a lower bound.
            n = np.array([r["episodes_to_90"] or r["budget"] + 1 for r in sel], dtype=float)
            q1, med, q3 = np.percentile(n, [25, 50, 75])
            never = sum(r["episodes_to_90"] is None for r in sel)
            ms = 1e3 * np.median([r["wall_s_per_episode"] for r in sel])
            ratio = f"{ms / (1e3 * np.median(base)):.0f}" if base else ""
            cell = f"{med:.0f} [{q1:.0f}–{q3:.0f}]" + (" (≥)" if med > min(r["budget"] for r in sel) else "")
            label = (f"{reward} ({tag})" if tag else reward) if agent == "q-learning" else f"{agent}: {reward}"
            lines.append(f"| {task} ({chance:.1f} %) | {label} | {len(sel)} | {cell} | {never} | {ms:.1f} | {ratio} |")
    return "\n".join(lines)


def agent_of(row: dict) -> str:
    return row.get("agent", "q-learning")  # rows from before the DQN arm are Q-learning's


def cmd_table(args) -> None:
    rows = [json.loads(line) for out in args.out for line in Path(out).read_text().splitlines()]
    if args.seeds:
        rows = [r for r in rows if r["seed"] in set(args.seeds)]
    if args.tag is not None:
        rows = [r for r in rows if r.get("tag", "") in args.tag]
    print(summary(rows))


def cmd_overhead(args) -> None:
    """Per-step time of the wrapped env against the plain env step, at ``--patterns`` stored patterns,
    a retrain running in the background thread for part of the measurement."""
    torch.set_num_threads(1)
    cfg = make_config("mdp-k1-p0-r0")
    plain = KeyChestEnv(cfg)
    wrapped = RewardRedistribution(KeyChestEnv(cfg), method="hopfield:reset-max:linear", retrain_every=args.retrain_every,
                                   capacity=args.patterns, background=True)
    rng = np.random.default_rng(0)
    timings = {"plain": [], "wrapped": []}
    for e in range(args.episodes):
        measured = wrapped.redistributor.memory.n_patterns >= args.patterns * 0.95
        for name, env in (("plain", plain), ("wrapped", wrapped)):
            env.reset(seed=e)
            done = False
            while not done:
                a = int(rng.integers(2))
                t0 = time.perf_counter()
                _, _, done, _, _ = env.step(a)
                if measured:
                    timings[name].append(time.perf_counter() - t0)
    wrapped.close()  # waits for a retrain still running
    p50 = {k: 1e3 * float(np.median(v)) for k, v in timings.items()}
    print(f"{len(timings['plain'])} steps at {wrapped.redistributor.memory.n_patterns} stored patterns, "
          f"model_version {wrapped.redistributor.model_version}, load {os.getloadavg()[0]:.2f}: "
          f"plain step p50 {p50['plain']:.3f} ms, wrapped p50 {p50['wrapped']:.3f} ms, "
          f"overhead {p50['wrapped'] - p50['plain']:.3f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run (task, reward, seed) cells, appending to --out")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    p.add_argument("--rewards", nargs="+", default=list(REWARDS), choices=list(REWARDS))
    p.add_argument("--seeds", type=parse_seeds, default=parse_seeds("0-19"))
    p.add_argument("--budget", type=int, default=0, help="episodes per run; 0 = the task's")
    p.add_argument("--retrain-every", type=int, default=25)
    p.add_argument("--online", type=parse_option, action="append", default=[],
                   help="an online option NAME=VALUE for both redistributors (repeatable), e.g. g_first=zero")
    p.add_argument("--eval-every", type=int, default=5)
    p.add_argument("--eval-rollouts", type=int, default=10)
    p.add_argument("--patience", type=int, default=10,
                   help="stop a run once its greedy success has held >= 90 %% for this many evaluations; 0 = never")
    p.add_argument("--out", default="results/rl_speedup.jsonl")
    p.add_argument("--tag", default="", help="a label kept in each row (e.g. the experiment), part of the resume key")
    p.add_argument("--agent", default="q-learning", choices=["q-learning", "dqn"],
                   help="tabular Q-learning, or stable-baselines3 DQN (the rl extra; not the hindsight uniform reward)")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("table", help="the markdown table of the runs in --out")
    p.add_argument("--out", nargs="+", default=["results/rl_speedup.jsonl"], help="one or more run files")
    p.add_argument("--tag", nargs="*", default=None, help="keep only runs of these tags ('' = untagged)")
    p.add_argument("--seeds", type=parse_seeds, default=None)
    p.set_defaults(func=cmd_table)
    p = sub.add_parser("overhead", help="per-step time of the wrapper against the plain env step")
    p.add_argument("--patterns", type=int, default=10_000, help="memory capacity, filled before measuring")
    p.add_argument("--episodes", type=int, default=400, help="random-agent episodes (32 steps each)")
    p.add_argument("--retrain-every", type=int, default=25)
    p.set_defaults(func=cmd_overhead)
    args = parser.parse_args()
    if getattr(args, "agent", "") == "dqn" and "uniform" in args.rewards:
        parser.error("--agent dqn learns step by step: the hindsight reward 'uniform' needs the episode's end")
    args.func(args)


if __name__ == "__main__":
    main()

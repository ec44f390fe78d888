"""Figures: hrudder-plot episode|sizes|curve|crafting|learning|convergence (or python -m hrudder_core.plot).

    hrudder-plot episode --env pomdp-k1-p50-r0 --train-size 64 --out episode.png
    hrudder-plot episode --model model.safetensors --out episode.pdf
    hrudder-plot sizes --csv results/by_size.csv --out sizes.svg
    hrudder-plot curve run.mcap --env pomdp-k1-p0-r0 --window 25 --out curve.png
    hrudder-plot crafting --seed 2 --success 0 --out crafting.png
    hrudder-plot learning results/rl_speedup.jsonl --task mdp pomdp long --out rl.png
    hrudder-plot convergence results/convergence/*.csv --out convergence.png

  episode  one random-agent episode's redistributed reward per step (the analogue
           of the paper's Fig. 3), from a checkpoint (--model) or a model trained here.
  sizes    mean rr_score +- std over folds against the training-set size, from
           by_size.csv, with the ceilings from table1.csv/tableA2.csv beside it.
  curve    the live rr_score per window of episodes of a recorded run.
  crafting the paper's Fig. 3 layout on the crafting chain: a held-out successful
           demonstration's redistributed reward, first acquisitions marked, the inventory below.
  learning greedy success rate against episodes of learning agents, one line per
           reward shaded over seeds, from bench/rl_speedup.py's runs.
  convergence  held-out rr_score and training loss against updates, one line per
           training-set size, from hrudder-evaluate convergence --out.

--out takes its format from the extension (png, pdf, svg, or any other that
matplotlib writes).  Needs matplotlib: pip install "hrudder[plot]".
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from hrudder_core import cli
from hrudder_core.bags.recorded_run import read_run
from hrudder_core.datasets import state_action_pairs
from hrudder_core.envs import crafting as crafting_env
from hrudder_core.envs.keychest import KeyChestConfig
from hrudder_core.evaluation import crafting
from hrudder_core.evaluation.convergence import read_convergence
from hrudder_core.evaluation.protocol import N_FOLDS
from hrudder_core.online import checkpoint
from hrudder_core.seeding import derive_seed

try:
    from hrudder_core.evaluation.crafting_figure import figure_of_seed
    from hrudder_core.evaluation.figures import (
        DPI,
        PICKS,
        convergence_figure,
        curve_figure,
        episode_figure,
        figure_format,
        learning_figure,
        pick_episode,
        read_by_size,
        read_ceilings,
        read_learning_runs,
        redistribute,
        save,
        sizes_figure,
    )
except ModuleNotFoundError as err:  # matplotlib is the `plot` extra, not a dependency of the library
    if (err.name or "").split(".")[0] != "matplotlib":
        raise
    raise SystemExit('hrudder-plot needs matplotlib, which is not installed: pip install "hrudder[plot]"') from None


def _environment(args) -> tuple[str, KeyChestConfig]:
    return cli.environment(args.env, args.overrides)


def cmd_episode(args) -> Path:
    from hrudder_core.train import train_checkpoint

    if args.model:
        ckpt = checkpoint.load(args.model)
        if args.env is None:
            if args.overrides:
                raise ValueError("--set needs --env (the checkpoint's environment is taken as saved)")
            saved = ckpt.online.get("env")
            if saved is None:
                raise ValueError(f"{args.model} does not name its environment; give --env")
            cfg = KeyChestConfig.from_dict(saved)
            label = "checkpoint environment"
        else:
            label, cfg = _environment(args)
        what = f"{ckpt.method} from {Path(args.model).name}, {len(ckpt.episodes)} stored episodes"
    else:
        args.env = args.env or "pomdp-k1-p0-r0"
        label, cfg = _environment(args)
        train = dict(args.train)
        ckpt = train_checkpoint(args.env, args.method, args.train_size, args.seed, dict(args.overrides), True,
                                train or None)  # fmt: skip
        what = f"{ckpt.method}, trained on {args.train_size} episodes (seed {args.seed})"
    episode = pick_episode(cfg, np.random.default_rng(derive_seed("plot-episode", args.episode_seed)), args.pick)
    u, _ = state_action_pairs(episode.obs, episode.actions)
    rewards, g, g_alt = redistribute(ckpt, u[0])
    return save(episode_figure(cfg, episode, rewards, g, g_alt, f"{label}: {what}"), args.out, args.dpi)


def cmd_sizes(args) -> Path:
    rows = read_by_size(args.csv)
    if args.versions:
        wanted = args.versions.split(",")
        unknown = sorted(set(wanted) - {r.version for r in rows})
        if unknown:
            raise ValueError(f"version(s) {unknown} not in {args.csv}; it has {sorted({r.version for r in rows})}")
        rows = sorted((r for r in rows if r.version in wanted), key=lambda r: wanted.index(r.version))
    if args.methods:
        rows = [r for r in rows if r.method in args.methods.split(",")]
        if not rows:
            raise ValueError(f"none of the methods {args.methods} is in {args.csv}")
    tables = Path(args.tables) if args.tables else Path(args.csv).parent
    ceilings = read_ceilings([tables / "table1.csv", tables / "tableA2.csv"])
    return save(sizes_figure(rows, ceilings, args.folds), args.out, args.dpi)


def cmd_curve(args) -> Path:
    label, cfg = _environment(args)
    run = read_run(args.bag, cfg, args.namespace, recover=args.recover)
    return save(curve_figure(label, cfg, run, args.window), args.out, args.dpi)


def cmd_crafting(args) -> Path:
    protocol = crafting.Protocol(env=crafting_env.CraftingConfig(**dict(args.overrides)))
    arm = next(a for a in crafting.ARMS if a.method == args.method) if args.method else crafting.ARMS[0]
    arm = replace(arm, train={**arm.train, **dict(args.train)})
    return save(figure_of_seed(protocol, arm, args.seed, args.success), args.out, args.dpi)


def cmd_learning(args) -> Path:
    rows = read_learning_runs(args.runs)
    if args.tag is not None:
        rows = [r for r in rows if r.get("tag", "") in args.tag]
    return save(learning_figure(rows, args.task), args.out, args.dpi)


def cmd_convergence(args) -> Path:
    return save(convergence_figure([read_convergence(path) for path in args.curves]), args.out, args.dpi)


def _figure_path(text: str) -> str:
    figure_format(text)  # refused before any work if matplotlib cannot write the extension
    return text


def _add_output_options(p: argparse.ArgumentParser, out: str) -> None:
    p.add_argument("--out", type=cli.checked(_figure_path), default=out,
                   help=f"figure file, its format from the extension: png, pdf, svg, ... (default {out})")  # fmt: skip
    p.add_argument("--dpi", type=cli.at_least(1), default=DPI, help=f"resolution of raster formats (default {DPI})")


def _add_episode(sub) -> None:
    p = sub.add_parser("episode", help="an episode's redistributed reward per step (cf. the paper's Fig. 3)")
    cli.add_env_options(p)
    p.add_argument("--model", help="a checkpoint of `python -m hrudder_core.train --with-memory` (else train one)")
    p.add_argument("--method", type=cli.method, default="hopfield:reset-max:linear",
                   help="the method trained when no --model is given (default %(default)s)")  # fmt: skip
    p.add_argument("--train-size", type=int, default=64, help="balanced training episodes (even)")
    p.add_argument("--train", type=cli.assignment, action="append", default=[], metavar="NAME=VALUE",
                   help="training hyper-parameter override, e.g. updates=50")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="training set and model seed")
    p.add_argument("--pick", choices=PICKS, default="auto", help="which kind of episode to show")
    p.add_argument("--episode-seed", type=int, default=0, help="seed of the shown episode's draw")
    _add_output_options(p, "results/figures/episode.png")
    p.set_defaults(run=cmd_episode)


def _add_sizes(sub) -> None:
    p = sub.add_parser("sizes", help="rr_score against the training-set size, from by_size.csv")
    p.add_argument("--csv", default="results/by_size.csv",
                   help="per-size means of evaluate table (default %(default)s)")  # fmt: skip
    p.add_argument("--tables", help="folder of table1.csv / tableA2.csv for the ceilings (default: beside --csv)")
    p.add_argument("--versions", help="comma-separated versions, in panel order (default: all)")
    p.add_argument("--methods", help="comma-separated methods (default: all)")
    p.add_argument("--folds", type=int, default=N_FOLDS, help="runs of a complete cell; fewer are annotated")
    _add_output_options(p, "results/figures/sizes.png")
    p.set_defaults(run=cmd_sizes)


def _add_curve(sub) -> None:
    p = sub.add_parser("curve", help="the live learning curve of a run recorded in an MCAP bag")
    p.add_argument("bag", help=".mcap file with state_action, keychest/true_state, redistributed_reward/indexed")
    cli.add_env_options(p, default="pomdp-k1-p0-r0")
    p.add_argument("--namespace", help="the topics' namespace when the bag holds several runs")
    p.add_argument("--window", type=int, default=25, help="episodes per rr_score window")
    p.add_argument("--recover", action="store_true",
                   help="read a bag cut short (a recorder killed) up to its last complete record")  # fmt: skip
    _add_output_options(p, "results/figures/curve.png")
    p.set_defaults(run=cmd_curve)


def _add_crafting(sub) -> None:
    p = sub.add_parser("crafting", help="a crafting demonstration's redistributed reward (the paper's Fig. 3)")
    p.add_argument("--method", choices=sorted({a.method for a in crafting.ARMS}),
                   help=f"an arm of the crafting table (default {crafting.ARMS[0].label}), trained on its set size")
    p.add_argument("--seed", type=int, default=0, help="seed of the demonstration set")
    p.add_argument("--success", type=int, default=0, help="which held-out success to draw (0 = the first)")
    p.add_argument("--train", type=cli.assignment, action="append", default=[], metavar="NAME=VALUE",
                   help="training hyper-parameter override, e.g. updates=50")  # fmt: skip
    p.add_argument("--set", dest="overrides", type=cli.checked(crafting_env.parse_override), action="append",
                   default=[], metavar="PARAM=VALUE", help="crafting environment parameter (repeatable)")
    _add_output_options(p, "results/figures/crafting.png")
    p.set_defaults(run=cmd_crafting)


def _add_learning(sub) -> None:
    p = sub.add_parser("learning", help="success rate vs episodes of learning agents, per reward (bench/rl_speedup.py)")
    p.add_argument("runs", help="the JSON-lines file of bench/rl_speedup.py run")
    p.add_argument("--task", nargs="+", default=["mdp", "pomdp", "long"], help="tasks, one panel each")
    p.add_argument("--tag", nargs="*", default=None, help="keep only runs of these tags ('' = untagged)")
    _add_output_options(p, "results/figures/rl_speedup.png")
    p.set_defaults(run=cmd_learning)


def _add_convergence(sub) -> None:
    p = sub.add_parser("convergence", help="held-out rr_score and loss along training, from evaluate convergence --out")
    p.add_argument("curves", nargs="+", help="CSV files of hrudder-evaluate convergence --out, one column each")
    _add_output_options(p, "results/figures/convergence.png")
    p.set_defaults(run=cmd_convergence)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=cli.prog("hrudder_core.plot"), description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_episode, _add_sizes, _add_curve, _add_crafting, _add_learning, _add_convergence):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        out = args.run(args)
    except (ValueError, FileNotFoundError) as err:
        parser.error(str(err))
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

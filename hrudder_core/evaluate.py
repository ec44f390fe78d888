"""Scored offline evaluation on the key-chest environments (and the crafting chain): hrudder-evaluate COMMAND
(or python -m hrudder_core.evaluate COMMAND).

    hrudder-evaluate demo
    hrudder-evaluate export --env pomdp-k1-p0-r0 --method hopfield:reset-max:linear --train-size 8 --fold 0 --out run.npz
    hrudder-evaluate score --model model.safetensors --dataset episodes.npz

Commands:

  export       train one run (environment, method, training-set size, fold), score it on
               its test episodes and write an .npz file: the episodes, the predictions
               g_hat and g_hat_alt per step, the rr_score per episode and the run's config.
  table        the full protocol (every version x method x training-set size x fold),
               in parallel and resumable, into results/table1.csv and results/tableA2.csv
               with markdown renderings.
  validate     a hyper-parameter grid scored on the validation episodes (never the test
               set); this is how the defaults were chosen.
  convergence  a method's loss and held-out rr_score along training: is its budget enough?
  demo         a small table printed to the terminal (a few minutes on 2 cores).
  score        a trained checkpoint scored on a recorded data set (hrudder-bag
               to-dataset), optionally written as the .npz of export.
  calibrate    candidate reconstructions of the environment details the paper leaves
               open, scored against its training-free columns, into
               results/calibration.md and .csv.
  crafting     where the redistributed reward lands on the crafting chain of ObtainDiamond
               (the paper's Fig. 3 made quantitative), over seeds of the demonstration
               set, into results/crafting.md and .csv.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from hrudder_core import cli
from hrudder_core.envs import crafting as crafting_env
from hrudder_core.envs.keychest import KEY_RULES, OBS_ENCODINGS, VERSIONS, make_config
from hrudder_core.evaluation import calibration as cal
from hrudder_core.evaluation import crafting
from hrudder_core.evaluation.claims import write_claims
from hrudder_core.evaluation.convergence import convergence_curve, summarise, write_convergence
from hrudder_core.evaluation.protocol import (
    N_FOLDS,
    TEST_EPISODES,
    TRAIN_SIZES,
    run,
    run_many,
)
from hrudder_core.evaluation.table import (
    BATCH_FOLDS,
    HEADLINE_METHODS,
    TABLE_METHODS,
    RunStore,
    aggregate,
    render_markdown,
    run_sweep,
    sweep_keys,
    write_by_size,
    write_tables,
    write_vs_paper,
)
from hrudder_core.files import JsonLines

OVERRIDE_HELP = "hyper-parameter override (JSON value)"
VALIDATION_SIZES = (8, 32, 128)
DEMO_VERSIONS = ("pomdp-k1-p0-r0", "pomdp-k1-p50-r0")
DEMO_METHODS = ("hopfield:reset-max:linear", "hopfield:none:none", "lstm-rudder:none@1e-3")


def _add_sizes_and_folds(p: argparse.ArgumentParser, sizes, folds: int) -> None:
    """``--sizes`` and ``--folds``, with a command's defaults: every command that runs cells has them."""
    p.add_argument("--sizes", type=cli.csv_list(cli.train_size), default=list(sizes),
                   help=f"comma-separated training-set sizes (default: {','.join(map(str, sizes))})")  # fmt: skip
    p.add_argument("--folds", type=cli.at_least(1), default=folds, help="folds 0 .. FOLDS-1 of every size (default: %(default)s)")


def _add_sweep_options(p: argparse.ArgumentParser, versions, methods, sizes, folds: int, test_episodes: int) -> None:
    """The options shared by ``table`` and ``demo``, with each command's defaults."""
    p.add_argument("--versions", type=cli.csv_list(cli.version), default=list(versions),
                   help=f"comma-separated named versions (default: {','.join(versions)})")  # fmt: skip
    p.add_argument("--methods", type=cli.csv_list(cli.method), default=list(methods),
                   help=f"comma-separated methods (default: {','.join(methods)})")  # fmt: skip
    _add_sizes_and_folds(p, sizes, folds)
    p.add_argument("--test-episodes", type=cli.train_size, default=test_episodes,
                   help="test episodes per run (default: %(default)s)")  # fmt: skip
    cli.add_jobs(p)


def _add_validation_options(p: argparse.ArgumentParser) -> None:
    """The options shared by ``validate`` and ``convergence`` (the validation stream)."""
    p.add_argument("--method", type=cli.method, required=True,
                   help="hopfield:HISTORY:MAPPING or lstm-rudder:HISTORY, optionally @LR")  # fmt: skip
    _add_sizes_and_folds(p, VALIDATION_SIZES, 2)
    p.add_argument("--episodes", type=cli.train_size, default=500, help="validation episodes")


def _add_export(sub) -> None:
    p = sub.add_parser("export", help="score one run and write its .npz (episodes, predictions, scores)")
    cli.add_env_options(p, required=True)
    p.add_argument("--method", type=cli.method, required=True,
                   help="hopfield:HISTORY:MAPPING or lstm-rudder:HISTORY, optionally @LR")  # fmt: skip
    p.add_argument("--train-size", type=cli.train_size, required=True, help="training episodes n")
    p.add_argument("--fold", type=int, required=True, help="fold index; selects the run's seeds")
    p.add_argument("--test-episodes", type=cli.train_size, default=TEST_EPISODES,
                   help="test episodes (default: %(default)s)")  # fmt: skip
    cli.add_hyperparameter_options(p, cli.assignment, "overrides", "NAME=VALUE", OVERRIDE_HELP)
    p.add_argument("--out", required=True, help="output .npz")


def _add_table(sub) -> None:
    p = sub.add_parser("table", help="run the full protocol and write the tables")
    _add_sweep_options(p, VERSIONS, TABLE_METHODS, TRAIN_SIZES, N_FOLDS, TEST_EPISODES)
    p.add_argument("--store", default="results/runs.jsonl", help="finished runs, one JSON line each (resumable)")
    p.add_argument("--out-dir", default="results", help="where the tables go (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    p.add_argument("--batch-folds", type=cli.at_least(1), default=None,
                   help="folds per batch: all sizes of this many folds of a version and method train as one "
                   "batched model (default per family: "
                   + ", ".join(f"{family} {folds}" for family, folds in BATCH_FOLDS.items())
                   + "; a Hopfield run's last bit depends on its batch)")  # fmt: skip
    p.add_argument("--ray", metavar="ADDRESS",
                   help="run the batches as tasks on a Ray cluster instead of local processes: auto, "
                   "ray://HOST:PORT, or local (start one on this machine); needs `pip install ray` and hrudder "
                   "installed on every node")  # fmt: skip
    p.add_argument("--no-run", action="store_true",
                   help="only tabulate the runs already stored (e.g. a sweep still in progress elsewhere)")  # fmt: skip


def _add_validate(sub) -> None:
    p = sub.add_parser("validate", help="score a hyper-parameter grid on the validation stream")
    p.add_argument("--versions", type=cli.csv_list(cli.version), default=["pomdp-k1-p0-r0"],
                   help="comma-separated named versions (default: pomdp-k1-p0-r0)")  # fmt: skip
    _add_validation_options(p)
    cli.add_hyperparameter_options(p, cli.grid_axis, "grid", "NAME=V1,V2", "hyper-parameter axis (JSON values)")
    cli.add_jobs(p)


def _add_convergence(sub) -> None:
    what = "loss and held-out rr_score of a method along its training (validation stream): is its budget enough?"
    p = sub.add_parser("convergence", help=what)
    p.add_argument("--version", type=cli.version, default="pomdp-k1-p0-r0", help="named version (default: pomdp-k1-p0-r0)")
    _add_validation_options(p)
    p.add_argument("--at", type=cli.csv_list(int), default=[250, 500, 1000, 2000, 4000],
                   help="update counts at which to score; training runs to the largest")  # fmt: skip
    p.add_argument("--out", help="write every run's rows as CSV here (for hrudder-plot convergence)")
    p.add_argument("--threads", type=cli.at_least(1), default=1,
                   help="torch intra-op threads (1: LSTM-RUDDER's small sequential steps ran 4x slower on 2 threads "
                   "of a loaded 2-core machine)")  # fmt: skip
    cli.add_hyperparameter_options(p, cli.assignment, "overrides", "NAME=VALUE", OVERRIDE_HELP)


def _add_score(sub) -> None:
    p = sub.add_parser("score", help="score a checkpoint on a data set (e.g. one converted from a recorded run)")
    p.add_argument("--model", required=True, help="a checkpoint of python -m hrudder_core.train (with --with-memory)")
    p.add_argument("--dataset", required=True, help="an episode data set (.npz)")
    cli.add_env_options(p, env_help="the environment for q*; default: the one the data set recorded")
    p.add_argument("--out", help="also write the .npz of export here")


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="a small evaluation printed to the terminal")
    _add_sweep_options(p, DEMO_VERSIONS, DEMO_METHODS, [8, 32], 2, 200)


def _add_calibrate(sub) -> None:
    p = sub.add_parser("calibrate", help="score candidate reconstructions against the paper's training-free columns")
    p.add_argument("--encodings", type=cli.csv_list(str), default=list(OBS_ENCODINGS), help="obs_encoding values")
    p.add_argument("--key-rules", type=cli.csv_list(str), default=list(KEY_RULES), help="key_rule values")
    p.add_argument("--horizons", type=cli.csv_list(str), default=list(cal.HORIZON_SETS),
                   help=f"horizon sets: {', '.join(cal.HORIZON_SETS)}, or T for (n_k, p_l) = (1, 0), (1, 0.5), (3, 0), "
                   "(3, 0.5) joined by '-', e.g. 32-48-64-148")  # fmt: skip
    p.add_argument("--normalizations", type=cli.csv_list(str), default=["layernorm"], help="pattern normalisations")
    p.add_argument("--betas", type=cli.csv_list(float), default=[0.5, 1.0], help="inverse temperatures")
    p.add_argument("--versions", type=cli.csv_list(cli.version), default=None, help="default: the 8 POMDP rows")
    _add_sizes_and_folds(p, TRAIN_SIZES, 3)
    p.add_argument("--heldout-episodes", type=cli.train_size, default=TEST_EPISODES,
                   help="held-out episodes per run (default: %(default)s)")  # fmt: skip
    p.add_argument("--store", default="results/calibration_runs.jsonl", help="resumable cache of measured cells")
    p.add_argument("--all-stored", action="store_true",
                   help="also report every candidate the store holds for this protocol (measuring what they lack)")  # fmt: skip
    p.add_argument("--out-dir", default="results", help="where the results go (default: %(default)s)")
    cli.add_jobs(p)


def _add_crafting(sub) -> None:
    p = sub.add_parser("crafting", help="where the redistributed reward lands on the crafting chain (the paper's Fig. 3)")
    p.add_argument("--seeds", type=cli.at_least(1), default=10, help="seeds of the demonstration set, from --first-seed")
    p.add_argument("--first-seed", type=cli.at_least(0), default=0, help="0: the reported seeds; 1000: the validation seeds")
    p.add_argument("--heldout", type=cli.train_size, default=crafting.Protocol.heldout,
                   help="balanced held-out demonstrations per seed")  # fmt: skip
    p.add_argument("--window", type=int, default=crafting.Protocol.window, help="steps either side of an event")
    p.add_argument("--set", dest="overrides", type=cli.checked(crafting_env.parse_override), action="append",
                   default=[], metavar="PARAM=VALUE", help="crafting environment parameter (repeatable)")  # fmt: skip
    p.add_argument("--train", type=cli.assignment, action="append", default=[], metavar="NAME=VALUE",
                   help="training override for every arm (e.g. updates=5 for a smoke run)")  # fmt: skip
    p.add_argument("--threads", type=cli.at_least(1), default=1,
                   help="torch intra-op threads (1: on a shared machine more threads wait on each other)")
    p.add_argument("--arms", type=cli.csv_list(int), default=list(range(len(crafting.ARMS))),
                   help="which arms of the table, by index: " + ", ".join(f"{i} = {a.label}" for i, a in enumerate(crafting.ARMS)))
    p.add_argument("--out-dir", default="results", help="where the results go (default: %(default)s)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=cli.prog("hrudder_core.evaluate"),
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_export, _add_table, _add_validate, _add_convergence, _add_score, _add_demo, _add_calibrate,
                _add_crafting):
        add(sub)
    return parser


def cmd_export(args) -> int:
    env = make_config(args.env, **dict(args.overrides))
    result = run(
        env,
        args.method,
        args.train_size,
        args.fold,
        args.test_episodes,
        version=args.env,
        model_overrides=dict(args.model_overrides),
        train_overrides=dict(args.train_overrides),
    )
    result.export(args.out)
    print(
        f"{args.method} on {args.env} n={args.train_size} fold={args.fold}: "
        f"rr_score {result.score:.2f} (ceiling {result.ceiling:.2f}) in {result.seconds:.1f}s -> {args.out}"
    )
    return 0


def cmd_table(args) -> int:
    keys = sweep_keys(args.versions, args.methods, args.sizes, args.folds, args.test_episodes)
    store = RunStore(args.store)
    started = time.perf_counter()
    ran = 0
    if not args.no_run:
        ran = run_sweep(
            keys, store, args.jobs, not args.no_progress, batch_folds=args.batch_folds, ray_address=args.ray
        )
    cells = aggregate(store.rows(), keys)
    written = [*write_tables(cells, args.out_dir), write_by_size(store.rows(), keys, args.out_dir)]
    # The claims always weigh our method against the LSTM-RUDDER columns, whichever columns this call ran.
    headline = {k.digest for k in sweep_keys(args.versions, HEADLINE_METHODS, args.sizes, args.folds,
                                             args.test_episodes)}
    written += [write_vs_paper(cells, args.out_dir), write_claims(store.rows(), headline, args.versions, args.out_dir)]
    for path in written:
        print(f"wrote {path}")
    print(f"{ran} new runs of {len(keys)} in {time.perf_counter() - started:.0f}s")
    return 0


def _validation_scores(job: tuple) -> list[float]:
    """All sizes and folds of one version and grid point on the validation
    stream, trained as one batched model (in a worker process): rr_scores in percent."""
    import torch

    torch.set_num_threads(1)
    version, method, runs, episodes, model_kw, train_kw = job
    results = run_many(make_config(version), method, runs, episodes, "validation", model_kw, train_kw, version)
    return [r.score for r in results]


def cmd_validate(args) -> int:
    axes = [("model", n, vs) for n, vs in args.model_grid] + [("train", n, vs) for n, vs in args.train_grid]
    runs = [(n, f) for n in args.sizes for f in range(args.folds)]
    combos = []
    for combo in itertools.product(*[vs for _, _, vs in axes]):
        model_kw = {name: v for (kind, name, _), v in zip(axes, combo) if kind == "model"}
        train_kw = {name: v for (kind, name, _), v in zip(axes, combo) if kind == "train"}
        combos.append((model_kw, train_kw))
    jobs = [(v, args.method, runs, args.episodes, m, t) for m, t in combos for v in args.versions]
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        results = iter(pool.map(_validation_scores, jobs))
        for model_kw, train_kw in combos:
            detail, everything = [], []
            for version in args.versions:
                scores = np.array(next(results)).reshape(len(args.sizes), args.folds)
                everything.append(scores)
                detail += [f"{version}/n={n}: {s.mean():.1f}±{s.std():.1f}" for n, s in zip(args.sizes, scores)]
            mean = np.mean(everything)
            print(f"{args.method} model={model_kw} train={train_kw}: mean {mean:.2f} | {' '.join(detail)}", flush=True)
    return 0


def cmd_convergence(args) -> int:
    """Train every (size, fold) as one batched model on the validation stream
    and print, per size, the training loss and the held-out rr_score (mean over
    folds) after each update count of ``--at``; ``--out`` writes every run's rows as CSV."""
    env = make_config(args.version)
    torch.set_num_threads(args.threads)
    points = convergence_curve(env, args.method, args.sizes, args.folds, args.at, args.episodes, args.version,
                               dict(args.model_overrides), dict(args.train_overrides))  # fmt: skip
    print(f"{args.method} on {args.version} (validation stream, {args.folds} folds, {args.episodes} held-out episodes)")
    print("  size  update    loss  held-out (± over folds)")
    for (size, update), (loss, heldout, spread) in summarise(points).items():
        print(f"  {size:4d} {update:7d} {loss:7.4f}  {heldout:5.1f} ± {spread:4.1f}")
    if args.out:
        print(f"wrote {write_convergence(points, args.out)}")
    return 0


def cmd_score(args) -> int:
    from hrudder_core.evaluation.dataset_score import score_dataset

    env = make_config(args.env, **dict(args.overrides)) if args.env else None
    if args.overrides and env is None:
        raise ValueError("--set needs --env")
    result = score_dataset(args.model, args.dataset, env, args.env)
    if args.out:
        result.export(args.out)
    print(
        f"{result.config['method']} ({result.config['train_size']} training episodes) on {args.dataset} "
        f"({len(result.test)} episodes): rr_score {result.score:.2f} (ceiling {result.ceiling:.2f})"
        + (f" -> {args.out}" if args.out else "")
    )
    return 0


def cmd_demo(args) -> int:
    keys = sweep_keys(args.versions, args.methods, args.sizes, args.folds, args.test_episodes)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        store = RunStore(Path(tmp) / "runs.jsonl")
        run_sweep(keys, store, jobs=args.jobs)
        cells = aggregate(store.rows(), keys)
    for obs in ("pomdp", "mdp"):
        part = [c for c in cells if c.observability == obs]
        if part:
            print(render_markdown(part, obs))
    print(
        f"{len(keys)} runs in {time.perf_counter() - started:.0f}s; the full protocol: "
        "python -m hrudder_core.evaluate table"
    )
    return 0


def cmd_calibrate(args) -> int:
    candidates = [
        cal.Candidate(enc, rule, horizons, norm, beta)
        for enc, rule, horizons, norm, beta in itertools.product(
            args.encodings, args.key_rules, args.horizons, args.normalizations, args.betas
        )
    ]
    protocol = cal.CalibrationProtocol(tuple(args.sizes), args.folds, args.heldout_episodes)
    store = JsonLines(args.store)
    if args.all_stored:
        candidates += [c for c in cal.stored_candidates(store, protocol) if c not in candidates]
    started = time.perf_counter()
    result = cal.calibrate(
        candidates, protocol, store, args.versions, jobs=args.jobs,
        progress=lambda done, total: print(f"  {done}/{total} cells", file=sys.stderr, flush=True),
    )  # fmt: skip
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cal.write_csv(result, out / "calibration.csv")
    (out / "calibration.md").write_text(cal.render_markdown(result, _calibrate_command(args)))
    best = result.candidates[0]
    rmse, worst = result.fit(best)
    print(f"best: {best.label}: RMSE {rmse:.2f}, max error {worst:.2f} ({time.perf_counter() - started:.0f}s);"
          f" wrote {out / 'calibration.md'}, {out / 'calibration.csv'}")  # fmt: skip
    return 0


def _calibrate_command(args) -> str:
    """The command line that regenerates this calibration (every axis spelled out)."""
    join = lambda values: ",".join(map(str, values))  # noqa: E731
    parts = [f"--encodings {join(args.encodings)}", f"--key-rules {join(args.key_rules)}",
             f"--horizons {join(args.horizons)}", f"--normalizations {join(args.normalizations)}",
             f"--betas {join(args.betas)}", f"--sizes {join(args.sizes)}", f"--folds {args.folds}",
             f"--heldout-episodes {args.heldout_episodes}"]  # fmt: skip
    if args.versions:
        parts.append(f"--versions {join(args.versions)}")
    if args.all_stored:
        parts.append("--all-stored")
    if args.out_dir != "results":
        parts.append(f"--out-dir {args.out_dir}")
    return "python -m hrudder_core.evaluate calibrate " + " ".join(parts)


def cmd_crafting(args) -> int:
    if args.seeds < 1:
        raise ValueError(f"--seeds {args.seeds} must be >= 1")
    protocol = crafting.Protocol(crafting_env.CraftingConfig(**dict(args.overrides)), heldout=args.heldout,
                                 window=args.window)  # fmt: skip
    torch.set_num_threads(args.threads)
    if not set(args.arms) <= set(range(len(crafting.ARMS))):
        raise ValueError(f"--arms {args.arms}: indices must lie in [0, {len(crafting.ARMS) - 1}]")
    arms = tuple(replace(crafting.ARMS[i], train={**crafting.ARMS[i].train, **dict(args.train)}) for i in args.arms)
    parts = [f"--seeds {args.seeds}", f"--first-seed {args.first_seed}", f"--heldout {args.heldout}",
             f"--window {args.window}", *(f"--set {k}={v}" for k, v in args.overrides),
             *(f"--train {k}={v}" for k, v in args.train), f"--arms {','.join(map(str, args.arms))}",
             f"--out-dir {args.out_dir}"]  # fmt: skip
    command = "python -m hrudder_core.evaluate crafting " + " ".join(parts)
    start_load, rows = f"{os.getloadavg()[0]:.1f}", []
    for arm in arms:  # the table is rewritten after every arm, so a long run shows what it has
        rows += crafting.measure_seeds(protocol, (arm,), list(range(args.first_seed, args.first_seed + args.seeds)))
        load = f"{start_load} at the start, {os.getloadavg()[0]:.1f} after {arm.label}"
        path = crafting.write_results(rows, protocol, args.out_dir, command, load)
    print(path.read_text())
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    commands = {"export": cmd_export, "table": cmd_table, "validate": cmd_validate, "convergence": cmd_convergence}
    command = {**commands, "demo": cmd_demo, "score": cmd_score, "calibrate": cmd_calibrate,
               "crafting": cmd_crafting}[args.command]
    try:
        return command(args)
    except ValueError as err:  # bad values found past argument parsing
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

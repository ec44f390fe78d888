"""(c) The whole 16 x 16 sweep (16 versions, the paper's 16 method columns,
7 sizes x 10 folds, 1,000 test episodes), extrapolated from a timed sample,
against the one-model-at-a-time baseline.

For each horizon class (the four (n_k, p_l) pairs; observability and random
features change the input width only) and each cost class of method, the
script times a few Adam updates of one of the sweep's batches (7 sizes x
the class's folds per batch, or ``--folds``, of a version and method as one
batched model) and of single models the naive way, and the scoring of one
fold's 7 models on a slice of the test set; then it scales by the full budgets:

    sweep = Σ_version Σ_method  (10 / folds) · (fixed + updates · t_update) + 10 folds · (1000 / test slice) · t_score(7 models)

Cost classes: a trained Hopfield variant costs what ``hopfield:reset-max:linear``
costs (all share the read-out; the recurrent histories dominate), except the
LSTM histories: LSTMs (batched, but a sequential LSTM step per time step) and
LSTMf (one model at a time); an untrained one what ``hopfield:max:none``
(``none``/``max``: few distinct patterns) or ``hopfield:sum:none`` (running
sums: nearly all distinct, so scoring costs what a trained variant's does)
costs; LSTM-RUDDER with and without reset-max features at each learning
rate's budget.  Both LSTM-history classes were once priced with the first one,
and the sweep then ran them at 3-4x that price, as it ran ``sum:none`` at
30-150x the price of ``max:none`` when the two shared a class.  Prints
per-class figures and both totals with their ratio.

    python bench/sweep.py            # about 4 minutes in one process (2026-12-22)
"""

from __future__ import annotations

import argparse
import time

import naive
import torch

from hrudder_core.envs.keychest import make_config
from hrudder_core.evaluation.protocol import N_FOLDS, TEST_EPISODES, TRAIN_SIZES, heldout_set, prepare, prepare_many
from hrudder_core.evaluation.table import batch_folds_of
from hrudder_core.models import fit_ensemble, resolve_configs
from hrudder_core.scoring import IRRELEVANT, step_labels

HORIZON_CLASSES = ("pomdp-k1-p0-r0", "pomdp-k1-p50-r0", "pomdp-k3-p0-r0", "pomdp-k3-p50-r0")
#: (sample method, how many of the paper's 16 columns it stands for); each class is timed at
#: its family's folds per batch, as the sweep runs it (``table.BATCH_FOLDS``)
COST_CLASSES = (
    ("hopfield:reset-max:linear", 5),  # the batched trained variants without an LSTM: mapped
    # none/max/sum/reset-max, reset-max unmapped (its gate trains)
    ("hopfield:lstm-sparse:linear", 2),  # LSTMs, mapped or not: batched, but its LSTM is a
    # sequential step per time step
    ("hopfield:lstm-full:linear", 2),  # LSTMf, mapped or not: aten::lstm has no vmap rule, so one model at a time
    ("hopfield:max:none", 2),  # none and max unmapped: nothing to train, binary patterns merge
    ("hopfield:sum:none", 1),  # nothing to train, but running sums make nearly every pattern distinct
    ("lstm-rudder:none@1e-3", 1),
    ("lstm-rudder:none@1e-4", 1),
    ("lstm-rudder:reset-max@1e-3", 1),
    ("lstm-rudder:reset-max@1e-4", 1),
)
assert sum(columns for _, columns in COST_CLASSES) == 16, "the classes must cover the paper's 16 columns"


def _prepared(env, method, folds, updates):
    runs = [(n, f) for n in TRAIN_SIZES for f in range(folds)]
    return prepare_many(env, method, runs, train_overrides={"updates": updates})


def _fit_seconds(env, method, folds, updates) -> tuple[float, list]:
    models, train, gens, _ = _prepared(env, method, folds, updates)
    started = time.perf_counter()
    fit_ensemble(models, train, gens)
    return time.perf_counter() - started, models


def time_class(version: str, method: str, sample_updates: int, test_slice: int, folds: int) -> dict[str, float]:
    """Seconds of one version x method of the sweep (70 runs): hrudder's
    batches of ``folds`` folds x 7 sizes, and the naive one-model-at-a-time
    loop.  Training is timed at 1 and ``1 + sample_updates`` updates, so that
    the per-update cost is separated from the fixed cost (data, stacking,
    building the inference memory) before scaling to the full budget."""
    env = make_config(version)
    _, train_cfg = resolve_configs(method)
    test = heldout_set(env, TEST_EPISODES)
    obs, actions = test.obs[:test_slice], test.actions[:test_slice]
    relevant = step_labels(env, test.pos, test.keys, test.opened)[:test_slice] != IRRELEVANT
    scale_test = TEST_EPISODES / test_slice
    # hrudder: one batch of `folds` folds, scaled to 10 folds.
    short, _ = _fit_seconds(env, method, folds, 1)
    long, models = _fit_seconds(env, method, folds, 1 + sample_updates)
    trainable = any(p.requires_grad for p in models[0].model.parameters())
    updates = train_cfg.updates if trainable else 0
    per_update = max(long - short, 0.0) / sample_updates if trainable else 0.0
    started = time.perf_counter()
    for model in models[::folds]:  # one fold: each size once
        model.predict(obs, actions, relevant)
    score = (time.perf_counter() - started) * N_FOLDS * scale_test
    ours = (N_FOLDS / folds) * (short - per_update + updates * per_update) + score
    # naive: each size once (fold 0), one model at a time, scaled to 10 folds.
    base = 0.0
    for n in TRAIN_SIZES:
        times = []
        for u in (1, 1 + sample_updates):
            model, episodes, gen, _ = prepare(env, method, n, 0, train_overrides={"updates": u})
            started = time.perf_counter()
            naive.fit(model, episodes, gen)
            times.append(time.perf_counter() - started)
        step = max(times[1] - times[0], 0.0) / sample_updates if trainable else 0.0
        started = time.perf_counter()
        naive.predict(model, obs, actions)
        base += times[0] - step + updates * step + (time.perf_counter() - started) * scale_test
    return {"ours": ours, "naive": base * N_FOLDS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sample-updates", type=int, default=3)
    parser.add_argument("--test-slice", type=int, default=20, help="test episodes scored in the sample")
    parser.add_argument("--folds", type=int, default=None,
                        help="folds per batch for every class (default: each class's own, as the sweep runs it)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # first use imports torch._dynamo
    ours_total = naive_total = 0.0
    print(f"{'version':18} {'method':28} {'hrudder s':>10} {'naive s':>10} {'ratio':>6}")
    for version in HORIZON_CLASSES:
        for method, columns in COST_CLASSES:
            folds = batch_folds_of(method) if args.folds is None else args.folds
            t = time_class(version, method, args.sample_updates, args.test_slice, folds)
            ours, base = t["ours"], t["naive"]
            print(f"{version:18} {method:28} {ours:10.0f} {base:10.0f} {base / ours:6.1f}", flush=True)
            # four versions per horizon class (observability x random features), `columns` columns per class
            ours_total += 4 * columns * ours
            naive_total += 4 * columns * base
    print(f"whole sweep (16 versions x 16 columns x 70 runs), {args.threads} thread(s), one process:")
    print(f"  naive   {naive_total / 3600:8.1f} h")
    print(f"  hrudder {ours_total / 3600:8.1f} h   ({ours_total / 3600 / 2:.1f} h on 2 cores with --jobs 2)")
    print(f"  speed-up over naive: {naive_total / ours_total:.1f}x")


if __name__ == "__main__":
    main()
